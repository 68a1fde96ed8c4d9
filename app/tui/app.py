"""`isr-teleop tui`: the operator's screen while collecting demonstrations.

It drives the same :class:`app.session.Session` as the headless daemon: keys become session
commands, and a 10 Hz timer reads ``session.snapshot()`` (cheap) into small widgets. Everything
slow — opening the session (the lerobot import, connecting the rig), the ISR preview, closing
(waiting for the standardized copies) — runs in worker threads, so the event loop never blocks and
the control tick keeps its deadlines.
"""

from __future__ import annotations

import contextlib
import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Footer, Header, Input, Label, ProgressBar, Static

from app.tui.preview import IsrPreview, load_preview
from app.tui.widgets import (
    AlertBar,
    CopyProgress,
    EpisodeTable,
    IsrPreviewPanel,
    JointPanel,
    MessageLog,
    RigStatus,
    SessionFigures,
    SessionFiguresView,
    StateBanner,
    episode_rows,
    format_duration,
    joint_rows,
    rig_alerts,
    rig_rows,
)

log = logging.getLogger(__name__)

SNAPSHOT_INTERVAL_S = 0.1  # the screen follows the session at 10 Hz
RIG_INTERVAL_S = 0.5  # device counters change slowly; reading them costs locks on driver threads

PreviewLoader = Callable[[int], IsrPreview]


def preview_loader_for(config) -> PreviewLoader:
    def load(episode_index: int) -> IsrPreview:
        return load_preview(config.raw_dir, config.isr_dir, episode_index, isr=config.isr,
                            gripper_max_m=config.gripper.stroke_max_m)

    return load


# ------------------------------------------------------------------ dialogs
class Dialog(ModalScreen):
    """A modal dialog. Textual stops the binding chain at a modal screen, so the e-stop key is bound
    here again (ctrl+x needs nothing: it is a priority binding of the App)."""

    BINDINGS = [Binding("x", "app.estop", "E-STOP")]


class TaskDialog(Dialog):
    """Edits the task description given to the next episode."""

    BINDINGS = [Binding("escape", "cancel", "Cancel")]

    def __init__(self, task: str, recording: bool):
        super().__init__()
        self.initial_task = task
        self.recording = recording

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog", classes="dialog"):
            yield Label("Task description (stored with each episode)", classes="dialog-title")
            yield Input(value=self.initial_task, id="task-input")
            note = "Enter saves, Esc cancels. ctrl+x = emergency stop while typing."
            if self.recording:
                note = "Applies from the next episode. " + note
            yield Static(note, classes="dialog-note")
            yield Static("", id="task-error", classes="dialog-error")

    def on_input_submitted(self, event: Input.Submitted) -> None:
        value = event.value.strip()
        if not value:
            self.query_one("#task-error", Static).update("The task description must not be empty.")
            return
        self.dismiss(value)

    def action_cancel(self) -> None:
        self.dismiss(None)


class QuitDialog(Dialog):
    """Asks before quitting while an episode is being recorded or a standardized copy is due.

    Returns "save" / "discard" (the episode in progress), "wait" (for the copies) or None (stay).
    """

    BINDINGS = [Binding("escape", "stay", "Stay"), Binding("s", "choose('save')", "Save & quit", show=False),
                Binding("d", "choose('discard')", "Discard & quit", show=False),
                Binding("y", "choose('wait')", "Quit", show=False)]

    def __init__(self, recording: bool, pending: int):
        super().__init__()
        self.recording = recording
        self.pending = pending

    def compose(self) -> ComposeResult:
        with Vertical(id="dialog", classes="dialog"):
            if self.recording:
                yield Label("An episode is being recorded.", classes="dialog-title")
                yield Static("Quitting ends it. The standardized copies are finished before the program exits.",
                             classes="dialog-note")
                with Horizontal(classes="dialog-buttons"):
                    yield Button("Save it and quit (s)", id="save", variant="primary")
                    yield Button("Discard it and quit (d)", id="discard", variant="error")
                    yield Button("Keep recording (Esc)", id="stay")
            else:
                copies = "copy is" if self.pending == 1 else "copies are"
                yield Label(f"{self.pending or 'A'} standardized {copies} still being written.",
                            classes="dialog-title")
                yield Static("Quit now and the program waits for them before it exits.", classes="dialog-note")
                with Horizontal(classes="dialog-buttons"):
                    yield Button("Quit when they are written (y)", id="wait", variant="primary")
                    yield Button("Stay (Esc)", id="stay")

    def on_button_pressed(self, event: Button.Pressed) -> None:
        self.dismiss(None if event.button.id == "stay" else event.button.id)

    def action_choose(self, choice: str) -> None:
        if choice in ("save", "discard") and not self.recording:
            return
        if choice == "wait" and self.recording:
            return
        self.dismiss(choice)

    def action_stay(self) -> None:
        self.dismiss(None)


# ------------------------------------------------------------------ screens
class StartupErrorScreen(Screen):
    """The session could not open: what failed and what to try, instead of a traceback."""

    BINDINGS = [Binding("q,escape", "app.quit_now", "Quit")]

    def __init__(self, message: str, hint: str):
        super().__init__()
        self.error_message = message
        self.hint = hint

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="startup-error"):
            yield Label("The recording session could not start", classes="dialog-title")
            yield Static(self.error_message, id="startup-message")
            yield Static(self.hint, classes="dialog-note")
        yield Footer()


class ClosingScreen(Screen):
    """Shown while the session closes: the episode in progress ends, the copies are written."""

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="closing"):
            yield Label("Finishing standardized copies…", id="closing-title", classes="dialog-title")
            yield Static("", id="closing-detail")
            yield ProgressBar(total=None, show_eta=False, id="closing-bar")
        yield Footer()

    def on_mount(self) -> None:
        self.set_interval(0.5, self.follow)

    def follow(self) -> None:
        try:
            snapshot = self.app.session.snapshot()
        except Exception:  # noqa: BLE001 - the session is being torn down
            return
        pending = snapshot.isr_pending
        last = snapshot.messages[-1] if snapshot.messages else ""
        self.query_one("#closing-detail", Static).update(
            f"{pending} standardized cop{'y' if pending == 1 else 'ies'} pending\n{last}")

    def failed(self, message: str) -> None:
        self.query_one("#closing-title", Label).update("Closing the session failed")
        self.query_one("#closing-detail", Static).update(f"{message}\nPress q to leave.")
        self.query_one("#closing-bar").display = False


class MainScreen(Screen):
    BINDINGS = [
        Binding("x", "app.estop", "E-STOP"),  # first in the footer; the App binds it again for dialogs
        Binding("space", "toggle_recording", "Record/stop"),
        Binding("right", "save", "Save", key_display="→"),
        Binding("left", "rerecord", "Discard+re-record", key_display="←"),
        Binding("e", "engage", "Engage/disengage"),
        Binding("r", "reset", "Reset e-stop"),
        Binding("t", "edit_task", "Task"),
        Binding("c", "reconnect_cameras", "Reconnect cameras"),
        Binding("p", "screenshot", "Screenshot"),
        Binding("q", "quit_app", "Quit"),
        Binding("escape", "quit_app", "Quit", show=False),
    ]

    def __init__(self):
        super().__init__()
        self._rig_rows: tuple = ()
        self._view_problem: str | None = None  # the screen's own trouble reading the session, if any
        self._preview_requested: int | None = None
        self.last_snapshot = None

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        yield AlertBar(id="alerts")
        with Horizontal(id="top"):
            with Vertical(id="session-panel", classes="panel") as panel:
                panel.border_title = "Session"
                yield StateBanner(id="state")
                yield SessionFigures(id="figures")
            with Vertical(id="rig-panel", classes="panel") as panel:
                panel.border_title = "Rig"
                yield RigStatus(id="rig")
        with Horizontal(id="middle"):
            with Vertical(id="joints-panel", classes="panel") as panel:
                panel.border_title = "Joints (rad) and gripper (m): leader mapped, command, follower"
                yield JointPanel(id="joints")
            with Vertical(id="episodes-panel", classes="panel") as panel:
                panel.border_title = "Episodes of this session"
                yield EpisodeTable(id="episodes")
                yield CopyProgress(id="copy-progress")
        preview = IsrPreviewPanel(id="preview", classes="panel")
        preview.border_title = "ISR preview"
        yield preview
        with Vertical(id="messages-panel", classes="panel") as panel:
            panel.border_title = "Messages"
            yield MessageLog(id="messages")
        yield Footer()

    def on_mount(self) -> None:
        self.query_one(CopyProgress).hide()
        self.refresh_rig()
        self.refresh_view()
        self.set_interval(RIG_INTERVAL_S, self.refresh_rig)
        self.set_interval(SNAPSHOT_INTERVAL_S, self.refresh_view)

    # -------------------------------------------------------------- following the session
    @property
    def session(self):
        return self.app.session

    def refresh_rig(self) -> None:
        if self.app.phase != "running":
            return
        try:
            self._rig_rows = rig_rows(self.session.rig, self.session.config)
        except Exception as exc:  # noqa: BLE001 - a driver mid-reconnect must not take the screen down
            log.exception("reading the rig status")
            self._rig_rows = ()
            self._view_problem = f"rig status unavailable: {type(exc).__name__}: {exc}"
            return
        self._view_problem = None
        self.query_one(RigStatus).rows = self._rig_rows

    def refresh_view(self) -> None:
        phase = self.app.phase
        if phase != "running":
            banner = self.query_one(StateBanner)
            banner.state = phase
            banner.timer = ""
            return
        try:
            snapshot = self.session.snapshot()
            self._show(snapshot)
        except Exception as exc:  # noqa: BLE001 - said on screen; a timer that raises would end the app
            log.exception("showing the session snapshot")
            self.query_one(AlertBar).alerts = (f"session status unavailable: {type(exc).__name__}: {exc}",)

    def _show(self, snapshot) -> None:
        self.last_snapshot = snapshot
        banner = self.query_one(StateBanner)
        banner.state = snapshot.state
        recording = snapshot.state == "recording"
        number = snapshot.episodes[-1].number if recording and snapshot.episodes else None
        banner.timer = f"episode {number}  {format_duration(snapshot.episode_elapsed_s)}" if recording else ""
        self.query_one(SessionFigures).view = SessionFiguresView(
            task=snapshot.task, loop_hz=round(snapshot.loop_hz, 1),
            period_error_p99_ms=round(snapshot.period_error_p99_ms, 1), overruns=snapshot.overruns,
            saved_episodes=snapshot.saved_episodes, isr_pending=snapshot.isr_pending)
        config = self.session.config
        self.query_one(JointPanel).rows = joint_rows(snapshot, self.session.mapping, config.safety, config.gripper)
        self.query_one(EpisodeTable).rows = episode_rows(snapshot)
        progress = self.query_one(CopyProgress)
        if snapshot.isr_progress is not None:
            episode_index, done, total = snapshot.isr_progress
            progress.show(episode_index, done, total, snapshot.isr_pending)
        else:
            progress.hide()
        self.query_one(MessageLog).lines = tuple(snapshot.messages[-MessageLog.max_lines:])
        alerts = rig_alerts(self._rig_rows, snapshot.state)
        self.query_one(AlertBar).alerts = alerts + ((self._view_problem,) if self._view_problem else ())
        self._request_preview(snapshot)

    def _request_preview(self, snapshot) -> None:
        written = [r.episode_index for r in snapshot.episodes
                   if r.state == "saved" and r.isr_frames is not None and r.episode_index is not None]
        if written and max(written) != self._preview_requested:
            self._preview_requested = max(written)
            self.query_one(IsrPreviewPanel).show_message(
                f"reading episode {self._preview_requested} from both datasets…")
            self.app.load_preview(self._preview_requested)

    def show_preview(self, preview: IsrPreview) -> None:
        self.query_one(IsrPreviewPanel).show(preview)

    def show_preview_error(self, episode_index: int, message: str) -> None:
        self.query_one(IsrPreviewPanel).show_message(f"preview of episode {episode_index} failed: {message}")

    # -------------------------------------------------------------- keys
    def _session_state(self) -> str:
        return self.last_snapshot.state if self.last_snapshot is not None else self.app.phase

    def _session_running(self) -> bool:
        if self.app.phase != "running":
            self.notify(f"the session is not running ({self.app.phase})", severity="warning")
            return False
        return True

    def action_toggle_recording(self) -> None:
        if self._session_running():
            self.session.command("toggle")

    def action_save(self) -> None:
        if self._session_running():
            self.session.command("save")

    def action_rerecord(self) -> None:
        """LeRobot's ←: drop the episode being recorded and record it again."""
        if not self._session_running():
            return
        if self._session_state() != "recording":
            self.notify("not recording: nothing to discard (space starts an episode)", severity="warning")
            return
        self.session.command("discard")
        self.session.command("start")

    def action_engage(self) -> None:
        if not self._session_running():
            return
        state = self._session_state()
        if state == "idle":
            self.session.command("engage")
        elif state == "estop":
            self.notify("emergency stop is active: press r to reset first", severity="warning")
        else:
            self.session.command("disengage")

    def action_reset(self) -> None:
        if self._session_running():
            self.session.command("reset")

    def action_edit_task(self) -> None:
        if not self._session_running():
            return

        def apply(task: str | None) -> None:
            if task is None:
                return
            try:
                self.session.set_task(task)
            except ValueError as exc:
                self.notify(str(exc), severity="error")

        self.app.push_screen(TaskDialog(self.session.config.task, self._session_state() == "recording"), apply)

    def action_reconnect_cameras(self) -> None:
        if self._session_running():
            self.app.reconnect_cameras()

    def action_screenshot(self) -> None:
        self.app.save_operator_screenshot()

    def action_quit_app(self) -> None:
        self.app.request_quit()


# ------------------------------------------------------------------ the application
class TeleopApp(App[int]):
    """The operator's screen. ``session`` is a :class:`Session` or any object with its interface."""

    CSS_PATH = "tui.tcss"
    TITLE = "isr-teleop"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS = [
        # Always active, also over dialogs: priority, so no widget can swallow it ...
        Binding("ctrl+x", "estop", "E-STOP", show=False, priority=True),
        # ... and plain x wherever no text is being typed.
        Binding("x", "estop", "E-STOP", show=False),
    ]

    def __init__(self, session, *, preview_loader: PreviewLoader | None = None,
                 screenshot_dir: Path | None = None, sub_title: str | None = None):
        super().__init__()
        self.session = session
        config = session.config
        self.preview_loader = preview_loader or preview_loader_for(config)
        self.screenshot_dir = screenshot_dir or (config.dataset.root / config.dataset.name / "screenshots")
        self.sub_title = sub_title if sub_title is not None else (
            f"{config.dataset.name} · {'simulated rig' if config.simulated else 'real rig'} · "
            f"{config.dataset.root / config.dataset.name}")
        self.phase = "connecting"  # connecting | running | failed | closing
        self._opened = threading.Event()
        self._start_failed = False
        self._close_failed = False
        self.main_screen = MainScreen()
        _start_resource_tracker()

    def on_mount(self) -> None:
        self.push_screen(self.main_screen)
        self.open_session()

    # -------------------------------------------------------------- workers
    @work(thread=True, exit_on_error=False, group="session")
    def open_session(self) -> None:
        try:
            self.session.open()
            self.session.start_loop()
        except Exception as exc:  # noqa: BLE001 - shown on the error screen, never as a traceback
            log.exception("opening the session")
            self.call_from_thread(self._startup_failed, exc)
        else:
            self.call_from_thread(setattr, self, "phase", "running")
        finally:
            self._opened.set()

    def _startup_failed(self, exc: BaseException) -> None:
        self.phase = "failed"
        self._start_failed = True
        message = f"{type(exc).__name__}: {exc}"
        hint = ("Check that the leader's USB cable and the follower's CAN adapter are plugged in and powered, "
                "that the config names the right serial port, CAN channel and camera serials, and that no "
                "other program holds them. The log file has the details. Press q to quit.")
        self.push_screen(StartupErrorScreen(message, hint))

    @work(thread=True, exclusive=True, exit_on_error=False, group="preview")
    def load_preview(self, episode_index: int) -> None:
        try:
            preview = self.preview_loader(episode_index)
        except Exception as exc:  # noqa: BLE001
            log.exception("computing the ISR preview of episode %d", episode_index)
            self.call_from_thread(self.main_screen.show_preview_error, episode_index, f"{type(exc).__name__}: {exc}")
        else:
            self.call_from_thread(self.main_screen.show_preview, preview)

    @work(thread=True, exclusive=True, exit_on_error=False, group="cameras")
    def reconnect_cameras(self) -> None:
        """Re-opens every camera whose stream ended (unplugged), e.g. after its cable is plugged back."""
        cameras = getattr(self.session.rig, "cameras", {}) or {}
        ended = [name for name, camera in cameras.items() if camera.stats().status == "unplugged"]
        if not ended:
            self.call_from_thread(self.notify, "every camera is streaming: nothing to reconnect")
            return
        for name in ended:
            try:
                cameras[name].connect()
            except Exception as exc:  # noqa: BLE001 - still unplugged: say so, try again later
                log.warning("reconnecting camera %r: %s", name, exc)
                self.call_from_thread(self.notify, f"camera {name!r} did not reconnect: {exc}", severity="error")
            else:
                self.call_from_thread(self.notify, f"camera {name!r} reconnected")

    @work(thread=True, exit_on_error=False, group="session")
    def close_session(self, save_in_progress: bool, screen: ClosingScreen) -> None:
        self._opened.wait()
        try:
            self.session.close(save_in_progress=save_in_progress, wait_for_copies=True)
        except Exception as exc:  # noqa: BLE001
            log.exception("closing the session")
            self.call_from_thread(screen.failed, f"{type(exc).__name__}: {exc}")
            self.call_from_thread(self._allow_leaving)
            return
        code = 1 if self._start_failed else 0
        self.call_from_thread(self.exit, code, code)

    def _allow_leaving(self) -> None:
        self._close_failed = True
        self.bind("q", "quit_now", description="Quit")

    # -------------------------------------------------------------- actions

    def action_estop(self) -> None:
        # Sent even before the session runs: Session.command("estop") sends the stop frame itself.
        try:
            self.session.command("estop")
        except Exception as exc:  # noqa: BLE001
            log.exception("emergency stop")
            self.notify(f"emergency stop failed: {exc}", severity="error")

    async def action_quit(self) -> None:
        """Textual's own ctrl+q: quit the same careful way as q."""
        self.request_quit()

    def request_quit(self) -> None:
        """q / Esc: confirm while recording or while copies are due, then close the session."""
        if self.phase == "closing":
            return
        snapshot = None
        if self.phase == "running":
            try:
                snapshot = self.session.snapshot()
            except Exception:  # noqa: BLE001 - quit anyway
                log.exception("reading the session snapshot")
        if snapshot is not None and snapshot.state == "recording":
            self.push_screen(QuitDialog(recording=True, pending=snapshot.isr_pending), self._quit_answer)
        elif snapshot is not None and (snapshot.isr_pending or snapshot.state == "saving" or not snapshot.ready):
            self.push_screen(QuitDialog(recording=False, pending=snapshot.isr_pending), self._quit_answer)
        else:
            self.begin_shutdown(save_in_progress=False)

    def _quit_answer(self, choice: str | None) -> None:
        if choice is not None:
            self.begin_shutdown(save_in_progress=choice == "save")

    def begin_shutdown(self, *, save_in_progress: bool) -> None:
        if self.phase == "closing":
            return
        self.phase = "closing"
        screen = ClosingScreen()
        self.push_screen(screen)
        self.close_session(save_in_progress, screen)

    def action_quit_now(self) -> None:
        """From the start-up error screen, or after closing failed."""
        if self._close_failed:
            self.exit(1, 1)
        else:
            self.begin_shutdown(save_in_progress=False)

    def save_operator_screenshot(self) -> Path | None:
        try:
            self.screenshot_dir.mkdir(parents=True, exist_ok=True)
            name = time.strftime("tui-%Y%m%d-%H%M%S.svg")
            path = Path(self.save_screenshot(filename=name, path=str(self.screenshot_dir)))
        except OSError as exc:
            self.notify(f"could not save the screenshot: {exc}", severity="error")
            return None
        self.notify(f"screenshot saved to {path}")
        return path


def _start_resource_tracker() -> None:
    """multiprocessing's resource tracker (used by the standardized-copy worker's queues) is spawned
    with the process's stderr descriptor; while Textual runs, sys.stderr is a capture object without
    one and the spawn fails. Started now, it is reused later."""
    from multiprocessing import resource_tracker

    try:
        resource_tracker.ensure_running()
    except Exception:  # noqa: BLE001 - the session reports it if it really cannot start its worker
        log.exception("starting multiprocessing's resource tracker")


# ------------------------------------------------------------------ running it from the command line
@contextlib.contextmanager
def terminal_kept_for_textual(log_path: Path):
    """Sends the process's logging, C-library output (FFmpeg) and child processes' stderr to a file,
    while Textual keeps drawing on the terminal: anything else writing to fd 2 would tear the screen."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    log_file = open(log_path, "a", buffering=1, encoding="utf-8")
    root = logging.getLogger()
    saved_handlers = root.handlers[:]
    for handler in saved_handlers:
        root.removeHandler(handler)
    file_handler = logging.StreamHandler(log_file)
    file_handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
    root.addHandler(file_handler)
    if root.level == logging.NOTSET or root.level > logging.INFO:
        root.setLevel(logging.INFO)
    terminal_fd = os.dup(2)
    saved_dunder_stderr = sys.__stderr__
    try:
        sys.stderr.flush()
        os.dup2(log_file.fileno(), 2)
        sys.__stderr__ = os.fdopen(terminal_fd, "w", closefd=False)  # Textual's driver writes here
        yield
    finally:
        sys.__stderr__.flush()
        sys.__stderr__ = saved_dunder_stderr
        os.dup2(terminal_fd, 2)
        os.close(terminal_fd)
        root.removeHandler(file_handler)
        for handler in saved_handlers:
            root.addHandler(handler)
        log_file.close()


def run_tui(config) -> int:
    """`isr-teleop tui`: opens the session on the configured rig and runs the operator's screen."""
    from app.session import Session

    log_path = config.dataset.root / config.dataset.name / "isr-teleop-tui.log"
    try:
        session = Session(config)
    except Exception as exc:  # noqa: BLE001 - e.g. an invalid feature set
        print(f"error: cannot create the recording session: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    with terminal_kept_for_textual(log_path):
        app = TeleopApp(session)
        app.run()
    print(f"log: {log_path}")
    return app.return_code or 0
