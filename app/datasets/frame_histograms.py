"""Per-frame pixel histograms of an episode's colour videos, logged while it is recorded.

The standardized copy's image stats are lerobot's sample of the kept frames. Decoding that sample
from the raw videos costs more CPU than the rest of the copy (about 0.35 s of 0.55 s for a 5-minute
episode with two 640x480 cameras); adding up logged histograms costs milliseconds. The histograms
are of the frames as captured, before encoding: what lerobot's streaming encoder computes the raw
dataset's own stats from.

On disk, beside the dataset's own folders::

    <dataset>/.frame_histograms/episode_000007/<video key>.bin   frames x channels x 256 counts, one row per frame
    <dataset>/.frame_histograms/episode_000007/meta.json         written when the episode ends, before its save

A log is a cache, never the only copy of anything: one that is missing, unfinished (no meta.json)
or does not match the committed episode (length, first and last capture times) is ignored, and the
copy decodes its sample instead. The copy worker removes an episode's log once its copy is
committed; repair removes the logs of episodes that were never committed.
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
from pathlib import Path

import numpy as np

from app.datasets import lerobot_api

log = logging.getLogger(__name__)

HISTOGRAMS_DIR = ".frame_histograms"
_META = "meta.json"
_EPISODE_DIR = re.compile(r"episode_(\d{6,})")
_BINS = 256


def episode_log_dir(root: Path, episode_index: int) -> Path:
    return Path(root) / HISTOGRAMS_DIR / f"episode_{episode_index:06d}"


def _count_dtype(pixels_per_frame: int) -> np.dtype:
    return np.dtype("<u2") if pixels_per_frame <= np.iinfo(np.uint16).max else np.dtype("<u4")


class FrameHistogramLog:
    """The log of one episode being recorded: :meth:`add` each frame as it goes to the writer,
    :meth:`finish` before the save, :meth:`discard` when the episode is not saved."""

    def __init__(self, root: Path, episode_index: int, keys: list[str]):
        self.directory = episode_log_dir(root, episode_index)
        shutil.rmtree(self.directory, ignore_errors=True)  # what an earlier attempt at this index left
        self.directory.mkdir(parents=True)
        self._keys = list(keys)
        self._files = {key: open(self.directory / f"{key}.bin", "wb") for key in self._keys}  # noqa: SIM115
        self._layout: dict[str, dict] = {}
        self._dtypes: dict[str, np.dtype] = {}
        self._first_times: np.ndarray | None = None
        self._last_times: np.ndarray | None = None
        self.frames = 0

    def add(self, frame: dict) -> None:
        # Runs in the recorder thread once per frame: the per-frame work is the counting and the write.
        for key, file in self._files.items():
            histogram, pixels = lerobot_api.frame_histogram(frame[key])
            layout = self._layout.get(key)
            if layout is None:
                self._dtypes[key] = _count_dtype(pixels)
                layout = self._layout[key] = {"channels": int(histogram.shape[0]), "pixels_per_frame": pixels,
                                              "dtype": self._dtypes[key].str}
            if histogram.shape[0] != layout["channels"] or pixels != layout["pixels_per_frame"]:
                raise ValueError(f"{key}: frame {self.frames} has another size than the episode's first")
            file.write(histogram.astype(self._dtypes[key]).tobytes())
        times = frame["capture_time_ns"]  # a fresh array each tick: kept by reference, read at finish()
        if self._first_times is None:
            self._first_times = times
        self._last_times = times
        self.frames += 1

    def finish(self) -> None:
        """Close the files and write meta.json (plainly: a log lost to a power cut is only recomputed)."""
        self._close_files()
        meta = {"frames": self.frames, "first_capture_time_ns": _time_row(self._first_times),
                "last_capture_time_ns": _time_row(self._last_times), "videos": self._layout}
        tmp = self.directory / f".{_META}.tmp"
        tmp.write_text(json.dumps(meta), encoding="utf-8")
        os.replace(tmp, self.directory / _META)

    def discard(self) -> None:
        self._close_files()
        shutil.rmtree(self.directory, ignore_errors=True)

    def _close_files(self) -> None:
        for file in self._files.values():
            file.close()


def _time_row(times) -> list[int] | None:
    return None if times is None else [int(t) for t in np.asarray(times).reshape(-1)]


def recorded_histograms(root: Path, episode_index: int, key: str, capture_time_ns: np.ndarray
                        ) -> tuple[np.ndarray, int] | None:
    """The logged histograms of video `key` of committed episode `episode_index` (frames x channels x
    256, memory-mapped) and the pixels each frame counts, or None when there is no finished log that
    matches the episode, whose `capture_time_ns` column (one row per frame) identifies it."""
    directory = episode_log_dir(root, episode_index)
    try:
        meta = json.loads((directory / _META).read_text(encoding="utf-8"))
        layout = meta["videos"][key]
        frames = int(meta["frames"])
        times = np.asarray(capture_time_ns, dtype=np.int64).reshape(len(capture_time_ns), -1)
        if (frames != len(times) or frames == 0 or list(times[0]) != meta["first_capture_time_ns"]
                or list(times[-1]) != meta["last_capture_time_ns"]):
            log.info("the frame histograms of episode %d in %s are of another recording; decoding instead",
                     episode_index, root)
            return None
        shape = (frames, int(layout["channels"]), _BINS)
        dtype = np.dtype(layout["dtype"])
        path = directory / f"{key}.bin"
        if path.stat().st_size != int(np.prod(shape)) * dtype.itemsize:
            return None  # cut short (a full disk) or of another layout
        return np.memmap(path, dtype=dtype, mode="r", shape=shape), int(layout["pixels_per_frame"])
    except (OSError, ValueError, KeyError, TypeError):
        return None  # no log or an unfinished one


def logged_episodes(root: Path) -> list[int]:
    directory = Path(root) / HISTOGRAMS_DIR
    if not directory.is_dir():
        return []
    return sorted(int(m.group(1)) for p in directory.iterdir() if (m := _EPISODE_DIR.fullmatch(p.name)))


def remove_logs(root: Path, *, below: int | None = None, from_: int | None = None) -> list[int]:
    """Remove the logs of episodes with an index below `below` or from `from_` on; returns them.
    The folder itself stays (a recorder may be creating the next log in it): see :func:`remove_empty_folder`."""
    removed = [k for k in logged_episodes(root)
               if (below is not None and k < below) or (from_ is not None and k >= from_)]
    for k in removed:
        shutil.rmtree(episode_log_dir(root, k), ignore_errors=True)
    return removed


def remove_empty_folder(root: Path) -> bool:
    """Remove the logs' folder when it holds nothing (only where nothing records into the dataset)."""
    directory = Path(root) / HISTOGRAMS_DIR
    try:
        directory.rmdir()
        return True
    except OSError:  # missing or not empty
        return False
