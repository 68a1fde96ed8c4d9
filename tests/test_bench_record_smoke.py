"""The recording benchmark still runs end to end (the daemon headless and with the TUI attached, and
LeRobot's write path; 3 s episodes, e-stops) and shuts down cleanly. As in the other recording tests,
its cameras are 320x240 (a quarter of the rig's rendering and encoding, the same code paths) and the
follower ramps to the leader in 0.5 s at each engage (three times a run with its e-stops)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_bench_record_runs_every_write_path_front_end_and_placement(tmp_path):
    out = tmp_path / "bench.json"
    # A subprocess, as the benchmark is run: it starts a worker process per run, one after the other
    # (three whole rigs at once on two cores starve each other: LeRobot's PNG path then records too
    # few ticks to check, however the product behaves).
    # Three runs cover both write paths, both front ends and both places the simulators run in.
    runs = "isr-teleop:headless@in-process,isr-teleop:tui@own,lerobot@own"
    proc = subprocess.Popen(
        [sys.executable, str(REPO / "benchmarks" / "bench_record.py"), "--durations", "3", "--warmup-s", "0",
         "--estop-trials", "2", "--runs", runs, "--retries", "6", "--camera-size", "320x240",
         "--engage-ramp-s", "0.5",
         "--workdir", str(tmp_path / "work"),
         "--json", str(out)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=240)
    except subprocess.TimeoutExpired:
        proc.terminate()  # SIGTERM: the benchmark stops its workers and their daemons (a SIGKILL would orphan them)
        stdout, stderr = proc.communicate(timeout=120)
        raise AssertionError("the benchmark did not finish in 240 s: " + stdout + stderr[-4000:]) from None
    assert proc.returncode == 0, stdout + stderr[-4000:]
    assert ("| metric | target | isr-teleop headless · sims in-process 3 s | isr-teleop + TUI · sim-rig process 3 s "
            "| LeRobot default · sim-rig process 3 s |" in stdout)
    assert "Command: `" in stdout and "nproc" in stdout and "Load average" in stdout
    assert "2 cameras 320×240 (--camera-size: not the rig's, the figures are not comparable) at 30 Hz" in stdout
    assert "RSS flat in episode length" in stdout
    assert "| leader sample age at the tick p99 / max (ms) |" in stdout
    assert "| isr-teleop + TUI · sim-rig process | 2 |" in stdout  # the e-stop latency table
    assert ("| standardized copy's video (meta/isr.json); its frames selected | remux at gop 1; during the raw save "
            "| remux (raw gop 1); during the raw save | remux (raw gop 1); during the raw save | n/a |") in stdout
    assert "| raw video, both cameras (MB per minute) |" in stdout
    assert "| ticks > 10 ms late during a machine-wide stall; worst of the other late ticks |" in stdout
    assert ("| machine speed while recording; save → copy done (median / slowest, × the run's fastest; the probe "
            "loop's median CPU time) |") in stdout

    report = json.loads(out.read_text())
    assert report["machine"]["nproc"] >= 1 and len(report["loadavg_start"]) == 3
    runs = report["results"]
    assert list(runs) == ["isr-teleop:headless@in-process", "isr-teleop:tui@own", "lerobot@own"]
    assert all(run["error"] is None for run in runs.values()), {k: r["error"] for k, r in runs.items()}
    for name, run in runs.items():
        episode = run["episodes"][0]
        assert 60 <= episode["frames"] <= 100, name  # ~90 ticks of 30 Hz
        assert set(episode["period_error_ms"]) == {"p50_ms", "p99_ms", "max_ms"}
        assert set(episode["camera_skipped_frames"]) == {"front", "wrist"}
        assert episode["save_to_ready_s"] > 0
        assert episode["cpu_recording"]["cores"] > 0
        assert episode["rss"]["peak_mb"] > 0 and episode["rss"]["end_mb"] > 0
    for name in ("isr-teleop:headless@in-process", "isr-teleop:tui@own"):
        episode, estops = runs[name]["episodes"]
        assert episode["copy_done_s"] >= episode["save_to_ready_s"] > 0
        assert 2 <= episode["isr_kept"] <= episode["isr_total"]
        assert episode["copy_selected_early"] is True
        assert 0 < episode["machine_speed_recording"]["median"] <= 1
        assert episode["machine_speed_recording"]["median_loop_ms"] > 0
        assert episode["process_cpu"]["processes"]["daemon"] > 0
        assert episode["gop"] == 1 and episode["copy_video"] == "remux"  # sim.toml: all-intra raw video
        assert episode["machine_stalls"]["during_stall"] is not None  # the daemon's clock was matched
        assert episode["raw_video_mb_per_min"] > 0 and episode["encoder_cores"] > 0
        assert len(estops["estop_latency_ms"]) == 2 and all(v > 0 for v in estops["estop_latency_ms"])
    processes = runs["isr-teleop:tui@own"]["episodes"][0]["process_cpu"]["processes"]
    assert processes["tui"] > 0 and processes["sim-rig"] > 0  # the simulators' CPU is the sim-rig's
    assert "sim-rig" not in runs["isr-teleop:headless@in-process"]["episodes"][0]["process_cpu"]["processes"]


def test_gops_and_placements_give_one_run_each():
    sys.path.insert(0, str(REPO / "benchmarks"))
    import bench_record

    args = bench_record.parse_args(["--gops", "1,2", "--modes", "isr-teleop", "--sim-rig", "own"])
    assert args.runs == ["isr-teleop:headless@gop1@own", "isr-teleop:headless@gop2@own", "isr-teleop:tui@own"]
    assert [bench_record.run_title(r) for r in args.runs] == [
        "isr-teleop headless gop 1 · sim-rig process", "isr-teleop headless gop 2 · sim-rig process",
        "isr-teleop + TUI · sim-rig process"]
    assert bench_record.run_gop("isr-teleop:headless@gop2@own", 1) == 2
    assert bench_record.run_gop("isr-teleop:tui@in-process", 1) == 1
    assert bench_record.run_parts("isr-teleop:headless@gop2@in-process") == ("isr-teleop:headless", 2, "in-process")
    assert bench_record.parse_args([]).runs == list(bench_record.RUNS)  # each write path in each placement
    assert bench_record.parse_args(["--frontends", "headless", "--modes", "isr-teleop"]).runs == [
        "isr-teleop:headless@own", "isr-teleop:headless@in-process"]
    config = bench_record._sim_config_text(REPO, name="n", socket_path=REPO / "s.sock", channel="c", idle_s=1.0,
                                           press_buttons=False, gop=2, placement="in-process",
                                           runtime_dir=Path("/tmp/x"))
    assert "\ngop = 2\n" in config and "\nin_recording_process = true\n" in config
    assert '\nruntime_dir = "/tmp/x"\n' in config
    assert config.count("\nwidth = 640\n") == 2 and config.count("\nheight = 480\n") == 2  # the rig's
    small = bench_record._sim_config_text(REPO, name="n", socket_path=REPO / "s.sock", channel="c", idle_s=1.0,
                                          press_buttons=False, camera_size=(320, 240), engage_ramp_s=0.5)
    assert small.count("\nwidth = 320\n") == 2 and small.count("\nheight = 240\n") == 2
    assert "\nwidth = 640\n" not in small and "\nengage_ramp_s = 0.5\n" in small
    assert "\nengage_ramp_s = 2.0 " in config  # config/sim.toml's, its comment kept
    assert bench_record.parse_args(["--camera-size", "320x240"]).camera_size == (320, 240)
    assert bench_record.parse_args([]).camera_size == (640, 480)
    for too_small in ("200x100", "320x20", "wide"):  # narrower, or lower, than a frame stamp; no size
        with pytest.raises(SystemExit):
            bench_record.parse_args(["--camera-size", too_small])


def test_late_ticks_at_a_machine_stall_are_told_apart_from_the_others():
    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_record import MachineStallProbe

    probe = MachineStallProbe()  # not started: its record of stalls is set by hand
    probe.stalls = [(105.0, 0.06), (230.0, 0.05)]
    attributed = probe.attribute(100.0, [[5.1, 58.0], [60.0, 12.0], [131.0, 30.0]])
    assert attributed["during_stall"] == 1 and attributed["worst_other_ms"] == 30.0  # 131 s is 1 s after one
    assert attributed["stalls"] == [[5.0, 60.0], [130.0, 50.0]]
    assert probe.attribute(None, [[1.0, 20.0]])["during_stall"] is None
