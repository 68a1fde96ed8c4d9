"""The simulated rig as a process of its own (`isr-teleop sim-rig`): the Alicia-D leader on a
pseudo-terminal, the Piper on a `unix_can` bus, the cameras in shared memory, and the synthetic
operator moving the leader, until stopped.

The recording process reaches these only through the transports a real rig has: a serial port,
a CAN bus (python-can interface ``unix_can``) and a frame source, so it carries exactly what it
carries on the real rig. Where each device is reached is published in the runtime directory
(`rig_publication`); faults are injected over the control socket (`rig_control`), e.g.
``{"cmd": "inject", "device": "follower", "fault": "silence", "args": {"seconds": 1}}``.

The operator's clock lives here: its day starts when the process starts and again on the
``operator restart`` command, which a recording process sends once its devices are connected.
"""

from __future__ import annotations

import gc
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from drivers.unix_can import INTERFACE_NAME, UnixCanHub, check_socket_path, ensure_registered
from sim_drivers import rig_publication as pub
from sim_drivers.alicia_d import LeaderPose, SimAliciaD
from sim_drivers.camera import SimScene
from sim_drivers.camera_feed import CameraFeed
from sim_drivers.operator import SyntheticOperator
from sim_drivers.piper import FAULTS as FOLLOWER_FAULTS
from sim_drivers.piper import SimPiper
from sim_drivers.rig_control import SimRigControlServer
from sim_drivers.rig_spec import SimRigSpec

log = logging.getLogger(__name__)

COMMANDS = ("hello", "status", "inject", "camera", "operator", "stop")
LEADER_FAULTS = ("garbage", "bitflip", "truncate", "silence", "bad_raw", "gripper_raw", "error_reply")
CAMERA_ACTIONS = ("unplug", "replug", "stall")
OWNER_POLL_S = 0.2
SWITCH_INTERVAL_S = 0.001


class OperatorClock:
    """Operator time: seconds since its day started, times ``time_scale``."""

    def __init__(self, time_scale: float) -> None:
        self.time_scale = float(time_scale)
        self.started = time.monotonic()

    def restart(self) -> None:
        self.started = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self.started) * self.time_scale


def _jsonable(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    return value


def _leader_link_target(leader: SimAliciaD) -> str:
    """What the published leader port points to: this process's own descriptor of the pty, so the
    link leads nowhere once the process is gone (as /dev/serial/by-id/... after an unplug) and never
    to another program's terminal that reuses the pty number."""
    candidate = f"/proc/{os.getpid()}/fd/{leader.slave_fd}"
    if leader.slave_fd is not None and os.path.exists(candidate):
        return candidate
    return leader.port


class SimulatedRig:
    """Runs the devices of ``spec`` in this process; `start()`, then `stop()` (or `run()`)."""

    def __init__(self, spec: SimRigSpec, *, owner_pid: int | None = None,
                 schedule: Callable[[dict[str, int]], str] | None = None) -> None:
        """``schedule(threads)`` applies the spec's device scheduling to ``name -> native id`` and
        says what they got (the product's own policy, handed in by whoever starts the rig)."""
        self.spec = spec
        self.owner_pid = owner_pid
        self._schedule = schedule
        self._scheduled: dict[str, int] = {}
        self.scheduling = "default scheduling"
        self.runtime_dir = Path(spec.runtime_dir)
        self.clock = OperatorClock(spec.operator.time_scale)
        self.operator: SyntheticOperator | None = None
        self.hub: UnixCanHub | None = None
        self.follower: SimPiper | None = None
        self.leader: SimAliciaD | None = None
        self.scene = SimScene()
        self.feeds: dict[str, CameraFeed] = {}
        self.control: SimRigControlServer | None = None
        self.publication: pub.SimRigPublication | None = None
        self._lock = pub.RuntimeDirLock(self.runtime_dir)
        self._leader_link = self.runtime_dir / pub.LEADER_LINK
        self.stopped = threading.Event()
        self.stop_reason = ""

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> pub.SimRigPublication:
        spec = self.spec
        for name in (pub.CAN_SOCKET, pub.CONTROL_SOCKET):
            check_socket_path(self.runtime_dir / name)
        self._lock.acquire()  # before anything is touched: the directory may be another rig's
        try:
            pub.remove_publication(self.runtime_dir)  # the lock is ours: any publication is stale
            render_lock = threading.Lock()  # the cameras render one at a time; the operator plans between
            self.operator = SyntheticOperator(styles=spec.operator.styles, seed=spec.operator.seed,
                                              idle_s=spec.operator.idle_s, plan_ahead=True, step_lock=render_lock)
            ensure_registered()
            can_path = self.runtime_dir / pub.CAN_SOCKET
            self.hub = UnixCanHub(can_path, bitrate=spec.can_bitrate).start()
            self.follower = SimPiper(channel=str(can_path), interface=INTERFACE_NAME,
                                     initial_joints_rad=spec.follower_start_rad, bus_kwargs={"bitrate": spec.can_bitrate})
            self.follower.start()
            self.leader = SimAliciaD(self._leader_pose, protocol=spec.leader_protocol)
            self.leader.start()
            self._link_leader()
            epoch = time.monotonic() + 0.05
            for cam in spec.cameras:
                feed = CameraFeed(cam.name, cam.view, self.follower.pose, self.scene,
                                  shared_memory_name=pub.shared_memory_name(self.runtime_dir, cam.name),
                                  width=cam.width, height=cam.height, fps=cam.fps, render_lock=render_lock)
                self.feeds[cam.name] = feed
                feed.start(epoch)
            self.control = SimRigControlServer(self.runtime_dir / pub.CONTROL_SOCKET, self.execute).start()
            self.clock.restart()
            self.publication = pub.SimRigPublication(
                pid=os.getpid(), owner_pid=self.owner_pid, started_at=time.time(), runtime_dir=str(self.runtime_dir),
                control_socket=str(self.runtime_dir / pub.CONTROL_SOCKET), leader_port=str(self._leader_link),
                leader_tty=self.leader.port, leader_protocol=spec.leader_protocol, can_interface=INTERFACE_NAME,
                can_channel=str(can_path), can_bitrate=spec.can_bitrate,
                cameras=tuple(pub.CameraEndpoint(name=c.name, shared_memory=self.feeds[c.name].shared_memory_name,
                                                 width=c.width, height=c.height, fps=c.fps, view=c.view)
                              for c in spec.cameras),
                spec=spec.to_dict())
            pub.write_publication(self.publication)
        except BaseException:
            self._teardown()
            raise
        return self.publication

    def _link_leader(self) -> None:
        tmp = self._leader_link.with_name(self._leader_link.name + ".tmp")
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        os.symlink(_leader_link_target(self.leader), tmp)
        os.replace(tmp, self._leader_link)

    def stop(self, reason: str = "stopped") -> None:
        if not self.stop_reason:
            self.stop_reason = reason
        self.stopped.set()

    def _teardown(self) -> None:
        # Unpublished first: nobody attaches to a rig that is going away.
        pub.remove_publication(self.runtime_dir)
        if self.control is not None:
            self.control.stop()
            self.control = None
        for feed in self.feeds.values():
            try:
                feed.stop()
            except Exception:  # noqa: BLE001 - shut the rest down regardless
                log.exception("stopping camera feed %s", feed.name)
        self.feeds = {}
        for device in (self.leader, self.follower):
            if device is not None:
                device.stop()
        self.leader = self.follower = None
        try:
            self._leader_link.unlink()
        except FileNotFoundError:
            pass
        if self.hub is not None:
            self.hub.stop()
            self.hub = None
        self._lock.release()

    def run(self, *, on_ready: Callable[[pub.SimRigPublication], None] | None = None) -> str:
        """Starts, serves until SIGTERM/SIGINT, the ``stop`` command or the owner's end; returns why
        it stopped. Signal handlers are installed only on the main thread."""
        previous = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, lambda s, _f: self.stop(signal.Signals(s).name))
        try:
            publication = self.start()  # undoes its own work if it fails (and never touches a busy directory)
            try:
                if on_ready is not None:
                    on_ready(publication)
                watcher = self._owner_watch()
                self._schedule_new_threads()
                while not self.stopped.wait(OWNER_POLL_S):
                    if watcher is not None and not watcher():
                        self.stop(f"its owner (pid {self.owner_pid}) is gone")
                    self._schedule_new_threads()  # the command receiver's id is known once commands come
                return self.stop_reason
            finally:
                self._teardown()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def device_thread_ids(self) -> dict[str, int]:
        """The threads that stand in for hardware: CAN stream and commands, the bus, the leader's
        replies, the camera feeds."""
        out: dict[str, int] = {}
        for part in (self.follower, self.leader, self.hub, *self.feeds.values()):
            if part is not None:
                out.update(part.io_thread_ids())
        return out

    def _schedule_new_threads(self) -> None:
        if self._schedule is None:
            return
        current = self.device_thread_ids()
        new = {name: tid for name, tid in current.items() if self._scheduled.get(name) != tid}
        if new:
            self.scheduling = self._schedule(new)
            self._scheduled.update(new)
            log.info("scheduling of the simulated devices (%s): %s", ", ".join(sorted(new)), self.scheduling)

    def _owner_watch(self) -> Callable[[], bool] | None:
        """A check that the process this rig serves still runs (None: started by hand)."""
        if self.owner_pid is None:
            return None
        owner = self.owner_pid
        if owner == os.getppid():
            return lambda: os.getppid() == owner  # re-parented once the owner has died
        from drivers.cameras.shared_memory import process_alive

        return lambda: process_alive(owner)

    # ------------------------------------------------------------------ devices
    def _leader_pose(self) -> LeaderPose:
        sample = self.operator.sample(self.clock.now())
        return LeaderPose(joints_rad=np.asarray(self.spec.leader_joints(sample.joints_rad)),
                          gripper=float(sample.gripper), left_button=bool(sample.left_button),
                          right_button=bool(sample.right_button) and self.spec.operator.press_buttons)

    # ------------------------------------------------------------------ control commands
    def execute(self, request: dict) -> dict:
        cmd = request.get("cmd")
        if cmd not in COMMANDS:
            return {"ok": False, "error": f"unknown command {cmd!r}; one of {', '.join(COMMANDS)}"}
        try:
            return getattr(self, f"_cmd_{cmd}")(request)
        except (ValueError, KeyError, TypeError) as exc:
            return {"ok": False, "error": f"{cmd}: {exc}"}

    def _cmd_hello(self, _request: dict) -> dict:
        from dataclasses import asdict

        return {"ok": True, "publication": asdict(self.publication) if self.publication else None}

    def _cmd_status(self, _request: dict) -> dict:
        follower = self.follower.status()
        stats = self.follower.stats()
        leader = self.leader
        return {
            "ok": True,
            "pid": os.getpid(),
            "scheduling": self.scheduling,
            "operator_time_s": self.clock.now(),
            "follower": {key: _jsonable(getattr(follower, key)) for key in follower.__dataclass_fields__}
            | {"frames_sent": stats.frames_sent, "commands_received": stats.commands_received,
               "overruns": stats.overruns, "stream_cpu_s": stats.stream_cpu_s},
            "leader": {"port": leader.port, "torque_enabled": leader.torque_enabled, "zero_requests": leader.zero_requests,
                       "status_polls": leader.status_polls, "pending_faults": leader.pending_faults(),
                       "silent": leader.silent},
            "cameras": {name: feed.stats() for name, feed in self.feeds.items()},
            "bus": vars(self.hub.stats()),
        }

    def _cmd_inject(self, request: dict) -> dict:
        device = request.get("device")
        fault = request.get("fault")
        args = dict(request.get("args") or {})
        stray = sorted(set(request) - {"cmd", "device", "fault", "args"})
        if stray:
            raise ValueError(f"unknown key(s) {', '.join(stray)}: the fault's own arguments go in \"args\"")
        if device == "follower":
            if fault not in FOLLOWER_FAULTS:
                raise ValueError(f"unknown follower fault {fault!r}; one of {', '.join(FOLLOWER_FAULTS)}")
            self.follower.inject(fault, **args)
        elif device == "leader":
            if fault not in LEADER_FAULTS:
                raise ValueError(f"unknown leader fault {fault!r}; one of {', '.join(LEADER_FAULTS)}")
            if "frame" in args:
                args["frame"] = bytes.fromhex(str(args["frame"]))
            self.leader.inject(fault, **args)
        else:
            raise ValueError(f"device must be 'leader' or 'follower' (cameras: the 'camera' command), got {device!r}")
        return {"ok": True, "injected": f"{device} {fault}"}

    def _cmd_camera(self, request: dict) -> dict:
        name, action = request.get("name"), request.get("action")
        feed = self.feeds.get(name)
        if feed is None:
            raise ValueError(f"no camera {name!r}; cameras: {', '.join(self.feeds) or 'none'}")
        if action == "unplug":
            feed.unplug()
        elif action == "replug":
            feed.replug()
        elif action == "stall":
            feed.stall(float(request.get("seconds", 1.0)))
        else:
            raise ValueError(f"action must be one of {', '.join(CAMERA_ACTIONS)}, got {action!r}")
        return {"ok": True, "camera": name, "action": action}

    def _cmd_operator(self, request: dict) -> dict:
        action = request.get("action")
        if action != "restart":
            raise ValueError(f"action must be 'restart', got {action!r}")
        self.clock.restart()
        return {"ok": True, "operator_time_s": 0.0}

    def _cmd_stop(self, _request: dict) -> dict:
        self.stop("stop command")
        return {"ok": True}


def describe(publication: pub.SimRigPublication) -> str:
    """Where each device of a running rig is reached, for a person at a terminal."""
    lines = [f"simulated rig, pid {publication.pid}, in {publication.runtime_dir}:",
             f"  leader (Alicia-D, {publication.leader_protocol})  serial port {publication.leader_port} "
             f"-> {publication.leader_tty}",
             f"  follower (Piper)        python-can interface {publication.can_interface!r}, channel "
             f"{publication.can_channel} ({publication.can_bitrate} bit/s)"]
    for cam in publication.cameras:
        lines.append(f"  camera {cam.name:<16} {cam.width}x{cam.height} at {cam.fps:g} fps, shared memory "
                     f"{cam.shared_memory!r} ({cam.view} view)")
    lines.append(f"  control socket          {publication.control_socket}")
    lines.append(f"  published in            {Path(publication.runtime_dir) / pub.PUBLICATION_FILE}")
    return "\n".join(lines)


def run_sim_rig(spec: SimRigSpec, *, owner_pid: int | None = None, announce: Callable[[str], None] | None = None,
                schedule: Callable[[dict[str, int]], str] | None = None) -> int:
    """The body of `isr-teleop sim-rig`: runs until stopped; 0 after a clean stop."""
    # Short GIL slices: the leader's replies and the CAN stream answer on time while a camera renders.
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    rig = SimulatedRig(spec, owner_pid=owner_pid, schedule=schedule)

    def ready(publication: pub.SimRigPublication) -> None:
        # What this process holds once its devices run (numpy, pinocchio, the scene: tens of thousands of
        # objects) lives as long as it does. Left to the cycle collector, a full collection walks it
        # all holding the GIL, about once a minute with a CAN stream allocating 3 040 frames a second,
        # and every simulated device waits: renders came 30-40 ms late then, and the recording tick
        # recorded a repeated frame. Frozen after one collection, it is never walked again.
        gc.collect()
        gc.freeze()
        if announce:
            announce(describe(publication) + "\nrunning; stop with Ctrl-C or SIGTERM")

    reason = rig.run(on_ready=ready)
    if announce:
        announce(f"simulated rig stopped ({reason})")
    return 0
