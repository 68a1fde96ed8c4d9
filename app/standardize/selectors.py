"""Which frames of an episode a standardized copy keeps: selectors (episode -> kept indices + figures)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, is_dataclass
from pathlib import Path

import numpy as np

from app.datasets.features import CAPTURE_TIME_KEY, EE_POS_KEY, GRIPPER_STATE_COLUMN, STATE_KEY
from app.datasets.reader import EpisodeData
from app.standardize.signals import DEFAULT_GRIPPER_MAX_M, episode_times, gripper_openness

# ── selection ───────────────────────────────────────────────────────────────────────────


@dataclass(frozen=True)
class Selection:
    """Frames to keep (sorted unique int64 indices into the episode) and JSON-able figures."""

    indices: np.ndarray
    info: dict = field(default_factory=dict)


Selector = Callable[[EpisodeData], Selection]


def validated_indices(indices, length: int) -> np.ndarray:
    array = np.asarray(indices)
    if array.ndim != 1 or array.size == 0:
        raise ValueError(f"selection must be a non-empty 1-D array of frame indices, got shape {array.shape}")
    if not np.issubdtype(array.dtype, np.integer):
        raise ValueError(f"selection indices must be integers, got dtype {array.dtype}")
    array = array.astype(np.int64)
    if np.any(np.diff(array) <= 0):
        raise ValueError("selection indices must be sorted and unique")
    if array[0] < 0 or array[-1] >= length:
        raise ValueError(f"selection indices must lie in [0, {length}), got {array[0]}..{array[-1]}")
    return array


def _jsonable(value):
    if is_dataclass(value) and not isinstance(value, type):
        return _jsonable(asdict(value))
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    return value


def every_nth_selector(n: int) -> Selector:
    """Time-uniform downsampling (the usual 'keep every n-th frame'), last frame always kept."""
    if n < 1:
        raise ValueError(f"n must be >= 1, got {n}")

    def select(episode: EpisodeData) -> Selection:
        indices = np.arange(0, episode.length, n, dtype=np.int64)
        if indices[-1] != episode.length - 1:
            indices = np.append(indices, episode.length - 1)
        return Selection(indices, {"selector": "every_nth", "n": n})

    return select


def default_isr_selector(
    params=None,
    *,
    keyframes: str | None = "constrained",
    position_key: str = EE_POS_KEY,
    gripper_key: str | None = STATE_KEY,
    gripper_column: int = GRIPPER_STATE_COLUMN,
    gripper_max_m: float = DEFAULT_GRIPPER_MAX_M,
    use_capture_times: bool = True,
) -> IsrSelector:
    """ISR on the end-effector path (`position_key`, metres).

    The gripper signal is the opening in metres (`gripper_key[:, gripper_column]`) divided by
    `gripper_max_m`, so ISR's 0.05 change threshold means 5 % of the full stroke.

    Timestamps: :func:`app.standardize.signals.episode_times` (the recorder's tick times when
    `use_capture_times` and they are usable, else ``frame_index / fps``); the choice is recorded
    per episode.
    """
    import isr

    if params is None:
        params = isr.ISRParams()
    if gripper_max_m <= 0:
        raise ValueError(f"gripper_max_m must be > 0, got {gripper_max_m}")
    return IsrSelector(params, keyframes, position_key, gripper_key, gripper_column, gripper_max_m, use_capture_times)


@dataclass(frozen=True)
class IsrSelector:
    """The selector :func:`default_isr_selector` makes; ``columns_read`` names every column it reads
    (one it reads only when present included), so an :class:`EarlySelector` can tell when two
    episodes give it the same input."""

    params: object
    keyframes: str | None
    position_key: str
    gripper_key: str | None
    gripper_column: int
    gripper_max_m: float
    use_capture_times: bool

    @property
    def columns_read(self) -> frozenset[str]:
        keys = {self.position_key}
        if self.gripper_key is not None:
            keys.add(self.gripper_key)
        if self.use_capture_times:
            keys.add(CAPTURE_TIME_KEY)  # read when present: its absence decides too
        return frozenset(keys)

    def __call__(self, episode: EpisodeData) -> Selection:
        import isr

        positions = np.asarray(episode.columns[self.position_key], dtype=np.float64).reshape(episode.length, -1)
        gripper = None
        if self.gripper_key is not None:
            gripper = gripper_openness(episode.columns, self.gripper_key, self.gripper_column, episode.length,
                                       self.gripper_max_m)
        timestamps, time_source = episode_times(episode.columns, episode.length, episode.fps,
                                                use_capture_times=self.use_capture_times)
        result = isr.resample(positions, timestamps, params=self.params, gripper=gripper, keyframes=self.keyframes)
        info = {
            "selector": "isr",
            "params": _jsonable(self.params),
            "keyframes": self.keyframes,
            "position_key": self.position_key,
            "gripper": (None if self.gripper_key is None
                        else f"{self.gripper_key}[:, {self.gripper_column}] / {self.gripper_max_m}"),
            "timestamps": time_source,
            "cost": float(result.cost),
            "kept_ratio": float(result.kept_ratio),
        }
        forced = getattr(result, "forced_indices", None)
        if forced is not None:
            info["forced_frames"] = int(len(forced))
        return Selection(np.asarray(result.indices, dtype=np.int64), info)


# ── selecting before the commit ─────────────────────────────────────────────────────────


@dataclass(frozen=True)
class _EarlySelection:
    length: int
    fps: int
    columns: dict
    selection: Selection


class EarlySelector:
    """A selector that can also run on an episode's columns handed over before the episode is committed
    (the recorder's copy of them while lerobot writes the raw dataset), so that the work is done by the
    time the copy starts. The committed episode, read from disk, gets that selection only when every
    column the selector reads is the same there (present or absent alike, and equal), with the same
    length and fps: else it is selected again. A selector that does not name the columns it reads
    (``columns_read``) is always run on the committed episode."""

    _KEPT = 4  # selections ahead kept at most (a save that failed leaves one that is never asked for)

    def __init__(self, selector: Selector):
        self._selector = selector
        self._columns_read: frozenset[str] | None = getattr(selector, "columns_read", None)
        self._ahead: dict[int, _EarlySelection] = {}
        self.selected_early: set[int] = set()  # episodes whose committed copy used the early selection

    def select_ahead(self, episode_index: int, fps: int, columns: dict) -> bool:
        """Run the selector on `columns` (as :func:`app.datasets.reader.read_episode` gives them) of
        the episode about to be committed as `episode_index`; False when it cannot be done ahead."""
        if self._columns_read is None or not columns:
            return False
        lengths = {len(v) for v in columns.values()}
        if len(lengths) != 1:
            return False
        read = {k: np.asarray(v) for k, v in columns.items() if k in self._columns_read}
        length = lengths.pop()
        episode = EpisodeData(root=Path(), episode_index=episode_index, length=length, fps=int(fps), tasks=[""],
                              features={}, robot_type=None, columns=read, video_files={})
        try:
            selection = self._selector(episode)
        except Exception:  # noqa: BLE001 - the committed episode is selected as usual
            return False
        self._ahead.pop(episode_index, None)
        self._ahead[episode_index] = _EarlySelection(length, int(fps), read, selection)
        while len(self._ahead) > self._KEPT:
            self._ahead.pop(next(iter(self._ahead)))
        return True

    def __call__(self, episode: EpisodeData) -> Selection:
        early = self._ahead.pop(episode.episode_index, None)
        self.selected_early.discard(episode.episode_index)
        if early is not None and self._same_input(early, episode):
            self.selected_early.add(episode.episode_index)
            return early.selection
        return self._selector(episode)

    def _same_input(self, early: _EarlySelection, episode: EpisodeData) -> bool:
        if (early.length, early.fps) != (episode.length, episode.fps):
            return False
        for key in self._columns_read:
            if (key in early.columns) != (key in episode.columns):
                return False
            if key in early.columns:
                mine, theirs = early.columns[key], np.asarray(episode.columns[key])
                if mine.dtype != theirs.dtype or not np.array_equal(mine, theirs):
                    return False
        return True
