"""Per-episode recording figures (loop timing, save latency) kept beside LeRobot's own meta.

LeRobot's metadata has no place for how well the control loop kept time, so each raw dataset
holds ``meta/recording.json``: episode index -> timing summary. It is written atomically after
the episode is saved; losing it loses figures, never data.
"""

from __future__ import annotations

import json
from pathlib import Path

from app.datasets.storage import atomic_write_json

RECORDING_META = Path("meta") / "recording.json"


def read_recording_meta(dataset_dir: Path) -> dict:
    path = Path(dataset_dir) / RECORDING_META
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        return {"version": 1, "episodes": {}}


def record_episode_timing(dataset_dir: Path, episode_index: int, timing: dict, *,
                          save_latency_s: float) -> None:
    meta = read_recording_meta(dataset_dir)
    entry = dict(timing)
    entry["save_latency_s"] = round(save_latency_s, 4)
    meta.setdefault("episodes", {})[str(episode_index)] = entry
    atomic_write_json(Path(dataset_dir) / RECORDING_META, meta)
