"""Benchmark of `isr-teleop resample`: episodes per second with one worker and with all workers, for a
source whose videos are all-intra (the copy copies packets: remux) and one with a keyframe every
2 frames (the copy decodes and re-encodes).

Usage:  .venv/bin/python benchmarks/bench_offline.py [--episodes 50] [--gops 1,2] [--cache DIR] [--workers N]

The 50-episode source dataset is synthetic but shaped like a recording of the simulated rig: the
synthetic operator's motions (cycling steady / hesitant / hurried), both cameras rendered by
`SimCameraSource.render`, written through `EpisodeDatasetWriter` (the recorder's writer) with
keyframe interval `gop`. Each source is built once and cached (default: $TMPDIR/isr-bench-offline).
Each measurement runs the real command line (`python -m app resample`) in a fresh process on an
empty destination, so process start-up and the lerobot/torch import of the parent and of every pool
worker are counted, as a user pays them.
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



def copy_video_methods(dst: Path) -> str:
    """How the copy's videos were made, over its episodes (meta/isr.json), e.g. "remux" or "reencode"."""
    from app.standardize.copy import read_isr_meta

    methods = sorted({e.get("video", "?") for e in read_isr_meta(dst)["episodes"].values()})
    return "+".join(methods) or "?"


def video_megabytes(root: Path) -> float:
    return sum(p.stat().st_size for p in (root / "videos").rglob("*.mp4")) / 1e6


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
    parser.add_argument("--gops", default="1,2",
                        help="keyframe intervals of the sources, one source each (default 1,2: all-intra, copied "
                             "by remux, against lerobot's 2, re-encoded)")
    parser.add_argument("--repeats", type=int, default=2, help="runs per worker count; the fastest is shown")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args()

    from app.datasets.layout import committed_episodes
    from app.standardize.executors import usable_cpus
    from app.startup import configure_process

    configure_process(log_level=None)
    gops = [int(g) for g in args.gops.split(",") if g.strip()]
    all_workers = args.workers or usable_cpus()
    sources = {}
    for gop in gops:
        src = args.cache / f"source-{args.episodes}-gop{gop}"
        start = time.perf_counter()
        build_synthetic_source(src, args.episodes, gop=gop)
        sources[gop] = (src, time.perf_counter() - start)
    load_before = os.getloadavg()[0]
    rows = committed_episodes(sources[gops[0]][0])
    frames = sum(int(r["length"]) for r in rows)

    # Runs alternate (each source, 1 and N workers, repeated) so load from other processes on a
    # shared machine hits all alike; the fastest run of each is reported (the least disturbed one).
    runs: dict[tuple[int, int], list[tuple[float, float]]] = {}
    commands, methods = {}, {}
    for _ in range(args.repeats):
        for gop in gops:
            for workers in sorted({1, all_workers}):
                dst = args.cache / f"dst-gop{gop}-{workers}"
                seconds, cpu, commands[(gop, workers)] = run_resample(sources[gop][0], dst, workers)
                methods[(gop, workers)] = copy_video_methods(dst)
                runs.setdefault((gop, workers), []).append((seconds, cpu))
    results = []
    for (gop, workers), measured in runs.items():
        seconds, cpu = min(measured)
        times = [t for t, _ in measured]
        results.append({"gop": gop, "workers": workers, "video": methods[(gop, workers)], "seconds": seconds,
                        "cpu_seconds": cpu, "all_seconds": times, "episodes_per_s": len(rows) / seconds,
                        "frames_per_s": frames / seconds, "source_video_mb": video_megabytes(sources[gop][0]),
                        "command": commands[(gop, workers)]})

    built = ", ".join(f"gop {g}: {video_megabytes(src):.0f} MB of video, built/checked in {t:.1f} s"
                      for g, (src, t) in sources.items())
    print(f"Source: {len(rows)} episodes, {frames} frames, 2 cameras 640x480 h264 at {FPS} fps ({built}; "
          f"{args.cache}). Machine: nproc {os.cpu_count()}, usable CPUs {len(os.sched_getaffinity(0))}, load "
          f"average {load_before:.2f} before and {os.getloadavg()[0]:.2f} after the runs.\n")
    print("| source gop | copy's video | workers | wall time (s), best run | all runs (s) | CPU time of best run (s) | "
          "episodes/s | source frames/s | speed-up vs 1 worker | vs re-encode, same workers |")
    print("|---:|---|---:|---:|---|---:|---:|---:|---:|---:|")
    for r in results:
        one = next(x for x in results if x["gop"] == r["gop"] and x["workers"] == 1)
        reencoded = next((x for x in results if x["workers"] == r["workers"] and x["video"] == "reencode"), None)
        versus = f"{reencoded['seconds'] / r['seconds']:.1f}x" if reencoded is not None else "—"
        runs_text = ", ".join(f"{t:.1f}" for t in r["all_seconds"])
        print(f"| {r['gop']} | {r['video']} | {r['workers']} | {r['seconds']:.1f} | {runs_text} | {r['cpu_seconds']:.1f} | "
              f"{r['episodes_per_s']:.2f} | {r['frames_per_s']:.0f} | {one['seconds'] / r['seconds']:.2f}x | {versus} |")
    print(f"\nCommand: `{results[-1]['command']}` (wall time includes process start-up and imports)")
    if args.json:
        args.json.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
