"""Benchmark of `isr-teleop resample`: episodes per second with one worker and with all workers.

Usage:  .venv/bin/python benchmarks/bench_offline.py [--episodes 50] [--cache DIR] [--workers N]

The 50-episode source dataset is synthetic but shaped like a recording of the simulated rig: the
synthetic operator's motions (cycling steady / hesitant / hurried), both cameras rendered by
`SimCameraSource.render`, written through `EpisodeDatasetWriter` (the recorder's writer). It is
built once and cached (default: $TMPDIR/isr-bench-offline). Each measurement runs the real command
line (`python -m app resample`) in a fresh process on an empty destination, so process start-up
and the lerobot/torch import of the parent and of every pool worker are counted, as a user pays them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(1, str(REPO / "tests"))  # synthetic_datasets: the source dataset, as the tests build it

from synthetic_datasets import FPS, build_synthetic_source  # noqa: E402



def run_resample(src: Path, dst: Path, workers: int) -> tuple[float, float, str]:
    """Wall seconds, CPU seconds (user + system of the run and its workers) and the command."""
    if dst.exists():
        shutil.rmtree(dst)
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    command = [sys.executable, "-m", "app", "resample", str(src), str(dst), "--workers", str(workers),
               "--no-progress"]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    if proc.returncode != 0:
        raise SystemExit(f"resample failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    return seconds, cpu, " ".join(["isr-teleop", *command[3:]])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "isr-bench-offline")
    parser.add_argument("--workers", type=int, default=None, help="'all workers' count (default: usable CPUs)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per worker count; the fastest is shown")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()

    from app.datasets.layout import committed_episodes
    from app.standardize.resample import usable_cpus
    from app.startup import configure_process

    configure_process(log_level=None)
    src = args.cache / f"source-{args.episodes}"
    start = time.perf_counter()
    build_synthetic_source(src, args.episodes)
    build_s = time.perf_counter() - start
    load_before = os.getloadavg()[0]
    rows = committed_episodes(src)
    frames = sum(int(r["length"]) for r in rows)
    all_workers = args.workers or usable_cpus()

    # Runs alternate (1, N, 1, N, ...) so load from other processes on a shared machine hits both
    # alike; the fastest run of each is reported (the least disturbed one).
    runs: dict[int, list[tuple[float, float]]] = {}
    commands = {}
    for _ in range(args.repeats):
        for workers in sorted({1, all_workers}):
            seconds, cpu, commands[workers] = run_resample(src, args.cache / f"dst-{workers}", workers)
            runs.setdefault(workers, []).append((seconds, cpu))
    results = []
    for workers, measured in runs.items():
        seconds, cpu = min(measured)
        times = [t for t, _ in measured]
        results.append({"workers": workers, "seconds": seconds, "cpu_seconds": cpu, "all_seconds": times,
                        "episodes_per_s": len(rows) / seconds, "frames_per_s": frames / seconds,
                        "command": commands[workers]})

    print(f"Source: {len(rows)} episodes, {frames} frames, 2 cameras 640x480 h264 at {FPS} fps "
          f"({src}; built/checked in {build_s:.1f} s). Machine: nproc {os.cpu_count()}, "
          f"usable CPUs {len(os.sched_getaffinity(0))}, load average {load_before:.2f} before and "
          f"{os.getloadavg()[0]:.2f} after the runs.\n")
    print("| workers | wall time (s), best run | all runs (s) | CPU time of best run (s) | episodes/s | "
          "source frames/s | speed-up |")
    print("|---:|---:|---|---:|---:|---:|---:|")
    base = results[0]["seconds"]
    for r in results:
        runs_text = ", ".join(f"{t:.1f}" for t in r["all_seconds"])
        print(f"| {r['workers']} | {r['seconds']:.1f} | {runs_text} | {r['cpu_seconds']:.1f} | {r['episodes_per_s']:.2f} | "
              f"{r['frames_per_s']:.0f} | {base / r['seconds']:.2f}x |")
    print(f"\nCommand: `{results[-1]['command']}` (wall time includes process start-up and imports)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
