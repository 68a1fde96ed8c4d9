"""The driver benchmark still runs end to end (every mode, very short windows) and shuts down cleanly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_bench_drivers_runs_all_modes(tmp_path):
    out = tmp_path / "bench.json"
    # A subprocess: the benchmark sets the GIL switch interval and a SIGTERM handler for its process.
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "bench_drivers.py"), "--seconds", "0.8", "--warmup", "0.3",
         "--trials", "3", "--isolated", "--json", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert ("| metric | target | all devices | all devices, sim-rig process | leader alone | follower alone "
            "| cameras alone |" in proc.stdout)
    assert "nproc" in proc.stdout and "Command: `" in proc.stdout

    results = {r["name"]: r for r in json.loads(out.read_text())["results"]}
    for name in ("all devices", "all devices, sim-rig process"):
        combined = results[name]
        assert combined["leader"]["samples_hz"] > 50, name  # 200 Hz target; generous for a loaded CI machine
        assert combined["follower"]["frames_hz"] > 1000, name  # 3040 frames/s target
        assert combined["follower"]["trials"] >= 1, name
        assert 0 < combined["follower"]["latency_p50_ms"] < 200, name
        for view in ("front", "wrist"):
            assert combined["cameras"][view]["fps"] > 10, (name, view)
            assert combined["cameras"][view]["render_p50_ms"] > 0, (name, view)
    in_process, own = results["all devices"]["cpu"], results["all devices, sim-rig process"]["cpu"]
    for label in ("AliciaD poll", "SimAliciaD serve", "Piper CAN notifier", "SimPiper CAN notifier",
                  "SimPiper stream", "Camera front capture (+ sim render)", "Camera wrist capture (+ sim render)"):
        assert label in in_process, label
    # With the simulators in their own process, this one holds the drivers alone.
    for label in ("AliciaD poll", "Piper CAN notifier", "Camera front capture (shared memory)",
                  "Camera wrist capture (shared memory)", "sim-rig process"):
        assert label in own, label
    assert not any(label.startswith(("SimAliciaD", "SimPiper CAN")) for label in own)
    assert set(results["leader alone"]) >= {"leader"} and "follower" not in results["leader alone"]
    assert "cameras" in results["cameras alone"] and "leader" not in results["cameras alone"]
