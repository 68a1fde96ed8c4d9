"""Per-episode timing figures: which ticks were late, and when, against the episode's first tick."""

from __future__ import annotations

from app.recording.timing import MAX_LATE_TICKS_LISTED, EpisodeTiming

PERIOD = 1 / 30


def test_late_ticks_are_listed_with_their_time_from_the_first_tick():
    timing = EpisodeTiming(PERIOD)
    for i in range(300):
        error = {30: 0.015, 200: 0.060}.get(i, 0.0002)
        timing.add_tick(error, False, 0.002, 0.003, 100.0 + i * PERIOD)
    late = timing.late_ticks()
    assert late["over_10ms"] == 2 and late["worst_at_s"] == round(200 * PERIOD, 3)
    assert late["over_10ms_at"] == [[round(30 * PERIOD, 3), 15.0], [round(200 * PERIOD, 3), 60.0]]
    assert timing.summary()["started_at"] == 100.0


def test_only_the_worst_late_ticks_are_listed_in_time_order():
    timing = EpisodeTiming(PERIOD)
    for i in range(100):
        timing.add_tick(0.011 + i * 1e-4, False, 0.0, 0.0, i * PERIOD)  # every tick late, later ones worse
    listed = timing.late_ticks()["over_10ms_at"]
    assert len(listed) == MAX_LATE_TICKS_LISTED and timing.late_ticks()["over_10ms"] == 100
    assert [t for t, _ in listed] == sorted(t for t, _ in listed)
    assert listed[0][0] == round((100 - MAX_LATE_TICKS_LISTED) * PERIOD, 3)
