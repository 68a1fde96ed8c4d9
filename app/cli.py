"""`isr-teleop`: the command line of the product."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from app.config import ConfigError, load_config, with_overrides

LOG_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"


def _setup_logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.DEBUG if verbose else logging.INFO, format=LOG_FORMAT)
    # Datasets live on local disk: never reach for the Hub, and no per-save progress bars.
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")
    # Third-party chatter (datasets, PyAV, numba) is not the operator's concern.
    for noisy in ("numba", "datasets", "urllib3", "huggingface_hub", "PIL", "fsspec", "libav",
                  "lerobot.configs.video"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    quiet_ffmpeg()


def quiet_ffmpeg() -> None:
    """libx264 prints per-stream statistics at INFO through FFmpeg's own logger on every close."""
    try:
        import av

        av.logging.set_level(av.logging.ERROR)
        av.logging.set_libav_level(av.logging.ERROR)
    except ImportError:
        pass


def _config_from(args) -> "object":
    config = load_config(args.config)
    return with_overrides(config, root=getattr(args, "root", None), name=getattr(args, "name", None))


def _cmd_record(args) -> int:
    if not args.headless:
        print("error: `record` runs the headless daemon; pass --headless", file=sys.stderr)
        return 2
    from app.daemon import run_daemon

    config = _config_from(args)
    if args.socket:
        from dataclasses import replace

        config = replace(config, daemon=replace(config.daemon, socket_path=Path(args.socket)))
    return run_daemon(config, episodes=args.episodes)


def _cmd_ctl(args) -> int:
    from app.control import ControlError, send_command

    if args.socket:
        path = Path(args.socket)
    else:
        path = load_config(args.config).daemon.socket_path
    try:
        reply = send_command(path, args.command)
    except ControlError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    print(json.dumps(reply, indent=2))
    return 0 if reply.get("ok") else 1


def _cmd_replay(args) -> int:
    from app.replay import run_replay

    config = _config_from(args)
    return run_replay(config, root=Path(args.root), name=args.name, episode=args.episode, copy=args.copy,
                      dry_run=args.dry_run)


def _cmd_demo(args) -> int:
    from app.demo import run_demo

    return run_demo(config_path=args.config, root=args.root, episodes=args.episodes)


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
    rec.set_defaults(func=_cmd_record)

    ctl = sub.add_parser("ctl", help="send a command to a running daemon")
    ctl.add_argument("command", choices=("start", "save", "discard", "estop", "status", "reset", "engage",
                                         "disengage"))
    ctl.add_argument("--config", type=Path, default=None)
    ctl.add_argument("--socket", default=None)
    ctl.set_defaults(func=_cmd_ctl)

    rep = sub.add_parser("replay", help="drive the follower through a recorded episode's actions")
    rep.add_argument("--root", required=True, help="dataset root")
    rep.add_argument("--name", required=True, help="dataset name")
    rep.add_argument("--episode", type=int, required=True)
    rep.add_argument("--copy", choices=("raw", "isr"), default="raw")
    rep.add_argument("--config", type=Path, default=None, help="rig config (default: the simulated rig)")
    rep.add_argument("--dry-run", action="store_true", help="check and print without moving")
    rep.set_defaults(func=_cmd_replay)

    demo = sub.add_parser("demo", help="record three simulated episodes and print what was written")
    demo.add_argument("--config", type=Path, default=None)
    demo.add_argument("--root", type=Path, default=None)
    demo.add_argument("--episodes", type=int, default=3)
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.verbose)
    try:
        return args.func(args)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # noqa: BLE001 - known operator-facing errors get one clear line
        from app.datasets import DatasetError
        from drivers.alicia_d import AliciaDError
        from drivers.cameras import CameraError
        from drivers.piper import PiperError

        if isinstance(exc, DatasetError):
            print(f"dataset error: {exc}", file=sys.stderr)
            return 1
        if isinstance(exc, (AliciaDError, PiperError, CameraError)):
            print(f"rig error: {exc}", file=sys.stderr)
            return 1
        raise
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
