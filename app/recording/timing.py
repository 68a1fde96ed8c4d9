"""Per-episode timing figures of the control loop: period error, overruns, data ages."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

MAX_LATE_TICKS_LISTED = 32
MAX_CAMERA_EVENTS_LISTED = 64


def _percentiles_ms(values: list[float]) -> dict[str, float]:
    if not values:
        return {"p50_ms": 0.0, "p99_ms": 0.0, "max_ms": 0.0}
    arr = np.abs(np.asarray(values, dtype=np.float64)) * 1e3
    return {
        "p50_ms": float(np.percentile(arr, 50)),
        "p99_ms": float(np.percentile(arr, 99)),
        "max_ms": float(arr.max()),
    }


@dataclass
class EpisodeTiming:
    """Accumulates what one episode's ticks measured; memory is a few floats per tick."""

    period_s: float
    ticks: int = 0
    overruns: int = 0
    period_errors_s: list[float] = field(default_factory=list)
    leader_ages_s: list[float] = field(default_factory=list)
    follower_ages_s: list[float] = field(default_factory=list)
    camera_ages_s: dict[str, list[float]] = field(default_factory=dict)
    camera_repeats: dict[str, int] = field(default_factory=dict)  # tick reused the previous frame
    camera_skipped: dict[str, int] = field(default_factory=dict)  # captured frames never recorded
    clamped_ticks: int = 0  # ticks whose command a joint limit cut
    rate_limited_ticks: int = 0  # ticks whose command the per-tick step limit cut
    _last_camera_index: dict[str, int] = field(default_factory=dict)
    # Each repeat or skip with when it happened and how old the frame was, so a cause (a late
    # camera, a stalled machine, a tick next to a capture) can be told from the figures.
    camera_events: list[list] = field(default_factory=list)
    started_at: float | None = None
    ended_at: float | None = None

    def add_tick(self, period_error_s: float, overran: bool, leader_age_s: float,
                 follower_age_s: float, now: float) -> None:
        if self.started_at is None:
            self.started_at = now
        self.ended_at = now
        self.ticks += 1
        self.overruns += int(overran)
        self.period_errors_s.append(period_error_s)
        self.leader_ages_s.append(leader_age_s)
        self.follower_ages_s.append(follower_age_s)

    def add_limits(self, clamped_joints: int, rate_limited_joints: int) -> None:
        """What the safety filter did to this tick's command (see app.recording.mapping.LimitReport)."""
        self.clamped_ticks += int(clamped_joints > 0)
        self.rate_limited_ticks += int(rate_limited_joints > 0)

    def add_camera(self, name: str, age_s: float, frame_index: int, *, capture_age_s: float | None = None) -> None:
        self.camera_ages_s.setdefault(name, []).append(age_s)
        last = self._last_camera_index.get(name)
        if last is not None:
            if frame_index == last:
                self.camera_repeats[name] = self.camera_repeats.get(name, 0) + 1
                self._note_camera_event(name, "repeated", 1, age_s, capture_age_s)
            elif frame_index > last + 1:
                self.camera_skipped[name] = self.camera_skipped.get(name, 0) + frame_index - last - 1
                self._note_camera_event(name, "skipped", frame_index - last - 1, age_s, capture_age_s)
        self.camera_repeats.setdefault(name, 0)
        self.camera_skipped.setdefault(name, 0)
        self._last_camera_index[name] = frame_index

    def _note_camera_event(self, name: str, kind: str, frames: int, age_s: float, capture_age_s: float | None) -> None:
        if len(self.camera_events) < MAX_CAMERA_EVENTS_LISTED:
            # [s from the first tick, camera, kind, frames, age of the recorded frame since it arrived
            # (ms), since its device captured it (ms, None when the device's clock is another)]
            self.camera_events.append([round(self.ticks * self.period_s, 3), name, kind, frames,
                                       round(age_s * 1e3, 2),
                                       None if capture_age_s is None else round(capture_age_s * 1e3, 2)])

    @property
    def duration_s(self) -> float:
        if self.started_at is None or self.ended_at is None:
            return 0.0
        return self.ended_at - self.started_at + self.period_s

    @property
    def achieved_hz(self) -> float:
        d = self.duration_s
        return self.ticks / d if d > 0 else 0.0

    def late_ticks(self, skip_s: float = 1.0) -> dict:
        """Where the worst tick fell and how many were late; the p99 without the first ``skip_s``
        (a cost at an episode's start shows there, a steady one everywhere)."""
        if not self.period_errors_s:
            return {"worst_ms": 0.0, "worst_at_s": 0.0, "p99_after_first_s_ms": 0.0, "over_2ms": 0, "over_10ms": 0,
                    "over_10ms_at": []}
        errors = np.abs(np.asarray(self.period_errors_s)) * 1e3
        worst = int(np.argmax(errors))
        rest = errors[int(skip_s / self.period_s):]
        late = np.flatnonzero(errors > 10.0)
        return {"worst_ms": float(errors[worst]), "worst_at_s": round(worst * self.period_s, 3),
                "p99_after_first_s_ms": float(np.percentile(rest, 99)) if rest.size else 0.0,
                "over_2ms": int((errors > 2.0).sum()), "over_10ms": int(late.size),
                # When (s from the first tick) and how late (ms) the worst of them were, to set them
                # beside what else happened on the machine then.
                "over_10ms_at": [[round(float(i) * self.period_s, 3), round(float(errors[i]), 2)]
                                 for i in sorted(late[np.argsort(errors[late])[::-1][:MAX_LATE_TICKS_LISTED]])]}

    def summary(self) -> dict:
        return {
            "started_at": self.started_at,  # the first tick's clock reading (time.monotonic in the daemon)
            "ticks": self.ticks,
            "overruns": self.overruns,
            "achieved_hz": round(self.achieved_hz, 3),
            "duration_s": round(self.duration_s, 3),
            "period_error": _percentiles_ms(self.period_errors_s),
            "leader_age": _percentiles_ms(self.leader_ages_s),
            "follower_age": _percentiles_ms(self.follower_ages_s),
            "camera_age": {k: _percentiles_ms(v) for k, v in self.camera_ages_s.items()},
            "camera_repeated_frames": dict(self.camera_repeats),
            "camera_skipped_frames": dict(self.camera_skipped),
            "camera_events": [list(e) for e in self.camera_events],
            "late_ticks": self.late_ticks(),
            "clamped_ticks": self.clamped_ticks,
            "rate_limited_ticks": self.rate_limited_ticks,
        }
