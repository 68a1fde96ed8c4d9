"""Benchmark of isr.resample (numba kernel) against the plain O(T²) double loop.

Prints a Markdown table. Usage:  .venv/bin/python benchmarks/bench_isr.py [--quick]

Trajectories are human-like teleoperation at 30 Hz (seeded): pauses, slow approaches and fast transits
with smooth speed changes and 0.1 mm sensor noise. Parameters are the paper's (ISRParams()).
- oracle: the straightforward double loop in Python (skipped above 2 000 frames: O(T²)).
- kernel: isr.resample after warm-up (median of several runs; includes the numpy feature pass).
- compile: first call in a fresh interpreter with an empty NUMBA_CACHE_DIR, minus a warm call.
- memory: peak RSS increase of one resample call in a fresh interpreter (peak mark reset through
  /proc/self/clear_refs; numba's own arrays are invisible to tracemalloc), and the tracemalloc peak of
  the numpy part.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import isr  # noqa: E402
from isr.resample import prepare, solve  # noqa: E402

FPS = 30.0
SIZES = (217, 1_000, 2_000, 10_000, 108_000)
ORACLE_MAX_T = 2_000


def human_like_trajectory(n: int, seed: int = 0, fps: float = FPS) -> tuple[np.ndarray, np.ndarray]:
    """Phases of pause / slow approach / fast transit with smooth speed ramps, plus sensor noise."""
    rng = np.random.default_rng(seed)
    speed = np.empty(n)
    i = 0
    while i < n:
        kind = rng.choice(["pause", "slow", "fast"], p=[0.3, 0.4, 0.3])
        length = int(rng.uniform(*{"pause": (1.0, 3.0), "slow": (1.0, 2.5), "fast": (0.5, 1.5)}[kind]) * fps)
        level = {"pause": 0.0, "slow": rng.uniform(0.01, 0.05), "fast": rng.uniform(0.2, 0.4)}[kind]
        speed[i:i + length] = level
        i += length
    # Smooth the speed steps over ~0.3 s, as a human hand accelerates.
    kernel = np.hanning(int(0.3 * fps) + 2)[1:-1]
    speed = np.convolve(speed, kernel / kernel.sum(), mode="same")
    heading = np.cumsum(rng.normal(0, 0.03, (n, 2)), axis=0)
    direction = np.stack([np.cos(heading[:, 0]), np.sin(heading[:, 0]), 0.4 * np.sin(heading[:, 1])], axis=1)
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    positions = np.array([0.3, 0.0, 0.2]) + np.cumsum(direction * (speed / fps)[:, None], axis=0)
    positions += rng.normal(0, 1e-4, (n, 3))
    return positions, np.arange(n) / fps


def oracle_indices(positions: np.ndarray, prefix: np.ndarray, params: isr.ISRParams) -> list[int]:
    """The straightforward double loop: scan k upward, keep the first minimum."""
    p = positions.tolist()
    s = prefix.tolist()
    lv, la, d = params.lambda_vel, params.lambda_acc, params.d_target
    n = len(p)
    cost = [0.0] * n
    prev = [-1] * n
    for i in range(1, n):
        pi, si = p[i], s[i]
        best, best_k = math.inf, i - 1
        for k in range(i):
            pk = p[k]
            squared = 0.0
            for a, b in zip(pi, pk):
                diff = a - b
                squared += diff * diff
            r = lv * math.sqrt(squared) + la * (si - s[k]) - d
            value = cost[k] + r * r
            if value < best:
                best, best_k = value, k
        cost[i], prev[i] = best, best_k
    path = [n - 1]
    while path[-1] > 0:
        path.append(prev[path[-1]])
    return path[::-1]


def _child(code: str, env: dict | None = None) -> dict:
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=REPO, env={**os.environ, **(env or {})})
    return json.loads(out.stdout.strip().splitlines()[-1])


COMPILE_CODE = f"""
import json, sys, time
sys.path.insert(0, {str(REPO)!r})
import numpy as np
t0 = time.perf_counter()
import isr
t1 = time.perf_counter()
p = np.cumsum(np.random.default_rng(0).normal(0, 0.01, (217, 3)), axis=0)
isr.resample(p, np.arange(217) / 30)
t2 = time.perf_counter()
isr.resample(p, np.arange(217) / 30)
t3 = time.perf_counter()
print(json.dumps({{"import_s": t1 - t0, "first_call_s": t2 - t1, "warm_call_s": t3 - t2}}))
"""

MEMORY_CODE = """
import json, sys, tracemalloc
sys.path.insert(0, {repo!r})
import numpy as np
import isr

def status_kib(key):
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1])

data = np.load({path!r})
p, t = data["positions"], data["timestamps"]
isr.resample(p[:217], t[:217])
# Reset the peak-RSS mark (Linux >= 4.0) so import-time peaks do not hide the call's own peak.
with open("/proc/self/clear_refs", "w") as f:
    f.write("5")
before = status_kib("VmRSS")
r = isr.resample(p, t)
peak = status_kib("VmHWM")
tracemalloc.start()
isr.resample(p, t)
_, traced = tracemalloc.get_traced_memory()
tracemalloc.stop()
print(json.dumps({{"rss_delta_kib": peak - before, "tracemalloc_peak_b": traced}}))
"""


def measure_memory(positions: np.ndarray, timestamps: np.ndarray) -> dict | None:
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "trajectory.npz")
        np.savez(path, positions=positions, timestamps=timestamps)
        try:
            return _child(MEMORY_CODE.format(repo=str(REPO), path=path))
        except (subprocess.CalledProcessError, OSError, ValueError):
            return None


def time_kernel(positions, timestamps, repeats: int) -> float:
    isr.resample(positions, timestamps)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        isr.resample(positions, timestamps)
        runs.append(time.perf_counter() - start)
    return float(np.median(runs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="skip the oracle and the subprocess measurements")
    args = parser.parse_args()
    params = isr.ISRParams()

    compile_info = None
    if not args.quick:
        with tempfile.TemporaryDirectory() as cache_dir:
            compile_info = _child(COMPILE_CODE, {"NUMBA_CACHE_DIR": cache_dir})
        cached_info = _child(COMPILE_CODE)

    rows = []
    for n in SIZES:
        positions, timestamps = human_like_trajectory(n, seed=1)
        repeats = 20 if n <= 10_000 else 5
        kernel_s = time_kernel(positions, timestamps, repeats)
        prepared = prepare(positions, timestamps, params=params)
        result, evaluated = solve(prepared, params, "reference")
        uniform_ratio = isr.uniform(positions, 3).kept_ratio
        oracle_s = None
        match = None
        if n <= ORACLE_MAX_T and not args.quick:
            start = time.perf_counter()
            expected = oracle_indices(prepared.positions, prepared.prefix, params)
            oracle_s = time.perf_counter() - start
            match = expected == result.indices.tolist()
        memory = None
        if not args.quick:
            memory = measure_memory(positions, timestamps)
        rows.append((n, oracle_s, match, kernel_s, result.kept_ratio, uniform_ratio, evaluated / n, memory))

    print(f"ISR benchmark: human-like {FPS:.0f} Hz trajectories, ISRParams() = (d_target 0.05, λ_vel 1.0, "
          f"λ_acc 0.01), numpy {np.__version__}, {os.cpu_count()} CPUs\n")
    print("| T | oracle (double loop) | same indices | numba kernel (warm) | speed-up | kept ratio | 3× kept "
          "| pairs evaluated / frame | peak RSS Δ | numpy peak (tracemalloc) |")
    print("|---:|---:|:---:|---:|---:|---:|---:|---:|---:|---:|")
    for n, oracle_s, match, kernel_s, ratio, uni, per_frame, memory in rows:
        oracle = f"{oracle_s:.2f} s" if oracle_s is not None else f"skipped (T > {ORACLE_MAX_T:,}, O(T²))"
        same = "—" if match is None else ("yes" if match else "**NO**")
        speedup = f"{oracle_s / kernel_s:,.0f}×" if oracle_s is not None else "—"
        rss = f"{memory['rss_delta_kib'] / 1024:.1f} MiB" if memory else "—"
        traced = f"{memory['tracemalloc_peak_b'] / 2**20:.1f} MiB" if memory else "—"
        print(f"| {n:,} | {oracle} | {same} | {kernel_s * 1e3:.2f} ms | {speedup} | {ratio:.3f} | {uni:.3f} "
              f"| {per_frame:.1f} | {rss} | {traced} |")
    if compile_info:
        print(f"\nFirst call in a fresh interpreter, empty NUMBA_CACHE_DIR (JIT compile): "
              f"{compile_info['first_call_s']:.2f} s (warm call {compile_info['warm_call_s'] * 1e3:.2f} ms, "
              f"`import isr` {compile_info['import_s']:.2f} s).")
        print(f"First call with the on-disk numba cache (cache=True): {cached_info['first_call_s']:.2f} s.")
    print("\nTargets: T = 2 000 under 10 ms; T = 108 000 under 1 s; memory linear in T.")

    # λ_acc = 0 has no pruning bound: the exact DP is O(T²); max_span bands it (approximate).
    print("\nλ_acc = 0 (no pruning bound): exact full DP vs banded `max_span=90` (3 s at 30 Hz)\n")
    print("| T | full DP (exact) | max_span=90 | same indices | kept ratio (full) |")
    print("|---:|---:|---:|:---:|---:|")
    no_acc = isr.ISRParams(lambda_acc=0.0)
    for n in (2_000, 10_000) if args.quick else (2_000, 10_000, 30_000):
        positions, timestamps = human_like_trajectory(n, seed=1)
        isr.resample(positions[:50], timestamps[:50], params=no_acc, max_span=90)
        start = time.perf_counter()
        full = isr.resample(positions, timestamps, params=no_acc)
        full_s = time.perf_counter() - start
        start = time.perf_counter()
        banded = isr.resample(positions, timestamps, params=no_acc, max_span=90)
        banded_s = time.perf_counter() - start
        same = "yes" if full.indices.tolist() == banded.indices.tolist() else "no"
        print(f"| {n:,} | {full_s * 1e3:.1f} ms | {banded_s * 1e3:.2f} ms | {same} | {full.kept_ratio:.3f} |")


if __name__ == "__main__":
    main()
