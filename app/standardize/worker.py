"""Writes the standardized (ISR) copies in a background process.

The copy is built from the raw dataset on disk, so the recording process keeps flat memory and
a crash of either process loses nothing: what is pending is derived from the two datasets
(raw episodes not yet in the isr dataset) and completed at the next start-up. The worker runs
at a lower CPU priority so the 30 Hz control tick keeps its deadlines on a small machine.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
import queue
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from app.config import ISRSettings
from app.datasets import lerobot_api
from app.startup import configure_process, dataset_worker_context, freeze_heap

log = logging.getLogger(__name__)

_SYNC = "sync"
_STOP = "stop"


@dataclass(frozen=True)
class CompletedCopy:
    episode_index: int
    kept: int
    total: int
    done_at: float  # time.monotonic() when the copy was committed
    selected_early: bool = False  # its frames were selected while the raw save ran


@dataclass(frozen=True)
class _ColumnsAhead:
    """An episode's numeric columns, sent as its raw save begins (see EarlySelector)."""

    episode_index: int
    fps: int
    columns: dict


@dataclass
class CopyProgress:
    episode_index: int
    frames_done: int
    frames_total: int


def _worker_main(raw_dir: str, isr_dir: str, isr: ISRSettings, vcodec: str,
                 encoder_threads: int, crf: int, preset: str | None, gripper_max_m: float, requests,
                 events) -> None:
    try:
        os.nice(10)
    except OSError:
        pass
    # Ctrl-C and systemd's stop signal reach the whole process group. The recording process
    # decides when this worker stops (after the pending copies), so the worker ignores them.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    configure_process(log_level=None)
    # Import everything (torch, lerobot) now, at start-up, not during a recording.
    lerobot_api.import_dataset_stack()
    from app.datasets.frame_histograms import remove_empty_folder, remove_logs
    from app.standardize.copy import complete_pending
    from app.standardize.selectors import EarlySelector

    selector = EarlySelector(isr_selector(isr, gripper_max_m=gripper_max_m))
    warm_up_isr(isr)
    # What start-up made: a full collection during a copy would otherwise walk it, about 0.2 s.
    freeze_heap()
    writer_kwargs = {"encoder_threads": encoder_threads, "crf": crf, "preset": preset}
    # The recording process (also when this process was forked by the fork server, which a SIGTERM
    # to the process group stops at once): gone when its end of the start-up connection closes.
    recording_process = mp.parent_process()
    prepared = False  # the copy repaired and meta/isr.json checked, by this process, with no error since

    def select_ahead(msg) -> bool:
        """Selects the frames of an episode whose columns were sent ahead; False for other messages."""
        if not isinstance(msg, _ColumnsAhead):
            return False
        selector.select_ahead(msg.episode_index, msg.fps, msg.columns)
        return True

    while True:
        try:
            msg = requests.get(timeout=1.0)
        except queue.Empty:
            if recording_process is not None and not recording_process.is_alive():
                return  # the recording process is gone; its next start completes what is pending
            continue
        except (EOFError, OSError):
            return
        if select_ahead(msg):
            continue
        if msg == _STOP:
            remove_empty_folder(Path(raw_dir))  # asked to stop: the recorder has stopped, no log is begun
            return
        # Coalesce bursts of sync requests: one pass completes everything pending. A stop
        # queued behind them still lets that pass run first.
        stop_after = False
        try:
            while True:
                queued = requests.get_nowait()
                # Columns sent ahead are the next episode's already: selected now, ahead of its sync.
                if not select_ahead(queued) and queued == _STOP:
                    stop_after = True
        except queue.Empty:
            pass
        current = [None]
        try:
            def started(episode_index: int) -> None:
                current[0] = episode_index
                events.put(("progress", episode_index, 0, 0))

            def progress(done: int, total: int) -> None:
                events.put(("progress", current[0], done, total))

            def finished(result) -> None:
                # CLOCK_MONOTONIC is the machine's, so the recording process can compare it with its own
                events.put(("done", result.episode_index, result.kept, result.total, time.monotonic(),
                            result.episode_index in selector.selected_early))
                # The frame histograms the recorder logged are of no use once the copy is committed
                # (earlier ones too: a crash can fall between a commit and this).
                remove_logs(Path(raw_dir), below=result.episode_index + 1)

            complete_pending(Path(raw_dir), Path(isr_dir), selector, vcodec=vcodec, progress=progress,
                             writer_kwargs=writer_kwargs, on_start=started, on_episode=finished,
                             prepare=not prepared)
            prepared = True
        except Exception as exc:  # noqa: BLE001 - reported to the session
            prepared = False
            events.put(("error", None, f"{type(exc).__name__}: {exc}"))
        events.put(("idle",))
        if stop_after:
            remove_empty_folder(Path(raw_dir))
            return


def warm_up_isr(settings: ISRSettings) -> None:
    """Run the configured ISR once on a short made-up path, so that its compiled kernels are loaded from
    numba's cache now (about 0.2 s) and not in the first copy of the session."""
    import numpy as np

    import isr
    from app.standardize.signals import isr_params, keyframes_mode

    frames = 60
    t = np.arange(frames) / 30.0
    positions = np.stack([0.3 + 0.1 * np.sin(t), 0.1 * np.cos(2 * t), 0.2 + 0.05 * t], axis=1)
    gripper = (t > t[frames // 2]).astype(np.float64)  # one gripper change: its keyframe rules run too
    isr.resample(positions, t, params=isr_params(settings), gripper=gripper, keyframes=keyframes_mode(settings.keyframes))


def isr_selector(isr: ISRSettings, *, gripper_max_m: float):
    """The configured ISR run on a raw episode: EE positions, the gripper signal, capture times."""
    from app.standardize.selectors import default_isr_selector
    from app.standardize.signals import isr_params, keyframes_mode

    return default_isr_selector(isr_params(isr), keyframes=keyframes_mode(isr.keyframes), gripper_max_m=gripper_max_m,
                                use_capture_times=isr.use_capture_times)


class StandardizedCopyWorker:
    """Front end in the recording process; the work happens in a child process, forked from the
    dataset workers' fork server or (``fork_from_here``) from the recording process itself."""

    def __init__(self, raw_dir: Path, isr_dir: Path, isr: ISRSettings, *, vcodec: str,
                 encoder_threads: int, crf: int, gripper_max_m: float, preset: str | None = None,
                 fork_from_here: bool = False):
        """``fork_from_here``: fork the worker from this process at start(), which must then have no
        other thread (else the fork server is used, and the log says why)."""
        self._fork_here = fork_from_here and threading.active_count() == 1
        if fork_from_here and not self._fork_here:
            log.info("the copy worker is started from the fork server: this process already runs threads (%s), "
                     "and forking it could leave the worker a lock another thread held",
                     ", ".join(t.name for t in threading.enumerate()))
        ctx = mp.get_context("fork") if self._fork_here else dataset_worker_context()
        self._requests = ctx.Queue()
        self._events = ctx.Queue()
        self._process = ctx.Process(
            target=_worker_main, name="isr-copy",
            args=(str(raw_dir), str(isr_dir), isr, vcodec, encoder_threads, crf, preset, gripper_max_m,
                  self._requests, self._events),
            daemon=True)
        self._lock = threading.Lock()
        self.progress: CopyProgress | None = None
        self.errors: list[str] = []
        self.completed: list[CompletedCopy] = []
        self._outstanding = 0  # sync requests not yet answered by an "idle" event
        self._starter: threading.Thread | None = None

    def start(self) -> None:
        if self._fork_here:
            self._start_process()  # a fork: quick, and from the one thread there is
            return
        # Starting waits for the fork server to import the dataset stack (seconds, the first time in
        # a process): off the caller's thread, so the recording process goes on opening meanwhile.
        self._starter = threading.Thread(target=self._start_process, name="isr-copy-start", daemon=True)
        self._starter.start()

    def _start_process(self) -> None:
        try:
            self._process.start()
        except Exception as exc:  # noqa: BLE001 - said by the session; nothing is lost
            self.errors.append(f"the copy worker did not start ({type(exc).__name__}: {exc}); the pending "
                               "copies are written at the next start")

    def select_ahead(self, episode_index: int, fps: int, columns: dict) -> None:
        """The numeric columns of the episode about to be committed as `episode_index` (any thread):
        the worker selects its frames now, and checks them against the committed episode."""
        self._requests.put(_ColumnsAhead(episode_index, fps, columns))

    def request_sync(self) -> None:
        with self._lock:
            self._outstanding += 1
        self._requests.put(_SYNC)

    def poll(self) -> list[tuple]:
        """Drains worker events; call from any thread (cheap, never blocks)."""
        out = []
        while True:
            try:
                event = self._events.get_nowait()
            except queue.Empty:
                break
            except (EOFError, OSError):
                break
            out.append(event)
            with self._lock:
                kind = event[0]
                if kind == "progress":
                    self.progress = CopyProgress(event[1], event[2], event[3])
                elif kind == "done":
                    self.completed.append(CompletedCopy(*event[1:]))
                    self.progress = None
                elif kind == "error":
                    self.errors.append(event[2])
                elif kind == "idle":
                    self._outstanding = 0
                    self.progress = None
        return out

    @property
    def busy(self) -> bool:
        with self._lock:
            return self._outstanding > 0

    @property
    def pid(self) -> int | None:
        """The worker process's id once it is started."""
        return self._process.pid

    @property
    def alive(self) -> bool:
        starting = self._starter is not None and self._starter.is_alive()
        return starting or self._process.is_alive()

    def stop(self, *, wait: bool = True, timeout: float | None = None) -> None:
        """With ``wait`` the pending copies finish first (the application never exits with one pending)."""
        self._requests.put(_STOP)
        if self._starter is not None:
            self._starter.join()
        if self._process.pid is None:  # never started: the fork server could not start it
            return
        if wait:
            self._process.join(timeout)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(5)
        self.poll()
