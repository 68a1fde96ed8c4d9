"""Driver timing on the simulated rig: leader poll, follower feedback and latency, cameras, thread CPU.

Prints a Markdown report (command line, machine, one column per run).
Usage:  .venv/bin/python benchmarks/bench_drivers.py [--seconds 20] [--sim-rig own,in-process] [--isolated]
            [--seed 0] [--json out.json]

All devices run at once, side by side in two placements of the simulators (`--sim-rig`):
- **in-process** ("all devices"): everything in this process, wired as `[sim_rig] in_recording_process`
  wires it: the real `AliciaD` polls `SimAliciaD` over its pty (pose from a seeded
  `SyntheticOperator`), the real `Piper` talks to `SimPiper` on a python-can virtual bus, and two
  `Camera`s read `SimCameraSource`s (front, wrist) rendering the simulated arm in their capture threads;
- **own** ("all devices, sim-rig process"): the simulators in a sim-rig process (`isr-teleop sim-rig`,
  same seed, pose and mapping), this process holding the drivers alone, as the recording process does:
  `AliciaD` on the sim-rig's pty, `Piper` on its unix_can bus, the `Camera`s reading shared memory.
A 30 Hz control tick does what the session's tick does to the drivers (leader latest + button
presses, follower state + command, each camera's latest frame); with `sys.setswitchinterval` as the
session sets it. `--isolated` then repeats the in-process run with only the leader, only the
follower, and only the cameras.

What is measured, over `--seconds` after `--warmup`:
- leader: polls/s and accepted samples/s (target `--leader-hz`), timeouts and overruns, sample age
  as seen by a `measure_timing` probe (`--leader-probe-hz`, 0 = off) and by the control tick;
- follower: feedback frames/s in total and per ID group (counted by a listener subclass on the
  driver's own Notifier), and command-to-feedback latency of `--trials` step targets. The follower
  is driven by these steps, not by the mapped leader, because a step is what makes the latency
  measurable; the tick still sends a full command every period, as in teleoperation. Latency =
  `joints_t_monotonic` of the first feedback set after the command whose stepped joint has moved
  toward the target by more than `--motion-threshold-mdeg`, minus `last_command().t_monotonic` of
  the first command carrying the step; "observed" is when `wait_for_state` returned instead;
- cameras: achieved fps, frames skipped by the source / overwritten unread, frame age at the tick,
  render time per frame (wall and thread CPU; in-process the render runs in the capture thread, in the
  sim-rig process in its camera feed, which reports it). Tick and
  cameras both run at 30 Hz on their own deadlines, so the frame age mostly shows their phase;
- CPU seconds per second of every thread, from /proc/self/task/<tid>/stat (utime + stime), each
  thread attributed to the device whose start created it (other threads by name), and the sim-rig
  process's total. SimPiper's stream thread also reports its own time.thread_time, as a cross-check of
  the /proc figures (10 ms tick resolution).

Deterministic inputs: the operator, the leader simulator and the step schedule are seeded by `--seed`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import shlex
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from machine import cpu_model, usable_cores  # noqa: E402 - beside this script

from app.config import DEFAULT_CONFIG, load_config  # noqa: E402
from app.recording.mapping import JointMapping  # noqa: E402
from drivers.alicia_d import AliciaD, AliciaDConfig, measure_timing  # noqa: E402
from drivers.cameras import Camera, CameraConfig  # noqa: E402
from drivers.piper import Piper, PiperConfig  # noqa: E402
from drivers.piper.device import PiperListener  # noqa: E402
from sim_drivers.alicia_d import LeaderPose, SimAliciaD  # noqa: E402
from sim_drivers.camera import SimCameraSource, SimScene  # noqa: E402
from sim_drivers.operator import SyntheticOperator  # noqa: E402
from sim_drivers.piper import SimPiper  # noqa: E402
from sim_drivers.rig_spec import CameraSpec, OperatorSpec, SimRigSpec  # noqa: E402

PLACEMENTS = ("own", "in-process")

CAMERA_VIEWS = ("front", "wrist")
# Feedback ID groups of the Piper (base IDs, feedback offset 0).
ID_GROUPS = {
    "0x2A1–0x2A8": tuple(range(0x2A1, 0x2A9)),
    "0x251–0x256": tuple(range(0x251, 0x257)),
    "0x261–0x266": tuple(range(0x261, 0x267)),
}
ID_JOINTS_COMPLETE = 0x2A7  # J5/J6: the driver's joint set is complete on this frame
SIM_FEEDBACK_HZ = 200.0  # SimPiper defaults: fast frames each tick, 0x26x every 5th tick
SIM_SLOW_DIVIDER = 5
CLK_TCK = os.sysconf("SC_CLK_TCK")
# Joint tolerance and speed below which the stepped joint counts as at rest before the next step:
# a joint still creeping toward the previous target would look like an early response.
SETTLE_RAD = 2e-4
SETTLE_SPEED_RAD_S = 5e-3


# ====================================================================================
# Measurement helpers
# ====================================================================================


def thread_cpu_s(native_id: int) -> float | None:
    """utime + stime of one thread of this process, in seconds (None once the thread is gone)."""
    try:
        with open(f"/proc/self/task/{native_id}/stat", "rb") as f:
            stat = f.read().decode("ascii", "replace")
    except OSError:
        return None
    # The name (field 2) is in parentheses and may itself contain spaces or ')'.
    fields = stat[stat.rindex(")") + 2 :].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of proc(5)


def other_native_threads(known: set[int]) -> dict[int, tuple[str, float]]:
    """tid -> (label, CPU s) of this process's threads not in `known`: Python threads by their
    name, the rest (BLAS/OpenCV pools, which Python does not list) by their kernel name."""
    python_names = {t.native_id: t.name for t in threading.enumerate()}
    out = {}
    with contextlib.suppress(OSError):
        for entry in os.listdir("/proc/self/task"):
            tid = int(entry)
            if tid in known:
                continue
            cpu = thread_cpu_s(tid)
            with contextlib.suppress(OSError):
                if tid in python_names:
                    label = f"Python thread {python_names[tid]!r} (not a device's)"
                else:
                    label = f"native thread {Path(f'/proc/self/task/{tid}/comm').read_text().strip()!r} (library pool)"
                if cpu is not None:
                    out[tid] = (label, cpu)
    return out


def process_cpu_s(pid: int) -> float | None:
    """utime + stime of another process (all its threads), in seconds."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2:].split()
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


def _sim_piper_counters(snapshot: dict) -> dict:
    """SimPiper's overruns and stream CPU, from this process or from the sim-rig's status."""
    if "sim_piper" in snapshot:
        stats = snapshot["sim_piper"]
        return {"overruns": stats.overruns, "stream_cpu_s": stats.stream_cpu_s}
    follower = snapshot["sim_rig"]["follower"]
    return {"overruns": follower["overruns"], "stream_cpu_s": follower["stream_cpu_s"]}


def host_cpu_s() -> tuple[float, float] | None:
    """(busy, total) CPU seconds of the whole machine since boot, from /proc/stat: other work on
    the host competes with the driver threads for cores, so each run reports it."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    total = sum(fields[:8])  # guest time is already counted in user/nice
    return (total - idle) / CLK_TCK, total / CLK_TCK


def pct(values, q: float) -> float:
    return float(np.percentile(np.asarray(values, dtype=np.float64), q)) if len(values) else math.nan


def in_window(pairs: list[tuple[float, float]], t0: float, t1: float) -> list[float]:
    return [v for t, v in pairs if t0 <= t <= t1]


class TimedSimCameraSource(SimCameraSource):
    """SimCameraSource that times each render (wall and thread CPU, in the capture thread)."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.renders: list[tuple[float, float, float]] = []  # (end time, wall s, cpu s)

    def render(self, *args, **kwargs) -> np.ndarray:
        wall0, cpu0 = time.perf_counter(), time.thread_time()
        image = super().render(*args, **kwargs)
        self.renders.append((time.monotonic(), time.perf_counter() - wall0, time.thread_time() - cpu0))
        return image


class CountingPiperListener(PiperListener):
    """The driver's listener, plus per-ID receive counts and, while a step trial is armed, the
    stepped joint of every completed joint set (taken right after the driver stored it)."""

    def __init__(self, owner: Piper) -> None:
        super().__init__(owner)
        self._piper = owner
        self.counts: dict[int, int] = {}
        self.armed_joint: int | None = None
        self.joint_sets: list[tuple[float, float]] = []  # (joints_t_monotonic, joint value)

    def on_message_received(self, msg) -> None:
        super().on_message_received(msg)
        arbitration_id = msg.arbitration_id
        self.counts[arbitration_id] = self.counts.get(arbitration_id, 0) + 1
        joint = self.armed_joint
        if joint is not None and arbitration_id == ID_JOINTS_COMPLETE and not msg.is_error_frame:
            state = self._piper.state()
            self.joint_sets.append((state.joints_t_monotonic, float(state.joints_rad[joint])))

    def snapshot(self) -> dict[int, int]:
        for _ in range(10):  # the Notifier thread may add a key while we copy
            try:
                return dict(self.counts)
            except RuntimeError:
                continue
        return dict(self.counts)


def spawned_threads(start: Callable[[], object]) -> list[threading.Thread]:
    """Threads that `start()` created: how each driver thread is attributed to its device."""
    before = {t.ident for t in threading.enumerate()}
    start()
    return [t for t in threading.enumerate() if t.ident not in before]


@dataclass
class Trial:
    joint: int
    start_q: float
    target_q: float
    t_cmd: float | None = None


@dataclass
class TickRecord:
    """Samples the control tick takes, each as (tick time, value)."""

    lateness: list[tuple[float, float]] = field(default_factory=list)
    leader_age: list[tuple[float, float]] = field(default_factory=list)
    follower_age: list[tuple[float, float]] = field(default_factory=list)
    follower_stale: list[tuple[float, float]] = field(default_factory=list)
    camera_age: dict[str, list[tuple[float, float]]] = field(default_factory=dict)
    errors: list[str] = field(default_factory=list)


# ====================================================================================
# One run
# ====================================================================================


class Run:
    """The devices of one run, the control tick and the step trials. `execute()` always shuts down."""

    def __init__(self, args: argparse.Namespace, name: str, *, leader: bool, follower: bool, cameras: bool,
                 mapping: JointMapping, placement: str = "in-process") -> None:
        self.args = args
        self.name = name
        self.placement = placement
        self.sim_rig = None  # app.recording.sim_rig.SimRigConnection with placement "own"
        self.use_leader, self.use_follower, self.use_cameras = leader, follower, cameras
        self.mapping = mapping
        self.operator = SyntheticOperator(seed=args.seed)
        self.home_q = np.array(self.operator.home_q, dtype=np.float64)
        self.period = 1.0 / args.fps
        self.threads: list[tuple[str, str, threading.Thread]] = []  # (label, owner, thread)
        self.stop = threading.Event()
        self.window_open = threading.Event()
        self.t0 = self.t1 = math.nan
        self.tick = TickRecord(camera_age={v: [] for v in CAMERA_VIEWS})
        self.sim_leader: SimAliciaD | None = None
        self.leader: AliciaD | None = None
        self.sim_piper: SimPiper | None = None
        self.piper: Piper | None = None
        self.listener: CountingPiperListener | None = None
        self.sources: dict[str, TimedSimCameraSource] = {}
        self.cameras: dict[str, Camera] = {}
        self.probe_ages: np.ndarray | None = None
        self.probe_done = threading.Event()
        self._target_lock = threading.Lock()
        self._target = (0, self.home_q.copy(), None)  # (version, joints, Trial awaiting its t_cmd)
        self.trials: list[dict] = []
        self.trial_misses = 0
        self.clock_start = time.monotonic()

    # ------------------------------------------------------------------ devices
    def _register(self, owner: str, threads: list[threading.Thread], label: Callable[[threading.Thread], str]) -> None:
        for thread in threads:
            self.threads.append((label(thread), owner, thread))

    def _operator_time(self) -> float:
        return time.monotonic() - self.clock_start

    def _leader_pose(self) -> LeaderPose:
        sample = self.operator.sample(self._operator_time())
        return LeaderPose(joints_rad=self.mapping.leader_joints(sample.joints_rad), gripper=float(sample.gripper),
                          left_button=bool(sample.left_button), right_button=bool(sample.right_button))

    def _operator_arm_pose(self) -> tuple[np.ndarray, float]:
        # Cameras without a follower render the arm where the operator's hand puts it.
        sample = self.operator.sample(self._operator_time())
        return sample.joints_rad, self.mapping.follower_gripper(sample.gripper)

    def _start_sim_rig(self, stack: contextlib.ExitStack) -> None:
        """The simulators in a sim-rig process of their own, as the product runs them."""
        import tempfile

        from app.recording.sim_rig import start_sim_rig

        args = self.args
        runtime_dir = Path(tempfile.mkdtemp(prefix="isr-bench-drivers-"))
        spec = SimRigSpec(
            runtime_dir=runtime_dir,
            cameras=tuple(CameraSpec(view, view, args.width, args.height, args.camera_fps) for view in CAMERA_VIEWS)
            if self.use_cameras else (),
            operator=OperatorSpec(seed=args.seed), leader_gain=tuple(self.mapping.gain),
            leader_offset_rad=tuple(self.mapping.offset), follower_start_rad=tuple(self.home_q))
        self.sim_rig = start_sim_rig(spec, timeout_s=60.0)
        stack.callback(lambda: __import__("shutil").rmtree(runtime_dir, ignore_errors=True))
        stack.callback(self.sim_rig.close)

    def _start_devices_in_sim_rig(self, stack: contextlib.ExitStack) -> None:
        from drivers.cameras.shared_memory import SharedMemoryFrameSource
        from drivers.unix_can import ensure_registered

        args = self.args
        self._start_sim_rig(stack)
        publication = self.sim_rig.publication
        if self.use_leader:
            leader = AliciaD(AliciaDConfig(port=publication.leader_port, poll_hz=args.leader_hz,
                                           stats_window_s=max(args.seconds, 1.0)))
            self.leader = leader
            stack.callback(leader.disconnect)
            self._register("drivers.alicia_d", spawned_threads(leader.connect), lambda t: "AliciaD poll")
        if self.use_follower:
            ensure_registered()
            piper = Piper(PiperConfig(interface=publication.can_interface, channel=publication.can_channel))
            self.listener = piper.listener = CountingPiperListener(piper)
            self.piper = piper
            stack.callback(piper.disconnect)
            self._register("drivers.piper", spawned_threads(piper.connect), lambda t: "Piper CAN notifier")
            piper.enable()
        if self.use_cameras:
            for view in CAMERA_VIEWS:
                endpoint = publication.camera(view)
                camera = Camera(CameraConfig(name=view, backend="sim", width=args.width, height=args.height,
                                             fps=args.camera_fps),
                                source=SharedMemoryFrameSource(endpoint.shared_memory, args.width, args.height,
                                                               camera_name=view))
                self.cameras[view] = camera
                stack.callback(camera.disconnect)
                self._register("drivers.cameras", spawned_threads(camera.connect),
                               lambda t, view=view: f"Camera {view} capture (shared memory)")
        self.sim_rig.restart_operator()

    def _start_devices(self, stack: contextlib.ExitStack) -> None:
        if self.placement == "own":
            self._start_devices_in_sim_rig(stack)
            return
        args = self.args
        tag = f"{os.getpid()}-{self.name.replace(' ', '-')}"
        if self.use_follower:
            sim_piper = SimPiper(channel=f"bench-drivers-{tag}", interface="virtual", initial_joints_rad=self.home_q)
            self.sim_piper = sim_piper
            stack.callback(sim_piper.stop)
            self._register("sim_drivers.piper", spawned_threads(sim_piper.start),
                           lambda t: "SimPiper stream" if t.name.startswith("SimPiper") else "SimPiper CAN notifier")
        if self.use_leader:
            sim_leader = SimAliciaD(self._leader_pose, seed=args.seed)
            self.sim_leader = sim_leader
            stack.callback(sim_leader.stop)
            self._register("sim_drivers.alicia_d", spawned_threads(sim_leader.start), lambda t: "SimAliciaD serve")
            leader = AliciaD(AliciaDConfig(port=sim_leader.port, poll_hz=args.leader_hz,
                                           stats_window_s=max(args.seconds, 1.0)))
            self.leader = leader
            stack.callback(leader.disconnect)
            self._register("drivers.alicia_d", spawned_threads(leader.connect), lambda t: "AliciaD poll")
        if self.use_follower:
            assert self.sim_piper is not None
            piper = Piper(PiperConfig(interface="virtual", channel=self.sim_piper.channel))
            self.listener = piper.listener = CountingPiperListener(piper)
            self.piper = piper
            stack.callback(piper.disconnect)
            self._register("drivers.piper", spawned_threads(piper.connect), lambda t: "Piper CAN notifier")
            piper.enable()
        if self.use_cameras:
            scene = SimScene()
            pose = self.sim_piper.pose if self.sim_piper is not None else self._operator_arm_pose
            for view in CAMERA_VIEWS:
                source = TimedSimCameraSource(view, pose, scene, width=args.width, height=args.height, fps=args.camera_fps)
                camera = Camera(CameraConfig(name=view, backend="sim", width=args.width, height=args.height,
                                             fps=args.camera_fps), source=source)
                self.sources[view] = source
                self.cameras[view] = camera
                stack.callback(camera.disconnect)
                self._register("drivers.cameras", spawned_threads(camera.connect),
                               lambda t, view=view: f"Camera {view} capture (+ sim render)")

    def _start_harness_thread(self, stack: contextlib.ExitStack, label: str, target: Callable[[], None]) -> None:
        thread = threading.Thread(target=self._guard(label, target), name=f"bench-{label}", daemon=True)
        thread.start()
        self.threads.append((label, "benchmark", thread))
        stack.callback(thread.join, 3.0)

    def _guard(self, label: str, target: Callable[[], None]) -> Callable[[], None]:
        def run() -> None:
            try:
                target()
            except Exception as exc:  # reported in the output, and the run still shuts down cleanly
                self.tick.errors.append(f"{label}: {type(exc).__name__}: {exc}")
            finally:
                # Stay alive until the run ends: /proc forgets an exited thread's CPU time.
                self.stop.wait()
        return run

    # ------------------------------------------------------------------ harness threads
    def _control_tick(self) -> None:
        """What the session's tick asks of the drivers, with its absolute deadlines and skip rule."""
        period = self.period
        deadline = time.monotonic() + period
        sent_version = -1
        gripper_m = 0.0
        while not self.stop.is_set():
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            late = now - deadline
            if late > period:
                deadline += int(late // period) * period
            deadline += period
            rec = self.tick
            rec.lateness.append((now, late))
            if self.leader is not None:
                sample = self.leader.latest()
                self.leader.pop_right_presses()
                if sample is not None:
                    rec.leader_age.append((now, now - sample.t_monotonic))
            if self.piper is not None:
                state = self.piper.state()
                rec.follower_age.append((now, now - state.t_monotonic))
                rec.follower_stale.append((now, float(state.stale)))
                with self._target_lock:
                    version, joints, trial = self._target
                if self.piper.command(joints, gripper_m) and version != sent_version:
                    sent_version = version
                    if trial is not None:
                        command = self.piper.last_command()
                        trial.t_cmd = command.t_monotonic if command is not None else now
            for view, camera in self.cameras.items():
                frame = camera.latest()
                if frame is not None:
                    rec.camera_age[view].append((now, now - frame.t_monotonic))

    def _leader_probe(self) -> None:
        if not self.window_open.wait(timeout=self.args.warmup + 30.0) or self.stop.is_set():
            return
        assert self.leader is not None
        end_at = self.t0 + self.args.seconds
        ages: list[np.ndarray] = []
        try:
            # Short measure_timing slices, so that a shutdown never waits for a whole window.
            while not self.stop.is_set() and (remaining := end_at - time.monotonic()) > 0:
                timing = measure_timing(self.leader, duration_s=min(remaining, 0.5), probe_hz=self.args.leader_probe_hz)
                ages.append(timing.ages_s)
            self.probe_ages = np.concatenate(ages) if ages else np.empty(0)
        finally:
            self.probe_done.set()

    def _step_trials(self) -> None:
        """Seeded one-joint steps, spread over the window, each from rest."""
        args = self.args
        piper, listener = self.piper, self.listener
        assert piper is not None and listener is not None
        rng = np.random.default_rng([args.seed, 2])
        offsets = np.zeros(6)
        threshold = math.radians(args.motion_threshold_mdeg / 1000.0)
        if not self.window_open.wait(timeout=args.warmup + 30.0) or self.stop.is_set():
            return
        spacing = args.seconds / max(args.trials, 1)
        for k in range(args.trials):
            slot = self.t0 + k * spacing + rng.uniform(0.0, self.period)  # any phase of tick and stream
            if self.stop.wait(max(0.0, slot - time.monotonic())):
                return
            if time.monotonic() > self.t0 + args.seconds - 0.1:
                return  # a trial cut off by the window's end would only count as a miss
            joint = int(rng.integers(6))
            if offsets[joint] == 0.0:
                offsets[joint] = args.step_rad * (1.0 if rng.random() < 0.5 else -1.0)
            else:
                offsets[joint] = 0.0
            target = self.home_q + offsets
            start_q = float(piper.state().joints_rad[joint])
            trial = Trial(joint, start_q, float(target[joint]))
            direction = math.copysign(1.0, trial.target_q - start_q)
            listener.joint_sets = []
            listener.armed_joint = joint
            with self._target_lock:
                version = self._target[0] + 1
                self._target = (version, target, trial)

            def moved(state, trial=trial, direction=direction) -> bool:
                return (trial.t_cmd is not None and state.joints_t_monotonic > trial.t_cmd
                        and (state.joints_rad[trial.joint] - trial.start_q) * direction > threshold)

            state = piper.wait_for_state(moved, timeout_s=1.0)
            observed_at = time.monotonic()
            listener.armed_joint = None
            if state is None or trial.t_cmd is None:
                self.trial_misses += 1
            else:
                first = next((t for t, q in listener.joint_sets
                              if t > trial.t_cmd and (q - start_q) * direction > threshold), state.joints_t_monotonic)
                self.trials.append({"t": trial.t_cmd, "joint": joint + 1, "latency_s": first - trial.t_cmd,
                                    "observed_s": observed_at - trial.t_cmd})

            def settled(state, joint=joint, goal=float(target[joint])) -> bool:
                speed = state.joint_velocity_rad_s
                return (abs(state.joints_rad[joint] - goal) < SETTLE_RAD
                        and (speed is None or abs(speed[joint]) < SETTLE_SPEED_RAD_S))

            piper.wait_for_state(settled, timeout_s=2.0)

    # ------------------------------------------------------------------ counters
    def _counters(self) -> dict:
        snap: dict = {"t": time.monotonic(), "process_cpu": time.process_time(), "host": host_cpu_s()}
        snap["threads"] = {id(t): thread_cpu_s(t.native_id) if t.native_id is not None else None
                           for _, _, t in self.threads}
        snap["main_cpu"] = thread_cpu_s(threading.main_thread().native_id)
        snap["native"] = other_native_threads({t.native_id for _, _, t in self.threads} | {threading.main_thread().native_id})
        if self.leader is not None:
            snap["leader"] = self.leader.stats()
        if self.piper is not None:
            snap["piper"] = self.piper.stats()
            snap["ids"] = self.listener.snapshot()
        if self.sim_piper is not None:
            snap["sim_piper"] = self.sim_piper.stats()
        if self.sim_rig is not None:
            snap["sim_rig"] = self.sim_rig.client.call("status")
            snap["sim_rig_cpu"] = process_cpu_s(self.sim_rig.pid)
        snap["cameras"] = {view: camera.stats() for view, camera in self.cameras.items()}
        snap["renders"] = {view: len(source.renders) for view, source in self.sources.items()}
        return snap

    # ------------------------------------------------------------------ run
    def execute(self) -> dict:
        # The finally runs before the stack unwinds, so harness threads are told to stop (and are
        # joined, their callbacks being the newest) before any device shuts down.
        with contextlib.ExitStack() as stack:
            try:
                self._start_devices(stack)
                self._start_harness_thread(stack, "control tick", self._control_tick)
                if self.leader is not None and self.args.leader_probe_hz > 0:
                    self._start_harness_thread(stack, "leader probe", self._leader_probe)
                if self.piper is not None and self.args.trials > 0:
                    self._start_harness_thread(stack, "step trials", self._step_trials)
                time.sleep(self.args.warmup)
                start = self._counters()
                self.t0 = start["t"]
                self.window_open.set()
                end_at = self.t0 + self.args.seconds
                while (remaining := end_at - time.monotonic()) > 0:
                    time.sleep(min(remaining, 0.25))
                end = self._counters()
                self.t1 = end["t"]
                if self.leader is not None and self.args.leader_probe_hz > 0:
                    self.probe_done.wait(2.0)  # its last slice ends just after t1
                return self._results(start, end)
            finally:
                self.stop.set()
                self.window_open.set()  # releases threads still waiting for a window that never came

    def _results(self, start: dict, end: dict) -> dict:
        t0, t1 = self.t0, self.t1
        wall = t1 - t0
        out: dict = {"name": self.name, "placement": self.placement, "seconds": wall, "errors": list(self.tick.errors)}
        lateness = in_window(self.tick.lateness, t0, t1)
        out["tick"] = {"hz": len(lateness) / wall, "late_p50_ms": pct(lateness, 50) * 1e3,
                       "late_p99_ms": pct(lateness, 99) * 1e3}
        if self.leader is not None:
            a, b = start["leader"], end["leader"]
            tick_age = in_window(self.tick.leader_age, t0, t1)
            leader = {
                "polls_hz": (b.polls - a.polls) / wall,
                "samples_hz": (b.samples - a.samples) / wall,
                "timeouts": b.timeouts - a.timeouts,
                "overruns": b.overruns - a.overruns,
                "rejected": (b.rejected_implausible - a.rejected_implausible) + (b.check_failures - a.check_failures),
                "interval_p50_ms": (b.interval_p50_s or math.nan) * 1e3,
                "interval_p99_ms": (b.interval_p99_s or math.nan) * 1e3,
                "round_trip_p50_ms": (b.round_trip_p50_s or math.nan) * 1e3,
                "round_trip_p99_ms": (b.round_trip_p99_s or math.nan) * 1e3,
                "tick_age_p50_ms": pct(tick_age, 50) * 1e3,
                "tick_age_p99_ms": pct(tick_age, 99) * 1e3,
                "last_error": b.last_error,
            }
            if self.probe_ages is not None and self.probe_ages.size:
                leader.update(probe_age_p50_ms=pct(self.probe_ages, 50) * 1e3, probe_age_p99_ms=pct(self.probe_ages, 99) * 1e3,
                              probe_age_max_ms=float(self.probe_ages.max()) * 1e3, probe_samples=int(self.probe_ages.size))
            out["leader"] = leader
        if self.piper is not None:
            a_ids, b_ids = start["ids"], end["ids"]
            per_id = {i: (b_ids.get(i, 0) - a_ids.get(i, 0)) / wall for i in set(a_ids) | set(b_ids)}
            groups = {}
            for group, ids in ID_GROUPS.items():
                rates = [per_id.get(i, 0.0) for i in ids]
                groups[group] = {"total_hz": sum(rates), "min_id_hz": min(rates), "max_id_hz": max(rates)}
            a, b = start["piper"], end["piper"]
            latencies = [t["latency_s"] for t in self.trials]
            observed = [t["observed_s"] for t in self.trials]
            age = in_window(self.tick.follower_age, t0, t1)
            sim_a, sim_b = _sim_piper_counters(start), _sim_piper_counters(end)
            out["follower"] = {
                "frames_hz": sum(per_id.values()),
                "driver_frames_hz": (b.frames_received - a.frames_received) / wall,
                "groups": groups,
                "undecoded": (b.unknown_frames - a.unknown_frames) + (b.malformed_frames - a.malformed_frames)
                + (b.implausible_frames - a.implausible_frames) + (b.error_frames - a.error_frames),
                "commands_hz": (b.commands_sent - a.commands_sent) / wall,
                "send_errors": b.send_errors - a.send_errors,
                "stale_ticks": int(sum(in_window(self.tick.follower_stale, t0, t1))),
                "feedback_age_p50_ms": pct(age, 50) * 1e3,
                "feedback_age_p99_ms": pct(age, 99) * 1e3,
                "trials": len(self.trials),
                "trial_misses": self.trial_misses,
                "latency_p50_ms": pct(latencies, 50) * 1e3,
                "latency_p99_ms": pct(latencies, 99) * 1e3,
                "latency_max_ms": (max(latencies) if latencies else math.nan) * 1e3,
                "observed_p50_ms": pct(observed, 50) * 1e3,
                "observed_p99_ms": pct(observed, 99) * 1e3,
                "observed_max_ms": (max(observed) if observed else math.nan) * 1e3,
                "sim_overruns": sim_b["overruns"] - sim_a["overruns"],
                "sim_stream_cpu_per_s": (sim_b["stream_cpu_s"] - sim_a["stream_cpu_s"]) / wall,
                "trial_log": self.trials,
            }
        cams = {}
        for view, camera in self.cameras.items():
            a, b = start["cameras"][view], end["cameras"][view]
            age = in_window(self.tick.camera_age[view], t0, t1)
            if view in self.sources:
                renders = self.sources[view].renders[start["renders"][view]:end["renders"][view]]
                render = {"render_p50_ms": pct([r[1] for r in renders], 50) * 1e3,
                          "render_p99_ms": pct([r[1] for r in renders], 99) * 1e3,
                          "render_cpu_ms": (float(np.mean([r[2] for r in renders])) if renders else math.nan) * 1e3}
            else:  # rendered in the sim-rig process, which times its last renders itself
                feed = end["sim_rig"]["cameras"][view]
                render = {key: feed[key] if feed[key] is not None else math.nan
                          for key in ("render_p50_ms", "render_p99_ms", "render_cpu_ms")}
            cams[view] = {
                "fps": (b.frames - a.frames) / wall,
                "skipped": b.skipped_by_source - a.skipped_by_source,
                "overwritten": b.overwritten_unread - a.overwritten_unread,
                "age_p50_ms": pct(age, 50) * 1e3,
                "age_p99_ms": pct(age, 99) * 1e3,
                **render,
                "last_error": b.last_error,
            }
        if cams:
            out["cameras"] = cams
        cpu: dict[str, float] = {}
        for label, _, thread in self.threads:
            c0, c1 = start["threads"].get(id(thread)), end["threads"].get(id(thread))
            if c0 is not None and c1 is not None:
                cpu[label] = cpu.get(label, 0.0) + (c1 - c0) / wall
        if start["main_cpu"] is not None and end["main_cpu"] is not None:
            cpu["main thread"] = (end["main_cpu"] - start["main_cpu"]) / wall
        for tid, (label, c1) in end["native"].items():
            if tid in start["native"]:
                cpu[label] = cpu.get(label, 0.0) + (c1 - start["native"][tid][1]) / wall
        total = (end["process_cpu"] - start["process_cpu"]) / wall
        cpu["unattributed"] = total - sum(cpu.values())
        cpu["process total"] = total
        if start["host"] is not None and end["host"] is not None:
            busy = (end["host"][0] - start["host"][0]) / wall
            out["host"] = {"busy_cores": busy, "others_cores": busy - total,
                           "loadavg_end": os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan}
        if self.sim_piper is not None or (self.sim_rig is not None and "follower" in out):
            cpu["SimPiper stream (its thread_time)"] = out["follower"]["sim_stream_cpu_per_s"]
        if self.sim_rig is not None and start["sim_rig_cpu"] is not None and end["sim_rig_cpu"] is not None:
            cpu["sim-rig process"] = (end["sim_rig_cpu"] - start["sim_rig_cpu"]) / wall
        out["cpu"] = cpu
        out["owners"] = {label: owner for label, owner, _ in self.threads}
        return out


# ====================================================================================
# Report
# ====================================================================================


def machine_info() -> dict:
    model = cpu_model()
    usable = usable_cores()
    return {
        "nproc": usable,
        "cpu_count": os.cpu_count(),
        "cpu_model": model,
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "platform": platform.platform(),
        "loadavg": os.getloadavg() if hasattr(os, "getloadavg") else None,
    }


def _fmt(value, digits: int = 1) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, int):
        return str(value)
    return f"{value:.{digits}f}"


def _get(result: dict, *path):
    for key in path:
        if not isinstance(result, dict) or key not in result:
            return None
        result = result[key]
    return result


def timing_rows(args: argparse.Namespace) -> list[tuple[str, str, Callable[[dict], str]]]:
    """(metric, target, cell(result)) for the timing table."""

    def value(*path, digits=1):
        return lambda r: _fmt(_get(r, *path), digits)

    def pair(*paths, digits=1):
        return lambda r: " / ".join(_fmt(_get(r, *p), digits) for p in paths) if _get(r, *paths[0]) is not None else "—"

    fast_hz, slow_hz = SIM_FEEDBACK_HZ, SIM_FEEDBACK_HZ / SIM_SLOW_DIVIDER
    group_target = {"0x2A1–0x2A8": 8 * fast_hz, "0x251–0x256": 6 * fast_hz, "0x261–0x266": 6 * slow_hz}
    rows: list[tuple[str, str, Callable[[dict], str]]] = [
        ("**Leader** (AliciaD ⇄ SimAliciaD pty)", "", lambda r: ""),
        ("simulators", "", lambda r: "sim-rig process" if r.get("placement") == "own" else "in this process"),
        ("poll rate, polls/s", f"{args.leader_hz:g}", value("leader", "polls_hz")),
        ("accepted samples/s", f"{args.leader_hz:g}", value("leader", "samples_hz")),
        ("poll timeouts / overruns / rejected", "0 / 0 / 0",
         lambda r: " / ".join(_fmt(_get(r, "leader", k)) for k in ("timeouts", "overruns", "rejected"))
         if "leader" in r else "—"),
        ("sample interval p50 / p99, ms", f"{1e3 / args.leader_hz:.1f}",
         pair(("leader", "interval_p50_ms"), ("leader", "interval_p99_ms"), digits=2)),
        ("poll round trip p50 / p99, ms", "", pair(("leader", "round_trip_p50_ms"), ("leader", "round_trip_p99_ms"), digits=2)),
        (f"sample age p50 / p99 / max, ms ({args.leader_probe_hz:g} Hz probe)", f"≤ {1e3 / args.leader_hz:.1f}",
         lambda r: " / ".join(_fmt(_get(r, "leader", k), 2) for k in ("probe_age_p50_ms", "probe_age_p99_ms", "probe_age_max_ms"))
         if _get(r, "leader", "probe_age_p50_ms") is not None else "—"),
        ("sample age p50 / p99, ms (at the control tick)", "", pair(("leader", "tick_age_p50_ms"), ("leader", "tick_age_p99_ms"), digits=2)),
        ("**Follower** (Piper ⇄ SimPiper: virtual CAN in-process, unix_can across processes)", "", lambda r: ""),
        ("feedback frames/s, total", f"{sum(group_target.values()):g}", value("follower", "frames_hz")),
    ]
    for group, target in group_target.items():
        rows.append((f"feedback {group}, frames/s (slowest–fastest ID)", f"{target:g} ({target / len(ID_GROUPS[group]):g}/ID)",
                     lambda r, g=group: "—" if "follower" not in r else
                     f"{_fmt(r['follower']['groups'][g]['total_hz'])} ({_fmt(r['follower']['groups'][g]['min_id_hz'])}–"
                     f"{_fmt(r['follower']['groups'][g]['max_id_hz'])})"))
    rows += [
        ("frames not decoded (unknown, malformed, implausible, error)", "0", value("follower", "undecoded")),
        ("feedback age at the control tick p50 / p99, ms", "", pair(("follower", "feedback_age_p50_ms"), ("follower", "feedback_age_p99_ms"), digits=2)),
        ("commands/s (tick) / send errors / stale ticks", f"{args.fps:g} / 0 / 0",
         lambda r: "—" if "follower" not in r else
         f"{_fmt(r['follower']['commands_hz'])} / {r['follower']['send_errors']} / {r['follower']['stale_ticks']}"),
        ("step trials (missed)", f"{args.trials}",
         lambda r: "—" if "follower" not in r else f"{r['follower']['trials']} ({r['follower']['trial_misses']})"),
        ("command → feedback latency p50 / p99 / max, ms", "",
         lambda r: " / ".join(_fmt(_get(r, "follower", k), 2) for k in ("latency_p50_ms", "latency_p99_ms", "latency_max_ms"))
         if "follower" in r else "—"),
        ("command → wait_for_state() returns p50 / p99 / max, ms", "",
         lambda r: " / ".join(_fmt(_get(r, "follower", k), 2) for k in ("observed_p50_ms", "observed_p99_ms", "observed_max_ms"))
         if "follower" in r else "—"),
        ("SimPiper stream overruns", "0", value("follower", "sim_overruns")),
    ]
    for view in CAMERA_VIEWS:
        rows += [
            (f"**Camera {view}** ({args.width}×{args.height} sim render)", "", lambda r: ""),
            ("achieved fps", f"{args.camera_fps:g}", value("cameras", view, "fps")),
            ("skipped by source / overwritten unread", "0 / 0",
             lambda r, v=view: "—" if "cameras" not in r else
             f"{r['cameras'][v]['skipped']} / {r['cameras'][v]['overwritten']}"),
            ("frame age at the control tick p50 / p99, ms", "", pair(("cameras", view, "age_p50_ms"), ("cameras", view, "age_p99_ms"))),
            ("render wall p50 / p99, ms; CPU mean, ms", f"< {1e3 / args.camera_fps:.1f}",
             lambda r, v=view: "—" if "cameras" not in r else
             f"{_fmt(r['cameras'][v]['render_p50_ms'])} / {_fmt(r['cameras'][v]['render_p99_ms'])}; "
             f"{_fmt(r['cameras'][v]['render_cpu_ms'])}"),
        ]
    rows += [
        ("**Host**", "", lambda r: ""),
        ("machine CPU busy, cores (of which other processes)", "", lambda r: "—" if "host" not in r else
         f"{_fmt(r['host']['busy_cores'], 2)} ({_fmt(r['host']['others_cores'], 2)})"),
        ("1-min load average at the run's end", "", value("host", "loadavg_end", digits=2)),
        ("**Control tick**", "", lambda r: ""),
        ("rate, Hz", f"{args.fps:g}", value("tick", "hz")),
        ("lateness p50 / p99, ms", "", pair(("tick", "late_p50_ms"), ("tick", "late_p99_ms"), digits=2)),
    ]
    return rows


CPU_ORDER = (
    ("AliciaD poll", "leader poll thread (drivers.alicia_d)"),
    ("SimAliciaD serve", "sim leader thread (sim_drivers.alicia_d, incl. operator pose)"),
    ("Piper CAN notifier", "CAN notifier, driver side (drivers.piper)"),
    ("SimPiper CAN notifier", "CAN notifier, sim side (sim_drivers.piper)"),
    ("SimPiper stream", "SimPiper stream thread (/proc)"),
    ("SimPiper stream (its thread_time)", "SimPiper stream thread (time.thread_time)"),
    *((f"Camera {v} capture (+ sim render)", f"camera {v} capture thread (drivers.cameras + sim render)")
      for v in CAMERA_VIEWS),
    *((f"Camera {v} capture (shared memory)", f"camera {v} capture thread (drivers.cameras, shared-memory source)")
      for v in CAMERA_VIEWS),
    ("sim-rig process", "sim-rig process, all its threads (leader, follower, bus, renders)"),
    ("control tick", "benchmark: 30 Hz control tick"),
    ("leader probe", "benchmark: leader age probe"),
    ("step trials", "benchmark: step trials"),
    ("main thread", "benchmark: main thread"),
    ("unattributed", "unattributed (exited threads, /proc tick rounding)"),
    ("process total", "**process total**"),
)


def report(args: argparse.Namespace, machine: dict, results: list[dict]) -> str:
    lines = [
        "# Driver benchmark (simulated rig)",
        "",
        f"Command: `{shlex.join(getattr(sys, 'orig_argv', [sys.executable, *sys.argv]))}`",
        "",
        f"Machine: nproc {machine['nproc']} (cpu_count {machine['cpu_count']}), {machine['cpu_model']}, "
        f"{machine['python']}, {machine['platform']}, load average at start "
        f"{' '.join(f'{x:.2f}' for x in machine['loadavg']) if machine['loadavg'] else '—'}",
        "",
        f"Window {args.seconds:g} s after {args.warmup:g} s warm-up per run, seed {args.seed}, "
        f"switch interval {args.switch_interval * 1e3:g} ms, {args.trials} step trials of {args.step_rad:g} rad "
        f"(motion threshold {args.motion_threshold_mdeg:g} mdeg).",
        "",
    ]
    header = "| metric | target | " + " | ".join(r["name"] for r in results) + " |"
    lines += [header, "|" + "---|" * (2 + len(results))]
    for metric, target, cell in timing_rows(args):
        cells = [cell(r) for r in results]
        if metric.startswith("**") or any(c != "—" for c in cells):
            lines.append(f"| {metric} | {target} | " + " | ".join(cells) + " |")
    lines += ["", "CPU seconds per second (1.0 = one core busy):", "",
              "| thread | " + " | ".join(r["name"] for r in results) + " |", "|" + "---|" * (1 + len(results))]
    known = {label for label, _ in CPU_ORDER}
    extra = sorted({label for r in results for label in r["cpu"] if label not in known})
    order = [*CPU_ORDER[:-2], *((label, label) for label in extra), *CPU_ORDER[-2:]]
    for label, description in order:
        cells = [_fmt(r["cpu"].get(label), 3) for r in results]
        if any(c != "—" for c in cells):
            lines.append(f"| {description} | " + " | ".join(cells) + " |")
    errors = [f"- {r['name']}: {e}" for r in results for e in r["errors"]]
    for r in results:
        for view, cam in r.get("cameras", {}).items():
            if cam["last_error"]:
                errors.append(f"- {r['name']}: camera {view}: {cam['last_error']}")
        if _get(r, "leader", "last_error"):
            errors.append(f"- {r['name']}: leader: {r['leader']['last_error']}")
    if errors:
        lines += ["", "Errors:", *errors]
    return "\n".join(lines)


# ====================================================================================
# Main
# ====================================================================================


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window of each run")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds after start-up before measuring")
    parser.add_argument("--isolated", action="store_true",
                        help="also run the leader, follower and cameras alone (simulators in-process)")
    parser.add_argument("--sim-rig", default=",".join(PLACEMENTS),
                        help="where the simulators run for the all-devices run, each its own column: own (a sim-rig "
                             "process) and/or in-process")
    parser.add_argument("--seed", type=int, default=0, help="operator, leader simulator and step schedule")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG, help="rig config for the joint mapping")
    parser.add_argument("--fps", type=float, default=30.0, help="control tick rate")
    parser.add_argument("--leader-hz", type=float, default=200.0, help="AliciaD poll rate")
    parser.add_argument("--leader-probe-hz", type=float, default=500.0,
                        help="rate at which a probe thread samples leader age (0: off)")
    parser.add_argument("--trials", type=int, default=50, help="follower step trials per run (0: none)")
    parser.add_argument("--step-rad", type=float, default=0.03, help="step size of one joint")
    parser.add_argument("--motion-threshold-mdeg", type=float, default=2.0,
                        help="joint motion toward the target that counts as a response (feedback is in mdeg)")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--camera-fps", type=float, default=30.0)
    parser.add_argument("--switch-interval", type=float, default=0.001,
                        help="sys.setswitchinterval, s (the session uses 1 ms)")
    parser.add_argument("--json", type=Path, default=None, help="also write the results here")
    args = parser.parse_args(argv)
    if args.seconds <= 0 or args.warmup < 0 or args.trials < 0 or args.fps <= 0 or args.leader_hz <= 0:
        parser.error("--seconds, --fps and --leader-hz must be > 0; --warmup and --trials >= 0")
    if not 0 < args.step_rad <= 0.1:
        parser.error("--step-rad must be in (0, 0.1] rad (steps stay inside the joint limits around home)")
    args.sim_rig = [v.strip() for v in args.sim_rig.split(",") if v.strip()]
    if not args.sim_rig or any(v not in PLACEMENTS for v in args.sim_rig):
        parser.error(f"--sim-rig: a comma-separated subset of {', '.join(PLACEMENTS)}")
    return args


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt(f"signal {signum}")


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    config = load_config(args.config)
    mapping = JointMapping(config.mapping, config.gripper)
    machine = machine_info()
    every = dict(leader=True, follower=True, cameras=True)
    plans = [(name, dict(every, placement=placement)) for placement, name in
             (("in-process", "all devices"), ("own", "all devices, sim-rig process")) if placement in args.sim_rig]
    if args.isolated:
        plans += [("leader alone", dict(leader=True, follower=False, cameras=False)),
                  ("follower alone", dict(leader=False, follower=True, cameras=False)),
                  ("cameras alone", dict(leader=False, follower=False, cameras=True))]
    previous_interval = sys.getswitchinterval()
    previous_term = None
    if threading.current_thread() is threading.main_thread():
        previous_term = signal.signal(signal.SIGTERM, _raise_interrupt)  # SIGTERM shuts down like Ctrl-C
    results = []
    try:
        sys.setswitchinterval(args.switch_interval)
        for name, devices in plans:
            print(f"running: {name} ({args.warmup:g} s warm-up + {args.seconds:g} s) ...", file=sys.stderr, flush=True)
            results.append(Run(args, name, mapping=mapping, **devices).execute())
    except KeyboardInterrupt:
        print("interrupted: devices shut down", file=sys.stderr)
        return 130
    finally:
        sys.setswitchinterval(previous_interval)
        if previous_term is not None:
            signal.signal(signal.SIGTERM, previous_term)
    print(report(args, machine, results))
    if args.json is not None:
        args.json.write_text(json.dumps({"command": getattr(sys, "orig_argv", sys.argv), "machine": machine,
                                         "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
                                         "results": results}, indent=2, default=str))
    return 1 if any(r["errors"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main())
