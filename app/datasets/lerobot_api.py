"""The one boundary to lerobot's internals.

Everything of lerobot the product uses beyond ``LeRobotDataset(...)`` goes through this module:
lerobot's writer and its metadata class, its streaming encoder's queues, the rules that edit a
dataset (file numbering, stats aggregation). lerobot 0.6.x keeps these private or undocumented,
so a release may rename them; here a missing name is a hard :class:`LerobotContractError` naming
it (never a silent default), and ``tests/test_lerobot_contract.py`` checks every name and
signature listed in :data:`CONTRACT`, so an upgrade fails in CI, not at an operator's save.

lerobot (and with it torch) is imported lazily, when a function here is first called: reading and
repairing a dataset need only pyarrow and PyAV.
"""

from __future__ import annotations

import importlib
import logging
import re
import shutil
import tempfile
import uuid
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from app.datasets.errors import DatasetError, DatasetIntegrityError

SUPPORTED_LEROBOT = "0.6"
SUPPORTED_CODEBASE_VERSION = "v3.0"

# tempfile.mkdtemp(dir=root) names of lerobot's streaming encoder (tmpXXXXXXXX): what a killed
# writer leaves in the dataset directory.
ENCODER_TEMP_DIR = re.compile(r"^tmp[a-z0-9_]{8}$")
# Name of each camera's encoder thread, followed by the video key (per-thread CPU figures use it).
ENCODER_THREAD_PREFIX = "video encoder "


class LerobotContractError(DatasetError):
    """The installed lerobot lacks a name this product relies on (a lerobot upgrade renamed it)."""


# What the product uses, by module: attribute name -> the parameter names it must accept (None: an
# attribute, not called with arguments by the product). The contract test checks them all.
CONTRACT: dict[str, dict[str, tuple[str, ...] | None]] = {
    "lerobot.datasets.dataset_metadata": {
        "CODEBASE_VERSION": None,
        "LeRobotDatasetMetadata": ("repo_id", "root"),
        "LeRobotDatasetMetadata.create": ("repo_id", "fps", "features", "robot_type", "root", "use_videos"),
        "LeRobotDatasetMetadata._load_metadata": (),
        "LeRobotDatasetMetadata.get_task_index": ("task",),
    },
    "lerobot.datasets.io_utils": {
        "load_info": ("local_dir",),
        "load_stats": ("local_dir",),
        "load_tasks": ("local_dir",),
    },
    "lerobot.datasets.utils": {
        "check_version_compatibility": ("repo_id", "version_to_check", "current_version"),
        "update_chunk_file_indices": ("chunk_idx", "file_idx", "chunks_size"),
        "serialize_dict": ("stats",),
    },
    "lerobot.datasets.compute_stats": {
        "aggregate_stats": ("stats_list",),
        "sample_indices": ("data_len",),
        "auto_downsample_height_width": ("img",),
        "DEFAULT_QUANTILES": None,
        "RunningQuantileStats": (),  # what image_stats stands in for; the contract test compares the two
    },
    "lerobot.datasets.dataset_writer": {
        "DatasetWriter": ("meta", "root", "rgb_encoder", "depth_encoder", "encoder_threads", "batch_encoding_size",
                          "streaming_encoder", "initial_frames"),
        "DatasetWriter.add_frame": ("frame",),
        "DatasetWriter.save_episode": (),
        "DatasetWriter.clear_episode_buffer": (),
        "DatasetWriter.finalize": (),
        "DatasetWriter._save_episode_data": ("episode_buffer",),
        "embed_images": ("dataset",),
    },
    "lerobot.datasets.feature_utils": {
        "get_hf_features_from_features": ("features",),
    },
    "lerobot.datasets.video_utils": {
        "StreamingVideoEncoder": ("fps", "rgb_encoder", "queue_maxsize", "encoder_threads", "depth_encoder"),
        # The protocol DatasetWriter drives its encoder through, which EncodedVideoFiles also speaks.
        "StreamingVideoEncoder.start_episode": ("video_keys", "temp_dir", "depth_video_keys"),
        "StreamingVideoEncoder.feed_frame": ("video_key", "image"),
        "StreamingVideoEncoder.finish_episode": (),
        "StreamingVideoEncoder.cancel_episode": (),
        "StreamingVideoEncoder.close": (),
    },
    "lerobot.configs": {
        "RGBEncoderConfig": ("vcodec", "crf", "preset", "g"),
        "DepthEncoderConfig": ("g",),
        "RGBEncoderConfig.from_video_info": ("video_info",),
    },
}
# Attributes of lerobot objects (set at run time, so absent from the classes) the product reads.
INSTANCE_ATTRIBUTES = {
    "LeRobotDatasetMetadata": ("_version", "latest_episode"),
    "DatasetWriter": ("_streaming_encoder", "episode_buffer", "_latest_episode"),
    "StreamingVideoEncoder": ("_frame_queues", "_threads", "_dropped_frames", "_video_paths"),
}


def _module(name: str):
    try:
        return importlib.import_module(name)
    except ImportError as exc:
        raise LerobotContractError(f"lerobot module {name} cannot be imported ({exc}); this product needs lerobot "
                                   f"{SUPPORTED_LEROBOT}.x") from exc


def lerobot_name(module: str, dotted: str):
    """``module.dotted`` (a function, class or class attribute), or LerobotContractError."""
    value = _module(module)
    for part in dotted.split("."):
        try:
            value = getattr(value, part)
        except AttributeError:
            raise LerobotContractError(f"{module}.{dotted} is missing in the installed lerobot; this product "
                                       f"was written against lerobot {SUPPORTED_LEROBOT}.x") from None
    return value


def attribute(obj, name: str):
    """``obj.name`` of a lerobot object, or LerobotContractError: never a silent default."""
    try:
        return getattr(obj, name)
    except AttributeError:
        raise LerobotContractError(f"{type(obj).__module__}.{type(obj).__qualname__} has no attribute {name!r} in "
                                   f"the installed lerobot (written against {SUPPORTED_LEROBOT}.x)") from None


# ── process set-up ──────────────────────────────────────────────────────────────────────


def quiet_torchcodec_warning() -> None:
    """torchcodec cannot load without system FFmpeg libs and logs a long traceback on every
    import; lerobot falls back to PyAV, which is what this product uses anyway."""

    class _Filter(logging.Filter):
        def filter(self, record: logging.LogRecord) -> bool:
            return "torchcodec" not in record.getMessage()

    logging.getLogger("lerobot.utils.import_utils").addFilter(_Filter())


def import_dataset_stack() -> None:
    """Imports lerobot's dataset stack (torch, HF datasets: seconds of interpreter time) now, so it
    does not happen later inside a time-critical thread."""
    quiet_torchcodec_warning()
    _module("lerobot.datasets.lerobot_dataset")


def skip_embedding_without_images() -> None:
    """lerobot 0.6.1 runs `embed_images` on every saved episode: a per-row `datasets.map` that
    costs about 1 ms a frame even when no column holds an image (ours are all video), so save()
    grew to 10 s for a 5-minute episode. Skip it when there is nothing to embed. Process-wide:
    it replaces the function in lerobot's writer module."""
    import datasets

    dataset_writer = _module("lerobot.datasets.dataset_writer")
    original = lerobot_name("lerobot.datasets.dataset_writer", "embed_images")
    if getattr(original, "skips_without_images", False):
        return

    def has_images(feature) -> bool:
        if isinstance(feature, datasets.Image):
            return True
        if isinstance(feature, dict):
            return any(has_images(f) for f in feature.values())
        if isinstance(feature, (list, tuple)):
            return any(has_images(f) for f in feature)
        inner = getattr(feature, "feature", None)
        return inner is not None and has_images(inner)

    def embed_images(dataset):
        return original(dataset) if has_images(dict(dataset.features)) else dataset

    embed_images.skips_without_images = True
    dataset_writer.embed_images = embed_images


# ── writing ─────────────────────────────────────────────────────────────────────────────


def rgb_encoder_config(*, vcodec: str, crf: int | None, preset, gop: int):
    return lerobot_name("lerobot.configs", "RGBEncoderConfig")(vcodec=vcodec, crf=crf, preset=preset, g=gop)


def depth_encoder_config(*, gop: int):
    """lerobot's depth encoder (12-bit, lossless HEVC of its quantized depth) with a keyframe every `gop`
    frames, so an all-intra depth stream is copied packet by packet like the colour ones."""
    return lerobot_name("lerobot.configs", "DepthEncoderConfig")(g=gop)


def encoder_config_of_video(video_info: dict, *, fallback):
    """The RGBEncoderConfig that describes videos encoded as `video_info` says (the ``video.*`` entries
    lerobot keeps per video feature in info.json); `fallback` (a config) when lerobot cannot describe
    that encoding (an encoder this machine lacks)."""
    from_video_info = lerobot_name("lerobot.configs", "RGBEncoderConfig.from_video_info")
    try:
        return from_video_info(video_info)
    except ValueError:
        return fallback


def create_metadata(*, repo_id: str, fps: int, features: dict, robot_type: str, root: Path):
    return lerobot_name("lerobot.datasets.dataset_metadata", "LeRobotDatasetMetadata").create(
        repo_id=repo_id, fps=fps, features=features, robot_type=robot_type, root=root, use_videos=True)


_APPEND_ONLY_METADATA = None


def append_only_metadata(repo_id: str, root: Path, newest_episode_rows):
    """LeRobotDatasetMetadata that loads only the newest meta/episodes file (``newest_episode_rows(root)``).

    lerobot's writer needs nothing but the last episode's row (to continue file and frame
    numbering). Loading every row, as LeRobotDataset.resume() does, goes through the HF
    `datasets` cache: with hundreds of one-episode files that takes seconds per resume and writes a
    fresh full copy of meta/episodes under ~/.cache on every new episode.
    """
    global _APPEND_ONLY_METADATA
    if _APPEND_ONLY_METADATA is None:
        import datasets

        metadata_class = lerobot_name("lerobot.datasets.dataset_metadata", "LeRobotDatasetMetadata")
        codebase_version = lerobot_name("lerobot.datasets.dataset_metadata", "CODEBASE_VERSION")
        load_info = lerobot_name("lerobot.datasets.io_utils", "load_info")
        load_stats = lerobot_name("lerobot.datasets.io_utils", "load_stats")
        load_tasks = lerobot_name("lerobot.datasets.io_utils", "load_tasks")
        check_version = lerobot_name("lerobot.datasets.utils", "check_version_compatibility")
        lerobot_name("lerobot.datasets.dataset_metadata", "LeRobotDatasetMetadata._load_metadata")

        class AppendOnlyMetadata(metadata_class):
            def _load_metadata(self):
                self.info = load_info(self.root)
                check_version(self.repo_id, attribute(self, "_version"), codebase_version)
                self.tasks = load_tasks(self.root) if self.total_tasks > 0 else None
                self.stats = load_stats(self.root)
                self.episodes = None
                if self.total_episodes > 0:
                    table = self.newest_episode_rows(self.root)
                    last = table.column("episode_index").to_pylist()[-1]
                    if last != self.total_episodes - 1:
                        raise DatasetIntegrityError(
                            f"{self.root}: info.json counts {self.total_episodes} episodes but the newest "
                            f"metadata file ends at episode {last}; run repair_dataset() first"
                        )
                    # A fingerprint of our own: datasets would otherwise hash the whole table (tens of ms
                    # per open, in the recording process too); nothing caches transforms of this table.
                    self.episodes = datasets.Dataset(datasets.table.InMemoryTable(table),
                                                     fingerprint=f"isr-teleop-meta-{uuid.uuid4().hex}")

        _APPEND_ONLY_METADATA = AppendOnlyMetadata
    cls = type("AppendOnlyMetadataFor", (_APPEND_ONLY_METADATA,),
               {"newest_episode_rows": staticmethod(newest_episode_rows)})
    return cls(repo_id, root)


class EncodedVideoFiles:
    """Takes the place of lerobot's streaming encoder for an episode whose videos are already encoded.

    lerobot's DatasetWriter drives its encoder through start_episode / feed_frame / finish_episode /
    cancel_episode / close; at save_episode() it takes each camera's file and stats from
    finish_episode() and moves the file in place exactly as it does the encoder's. The files are put
    at :meth:`path` before the save. Each camera gets a temp dir of its own in the dataset root, named
    as lerobot's encoder names its own (so repair removes what a kill leaves), because lerobot deletes
    a file's directory once it has moved the file.
    """

    def __init__(self, root: Path, video_keys: Iterable[str]):
        self._dirs = {key: Path(tempfile.mkdtemp(dir=root)) for key in video_keys}
        self._stats: dict[str, dict | None] = {}
        self.frames_fed = dict.fromkeys(self._dirs, 0)

    @property
    def video_keys(self) -> list[str]:
        return list(self._dirs)

    def path(self, video_key: str) -> Path:
        """Where the encoded episode video of `video_key` goes."""
        return self._dirs[video_key] / f"{video_key}.mp4"

    def set_stats(self, video_key: str, stats: dict | None) -> None:
        """The video's stats in the form lerobot's encoder reports them (see :class:`ImageStats`)."""
        self._stats[video_key] = stats

    def has_stats(self, video_key: str) -> bool:
        return video_key in self._stats

    def start_episode(self, video_keys, temp_dir, depth_video_keys=None) -> None:
        if sorted(video_keys) != sorted(self._dirs):
            raise LerobotContractError(f"lerobot asked for videos {sorted(video_keys)}, the episode has "
                                       f"{sorted(self._dirs)}")

    def feed_frame(self, video_key: str, image) -> None:  # the image is a placeholder
        self.frames_fed[video_key] += 1

    def finish_episode(self) -> dict[str, tuple[Path, dict | None]]:
        missing = [key for key in self._dirs if not self.path(key).is_file()]
        if missing:
            raise DatasetIntegrityError(f"no encoded video for {', '.join(missing)}")
        return {key: (self.path(key), self._stats.get(key)) for key in self._dirs}

    def cancel_episode(self) -> None:
        for directory in self._dirs.values():
            shutil.rmtree(directory, ignore_errors=True)

    def close(self) -> None:
        self.cancel_episode()  # after a save lerobot has moved the files and removed the dirs


class ImageStats:
    """Per-channel stats of RGB frames (H x W x C uint8) in the form lerobot's streaming encoder reports
    them for a video, accumulated a frame at a time: each frame downsampled by lerobot's rule, then
    min / max / mean / std / count and lerobot's default quantiles, in pixel units.

    Computed from exact per-channel histograms of the 256 pixel values rather than lerobot's running
    5000-bin histograms, which cost about 2 ms a frame (the same figures to within a bin; the contract
    test compares them). The frames added may be a sample of the video's: :meth:`result` takes the
    count of all of them, so aggregation weighs the episode by its length as it does an encoded one.
    """

    def __init__(self):
        self._histograms: np.ndarray | None = None
        self._pixels_per_frame = 0
        self.frames_added = 0

    def add(self, frame: np.ndarray) -> None:
        histogram, pixels = frame_histogram(frame)
        self.add_histograms(histogram[None], pixels)

    def add_histograms(self, histograms: np.ndarray, pixels_per_frame: int) -> None:
        """Frames given by their histograms from :func:`frame_histogram` (frames x channels x 256)."""
        histograms = np.asarray(histograms)
        if len(histograms) == 0:
            return
        if self._histograms is None:
            self._histograms = np.zeros(histograms.shape[1:], dtype=np.int64)
        self._histograms += histograms.sum(axis=0, dtype=np.int64)
        self._pixels_per_frame = int(pixels_per_frame)
        self.frames_added += len(histograms)

    def result(self, frames_in_video: int) -> dict | None:
        """The stats of the frames added, counted as `frames_in_video` frames; None under 2 frames,
        as lerobot's encoder."""
        histograms = self._histograms
        if histograms is None or self.frames_added < 2 or frames_in_video < 2:
            return None
        quantiles = lerobot_name("lerobot.datasets.compute_stats", "DEFAULT_QUANTILES")
        values = np.arange(256, dtype=np.float64)
        counts = histograms.sum(axis=1).astype(np.float64)
        mean = histograms @ values / counts
        variance = histograms @ values**2 / counts - mean**2
        cumulative = np.cumsum(histograms, axis=1)
        present = histograms > 0
        # The dtypes lerobot's tracker gives (float32 moments of float32 pixels), so every episode's stats
        # columns in meta/episodes have the same types, remuxed or encoded.
        stats = {
            "min": np.argmax(present, axis=1).astype(np.float32),
            "max": (255 - np.argmax(present[:, ::-1], axis=1)).astype(np.float32),
            "mean": mean.astype(np.float32),
            "std": np.sqrt(np.maximum(variance, 0.0)).astype(np.float32),
            "count": np.array([self._pixels_per_frame * frames_in_video]),
        }
        for q in quantiles:
            # The smallest pixel value with at least q of the pixels at or below it.
            stats[f"q{int(q * 100):02d}"] = np.array([float(np.searchsorted(c, q * n))
                                                      for c, n in zip(cumulative, counts)])
        return stats


def frame_histogram(frame: np.ndarray) -> tuple[np.ndarray, int]:
    """Per-channel counts of the 256 pixel values of an RGB frame (H x W x C uint8) downsampled by
    lerobot's stats rule, and the pixels per channel counted: what :class:`ImageStats` adds up."""
    downsample = lerobot_name("lerobot.datasets.compute_stats", "auto_downsample_height_width")
    small = downsample(np.asarray(frame, dtype=np.uint8).transpose(2, 0, 1))
    histogram = np.empty((small.shape[0], 256), dtype=np.int64)
    for channel, plane in enumerate(small):
        histogram[channel] = np.bincount(plane.ravel(), minlength=256)
    return histogram, small.shape[1] * small.shape[2]


def image_stats(frames: Iterable[np.ndarray], frames_in_video: int) -> dict | None:
    """:class:`ImageStats` of `frames` (a sample of the video's `frames_in_video` frames)."""
    stats = ImageStats()
    for frame in frames:
        stats.add(frame)
    return stats.result(frames_in_video)


def stats_sample_positions(frames: int) -> list[int]:
    """Which of `frames` frames lerobot's own rule samples for image stats."""
    return [int(i) for i in lerobot_name("lerobot.datasets.compute_stats", "sample_indices")(frames)]


class WriterSession:
    """One lerobot writer session: the dataset metadata, lerobot's DatasetWriter on it, and its
    streaming encoder (whose queues the product watches for back-pressure and dropped frames), or
    the episode's already encoded video files."""

    def __init__(self, meta, writer, encoder):
        self.meta = meta
        self.writer = writer
        self.encoder = encoder

    def add_frame(self, frame: dict) -> None:
        self.writer.add_frame(frame)

    def add_frames(self, first: dict, rest: dict[str, np.ndarray], count: int) -> None:
        """`count` rows in one step, for a session whose videos are encoded files: `first` is the first
        row as :meth:`add_frame` takes it (lerobot checks it and begins the episode), `rest` maps each of
        its non-video features to an array of the other rows (count - 1 x shape) of that row's dtype and
        shape. They go into lerobot's episode buffer as its add_frame puts them there; its per-row checks
        are left out, since one array has one dtype and shape."""
        files = self.encoded_videos
        if files is None:
            raise RuntimeError("add_frames is for sessions whose videos are encoded files")
        features = self.meta.features
        more = count - 1
        wanted = [k for k in first if k != "task" and features.get(k, {}).get("dtype") != "video"]
        if more > 0:
            if sorted(rest) != sorted(wanted):
                raise ValueError(f"rows for {sorted(wanted)} expected, got {sorted(rest)}")
            for key in wanted:
                row = np.asarray(first[key])
                if rest[key].shape != (more, *row.shape) or rest[key].dtype != row.dtype:
                    raise ValueError(f"{key}: {more} rows of {row.shape} {row.dtype} expected, "
                                     f"got {rest[key].shape} {rest[key].dtype}")
        task = first["task"]
        self.writer.add_frame(dict(first))
        if more <= 0:
            return
        buffer = attribute(self.writer, "episode_buffer")
        start = buffer["size"]
        fps = self.meta.fps
        buffer["frame_index"].extend(range(start, start + more))
        buffer["timestamp"].extend(i / fps for i in range(start, start + more))  # add_frame's own expression
        buffer["task"].extend([task] * more)
        for key, ft in features.items():
            if ft["dtype"] == "video":
                buffer[key].extend([None] * more)  # what add_frame appends for a camera fed to the encoder
                files.frames_fed[key] += more
            elif key in rest:
                buffer[key].extend(rest[key])  # one row (a view) each, as add_frame appends them
        buffer["size"] += more

    def save_episode(self) -> None:
        self.writer.save_episode()

    def clear_episode_buffer(self) -> None:
        self.writer.clear_episode_buffer()

    def finalize(self) -> None:
        self.writer.finalize()

    @property
    def latest_episode(self) -> dict:
        """The metadata row lerobot wrote last (chunk and file indices of its files)."""
        return attribute(self.meta, "latest_episode") or {}

    @property
    def encoded_videos(self) -> EncodedVideoFiles | None:
        return self.encoder if isinstance(self.encoder, EncodedVideoFiles) else None

    def name_encoder_threads(self) -> None:
        """Names each camera's encoder thread after its camera (lerobot leaves them Thread-N), for
        per-thread CPU figures. lerobot starts them at an episode's first frame."""
        if self.encoded_videos is None:
            for key, thread in attribute(self.encoder, "_threads").items():
                thread.name = ENCODER_THREAD_PREFIX + key

    def encoder_backlog(self) -> list[tuple[int, int, bool]]:
        """Per camera: (frames queued, queue size, encoder thread alive)."""
        if self.encoded_videos is not None:
            return []
        queues = attribute(self.encoder, "_frame_queues")
        threads = attribute(self.encoder, "_threads")
        out = []
        for key, q in queues.items():
            thread = threads.get(key)
            out.append((q.qsize(), q.maxsize, thread is None or thread.is_alive()))
        return out

    def encoding_video_paths(self) -> list[Path]:
        """The files lerobot's encoder is writing the episode's videos to (none before its first frame,
        none for encoded videos)."""
        if self.encoded_videos is not None:
            return []
        return [Path(p) for p in attribute(self.encoder, "_video_paths").values()]

    def dropped_frames(self) -> dict[str, int]:
        """Frames lerobot's encoder dropped per camera (its queue stayed full for 0.1 s)."""
        if self.encoded_videos is not None:
            return {}
        return {k: v for k, v in attribute(self.encoder, "_dropped_frames").items() if v}


def open_writer(meta, *, encoder_config, encoder_threads: int | None, queue_maxsize: int,
                encoded_video_keys: Iterable[str] | None = None, depth_config=None) -> WriterSession:
    """lerobot's own writer (what LeRobotDataset.create/resume wrap) on `meta`, with streaming encoding,
    or, given `encoded_video_keys`, taking those videos as encoded files (:class:`EncodedVideoFiles`);
    `encoder_config` then describes how they were encoded (lerobot records it in info.json)."""
    skip_embedding_without_images()
    if encoded_video_keys is not None:
        encoder = EncodedVideoFiles(Path(meta.root), encoded_video_keys)
    else:
        encoder = lerobot_name("lerobot.datasets.video_utils", "StreamingVideoEncoder")(
            fps=meta.fps, rgb_encoder=encoder_config, queue_maxsize=queue_maxsize, encoder_threads=encoder_threads,
            depth_encoder=depth_config)
    writer = lerobot_name("lerobot.datasets.dataset_writer", "DatasetWriter")(
        meta=meta, root=meta.root, rgb_encoder=encoder_config, depth_encoder=depth_config,
        encoder_threads=encoder_threads,
        batch_encoding_size=1, streaming_encoder=encoder, initial_frames=meta.total_frames)
    # The writer must hand frames to the encoder given here: what back-pressure and the drop check watch.
    if attribute(writer, "_streaming_encoder") is not encoder:
        raise LerobotContractError("lerobot's DatasetWriter does not use the streaming encoder it was given")
    remember_task_indices(meta)
    write_columns_as_arrow(writer, meta)
    return WriterSession(meta, writer, encoder)


# Columns lerobot's writer reads back as numpy after writing them (`_latest_episode["index"][-1] + 1`
# is its next episode's first index): given back to it as they came once the episode is written.
_COLUMNS_READ_BACK = ("index",)


def write_columns_as_arrow(writer, meta) -> None:
    """lerobot 0.6.1 turns each saved episode into a table with `datasets.Dataset.from_dict`, which
    encodes numpy columns row by row in Python (0.37 s of a 9 000-frame save, the largest part of
    it). Given Arrow arrays, `from_dict` casts whole columns instead; the table is the same (the
    contract test compares them). So this writer object hands its episode-data step the numeric
    columns as Arrow arrays, and puts the ones it reads back as numpy into its record of the latest
    episode afterwards; columns of other kinds stay as they are. On this object only, not on
    lerobot's class."""
    save_data = attribute(writer, "_save_episode_data")
    if getattr(save_data, "writes_arrow_columns", False):
        return
    hf_features = lerobot_name("lerobot.datasets.feature_utils", "get_hf_features_from_features")(meta.features)

    def save_episode_data(episode_buffer: dict) -> dict:
        buffer = dict(episode_buffer)
        for key, feature in hf_features.items():
            if key not in buffer:
                continue
            column = arrow_column(buffer[key], feature)
            if column is not None:
                buffer[key] = column
        metadata = save_data(buffer)
        latest = attribute(writer, "_latest_episode")
        for key in _COLUMNS_READ_BACK:
            if key in latest:
                latest[key] = episode_buffer[key]
        return metadata

    save_episode_data.writes_arrow_columns = True
    writer._save_episode_data = save_episode_data


def arrow_column(values, feature):
    """`values` (a numpy column of an episode) as the Arrow array of the HF `feature` (a numeric
    `Value`, or a fixed-length `List` of them), or None for anything else."""
    import datasets
    import pyarrow as pa
    if isinstance(feature, datasets.Value):
        if feature.dtype == "string":
            return None
        array = np.asarray(values)
        return pa.array(array.astype(feature.pa_type.to_pandas_dtype(), copy=False)) if array.ndim == 1 else None
    inner = getattr(feature, "feature", None)
    length = getattr(feature, "length", -1)
    if isinstance(inner, datasets.Value) and inner.dtype != "string" and isinstance(length, int) and length > 0:
        array = np.asarray(values)
        if array.ndim != 2 or array.shape[1] != length:
            return None
        flat = np.ascontiguousarray(array, dtype=inner.pa_type.to_pandas_dtype()).reshape(-1)
        return pa.FixedSizeListArray.from_arrays(pa.array(flat), length)
    return None


def remember_task_indices(meta) -> None:
    """lerobot 0.6.1's save_episode looks up the task index of every frame (`meta.get_task_index`, a
    pandas `.loc` each: 0.6 s of a 9 000-frame save). A task's index never changes once assigned (the
    tasks table only grows), so this metadata object remembers the ones found; a task not there yet is
    looked up again. On this object only, not on lerobot's class."""
    lookup = attribute(meta, "get_task_index")
    if getattr(lookup, "remembers_task_indices", False):
        return
    found: dict[str, int] = {}

    def get_task_index(task: str) -> int | None:
        index = found.get(task)
        if index is None:
            index = lookup(task)
            if index is not None:
                found[task] = index
        return index

    get_task_index.remembers_task_indices = True
    meta.get_task_index = get_task_index


# ── editing rules ───────────────────────────────────────────────────────────────────────


def update_chunk_file_indices(chunk_index: int, file_index: int, chunks_size: int) -> tuple[int, int]:
    """The chunk and file index after (chunk_index, file_index): lerobot's numbering of files."""
    return lerobot_name("lerobot.datasets.utils", "update_chunk_file_indices")(chunk_index, file_index, chunks_size)


def aggregate_stats(stats_list: list[dict]) -> dict:
    """Dataset stats from per-episode (or per-part) stats, by lerobot's rule."""
    return lerobot_name("lerobot.datasets.compute_stats", "aggregate_stats")(stats_list)


def serialize_stats(stats: dict) -> dict:
    """Stats as lerobot writes them to meta/stats.json."""
    return lerobot_name("lerobot.datasets.utils", "serialize_dict")(stats)
