"""ISR parameters and result types."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

KeyframeMode = Literal["reference", "constrained"] | None
KEYFRAME_MODES = ("reference", "constrained", None)

#: The published gripper rule: a per-frame change above this forces the frames on both sides of it.
DEFAULT_GRIPPER_THRESHOLD = 0.05
#: Forced frames at most this many frames apart belong to one gripper action.
DEFAULT_GRIPPER_MERGE_GAP = 20


@dataclass(frozen=True)
class ISRParams:
    """Weights of the ISR objective `Σ (λ_vel·chord + λ_acc·Σ|a| [+ λ_rot·angle] − d_target)²`.

    The first three fields are the paper's (defaults: Place&Cover / Place&Stack). The rest are options
    that are off by default, so `ISRParams()` reproduces the published method exactly:

    - `rate_invariant`: the acceleration term becomes `Σ_{m=k}^{i−1} |a_m|·dt_m` (needs timestamps), a
      Riemann sum of ∫|a| dt over exactly t_k … t_i, which for smooth motion does not depend on the
      frame rate; the paper's `Σ|a_m|` has ≈ f·(t_i − t_k) terms of the same size and so grows with f.
      At a uniform rate f (dt = 1/f) the two are equal when `lambda_acc_paper = lambda_acc / f`, i.e.
      `lambda_acc = f · lambda_acc_paper`: the paper's 0.01 at 30 Hz is `lambda_acc=0.3` here, and that
      one value then behaves like 0.02 at 15 Hz and 0.005 at 60 Hz would in the paper's form. Sensor
      noise is not rate-invariant either way (finite differences amplify it with f).
    - `lambda_rot`: weight (metres per radian) of the rotation angle between the two kept end-effector
      orientations; needs `orientations=` in `resample`.
    - `gripper_threshold`, `gripper_merge_gap`: the gripper rule's change threshold and cluster gap.
    - `constrained_forced`: which gripper frames `keyframes="constrained"` must pass through:
      `"events"` (both frames of every change above the threshold) or `"endpoints"` (only the first
      and last frame of each merged gripper action, which ignores jitter inside an action).
    """

    d_target: float = 0.05
    lambda_vel: float = 1.0
    lambda_acc: float = 0.01
    lambda_rot: float = 0.0
    rate_invariant: bool = False
    gripper_threshold: float = DEFAULT_GRIPPER_THRESHOLD
    gripper_merge_gap: int = DEFAULT_GRIPPER_MERGE_GAP
    constrained_forced: Literal["events", "endpoints"] = "events"

    def __post_init__(self) -> None:
        for name in ("d_target", "lambda_vel", "lambda_acc", "lambda_rot", "gripper_threshold"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
                raise ValueError(f"ISRParams.{name} must be a number, got {value!r}")
            if not math.isfinite(value):
                raise ValueError(f"ISRParams.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.d_target <= 0:
            raise ValueError(f"ISRParams.d_target must be > 0, got {self.d_target}")
        for name in ("lambda_vel", "lambda_acc", "lambda_rot", "gripper_threshold"):
            if getattr(self, name) < 0:
                raise ValueError(f"ISRParams.{name} must be >= 0, got {getattr(self, name)}")
        gap = self.gripper_merge_gap
        if isinstance(gap, bool) or not isinstance(gap, (int, np.integer)) or gap < 0:
            raise ValueError(f"ISRParams.gripper_merge_gap must be an integer >= 0, got {gap!r}")
        object.__setattr__(self, "gripper_merge_gap", int(gap))
        if not isinstance(self.rate_invariant, (bool, np.bool_)):
            raise ValueError(f"ISRParams.rate_invariant must be a bool, got {self.rate_invariant!r}")
        object.__setattr__(self, "rate_invariant", bool(self.rate_invariant))
        if self.constrained_forced not in ("events", "endpoints"):
            raise ValueError(
                f"ISRParams.constrained_forced must be 'events' or 'endpoints', got {self.constrained_forced!r}"
            )

    def as_dict(self) -> dict:
        return asdict(self)

    def replace(self, **changes) -> ISRParams:
        return ISRParams(**{**self.as_dict(), **changes})


def _readonly_int64(values) -> np.ndarray:
    array = np.array(values, dtype=np.int64).reshape(-1)
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class ISRResult:
    """Kept frames of one trajectory, from `resample` or one of the baselines.

    `indices` is sorted, unique, int64 and holds 0 and T−1 for T ≥ 2. `cost` is the ISR objective of the
    optimal path of the DP that was solved (for `keyframes="reference"` the path before the gripper
    frames are added; `kept_cost` is the objective of the final `indices`). `forced_indices` are the
    gripper frames the mode added or required. `dp_indices` is the DP path itself.
    """

    indices: np.ndarray
    cost: float
    kept_ratio: float
    n_total: int
    params: ISRParams | None = None
    keyframes: KeyframeMode = None
    forced_indices: np.ndarray = field(default_factory=lambda: _readonly_int64([]))
    dp_indices: np.ndarray | None = None
    kept_cost: float = math.nan
    method: str = "isr"
    max_span: int | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "indices", _readonly_int64(self.indices))
        object.__setattr__(self, "forced_indices", _readonly_int64(self.forced_indices))
        dp = self.indices if self.dp_indices is None else self.dp_indices
        object.__setattr__(self, "dp_indices", _readonly_int64(dp))

    @property
    def n_kept(self) -> int:
        return int(self.indices.size)

    def as_dict(self) -> dict:
        """JSON-ready summary (indices as lists), e.g. for a dataset's `meta/isr.json`."""
        return {
            "method": self.method,
            "n_total": self.n_total,
            "n_kept": self.n_kept,
            "kept_ratio": self.kept_ratio,
            "cost": self.cost,
            "kept_cost": self.kept_cost,
            "keyframes": self.keyframes,
            "max_span": self.max_span,
            "params": None if self.params is None else self.params.as_dict(),
            "indices": self.indices.tolist(),
            "forced_indices": self.forced_indices.tolist(),
        }
