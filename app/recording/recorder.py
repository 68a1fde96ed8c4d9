"""The raw-dataset writer thread: frames in, saved episodes out, never on the control tick.

The control tick only puts frames on a bounded queue. This thread opens one LeRobot writer
session per episode (a crash costs only the episode in progress), feeds the streaming video
encoders, and saves or discards on request. A full queue means the writer cannot keep up; the
episode is aborted with a clear message rather than recorded with holes.
"""

from __future__ import annotations

import enum
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from app.datasets.features import depth_keys, video_keys
from app.datasets.frame_histograms import FrameHistogramLog
from app.datasets.writer import EpisodeDatasetWriter
from app.recording.episode_columns import EpisodeColumns

log = logging.getLogger(__name__)


class OutcomeKind(enum.StrEnum):
    SAVED = "saved"
    DISCARDED = "discarded"
    FAILED = "failed"


@dataclass(frozen=True)
class EpisodeOutcome:
    kind: OutcomeKind
    episode_index: int | None
    length: int
    message: str = ""
    save_latency_s: float = 0.0  # save requested -> writer ready for the next episode
    timing: dict | None = None


class _Begin:
    def __init__(self, task: str):
        self.task = task


class _End:
    def __init__(self, save: bool, requested_at: float, reason: str, timing: dict | None):
        self.save = save
        self.requested_at = requested_at
        self.reason = reason
        self.timing = timing


_STOP = object()


class RecorderThread:
    """Owns the raw dataset writer; commands are processed strictly in order.

    With ``log_frame_histograms`` each episode's colour frames are also logged as pixel histograms
    (:mod:`app.datasets.frame_histograms`), from which the standardized copy takes its image stats
    without decoding. A failure there costs only the log: that episode's copy decodes its frames instead.

    ``on_saving(episode_index, columns)`` is called as a save begins, in this thread, with the
    episode's numeric columns (:class:`~app.recording.episode_columns.EpisodeColumns`): the copy worker
    selects its frames from them while the raw save runs. An error there costs only that head start."""

    def __init__(self, raw_dir: Path, *, fps: int, features: dict, robot_type: str,
                 vcodec: str, encoder_threads: int, crf: int, preset: str | None = None, gop: int = 1,
                 on_outcome: Callable[[EpisodeOutcome], None], max_queued_frames: int = 120,
                 log_frame_histograms: bool = False,
                 on_saving: Callable[[int, dict], None] | None = None):
        self.raw_dir = raw_dir
        depth = set(depth_keys(features))
        self._histogram_keys = ([k for k in video_keys(features) if k not in depth]
                                if log_frame_histograms else [])
        self._histograms: FrameHistogramLog | None = None
        self.writer_kwargs = dict(fps=fps, features=features, robot_type=robot_type, vcodec=vcodec,
                                  encoder_threads=encoder_threads, crf=crf, preset=preset, gop=gop)
        self.on_outcome = on_outcome
        self._on_saving = on_saving
        self._columns = EpisodeColumns(features) if on_saving is not None else None
        self.frames: queue.Queue = queue.Queue(maxsize=max_queued_frames)
        self._thread = threading.Thread(target=self._run, name="raw-writer", daemon=True)
        self._writer: EpisodeDatasetWriter | None = None
        self._failed_message: str | None = None
        self._frames_in_episode = 0
        self._episode_open = False

    def start(self) -> None:
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        self.frames.put(_STOP)
        self._thread.join(timeout)

    # ------------------------------------------------------------------ producer side (tick)
    def begin(self, task: str) -> None:
        self.frames.put(_Begin(task))

    def add(self, frame: dict) -> bool:
        """False when the queue is full: the writer is behind and the episode must be aborted."""
        try:
            self.frames.put_nowait(frame)
            return True
        except queue.Full:
            return False

    def end(self, *, save: bool, reason: str = "", timing: dict | None = None) -> None:
        self.frames.put(_End(save, time.monotonic(), reason, timing))

    # ------------------------------------------------------------------ writer side
    def _run(self) -> None:
        if (self.raw_dir / "meta" / "info.json").exists():
            self._prepare_next()  # an existing dataset: resume now, not at the first episode
        while True:
            item = self.frames.get()
            if item is _STOP:
                if self._writer is not None and self._episode_open:
                    self._finish(_End(False, time.monotonic(), "shutdown", None))
                elif self._writer is not None:
                    self._close_prepared()
                return
            try:
                if isinstance(item, _Begin):
                    self._open(item.task)
                elif isinstance(item, _End):
                    self._finish(item)
                elif self._failed_message is None and self._writer is not None:
                    item["task"] = self._task
                    self._log_histograms(item)
                    self._writer.add_frame(item)
                    self._add_column_row(item)
                    self._frames_in_episode += 1
            except Exception as exc:  # noqa: BLE001 - reported to the session, never fatal
                log.exception("raw writer failed")
                self._failed_message = f"{type(exc).__name__}: {exc}"

    def _open(self, task: str) -> None:
        self._task = task
        self._failed_message = None
        self._frames_in_episode = 0
        self._episode_open = True
        if self._columns is not None:
            self._columns.clear()
        if self._writer is None:
            self._writer = EpisodeDatasetWriter(self.raw_dir, **self.writer_kwargs)
            self._writer.open()
        self._discard_histograms()
        if self._histogram_keys:
            try:
                self._histograms = FrameHistogramLog(self.raw_dir, self._writer.episode_index, self._histogram_keys)
            except OSError:
                log.warning("cannot log this episode's frame histograms; its copy decodes its frames instead",
                            exc_info=True)

    def _log_histograms(self, frame: dict) -> None:
        if self._histograms is None:
            return
        try:
            self._histograms.add(frame)
        except Exception:  # noqa: BLE001 - the log is a cache: the copy decodes instead
            log.warning("logging frame histograms failed; this episode's copy decodes its frames instead",
                        exc_info=True)
            self._discard_histograms()

    def _finish_histograms(self) -> None:
        if self._histograms is None:
            return
        try:
            self._histograms.finish()
        except Exception:  # noqa: BLE001
            log.warning("finishing the frame histograms failed; the copy decodes its frames instead", exc_info=True)
            self._discard_histograms()

    def _discard_histograms(self) -> None:
        histograms, self._histograms = self._histograms, None
        if histograms is not None:
            histograms.discard()

    def _add_column_row(self, frame: dict) -> None:
        if self._columns is None or len(self._columns) != self._frames_in_episode:
            return  # off, or given up on for this episode
        try:
            self._columns.add(frame)
        except Exception:  # noqa: BLE001 - only the copy's head start is lost
            log.warning("keeping the episode's columns for the copy worker failed", exc_info=True)

    def _hand_over_columns(self, episode_index: int) -> None:
        if self._columns is None or len(self._columns) != self._frames_in_episode:
            return  # off, or given up on for this episode
        try:
            self._on_saving(episode_index, self._columns.columns())
        except Exception:  # noqa: BLE001 - the copy selects from the committed episode instead
            log.warning("handing the episode's columns to the copy worker failed", exc_info=True)

    def _prepare_next(self) -> None:
        """Opens the next episode's writer session right after a save, while nothing records:
        opening takes a burst of interpreter time that would otherwise land in the first
        ticks of the next episode."""
        if self._writer is not None or not self.frames.empty():
            return
        try:
            writer = EpisodeDatasetWriter(self.raw_dir, **self.writer_kwargs)
            writer.open()
            self._writer = writer
        except Exception:  # noqa: BLE001 - the next begin() opens (and reports) again
            log.warning("could not prepare the next episode's writer", exc_info=True)

    def _close_prepared(self) -> None:
        writer, self._writer = self._writer, None
        try:
            writer.discard()
        except Exception:  # noqa: BLE001
            log.warning("closing the prepared writer failed", exc_info=True)

    def _finish(self, end: _End) -> None:
        writer, self._writer = self._writer, None
        length = self._frames_in_episode
        try:
            if writer is None:
                outcome = EpisodeOutcome(OutcomeKind.FAILED, None, 0, self._failed_message or "no episode open")
            elif self._failed_message is not None or not end.save or length == 0:
                self._discard_histograms()
                writer.discard()
                if self._failed_message is not None:
                    outcome = EpisodeOutcome(OutcomeKind.FAILED, None, length, self._failed_message)
                else:
                    msg = end.reason or ("empty episode" if end.save else "discarded")
                    outcome = EpisodeOutcome(OutcomeKind.DISCARDED, None, length, msg)
            else:
                self._finish_histograms()  # before the save: the copy worker hears of the episode after it
                self._hand_over_columns(writer.episode_index)
                saved = writer.save()
                self._histograms = None  # the copy worker's now: it removes the log once the copy is done
                outcome = EpisodeOutcome(OutcomeKind.SAVED, saved.episode_index, saved.length,
                                         save_latency_s=time.monotonic() - end.requested_at,
                                         timing=end.timing)
        except Exception as exc:  # noqa: BLE001
            log.exception("saving the episode failed")
            self._discard_histograms()
            outcome = EpisodeOutcome(OutcomeKind.FAILED, None, length, f"{type(exc).__name__}: {exc}")
        self._failed_message = None
        self._episode_open = False
        self.on_outcome(outcome)
        if outcome.kind != OutcomeKind.FAILED:
            self._prepare_next()
