"""Builds the devices a config describes: the real rig, or the simulated one.

The simulated rig replaces only the devices. The application talks to the same driver classes
either way: ``AliciaD`` opens the simulator's serial port (a pseudo-terminal), ``Piper`` joins the
simulator's CAN bus and each ``Camera`` reads a frame source. The simulators run in a process of
their own (`app.recording.sim_rig`), reached through those transports alone, so this process
carries on the simulated rig what it carries on the real one. ``[sim_rig].in_recording_process``
runs them here instead (a python-can virtual bus, renderers as the cameras' sources), to compare.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, field

import numpy as np

from app.config import RigConfig
from app.recording.mapping import JointMapping
from app.recording.sim_rig import PendingSimRig, SimRigConnection, open_sim_rig
from drivers.alicia_d import AliciaD, AliciaDConfig
from drivers.cameras import Camera, CameraConfig
from drivers.piper import Piper, PiperConfig
from drivers.protocols import FollowerDevice, LeaderDevice

log = logging.getLogger(__name__)


@dataclass
class SimulatedDevices:
    """What stands in for the hardware on the simulated rig, and the operator moving it."""

    leader: object
    follower: object
    operator: object
    scene: object
    clock_start: float
    time_scale: float
    camera_sources: dict = field(default_factory=dict)

    def operator_time(self, now: float | None = None) -> float:
        return ((time.monotonic() if now is None else now) - self.clock_start) * self.time_scale

    def stop(self) -> None:
        for device in (self.leader, self.follower):
            try:
                device.stop()
            except Exception:  # noqa: BLE001 - best effort on shutdown
                log.exception("stopping %s", type(device).__name__)


class Rig:
    """The leader, the follower and the cameras of one configuration."""

    def __init__(self, config: RigConfig):
        self.config = config
        self.mapping = JointMapping(config.mapping, config.gripper)
        self.sim: SimulatedDevices | None = None  # the simulators, when they run in this process
        self.sim_rig: SimRigConnection | None = None  # the sim-rig process, when they run in their own
        self._pending_sim_rig: PendingSimRig | None = None  # launched by launch_simulators, not yet connected
        self.follower_interface = config.follower.interface
        self.follower_channel = config.follower.channel
        self.leader: LeaderDevice | None = None
        self.follower: FollowerDevice | None = None
        self.cameras: dict[str, Camera] = {}
        self.is_connected = False

    # ------------------------------------------------------------------ simulated devices
    def launch_simulators(self) -> None:
        """Starts the sim-rig process now (simulated rig in its own process only), so it comes up while
        the caller does other start-up work; connect() then waits for it. Undone by disconnect()."""
        cfg = self.config
        if cfg.simulated and not cfg.sim_rig.in_recording_process and self.sim_rig is None \
                and self._pending_sim_rig is None:
            self._pending_sim_rig = open_sim_rig(cfg)

    def _attach_sim_rig(self) -> tuple[str, dict]:
        """The sim-rig process's devices: (leader port, camera sources); the follower's bus is set."""
        from drivers.cameras.shared_memory import SharedMemoryFrameSource
        from drivers.unix_can import INTERFACE_NAME, ensure_registered

        pending, self._pending_sim_rig = self._pending_sim_rig or open_sim_rig(self.config), None
        try:
            self.sim_rig = pending.wait()
        except BaseException:
            pending.cancel()
            raise
        publication = self.sim_rig.publication
        if publication.can_interface == INTERFACE_NAME:
            ensure_registered()
        self.follower_interface, self.follower_channel = publication.can_interface, publication.can_channel
        sources = {}
        for cam in self.config.cameras:
            endpoint = publication.camera(cam.name)
            sources[cam.name] = SharedMemoryFrameSource(endpoint.shared_memory, cam.width, cam.height,
                                                        camera_name=cam.name)
        # The link to the pty vanishes with the sim-rig (as a by-id path with its device); where this
        # process may not follow it (/proc restrictions) the pty itself is used.
        port = publication.leader_port if os.path.exists(publication.leader_port) else publication.leader_tty
        return port, sources

    def _start_simulation(self) -> dict:
        from sim_drivers.alicia_d import LeaderPose, SimAliciaD
        from sim_drivers.camera import SimCameraSource, SimScene
        from sim_drivers.operator import SyntheticOperator
        from sim_drivers.piper import SimPiper

        cfg = self.config
        operator = SyntheticOperator(styles=cfg.operator.styles, seed=cfg.operator.seed,
                                     idle_s=cfg.operator.idle_s)
        follower_sim = SimPiper(channel=cfg.follower.channel, interface="virtual")
        follower_sim.start()
        mapping = self.mapping
        scale = cfg.operator.time_scale

        def leader_pose() -> LeaderPose:
            sample = operator.sample(self.sim.operator_time() if self.sim is not None else 0.0)
            return LeaderPose(joints_rad=mapping.leader_joints(sample.joints_rad),
                              gripper=float(sample.gripper),
                              left_button=bool(sample.left_button),
                              right_button=bool(sample.right_button) and cfg.operator.press_buttons)

        leader_sim = SimAliciaD(leader_pose)
        leader_sim.start()
        scene = SimScene()

        def arm_pose() -> tuple[np.ndarray, float]:
            return follower_sim.joints_rad, follower_sim.gripper_m

        sources = {
            cam.name: SimCameraSource(view=cam.name if cam.name in ("front", "wrist") else "front",
                                      pose_source=arm_pose, scene=scene,
                                      width=cam.width, height=cam.height, fps=cam.fps)
            for cam in cfg.cameras
        }
        self.sim = SimulatedDevices(leader=leader_sim, follower=follower_sim, operator=operator,
                                    scene=scene, clock_start=time.monotonic(), time_scale=scale,
                                    camera_sources=sources)
        return sources

    # ------------------------------------------------------------------ lifecycle
    def connect(self, *, follower_only: bool = False) -> None:
        """Connects every device; ``follower_only`` for replay, which needs no leader or camera."""
        cfg = self.config
        sources: dict = {}
        leader_port = cfg.leader.port
        try:
            if cfg.simulated and cfg.sim_rig.in_recording_process:
                sources = self._start_simulation()
                leader_port = self.sim.leader.port
            elif cfg.simulated:
                leader_port, sources = self._attach_sim_rig()
            if not follower_only:
                self.leader = AliciaD(AliciaDConfig(port=leader_port, baudrate=cfg.leader.baudrate,
                                                    poll_hz=cfg.leader.poll_hz,
                                                    protocol=cfg.leader.protocol,
                                                    error_code_layout=cfg.leader.error_code_layout))
                self.leader.connect()
            self.follower = Piper(PiperConfig(
                interface=self.follower_interface, channel=self.follower_channel,
                speed_percent=cfg.follower.speed_percent, mit_mode=cfg.follower.mit_mode,
                feedback_timeout_s=cfg.follower.feedback_timeout_s,
                enable_timeout_s=cfg.follower.enable_timeout_s,
                gripper_effort_nm=cfg.follower.gripper_effort_nm,
                gripper_max_m=cfg.gripper.stroke_max_m,
                installation_position=cfg.follower.installation_position,
            ))
            self.follower.connect()
            self.follower.enable()
            for cam in ([] if follower_only else cfg.cameras):
                camera = Camera(CameraConfig(name=cam.name, backend=cam.backend, width=cam.width,
                                             height=cam.height, fps=cam.fps, device=cam.device,
                                             serial=cam.serial, file=None if cam.file is None else str(cam.file),
                                             depth=cam.depth, frame_timeout_s=cam.frame_timeout_s,
                                             pace_files=cam.pace_files),
                                source=sources.get(cam.name))
                camera.connect()
                self.cameras[cam.name] = camera
        except BaseException:
            self.disconnect()
            raise
        self.is_connected = True

    def start_operator_day(self) -> None:
        """The synthetic operator (simulated rig only) starts its day of demonstrations now.

        Called by the session once its control loop runs: a start press made while the recording
        process is still starting up (a slow connect, the loop's one full garbage collection, which
        holds the interpreter and so the leader's poll) would be missed, and every later press would
        then toggle the opposite way from the operator's plan."""
        if self.sim is not None:
            self.sim.clock_start = time.monotonic()
        if self.sim_rig is not None:
            self.sim_rig.restart_operator()

    def disconnect(self) -> None:
        for camera in self.cameras.values():
            try:
                camera.disconnect()
            except Exception:  # noqa: BLE001
                log.exception("disconnecting camera")
        self.cameras = {}
        for device in (self.follower, self.leader):
            if device is None:
                continue
            try:
                device.disconnect()
            except Exception:  # noqa: BLE001
                log.exception("disconnecting %s", type(device).__name__)
        self.follower = None
        self.leader = None
        if self.sim is not None:
            self.sim.stop()
            self.sim = None
        if self.sim_rig is not None:
            try:
                self.sim_rig.close()
            except Exception:  # noqa: BLE001
                log.exception("stopping the simulated rig")
            self.sim_rig = None
        pending, self._pending_sim_rig = self._pending_sim_rig, None
        if pending is not None:
            pending.cancel()
        self.follower_interface, self.follower_channel = self.config.follower.interface, self.config.follower.channel
        self.is_connected = False

    def __enter__(self) -> "Rig":
        self.connect()
        return self

    def __exit__(self, *exc) -> None:
        self.disconnect()

    def io_thread_ids(self) -> dict[str, int]:
        """The devices' I/O threads (leader poll, CAN receive, camera capture) by name."""
        out: dict[str, int] = {}
        for device in (self.leader, self.follower, *self.cameras.values()):
            if device is not None:
                out.update(device.io_thread_ids())
        return out

    def describe(self) -> dict:
        """Firmware and serial numbers read at connect, for logs and the TUI."""
        out: dict = {"simulated": self.config.simulated}
        if self.leader is not None:
            info = self.leader.info
            out["leader"] = {"serial": info.serial, "firmware": info.firmware, "protocol": info.protocol}
        if self.follower is not None:
            out["follower"] = {"firmware": self.follower.firmware, "interface": self.follower_interface,
                               "channel": self.follower_channel}
        out["cameras"] = list(self.cameras)
        if self.sim_rig is not None:
            out["sim_rig"] = {"pid": self.sim_rig.pid, "runtime_dir": self.sim_rig.publication.runtime_dir,
                              "started_here": self.sim_rig.started_here}
        return out
