"""What the application needs of a leader arm and of a follower arm, as typed protocols.

The recording session, the rig and the health rows are written against these, as cameras are
against :class:`drivers.cameras.base.FrameSource`: another leader or follower model is another
class with the same methods. ``drivers.alicia_d.AliciaD`` and ``drivers.piper.Piper`` are the ones
this product ships (``tests/test_driver_protocols.py`` checks they conform).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol, runtime_checkable

import numpy as np

from drivers.alicia_d.device import LeaderInfo, LeaderSample, LeaderStats
from drivers.piper.device import FollowerState, PiperStats


@runtime_checkable
class LeaderDevice(Protocol):
    """A leader arm the operator moves: joint angles (rad), trigger openness, buttons."""

    @property
    def is_connected(self) -> bool: ...

    @property
    def info(self) -> LeaderInfo: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def latest(self) -> LeaderSample | None:
        """The newest sample (None before the first); its ``t_monotonic`` says how old it is."""

    def pop_right_presses(self) -> int:
        """Presses of the start/stop button since the last call."""

    def stats(self) -> LeaderStats: ...

    def io_thread_ids(self) -> dict[str, int]: ...


@runtime_checkable
class FollowerDevice(Protocol):
    """A follower arm commanded in joint space (rad) with a gripper stroke (m)."""

    @property
    def is_connected(self) -> bool: ...

    @property
    def firmware(self) -> str: ...

    def connect(self) -> None: ...

    def disconnect(self) -> None: ...

    def enable(self, timeout_s: float | None = None) -> None: ...

    def command(self, joints_rad: Sequence[float] | np.ndarray, gripper_m: float) -> bool:
        """One command; False when it could not be sent."""

    def state(self) -> FollowerState:
        """The newest feedback, marked stale (with a reason) when it is too old."""

    def emergency_stop(self) -> None:
        """Sent at once from the caller's thread."""

    def recover(self, timeout_s: float | None = None) -> FollowerState: ...

    def stats(self) -> PiperStats: ...

    def io_thread_ids(self) -> dict[str, int]: ...
