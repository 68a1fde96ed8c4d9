"""What ISR did to one saved episode, computed from the two datasets on disk.

The TUI shows it after each save: the end-effector speed of the raw frames over their capture
time with the kept frames marked on it (so one sees ISR thin out pauses and slow stretches), and
the ``isr.metrics.summarize`` figures of all raw frames ("before") and of the kept ones ("after").
Reading and summarizing take a fraction of a second of CPU, so the TUI runs this in a process of
its own: only the paths travel there and the small result back. Everything it needs is on disk —
the ISR parameters come from the copy's own ``meta/isr.json`` — so it works for any daemon the TUI
attaches to, whatever config that daemon was started with.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from dataclasses import fields as dataclass_fields
from pathlib import Path

import numpy as np

from app.datasets.features import EE_POS_KEY, GRIPPER_STATE_COLUMN, SOURCE_FRAME_INDEX_KEY, STATE_KEY
from app.standardize.signals import episode_times, gripper_openness
from isr.metrics import ResampleSummary, summarize
from isr.params import ISRParams


@dataclass(frozen=True)
class IsrPreview:
    episode_index: int
    fps: int
    time_s: np.ndarray  # capture time of each raw frame, from the first
    speed_m_s: np.ndarray  # end-effector speed at each raw frame, averaged over SPEED_WINDOW_S
    kept_indices: np.ndarray  # raw frames the standardized copy kept
    before: ResampleSummary  # every raw frame
    after: ResampleSummary  # the kept frames
    meta: dict = field(default_factory=dict)  # this episode's entry of the copy's meta/isr.json

    @property
    def kept_time_s(self) -> np.ndarray:
        return self.time_s[self.kept_indices]

    @property
    def kept_speed_m_s(self) -> np.ndarray:
        return self.speed_m_s[self.kept_indices]

    @property
    def raw_frames(self) -> int:
        return self.before.n_total

    @property
    def kept_frames(self) -> int:
        return self.after.n_kept


SPEED_WINDOW_S = 0.15  # a short moving mean: tick jitter makes frame-to-frame speeds noisy to look at


def frame_speeds(positions: np.ndarray, times_s: np.ndarray, fps: int) -> np.ndarray:
    """Speed at each frame: central differences over the (possibly uneven) capture times, then a
    centred moving mean over about SPEED_WINDOW_S."""
    if len(positions) < 2 or not np.all(np.diff(times_s) > 0):
        return np.zeros(len(positions))
    speed = np.linalg.norm(np.gradient(positions, times_s, axis=0), axis=1)
    window = max(1, int(round(SPEED_WINDOW_S * fps)) | 1)  # odd, so the mean is centred
    if window == 1 or len(speed) < window:
        return speed
    padded = np.pad(speed, window // 2, mode="edge")
    return np.convolve(padded, np.ones(window) / window, mode="valid")


def build_preview(episode_index: int, positions, times_s, kept_indices, gripper, *, params: ISRParams,
                  fps: int, meta: dict | None = None) -> IsrPreview:
    """The preview of one episode from its raw EE path (m), capture times (s) and kept frame indices."""
    positions = np.asarray(positions, dtype=np.float64)
    times_s = np.asarray(times_s, dtype=np.float64)
    kept = np.sort(np.asarray(kept_indices, dtype=np.int64))
    everything = np.arange(len(positions))
    before = summarize(positions, times_s, everything, gripper, params=params)
    after = summarize(positions, times_s, kept, gripper, params=params)
    return IsrPreview(episode_index=episode_index, fps=fps, time_s=times_s,
                      speed_m_s=frame_speeds(positions, times_s, fps), kept_indices=kept, before=before, after=after,
                      meta=dict(meta or {}))


def params_from_meta(meta: dict) -> ISRParams:
    """The ISR parameters an episode's copy was written with (its entry of ``meta/isr.json``)."""
    stored = meta.get("params") or {}
    known = {f.name for f in dataclass_fields(ISRParams)}
    return ISRParams(**{k: v for k, v in stored.items() if k in known})


def load_preview(raw_dir: str | Path, isr_dir: str | Path, episode_index: int, *,
                 gripper_max_m: float) -> IsrPreview:
    """Reads episode ``episode_index`` from both datasets (its standardized copy must be finished)."""
    from app.datasets.reader import read_episode
    from app.standardize.copy import read_isr_meta

    raw = read_episode(raw_dir, episode_index)
    copy = read_episode(isr_dir, episode_index)
    positions = np.asarray(raw.columns[EE_POS_KEY], dtype=np.float64)
    gripper = gripper_openness(raw.columns, STATE_KEY, GRIPPER_STATE_COLUMN, raw.length, gripper_max_m)
    kept = np.asarray(copy.columns[SOURCE_FRAME_INDEX_KEY]).reshape(-1)
    meta = read_isr_meta(isr_dir)["episodes"].get(str(episode_index), {})
    times_s, _source = episode_times(raw.columns, raw.length, raw.fps)
    return build_preview(episode_index, positions, times_s, kept,
                         gripper, params=params_from_meta(meta), fps=raw.fps, meta=meta)
