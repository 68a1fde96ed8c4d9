"""`make demo`: the main job on the simulated rig, end to end.

The synthetic operator records one episode per style with the headless daemon (a real child
process, exactly as a lab would run it); then both datasets are loaded back with LeRobot and a
table per episode shows what ISR did.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from app.config import load_config, with_overrides
from app.datasets.recording_meta import read_recording_meta
from app.frontends.daemon_process import daemon_command


def _load_dataset(path: Path):
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from app.datasets.lerobot_api import quiet_torchcodec_warning as _quiet_torchcodec_warning

    _quiet_torchcodec_warning()  # lerobot falls back to PyAV; its long traceback is noise here

    return LeRobotDataset(f"local/{path.parent.name}_{path.name}", root=path)


def episode_table(raw_dir: Path, isr_dir: Path) -> list[dict]:
    """Per-episode figures from the two datasets on disk."""
    import pandas as pd

    from isr.metrics import summarize

    def frames_of(directory: Path) -> "pd.DataFrame":
        files = sorted((directory / "data").rglob("*.parquet"))
        return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True) if files else pd.DataFrame()

    raw, isr = frames_of(raw_dir), frames_of(isr_dir)
    timing = read_recording_meta(raw_dir).get("episodes", {})
    rows = []
    for episode_index, group in raw.groupby("episode_index"):
        group = group.sort_values("frame_index")
        positions = np.stack(group["observation.ee_pos"].to_numpy()).astype(np.float64)
        times = np.stack(group["capture_time_ns"].to_numpy())[:, 0].astype(np.float64) / 1e9
        kept = isr[isr["episode_index"] == episode_index] if len(isr) else isr
        indices = (np.sort(np.stack(kept["source_frame_index"].to_numpy()).reshape(-1).astype(np.int64))
                   if len(kept) else np.zeros(0, dtype=np.int64))
        before = summarize(positions, times - times[0], np.arange(len(positions)))
        after = summarize(positions, times - times[0], indices) if len(indices) >= 2 else None
        rows.append({
            "episode": int(episode_index),
            "raw_frames": len(group),
            "isr_frames": len(indices),
            "kept_ratio": len(indices) / len(group) if len(group) else 0.0,
            "pause_before": before.pause_fraction,
            "pause_after": after.pause_fraction if after is not None else float("nan"),
            "loop_hz": timing.get(str(episode_index), {}).get("achieved_hz", float("nan")),
            "p99_ms": timing.get(str(episode_index), {}).get("period_error", {}).get("p99_ms", float("nan")),
        })
    return rows


def format_table(rows: list[dict], styles: tuple[str, ...] = ()) -> str:
    header = ("| episode | operator | raw frames | ISR frames | kept ratio | pause fraction raw → ISR | loop rate (Hz) "
              "| period error p99 (ms) |")
    lines = [header, "|---:|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        style = styles[r["episode"] % len(styles)] if styles else "-"
        lines.append(f"| {r['episode']} | {style} | {r['raw_frames']} | {r['isr_frames']} | {r['kept_ratio']:.1%} "
                     f"| {r['pause_before']:.1%} → {r['pause_after']:.1%} | {r['loop_hz']:.2f} "
                     f"| {r['p99_ms']:.2f} |")
    return "\n".join(lines)


def run_demo(*, config_path: Path | None = None, root: Path | None = None, episodes: int = 3) -> int:
    config = load_config(config_path)
    name = time.strftime("demo-%Y%m%d-%H%M%S")
    config = with_overrides(config, root=root or config.dataset.root, name=name)
    socket_path = Path(tempfile.gettempdir()) / f"isr-teleop-{os.getpid()}.sock"
    cmd = daemon_command(config_path=config_path, root=config.dataset.root, name=name, socket_path=socket_path,
                         episodes=episodes)
    print(f"Recording {episodes} episodes on the simulated rig (one per operator style) ...", flush=True)
    print("  $ isr-teleop " + " ".join(cmd[3:]), flush=True)
    started = time.monotonic()
    result = subprocess.run(cmd)
    if result.returncode != 0:
        print(f"error: the recording daemon exited with status {result.returncode}", file=sys.stderr)
        return result.returncode
    print(f"Recorded in {time.monotonic() - started:.0f} s. Loading both datasets back with LeRobot ...")
    raw_ds, isr_ds = _load_dataset(config.raw_dir), _load_dataset(config.isr_dir)
    print(f"  raw: {config.raw_dir}  ({raw_ds.meta.total_episodes} episodes, {raw_ds.meta.total_frames} frames, "
          f"{raw_ds.meta.fps} fps)")
    print(f"  isr: {config.isr_dir}  ({isr_ds.meta.total_episodes} episodes, {isr_ds.meta.total_frames} frames, "
          f"{isr_ds.meta.fps} fps)")
    sample = isr_ds[0]
    print(f"  isr frame 0: features {sorted(k for k in sample if not k.startswith('observation.images'))} "
          f"+ images {[k for k in sample if k.startswith('observation.images')]}")
    print()
    print(format_table(episode_table(config.raw_dir, config.isr_dir), config.operator.styles))
    return 0
