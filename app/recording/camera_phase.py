"""Keeps the control tick half a frame period away from the cameras' frame arrivals.

A tick that lands next to a frame's arrival records, with a millisecond of jitter either way, one
frame twice and loses the next. The session places its first tick half a period after the newest
frame, but that placement does not last: the cameras may not deliver yet when the loop starts, a
camera reconnected (or a restarted simulator) starts a new phase, and a real camera's clock drifts
against the host's by some parts per million. So the tick's deadline is slewed, a fraction of a
millisecond per tick at most, towards the phase where the newest frame is half a period old at the
deadline.

Pure: arrival times in, a deadline correction out; the session feeds it once per tick.
"""

from __future__ import annotations

import collections
import statistics
from collections.abc import Mapping

#: Ticks over which each camera's phase is taken (the median: one late frame moves nothing).
PHASE_WINDOW_TICKS = 15
#: Phase errors below this are left alone (no hunting around the target).
DEADBAND_S = 0.001
#: Fraction of the measured phase error corrected per tick.
GAIN = 0.1
#: Largest correction of one tick's deadline: 0.25 ms is 0.75 % of a 30 Hz period, nothing a
#: follower or a rate limit notices, and re-centres a phase half a period off in about 70 ticks.
MAX_SLEW_S = 0.00025


def wrap(value_s: float, period_s: float) -> float:
    """``value_s`` folded into [-period/2, period/2)."""
    return (value_s + period_s / 2.0) % period_s - period_s / 2.0


class CameraPhaseLock:
    """Per-tick deadline corrections that bring the cameras' newest frames to `target_age` of a period
    old at each deadline (default half a period: the most room for a late frame and an early one).

    With several cameras the error is their mean: cameras exposing together (hardware-synchronised,
    or the simulator's) share one phase; free-running ones drift apart, and the tick sits between them.
    """

    def __init__(self, period_s: float, *, target_age: float = 0.5, window: int = PHASE_WINDOW_TICKS,
                 gain: float = GAIN, max_slew_s: float = MAX_SLEW_S, deadband_s: float = DEADBAND_S) -> None:
        if not period_s > 0:
            raise ValueError(f"period_s must be > 0, got {period_s!r}")
        if not 0.0 <= target_age < 1.0:
            raise ValueError(f"target_age must be in [0, 1), got {target_age!r}")
        self.period_s = float(period_s)
        self.target_age_s = float(target_age) * self.period_s
        self.gain = float(gain)
        self.max_slew_s = float(max_slew_s)
        self.deadband_s = float(deadband_s)
        self._window = int(window)
        self._errors: dict[str, collections.deque[float]] = {}
        self._last_arrival: dict[str, float] = {}

    def phase_errors_s(self) -> dict[str, float]:
        """Each camera's median phase error (s): > 0 means its frames arrive earlier than wanted
        before the deadline (the tick is late on them), < 0 later."""
        return {name: statistics.median(errors) for name, errors in self._errors.items() if errors}

    def update(self, deadline_s: float, arrivals_s: Mapping[str, float | None]) -> float:
        """Feed the tick's deadline and each camera's newest frame arrival (None: no frame yet or
        disconnected). Returns the correction to add to the next deadline (s; <= 0 moves it earlier)."""
        for name in list(self._errors):
            if arrivals_s.get(name) is None:
                del self._errors[name]  # unplugged: its next stream has a phase of its own
                self._last_arrival.pop(name, None)
        for name, arrival in arrivals_s.items():
            if arrival is None:
                continue
            if self._last_arrival.get(name) == arrival:
                continue  # no new frame since the last tick (a stalled camera says nothing of the phase)
            self._last_arrival[name] = arrival
            age_at_deadline = (deadline_s - arrival) % self.period_s
            errors = self._errors.setdefault(name, collections.deque(maxlen=self._window))
            errors.append(wrap(age_at_deadline - self.target_age_s, self.period_s))
        medians = [statistics.median(e) for e in self._errors.values() if len(e) >= max(3, self._window // 3)]
        if not medians:
            return 0.0
        error = sum(medians) / len(medians)
        if abs(error) < self.deadband_s:
            return 0.0
        correction = -max(-self.max_slew_s, min(self.max_slew_s, self.gain * error))
        # The next deadline moves by `correction`, and so does every age measured against it: the
        # stored errors shift with it, so the median does not lag behind the correction made.
        for errors in self._errors.values():
            for i in range(len(errors)):
                errors[i] += correction
        return correction
