"""The ISR-standardized copy of a raw LeRobot dataset, built from the raw dataset on disk.

The copy keeps a subset of the raw frames, re-timed by LeRobot to ``frame_index / fps``;
``source_frame_index`` and the raw ``capture_time_ns`` keep the link to the original. Per-episode
figures go to ``meta/isr.json`` beside LeRobot's own metadata.

Video, chosen per episode and recorded in meta/isr.json as ``"video"``: ``"remux"`` when every frame
of the episode's raw videos is a keyframe (the recorder's ``gop = 1``): the kept frames' compressed
packets are copied into the copy's own video files, so nothing is decoded or encoded and the pixels
are the raw copy's; otherwise ``"reencode"``: the kept frames are decoded and encoded again (a
second lossy generation), with the reason in ``"video_reason"``.

Crash safety comes from :mod:`app.datasets`: each copy is one writer session, and what is still to
do is derived from disk (raw episodes not yet committed in the copy), not from a journal.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.datasets import lerobot_api
from app.datasets.errors import DatasetError, DatasetIntegrityError
from app.datasets.features import CAPTURE_TIME_KEY, SOURCE_FRAME_INDEX_KEY, depth_keys, isr_features, user_features
from app.datasets.frame_histograms import recorded_histograms
from app.datasets.layout import committed_episodes, read_info
from app.datasets.reader import EpisodeData, read_episode
from app.datasets.repair import repair_dataset
from app.datasets.storage import atomic_write_json
from app.datasets.video import NotAllIntraError, copy_frame_packets, frame_packet
from app.datasets.writer import EpisodeDatasetWriter, SavedEpisode
from app.standardize.errors import StandardizeOrderError
from app.standardize.selectors import Selector, _jsonable, validated_indices

logger = logging.getLogger(__name__)


ISR_META_PATH = "meta/isr.json"
ISR_META_VERSION = 1

# How the copy's videos are made ("video" of an episode in meta/isr.json), and what callers may ask for.
REMUX = "remux"
REENCODE = "reencode"
# Where a remuxed episode's image stats come from ("image_stats" in meta/isr.json): the histograms
# logged of the frames as recorded, or the kept frames decoded from the copied packets.
RECORDED_FRAMES = "recorded frames"
DECODED_FRAMES = "decoded frames"
VIDEO_CHOICES = ("auto", REENCODE)  # auto: remux where the raw videos allow it

# ── writing the copy ────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class StandardizedEpisode:
    """One standardized copy: kept/total frames, the kept source indices and the selector's figures."""

    episode_index: int
    kept: int
    total: int
    indices: np.ndarray
    info: dict
    saved: SavedEpisode | None
    seconds: float


def _frame_value(array: np.ndarray, i: int, feature: dict) -> np.ndarray:
    return np.asarray(array[i], dtype=feature["dtype"]).reshape(tuple(feature["shape"]))


def _isr_writer(raw_info: dict, isr_dir: Path, vcodec: str, **writer_kwargs) -> EpisodeDatasetWriter:
    # Decoding outruns encoding, so the encoder queue would fill to its maximum: keep it at one
    # second of frames (the writer waits for room, so nothing is dropped) to bound memory.
    writer_kwargs.setdefault("encoder_queue_maxsize", raw_info["fps"])
    return EpisodeDatasetWriter(
        isr_dir,
        fps=raw_info["fps"],
        features=isr_features(user_features(raw_info["features"])),
        robot_type=raw_info.get("robot_type"),
        vcodec=vcodec,
        **writer_kwargs,
    )


def standardize_episode(
    raw_dir: str | Path,
    isr_dir: str | Path,
    episode_index: int,
    selector: Selector,
    *,
    vcodec: str = "h264",
    progress: Callable[[int, int], None] | None = None,
    writer_kwargs: dict | None = None,
    copy_as: int | None = None,
    video: str = "auto",
) -> StandardizedEpisode:
    """Write the frames `selector` keeps of raw episode `episode_index` to the copy at `isr_dir`.

    The copy's episode gets the same index (it must be the copy's next one) and task; every
    feature of a kept frame comes from the same raw row, images from the same source frame.
    `copy_as` gives the copy another index instead (e.g. 0 in a one-episode staging dataset
    that is appended to the real copy later). `progress(frames_done, total)` is called as raw
    frames are copied. `video`: "auto" copies the kept frames' packets when the raw videos are
    all-intra and re-encodes otherwise; "reencode" always re-encodes (with `vcodec`).
    """
    if video not in VIDEO_CHOICES:
        raise ValueError(f"video must be one of {', '.join(VIDEO_CHOICES)}, got {video!r}")
    copy_index = episode_index if copy_as is None else copy_as
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    start = time.perf_counter()
    episode = read_episode(raw_dir, episode_index)
    selection = selector(episode)
    indices = validated_indices(selection.indices, episode.length)
    info = _jsonable(dict(selection.info))

    raw_info = read_info(raw_dir)
    writer = _isr_writer(raw_info, isr_dir, vcodec, **(writer_kwargs or {}))
    saved = None
    try:
        if video == "auto":
            try:
                _open_in_order(writer, copy_index, isr_dir, episode_index,
                               encoded_videos=_remuxed_video_info(raw_info, episode.video_keys))
                saved = _copy_packets(episode, indices, writer, progress, info)
                info["video"] = REMUX
            except NotAllIntraError as exc:
                writer.discard()
                info["video_reason"] = str(exc)
        else:
            info["video_reason"] = "re-encoding was asked for"
        if saved is None:
            depth = depth_keys(raw_info["features"])
            if depth:
                # Re-encoding would decode lerobot's quantized depth as colour: not supported.
                raise DatasetError(
                    f"episode {episode_index} of {raw_dir}: its depth videos ({', '.join(depth)}) can only be "
                    f"copied packet by packet, and they are not all-intra ({info.get('video_reason')}); record "
                    "with [dataset] gop = 1")
            _open_in_order(writer, copy_index, isr_dir, episode_index)
            saved = _copy_frames(episode, indices, writer, progress)
            info["video"] = REENCODE
    finally:
        if writer.is_open:
            writer.discard()

    _record_isr_meta(isr_dir, raw_dir, copy_index, len(indices), episode.length, info)
    return StandardizedEpisode(
        episode_index, len(indices), episode.length, indices, info, saved, time.perf_counter() - start
    )


def _open_in_order(writer: EpisodeDatasetWriter, copy_index: int, isr_dir: Path, episode_index: int,
                   **open_kwargs) -> None:
    next_index = writer.open(**open_kwargs)
    if next_index != copy_index:
        raise StandardizeOrderError(
            f"{isr_dir} has {next_index} episode(s); raw episode {episode_index} can only be copied as "
            f"episode {next_index}. Copy episodes in order (complete_pending does)."
        )


def _remuxed_video_info(raw_info: dict, video_keys: list[str]) -> dict:
    """How the copy's videos are encoded when their packets are the raw ones: as the raw videos, each
    frame a keyframe (lerobot records the ``video.*`` entries in info.json)."""
    source = (raw_info["features"][video_keys[0]].get("info") or {}) if video_keys else {}
    return {**{k: v for k, v in source.items() if k.startswith("video.")}, "video.g": 1}


def _scalar_frame(episode: EpisodeData, i: int, scalar_keys: list[str], features: dict) -> dict:
    frame = {k: _frame_value(episode.columns[k], i, features[k]) for k in scalar_keys}
    frame[SOURCE_FRAME_INDEX_KEY] = np.array([i], dtype=np.int64)
    frame["task"] = episode.task
    return frame


def _kept_columns(episode: EpisodeData, indices: np.ndarray, scalar_keys: list[str], features: dict) -> dict:
    """The kept rows of every non-video feature, each as rows x the feature's shape (as _scalar_frame
    gives one row), and the source row indices."""
    columns = {k: np.asarray(episode.columns[k][indices], dtype=features[k]["dtype"]).reshape(
        len(indices), *tuple(features[k]["shape"])) for k in scalar_keys}
    columns[SOURCE_FRAME_INDEX_KEY] = np.asarray(indices, dtype=np.int64).reshape(len(indices), 1)
    return columns


def _copy_packets(episode: EpisodeData, indices: np.ndarray, writer: EpisodeDatasetWriter, progress,
                  info: dict) -> SavedEpisode:
    """The kept frames' compressed packets copied into the writer's video files, each camera in a
    thread of its own while the rows are added (PyAV reads, writes and decodes without the GIL); each
    camera's image stats from lerobot's sample of the kept frames: from the histograms the recorder
    logged of them where there is a log of the episode, else decoded from their packets on the way
    (``info["image_stats"]`` says which). NotAllIntraError (before anything is committed) when a raw
    frame is not a keyframe."""
    sample = lerobot_api.stats_sample_positions(len(indices))
    keys = episode.video_keys
    capture_times = episode.columns.get(CAPTURE_TIME_KEY)
    logged = {key: recorded_histograms(episode.root, episode.episode_index, key, capture_times)
              if capture_times is not None else None for key in keys}

    def copy_camera(key: str) -> tuple[int, dict | None]:
        path, from_s, to_s = episode.video_files[key]
        stats = lerobot_api.ImageStats()
        if logged[key] is not None:
            counts, pixels_per_frame = logged[key]
            stats.add_histograms(counts[indices[sample]], pixels_per_frame)
        written = copy_frame_packets(path, from_s, to_s, episode.fps, indices, writer.encoded_video_path(key),
                                     window_frames=episode.length, decode=() if logged[key] is not None else sample,
                                     on_frame=stats.add)
        return written, stats.result(len(indices))

    features = user_features(episode.features)
    scalar_keys = [k for k, ft in features.items() if ft["dtype"] != "video"]
    with ThreadPoolExecutor(max_workers=max(1, len(keys)), thread_name_prefix="packet-copy") as pool:
        copies = {key: pool.submit(copy_camera, key) for key in keys}
        writer.add_frames(_kept_columns(episode, indices, scalar_keys, features), episode.task)
        for n, (key, copied) in enumerate(copies.items()):
            try:
                written, stats = copied.result()
            except NotAllIntraError as exc:
                raise NotAllIntraError(f"{key}: {exc}") from None
            if written != len(indices):
                raise DatasetIntegrityError(f"{key} of episode {episode.episode_index} in {episode.root}: copied "
                                            f"{written} frames, {len(indices)} are kept")
            writer.set_encoded_video_stats(key, stats)
            if progress is not None:
                progress(episode.length * (n + 1) // len(keys), episode.length)
    saved = writer.save()
    info["image_stats"] = RECORDED_FRAMES if keys and all(logged.values()) else DECODED_FRAMES
    return saved


def _copy_frames(episode: EpisodeData, indices: np.ndarray, writer: EpisodeDatasetWriter, progress) -> SavedEpisode:
    features = user_features(episode.features)
    scalar_keys = [k for k, ft in features.items() if ft["dtype"] != "video"]
    video_keys = episode.video_keys
    streams = [episode.frames(k) for k in video_keys]
    keep = np.zeros(episode.length, dtype=bool)
    keep[indices] = True
    last_kept = int(indices[-1])
    try:
        for i in range(last_kept + 1):  # frames after the last kept one need no decoding
            images = [next(s) for s in streams]
            if keep[i]:
                frame = _scalar_frame(episode, i, scalar_keys, features)
                frame.update(zip(video_keys, images, strict=True))
                writer.add_frame(frame)
            if progress is not None:
                progress(i + 1, episode.length)
    finally:
        for s in streams:
            s.close()  # closes the video files now rather than at garbage collection
    return writer.save()


# ── meta/isr.json ───────────────────────────────────────────────────────────────────────


def record_isr_meta(isr_dir: str | Path, raw_dir: str | Path, episode_index: int, kept: int, total: int,
                    info: dict) -> None:
    """Record one copied episode's figures in the copy's meta/isr.json (atomically)."""
    _record_isr_meta(Path(isr_dir), Path(raw_dir), episode_index, kept, total, _jsonable(dict(info)))


def read_isr_meta(isr_dir: str | Path) -> dict:
    path = Path(isr_dir) / ISR_META_PATH
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        return {"version": ISR_META_VERSION, "source": None, "episodes": {}}
    except ValueError as exc:  # written atomically, so this means someone edited it
        raise DatasetError(f"{path} is not valid JSON: {exc}") from exc
    meta.setdefault("episodes", {})
    return meta


def _source_ref(isr_dir: Path, raw_dir: Path) -> str:
    try:
        return os.path.relpath(raw_dir.resolve(), isr_dir.resolve())
    except ValueError:  # different drives
        return str(raw_dir.resolve())


def _record_isr_meta(isr_dir: Path, raw_dir: Path, episode_index: int, kept: int, total: int, info: dict) -> None:
    meta = read_isr_meta(isr_dir)
    meta["version"] = ISR_META_VERSION
    meta["source"] = _source_ref(isr_dir, raw_dir)
    entry = {"kept": kept, "total": total, "kept_ratio": kept / total if total else 0.0}
    entry.update({k: v for k, v in info.items() if k not in entry})
    meta["episodes"][str(episode_index)] = entry
    meta["episodes"] = dict(sorted(meta["episodes"].items(), key=lambda kv: int(kv[0])))
    atomic_write_json(isr_dir / ISR_META_PATH, meta)


# ── catching up after a crash ───────────────────────────────────────────────────────────


def pending_episodes(raw_dir: str | Path, isr_dir: str | Path) -> list[int]:
    """Raw episodes that have no standardized copy yet, in the order they must be written."""
    raw = len(committed_episodes(Path(raw_dir))) if Path(raw_dir).exists() else 0
    done = len(committed_episodes(Path(isr_dir))) if Path(isr_dir).exists() else 0
    if done > raw:
        logger.warning("%s has %d episodes but its source %s only %d", isr_dir, done, raw_dir, raw)
    return list(range(done, raw))


def _source_indices(copy: EpisodeData) -> np.ndarray:
    return np.asarray(copy.columns[SOURCE_FRAME_INDEX_KEY]).reshape(-1).astype(np.int64)


def _video_method_on_disk(raw: EpisodeData, copy: EpisodeData, source: np.ndarray) -> str | None:
    """How a finished copy's videos were made, from the files: remux when its first frame is byte for
    byte the raw packet of its source frame (an encoder never reproduces a packet)."""
    if not copy.video_keys or len(source) == 0:
        return None
    key = copy.video_keys[0]
    copied = frame_packet(*copy.video_files[key], copy.fps, 0)
    original = frame_packet(*raw.video_files[key], raw.fps, int(source[0]))
    return REMUX if copied is not None and copied == original else REENCODE


def _fix_isr_meta(raw_dir: Path, isr_dir: Path, selector: Selector) -> list[int]:
    """Make meta/isr.json describe exactly the copy's finished episodes; returns those recomputed.

    Entries go missing when a crash falls between saving a copy and recording its figures;
    entries become stale when repair rolled a copy back.
    """
    if not (isr_dir / "meta" / "info.json").exists():
        return []
    done = len(committed_episodes(isr_dir))
    meta = read_isr_meta(isr_dir)
    stale = [k for k in meta["episodes"] if int(k) >= done]
    if stale:
        for k in stale:
            del meta["episodes"][k]
        atomic_write_json(isr_dir / ISR_META_PATH, meta)
    recomputed = []
    for episode_index in range(done):
        if str(episode_index) in meta["episodes"]:
            continue
        copy = read_episode(isr_dir, episode_index)
        stored = _source_indices(copy)
        raw_episode = read_episode(raw_dir, episode_index)
        selection = selector(raw_episode)
        info = _jsonable(dict(selection.info))
        if not np.array_equal(np.asarray(selection.indices, dtype=np.int64), stored):
            info = {"note": "the selector now keeps other frames than the stored copy; kept/total are from disk"}
        method = _video_method_on_disk(raw_episode, copy, stored)
        if method is not None:
            info["video"] = method
        info["recomputed"] = True
        _record_isr_meta(isr_dir, raw_dir, episode_index, len(stored), raw_episode.length, info)
        recomputed.append(episode_index)
    return recomputed


def prepare_copy(raw_dir: str | Path, isr_dir: str | Path, selector: Selector) -> None:
    """Repair the copy (what a crash left) and make meta/isr.json match its finished episodes:
    the first half of :func:`complete_pending`, for callers that write the episodes themselves."""
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    if isr_dir.exists():
        repair_dataset(isr_dir)
    _fix_isr_meta(raw_dir, isr_dir, selector)


def complete_pending(
    raw_dir: str | Path,
    isr_dir: str | Path,
    selector: Selector,
    *,
    vcodec: str = "h264",
    progress: Callable[[int, int], None] | None = None,
    writer_kwargs: dict | None = None,
    on_start: Callable[[int], None] | None = None,
    on_episode: Callable[[StandardizedEpisode], None] | None = None,
    video: str = "auto",
    prepare: bool = True,
) -> list[StandardizedEpisode]:
    """Repair the copy, fix meta/isr.json, then standardize every pending raw episode in order.

    `on_start(episode_index)` and `on_episode(result)` report each copy as it begins and ends, for
    progress displays; the list of results is returned at the end. `prepare=False` skips the repair
    and the meta/isr.json check: for a process that has prepared the copy and been its only writer
    since, with every pass since completed without an error (the copy worker between two episodes).
    """
    raw_dir, isr_dir = Path(raw_dir), Path(isr_dir)
    if prepare:
        prepare_copy(raw_dir, isr_dir, selector)
    results = []
    for k in pending_episodes(raw_dir, isr_dir):
        if on_start is not None:
            on_start(k)
        result = standardize_episode(
            raw_dir, isr_dir, k, selector, vcodec=vcodec, progress=progress, writer_kwargs=writer_kwargs,
            video=video,
        )
        results.append(result)
        if on_episode is not None:
            on_episode(result)
    return results
