"""Replay on the simulated arm: how closely the follower tracks a recorded episode, raw vs
standardized copy, at the recorded pace vs the dataset's pace.

Usage:  .venv/bin/python benchmarks/bench_replay.py [--episodes 2] [--workdir DIR]

The simulated rig records `--episodes` demonstrations of the synthetic operator with the recording
daemon (`isr-teleop record --headless`, as a lab runs it), then each episode is replayed from both
copies at both paces through `app.recording.replay.play` on the simulated Piper. Reported per run:
duration (and speed-up against the recording), peak joint speed, the follower's tracking error
(measured joints against the recorded motion delayed by the arm's own lag, max; see
`app.recording.replay.tracking_error`), the lag, and how far the joint and step limits
moved the motion from the recorded one (max). Target: tracking error < 0.02 rad at the recorded pace.
"""

from __future__ import annotations

import argparse
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(1, str(REPO / "tests"))

TARGET_TRACKING_RAD = 0.02


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--workdir", type=Path, default=None)
    args = parser.parse_args()

    from dataclasses import replace

    from app.config import load_config, with_overrides
    from app.frontends.daemon_process import daemon_command
    from app.recording.replay import load_plan, play
    from app.recording.rig import Rig
    from app.startup import configure_process

    configure_process(log_level=None)
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="bench_replay_"))
    socket_path = Path(tempfile.mkdtemp(prefix="isr-replay-")) / "daemon.sock"
    command = daemon_command(config_path=None, root=workdir, name="replay", socket_path=socket_path,
                             episodes=args.episodes)
    started = time.monotonic()
    subprocess.run(command, check=True, capture_output=True)
    print(f"recorded {args.episodes} episode(s) in {time.monotonic() - started:.0f} s: {shlex.join(command[3:])}",
          file=sys.stderr)
    config = with_overrides(load_config(), root=workdir, name="replay")
    config = replace(config, follower=replace(config.follower, channel=f"bench-replay-{time.monotonic_ns()}"))

    print(f"Command: `{shlex.join([sys.executable, *sys.argv])}`\n")
    print("| episode | copy | pace | actions | duration (s) | × recorded | peak joint speed (rad/s) | "
          f"max tracking error (rad), target < {TARGET_TRACKING_RAD} at the recorded pace | arm lag (ms) | "
          "max limit deviation (rad) |")
    print("|---:|---|---|---:|---:|---:|---:|---:|---:|---:|")
    for episode in range(args.episodes):
        for copy in ("raw", "isr"):
            for pace in ("recorded", "dataset"):
                plan = load_plan(config, workdir / "replay" / copy, episode, pace=pace)
                rig = Rig(config)
                try:
                    rig.connect(follower_only=True)
                    result = play(config, plan, rig)
                finally:
                    rig.disconnect()
                error = result["max_tracking_error_rad"]
                mark = (" ✓" if error < TARGET_TRACKING_RAD else " ✗") if pace == "recorded" else ""
                print(f"| {episode} | {copy} | {pace} | {len(plan.actions)} | {plan.duration_s:.1f} | "
                      f"{plan.speed_up:.1f} | {plan.peak_joint_speed_rad_s:.2f} | {error:.4f}{mark} | "
                      f"{result['lag_s'] * 1e3:.0f} | {result['max_limit_deviation_rad']:.4f} |")
    print(f"\ndatasets in {workdir}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
