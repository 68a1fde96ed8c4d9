"""The recording benchmark still runs end to end (both write paths, 3 s episodes) and shuts down cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_record_runs_both_write_paths(tmp_path):
    out = tmp_path / "bench.json"
    # A subprocess, as the benchmark is run: it starts a worker process per write path, and the
    # session sets the GIL switch interval for its process. --parallel keeps this under 40 s; the
    # figures of a parallel run are not comparable, only its completeness is checked here.
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_record.py"), "--durations", "3", "--warmup-s", "0",
         "--parallel", "--workdir", str(tmp_path / "work"), "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr[-4000:]
    assert "| metric | target | isr-teleop 3 s | LeRobot default 3 s |" in proc.stdout
    assert "Command: `" in proc.stdout and "nproc" in proc.stdout and "Load average" in proc.stdout
    assert "RSS flat in episode length" in proc.stdout

    report = json.loads(out.read_text())
    assert report["machine"]["nproc"] >= 1 and len(report["loadavg_start"]) == 3
    ours, baseline = report["results"]["isr-teleop"], report["results"]["lerobot"]
    assert ours["error"] is None and baseline["error"] is None
    for run in (ours, baseline):
        (episode,) = run["episodes"]
        assert 60 <= episode["frames"] <= 95  # ~90 ticks of 30 Hz
        assert set(episode["period_error_ms"]) == {"p50_ms", "p99_ms", "max_ms"}
        assert set(episode["camera_skipped_frames"]) == {"front", "wrist"}
        assert episode["save_to_ready_s"] > 0
        assert episode["cpu_recording"]["cores"] > 0
        assert episode["rss"]["peak_mb"] > 0 and episode["rss"]["end_mb"] > 0
    (episode,) = ours["episodes"]
    assert episode["copy_done_s"] >= episode["save_to_ready_s"] > 0
    assert 2 <= episode["isr_kept"] <= episode["isr_total"]
