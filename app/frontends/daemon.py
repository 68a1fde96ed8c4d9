"""The recording daemon: `isr-teleop record --headless`, the only process that owns the rig.

It holds the session (the 30 Hz tick, the dataset writers, the standardized-copy worker) and
serves every user interface over its control socket (:mod:`app.control`): the TUI, `isr-teleop
ctl`, scripts. Episodes also start and stop by the leader's right button. SIGTERM (and Ctrl-C)
save or discard the episode in progress, as configured, and the process exits only after every
standardized copy is written. The socket is up before the rig connects, so a client sees the
start-up (and a start-up failure, with its reason) instead of a missing socket.

This process imports no UI toolkit and does no preview work.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import signal
import threading
import time
import uuid

from app.config import RigConfig
from app.frontends.control import ControlServer
from app.recording.commands import COMMANDS, PROTOCOL_VERSION, CommandSpec
from app.recording.health import rig_rows
from app.recording.scheduling import SchedulingReport, schedule_session, schedule_threads
from app.recording.session import Session
from app.recording.snapshot import EventKind, Health, SessionState, Snapshot

log = logging.getLogger(__name__)

HEALTH_INTERVAL_S = 0.5  # device counters change slowly; reading them takes locks on driver threads


def status_of(snapshot: Snapshot) -> dict:
    return {"ok": True, **snapshot.to_wire()}


class Daemon:
    def __init__(self, config: RigConfig, *, episodes: int | None = None, launched_by: str = "cli",
                 standardized_copies: bool = True):
        self.config = config
        self.episodes = episodes
        self.launched_by = launched_by
        self.session = Session(config, standardized_copies=standardized_copies)
        self.events = self.session.events
        self.server = ControlServer(config.daemon.socket_path, self)
        self.run_id = uuid.uuid4().hex
        self.started_at = time.time()
        self.scheduling = SchedulingReport(config.timing.realtime_priority, config.timing.nice)
        self.failure: str | None = None
        self._stop = threading.Event()
        self._stop_reason = ""
        self._save_on_stop: bool | None = None  # None: as configured ([daemon].on_sigterm)
        self._beyond_request = False
        self._reconnecting = threading.Lock()
        self._health_thread: threading.Thread | None = None
        self._alerted: set[tuple[str, str]] = set()

    # ------------------------------------------------------------------ the socket's backend
    def snapshot(self) -> Snapshot:
        snapshot = self.session.snapshot()
        if self.failure is not None:
            return dataclasses.replace(snapshot, state=SessionState.FAILED,
                                       messages=snapshot.messages[-11:] + (self.failure,))
        return snapshot

    def execute(self, spec: CommandSpec, args: dict) -> dict:
        name = spec.name
        if name == "hello":
            return self.hello()
        if name == "status":
            return status_of(self.snapshot())
        if name == "estop":
            self.session.command("estop")
            self.server.wake()  # the e-stop event goes out now, not at the next snapshot
            sent = self.session.rig.follower is not None
            reply = {"ok": sent, "accepted": name, "state": self.session.state.value}
            if not sent:
                reply["error"] = "no follower connected: nothing to stop — use the arm's own stop if it moves"
            return reply
        if self.failure is not None:
            return {"ok": False, "error": f"the daemon failed at start-up: {self.failure}"}
        if name == "shutdown":
            mode = args["mode"] or self.config.daemon.on_sigterm
            self._save_on_stop = mode == "save"
            self.request_stop(f"shutdown requested ({mode})")
            return {"ok": True, "accepted": name, "mode": mode}
        if name == "set_task":
            try:
                self.session.set_task(args["task"])
            except ValueError as exc:
                return {"ok": False, "error": str(exc)}
            return {"ok": True, "accepted": name, "task": self.session.config.task}
        if self.session.state in (SessionState.STARTING, SessionState.DISCONNECTED):
            return {"ok": False, "error": f"the rig is not connected yet (state {self.session.state.value})"}
        if name == "reconnect_cameras":
            return self._reconnect_cameras()
        if spec.session:
            self.session.command(name)
            return {"ok": True, "accepted": name, "state": self.session.state.value}
        return {"ok": False, "error": f"{name!r} is not served by this daemon"}

    def hello(self) -> dict:
        cfg = self.config
        rig = self.session.rig.describe() if self.session.rig.is_connected else None
        return {
            "ok": True,
            "protocol": PROTOCOL_VERSION,
            "run_id": self.run_id,
            "pid": os.getpid(),
            "started_at": self.started_at,
            "launched_by": self.launched_by,
            "config_path": str(cfg.source),
            "simulated": cfg.simulated,
            "rig": rig,
            "dataset": {"root": str(cfg.dataset.root), "name": cfg.dataset.name, "raw": str(cfg.raw_dir),
                        "isr": str(cfg.isr_dir)},
            "fps": cfg.fps,
            "cameras": [{"name": c.name, "backend": c.backend, "serial": c.serial,
                         "device": None if c.device is None else str(c.device)} for c in cfg.cameras],
            "follower_channel": cfg.follower.channel,
            "limits": {"joint_min_rad": list(cfg.safety.joint_min_rad), "joint_max_rad": list(cfg.safety.joint_max_rad),
                       "gripper_min_m": cfg.gripper.stroke_min_m, "gripper_max_m": cfg.gripper.stroke_max_m},
            "scheduling": self.scheduling.to_wire(),
            "clients": self.server.client_count,
            # Every Python thread by name with its native id (what `top -H` shows as the process's name).
            "threads": {thread.name: thread.native_id for thread in threading.enumerate()},
            "commands": list(COMMANDS),
        }

    # ------------------------------------------------------------------ background work
    def _reconnect_cameras(self) -> dict:
        cameras = self.session.rig.cameras
        ended = [name for name, camera in cameras.items() if camera.stats().status == "unplugged"]
        if not ended:
            return {"ok": True, "accepted": "reconnect_cameras", "cameras": [],
                    "message": "every camera is streaming: nothing to reconnect"}
        if not self._reconnecting.acquire(blocking=False):
            return {"ok": False, "error": "a camera reconnect is already in progress"}

        def reconnect() -> None:
            try:
                for name in ended:
                    try:
                        cameras[name].connect()
                    except Exception as exc:  # noqa: BLE001 - still unplugged: say so, try again later
                        self.session._say(f"camera {name!r} did not reconnect: {exc}")
                    else:
                        self.session._say(f"camera {name!r} reconnected")
                self._schedule_io_threads()
            finally:
                self._reconnecting.release()

        threading.Thread(target=reconnect, name="camera-reconnect", daemon=True).start()
        return {"ok": True, "accepted": "reconnect_cameras", "cameras": ended}

    def _schedule_io_threads(self) -> None:
        threads = self.session.critical_thread_ids()
        known = {t.name: t.native_id for t in self.scheduling.threads}
        changed = {name: tid for name, tid in threads.items() if known.get(name) != tid}
        if changed:
            timing = self.config.timing
            schedule_threads(changed, realtime_priority=timing.realtime_priority, nice=timing.nice,
                             report=self.scheduling)
            log.info("scheduling: %s (%s)", self.scheduling.summary(), ", ".join(sorted(changed)))

    def _watch_health(self) -> None:
        """Device rows for the snapshots, alert events when a device faults, scheduling of new
        I/O threads (a camera reconnect starts one)."""
        while not self._stop.wait(HEALTH_INTERVAL_S):
            try:
                rows = rig_rows(self.session.rig, self.config)
                self.session.set_devices(rows)
                faults = {(r.name, r.status) for r in rows if r.health == Health.FAULT}
                for name, status in sorted(faults - self._alerted):
                    row = next(r for r in rows if r.name == name)
                    self.events.append(EventKind.ALERT, f"{name} {status}" + (f": {row.problem}" if row.problem else ""),
                                       {"device": name, "status": status, "active": True})
                for name, status in sorted(self._alerted - faults):
                    self.events.append(EventKind.ALERT, f"{name} recovered", {"device": name, "status": status,
                                                                      "active": False})
                self._alerted = faults
                self._schedule_io_threads()
            except Exception:  # noqa: BLE001 - a driver mid-reconnect; the next round tries again
                log.debug("reading the rig's health failed", exc_info=True)

    # ------------------------------------------------------------------ running
    def request_stop(self, reason: str) -> None:
        self._stop_reason = reason
        self._stop.set()

    def run(self) -> int:
        cfg = self.config
        previous_handlers = {}
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                previous_handlers[sig] = signal.signal(sig, lambda s, _f: self.request_stop(signal.Signals(s).name))
            except ValueError:  # not the main thread (tests): the caller stops us instead
                pass
        # The session's niceness covers the children too (the copy worker, the sim-rig): one setting
        # for every process of the session, whenever it starts.
        self.scheduling.session = schedule_session(cfg.timing.session_nice)
        log.info("scheduling: %s", self.scheduling.session.describe())
        prepare_error: Exception | None = None
        try:
            # Before the control socket's thread starts: with this the only thread, the copy worker
            # is forked from this process and shares its imports (app.recording.session.Session.prepare).
            self.session.prepare(fork_copy_worker=True)
        except Exception as exc:  # noqa: BLE001 - said to the clients as a start-up failure below
            prepare_error = exc
        opened = False
        try:
            self.server.start()
            log.info("control socket at %s", cfg.daemon.socket_path)
            try:
                if prepare_error is not None:
                    raise prepare_error
                self.session.open()
            except Exception as exc:  # noqa: BLE001 - said to the clients, then raised for the CLI
                self.failure = f"{type(exc).__name__}: {exc}"
                self.events.append(EventKind.FAILED, f"start-up failed: {self.failure}", {"reason": self.failure})
                self.server.wake()
                raise
            opened = True
            self.session.start_loop()
            self.session.wait_for_loop_start(2.0)
            self._schedule_io_threads()
            self._health_thread = threading.Thread(target=self._watch_health, name="rig-health", daemon=True)
            self._health_thread.start()
            if cfg.daemon.auto_engage:
                self.session.command("engage")
            while not self._stop.wait(0.2):
                if self.episodes is not None and self.session.saved_count >= self.episodes:
                    # An episode begun after the K-th save is beyond the request: discard it.
                    self._beyond_request = True
                    self.request_stop(f"{self.episodes} episode(s) saved")
        finally:
            self._stop.set()
            save = self._save_on_stop if self._save_on_stop is not None else cfg.daemon.on_sigterm == "save"
            save = save and not self._beyond_request
            if opened:
                log.info("stopping (%s): %s the episode in progress, finishing standardized copies",
                         self._stop_reason or "error", "saving" if save else "discarding")
            try:
                # Clients keep their stream while the episode is saved and the copies are written,
                # so a front end can show the shutdown's progress.
                # After a failed start-up the copies a previous run left pending wait for the next.
                self.session.close(save_in_progress=save, wait_for_copies=opened)
            finally:
                if self._health_thread is not None:
                    self._health_thread.join(2.0)
                self.server.stop()
                for sig, handler in previous_handlers.items():
                    signal.signal(sig, handler)
        snap = self.session.snapshot()
        log.info("done: %d episode(s) saved this run, datasets at %s and %s", snap.saved_episodes,
                 cfg.raw_dir, cfg.isr_dir)
        return 0


def run_daemon(config: RigConfig, episodes: int | None = None, *, launched_by: str = "cli") -> int:
    started = time.monotonic()
    code = Daemon(config, episodes=episodes, launched_by=launched_by).run()
    log.info("daemon ran for %.1f s", time.monotonic() - started)
    return code
