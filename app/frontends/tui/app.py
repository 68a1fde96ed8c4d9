"""`isr-teleop tui`: the operator's screen while collecting demonstrations.

The screen is a client of the recording daemon (:mod:`app.daemon`), the only process that owns the
rig: it subscribes to the daemon's snapshot stream over the control socket, draws it at 10 Hz, and
turns keys into commands. Nothing here can stall the 30 Hz loop — the ISR preview is computed in a
process of its own from the standardized copy on disk — and killing the screen, or closing its
terminal, leaves the recording running; a screen started again attaches to it.

By default it starts the daemon (its own process group, its log in the dataset directory) unless
one is already listening on the socket; quitting stops a daemon the TUI started, after asking while
an episode is being recorded or standardized copies are pending. ``--attach`` only attaches, and
quitting leaves the daemon running.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import os
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path

from textual import work
from textual.app import App, ComposeResult
from textual.binding import Binding
from textual.containers import Horizontal, Vertical
from textual.screen import ModalScreen, Screen
from textual.widgets import Button, Footer, Header, Input, Label, ProgressBar, Static

from app.frontends.client import ConnectionStatus, DaemonClient, NotConnectedError
from app.frontends.tui.preview import IsrPreview, load_preview
from app.frontends.tui.terminal_driver import OperatorTerminalDriver
from app.frontends.tui.widgets import (
    AlertBar,
    CopyProgress,
    EpisodeTable,
    IsrPreviewPanel,
    JointLimits,
    JointPanel,
    MessageLog,
    RigStatus,
    SessionFigures,
    SessionFiguresView,
    StateBanner,
    episode_rows,
    format_duration,
    joint_rows,
)
from app.recording.snapshot import EventKind, SessionState
from app.startup import freeze_heap

log = logging.getLogger(__name__)

SNAPSHOT_INTERVAL_S = 0.1  # the screen follows the daemon at 10 Hz
MESSAGE_KINDS = (EventKind.MESSAGE, EventKind.EPISODE, EventKind.ALERT, EventKind.ESTOP, EventKind.FAILED)

PreviewLoader = Callable[[int], IsrPreview]


class Phase(enum.StrEnum):
    """What the screen can show: the daemon's session, or why not."""

    CONNECTING = "connecting"  # no connection yet, or the daemon is still opening the session
    RUNNING = "running"
    LOST = "lost"  # the connection dropped; reconnecting
    FAILED = "failed"  # the daemon could not start the session
    CLOSING = "closing"  # the daemon is shutting down at this screen's request


class ProcessPreviewLoader:
    """Computes previews in a process of its own (spawned once, kept for the next episode): reading
    two datasets and summarizing an episode is CPU work this screen's process does not do."""

    def __init__(self, raw_dir: str, isr_dir: str, gripper_max_m: float):
        self.raw_dir, self.isr_dir, self.gripper_max_m = raw_dir, isr_dir, gripper_max_m
        self._pool = None

    def __call__(self, episode_index: int) -> IsrPreview:
        if self._pool is None:
            import multiprocessing
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                                             initializer=_lower_priority)
        return self._pool.submit(load_preview, self.raw_dir, self.isr_dir, episode_index,
                                 gripper_max_m=self.gripper_max_m).result()

    def shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)
            self._pool = None


def _lower_priority() -> None:
    with contextlib.suppress(OSError):
        os.nice(5)  # below the screen's threads, whose niceness it inherits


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
                yield Static("Quitting ends it and stops the recording daemon, after it has written the standardized copies.",
                             classes="dialog-note")
                with Horizontal(classes="dialog-buttons"):
                    yield Button("Save it and quit (s)", id="save", variant="primary")
                    yield Button("Discard it and quit (d)", id="discard", variant="error")
                    yield Button("Keep recording (Esc)", id="stay")
            else:
                copies = "copy is" if self.pending == 1 else "copies are"
                yield Label(f"{self.pending or 'A'} standardized {copies} still being written.",
                            classes="dialog-title")
                yield Static("Quit now and the recording daemon writes them before it exits.", classes="dialog-note")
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
    """The daemon could not start the session: what failed and what to try, instead of a traceback."""

    BINDINGS = [Binding("q,escape", "app.quit_now", "Quit")]

    def __init__(self, message: str, hint: str):
        super().__init__()
        self.error_message = message
        self.hint = hint

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="startup-error"):
            yield Label("The recording daemon could not start the session", classes="dialog-title")
            yield Static(self.error_message, id="startup-message")
            yield Static(self.hint, classes="dialog-note")
        yield Footer()


class ClosingScreen(Screen):
    """Shown while the daemon shuts down: the episode in progress ends, the copies are written."""

    def compose(self) -> ComposeResult:
        yield Header(show_clock=False)
        with Vertical(id="closing"):
            yield Label("Finishing standardized copies…", id="closing-title", classes="dialog-title")
            yield Static("", id="closing-detail")
            yield ProgressBar(total=None, show_eta=False, id="closing-bar")
        yield Footer()

    def on_mount(self) -> None:
        self.set_interval(0.3, self.follow)

    def follow(self) -> None:
        snapshot = self.app.client.snapshot
        if snapshot is None:
            return
        pending = snapshot.isr_pending
        last = self.app.message_lines[-1] if self.app.message_lines else ""
        self.query_one("#closing-detail", Static).update(
            f"{pending} standardized cop{'y' if pending == 1 else 'ies'} pending\n{last}")

    def failed(self, message: str) -> None:
        self.query_one("#closing-title", Label).update("Stopping the recording daemon failed")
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
        self._view_problem: str | None = None  # the screen's own trouble drawing the snapshot, if any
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
        self.refresh_view()
        self.set_interval(SNAPSHOT_INTERVAL_S, self.refresh_view)

    # -------------------------------------------------------------- following the daemon
    def refresh_view(self) -> None:
        app = self.app
        try:
            app.follow_daemon()
            phase = app.phase
            snapshot = app.client.snapshot
            banner = self.query_one(StateBanner)
            if snapshot is None or phase in (Phase.CONNECTING, Phase.FAILED):
                banner.state = phase
                banner.timer = ""
                self.query_one(AlertBar).alerts = app.connection_alerts()
                self.query_one(MessageLog).lines = tuple(app.message_lines)[-MessageLog.max_lines:]
                return
            self._show(snapshot, phase)
        except Exception as exc:  # noqa: BLE001 - said on screen; a timer that raises would end the app
            log.exception("showing the daemon's snapshot")
            self.query_one(AlertBar).alerts = (f"cannot show the session: {type(exc).__name__}: {exc}",)

    def _show(self, snapshot, phase: str) -> None:
        if self.last_snapshot is None and self.app.freeze_heap_when_drawn:
            # The modules and the drawn screen's widgets: a full collection over them holds the
            # interpreter lock for 20-50 ms every few seconds, and the e-stop key is parsed on a
            # thread that needs the lock.
            self.app.call_after_refresh(freeze_heap)
        self.last_snapshot = snapshot
        banner = self.query_one(StateBanner)
        banner.state = "lost" if phase == Phase.LOST else snapshot.state
        recording = snapshot.state == "recording"
        banner.timer = (f"episode {snapshot.episode_number}  {format_duration(snapshot.episode_elapsed_s)}"
                        if recording and snapshot.episode_number is not None else "")
        self.query_one(SessionFigures).view = SessionFiguresView(
            task=snapshot.task, loop_hz=round(snapshot.loop_hz, 1),
            period_error_p99_ms=round(snapshot.period_error_p99_ms, 1), overruns=snapshot.overruns,
            saved_episodes=snapshot.saved_episodes, isr_pending=snapshot.isr_pending)
        self.query_one(RigStatus).rows = snapshot.devices
        limits = self.app.limits
        if limits is not None:
            self.query_one(JointPanel).rows = joint_rows(snapshot, limits)
        self.query_one(EpisodeTable).rows = episode_rows(snapshot)
        progress = self.query_one(CopyProgress)
        if snapshot.isr_progress is not None:
            episode_index, done, total = snapshot.isr_progress
            progress.show(episode_index, done, total, snapshot.isr_pending)
        else:
            progress.hide()
        self.query_one(MessageLog).lines = tuple(self.app.message_lines)[-MessageLog.max_lines:]
        self.query_one(AlertBar).alerts = self.app.connection_alerts() + snapshot.alerts
        self._request_preview(snapshot)

    def _request_preview(self, snapshot) -> None:
        written = [r.episode_index for r in snapshot.episodes
                   if r.state == "saved" and r.isr_frames is not None and r.episode_index is not None]
        if written and max(written) != self._preview_requested and self.app.preview_available:
            self._preview_requested = max(written)
            self.query_one(IsrPreviewPanel).show_message(
                f"reading episode {self._preview_requested} from both datasets…")
            self.app.load_preview(self._preview_requested)

    def show_preview(self, preview: IsrPreview) -> None:
        self.query_one(IsrPreviewPanel).show(preview)

    def show_preview_error(self, episode_index: int, message: str) -> None:
        self.query_one(IsrPreviewPanel).show_message(f"preview of episode {episode_index} failed: {message}")

    # -------------------------------------------------------------- keys
    def _state(self) -> str | None:
        snapshot = self.app.client.snapshot
        return None if snapshot is None else snapshot.state

    def action_toggle_recording(self) -> None:
        self.app.send("toggle")

    def action_save(self) -> None:
        self.app.send("save")

    def action_rerecord(self) -> None:
        """LeRobot's ←: drop the episode being recorded and record it again."""
        if self._state() != "recording":
            self.notify("not recording: nothing to discard (space starts an episode)", severity="warning")
            return
        if self.app.send("discard"):
            self.app.send("start")

    def action_engage(self) -> None:
        state = self._state()
        if state == "idle":
            self.app.send("engage")
        elif state in ("estop", "fault"):
            what = "emergency stop" if state == "estop" else "a follower fault"
            self.notify(f"{what} is active: press r to reset first", severity="warning")
        elif state is not None:
            self.app.send("disengage")
        else:
            self.app.send("engage")  # says why it cannot

    def action_reset(self) -> None:
        self.app.send("reset")

    def action_edit_task(self) -> None:
        snapshot = self.app.client.snapshot
        if snapshot is None or not self.app.client.is_connected:
            self.notify("not connected to the recording daemon", severity="error")
            return

        def apply(task: str | None) -> None:
            if task is not None:
                self.app.send("set_task", task=task)

        self.app.push_screen(TaskDialog(snapshot.task, snapshot.state == "recording"), apply)

    def action_reconnect_cameras(self) -> None:
        self.app.send("reconnect_cameras", notify_reply=True)

    def action_screenshot(self) -> None:
        self.app.save_operator_screenshot()

    def action_quit_app(self) -> None:
        self.app.request_quit()


# ------------------------------------------------------------------ the application
class TeleopApp(App[int]):
    """The operator's screen, attached to a daemon through ``client`` (a :class:`DaemonClient`)."""

    CSS_PATH = "tui.tcss"
    TITLE = "isr-teleop"
    ENABLE_COMMAND_PALETTE = False
    BINDINGS = [
        # Always active, also over dialogs: priority, so no widget can swallow it ...
        Binding("ctrl+x", "estop", "E-STOP", show=False, priority=True),
        # ... and plain x wherever no text is being typed.
        Binding("x", "estop", "E-STOP", show=False),
    ]

    def __init__(self, client: DaemonClient, *, daemon=None, detach_on_quit: bool = False,
                 preview_loader: PreviewLoader | None = None, screenshot_dir: Path | None = None,
                 sub_title: str | None = None, driver_class=None, freeze_heap_when_drawn: bool = False):
        super().__init__(driver_class=driver_class)
        self.freeze_heap_when_drawn = freeze_heap_when_drawn
        self.client = client
        self.daemon = daemon  # a DaemonProcess this screen started, or None
        self.detach_on_quit = detach_on_quit
        self._preview_loader = preview_loader
        self._screenshot_dir = screenshot_dir
        self._sub_title = sub_title
        self.failure: str | None = None
        self.closing = False
        self._shutdown_sent = False
        self.message_lines: deque[str] = deque(maxlen=50)
        self.main_screen = MainScreen()
        self._error_screen_shown = False
        _start_resource_tracker()

    def on_mount(self) -> None:
        if self._sub_title is not None:
            self.sub_title = self._sub_title
        self.push_screen(self.main_screen)

    # -------------------------------------------------------------- what the daemon says
    @property
    def hello(self) -> dict | None:
        return self.client.hello

    @property
    def limits(self) -> JointLimits | None:
        hello = self.hello
        return None if hello is None or "limits" not in hello else JointLimits.from_hello(hello["limits"])

    @property
    def stops_daemon_on_quit(self) -> bool:
        if self.detach_on_quit:
            return False
        return self.daemon is not None or (self.hello or {}).get("launched_by") == "tui"

    @property
    def phase(self) -> Phase:
        if self.closing:
            return Phase.CLOSING
        if self.failure is not None:
            return Phase.FAILED
        client, snapshot = self.client, self.client.snapshot
        if client.status == ConnectionStatus.CONNECTING or snapshot is None:
            return Phase.CONNECTING
        if client.status != ConnectionStatus.CONNECTED:
            return Phase.LOST
        if snapshot.state == SessionState.STARTING:
            return Phase.CONNECTING
        if snapshot.state == SessionState.FAILED:
            return Phase.FAILED
        return Phase.RUNNING

    def follow_daemon(self) -> None:
        """Takes the new events and watches the daemon process; runs on the refresh timer."""
        if self.hello is not None and self._sub_title is None:
            self._sub_title = _describe(self.hello, attached=self.daemon is None)
            self.sub_title = self._sub_title
        for event in self.client.pop_events():
            if event.kind in MESSAGE_KINDS:
                self.message_lines.append(event.text)
            if event.kind == EventKind.FAILED and self.failure is None:
                self.failure = event.data.get("reason") or event.text
        if self.closing:
            self._follow_shutdown()
            return
        if self.daemon is not None and self.failure is None and self.daemon.poll() is not None:
            self.failure = f"daemon failed: {self.daemon.failure_reason()}"
        if self.failure is not None and not self._error_screen_shown:
            self._error_screen_shown = True
            hint = ("Check that the leader's USB cable and the follower's CAN adapter are plugged in and powered, "
                    "that the config names the right serial port, CAN channel and camera serials, and that no "
                    "other program holds them."
                    + (f" The daemon's log: {self.daemon.log_path}." if self.daemon is not None else "")
                    + " Press q to quit.")
            self.push_screen(StartupErrorScreen(self.failure, hint))

    def connection_alerts(self) -> tuple[str, ...]:
        phase = self.phase
        if phase == Phase.LOST:
            return (f"connection to the recording daemon lost ({self.client.last_error}); reconnecting… "
                    "The recording goes on in the daemon: the leader's button still starts and saves episodes.",)
        if phase == Phase.CONNECTING and self.client.status != ConnectionStatus.CONNECTED:
            if self.daemon is not None and self.daemon.poll() is None:
                # The daemon opens its socket once it has imported its dataset libraries (seconds).
                return ("starting the recording daemon… (loading its dataset libraries)",)
            return (f"connecting to the recording daemon… ({self.client.last_error or self.client.path})",)
        return ()

    # -------------------------------------------------------------- commands
    def send(self, cmd: str, *, notify_reply: bool = False, **args) -> bool:
        """Sends a command; says on screen when it could not be sent or the daemon refused it."""
        try:
            future = self.client.send(cmd, **args)
        except NotConnectedError as exc:
            self.notify(f"{cmd}: {exc}", severity="error")
            return False
        future.add_done_callback(lambda f: self._on_app_thread(self._show_reply, cmd, f, notify_reply))
        return True

    def _on_app_thread(self, function, *args, **kwargs) -> None:
        if threading.get_ident() == self._thread_id:
            function(*args, **kwargs)
        else:
            with contextlib.suppress(RuntimeError):  # the app is shutting down
                self.call_from_thread(function, *args, **kwargs)

    def _show_reply(self, cmd: str, future, notify_reply: bool) -> None:
        try:
            reply = future.result()
        except Exception as exc:  # noqa: BLE001 - the connection closed before the reply
            self.notify(f"{cmd}: no reply ({exc})", severity="warning")
            return
        if not reply.get("ok"):
            self.notify(f"{cmd}: {reply.get('error', 'refused')}", severity="error")
        elif notify_reply:
            cameras = reply.get("cameras")
            self.notify(reply.get("message") or (f"reconnecting {', '.join(cameras)}" if cameras else "done"))

    def action_estop(self) -> None:
        self.send_estop()

    def send_estop(self) -> None:
        """Sends the emergency stop now, from whichever thread calls: the terminal driver's input
        thread sends it before the key reaches this app's loop. The daemon sends the stop frame from
        its socket thread as soon as the line arrives."""
        try:
            self.client.send("estop")
        except NotConnectedError as exc:
            log.error("emergency stop not sent: %s", exc)
            self._on_app_thread(self.notify, f"EMERGENCY STOP NOT SENT: {exc} — use the arm's own stop",
                                severity="error", timeout=10)

    def is_estop_key(self, key: str) -> bool:
        """ctrl+x always; x wherever no text is being typed (the bindings above, decided here for the
        terminal driver's input thread, which asks before the key reaches this app's loop)."""
        if key == "ctrl+x":
            return True
        if key != "x":
            return False
        try:
            return not isinstance(self.focused, Input)
        except Exception:  # noqa: BLE001 - no screen yet: the key goes the ordinary way, to the bindings
            return False

    # -------------------------------------------------------------- the ISR preview
    @property
    def preview_available(self) -> bool:
        return self._preview_loader is not None or self.hello is not None

    def _loader(self) -> PreviewLoader:
        if self._preview_loader is None:
            hello = self.hello
            self._preview_loader = ProcessPreviewLoader(hello["dataset"]["raw"], hello["dataset"]["isr"],
                                                        float(hello["limits"]["gripper_max_m"]))
        return self._preview_loader

    @work(thread=True, exclusive=True, exit_on_error=False, group="preview")
    def load_preview(self, episode_index: int) -> None:
        try:
            preview = self._loader()(episode_index)
        except Exception as exc:  # noqa: BLE001
            log.exception("computing the ISR preview of episode %d", episode_index)
            self.call_from_thread(self.main_screen.show_preview_error, episode_index, f"{type(exc).__name__}: {exc}")
        else:
            self.call_from_thread(self.main_screen.show_preview, preview)

    # -------------------------------------------------------------- quitting
    async def action_quit(self) -> None:
        """Textual's own ctrl+q: quit the same careful way as q."""
        self.request_quit()

    def request_quit(self) -> None:
        """q / Esc. Detaching leaves the daemon running; stopping a daemon this screen started asks
        first while an episode is recorded or copies are pending."""
        if self.closing:
            return
        snapshot = self.client.snapshot
        if self.phase == Phase.FAILED or not self.stops_daemon_on_quit:
            self.leave(1 if self.phase == Phase.FAILED else 0)
        elif not self.client.is_connected or snapshot is None:
            self.begin_shutdown("save")
        elif snapshot.state == "recording":
            self.push_screen(QuitDialog(recording=True, pending=snapshot.isr_pending), self._quit_answer)
        elif snapshot.isr_pending or snapshot.state == "saving" or not snapshot.ready:
            self.push_screen(QuitDialog(recording=False, pending=snapshot.isr_pending), self._quit_answer)
        else:
            self.begin_shutdown("save")

    def _quit_answer(self, choice: str | None) -> None:
        if choice is not None:
            self.begin_shutdown("discard" if choice == "discard" else "save")

    def begin_shutdown(self, mode: str) -> None:
        """Asks the daemon to end the episode in progress (save | discard), finish the copies and exit;
        without a connection, a daemon this screen started gets SIGTERM (which saves, as configured)."""
        if self.closing:
            return
        self.closing = True
        self.closing_screen = ClosingScreen()
        self.push_screen(self.closing_screen)
        try:
            self.client.send("shutdown", mode=mode)
            self._shutdown_sent = True
        except NotConnectedError:
            if self.daemon is not None and self.daemon.poll() is None:
                self.daemon.proc.send_signal(signal.SIGTERM)
                self._shutdown_sent = True
            else:
                self.closing_screen.failed("not connected to the recording daemon")
                self.bind("q", "quit_now", description="Quit")

    def _follow_shutdown(self) -> None:
        if not self._shutdown_sent:
            return
        if self.daemon is not None:
            code = self.daemon.poll()
            if code is not None:
                self.leave(0 if code == 0 else 1)
        elif self.client.status != ConnectionStatus.CONNECTED:
            self.leave(0)  # the daemon closed its socket: it has exited

    def leave(self, code: int) -> None:
        if isinstance(self._preview_loader, ProcessPreviewLoader):
            self._preview_loader.shutdown()
        self.exit(code, code)

    def action_quit_now(self) -> None:
        """From the start-up error screen, or after stopping the daemon failed."""
        self.leave(1 if self.failure is not None or self.closing else 0)

    @property
    def screenshot_dir(self) -> Path:
        if self._screenshot_dir is not None:
            return self._screenshot_dir
        hello = self.hello or {}
        dataset = hello.get("dataset")
        if dataset:
            return Path(dataset["root"]) / dataset["name"] / "screenshots"
        return Path.cwd() / "screenshots"

    def save_operator_screenshot(self) -> Path | None:
        try:
            directory = self.screenshot_dir
            directory.mkdir(parents=True, exist_ok=True)
            name = time.strftime("tui-%Y%m%d-%H%M%S.svg")
            path = Path(self.save_screenshot(filename=name, path=str(directory)))
        except OSError as exc:
            self.notify(f"could not save the screenshot: {exc}", severity="error")
            return None
        self.notify(f"screenshot saved to {path}")
        return path


def _describe(hello: dict, *, attached: bool) -> str:
    dataset = hello.get("dataset") or {}
    rig = "simulated rig" if hello.get("simulated") else "real rig"
    how = "attached" if attached else "daemon started here"
    return f"{dataset.get('name', '?')} · {rig} · {Path(dataset.get('root', '.')) / dataset.get('name', '')} · {how}"


def _start_resource_tracker() -> None:
    """multiprocessing's resource tracker (used by the preview process's queues) is spawned with the
    process's stderr descriptor; while Textual runs, sys.stderr is a capture object without one and
    the spawn fails. Started now, it is reused later."""
    from multiprocessing import resource_tracker

    try:
        resource_tracker.ensure_running()
    except Exception:  # noqa: BLE001 - the preview says so if it really cannot start its process
        log.exception("starting multiprocessing's resource tracker")


# ------------------------------------------------------------------ running it from the command line
@contextlib.contextmanager
def terminal_kept_for_textual(log_path: Path):
    """Sends the process's logging, C-library output and child processes' stderr to a file, while
    Textual keeps drawing on the terminal: anything else writing to fd 2 would tear the screen."""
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


def run_tui(*, socket_path: Path, attach: bool, config=None, config_path: Path | None = None) -> int:
    """`isr-teleop tui`: attaches to the daemon on ``socket_path``, starting one with ``config`` first
    unless ``attach`` is set or a daemon already listens there."""
    from app.frontends.control import socket_is_live
    from app.frontends.daemon_process import DaemonProcess, daemon_command

    daemon = None
    if attach:
        log_path = _state_dir() / "isr-teleop-tui.log"
    else:
        dataset_dir = config.dataset.root / config.dataset.name
        log_path = dataset_dir / "isr-teleop-tui.log"
        if not socket_is_live(socket_path):
            command = daemon_command(config_path=config_path, root=config.dataset.root, name=config.dataset.name,
                                     socket_path=socket_path, launched_by="tui")
            daemon = DaemonProcess(command, socket_path=socket_path,
                                   log_path=dataset_dir / "isr-teleop-daemon.log").start()
    client = DaemonClient(socket_path, rate_hz=1.0 / SNAPSHOT_INTERVAL_S).start()  # what the screen draws
    try:
        with terminal_kept_for_textual(log_path):
            # The driver lowers this process's threads by UI_NICENESS, all but the one reading keys.
            app = TeleopApp(client, daemon=daemon, detach_on_quit=attach, driver_class=OperatorTerminalDriver,
                            freeze_heap_when_drawn=True)
            app.run()
    finally:
        client.close()
    code = app.return_code or 0
    if app.failure is not None:
        print(f"the recording daemon failed: {app.failure}"
              + (f" (its log: {daemon.log_path})" if daemon is not None else ""), file=sys.stderr)
    elif not app.closing:
        print(f"detached: the recording daemon keeps running at {socket_path} "
              f"(`isr-teleop ctl shutdown --socket {socket_path}` stops it)")
    print(f"log: {log_path}")
    return code


def _state_dir() -> Path:
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "isr-teleop"
