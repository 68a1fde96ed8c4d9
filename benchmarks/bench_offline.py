"""Benchmark of `isr-teleop resample`: episodes per second with one worker and with all workers, for a
source whose videos are all-intra (the copy copies packets: remux) and one with a keyframe every
2 frames (the copy decodes and re-encodes), on the process pool and on Ray (a local instance); and
Ray's fixed start-up cost.

Usage:  .venv/bin/python benchmarks/bench_offline.py [--episodes 50] [--gops 1,2] [--cache DIR] [--workers N]
            [--executors pool,ray]

The 50-episode source dataset is synthetic but shaped like a recording of the simulated rig: the
synthetic operator's motions (cycling steady / hesitant / hurried), both cameras rendered by
`SimCameraSource.render`, written through `EpisodeDatasetWriter` (the recorder's writer) with
keyframe interval `gop`. Each source is built once and cached (default: $TMPDIR/isr-bench-offline).
Each measurement runs the real command line (`python -m app resample`) in a fresh process on an
empty destination, so process start-up and the lerobot/torch import of the parent and of every pool
or Ray worker are counted, as a user pays them; with Ray, so are starting and stopping the local
instance. That fixed cost is also measured on its own, in a fresh process: starting the local
instance as the executor does, a first no-op task (a new worker process), and the shutdown.
"""

from __future__ import annotations

import argparse
import json
import os
import re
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


class ProcessTreeCPU:
    """CPU seconds of a process and everything under it, sampled from /proc every `interval_s`.

    A Ray run's workers are children of the instance's raylet, not processes the command waits
    for, so getrusage(RUSAGE_CHILDREN) misses them; sampling sees every descendant (losing at
    most the last interval of each process that ends).
    """

    def __init__(self, root_pid: int, interval_s: float = 0.1) -> None:
        import threading

        self.root_pid, self.interval_s = root_pid, interval_s
        self._ticks: dict[tuple[int, int], int] = {}  # (pid, start time) -> utime + stime in clock ticks
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _sample(self) -> None:
        children: dict[int, list[int]] = {}
        stats: dict[int, list[str]] = {}
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                with open(f"/proc/{entry.name}/stat") as handle:
                    fields = handle.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            stats[int(entry.name)] = fields
            children.setdefault(int(fields[1]), []).append(int(entry.name))
        todo = [self.root_pid]
        while todo:
            pid = todo.pop()
            todo.extend(children.get(pid, []))
            if pid in stats:
                fields = stats[pid]  # after the command name: state, ppid, ... utime (11), stime (12), starttime (19)
                key = (pid, int(fields[19]))
                self._ticks[key] = max(self._ticks.get(key, 0), int(fields[11]) + int(fields[12]))

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            self._sample()

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return sum(self._ticks.values()) / os.sysconf("SC_CLK_TCK")


def run_resample(src: Path, dst: Path, workers: int, executor: str = "pool") -> tuple[float, float, str, float | None]:
    """Wall seconds, CPU seconds (user + system of the run and every process under it), the command
    and the driver's milliseconds per appended episode (None: no staging, one in-process worker)."""
    if dst.exists():
        shutil.rmtree(dst)
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    command = [sys.executable, "-m", "app", "resample", str(src), str(dst), "--workers", str(workers),
               "--no-progress"]
    if executor != "pool":
        command += ["--executor", executor]
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    proc = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    tree = ProcessTreeCPU(proc.pid)
    stdout, stderr = proc.communicate()
    seconds = time.perf_counter() - start
    sampled = tree.stop()
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    # The larger of the two: the waited-for processes exactly, or everything sampled.
    cpu = max((after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime), sampled)
    if proc.returncode != 0:
        raise SystemExit(f"resample failed ({proc.returncode}):\n{stdout}\n{stderr}")
    appending = re.search(r"appending (\d+) ms per episode", stdout)  # the median
    return seconds, cpu, " ".join(["isr-teleop", *command[3:]]), float(appending.group(1)) if appending else None


def ray_startup_probe() -> dict:
    """Seconds to start the local Ray instance as `--executor ray` does, to run a first no-op task
    (which starts a worker process) and to shut the instance down. Run in a fresh process."""
    import ray

    from app.standardize.ray_executor import RayEpisodeExecutor

    start = time.perf_counter()
    executor = RayEpisodeExecutor(workers=1)
    started = time.perf_counter()
    ray.get(ray.remote(lambda: None).options(num_cpus=executor.cpus_per_task).remote())
    first_task = time.perf_counter()
    executor.close(cancel=False)
    stopped = time.perf_counter()
    return {"start_s": started - start, "first_task_s": first_task - started, "shutdown_s": stopped - first_task,
            "total_s": stopped - start}


def measure_ray_startup(repeats: int) -> dict:
    """The fastest of `repeats` fresh-process runs of :func:`ray_startup_probe`."""
    runs = []
    for _ in range(repeats):
        proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), "--ray-startup-probe"], cwd=REPO,
                              env=dict(os.environ, HF_HUB_OFFLINE="1"), capture_output=True, text=True)
        if proc.returncode != 0:
            raise SystemExit(f"Ray start-up probe failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    best = min(runs, key=lambda r: r["total_s"])
    return dict(best, all_total_s=[r["total_s"] for r in runs])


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
    parser.add_argument("--executors", default=None,
                        help="comma-separated executors to time: pool, ray (default: both, ray if installed)")
    parser.add_argument("--ray-startup-probe", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.ray_startup_probe:
        print(json.dumps(ray_startup_probe()))
        return 0
    import importlib.util

    ray_installed = importlib.util.find_spec("ray") is not None
    executors = args.executors.split(",") if args.executors else ["pool"] + (["ray"] if ray_installed else [])
    if "ray" in executors and not ray_installed:
        raise SystemExit("--executors ray: Ray is not installed (pip install 'isr-teleop[cluster]')")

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

    # Runs alternate (each source and executor, 1 and N workers, repeated) so load from other processes
    # on a shared machine hits all alike; the fastest run of each is reported (the least disturbed one).
    configurations = [(gop, executor, workers) for gop in gops for executor in executors
                      for workers in sorted({1, all_workers})]
    runs: dict[tuple[int, str, int], list[tuple[float, float, float | None]]] = {}
    commands, methods = {}, {}
    for _ in range(args.repeats):
        for key in configurations:
            gop, executor, workers = key
            dst = args.cache / f"dst-gop{gop}-{executor}-{workers}"
            seconds, cpu, commands[key], append_ms = run_resample(sources[gop][0], dst, workers, executor)
            methods[key] = copy_video_methods(dst)
            runs.setdefault(key, []).append((seconds, cpu, append_ms))
    startup = measure_ray_startup(args.repeats) if "ray" in executors else None
    results = []
    for (gop, executor, workers), measured in runs.items():
        seconds, cpu, append_ms = min(measured, key=lambda run: run[0])
        results.append({"gop": gop, "executor": executor, "workers": workers, "video": methods[(gop, executor, workers)],
                        "seconds": seconds, "cpu_seconds": cpu, "all_seconds": [run[0] for run in measured],
                        "append_ms_per_episode": append_ms, "episodes_per_s": len(rows) / seconds,
                        "frames_per_s": frames / seconds, "source_video_mb": video_megabytes(sources[gop][0]),
                        "command": commands[(gop, executor, workers)]})

    built = ", ".join(f"gop {g}: {video_megabytes(src):.0f} MB of video, built/checked in {t:.1f} s"
                      for g, (src, t) in sources.items())
    print(f"Source: {len(rows)} episodes, {frames} frames, 2 cameras 640x480 h264 at {FPS} fps ({built}; "
          f"{args.cache}). Machine: nproc {os.cpu_count()}, usable CPUs {len(os.sched_getaffinity(0))}, load "
          f"average {load_before:.2f} before and {os.getloadavg()[0]:.2f} after the runs.\n")
    print("| source gop | copy's video | executor | workers | wall time (s), best run | all runs (s) | "
          "CPU time of best run (s) | episodes/s | source frames/s | speed-up vs 1 worker | "
          "vs re-encode, same workers | vs pool, same workers | append (ms/episode) |")
    print("|---:|---|---|---:|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for r in results:
        def find(**match):
            return next((x for x in results if all(x[k] == v for k, v in match.items())), None)

        one = find(gop=r["gop"], executor=r["executor"], workers=1)
        reencoded = find(executor=r["executor"], workers=r["workers"], video="reencode")
        pool = find(gop=r["gop"], executor="pool", workers=r["workers"])
        versus = f"{reencoded['seconds'] / r['seconds']:.1f}x" if reencoded is not None else "—"
        versus_pool = f"{pool['seconds'] / r['seconds']:.2f}x" if pool is not None else "—"
        append = "in place" if r["append_ms_per_episode"] is None else f"{r['append_ms_per_episode']:.0f}"
        runs_text = ", ".join(f"{t:.1f}" for t in r["all_seconds"])
        print(f"| {r['gop']} | {r['video']} | {r['executor']} | {r['workers']} | {r['seconds']:.1f} | {runs_text} | "
              f"{r['cpu_seconds']:.1f} | {r['episodes_per_s']:.2f} | {r['frames_per_s']:.0f} | "
              f"{one['seconds'] / r['seconds']:.2f}x | {versus} | {versus_pool} | {append} |")
    print("\nCPU time is that of the command and every process under it (pool workers; the Ray instance it "
          "started and its workers). Append: the driver's median time to append one finished staging copy; "
          "appends are serial, so no number of workers makes a run faster than 1000 / append episodes/s "
          "(\"in place\": one pool worker writes the copy directly).")
    if startup is not None:
        print(f"\nRay's fixed cost (local instance, best of {args.repeats}, a fresh process each): start "
              f"{startup['start_s']:.1f} s, first no-op task {startup['first_task_s']:.1f} s (a new worker process), "
              f"shutdown {startup['shutdown_s']:.1f} s; total {startup['total_s']:.1f} s "
              f"(all runs: {', '.join(f'{t:.1f}' for t in startup['all_total_s'])} s).")
    for executor in executors:
        last = [r for r in results if r["executor"] == executor][-1]
        print(f"Command ({executor}): `{last['command']}` (wall time includes process start-up and imports)")
    if args.json:
        args.json.write_text(json.dumps({"results": results, "ray_startup": startup}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
