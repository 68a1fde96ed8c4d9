"""The recording session: the 30 Hz control tick, its safety rules and the episode lifecycle.

One object serves the headless daemon, the TUI and the tests. Commands (start, save, discard,
engage, e-stop, ...) are queued from any thread and applied at the start of the next tick, so
all state changes happen on the control thread and the tick is the only writer of session state.

A tick, with absolute deadlines (``next += period``):
  latest leader sample -> mapping -> clamp + rate limit -> follower command
  -> follower state + latest camera frames -> while recording, exactly one dataset frame.
"""

from __future__ import annotations

import logging
import queue
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, fields

import numpy as np

from app.config import RigConfig
from app.datasets import lerobot_api
from app.datasets.features import ROBOT_TYPE, build_features, depth_key, image_key
from app.recording.camera_phase import CameraPhaseLock
from app.recording.commands import SESSION_COMMANDS
from app.recording.health import follower_faults, rig_alerts
from app.recording.mapping import EngageRamp, SafetyFilter
from app.recording.recorder import EpisodeOutcome, OutcomeKind, RecorderThread
from app.recording.rig import Rig
from app.recording.snapshot import DeviceRow, EpisodeState, EpisodeView, EventKind, EventLog, SessionState, Snapshot
from app.recording.timing import EpisodeTiming
from app.standardize.worker import StandardizedCopyWorker
from app.startup import freeze_heap
from drivers.piper import describe_faults

log = logging.getLogger(__name__)


# Commands accepted by ``Session.command``: the session's entries of the command table, and the
# loop's own stop.
COMMANDS = (*SESSION_COMMANDS, "stop_loop")
# Loop figures (rate, p99 period error) are recomputed every this many ticks for the snapshots.
FIGURES_EVERY_TICKS = 15


@dataclass
class EpisodeRecord:
    """What the session knows of one episode of this run (the TUI's episode list)."""

    number: int  # 1-based within this run
    started_at: float
    state: EpisodeState = EpisodeState.RECORDING
    episode_index: int | None = None
    frames: int = 0
    duration_s: float = 0.0
    isr_frames: int | None = None
    message: str = ""
    save_latency_s: float | None = None
    copy_latency_s: float | None = None  # save pressed -> standardized copy committed
    copy_selected_early: bool | None = None  # its frames were selected while the raw save ran
    save_requested_at: float | None = None  # time.monotonic() of the save
    timing: dict | None = None

    def view(self) -> EpisodeView:
        """Its frozen copy for the snapshots (every field the view has)."""
        return EpisodeView(**{f.name: getattr(self, f.name) for f in fields(EpisodeView)})


class Session:
    def __init__(self, config: RigConfig, rig: Rig | None = None, *, clock=time.monotonic,
                 standardized_copies: bool = True):
        """``standardized_copies=False`` records the raw dataset only (no copy worker is started),
        for tests that check nothing of the standardized copy."""
        self.config = config
        self.rig = rig or Rig(config)
        self.clock = clock
        self.safety = SafetyFilter(config.safety, config.gripper)
        self.mapping = self.rig.mapping
        self.state = SessionState.DISCONNECTED
        self._commands: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._outcomes: queue.Queue = queue.Queue()
        self.messages: deque[str] = deque(maxlen=50)
        self.events = EventLog()
        self.episodes: list[EpisodeRecord] = []
        self.saved_count = 0
        self.last_command: np.ndarray | None = None
        self.last_command_gripper = 0.0
        self._ramp: EngageRamp | None = None
        self._record_after_engage = False
        self._timing: EpisodeTiming | None = None
        self._episode: EpisodeRecord | None = None
        self._saves_in_flight = 0
        self._leader = None
        self._follower = None
        self._recent_periods: deque[float] = deque(maxlen=300)
        self._recent_errors: deque[float] = deque(maxlen=300)
        self._overruns_total = 0
        self._realtime_offset_ns = time.time_ns() - time.monotonic_ns()
        self.features = build_features(tuple(c.name for c in config.cameras),
                                       height=config.cameras[0].height if config.cameras else 480,
                                       width=config.cameras[0].width if config.cameras else 640,
                                       depth_cameras=tuple(c.name for c in config.cameras if c.depth))
        self.recorder: RecorderThread | None = None
        self.copier: StandardizedCopyWorker | None = None
        self._standardized_copies = standardized_copies
        self._prepared = False  # prepare() has run
        self._on_saved_callbacks: list = []
        self._pending_records: deque[EpisodeRecord] = deque()  # ended, outcome not yet known
        self._estop_requested = threading.Event()
        self._abort_unacknowledged = False  # the leader button's next press acknowledges an abort
        self._closing = False  # close() has begun: no new episode
        self._fault: str | None = None  # the follower fault that put the session in FAULT
        self._snapshot_lock = threading.Lock()  # snapshots built off the tick (the loop is not running)
        self._last_frame_index: dict[str, int] = {}  # per camera, the frame the last tick recorded
        self._kinematics = None
        # What the snapshots are built from; the tick is their only writer.
        self._published: Snapshot | None = None
        self._devices: tuple[DeviceRow, ...] = ()  # set by whoever watches the rig's health
        self._alerts: tuple[str, ...] = ()
        self._alerts_from: tuple = ()  # (devices, state) the alerts were built from
        self._episode_views: tuple[EpisodeView, ...] = ()
        self._episodes_changed = True
        self._isr_pending = 0
        self._loop_figures = (0.0, 0.0)  # (rate Hz, p99 period error ms)
        self._ticks_since_figures = FIGURES_EVERY_TICKS
        self.control_thread_id: int | None = None  # native id of the control tick, for its scheduling

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Repairs the datasets, starts the writers and connects the rig."""
        self.state = SessionState.STARTING
        try:
            self.prepare()
            self.open_writers()
            self.connect()
        except BaseException:
            self.state = SessionState.DISCONNECTED
            raise

    def prepare(self, *, fork_copy_worker: bool = False) -> None:
        """The slow start-up work that touches no dataset and no device: the sim-rig process launched,
        lerobot's dataset stack imported (seconds of CPU), the standardized-copy worker started. Once.

        By default the worker comes from the dataset workers' fork server, which imports the stack on
        the other core meanwhile. With ``fork_copy_worker`` (a caller with no other thread, the daemon
        before its control socket opens) it is forked from this process once the stack is imported,
        so it shares those imports instead of making a second copy (~5 s of CPU, ~1 GB)."""
        if self._prepared:
            return
        self._prepared = True
        self.rig.launch_simulators()  # comes up while this process imports
        copies = self._standardized_copies and self.copier is None
        if copies and not fork_copy_worker:
            self._start_copier(fork_from_here=False)
        # Importing lerobot (torch, datasets) takes seconds of GIL; do it before the tick runs,
        # not in the writer thread at the first episode.
        lerobot_api.import_dataset_stack()
        if copies and fork_copy_worker:
            freeze_heap()  # the worker then never walks the imported heap, so never copies its pages
            self._start_copier(fork_from_here=True)

    def _start_copier(self, *, fork_from_here: bool) -> None:
        cfg = self.config
        self.copier = StandardizedCopyWorker(
            cfg.raw_dir, cfg.isr_dir, cfg.isr, vcodec=cfg.dataset.video_codec,
            encoder_threads=cfg.dataset.encoder_threads, crf=cfg.dataset.crf,
            preset=cfg.dataset.video_preset, gripper_max_m=cfg.gripper.stroke_max_m,
            fork_from_here=fork_from_here)
        self.copier.start()  # it copies only when asked (after the repairs below)

    def open_writers(self) -> None:
        lerobot_api.import_dataset_stack()  # at once when prepare() did it
        cfg = self.config

        from app.datasets.errors import DatasetMismatchError
        from app.datasets.layout import describe_mismatch, read_info
        from app.datasets.repair import repair_dataset

        for directory in (cfg.raw_dir, cfg.isr_dir):
            if directory.exists():
                report = repair_dataset(directory)
                if report.changed:
                    self._say(f"repaired {report}")
        if (cfg.raw_dir / "meta" / "info.json").exists():
            # Resuming: refuse at start-up, not at the first episode, when this rig would write
            # something the existing dataset does not hold.
            problems = describe_mismatch(read_info(cfg.raw_dir), fps=cfg.fps, features=self.features,
                                         robot_type=ROBOT_TYPE)
            if problems:
                raise DatasetMismatchError(
                    f"cannot resume {cfg.raw_dir}: " + "; ".join(problems)
                    + " — record into a new dataset (--name) or use the config it was recorded with")
        self.recorder = RecorderThread(
            cfg.raw_dir, fps=cfg.fps, features=self.features, robot_type=ROBOT_TYPE,
            vcodec=cfg.dataset.video_codec, encoder_threads=cfg.dataset.encoder_threads,
            crf=cfg.dataset.crf, preset=cfg.dataset.video_preset, gop=cfg.dataset.gop,
            on_outcome=self._on_recorder_outcome,
            # Image stats of a remuxed copy without decoding; a re-encoded copy gets them from its encoder.
            log_frame_histograms=self._standardized_copies and cfg.dataset.gop == 1,
            on_saving=self._on_episode_saving if self._standardized_copies else None)
        self.recorder.start()
        if self._standardized_copies and self.copier is None:
            self._start_copier(fork_from_here=False)
        if self.copier is not None and cfg.raw_dir.exists():
            self.copier.request_sync()  # completes any copy a crash left pending

    def connect(self) -> None:
        """Connects the rig; the follower holds where it stands until engaged."""
        from isr.kinematics import PiperKinematics

        self._kinematics = PiperKinematics()
        if not self.rig.is_connected:
            self.rig.connect()
        state = self.rig.follower.state()
        self.last_command = np.asarray(state.joints_rad, dtype=np.float64).copy()
        self.last_command_gripper = float(state.gripper_m)
        self.state = SessionState.IDLE
        self._say(f"connected: {self.rig.describe()}")

    def start_loop(self) -> None:
        # The tick, the CAN listener and the serial poll are short; a shorter GIL switch interval
        # (default 5 ms) lets them run on time while the writer thread encodes.
        sys.setswitchinterval(self.config.timing.switch_interval_s)
        # Everything the process holds by now (lerobot, torch, pandas: ~400 000 objects) lives as long
        # as the process. Left to the cycle collector, a full collection walks all of it holding the
        # GIL (60-200 ms measured on 2 cores), whichever thread triggers it, and the tick cannot run
        # meanwhile. Frozen, it is never walked again; numpy arrays, the bulk of an episode's buffers,
        # are not tracked by the collector at all.
        freeze_heap()
        self.rig.start_operator_day()
        self._stop.clear()
        self._thread = threading.Thread(target=self._loop, name="control-tick", daemon=True)
        self._thread.start()

    def wait_for_loop_start(self, timeout: float) -> bool:
        """True once the control tick's thread runs (its native id is known, e.g. to schedule it)."""
        deadline = time.monotonic() + timeout
        while self.control_thread_id is None and time.monotonic() < deadline:
            time.sleep(0.005)
        return self.control_thread_id is not None

    def critical_thread_ids(self) -> dict[str, int]:
        """Name -> native id of the threads `[timing]` scheduling raises: the control tick and the
        devices' I/O threads (a camera reconnect starts a new one, so ask again after one)."""
        threads = dict(self.rig.io_thread_ids())
        if self.control_thread_id is not None:
            threads["control-tick"] = self.control_thread_id
        return threads

    def stop_loop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)
            self._thread = None

    def close(self, *, save_in_progress: bool = True, wait_for_copies: bool = True) -> None:
        """Ends the episode in progress, waits for saves and the standardized copies, disconnects.

        The loop keeps running while the copies are written: the follower holds under command and
        the snapshots show the copies' progress; no new episode starts meanwhile."""
        self._closing = True
        if self.state in (SessionState.RECORDING,):
            self.command("save" if save_in_progress else "discard")
            self._wait_for(lambda: self.state != SessionState.RECORDING, 5.0)
        self._wait_for(lambda: self._saves_in_flight == 0 and self._episode is None, 60.0)
        if wait_for_copies and self.copier is not None and self._thread is not None:
            self.copier.request_sync()
            self._wait_for(lambda: not self.copier.busy or not self.copier.alive, None)
        self.stop_loop()
        self._drain_outcomes()
        if self.recorder is not None:
            self.recorder.stop()
            self._drain_outcomes()
        if self.copier is not None:
            if wait_for_copies:
                self.copier.request_sync()
            self.copier.stop(wait=wait_for_copies)
            self._apply_copier_events(sync=True)
        self.rig.disconnect()
        self.state = SessionState.DISCONNECTED

    def _wait_for(self, predicate, timeout: float | None) -> bool:
        deadline = None if timeout is None else time.monotonic() + timeout
        while not predicate():
            if deadline is not None and time.monotonic() > deadline:
                return False
            if self._thread is None:
                self._drain_outcomes()
            time.sleep(0.01)
        return True

    # ------------------------------------------------------------------ commands (any thread)
    def command(self, name: str, **kwargs) -> None:
        if name not in COMMANDS:
            raise ValueError(f"unknown command {name!r}; allowed: {', '.join(COMMANDS)}")
        if name == "estop":
            # The stop frame goes out now, from the caller's thread; the tick applies the state
            # change and sends no further motion command once the flag is set.
            requested = time.monotonic()
            self._estop_requested.set()
            sent = self._send_estop()
            self.events.append(EventKind.ESTOP, "emergency stop requested", {
                "requested_monotonic": requested, "sent_monotonic": time.monotonic() if sent else None})
            return
        self._commands.put((name, kwargs))

    def set_task(self, task: str) -> None:
        if not task.strip():
            raise ValueError("the task description must not be empty")
        with self._lock:
            self.config = _replace_task(self.config, task.strip())
        self._say(f"task for the next episodes: {task.strip()}")

    def on_saved(self, callback) -> None:
        self._on_saved_callbacks.append(callback)

    # ------------------------------------------------------------------ the control tick
    def _first_deadline(self, period: float) -> float:
        """Ticks half a period after the cameras' captures: a tick landing right next to a capture
        would, with a millisecond of jitter, record one frame twice and lose the next."""
        now = self.clock()
        captures = [f.t_monotonic for f in (c.latest() for c in self.rig.cameras.values()) if f is not None]
        if not captures:
            return now + period
        phase = max(captures) + period / 2.0
        return phase + period * max(1, int((now - phase) // period) + 1)

    def _camera_arrivals(self) -> dict[str, float | None]:
        return {name: camera.newest_arrival() for name, camera in list(self.rig.cameras.items())}

    def _loop(self) -> None:
        self.control_thread_id = threading.get_native_id()
        period = self.config.period_s
        next_deadline = self._first_deadline(period)
        phase_lock = CameraPhaseLock(period)
        last_tick = None
        while not self._stop.is_set():
            now = self.clock()
            delay = next_deadline - now
            if delay > 0:
                time.sleep(delay)
            now = self.clock()
            error = now - next_deadline
            overran = error > period
            if overran:
                # Missed deadlines are not made up with a burst of ticks: skip to the next slot.
                missed = int(error // period)
                next_deadline += missed * period
                self._overruns_total += 1
            this_deadline = next_deadline
            next_deadline += period
            if last_tick is not None:
                self._recent_periods.append(now - last_tick)
            last_tick = now
            self._recent_errors.append(error)
            try:
                self.tick(now, error, overran)
            except Exception as exc:  # noqa: BLE001 - the loop survives and reports
                log.exception("control tick failed")
                self._say(f"control tick error: {type(exc).__name__}: {exc}")
            next_deadline += phase_lock.update(this_deadline, self._camera_arrivals())

    def tick(self, now: float, period_error_s: float = 0.0, overran: bool = False) -> None:
        """One control tick. Public so tests can drive the session with a fake clock."""
        try:
            self._control(now, period_error_s, overran)
        finally:
            self._published = self._build_snapshot(now)

    def _control(self, now: float, period_error_s: float, overran: bool) -> None:
        cfg = self.config
        self._drain_outcomes()
        self._apply_copier_events()
        leader = self.rig.leader.latest()
        follower = self.rig.follower.state()
        self._leader, self._follower = leader, follower
        presses = self.rig.leader.pop_right_presses()
        for _ in range(presses):
            self._commands.put(("toggle", {}))
        if self._estop_requested.is_set():
            self._enter_estop()
        self._apply_commands(now, follower)
        self._check_follower_faults(follower)

        leader_age = (now - leader.t_monotonic) if leader is not None else float("inf")
        leader_live = leader is not None and leader_age <= cfg.leader.stale_after_s
        if leader_live and cfg.leader.require_deadman and not leader.left_button:
            leader_live = False

        if self.state in (SessionState.ESTOP, SessionState.FAULT, SessionState.DISCONNECTED):
            return
        target, target_gripper = self.last_command, self.last_command_gripper
        if leader_live and self.state in (SessionState.ENGAGING, SessionState.TELEOP, SessionState.RECORDING, SessionState.SAVING):
            mapped = self.mapping.follower_joints(leader.joints_rad)
            mapped_gripper = self.mapping.follower_gripper(leader.gripper)
            if self.state == SessionState.ENGAGING:
                target, target_gripper = self._ramp.target(mapped, mapped_gripper, now)
            else:
                target, target_gripper = mapped, mapped_gripper
        # A stale leader (or an idle session) holds: target = the previous command.
        command, gripper, limits = self.safety.apply(target, target_gripper, self.last_command,
                                                     self.last_command_gripper)
        if self._estop_requested.is_set():
            self._enter_estop()
            return
        self.rig.follower.command(command, gripper)
        self.last_command, self.last_command_gripper = command, gripper

        if self.state == SessionState.ENGAGING and leader_live and self._ramp.finished(now):
            mapped = self.mapping.follower_joints(leader.joints_rad)
            mapped = np.clip(mapped, self.safety.lo, self.safety.hi)
            if np.max(np.abs(command - mapped)) <= cfg.safety.engage_tolerance_rad:
                self.state = SessionState.TELEOP
                self._say("engaged: the follower tracks the leader")
                if self._record_after_engage:
                    self._record_after_engage = False
                    self._begin_episode(now)

        if self.state == SessionState.RECORDING:
            self._record_frame(now, period_error_s, overran, leader_age, follower, command, gripper, limits)

    def _record_frame(self, now, period_error_s, overran, leader_age, follower, command, gripper, limits) -> None:
        cfg = self.config
        if follower.stale:
            self._abort_episode(f"follower feedback lost ({follower.stale_reason}); episode aborted")
            return
        frame: dict = {}
        times = [self._to_realtime_ns(now), self._to_realtime_ns(follower.t_monotonic)]
        for cam in cfg.cameras:
            camera = self.rig.cameras[cam.name]
            latest = camera.latest_by(now)
            recorded = self._last_frame_index.get(cam.name)
            if latest is not None and latest.index == recorded:
                # The camera's clock drifted next to the tick's: its next frame is due within
                # jitter, so wait a third of a period for it rather than record a repeat.
                latest = camera.wait_for_frame(after_index=recorded, timeout=self.config.period_s / 3) or latest
            age = (now - latest.t_monotonic) if latest is not None else float("inf")
            if latest is None or age > cam.stale_after_s:
                self._abort_episode(f"camera {cam.name!r} is stale (frame age {age:.2f} s); episode "
                                    "aborted — check its cable and connection")
                return
            frame[image_key(cam.name)] = latest.image
            if cam.depth:
                if latest.depth_mm is None:
                    self._abort_episode(f"camera {cam.name!r} delivered a frame without its depth map; episode "
                                        "aborted — check that its depth stream is enabled")
                    return
                frame[depth_key(cam.name)] = latest.depth_mm[..., None]
            times.append(self._to_realtime_ns(latest.t_monotonic))
            self._timing.add_camera(cam.name, max(age, 0.0), latest.index, capture_age_s=_capture_age_s(latest, now))
            self._last_frame_index[cam.name] = latest.index
        state = np.empty(7, dtype=np.float32)
        state[:6] = follower.joints_rad
        state[6] = follower.gripper_m
        action = np.empty(7, dtype=np.float32)
        action[:6] = command
        action[6] = gripper
        frame["observation.state"] = state
        frame["action"] = action
        frame["observation.ee_pos"] = self._kinematics.ee_positions(
            np.asarray(follower.joints_rad, dtype=np.float64)[None, :])[0].astype(np.float32)
        frame["capture_time_ns"] = np.asarray(times, dtype=np.int64)
        if not self.recorder.add(frame):
            self._abort_episode("the dataset writer fell behind (queue full); episode aborted — "
                                "lower the camera resolution or use a faster codec")
            return
        self._timing.add_tick(period_error_s, overran, leader_age, now - follower.t_monotonic, now)
        self._timing.add_limits(limits.clamped_joints, limits.rate_limited_joints)
        self._episode.frames += 1
        self._episode.duration_s = self._timing.duration_s

    # ------------------------------------------------------------------ state changes (tick thread)
    def _apply_commands(self, now: float, follower) -> None:
        while True:
            try:
                name, _kwargs = self._commands.get_nowait()
            except queue.Empty:
                return
            if name == "toggle":
                if self.state != SessionState.RECORDING and self._abort_unacknowledged:
                    # The operator was mid-demonstration when the episode was aborted; their next
                    # press is the "stop" they had planned, not a new start.
                    self._abort_unacknowledged = False
                    self._say("abort acknowledged; press the button again to record a new episode")
                    continue
                name = "save" if self.state == SessionState.RECORDING else "start"
            if name == "reset":
                self._reset(follower)
            elif self.state == SessionState.ESTOP:
                self._say(f"{name!r} ignored: emergency stop is active — reset first")
            elif self.state == SessionState.FAULT:
                self._say(f"{name!r} ignored: the follower reports a fault ({self._fault}) — reset first")
            elif name == "engage":
                self._engage(now, follower)
            elif name == "disengage":
                if self.state == SessionState.RECORDING:
                    self._end_episode(save=False, reason="disengaged while recording")
                if self.state in (SessionState.ENGAGING, SessionState.TELEOP, SessionState.SAVING):
                    self.state = SessionState.IDLE
                    self._say("disengaged: the follower holds its pose")
            elif name == "start" and self._closing:
                self._say("shutting down: no new episode is started")
            elif name == "start":
                if self.state in (SessionState.TELEOP, SessionState.SAVING):
                    self._begin_episode(now)
                elif self.state in (SessionState.IDLE, SessionState.ENGAGING):
                    if self.state == SessionState.IDLE:
                        self._engage(now, follower)
                    # A refused engage (it said why) leaves no start pending for a later engage.
                    self._record_after_engage = self.state == SessionState.ENGAGING
                elif self.state == SessionState.RECORDING:
                    self._say("already recording")
            elif name == "save":
                if self.state == SessionState.RECORDING:
                    self._end_episode(save=True)
                else:
                    self._say("nothing to save: not recording")
            elif name == "discard":
                if self.state == SessionState.RECORDING:
                    self._end_episode(save=False, reason="discarded by the operator")
                else:
                    self._say("nothing to discard: not recording")
            elif name == "stop_loop":
                self._stop.set()

    def _engage(self, now: float, follower) -> None:
        if self.state not in (SessionState.IDLE,):
            return
        if follower.stale:
            self._say(f"cannot engage: follower feedback is stale ({follower.stale_reason})")
            return
        if not follower.all_enabled:
            self._say("cannot engage: the follower's motors are not enabled (it was power-cycled or lost its "
                      "connection) — press r (reset) to enable them")
            return
        start = np.asarray(follower.joints_rad, dtype=np.float64)
        self.last_command = np.clip(start, self.safety.lo, self.safety.hi)
        self.last_command_gripper = float(follower.gripper_m)
        self._ramp = EngageRamp(self.last_command, self.last_command_gripper,
                                self.config.safety.engage_ramp_s, now)
        self.state = SessionState.ENGAGING
        self._say("engaging: ramping the follower to the leader's pose")

    def _begin_episode(self, now: float) -> None:
        self._abort_unacknowledged = False
        self._timing = EpisodeTiming(self.config.period_s)
        self._episode = EpisodeRecord(number=len(self.episodes) + 1, started_at=now)
        self.episodes.append(self._episode)
        self._episodes_changed = True
        self.recorder.begin(self.config.task)
        self.state = SessionState.RECORDING
        self._say(f"recording episode {self._episode.number}")

    def _end_episode(self, *, save: bool, reason: str = "") -> None:
        record = self._episode
        timing = self._timing.summary() if self._timing is not None else None
        record.timing = timing
        record.state = EpisodeState.SAVING if save else EpisodeState.DISCARDED
        if save:
            record.save_requested_at = time.monotonic()  # the clock the copy worker reports in
        else:
            record.message = reason
        self._saves_in_flight += 1
        self.recorder.end(save=save, reason=reason, timing=timing)
        self._pending_records.append(record)
        self._episode = None
        self._episodes_changed = True
        self._timing = None
        self.state = SessionState.SAVING if save else SessionState.TELEOP
        self._say(f"episode {record.number}: {'saving' if save else reason}")

    def _abort_episode(self, message: str) -> None:
        log.warning(message)
        self._abort_unacknowledged = True
        record = None
        if self._episode is not None:
            record = self._episode
            self._end_episode(save=False, reason=message)
            record.state = EpisodeState.ABORTED
        self._say(message, kind=EventKind.EPISODE if record else EventKind.MESSAGE,
                  data=record.view().to_wire() if record else None)

    def _send_estop(self) -> bool:
        """True once the stop frame is on the bus."""
        try:
            if self.rig.follower is not None:
                self.rig.follower.emergency_stop()
                return True
        except Exception as exc:  # noqa: BLE001 - the state still becomes e-stop
            log.exception("sending the emergency stop failed")
            self._say(f"emergency stop frame could not be sent: {exc}")
        return False

    def _enter_estop(self) -> None:
        """Tick thread: the in-progress episode is discarded (its end is not a demonstration)."""
        self._estop_requested.clear()
        if self.state == SessionState.ESTOP:
            return
        if self.state == SessionState.RECORDING and self._episode is not None:
            record = self._episode
            self._end_episode(save=False, reason="emergency stop")
            record.state = EpisodeState.ABORTED
        self._ramp = None
        self._record_after_engage = False
        self.state = SessionState.ESTOP
        self._say("EMERGENCY STOP: the follower is stopped; reset to continue")

    def _check_follower_faults(self, follower) -> None:
        """A fault the follower reports (not the e-stop this session sent) aborts the episode in
        progress and makes the session hold, as an e-stop does, until it is reset."""
        if self.state not in (SessionState.IDLE, SessionState.ENGAGING, SessionState.TELEOP, SessionState.RECORDING,
                              SessionState.SAVING):
            return
        engaged = self.state in (SessionState.ENGAGING, SessionState.TELEOP, SessionState.RECORDING,
                                 SessionState.SAVING)
        if engaged and not follower.stale and not follower.all_enabled:
            # Power-cycled, or its bus came back: a disabled arm ignores every command.
            message = ("the follower's motors are disabled (power-cycled, or its bus came back)"
                       + ("; episode aborted" if self._episode is not None else "")
                       + " — press r (reset) to enable them, then engage")
            if self._episode is not None:
                self._abort_episode(message)
            else:
                self._say(message)
            self._ramp = None
            self._record_after_engage = False
            self.state = SessionState.IDLE
            return
        faults = follower_faults(follower)
        if not faults:
            return
        summary = describe_faults(faults)
        self._fault = summary
        message = (f"follower fault: {summary}; the follower holds" if self._episode is None else
                   f"follower fault: {summary}; episode aborted, the follower holds")
        message += " — support the arm, clear the cause, then reset (r)"
        if self._episode is not None:
            record = self._episode
            self._end_episode(save=False, reason=f"follower fault: {summary}")
            record.state = EpisodeState.ABORTED
            self._abort_unacknowledged = True
            self._say(message, kind=EventKind.EPISODE, data=record.view().to_wire())
        else:
            self._say(message)
        log.warning(message)
        self._ramp = None
        self._record_after_engage = False
        self.state = SessionState.FAULT

    def _reset(self, follower) -> None:
        motors_off = self.state == SessionState.IDLE and not follower.stale and not follower.all_enabled
        if self.state not in (SessionState.ESTOP, SessionState.FAULT) and not motors_off:
            self._say("reset ignored: no emergency stop or follower fault is active")
            return
        try:
            self.rig.follower.recover()
        except Exception as exc:  # noqa: BLE001
            self._say(f"follower recovery failed: {type(exc).__name__}: {exc}")
            return
        state = self.rig.follower.state()
        self.last_command = np.clip(np.asarray(state.joints_rad, dtype=np.float64), self.safety.lo, self.safety.hi)
        self.last_command_gripper = float(state.gripper_m)
        still = follower_faults(state)
        if still:
            self._fault = describe_faults(still)
            self.state = SessionState.FAULT
            self._say(f"the follower still reports a fault after the reset ({self._fault}): clear its cause first")
            return
        cleared = {SessionState.FAULT: "follower fault", SessionState.ESTOP: "emergency stop"}.get(
            self.state, "disabled motors")
        self._fault = None
        self.state = SessionState.IDLE
        self._say(f"{cleared} cleared: the follower is enabled and holds; engage to continue")

    # ------------------------------------------------------------------ results from other threads
    def _on_recorder_outcome(self, outcome: EpisodeOutcome) -> None:
        """Called in the recorder thread as an episode ends. A saved episode's standardized copy is
        asked for now, not at the next tick, and its timing file is written here: it is fsync'd, which
        has no place in the control tick. The tick sees the outcome after both, whatever they raise."""
        try:
            if outcome.kind == OutcomeKind.SAVED:
                if self.copier is not None:
                    self.copier.request_sync()
                self._write_timing(outcome)
        finally:
            self._outcomes.put(outcome)

    def _on_episode_saving(self, episode_index: int, columns: dict) -> None:
        """Called in the recorder thread as a save begins: the copy worker selects the frames to keep
        while the raw save runs, and copies them once the episode is committed."""
        if self.copier is not None:
            self.copier.select_ahead(episode_index, self.config.fps, columns)

    def _drain_outcomes(self) -> None:
        while True:
            try:
                outcome: EpisodeOutcome = self._outcomes.get_nowait()
            except queue.Empty:
                return
            self._episodes_changed = True
            self._saves_in_flight = max(0, self._saves_in_flight - 1)
            record = self._pending_records.popleft() if self._pending_records else None
            if self.state == SessionState.SAVING and self._saves_in_flight == 0:
                self.state = SessionState.TELEOP
            if record is None:
                continue
            if outcome.kind == OutcomeKind.SAVED:
                record.state = EpisodeState.SAVED
                record.episode_index = outcome.episode_index
                record.frames = outcome.length
                record.save_latency_s = outcome.save_latency_s
                self.saved_count += 1
                self._say(f"episode {record.number} saved as index {outcome.episode_index} "
                          f"({outcome.length} frames, {outcome.save_latency_s:.2f} s)",
                          kind=EventKind.EPISODE, data=record.view().to_wire())
                for callback in self._on_saved_callbacks:
                    callback(record)
            elif outcome.kind == OutcomeKind.FAILED:
                record.state = EpisodeState.FAILED
                record.message = outcome.message
                self._say(f"episode {record.number} could not be saved: {outcome.message}",
                          kind=EventKind.EPISODE, data=record.view().to_wire())
            elif record.state != EpisodeState.ABORTED:
                record.state = EpisodeState.DISCARDED

    def _apply_copier_events(self, *, sync: bool = False) -> None:
        """Runs every tick: one non-blocking poll, and work only when a copy finished (or with
        ``sync``, after the worker stopped and its last events were drained by ``stop``)."""
        if self.copier is None:
            return
        events = self.copier.poll()
        if events:
            self._episodes_changed = True  # progress, copies done: the pending count may change
        if sync or any(event[0] == "done" for event in events):
            by_index = {r.episode_index: r for r in self.episodes if r.episode_index is not None}
            for copy in self.copier.completed:
                record = by_index.get(copy.episode_index)
                if record is not None:
                    record.isr_frames = copy.kept
                    record.copy_selected_early = copy.selected_early
                    if record.save_requested_at is not None:
                        record.copy_latency_s = copy.done_at - record.save_requested_at
        while self.copier.errors:
            self._say(f"standardized copy failed: {self.copier.errors.pop(0)}")

    def _write_timing(self, outcome: EpisodeOutcome) -> None:
        from app.datasets.recording_meta import record_episode_timing

        try:
            record_episode_timing(self.config.raw_dir, outcome.episode_index, outcome.timing or {},
                                  save_latency_s=outcome.save_latency_s)
        except OSError as exc:
            self._say(f"could not write the timing figures of episode {outcome.episode_index}: {exc}")

    # ------------------------------------------------------------------ views
    def _to_realtime_ns(self, monotonic_s: float) -> int:
        return int(monotonic_s * 1e9) + self._realtime_offset_ns

    def _say(self, message: str, *, kind: EventKind = EventKind.MESSAGE, data: dict | None = None) -> None:
        log.info(message)
        self.messages.append(message)
        self.events.append(kind, message, data)

    def set_devices(self, rows: tuple[DeviceRow, ...]) -> None:
        """The rig's health rows, from whoever reads the drivers' counters (at a low rate)."""
        self._devices = tuple(rows)

    @property
    def isr_pending(self) -> int:
        """Saved raw episodes of this run whose standardized copy is not written yet."""
        done = {c.episode_index for c in (self.copier.completed if self.copier else [])}
        pending = sum(1 for r in self.episodes if r.state == EpisodeState.SAVED and r.episode_index not in done)
        if self.copier is not None and self.copier.busy:
            pending = max(pending, 1)
        return pending

    @property
    def ready(self) -> bool:
        return (self._episode is None and self._saves_in_flight == 0 and self.isr_pending == 0
                and self.state not in (SessionState.RECORDING, SessionState.SAVING))

    def snapshot(self) -> Snapshot:
        """The newest snapshot the tick published; built now when the loop does not run."""
        published = self._published
        if published is not None and self._thread is not None:
            return published
        with self._snapshot_lock:
            return self._build_snapshot(self.clock())

    def _build_snapshot(self, now: float) -> Snapshot:
        """A frozen view: only values and tuples, so readers on other threads never see it change.
        Costs a few tens of microseconds; the parts that change rarely are rebuilt on change."""
        if self._episodes_changed:
            self._episodes_changed = False
            current = self._episode
            self._episode_views = tuple(r.view() for r in self.episodes if r is not current)
            self._isr_pending = self.isr_pending
        episodes = self._episode_views
        current = self._episode
        if current is not None:
            episodes = episodes + (current.view(),)
        self._ticks_since_figures += 1
        if self._ticks_since_figures >= FIGURES_EVERY_TICKS:
            self._ticks_since_figures = 0
            periods, errors = list(self._recent_periods), list(self._recent_errors)
            self._loop_figures = ((1.0 / float(np.mean(periods))) if periods else 0.0,
                                  float(np.percentile(np.abs(errors), 99) * 1e3) if errors else 0.0)
        devices, state = self._devices, self.state.value
        if self._alerts_from != (devices, state):
            self._alerts_from = (devices, state)
            self._alerts = rig_alerts(devices, state)
        leader, follower = self._leader, self._follower
        progress = self.copier.progress if self.copier is not None else None
        mapped = None if leader is None else self.mapping.follower_joints(leader.joints_rad)
        return Snapshot(
            state=state,
            task=self.config.task,
            episode_number=None if current is None else current.number,
            episode_elapsed_s=(now - current.started_at) if current is not None else 0.0,
            leader_joints=None if leader is None else tuple(np.asarray(leader.joints_rad, dtype=float).tolist()),
            leader_gripper=None if leader is None else float(leader.gripper),
            leader_mapped_joints=None if mapped is None else tuple(mapped.tolist()),
            leader_mapped_gripper=None if leader is None else self.mapping.follower_gripper(leader.gripper),
            leader_age_s=None if leader is None else now - leader.t_monotonic,
            follower_joints=None if follower is None else tuple(np.asarray(follower.joints_rad, dtype=float).tolist()),
            follower_gripper=None if follower is None else float(follower.gripper_m),
            follower_age_s=None if follower is None else follower.feedback_age_s,
            follower_faults=() if follower is None else tuple(f.description for f in follower_faults(follower)),
            command_joints=None if self.last_command is None else tuple(self.last_command.tolist()),
            command_gripper=self.last_command_gripper,
            loop_hz=self._loop_figures[0],
            period_error_p99_ms=self._loop_figures[1],
            overruns=self._overruns_total,
            saved_episodes=self.saved_count,
            isr_pending=self._isr_pending,
            isr_progress=None if progress is None else (progress.episode_index, progress.frames_done,
                                                        progress.frames_total),
            episodes=episodes,
            messages=tuple(self.messages)[-12:],
            devices=devices,
            alerts=self._alerts,
            ready=(current is None and self._saves_in_flight == 0 and self._isr_pending == 0
                   and self.state not in (SessionState.RECORDING, SessionState.SAVING)),
            last_event_seq=self.events.last_seq,
        )


def _replace_task(config: RigConfig, task: str) -> RigConfig:
    from dataclasses import replace

    return replace(config, task=task)


def _capture_age_s(frame, now: float) -> float | None:
    """Age of a frame since its device captured it, where the device's clock is this host's
    monotonic clock (the simulated rig's cameras); None otherwise."""
    if frame.timestamp_domain == "system_monotonic" and frame.device_timestamp_ms is not None:
        return now - frame.device_timestamp_ms / 1e3
    return None
