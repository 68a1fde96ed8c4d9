"""The tick's phase lock on the cameras' frame arrivals (pure: simulated clocks, no threads)."""

from __future__ import annotations

import math

import pytest

from app.recording.camera_phase import MAX_SLEW_S, CameraPhaseLock, wrap

PERIOD = 1.0 / 30.0


def _run(lock: CameraPhaseLock, ticks: int, arrival_phase_s: dict[str, float], *, camera_period: float = PERIOD,
         start_deadline: float = 100.0, jitter=lambda name, k: 0.0) -> tuple[float, list[float]]:
    """Ticks on deadlines corrected by the lock; camera `name` delivers frame k at
    k * camera_period + arrival_phase_s[name] (+ jitter). Returns the last deadline and the corrections."""
    deadline = start_deadline
    corrections = []
    for _ in range(ticks):
        arrivals = {}
        for name, phase in arrival_phase_s.items():
            k = math.floor((deadline - phase) / camera_period)  # newest frame delivered by the deadline
            arrivals[name] = k * camera_period + phase + jitter(name, k)
        correction = lock.update(deadline, arrivals)
        corrections.append(correction)
        deadline += PERIOD + correction
    return deadline, corrections


def _age_at(deadline: float, phase: float) -> float:
    return (deadline - phase) % PERIOD


def test_wrap_folds_into_half_periods():
    assert wrap(0.0, PERIOD) == 0.0
    assert wrap(PERIOD * 0.75, PERIOD) == pytest.approx(-PERIOD * 0.25)
    assert wrap(-PERIOD * 0.75, PERIOD) == pytest.approx(PERIOD * 0.25)


@pytest.mark.parametrize("initial_age", [0.001, 0.008, 0.025, 0.032])
def test_a_tick_next_to_the_arrivals_moves_to_half_a_period_from_them(initial_age):
    lock = CameraPhaseLock(PERIOD)
    phase = (100.0 - initial_age) % PERIOD
    deadline, corrections = _run(lock, 300, {"front": phase, "wrist": phase})
    assert _age_at(deadline, phase) == pytest.approx(PERIOD / 2, abs=0.0015)
    assert max(abs(c) for c in corrections) <= MAX_SLEW_S + 1e-12
    # Settled: the last ticks correct nothing (inside the dead band, no hunting).
    assert all(c == 0.0 for c in corrections[-50:])


def test_a_phase_already_centred_is_left_alone():
    lock = CameraPhaseLock(PERIOD)
    phase = (100.0 - PERIOD / 2) % PERIOD
    _deadline, corrections = _run(lock, 100, {"front": phase})
    assert corrections == [0.0] * 100


def test_a_drifting_camera_clock_is_followed():
    # A camera 100 ppm fast: its arrivals slide 3.3 us a tick against the tick's grid.
    lock = CameraPhaseLock(PERIOD)
    camera_period = PERIOD * (1 - 100e-6)
    phase = (100.0 - PERIOD / 2) % camera_period
    deadline, _ = _run(lock, 9000, {"front": phase}, camera_period=camera_period)  # 5 minutes
    k = math.floor((deadline - phase) / camera_period)
    age = deadline - (k * camera_period + phase)
    assert age == pytest.approx(PERIOD / 2, abs=0.002)


def test_single_late_frames_do_not_move_the_tick():
    lock = CameraPhaseLock(PERIOD)
    phase = (100.0 - PERIOD / 2) % PERIOD
    late = {50, 51, 120, 200}  # frames delivered 12 ms late, now and then
    _deadline, corrections = _run(lock, 300, {"front": phase},
                                  jitter=lambda name, k: 0.012 if k % 300 in late else 0.0)
    assert corrections == [0.0] * 300


def test_an_unplugged_camera_is_forgotten_and_a_stalled_one_says_nothing():
    lock = CameraPhaseLock(PERIOD)
    for k in range(20):
        lock.update(100.0 + k * PERIOD, {"front": 100.0 + k * PERIOD - 0.001})
    assert "front" in lock.phase_errors_s()
    lock.update(101.0, {"front": None})
    assert lock.phase_errors_s() == {}
    # The same arrival tick after tick (no new frame) adds no samples.
    corrections = [lock.update(102.0 + k * PERIOD, {"wrist": 101.99}) for k in range(20)]
    assert corrections == [0.0] * 20  # one sample is no phase
    assert len(lock._errors["wrist"]) == 1  # noqa: SLF001 - the window's contents


def test_no_cameras_no_correction():
    assert CameraPhaseLock(PERIOD).update(1.0, {}) == 0.0


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError):
        CameraPhaseLock(0.0)
    with pytest.raises(ValueError):
        CameraPhaseLock(PERIOD, target_age=1.0)
