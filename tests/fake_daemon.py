"""A stand-in for the recording daemon behind a real control socket: fixed snapshots, scripted
events, and a record of the commands it was sent. Front-end tests attach to it exactly as they
attach to the daemon, through :class:`app.control.ControlServer` and :class:`app.client.DaemonClient`."""

from __future__ import annotations

import dataclasses
import threading
from pathlib import Path
from types import SimpleNamespace

from app.config import load_config
from app.frontends.control import ControlServer
from app.recording.commands import PROTOCOL_VERSION
from app.recording.health import rig_rows
from app.recording.mapping import JointMapping
from app.recording.snapshot import EpisodeView, EventLog, Snapshot

LEADER_POSE = (0.35, 0.15, -1.40, 0.05, -1.19, 0.30)  # follower space: J2 near, J5 at a limit


def _leader(stale=False):
    stats = SimpleNamespace(connected=True, achieved_hz=200.0, sample_age_s=0.004 if not stale else 1.8,
                            stale=stale, timeouts=3, resyncs=0, rejected_implausible=0, gripper_clamps=0,
                            error_frames=0, port_errors=0, reconnects=0, last_error=None)
    info = SimpleNamespace(serial="ADLS2026SIM00001", firmware="6.1.0", protocol="g3")
    return SimpleNamespace(stats=lambda: stats, info=info)


def _follower(estopped=False, faults=()):
    state = SimpleNamespace(stale=False, stale_reason=None, estopped=estopped, rates_hz={0x2A5: 200.0},
                            feedback_age_s=0.003, has_fault=bool(faults), active_faults=tuple(faults),
                            all_enabled=True)
    stats = SimpleNamespace(malformed_frames=0, error_frames=0, send_errors=0, bus_receive_errors=0,
                            clamped_commands=0, refused_commands=0, last_send_error=None)
    return SimpleNamespace(state=lambda: state, stats=lambda: stats, firmware="S-V1.8-8", is_connected=True)


def _camera(status="streaming", error=None):
    stats = SimpleNamespace(status=status, achieved_fps=30.0 if status == "streaming" else 0.0,
                            latest_age_s=0.012 if status == "streaming" else 2.4, dropped=0, last_error=error)
    return SimpleNamespace(stats=lambda: stats)


def fake_rig(scenario: str = "idle", *, leader_stale: bool = False):
    cameras = {"front": _camera(), "wrist": _camera()}
    if scenario == "camera_fault":
        cameras["wrist"] = _camera("unplugged", "end of stream: the source returned no frame (unplugged?)")
    faults = ()
    if scenario == "follower_fault":
        from drivers.piper import FaultKind, MotorFault

        faults = (MotorFault(3, FaultKind.COLLISION_PROTECTION),)
    return SimpleNamespace(leader=_leader(stale=leader_stale),
                           follower=_follower(estopped=scenario == "estop", faults=faults), cameras=cameras)


def saved(number, index, frames, isr_frames):
    return EpisodeView(number=number, state="saved", episode_index=index, frames=frames,
                       duration_s=frames / 30.0, isr_frames=isr_frames)


class FakeBackend:
    """Serves one scenario's snapshot; commands are recorded, ``shutdown`` closes the server."""

    def __init__(self, scenario: str = "idle", *, root: Path = Path("/lab/data"), name: str = "pick_place",
                 launched_by: str = "cli"):
        self.config = dataclasses.replace(load_config(), dataset=dataclasses.replace(load_config().dataset,
                                                                                    root=root, name=name))
        self.mapping = JointMapping(self.config.mapping, self.config.gripper)
        self.events = EventLog()
        self.commands: list[tuple[str, dict]] = []
        self.launched_by = launched_by
        self.state = "idle"
        self.task = self.config.task
        self.elapsed = 0.0
        self.episodes: tuple[EpisodeView, ...] = ()
        self.isr_progress = None
        self.on_shutdown = None
        self._changed = threading.Event()
        self.events.append("message", "connected: leader ADLS2026SIM00001 fw 6.1.0, follower S-V1.8-8, "
                                      "cameras front, wrist")
        messages = []
        if scenario == "recording":
            self.state, self.elapsed = "recording", 12.4
            self.episodes = (saved(1, 0, 412, 63), saved(2, 1, 388, 58),
                             EpisodeView(number=3, state="recording", frames=372, duration_s=12.4))
            messages = ["engaged: the follower tracks the leader", "episode 2 saved as index 1 (388 frames, 0.41 s)",
                        "recording episode 3"]
        elif scenario == "saved":
            self.state = "teleop"
            self.episodes = (saved(1, 0, 412, 63), saved(2, 1, 388, None))
            self.isr_progress = (1, 120, 388)
            messages = ["episode 1 saved as index 0 (412 frames, 0.44 s)",
                        "episode 2 saved as index 1 (388 frames, 0.41 s)"]
        elif scenario == "estop":
            self.state = "estop"
            self.episodes = (saved(1, 0, 412, 63), EpisodeView(number=2, state="aborted", frames=150, duration_s=5.0,
                                                               message="emergency stop"))
            messages = ["recording episode 2", "episode 2: emergency stop",
                        "EMERGENCY STOP: the follower is stopped; reset to continue"]
        elif scenario == "follower_fault":
            self.state = "fault"
            fault = ("follower fault: motor 3: collision protection; episode aborted, the follower holds — support "
                     "the arm, clear the cause, then reset (r)")
            self.episodes = (saved(1, 0, 412, 63), EpisodeView(number=2, state="aborted", frames=211, duration_s=7.0,
                                                               message="follower fault: motor 3: collision protection"))
            messages = ["recording episode 2", fault]
        elif scenario == "camera_fault":
            self.state = "teleop"
            fault = ("camera 'wrist' is stale (frame age 0.31 s); episode aborted — check its cable and "
                     "connection")
            self.episodes = (saved(1, 0, 412, 63), EpisodeView(number=2, state="aborted", frames=95, duration_s=3.2,
                                                               message=fault))
            messages = ["recording episode 2", f"episode 2: {fault}"]
        for message in messages:
            self.events.append("message", message)
        rig = fake_rig(scenario)
        self._faults = rig.follower.state().active_faults
        self.devices = rig_rows(rig, self.config)

    # ------------------------------------------------------------------ the Backend protocol
    def snapshot(self) -> Snapshot:
        from app.recording.health import rig_alerts

        moving = self.state in ("teleop", "recording")
        rest = (0.0, 0.2, -0.2, 0.0, 0.0, 0.0)
        follower = tuple(v - 0.01 for v in LEADER_POSE) if moving else rest
        command = LEADER_POSE if moving else follower
        pending = sum(1 for e in self.episodes if e.state == "saved" and e.isr_frames is None)
        leader = tuple(self.mapping.leader_joints(LEADER_POSE).tolist())
        recording = self.state == "recording"
        return Snapshot(
            state=self.state, task=self.task, episode_number=self.episodes[-1].number if recording else None,
            episode_elapsed_s=self.elapsed, leader_joints=leader, leader_gripper=0.42,
            leader_mapped_joints=LEADER_POSE, leader_mapped_gripper=self.mapping.follower_gripper(0.42),
            leader_age_s=0.004, follower_joints=follower, follower_gripper=0.0294 if moving else 0.07,
            follower_age_s=0.003, follower_faults=tuple(f.description for f in self._faults), command_joints=command, command_gripper=0.0294 if moving else 0.07, loop_hz=30.0,
            period_error_p99_ms=0.9, overruns=0, saved_episodes=sum(e.state == "saved" for e in self.episodes),
            isr_pending=pending, isr_progress=self.isr_progress, episodes=self.episodes,
            messages=tuple(e.text for e in self.events.since(0)[0]), devices=self.devices,
            alerts=rig_alerts(self.devices, self.state),
            ready=pending == 0 and self.state not in ("recording", "saving"), last_event_seq=self.events.last_seq)

    def execute(self, spec, args) -> dict:
        self.commands.append((spec.name, args))
        if spec.name == "hello":
            cfg = self.config
            return {"ok": True, "protocol": PROTOCOL_VERSION, "run_id": "fake-run", "launched_by": self.launched_by,
                    "simulated": True, "config_path": str(cfg.source),
                    "dataset": {"root": str(cfg.dataset.root), "name": cfg.dataset.name, "raw": str(cfg.raw_dir),
                                "isr": str(cfg.isr_dir)},
                    "limits": {"joint_min_rad": list(cfg.safety.joint_min_rad),
                               "joint_max_rad": list(cfg.safety.joint_max_rad),
                               "gripper_min_m": cfg.gripper.stroke_min_m, "gripper_max_m": cfg.gripper.stroke_max_m},
                    "scheduling": {"summary": "default"}}
        if spec.name == "status":
            return {"ok": True, **self.snapshot().to_wire()}
        if spec.name == "set_task":
            self.task = args["task"]
            self.events.append("message", f"task for the next episodes: {self.task}")
        elif spec.name == "shutdown" and self.on_shutdown is not None:
            threading.Thread(target=self.on_shutdown, daemon=True).start()
        return {"ok": True, "accepted": spec.name}

    @property
    def command_names(self) -> list[str]:
        return [name for name, _ in self.commands if name not in ("hello", "subscribe", "status")]


class FakeDaemon:
    """A FakeBackend served on ``socket_path``; ``shutdown`` stops the server, as the daemon exits."""

    def __init__(self, socket_path: Path, scenario: str = "idle", **backend_kwargs):
        self.backend = FakeBackend(scenario, **backend_kwargs)
        self.server = ControlServer(socket_path, self.backend)
        self.backend.on_shutdown = self.server.stop
        self.socket_path = socket_path

    def __enter__(self) -> "FakeDaemon":
        self.server.start()
        return self

    def __exit__(self, *exc) -> None:
        if self.server._thread is not None:
            self.server.stop()
