"""The headless recording daemon: `isr-teleop record --headless`.

Episodes start and stop by the leader's right button and by the control socket. SIGTERM (and
Ctrl-C) save or discard the episode in progress, as configured, and the process exits only
after every standardized copy is written.
"""

from __future__ import annotations

import logging
import signal
import threading
import time

from app.config import RigConfig
from app.control import ControlServer
from app.session import Session

log = logging.getLogger(__name__)


def status_of(session: Session) -> dict:
    snap = session.snapshot()
    return {
        "ok": True,
        "state": snap.state,
        # "idle" only when nothing is pending: no open episode, no save, no standardized copy due.
        "activity": "idle" if snap.ready else "busy",
        "ready": snap.ready,
        "task": snap.task,
        "saved_episodes": snap.saved_episodes,
        "isr_pending": snap.isr_pending,
        "loop_hz": round(snap.loop_hz, 2),
        "period_error_p99_ms": round(snap.period_error_p99_ms, 3),
        "episodes": [
            {"number": e.number, "state": e.state, "episode_index": e.episode_index, "frames": e.frames,
             "isr_frames": e.isr_frames, "duration_s": round(e.duration_s, 2), "message": e.message}
            for e in snap.episodes
        ],
        "messages": snap.messages[-5:],
    }


class Daemon:
    def __init__(self, config: RigConfig, *, episodes: int | None = None):
        self.config = config
        self.episodes = episodes
        self.session = Session(config)
        self.server = ControlServer(config.daemon.socket_path, self._dispatch)
        self._stop = threading.Event()
        self._stop_reason = ""
        self._beyond_request = False

    def _dispatch(self, cmd: str, _request: dict) -> dict:
        if cmd == "status":
            return status_of(self.session)
        if cmd in ("start", "save", "discard", "estop", "reset", "engage", "disengage"):
            self.session.command(cmd)
            return {"ok": True, "accepted": cmd, "state": self.session.state.value}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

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
        try:
            self.session.open()
            self.server.start()
            log.info("control socket at %s", cfg.daemon.socket_path)
            self.session.start_loop()
            if cfg.daemon.auto_engage:
                self.session.command("engage")
            while not self._stop.wait(0.2):
                if self.episodes is not None and self.session.saved_count >= self.episodes:
                    # An episode begun after the K-th save is beyond the request: discard it.
                    self._beyond_request = True
                    self.request_stop(f"{self.episodes} episode(s) saved")
        finally:
            save = cfg.daemon.on_sigterm == "save" and not self._beyond_request
            log.info("stopping (%s): %s the episode in progress, finishing standardized copies",
                     self._stop_reason or "error", "saving" if save else "discarding")
            try:
                self.server.stop()
            finally:
                self.session.close(save_in_progress=save, wait_for_copies=True)
                for sig, handler in previous_handlers.items():
                    signal.signal(sig, handler)
        snap = self.session.snapshot()
        log.info("done: %d episode(s) saved this run, datasets at %s and %s", snap.saved_episodes,
                 cfg.raw_dir, cfg.isr_dir)
        return 0


def run_daemon(config: RigConfig, episodes: int | None = None) -> int:
    started = time.monotonic()
    code = Daemon(config, episodes=episodes).run()
    log.info("daemon ran for %.1f s", time.monotonic() - started)
    return code
