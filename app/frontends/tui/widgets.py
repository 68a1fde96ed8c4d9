"""The small widgets of the operator's screen.

Each widget holds one reactive *view*: an immutable, already rounded value built from the session
snapshot. Textual re-renders a widget only when its view changes, so the 10 Hz refresh costs
little while nothing moves. The ``*_view`` functions build those values and are pure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rich.table import Table
from rich.text import Text
from textual.app import ComposeResult
from textual.containers import Horizontal, Vertical
from textual.reactive import reactive
from textual.widgets import ProgressBar, Static
from textual_plotext import PlotextPlot

from app.frontends.tui.grid import GridColumn, text_grid
from app.frontends.tui.preview import IsrPreview
from app.recording.snapshot import DeviceRow

STATE_LABELS = {
    "connecting": "CONNECTING…",
    "disconnected": "DISCONNECTED",
    "idle": "IDLE",
    "engaging": "ENGAGING",
    "teleop": "TELEOP",
    "recording": "● RECORDING",
    "saving": "SAVING",
    "estop": "E-STOP",
    "fault": "FOLLOWER FAULT",
    "closing": "CLOSING",
    "failed": "DAEMON FAILED",
    "starting": "STARTING…",
    "lost": "CONNECTION LOST",
}

# Share of a joint's range: closer to a limit than this is shown as a warning / as an error.
NEAR_LIMIT_FRACTION = 0.08
AT_LIMIT_FRACTION = 0.02


def format_duration(seconds: float) -> str:
    seconds = max(0.0, float(seconds))
    minutes, rest = divmod(seconds, 60.0)
    return f"{int(minutes):02d}:{rest:04.1f}"


def format_ratio(value: float | None) -> str:
    if value is None or not math.isfinite(value):
        return "—"
    return f"{value:.1%}"


# ------------------------------------------------------------------ session state
class StateBanner(Static):
    """The session state in large letters, coloured by state, with the episode timer."""

    state: reactive[str] = reactive("connecting")
    timer: reactive[str] = reactive("")

    def watch_state(self, old: str, new: str) -> None:
        self.remove_class(f"state-{old}")
        self.add_class(f"state-{new}")

    def render(self) -> Text:
        label = STATE_LABELS.get(self.state, self.state.upper())
        text = Text(label, style="bold")
        if self.timer:
            text.append(f"  {self.timer}")
        return text


@dataclass(frozen=True)
class SessionFiguresView:
    task: str = ""
    loop_hz: float = 0.0
    period_error_p99_ms: float = 0.0
    overruns: int = 0
    saved_episodes: int = 0
    isr_pending: int = 0


class SessionFigures(Static):
    """Task, control-loop rate and period error, saved and pending counts."""

    view: reactive[SessionFiguresView] = reactive(SessionFiguresView)

    def render(self) -> Text:
        v = self.view
        text = Text(no_wrap=True, overflow="ellipsis")
        text.append("task   ", style="dim")
        text.append(v.task or "—")
        text.append("\nloop   ", style="dim")
        text.append(f"{v.loop_hz:.1f} Hz", style="bold")
        text.append(" · p99 period error ", style="dim")
        text.append(f"{v.period_error_p99_ms:.1f} ms")
        text.append("\n       overruns ", style="dim")
        text.append(str(v.overruns), style="bold red" if v.overruns else "")
        text.append(" · saved ", style="dim")
        text.append(str(v.saved_episodes), style="bold")
        text.append(" · ISR copies due ", style="dim")
        text.append(str(v.isr_pending), style="bold yellow" if v.isr_pending else "")
        return text


# ------------------------------------------------------------------ rig status
HEALTH_STYLES = {"ok": "green", "warn": "yellow", "fault": "bold red"}


class RigStatus(Static):
    """Leader, follower and each camera: health, rate, sample age, error counters, identity."""

    rows: reactive[tuple[DeviceRow, ...]] = reactive(tuple)

    columns = (GridColumn("device"), GridColumn("status"), GridColumn("rate", "right"), GridColumn("age", "right"),
               GridColumn("errors", flexible=True), GridColumn("serial / firmware"))

    def render(self) -> Text:
        rows = [(row.name, Text(row.status, style=HEALTH_STYLES.get(row.health, "")), row.rate, row.age, row.errors,
                 row.identity) for row in self.rows]
        return text_grid(self.columns, rows or [("—", "not connected", "", "", "", "")], self.size.width or None)


# ------------------------------------------------------------------ joints
@dataclass(frozen=True)
class JointRow:
    name: str
    lo: float
    hi: float
    leader: float | None  # the leader's pose mapped into follower joint space
    command: float | None  # what the follower is commanded (after clamping and the step limit)
    follower: float | None  # measured
    warn_near_limits: bool = True  # False for the gripper: fully open or closed is normal use


def limit_level(value: float | None, lo: float, hi: float) -> str:
    """'ok', 'near' or 'at' a limit, by distance as a share of the range."""
    if value is None or not math.isfinite(value):
        return "ok"
    span = hi - lo
    margin = min(value - lo, hi - value) / span if span > 0 else 0.0
    if margin <= AT_LIMIT_FRACTION:
        return "at"
    if margin <= NEAR_LIMIT_FRACTION:
        return "near"
    return "ok"


LIMIT_STYLES = {"ok": "", "near": "bold yellow", "at": "bold red"}
GAUGE_WIDTH = 11


def gauge(value: float | None, lo: float, hi: float, width: int = GAUGE_WIDTH, warn: bool = True) -> Text:
    """Where the value sits between the limits: ``[······●·······]``."""
    cells = ["·"] * width
    level = limit_level(value, lo, hi) if warn else "ok"
    if value is not None and math.isfinite(value) and hi > lo:
        position = round((min(max(value, lo), hi) - lo) / (hi - lo) * (width - 1))
        cells[position] = "●"
    text = Text("[", style="dim")
    text.append("".join(cells), style=LIMIT_STYLES[level] or "cyan")
    text.append("]", style="dim")
    return text


class JointPanel(Static):
    """Leader (mapped), command and follower side by side, with each joint's limits."""

    rows: reactive[tuple[JointRow, ...]] = reactive(tuple)

    columns = (GridColumn("joint"), GridColumn("min", "right", "dim"), GridColumn("leader", "right"),
               GridColumn("command", "right"), GridColumn("follower", "right"), GridColumn("max", "right", "dim"),
               GridColumn("within limits", "center"))

    def render(self) -> Text:
        rows = []
        for row in self.rows:
            digits = 4 if row.name == "gripper" else 3

            def cell(value: float | None) -> Text:
                if value is None or not math.isfinite(value):
                    return Text("—", style="dim")
                level = limit_level(value, row.lo, row.hi) if row.warn_near_limits else "ok"
                return Text(f"{value:+.{digits}f}", style=LIMIT_STYLES[level])

            rows.append((row.name, f"{row.lo:+.{digits}f}", cell(row.leader), cell(row.command), cell(row.follower),
                         f"{row.hi:+.{digits}f}", gauge(row.follower, row.lo, row.hi, warn=row.warn_near_limits)))
        return text_grid(self.columns, rows, self.size.width or None)


# ------------------------------------------------------------------ episodes
@dataclass(frozen=True)
class EpisodeRow:
    number: int
    episode_index: int | None
    duration_s: float
    raw_frames: int
    isr_frames: int | None
    kept_ratio: float | None
    state: str
    copy: str  # the standardized copy: — | queued | writing n/m | written | failed
    message: str = ""


EPISODE_STATE_STYLES = {"recording": "bold red", "saving": "yellow", "saved": "green", "discarded": "dim",
                        "aborted": "bold red", "failed": "bold red"}


class EpisodeTable(Static):
    """The episodes of this session, newest last."""

    rows: reactive[tuple[EpisodeRow, ...]] = reactive(tuple)
    max_rows = 12

    columns = (GridColumn("#", "right"), GridColumn("index", "right"), GridColumn("length", "right"),
               GridColumn("raw", "right"), GridColumn("ISR", "right"), GridColumn("kept", "right"), GridColumn("state"),
               GridColumn("ISR copy"), GridColumn("note", flexible=True))

    def render(self) -> Text:
        rows = [(
            str(row.number),
            "—" if row.episode_index is None else str(row.episode_index),
            format_duration(row.duration_s),
            str(row.raw_frames),
            "—" if row.isr_frames is None else str(row.isr_frames),
            format_ratio(row.kept_ratio),
            Text(row.state, style=EPISODE_STATE_STYLES.get(row.state, "")),
            Text(row.copy, style="green" if row.copy == "written" else ""),
            Text(row.message, style="dim"),
        ) for row in self.rows[-self.max_rows:]]
        if not rows:
            rows = [("", "", "", "", "", "", Text("no episode yet", style="dim"), "", "")]
        return text_grid(self.columns, rows, self.size.width or None)


class CopyProgress(Horizontal):
    """Progress of the standardized copy being written; hidden while none is."""

    _shown: tuple | None = None

    def compose(self) -> ComposeResult:
        yield Static(id="copy-label")
        yield ProgressBar(total=1, show_eta=False, id="copy-bar")

    def show(self, episode_index: int | None, done: int, total: int, pending: int) -> None:
        if self._shown == (episode_index, done, total, pending) and self.display:
            return
        self._shown = (episode_index, done, total, pending)
        name = "episode" if episode_index is None else f"episode {episode_index}"
        label = f"ISR copy of {name}: {done}/{total} frames"
        if pending > 1:
            label += f" ({pending} pending)"
        self.query_one("#copy-label", Static).update(label)
        self.query_one("#copy-bar", ProgressBar).update(total=max(total, 1), progress=done)
        self.display = True

    def hide(self) -> None:
        self.display = False


# ------------------------------------------------------------------ the ISR preview
def preview_figures(preview: IsrPreview) -> Table:
    before, after = preview.before, preview.after
    table = Table(box=None, padding=(0, 1), header_style="dim")
    table.add_column("")
    table.add_column("raw", justify="right")
    table.add_column("ISR", justify="right")

    def num(value: float | None, fmt: str) -> str:
        return "—" if value is None or not math.isfinite(value) else format(value, fmt)

    table.add_row("frames", str(before.n_total), str(after.n_kept))
    table.add_row("kept ratio", "", Text(format_ratio(after.kept_ratio), style="bold"))
    table.add_row("spacing CV", num(before.spacing_cv, ".2f"), num(after.spacing_cv, ".2f"))
    table.add_row("pause fraction", format_ratio(before.pause_fraction), format_ratio(after.pause_fraction))
    table.add_row("mean step", num(before.mean_step_m * 1e3, ".1f") + " mm",
                  num(after.mean_step_m * 1e3, ".1f") + " mm")
    retention = ("no events" if after.n_gripper_events == 0
                 else f"{format_ratio(after.gripper_event_retention)} of {after.n_gripper_events}")
    table.add_row("gripper events kept", "", retention)
    table.add_row("max deviation", "", num(after.max_deviation_m * 1e3, ".1f") + " mm")
    table.add_row("info / d_target", "", num(after.segment_info_over_target, ".2f"))
    return table


class IsrPreviewPanel(Vertical):
    """EE speed over time, raw vs kept, and the isr.metrics figures of the last saved episode."""

    def compose(self) -> ComposeResult:
        with Horizontal(id="preview-body"):
            yield PlotextPlot(id="speed-plot")
            yield Static(id="preview-figures")
        yield Static("The ISR preview appears here once an episode's standardized copy is written.",
                     id="preview-note")

    def on_mount(self) -> None:
        self.query_one("#preview-body").display = False

    def show_message(self, message: str) -> None:
        self.query_one("#preview-note", Static).update(message)

    preview: IsrPreview | None = None

    def show(self, preview: IsrPreview) -> None:
        self.preview = preview
        self.border_title = f"ISR preview · episode {preview.episode_index}"
        plot = self.query_one("#speed-plot", PlotextPlot)
        plt = plot.plt
        plt.clear_figure()
        plt.title("end-effector speed (m/s, 0.15 s mean) over capture time (s)")
        if len(preview.time_s):
            plt.plot(preview.time_s.tolist(), preview.speed_m_s.tolist(), label="raw frames",
                     marker="braille", color="blue")
        if len(preview.kept_indices):
            plt.scatter(preview.kept_time_s.tolist(), preview.kept_speed_m_s.tolist(),
                        label="kept by ISR", marker="●", color="orange")
        plot.refresh()
        self.query_one("#preview-figures", Static).update(preview_figures(preview))
        cost = preview.meta.get("cost")
        note = (f"kept {preview.kept_frames} of {preview.raw_frames} frames"
                + (f" · DP cost {cost:.3f}" if isinstance(cost, (int, float)) else "")
                + (f" · keyframes {preview.meta['keyframes']}" if preview.meta.get("keyframes") else ""))
        self.show_message(note)
        self.query_one("#preview-body").display = True


# ------------------------------------------------------------------ messages and alerts
FAULT_WORDS = ("aborted", "stale", "failed", "lost", "EMERGENCY", "error", "could not", "cannot", "ignored")


def is_fault(message: str) -> bool:
    return any(word in message for word in FAULT_WORDS)


class MessageLog(Static):
    """The session's latest messages, faults highlighted."""

    lines: reactive[tuple[str, ...]] = reactive(tuple)
    max_lines = 6

    def render(self) -> Text:
        text = Text(no_wrap=True, overflow="ellipsis")
        for i, line in enumerate(self.lines[-self.max_lines:]):
            if i:
                text.append("\n")
            text.append(line, style="bold red" if is_fault(line) else "")
        return text


class AlertBar(Static):
    """What is wrong right now and what to do about it; hidden while all is well."""

    alerts: reactive[tuple[str, ...]] = reactive(tuple, layout=True)  # its height follows the alerts

    def watch_alerts(self, alerts: tuple[str, ...]) -> None:
        self.display = bool(alerts)

    def render(self) -> Text:
        return Text("\n".join(f"⚠ {alert}" for alert in self.alerts))


# ------------------------------------------------------------------ views from the session
@dataclass(frozen=True)
class JointLimits:
    """The follower's joint and gripper limits, as the daemon's hello reports them."""

    joint_min_rad: tuple[float, ...]
    joint_max_rad: tuple[float, ...]
    gripper_min_m: float
    gripper_max_m: float

    @classmethod
    def from_hello(cls, limits: dict) -> "JointLimits":
        return cls(tuple(limits["joint_min_rad"]), tuple(limits["joint_max_rad"]), float(limits["gripper_min_m"]),
                   float(limits["gripper_max_m"]))


def joint_rows(snapshot, limits: JointLimits) -> tuple[JointRow, ...]:
    def values(array, i):
        return None if array is None else round(float(array[i]), 4)

    rows = []
    for i in range(6):
        rows.append(JointRow(f"J{i + 1}", limits.joint_min_rad[i], limits.joint_max_rad[i],
                             values(snapshot.leader_mapped_joints, i), values(snapshot.command_joints, i),
                             values(snapshot.follower_joints, i)))

    def metres(value):
        return None if value is None else round(float(value), 5)

    rows.append(JointRow("gripper", limits.gripper_min_m, limits.gripper_max_m,
                         metres(snapshot.leader_mapped_gripper), metres(snapshot.command_gripper),
                         metres(snapshot.follower_gripper), warn_near_limits=False))
    return tuple(rows)


def episode_rows(snapshot) -> tuple[EpisodeRow, ...]:
    progress = snapshot.isr_progress
    writing_index = None
    if progress is not None:
        writing_index = progress[0]
        if writing_index is None:  # the copy in progress is the oldest saved one still without a copy
            waiting = [r.episode_index for r in snapshot.episodes if r.state == "saved" and r.isr_frames is None]
            writing_index = min(waiting) if waiting else None
    rows = []
    for r in snapshot.episodes:
        if r.state != "saved":
            copy = "—"
        elif r.isr_frames is not None:
            copy = "written"
        elif progress is not None and r.episode_index == writing_index:
            copy = f"writing {progress[1]}/{progress[2]}"
        else:
            copy = "queued"
        rows.append(EpisodeRow(r.number, r.episode_index, round(r.duration_s, 1), r.frames, r.isr_frames,
                               None if r.kept_ratio is None else round(r.kept_ratio, 4), r.state, copy,
                               r.message))
    return tuple(rows)
