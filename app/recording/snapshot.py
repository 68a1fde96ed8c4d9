"""What the recording daemon publishes: frozen snapshots of the session and numbered events.

The control tick builds a :class:`Snapshot` and swaps it in whole; nothing in it changes
afterwards, so the control socket (and any other reader) serializes a consistent view without
touching session state. Events (messages, alerts, episode outcomes) carry sequence numbers, so a
client that reconnects asks for what it missed and shows nothing twice.

Pure data: no numpy, no drivers, so user interfaces import it without the recording stack.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field, fields


class SessionState(enum.StrEnum):
    """What the recording session is doing (the state machine of the control tick)."""

    STARTING = "starting"  # repairing the datasets, connecting the rig
    DISCONNECTED = "disconnected"
    IDLE = "idle"
    ENGAGING = "engaging"
    TELEOP = "teleop"
    RECORDING = "recording"
    SAVING = "saving"
    ESTOP = "estop"
    FAULT = "fault"  # the follower reports a fault (collision, stall, over-temperature...): it holds
    FAILED = "failed"  # the daemon could not start the session (reported, never entered by the tick)


class EpisodeState(enum.StrEnum):
    """Where an episode of this run stands."""

    RECORDING = "recording"
    SAVING = "saving"
    SAVED = "saved"
    DISCARDED = "discarded"
    FAILED = "failed"  # the save did not succeed
    ABORTED = "aborted"  # a fault or an e-stop ended it


class EventKind(enum.StrEnum):
    MESSAGE = "message"  # something the session says
    ALERT = "alert"  # a device faulted or recovered
    EPISODE = "episode"  # an episode was saved, aborted or failed to save
    ESTOP = "estop"  # an emergency stop was sent
    FAILED = "failed"  # the daemon could not start the session
    GAP = "gap"  # events a client missed because the log no longer holds them


class Health(enum.StrEnum):
    """A device as the operator reads it."""

    OK = "ok"
    WARN = "warn"
    FAULT = "fault"


def _rounded(values, digits: int = 5):
    if values is None:
        return None
    return [round(float(v), digits) for v in values]


def _number(value, digits: int = 5):
    if value is None:
        return None
    value = float(value)
    if not math.isfinite(value):
        return None  # JSON has no inf/NaN; "no value" is what a display shows for them
    return round(value, digits)


def _tuple(values):
    return None if values is None else tuple(float(v) for v in values)


@dataclass(frozen=True)
class DeviceRow:
    """One device's health as the operator sees it."""

    name: str
    health: Health
    status: str
    rate: str
    age: str
    errors: str
    identity: str
    problem: str = ""  # the driver's own words for what is wrong (last error, stale reason)


@dataclass(frozen=True)
class EpisodeView:
    """One episode of this run (the TUI's episode list)."""

    number: int  # 1-based within this run
    state: EpisodeState
    episode_index: int | None = None
    frames: int = 0
    duration_s: float = 0.0
    isr_frames: int | None = None
    message: str = ""
    save_latency_s: float | None = None
    copy_latency_s: float | None = None  # save pressed -> standardized copy committed
    copy_selected_early: bool | None = None  # its frames were selected while the raw save ran

    @property
    def kept_ratio(self) -> float | None:
        if self.isr_frames is None or not self.frames:
            return None
        return self.isr_frames / self.frames

    def to_wire(self) -> dict:
        out = asdict(self)
        out["duration_s"] = round(self.duration_s, 2)
        for key in ("save_latency_s", "copy_latency_s"):
            if out[key] is not None:
                out[key] = round(out[key], 3)
        return out

    @classmethod
    def from_wire(cls, data: dict) -> "EpisodeView":
        values = {f.name: data.get(f.name, f.default) for f in fields(cls)}
        values["state"] = EpisodeState(values["state"])
        return cls(**values)


@dataclass(frozen=True)
class Snapshot:
    """A consistent view of the session at one control tick."""

    state: SessionState
    task: str = ""
    episode_number: int | None = None  # the episode being recorded
    episode_elapsed_s: float = 0.0
    leader_joints: tuple[float, ...] | None = None  # as the leader reports them (rad)
    leader_gripper: float | None = None  # trigger openness 0..1
    leader_mapped_joints: tuple[float, ...] | None = None  # the leader pose in follower joint space
    leader_mapped_gripper: float | None = None  # m
    leader_age_s: float | None = None
    follower_joints: tuple[float, ...] | None = None
    follower_gripper: float | None = None
    follower_age_s: float | None = None
    follower_faults: tuple[str, ...] = ()  # what the follower reports, one line per fault
    command_joints: tuple[float, ...] | None = None
    command_gripper: float | None = None
    loop_hz: float = 0.0
    period_error_p99_ms: float = 0.0
    overruns: int = 0
    saved_episodes: int = 0
    isr_pending: int = 0
    isr_progress: tuple[int | None, int, int] | None = None  # (episode, frames done, frames total)
    episodes: tuple[EpisodeView, ...] = ()
    messages: tuple[str, ...] = ()
    devices: tuple[DeviceRow, ...] = ()
    alerts: tuple[str, ...] = ()
    ready: bool = False  # nothing pending: no open episode, no save in flight, no standardized copy due
    last_event_seq: int = 0

    @property
    def activity(self) -> str:
        return "idle" if self.ready else "busy"

    def to_wire(self) -> dict:
        return {
            "state": self.state,
            "activity": self.activity,
            "ready": self.ready,
            "task": self.task,
            "episode_number": self.episode_number,
            "episode_elapsed_s": round(self.episode_elapsed_s, 2),
            "leader_joints": _rounded(self.leader_joints),
            "leader_gripper": _number(self.leader_gripper),
            "leader_mapped_joints": _rounded(self.leader_mapped_joints),
            "leader_mapped_gripper": _number(self.leader_mapped_gripper),
            "leader_age_s": _number(self.leader_age_s, 4),
            "follower_joints": _rounded(self.follower_joints),
            "follower_gripper": _number(self.follower_gripper),
            "follower_age_s": _number(self.follower_age_s, 4),
            "follower_faults": list(self.follower_faults),
            "command_joints": _rounded(self.command_joints),
            "command_gripper": _number(self.command_gripper),
            "loop_hz": round(self.loop_hz, 2),
            "period_error_p99_ms": round(self.period_error_p99_ms, 3),
            "overruns": self.overruns,
            "saved_episodes": self.saved_episodes,
            "isr_pending": self.isr_pending,
            "isr_progress": None if self.isr_progress is None else list(self.isr_progress),
            "episodes": [e.to_wire() for e in self.episodes],
            "messages": list(self.messages),
            "devices": [asdict(d) for d in self.devices],
            "alerts": list(self.alerts),
            "last_event_seq": self.last_event_seq,
        }

    @classmethod
    def from_wire(cls, data: dict) -> "Snapshot":
        progress = data.get("isr_progress")
        return cls(
            state=SessionState(data["state"]),
            task=data.get("task", ""),
            episode_number=data.get("episode_number"),
            episode_elapsed_s=float(data.get("episode_elapsed_s") or 0.0),
            leader_joints=_tuple(data.get("leader_joints")),
            leader_gripper=data.get("leader_gripper"),
            leader_mapped_joints=_tuple(data.get("leader_mapped_joints")),
            leader_mapped_gripper=data.get("leader_mapped_gripper"),
            leader_age_s=data.get("leader_age_s"),
            follower_joints=_tuple(data.get("follower_joints")),
            follower_gripper=data.get("follower_gripper"),
            follower_age_s=data.get("follower_age_s"),
            follower_faults=tuple(data.get("follower_faults") or ()),
            command_joints=_tuple(data.get("command_joints")),
            command_gripper=data.get("command_gripper"),
            loop_hz=float(data.get("loop_hz") or 0.0),
            period_error_p99_ms=float(data.get("period_error_p99_ms") or 0.0),
            overruns=int(data.get("overruns") or 0),
            saved_episodes=int(data.get("saved_episodes") or 0),
            isr_pending=int(data.get("isr_pending") or 0),
            isr_progress=None if progress is None else tuple(progress),
            episodes=tuple(EpisodeView.from_wire(e) for e in data.get("episodes") or ()),
            messages=tuple(data.get("messages") or ()),
            devices=tuple(DeviceRow(**{**d, "health": Health(d["health"])}) for d in data.get("devices") or ()),
            alerts=tuple(data.get("alerts") or ()),
            ready=bool(data.get("ready")),
            last_event_seq=int(data.get("last_event_seq") or 0),
        )


@dataclass(frozen=True)
class Event:
    """Something that happened, numbered in the order it happened within one daemon run."""

    seq: int
    t: float  # time.time() of the event
    kind: EventKind
    text: str
    data: dict = field(default_factory=dict)

    def to_wire(self) -> dict:
        return {"seq": self.seq, "t": round(self.t, 3), "kind": self.kind, "text": self.text, "data": self.data}

    @classmethod
    def from_wire(cls, data: dict) -> "Event":
        return cls(seq=int(data["seq"]), t=float(data.get("t") or 0.0), kind=EventKind(data.get("kind", "message")),
                   text=str(data.get("text", "")), data=dict(data.get("data") or {}))


class EventLog:
    """The last ``capacity`` events, appended from any thread, read by sequence number."""

    def __init__(self, capacity: int = 2000):
        self._events: deque[Event] = deque(maxlen=capacity)
        self._lock = threading.Lock()
        self._seq = 0

    def append(self, kind: EventKind, text: str, data: dict | None = None, *, t: float | None = None) -> Event:
        with self._lock:
            self._seq += 1
            event = Event(self._seq, time.time() if t is None else t, kind, text, dict(data or {}))
            self._events.append(event)
        return event

    @property
    def last_seq(self) -> int:
        return self._seq

    def since(self, seq: int) -> tuple[list[Event], int]:
        """Events after ``seq`` still kept, and how many after it were already dropped."""
        with self._lock:
            wanted = max(0, self._seq - seq)
            kept = min(wanted, len(self._events))
            size = len(self._events)
            events = [self._events[i] for i in range(size - kept, size)]
        return events, wanted - kept
