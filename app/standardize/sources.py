"""Where an episode's positions, gripper signal and times come from, for datasets of any origin.

A named end-effector feature (metres), or joint positions through the Piper forward kinematics;
the gripper from a named feature column; times from the recorder's capture times when present.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from app.datasets.features import EE_POS_KEY, STATE_KEY, user_features
from app.datasets.reader import EpisodeData
from app.standardize.errors import MissingFeatureError
from app.standardize.selectors import Selection, default_isr_selector
from app.standardize.signals import DEFAULT_GRIPPER_MAX_M, gripper_openness, isr_params, keyframes_mode

# Columns the offline selector adds to an episode for the ISR selector to read.
_POSITIONS_COLUMN = "_isr_offline.positions"
_GRIPPER_COLUMN = "_isr_offline.gripper"


# ── where positions, gripper and time come from ─────────────────────────────────────────


def parse_slice(text: str) -> tuple[int, int]:
    """'0:6' -> (0, 6): columns start (inclusive) to stop (exclusive)."""
    try:
        start_text, stop_text = text.split(":")
        start, stop = int(start_text), int(stop_text)
    except ValueError:
        raise ValueError(f"a column range looks like START:STOP (e.g. 0:6), got {text!r}") from None
    if not 0 <= start < stop:
        raise ValueError(f"column range {text!r} must satisfy 0 <= START < STOP")
    return start, stop


def parse_feature_column(text: str) -> tuple[str, int | None]:
    """'observation.state:6' -> ('observation.state', 6); 'gripper_pos' -> ('gripper_pos', None)."""
    name, sep, index = text.rpartition(":")
    if not sep:
        return text, None
    try:
        return name, int(index)
    except ValueError:
        raise ValueError(f"expected FEATURE or FEATURE:INDEX, got {text!r}") from None


def _feature_width(feature: dict) -> int:
    return int(np.prod(feature["shape"])) if feature["shape"] else 1


def _available(features: dict) -> str:
    numeric = [k for k, ft in user_features(features).items() if ft["dtype"] not in ("video", "image", "string")]
    return ", ".join(f"{k} {tuple(features[k]['shape'])}" for k in numeric) or "none"


@dataclass(frozen=True)
class PositionSource:
    """End-effector positions (metres) and the gripper signal (0..1) of an episode.

    Either `ee_feature` (its columns `ee_columns`, metres) or `state_feature` columns
    `joint_columns` (six Piper joints; radians, or degrees with `joints_in_degrees`) through
    the Piper forward kinematics (tool-centre point). The gripper is `gripper_feature` column
    `gripper_column` divided by `gripper_max` (its fully-open value), or absent.
    """

    ee_feature: str | None = None
    ee_columns: tuple[int, int] = (0, 3)
    state_feature: str | None = None
    joint_columns: tuple[int, int] = (0, 6)
    joints_in_degrees: bool = False
    gripper_feature: str | None = None
    gripper_column: int = 0
    gripper_max: float = DEFAULT_GRIPPER_MAX_M
    gripper_max_source: str = "the Piper's stroke"  # where gripper_max came from

    @property
    def positions_from_kinematics(self) -> bool:
        return self.ee_feature is None

    def describe_positions(self) -> str:
        if self.ee_feature is not None:
            a, b = self.ee_columns
            return f"{self.ee_feature}[:, {a}:{b}]"
        a, b = self.joint_columns
        unit = "deg" if self.joints_in_degrees else "rad"
        return f"Piper FK (tcp) of {self.state_feature}[:, {a}:{b}] ({unit})"

    def describe_gripper(self) -> str | None:
        if self.gripper_feature is None:
            return None
        return f"{self.gripper_feature}[:, {self.gripper_column}] / {self.gripper_max}"

    def positions(self, episode: EpisodeData) -> np.ndarray:
        if self.ee_feature is not None:
            a, b = self.ee_columns
            values = np.asarray(episode.columns[self.ee_feature], dtype=np.float64).reshape(episode.length, -1)
            return np.ascontiguousarray(values[:, a:b])
        a, b = self.joint_columns
        joints = np.asarray(episode.columns[self.state_feature], dtype=np.float64).reshape(episode.length, -1)[:, a:b]
        if self.joints_in_degrees:
            joints = np.deg2rad(joints)
        return _piper_kinematics().ee_positions(np.ascontiguousarray(joints))

    def gripper(self, episode: EpisodeData) -> np.ndarray | None:
        if self.gripper_feature is None:
            return None
        return gripper_openness(episode.columns, self.gripper_feature, self.gripper_column, episode.length,
                                self.gripper_max)


@lru_cache(maxsize=1)
def _piper_kinematics():
    from isr.kinematics import PiperKinematics

    return PiperKinematics()


def resolve_position_source(
    features: dict,
    *,
    ee_feature: str | None = None,
    ee_columns: tuple[int, int] | None = None,
    state_feature: str | None = None,
    joint_columns: tuple[int, int] | None = None,
    joints_in_degrees: bool = False,
    gripper: str | None = None,
    gripper_max: float | None = None,
    stats: dict | None = None,
    robot_type: str | None = None,
    piper_fk: bool = False,
) -> PositionSource:
    """Check the named features against the dataset's `features` and fill in the defaults.

    Defaults: `observation.ee_pos` if the dataset has it, else Piper FK of `observation.state`
    columns 0:6. Gripper: `gripper` is FEATURE[:INDEX] or "none"; by default the column named
    "gripper" of the state feature (or of observation.state), if there is one.
    Raises MissingFeatureError naming the dataset's numeric features.
    """

    def require(name: str, what: str, min_width: int) -> dict:
        if name not in features:
            raise MissingFeatureError(f"{what} feature {name!r} is not in the dataset; it has: {_available(features)}")
        ft = features[name]
        if ft["dtype"] in ("video", "image", "string"):
            raise MissingFeatureError(f"{what} feature {name!r} is a {ft['dtype']} feature, not numbers")
        if _feature_width(ft) < min_width:
            raise MissingFeatureError(
                f"{what} feature {name!r} has shape {tuple(ft['shape'])}; at least {min_width} column(s) needed"
            )
        return ft

    if ee_feature is not None and state_feature is not None:
        raise ValueError("give either --ee-feature (positions) or --state-feature (joints through FK), not both")
    if gripper_max is not None and not gripper_max > 0:
        raise ValueError(f"--gripper-max must be > 0, got {gripper_max}")
    use_fk = state_feature is not None or (ee_feature is None and EE_POS_KEY not in features)
    source = PositionSource(joints_in_degrees=joints_in_degrees)
    if use_fk:
        asked_for_joints = state_feature is not None  # --state-feature: the joints through FK, knowingly
        state_feature = state_feature or STATE_KEY
        columns = joint_columns or (0, 6)
        if columns[1] - columns[0] != 6:
            raise ValueError(f"--joint-slice must select the six Piper joints, got {columns[0]}:{columns[1]}")
        if state_feature not in features and ee_feature is None and EE_POS_KEY not in features:
            raise MissingFeatureError(
                f"no end-effector positions: the dataset has neither {EE_POS_KEY!r} nor joints in {state_feature!r}; "
                f"name them with --ee-feature or --state-feature/--joint-slice. It has: {_available(features)}"
            )
        require(state_feature, "joint", columns[1])
        if not asked_for_joints and not piper_fk and not is_piper(robot_type):
            raise MissingFeatureError(
                f"the dataset has no end-effector feature ({EE_POS_KEY!r}) and its robot type is {robot_type!r}, not "
                f"a Piper: the Piper's forward kinematics of {state_feature!r} would give wrong positions. Name the "
                "end-effector feature with --ee-feature, or pass --piper-fk if these are Piper joints after all")
        source = replace(source, state_feature=state_feature, joint_columns=columns)
    else:
        ee_feature = ee_feature or EE_POS_KEY
        columns = ee_columns or (0, 3)
        require(ee_feature, "end-effector", columns[1])
        source = replace(source, ee_feature=ee_feature, ee_columns=columns)

    if gripper is not None and gripper.lower() == "none":
        return source
    if gripper is not None:
        name, column = parse_feature_column(gripper)
        ft = require(name, "gripper", 1 if column is None else column + 1)
        if column is None:
            if _feature_width(ft) != 1:
                raise ValueError(f"--gripper {name}: the feature has {_feature_width(ft)} columns; add :INDEX")
            column = 0
        return _with_gripper_scale(replace(source, gripper_feature=name, gripper_column=column), gripper_max, stats)
    for name in (source.state_feature, STATE_KEY):
        names = (features.get(name) or {}).get("names") or []
        if isinstance(names, dict):  # LeRobot v2-style {"motors": [...]}
            names = next(iter(names.values()), [])
        if "gripper" in list(names):
            found = replace(source, gripper_feature=name, gripper_column=list(names).index("gripper"))
            return _with_gripper_scale(found, gripper_max, stats)
    return source


def is_piper(robot_type: str | None) -> bool:
    return robot_type is not None and "piper" in robot_type.lower()


def _stats_range(stats: dict | None, feature: str, column: int) -> tuple[float, float] | None:
    """(min, max) of one column from a dataset's meta/stats.json, if it has them."""
    entry = (stats or {}).get(feature) or {}
    try:
        low = np.asarray(entry["min"], dtype=np.float64).reshape(-1)[column]
        high = np.asarray(entry["max"], dtype=np.float64).reshape(-1)[column]
    except (KeyError, IndexError, TypeError, ValueError):
        return None
    return float(low), float(high)


def _with_gripper_scale(source: PositionSource, gripper_max: float | None, stats: dict | None) -> PositionSource:
    """The gripper's fully-open value: the given one, unless the dataset's own range says that
    would clip its values (then a clear refusal); by default the Piper's stroke (0.07 m) when the
    values fit in it, else the largest value in the dataset's stats (a gripper in 0..1 or percent)."""
    where = f"{source.gripper_feature}[:, {source.gripper_column}]"
    value_range = _stats_range(stats, source.gripper_feature, source.gripper_column)
    if gripper_max is not None:
        if value_range is not None and value_range[1] > gripper_max * (1 + 1e-6):
            raise ValueError(
                f"--gripper-max {gripper_max:g} would clip the gripper signal {where}: the dataset's values reach "
                f"{value_range[1]:g} (meta/stats.json), so every gripper event above {gripper_max:g} would be "
                f"lost. Give --gripper-max {value_range[1]:g} (its fully-open value) or leave it out")
        return replace(source, gripper_max=float(gripper_max), gripper_max_source="--gripper-max")
    if value_range is None or value_range[1] <= DEFAULT_GRIPPER_MAX_M * (1 + 1e-6):
        return replace(source, gripper_max=DEFAULT_GRIPPER_MAX_M, gripper_max_source="the Piper's stroke")
    if value_range[1] <= 0:
        raise ValueError(f"the gripper signal {where} never opens (its largest value is {value_range[1]:g}); "
                         "give --gripper-max or --gripper none")
    return replace(source, gripper_max=value_range[1], gripper_max_source="the dataset's largest value")


@dataclass(frozen=True)
class OfflineSelector:
    """ISR on an episode's positions from `source` (a picklable selector for worker processes)."""

    source: PositionSource
    params: object  # isr.ISRParams
    keyframes: str | None = "constrained"
    use_capture_times: bool = True

    def settings(self) -> dict:
        """What decides the kept frames; a resumed run must use the same."""
        from dataclasses import asdict

        return {
            "params": asdict(self.params),
            "keyframes": self.keyframes,
            "positions": self.source.describe_positions(),
            "positions_from_kinematics": self.source.positions_from_kinematics,
            "gripper_max_source": self.source.gripper_max_source if self.source.gripper_feature else None,
            "gripper": self.source.describe_gripper(),
            "use_capture_times": self.use_capture_times,
        }

    def __call__(self, episode: EpisodeData) -> Selection:
        columns = dict(episode.columns)
        columns[_POSITIONS_COLUMN] = self.source.positions(episode)
        gripper = self.source.gripper(episode)
        if gripper is not None:
            columns[_GRIPPER_COLUMN] = gripper[:, None]
        select = default_isr_selector(
            self.params,
            keyframes=self.keyframes,
            position_key=_POSITIONS_COLUMN,
            gripper_key=None if gripper is None else _GRIPPER_COLUMN,
            gripper_column=0,
            gripper_max_m=1.0,  # already normalised by the source
            use_capture_times=self.use_capture_times,
        )
        selection = select(replace(episode, columns=columns))
        info = dict(selection.info)
        info["position_key"] = self.source.describe_positions()
        info["positions_from_kinematics"] = self.source.positions_from_kinematics
        info["gripper"] = self.source.describe_gripper()
        return Selection(selection.indices, info)


def isr_settings_from_config(config, task: str | None = None):
    """ISR settings of `task` (a key of [isr.tasks.*]) or of the config's own task."""
    from app.config import ConfigError

    if task is None:
        return config.isr
    if task not in config.isr_by_task:
        known = ", ".join(sorted(config.isr_by_task)) or "none"
        raise ConfigError(f"--task {task!r}: no [isr.tasks.{task}] section in {config.source}; known: {known}")
    return config.isr_by_task[task]


def make_selector(settings, source: PositionSource, *, keyframes: str | None = None,
                  use_capture_times: bool | None = None, **overrides) -> OfflineSelector:
    """An OfflineSelector from ISRSettings (app.config) with command-line overrides (d_target,
    lambda_vel, lambda_acc, gripper_threshold, keyframes, use_capture_times; None = keep)."""
    params = isr_params(settings, **overrides)
    keyframes = keyframes_mode(keyframes if keyframes is not None else settings.keyframes)
    capture_times = settings.use_capture_times if use_capture_times is None else use_capture_times
    return OfflineSelector(source, params, keyframes, bool(capture_times))
