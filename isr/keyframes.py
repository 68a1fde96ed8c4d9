"""Gripper keyframes: which frames a gripper action forces into the kept set.

Reference rule (the published tool): every i with |g[i+1] − g[i]| > threshold forces i and i+1; the
forced frames are grouped into clusters whose consecutive members are at most `merge_gap` apart, and
every frame from a cluster's first to its last index is forced. The DP result is then unioned with them.

Constrained mode does not fill clusters. Its forced frames are constraints the DP must pass through:
`"events"` = both frames of every change (the rule above without the filling), `"endpoints"` = only the
first and last frame of each cluster (the onset and completion of a gripper action).
"""

from __future__ import annotations

import numpy as np

from isr.params import DEFAULT_GRIPPER_MERGE_GAP, DEFAULT_GRIPPER_THRESHOLD


def gripper_event_frames(gripper: np.ndarray, threshold: float = DEFAULT_GRIPPER_THRESHOLD) -> np.ndarray:
    """Frames i where the gripper changes by more than `threshold` between i and i+1."""
    g = np.asarray(gripper, dtype=np.float64).reshape(-1)
    if g.size < 2:
        return np.zeros(0, dtype=np.int64)
    return np.flatnonzero(np.abs(np.diff(g)) > threshold).astype(np.int64)


def event_frames_both_sides(gripper: np.ndarray, threshold: float = DEFAULT_GRIPPER_THRESHOLD) -> np.ndarray:
    """Sorted unique frames i and i+1 of every gripper change above `threshold`."""
    events = gripper_event_frames(gripper, threshold)
    return np.unique(np.concatenate([events, events + 1]))


def gripper_clusters(
    forced: np.ndarray, merge_gap: int = DEFAULT_GRIPPER_MERGE_GAP
) -> list[tuple[int, int]]:
    """Group sorted frames into (first, last) clusters whose consecutive members are ≤ merge_gap apart."""
    frames = np.asarray(forced, dtype=np.int64)
    if frames.size == 0:
        return []
    breaks = np.flatnonzero(np.diff(frames) > merge_gap)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [frames.size - 1]])
    return [(int(frames[s]), int(frames[e])) for s, e in zip(starts, ends)]


def reference_forced_frames(
    gripper: np.ndarray,
    threshold: float = DEFAULT_GRIPPER_THRESHOLD,
    merge_gap: int = DEFAULT_GRIPPER_MERGE_GAP,
) -> np.ndarray:
    """The published rule: event frames, with every cluster expanded to its full range."""
    clusters = gripper_clusters(event_frames_both_sides(gripper, threshold), merge_gap)
    if not clusters:
        return np.zeros(0, dtype=np.int64)
    return np.concatenate([np.arange(first, last + 1, dtype=np.int64) for first, last in clusters])


def constrained_forced_frames(
    gripper: np.ndarray,
    threshold: float = DEFAULT_GRIPPER_THRESHOLD,
    merge_gap: int = DEFAULT_GRIPPER_MERGE_GAP,
    which: str = "events",
) -> np.ndarray:
    """Frames the constrained DP must pass through (see the module docstring for `which`)."""
    events = event_frames_both_sides(gripper, threshold)
    if which == "events":
        return events
    if which == "endpoints":
        ends = [frame for cluster in gripper_clusters(events, merge_gap) for frame in cluster]
        return np.unique(np.array(ends, dtype=np.int64))
    raise ValueError(f"which must be 'events' or 'endpoints', got {which!r}")
