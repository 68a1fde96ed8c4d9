"""`isr-teleop`: the command line of the product."""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from app.config import ConfigError, load_config, with_overrides
from app.startup import configure_process


def _config_from(args) -> "object":
    config = load_config(args.config)
    return with_overrides(config, root=getattr(args, "root", None), name=getattr(args, "name", None))


def _with_socket(config, socket: str | None):
    if not socket:
        return config
    from dataclasses import replace

    return replace(config, daemon=replace(config.daemon, socket_path=Path(socket).expanduser().resolve()))


def _cmd_record(args) -> int:
    if not args.headless:
        print("error: `record` runs the headless daemon; pass --headless (the TUI is `isr-teleop tui`)",
              file=sys.stderr)
        return 2
    from app.frontends.daemon import run_daemon

    config = _with_socket(_config_from(args), args.socket)
    return run_daemon(config, episodes=args.episodes, launched_by=args.launched_by)


def _cmd_ctl(args) -> int:
    from app.frontends.control import ControlError, send_command
    from app.recording.commands import COMMANDS

    path = Path(args.socket) if args.socket else load_config(args.config).daemon.socket_path
    spec = COMMANDS[args.command]
    request = {a.name: getattr(args, a.name) for a in spec.args if getattr(args, a.name, None) is not None}
    try:
        if args.command == "subscribe":
            return _ctl_subscribe(path, request, args.count)
        reply = send_command(path, args.command, **request)
    except ControlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1


def _ctl_subscribe(path: Path, request: dict, count: int | None) -> int:
    """Prints the stream as JSON lines until Ctrl-C or ``count`` lines."""
    from app.frontends.control import connect, encode

    with connect(path, 5.0) as sock:
        sock.settimeout(None)
        sock.sendall(encode({"cmd": "subscribe", **request}))
        printed = 0
        for line in sock.makefile("rb"):
            sys.stdout.write(line.decode())
            sys.stdout.flush()
            printed += 1
            if count is not None and printed >= count:
                break
    return 0


def _cmd_replay(args) -> int:
    from app.recording.replay import run_replay

    config = _config_from(args)
    return run_replay(config, root=Path(args.root), name=args.name, episode=args.episode, copy=args.copy,
                      pace=args.pace, dry_run=args.dry_run, assume_yes=args.yes)


def _cmd_tui(args) -> int:
    from app.frontends.tui.app import run_tui

    if args.attach:
        socket_path = Path(args.socket) if args.socket else load_config(args.config).daemon.socket_path
        return run_tui(socket_path=socket_path, attach=True)
    config = _with_socket(_config_from(args), args.socket)
    return run_tui(socket_path=config.daemon.socket_path, attach=False, config=config, config_path=args.config)


def _device_scheduler(spec):
    """The product's thread-scheduling policy for the simulated devices' threads, from the spec."""
    from app.recording.scheduling import schedule_threads

    def schedule(threads: dict[str, int]) -> str:
        return schedule_threads(threads, realtime_priority=spec.device_realtime_priority,
                                nice=spec.device_nice).summary()

    return schedule


def _cmd_sim_rig(args) -> int:
    """The simulated devices in this process until stopped (record, tui and demo start it themselves)."""
    from drivers.cameras import CameraError
    from drivers.unix_can import UnixCanHubError
    from sim_drivers.rig import run_sim_rig
    from sim_drivers.rig_publication import SimRigError
    from sim_drivers.rig_spec import SimRigSpec, SimRigSpecError

    try:
        if args.spec is not None:
            spec = SimRigSpec.read(args.spec)
        else:
            from app.recording.sim_rig import spec_for

            config = load_config(args.config)
            if not config.simulated:
                print(f"config error: {config.source}: rig.simulated = false: this config is a real rig", file=sys.stderr)
                return 2
            spec = spec_for(config)
        return run_sim_rig(spec, owner_pid=args.owner_pid, announce=lambda text: print(text, flush=True),
                           schedule=_device_scheduler(spec))
    except (SimRigError, SimRigSpecError, UnixCanHubError, CameraError, OSError) as exc:
        print(f"sim-rig error: {exc}", file=sys.stderr)
        return 1


def _cmd_devices(args) -> int:
    from app.frontends.devices import run_devices

    return run_devices(load_config(args.config), as_json=args.json, do_probe=not args.no_probe,
                       timeout_s=args.timeout)


def _cmd_demo(args) -> int:
    from app.frontends.demo import run_demo

    return run_demo(config_path=args.config, root=args.root, episodes=args.episodes)


def _position_source_from(args, info: dict, stats: dict):
    from app.standardize.sources import parse_slice, resolve_position_source

    return resolve_position_source(
        info["features"],
        ee_feature=args.ee_feature,
        ee_columns=parse_slice(args.ee_slice) if args.ee_slice else None,
        state_feature=args.state_feature,
        joint_columns=parse_slice(args.joint_slice) if args.joint_slice else None,
        joints_in_degrees=args.joints_in_degrees,
        gripper=args.gripper,
        gripper_max=args.gripper_max,
        stats=stats,
        robot_type=info.get("robot_type"),
        piper_fk=args.piper_fk,
    )


def _selector_from(args, root: Path):
    """The selector the flags describe for the dataset at `root`; says where positions and the
    gripper scale come from when they are not named."""
    from app.standardize.resample import read_source_info, read_source_stats
    from app.standardize.sources import isr_settings_from_config, make_selector

    info = read_source_info(root)
    source = _position_source_from(args, info, read_source_stats(root))
    if source.positions_from_kinematics:
        print(f"positions: {source.describe_positions()} (the dataset has no end-effector feature; robot type "
              f"{info.get('robot_type')!r})", file=sys.stderr)
    if source.gripper_feature is not None and args.gripper_max is None:
        print(f"gripper: {source.describe_gripper()} (fully open = {source.gripper_max:g}, {source.gripper_max_source})",
              file=sys.stderr)
    settings = isr_settings_from_config(load_config(args.config), args.task)
    return make_selector(
        settings, source, d_target=args.d_target, lambda_vel=args.lambda_vel,
        lambda_acc=args.lambda_acc, keyframes=args.keyframes, gripper_threshold=args.gripper_threshold,
        use_capture_times=False if args.frame_times else None)


def _cmd_resample(args) -> int:
    from app.standardize.errors import ExecutorUnavailableError
    from app.standardize.resample import check_executor, resample_dataset

    try:
        if args.workers is not None and args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
        if args.retries is not None and args.retries < 0:
            raise ValueError(f"--retries must be 0 or more, got {args.retries}")
        check_executor(args.executor, args.address)  # a missing Ray or a dead address: said before any work
        selector = _selector_from(args, args.src)
    except (ExecutorUnavailableError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    config = load_config(args.config)
    bar = None

    def on_pending(pending: int, done: int) -> None:
        nonlocal bar
        if done:
            print(f"{args.dst}: {done} episode(s) already standardized; {pending} to go", file=sys.stderr)
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=pending, unit="episode", desc="resample", file=sys.stderr)

    def progress(episode) -> None:
        if bar is not None:
            bar.set_postfix_str(f"episode {episode.episode_index}: kept {episode.kept}/{episode.total}")
            bar.update(1)

    try:
        result = resample_dataset(args.src, args.dst, selector, workers=args.workers, executor=args.executor,
                                  address=args.address, retries=args.retries,
                                  vcodec=args.vcodec or config.dataset.video_codec,
                                  crf=args.crf if args.crf is not None else config.dataset.crf,
                                  progress=progress, on_pending=on_pending, video=args.video)
    except ExecutorUnavailableError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        if bar is not None:
            bar.close()
            bar = None
        print(f"interrupted: {args.dst} keeps the episodes finished so far; rerun the same command to continue",
              file=sys.stderr)
        return 130
    finally:
        if bar is not None:
            bar.close()
    ratio = f" ({result.kept_ratio:.1%})" if result.total_frames else ""
    where = " on Ray" if args.executor == "ray" else ""
    appending = (f" (appending {1000 * result.median_append_seconds:.0f} ms per episode, median)"
                 if result.append_seconds else "")
    print(f"standardized {len(result.written)} episode(s) ({result.already_done} were already done) with "
          f"{min(result.workers, max(1, len(result.written)))} worker(s){where}: kept {result.kept_frames} of "
          f"{result.total_frames} frames{ratio} in {result.seconds:.1f} s{appending} -> {result.dst}")
    return 0


def _cmd_report(args) -> int:
    from app.standardize.report import build_report, find_dataset, parse_operators

    try:
        root = find_dataset(args.root)
        selector = _selector_from(args, root)
        operators = parse_operators(args.operators) if args.operators else None
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = args.out or Path.cwd() / f"isr-report-{root.parent.name if root.name == 'raw' else root.name}"
    report = build_report(root, out, selector, operator_field=args.operator_field, operators=operators,
                          max_episodes=args.max_episodes, chord_m=args.chord_mm / 1000.0,
                          dp_epsilon_m=args.dp_mm / 1000.0, uniform_step=args.uniform_step)
    print(f"report on {report.episodes} episode(s) of {root}: {report.markdown}")
    return 0


def _add_selection_options(p) -> None:
    """Where positions, gripper and ISR parameters come from (resample and report)."""
    g = p.add_argument_group("positions and gripper")
    g.add_argument("--ee-feature", default=None,
                   help="end-effector position feature in metres (default: observation.ee_pos if present)")
    g.add_argument("--ee-slice", default=None, metavar="START:STOP", help="its xyz columns (default 0:3)")
    g.add_argument("--state-feature", default=None,
                   help="joint feature for Piper forward kinematics (default when there is no ee feature: "
                        "observation.state)")
    g.add_argument("--joint-slice", default=None, metavar="START:STOP",
                   help="the six Piper joints' columns in --state-feature (default 0:6)")
    g.add_argument("--joints-in-degrees", action="store_true", help="joints are in degrees (default radians)")
    g.add_argument("--gripper", default=None, metavar="FEATURE[:INDEX]|none",
                   help="gripper signal (default: the column named 'gripper' of the state feature, if any)")
    g.add_argument("--gripper-max", type=float, default=None,
                   help="gripper value when fully open, in the feature's unit (default: the Piper's 0.07 m stroke "
                        "when the dataset's values fit in it, else the largest value in its stats)")
    g.add_argument("--piper-fk", action="store_true",
                   help="use the Piper's kinematics on the joints although the dataset's robot type is not a Piper")
    i = p.add_argument_group("ISR parameters (default: the config's [isr] for its task)")
    i.add_argument("--config", type=Path, default=None, help="config with [isr] sections (default: config/sim.toml)")
    i.add_argument("--task", default=None, help="use [isr.tasks.TASK] of the config, e.g. push_t")
    i.add_argument("--d-target", type=float, default=None)
    i.add_argument("--lambda-vel", type=float, default=None)
    i.add_argument("--lambda-acc", type=float, default=None)
    i.add_argument("--keyframes", choices=("constrained", "reference", "none"), default=None)
    i.add_argument("--gripper-threshold", type=float, default=None)
    i.add_argument("--frame-times", action="store_true",
                   help="time from frame_index / fps even if the dataset has capture_time_ns")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="isr-teleop", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="subcommand", required=True)

    def add_common(p, *, dataset: bool = True):
        p.add_argument("--config", type=Path, default=None, help="rig config (default: config/sim.toml)")
        if dataset:
            p.add_argument("--root", type=Path, default=None, help="dataset root (overrides [dataset].root)")
            p.add_argument("--name", default=None, help="dataset name (overrides [dataset].name)")

    rec = sub.add_parser("record", help="record episodes (the headless daemon)")
    add_common(rec)
    rec.add_argument("--headless", action="store_true", help="run without UI, controlled by button and socket")
    rec.add_argument("--episodes", type=int, default=None, help="exit after K saved episodes")
    rec.add_argument("--socket", default=None, help="control socket path (overrides [daemon].socket_path)")
    rec.add_argument("--launched-by", default="cli", choices=("cli", "tui"), help=argparse.SUPPRESS)
    rec.set_defaults(func=_cmd_record)

    _add_ctl(sub)

    rep = sub.add_parser("replay", help="drive the follower through a recorded episode's actions")
    rep.add_argument("--root", required=True, help="dataset root")
    rep.add_argument("--name", required=True, help="dataset name")
    rep.add_argument("--episode", type=int, required=True)
    rep.add_argument("--copy", choices=("raw", "isr"), default="raw")
    rep.add_argument("--pace", choices=("recorded", "dataset"), default="recorded",
                     help="recorded: each action at its capture time, as the operator moved (default); "
                          "dataset: at frame_index / fps (the standardized copy then plays much faster)")
    rep.add_argument("--config", type=Path, default=None, help="rig config (default: the simulated rig)")
    rep.add_argument("--dry-run", action="store_true", help="check and print without moving")
    rep.add_argument("--yes", action="store_true",
                     help="do not ask before playing faster than recorded on the real rig")
    rep.set_defaults(func=_cmd_replay)

    tui = sub.add_parser("tui", help="record episodes from the operator's terminal UI",
                         description="The operator's screen, a client of the recording daemon: starts the daemon "
                                     "(unless one listens on the socket already) and attaches to it.")
    add_common(tui)
    tui.add_argument("--socket", default=None, help="control socket path (overrides [daemon].socket_path)")
    tui.add_argument("--attach", action="store_true",
                     help="only attach to a running daemon (e.g. under systemd); quitting leaves it running")
    tui.set_defaults(func=_cmd_tui)

    sim = sub.add_parser("sim-rig", help="run the simulated leader, follower, cameras and operator until stopped",
                         description="The simulated rig in a process of its own: the Alicia-D leader on a "
                                     "pseudo-terminal, the Piper on a CAN bus (python-can interface unix_can), the "
                                     "cameras in shared memory and the synthetic operator. It prints and publishes "
                                     "where each device is reached ([sim_rig].runtime_dir/sim-rig.json) and stops on "
                                     "SIGTERM or Ctrl-C. record, tui and demo start one themselves unless one runs.")
    sim.add_argument("--config", type=Path, default=None, help="rig config (default: config/sim.toml)")
    sim.add_argument("--spec", type=Path, default=None, help=argparse.SUPPRESS)  # written by a recording process
    sim.add_argument("--owner-pid", type=int, default=None, help=argparse.SUPPRESS)  # ends with that process
    sim.set_defaults(func=_cmd_sim_rig)

    dev = sub.add_parser("devices", help="list cameras, serial ports and CAN interfaces, and which is the rig's",
                         description="Lists RealSense cameras (serial, model, firmware, USB link), serial ports "
                                     "(USB ids; which answers as an Alicia-D) and CAN interfaces (state, bitrate; "
                                     "whether a Piper answers), probing read-only, and prints the config lines that "
                                     "select them. On the simulated rig (the default config) it shows the "
                                     "simulated devices too.")
    dev.add_argument("--config", type=Path, default=None,
                     help="rig config (default: config/sim.toml; give config/piper_alicia.toml on the real rig)")
    dev.add_argument("--json", action="store_true", help="machine-readable output")
    dev.add_argument("--no-probe", action="store_true", help="only list; send nothing to any device")
    dev.add_argument("--timeout", type=float, default=0.5, help="seconds to wait for each device's answer")
    dev.set_defaults(func=_cmd_devices)

    demo = sub.add_parser("demo", help="record three simulated episodes and print what was written")
    demo.add_argument("--config", type=Path, default=None)
    demo.add_argument("--root", type=Path, default=None)
    demo.add_argument("--episodes", type=int, default=3)
    demo.set_defaults(func=_cmd_demo)

    res = sub.add_parser("resample", help="write the ISR-standardized copy of a LeRobot v3.0 dataset",
                         description="Write the ISR-standardized copy of the LeRobot v3.0 dataset SRC_ROOT at "
                                     "DST_ROOT. Resumable: rerun the same command after an interruption.")
    res.add_argument("src", type=Path, metavar="SRC_ROOT", help="LeRobot v3.0 dataset directory (read only)")
    res.add_argument("dst", type=Path, metavar="DST_ROOT", help="standardized copy (created, or continued)")
    _add_selection_options(res)
    res.add_argument("--workers", type=int, default=None,
                     help="episodes built at once: pool processes or Ray tasks (default: one per two CPUs of "
                          "this machine, or of the Ray cluster)")
    res.add_argument("--executor", choices=("pool", "ray"), default="pool",
                     help="where episodes are built: a process pool on this machine (default) or Ray tasks "
                          "(needs isr-teleop[cluster])")
    res.add_argument("--address", default=None,
                     help="with --executor ray: 'auto' (the cluster this machine is part of), HOST:PORT of the head "
                          "node or ray://HOST:PORT; default: a new local Ray instance")
    res.add_argument("--retries", type=int, default=None, metavar="N",
                     help="tries after a failed one, per episode (default: 2 with Ray, 0 with the pool)")
    res.add_argument("--video", choices=("auto", "reencode"), default="auto",
                     help="auto (default): copy the kept frames' packets where the source videos are all-intra "
                          "(no decoding, no quality loss; their codec is kept), re-encode the rest; reencode: "
                          "re-encode every episode with --vcodec / --crf")
    res.add_argument("--vcodec", default=None, help="video codec of re-encoded episodes (default: the config's)")
    res.add_argument("--crf", type=int, default=None, help="video quality of re-encoded episodes (default: the config's)")
    res.add_argument("--no-progress", action="store_true", help="no progress bar")
    res.set_defaults(func=_cmd_resample)

    rpt = sub.add_parser("report", help="compare ISR with other resamplers on a dataset (Markdown + PNG plots)",
                         description="Compare ISR (reference and constrained keyframes), uniform Nx, "
                                     "equal-chord and Douglas-Peucker waypoints on the episodes of ROOT.")
    rpt.add_argument("root", type=Path, metavar="ROOT",
                     help="LeRobot v3.0 dataset directory, or a recorder dataset directory holding raw/")
    rpt.add_argument("--out", type=Path, default=None, help="output directory (default ./isr-report-NAME)")
    _add_selection_options(rpt)
    rpt.add_argument("--operator-field", default=None,
                     help="what names each episode's operator: 'task' (the episode's task string) or a "
                          "feature (its value on the first frame)")
    rpt.add_argument("--operators", default=None, metavar="A,B,C",
                     help="operators assigned cyclically by episode index (episode k -> name k mod n), e.g. "
                          "steady,hesitant,hurried for the simulated rig")
    rpt.add_argument("--max-episodes", type=int, default=None, help="only the first N episodes")
    rpt.add_argument("--uniform-step", type=int, default=3, help="the uniform baseline keeps every Nth frame")
    rpt.add_argument("--chord-mm", type=float, default=5.0, help="equal-chord spacing (default 5 mm)")
    rpt.add_argument("--dp-mm", type=float, default=5.0, help="Douglas-Peucker tolerance (default 5 mm)")
    rpt.set_defaults(func=_cmd_report)
    return parser


def _add_ctl(sub) -> None:
    """`isr-teleop ctl <command>`: one sub-command per entry of the daemon's command table."""
    from app.recording.commands import COMMANDS

    ctl = sub.add_parser("ctl", help="send a command to a running daemon",
                         description="Send one command to the recording daemon and print its JSON reply.")
    ctl.add_argument("--config", type=Path, default=None, help="config naming the socket (default: config/sim.toml)")
    ctl.add_argument("--socket", default=None, help="control socket path (overrides the config's)")
    ctl.set_defaults(func=_cmd_ctl)
    commands = ctl.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for spec in COMMANDS.values():
        p = commands.add_parser(spec.name, help=spec.help, description=spec.help)
        for arg in spec.args:
            if arg.required:
                p.add_argument(arg.name, type=arg.kind, choices=arg.choices, help=arg.help)
            elif arg.choices is not None and arg.kind is str:
                p.add_argument(arg.name, nargs="?", default=None, choices=arg.choices, help=arg.help)
            else:
                p.add_argument(f"--{arg.name.replace('_', '-')}", dest=arg.name, type=arg.kind, default=None,
                               help=f"{arg.help} (default {arg.default})")
        if spec.name == "subscribe":
            p.add_argument("--count", type=int, default=None, help="stop after this many lines")
        # Global options are accepted after the command too.
        p.add_argument("--config", type=Path, default=argparse.SUPPRESS, help=argparse.SUPPRESS)
        p.add_argument("--socket", default=argparse.SUPPRESS, help=argparse.SUPPRESS)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    # The sim-rig process starts with every recording on the simulated rig: it loads no media stack.
    configure_process(logging.DEBUG if args.verbose else logging.INFO, media=args.func is not _cmd_sim_rig)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - known operator-facing errors get one clear line
        from app.datasets.errors import DatasetError
        from app.frontends.control import ControlError
        from drivers.alicia_d import AliciaDError
        from drivers.cameras import CameraError
        from drivers.piper import PiperError
        from sim_drivers.rig_publication import SimRigError

        if isinstance(exc, DatasetError):
            print(f"dataset error: {exc}", file=sys.stderr)
            return 1
        if isinstance(exc, ControlError):
            print(f"error: {exc}", file=sys.stderr)
            return 1
        if isinstance(exc, (AliciaDError, PiperError, CameraError, SimRigError)):
            print(f"rig error: {exc}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
