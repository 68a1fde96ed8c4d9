"""Per-episode recording figures (loop timing, save latency) kept beside LeRobot's own meta.

LeRobot's metadata has no place for how well the control loop kept time, so each raw dataset
holds ``meta/recording.json``: episode index -> timing summary. It is written atomically after
the episode is saved; losing it loses figures, never data.
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

RECORDING_META = Path("meta") / "recording.json"


def _atomic_write_json(path: Path, payload: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            json.dump(payload, fh, indent=2, sort_keys=True)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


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
    _atomic_write_json(Path(dataset_dir) / RECORDING_META, meta)
