"""Crash-proof writing of LeRobot v3.0 datasets (lerobot 0.6.x): one lerobot writer session per episode.

Durability model: lerobot keeps the per-episode metadata row (``meta/episodes/...parquet``) in
RAM and writes the data-parquet footer only in ``finalize()``; a process that dies before that
loses every episode of the writer session. So :class:`EpisodeDatasetWriter` runs ONE lerobot
writer session per episode (``create()``/``resume()`` -> frames -> ``save_episode()`` ->
``finalize()``). Each session writes its own new files, so a half-written session never touches a
finished episode's files, and :func:`app.datasets.repair.repair_dataset` undoes it.
"""

from __future__ import annotations

import logging
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from app.datasets import lerobot_api
from app.datasets.errors import DatasetIntegrityError, DatasetMismatchError, DiskFullError, is_disk_full
from app.datasets.features import ROBOT_TYPE, depth_keys, user_features, video_keys
from app.datasets.layout import (
    EPISODES_DIR,
    INFO_BACKUP_PATH,
    INFO_PATH,
    STATS_PATH,
    TASKS_PATH,
    count_video_frames,
    data_file_path,
    describe_mismatch,
    episode_rows_in_data_file,
    newest_episode_rows,
    read_info,
    video_file_path,
    video_window,
)
from app.datasets.repair import (
    COMPACT_AFTER_FILES,
    RepairReport,
    compact_episode_metadata,
    repair_dataset,
    small_trailing_episode_files,
)
from app.datasets.storage import PeriodicWriteback, atomic_write_json, fsync_dir, fsync_file, writeback_supported
from app.datasets.video import decode_frames_at, packet_count

logger = logging.getLogger(__name__)


# Encoder presets used when the caller gives none. x264 "veryfast" costs 4.2 ms/frame at
# 640x480 on the 2-core target vs 6.0 ms for its default "medium" (files ~30 % larger);
# encoding competes with the control loop. Other codecs keep lerobot's defaults.
DEFAULT_PRESETS = {"h264": "veryfast", "hevc": "veryfast"}

# Datasets repaired by this process: after that, every save either verifies or rolls back,
# so later writers on the same directory (one per episode is fine) skip the start-up scan.
_REPAIRED_THIS_PROCESS: set[Path] = set()


@dataclass(frozen=True)
class SavedEpisode:
    """An episode that is on disk, committed and verified."""

    root: Path
    episode_index: int
    length: int
    tasks: tuple[str, ...]
    video_frames: dict[str, int]
    save_seconds: float


class EpisodeDatasetWriter:
    """Writes episodes to the LeRobot dataset at `root`, one lerobot writer session each.

    Usage: ``open()`` -> ``add_frame(frame)`` per tick -> ``save()`` or ``discard()``; repeat.
    The first ``open()`` creates the dataset, or repairs and resumes an existing one after
    checking that fps, features and robot type agree.

    Video: streaming encoding (frames are encoded while recording, so ``save()`` does not
    encode). lerobot 0.6.1 silently drops a frame when a camera's encoder queue stays full for
    0.1 s, which leaves the MP4 shorter than the parquet; ``add_frame`` therefore waits for
    queue room instead (whoever calls add_frame is slowed down rather than the episode corrupted).
    Or, with ``open(encoded_videos=...)``, the episode's videos come as files already encoded
    (:meth:`encoded_video_path`) and frames carry no images; ``save()`` checks each file holds one
    frame per row and takes its stats from a sample of its frames.

    Parameters: `fps`, `features` (see app.features), `robot_type` — checked against an
    existing dataset; `repo_id` only names the dataset (nothing is uploaded); `vcodec` (any
    lerobot RGBEncoderConfig codec), `crf`, `preset` (None: DEFAULT_PRESETS), `gop` (keyframe
    interval: lerobot's 2 keeps random access fast for training; 1, all-intra, lets a copy of
    some frames copy their packets, as the recorder configures it), `encoder_threads` per
    camera, `encoder_queue_maxsize` frames buffered per camera (default 10 s worth).
    One thread uses a writer; one writer per dataset directory at a time.
    """

    def __init__(
        self,
        root: str | Path,
        *,
        fps: int,
        features: dict,
        robot_type: str = ROBOT_TYPE,
        repo_id: str | None = None,
        vcodec: str = "h264",
        crf: int | None = 30,
        preset: str | int | None = None,
        gop: int = 2,
        encoder_threads: int | None = 2,
        encoder_queue_maxsize: int | None = None,
    ):
        if int(fps) != fps or fps <= 0:
            raise ValueError(f"fps must be a positive integer, got {fps!r}")
        self.root = Path(root)
        self.fps = int(fps)
        self.features = user_features(features)
        self.robot_type = robot_type
        self.repo_id = repo_id or f"local/{self.root.parent.name or 'dataset'}_{self.root.name}"
        self.vcodec = vcodec
        self.crf = crf
        self.preset = preset
        self.gop = gop
        self.encoder_threads = encoder_threads
        # Ten seconds of frames per camera: bursts are absorbed; beyond that add_frame waits.
        self.encoder_queue_maxsize = encoder_queue_maxsize or 10 * self.fps
        self._ds = None
        self._episode_index: int | None = None
        self._frames = 0
        self._encoded_videos: dict | None = None
        self._writeback: PeriodicWriteback | None = None  # the open episode's videos, while lerobot encodes them
        self.last_repair: RepairReport | None = None

    # state

    @property
    def is_open(self) -> bool:
        return self._ds is not None

    @property
    def episode_index(self) -> int | None:
        """Index the episode being recorded will get (None when no session is open)."""
        return self._episode_index

    # lifecycle

    @property
    def video_feature_keys(self) -> list[str]:
        return video_keys(self.features)

    def open(self, *, encoded_videos: dict | None = None) -> int:
        """Start a writer session for one episode; returns that episode's index.

        `encoded_videos`: the episode's videos will be given as encoded files rather than frames,
        encoded as this says (the ``video.*`` entries lerobot keeps for a video feature in
        info.json: codec, pix_fmt, g, crf...; lerobot records them for the dataset's first episode).
        """
        if self._ds is not None:
            raise RuntimeError("a session is already open: save() or discard() it first")
        self._encoded_videos = dict(encoded_videos) if encoded_videos is not None else None
        try:
            key = self.root.resolve()
            if key not in _REPAIRED_THIS_PROCESS:
                self.last_repair = repair_dataset(self.root)
                _REPAIRED_THIS_PROCESS.add(key)
            if (self.root / INFO_PATH).exists():
                self._check_compatible(read_info(self.root))
                small_tail = small_trailing_episode_files(self.root)
                if len(small_tail) > COMPACT_AFTER_FILES:
                    compact_episode_metadata(self.root, small_tail)
                self._ds = self._resume()
            else:
                self._ds = self._create()
                atomic_write_json(self.root / INFO_BACKUP_PATH, read_info(self.root))
        except OSError as exc:
            self._ds = None
            if is_disk_full(exc):
                raise DiskFullError(f"disk full while opening dataset {self.root}: {exc}") from exc
            raise
        self._episode_index = self._ds.meta.total_episodes
        self._frames = 0
        return self._episode_index

    def _create(self) -> lerobot_api.WriterSession:
        self.root.parent.mkdir(parents=True, exist_ok=True)
        meta = lerobot_api.create_metadata(
            repo_id=self.repo_id, fps=self.fps, robot_type=self.robot_type, root=self.root,
            features={k: {**v, "shape": tuple(v["shape"])} for k, v in self.features.items()})
        return self._session(meta)

    def _resume(self) -> lerobot_api.WriterSession:
        return self._session(lerobot_api.append_only_metadata(self.repo_id, self.root, newest_episode_rows))

    def _session(self, meta) -> lerobot_api.WriterSession:
        preset = self.preset if self.preset is not None else DEFAULT_PRESETS.get(self.vcodec)
        encoder = lerobot_api.rgb_encoder_config(vcodec=self.vcodec, crf=self.crf, preset=preset, gop=self.gop)
        depth = lerobot_api.depth_encoder_config(gop=self.gop) if depth_keys(self.features) else None
        if self._encoded_videos is None:
            return lerobot_api.open_writer(meta, encoder_config=encoder, encoder_threads=self.encoder_threads,
                                           queue_maxsize=self.encoder_queue_maxsize, depth_config=depth)
        described = lerobot_api.encoder_config_of_video(self._encoded_videos, fallback=encoder)
        return lerobot_api.open_writer(meta, encoder_config=described, encoder_threads=self.encoder_threads,
                                       queue_maxsize=self.encoder_queue_maxsize,
                                       encoded_video_keys=self.video_feature_keys)

    def _encoded_video_files(self) -> lerobot_api.EncodedVideoFiles:
        files = self._ds.encoded_videos if self._ds is not None else None
        if files is None:
            raise RuntimeError("no session taking encoded videos: open(encoded_videos=...) first")
        return files

    def encoded_video_path(self, key: str) -> Path:
        """Where the open episode's encoded video of camera `key` goes (a session opened with
        ``encoded_videos``): the file must be there, one frame per added row, when save() runs."""
        return self._encoded_video_files().path(key)

    def set_encoded_video_stats(self, key: str, stats: dict | None) -> None:
        """The image stats of the open episode's encoded video of camera `key` (see
        lerobot_api.ImageStats), when the caller has them: save() then decodes nothing of that video."""
        self._encoded_video_files().set_stats(key, stats)

    def _check_compatible(self, info: dict) -> None:
        problems = describe_mismatch(info, fps=self.fps, features=self.features, robot_type=self.robot_type)
        if problems:
            raise DatasetMismatchError(
                f"dataset {self.root} was recorded differently; " + "; ".join(problems)
                + ". Record into a new dataset directory, or use the settings it was recorded with."
            )

    def add_frame(self, frame: dict) -> None:
        """Append one tick: every feature plus "task" (str); no timestamp/frame_index. In a session
        taking encoded videos, the frame has no video features."""
        if self._ds is None:
            raise RuntimeError("no open session: call open() first")
        frame = dict(frame)  # lerobot pops "task" from the dict it is given
        if self._ds.encoded_videos is not None:
            given = [k for k in self.video_feature_keys if k in frame]
            if given:
                raise ValueError(f"this session takes its videos as encoded files; the frame has images {given}")
            frame.update(self._image_placeholders())
        self._wait_for_encoder_room()
        try:
            self._ds.add_frame(frame)
        except (OSError, RuntimeError) as exc:
            if is_disk_full(exc):
                raise DiskFullError(
                    f"disk full while recording episode {self._episode_index} of {self.root}: {exc}. "
                    "discard() this episode and free disk space."
                ) from exc
            raise
        if self._frames == 0:
            self._ds.name_encoder_threads()
            if self._ds.encoded_videos is None and writeback_supported():
                self._writeback = PeriodicWriteback(self._ds.encoding_video_paths).start()
        self._frames += 1

    def add_frames(self, columns: dict[str, np.ndarray], task: str) -> None:
        """Append rows given as columns in one step: each feature (no timestamp/frame_index, no video)
        as an array of rows x its shape, of its dtype. For a session taking encoded videos, whose rows
        are all known at once (the standardized copy); the result is that of add_frame per row."""
        if self._ds is None:
            raise RuntimeError("no open session: call open() first")
        if self._ds.encoded_videos is None:
            raise RuntimeError("add_frames is for sessions that take their videos as encoded files")
        counts = {len(v) for v in columns.values()}
        if len(counts) != 1:
            raise ValueError(f"columns of different lengths: { {k: len(v) for k, v in columns.items()} }")
        count = counts.pop()
        if count == 0:
            return
        first = {k: v[0] for k, v in columns.items()}
        first["task"] = task
        first.update(self._image_placeholders())
        self._ds.add_frames(first, {k: v[1:] for k, v in columns.items()}, count)
        self._frames += count

    def _image_placeholders(self) -> dict:
        """Zero-cost images of each camera's shape: what lerobot's frame check wants in place of
        the images of an episode whose videos are files (its encoder stand-in ignores them)."""
        return {k: np.broadcast_to(np.zeros((), np.uint8), tuple(self.features[k]["shape"]))
                for k in self.video_feature_keys}

    def _wait_for_encoder_room(self) -> None:
        """Back-pressure: lerobot drops a frame when a camera's queue stays full for 0.1 s, so wait
        for room instead (unless an encoder thread died: lerobot raises its error on the next feed)."""
        while True:
            backlog = self._ds.encoder_backlog()
            if any(not alive for _queued, _size, alive in backlog):
                return
            if all(queued < max(1, size - 1) for queued, size, _alive in backlog):
                return
            time.sleep(0.002)

    def save(self) -> SavedEpisode:
        """Commit the episode (save_episode + finalize) and verify it; returns what was saved.

        Raises DiskFullError or DatasetIntegrityError after rolling the episode back, so the
        dataset is left exactly as before ``open()``.
        """
        if self._ds is None:
            raise RuntimeError("no open session: call open() first")
        if self._frames == 0:
            raise ValueError("the episode has no frames; discard() it instead")
        dropped = self._ds.dropped_frames()
        if dropped:
            self.discard()
            raise DatasetIntegrityError(
                f"episode {self._episode_index} of {self.root} was not saved: the video encoder dropped "
                f"frames {dropped}, so videos would be shorter than the data"
            )
        ds, index, length = self._ds, self._episode_index, self._frames
        start = time.perf_counter()
        self._stop_writeback()
        if ds.encoded_videos is not None:
            try:
                self._check_encoded_videos(ds.encoded_videos, index, length)
            except BaseException:
                self.discard()
                raise
        failure: BaseException | None = None
        try:
            ds.save_episode()
        except BaseException as exc:
            failure = exc
        finally:
            try:
                ds.finalize()
            except BaseException as exc:
                failure = failure or exc
            self._ds = None
            self._episode_index = None
            self._frames = 0
        if failure is not None:
            self._roll_back(index)
            if is_disk_full(failure):
                raise DiskFullError(
                    f"disk full while saving episode {index} to {self.root}; the episode was rolled back "
                    f"and the {index} earlier episode(s) are intact. Free disk space before recording again."
                ) from failure
            raise failure
        try:
            row = self._saved_row(ds, index)
            video_frames = self._verify(row, index, length)
            self._make_durable(row)
        except DatasetIntegrityError:
            self._roll_back(index)
            raise
        except OSError as exc:
            self._roll_back(index)
            if is_disk_full(exc):
                raise DiskFullError(f"disk full while saving episode {index} to {self.root}: {exc}") from exc
            raise
        return SavedEpisode(
            self.root, index, length, tuple(row["tasks"]), video_frames, time.perf_counter() - start
        )

    def _check_encoded_videos(self, files: lerobot_api.EncodedVideoFiles, index: int, length: int) -> None:
        """Each camera's file is there with one frame per row; its stats, unless given, from a sample of
        its frames (lerobot's image-stats sampling rule: ~100 frames for an episode of a few hundred).
        The cameras' samples are decoded at once, one thread each (PyAV decodes without the GIL)."""
        paths = {}
        for key in files.video_keys:
            path = files.path(key)
            if not path.is_file():
                raise DatasetIntegrityError(f"episode {index} of {self.root} was not saved: no encoded video for {key}")
            frames = packet_count(path)
            if frames != length:
                raise DatasetIntegrityError(f"episode {index} of {self.root} was not saved: the encoded {key} video "
                                            f"holds {frames} frames, the episode has {length} rows")
            if not files.has_stats(key):
                paths[key] = path
        if not paths:
            return
        sample = lerobot_api.stats_sample_positions(length)

        def stats_of(path: Path) -> dict | None:
            return lerobot_api.image_stats(decode_frames_at(path, sample), length)

        with ThreadPoolExecutor(max_workers=max(1, len(paths)), thread_name_prefix="video-stats") as pool:
            for key, stats in zip(paths, pool.map(stats_of, paths.values())):
                files.set_stats(key, stats)

    def _roll_back(self, episode_index: int) -> None:
        try:
            self.last_repair = repair_dataset(self.root, keep_episodes=episode_index)
        except Exception:
            logger.exception("rolling back episode %s of %s failed; start-up repair will retry", episode_index, self.root)

    def _saved_row(self, ds, episode_index: int) -> dict:
        """The episode's metadata row, read back from the file this session wrote.

        Only that file is read, so save() does not slow down as the dataset grows.
        """
        latest = ds.latest_episode

        def first(value):
            return value[0] if isinstance(value, list) else value

        try:
            path = self.root / EPISODES_DIR / "chunk-{:03d}/file-{:03d}.parquet".format(
                first(latest["meta/episodes/chunk_index"]), first(latest["meta/episodes/file_index"])
            )
        except KeyError:
            raise DatasetIntegrityError(f"episode {episode_index} of {self.root} was not committed") from None
        try:
            columns = [c for c in pq.read_schema(path).names if not c.startswith("stats/")]
            rows = pq.read_table(path, columns=columns).to_pylist()
        except Exception as exc:
            raise DatasetIntegrityError(
                f"episode {episode_index} of {self.root}: its metadata file {path.relative_to(self.root)} "
                f"is unreadable ({exc})"
            ) from exc
        for row in rows:
            if row["episode_index"] == episode_index:
                row["_meta_file"] = path
                return row
        raise DatasetIntegrityError(f"episode {episode_index} is missing from {path.relative_to(self.root)}")

    def _verify(self, row: dict, episode_index: int, length: int) -> dict[str, int]:
        info = read_info(self.root)
        problems = []
        if info["total_episodes"] != episode_index + 1:
            problems.append(f"info.json counts {info['total_episodes']} episodes, expected {episode_index + 1}")
        if row["length"] != length:
            problems.append(f"metadata length {row['length']} != {length} frames recorded")
        data_rows = episode_rows_in_data_file(data_file_path(self.root, info, row), episode_index)
        if data_rows != length:
            problems.append(f"data file holds {data_rows} rows != {length} frames recorded")
        video_frames = {}
        for key in video_keys(info["features"]):
            from_s, to_s = video_window(row, key)
            n = count_video_frames(video_file_path(self.root, info, row, key), from_s, to_s, info["fps"])
            video_frames[key] = n
            if n != length:
                problems.append(f"{key} video has {n} frames in [{from_s:.3f}, {to_s:.3f}) s != {length} rows")
        if problems:
            raise DatasetIntegrityError(
                f"episode {episode_index} of {self.root} failed verification and was rolled back: "
                + "; ".join(problems)
            )
        return video_frames

    def _make_durable(self, row: dict) -> None:
        """fsync the episode's files so a power cut after save() cannot lose it."""
        info = read_info(self.root)
        paths = [row["_meta_file"], data_file_path(self.root, info, row)]
        paths += [video_file_path(self.root, info, row, k) for k in video_keys(info["features"])]
        paths += [self.root / p for p in (INFO_PATH, STATS_PATH, TASKS_PATH)]
        for path in paths:
            if path.exists():
                fsync_file(path)
        for d in {p.parent for p in paths}:
            fsync_dir(d)
        atomic_write_json(self.root / INFO_BACKUP_PATH, info)

    def _stop_writeback(self) -> None:
        writeback, self._writeback = self._writeback, None
        if writeback is not None:
            writeback.stop()

    def discard(self) -> None:
        """Throw the episode in progress away; nothing of it stays on disk."""
        self._stop_writeback()
        if self._ds is None:
            return
        ds = self._ds
        self._ds = None
        self._episode_index = None
        self._frames = 0
        try:
            ds.clear_episode_buffer()
        finally:
            ds.finalize()
            for entry in self.root.iterdir():
                if entry.is_dir() and lerobot_api.ENCODER_TEMP_DIR.match(entry.name):
                    shutil.rmtree(entry, ignore_errors=True)

    def close(self) -> None:
        """Discard an unsaved episode, if any. The writer can be opened again afterwards."""
        self.discard()

    def __enter__(self) -> EpisodeDatasetWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


