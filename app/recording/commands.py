"""The one table of commands the recording daemon takes: names, arguments, what each does.

The control socket validates requests against it, ``isr-teleop ctl`` builds its sub-commands
from it, and the session accepts exactly the entries marked ``session``. A new command is
added here and nowhere else.
"""

from __future__ import annotations

from dataclasses import dataclass

PROTOCOL_VERSION = 1


class CommandError(ValueError):
    """A request names an unknown command or gives arguments it does not take."""


@dataclass(frozen=True)
class Argument:
    name: str
    kind: type  # str, int or float (an int is accepted for a float)
    help: str
    default: object = None
    required: bool = False
    choices: tuple | None = None
    min_value: float | None = None
    max_value: float | None = None
    max_length: int | None = None

    def check(self, command: str, value: object) -> object:
        where = f"{command}: argument {self.name!r}"
        if self.kind is float:
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise CommandError(f"{where} must be a number, got {_shown(value)}")
            value = float(value)
            if value != value:  # NaN
                raise CommandError(f"{where} must be a number, got NaN")
        elif self.kind is int:
            if isinstance(value, bool) or not isinstance(value, int):
                raise CommandError(f"{where} must be an integer, got {_shown(value)}")
        elif self.kind is str:
            if not isinstance(value, str):
                raise CommandError(f"{where} must be a string, got {_shown(value)}")
            if self.max_length is not None and len(value) > self.max_length:
                raise CommandError(f"{where} is longer than {self.max_length} characters")
        if self.choices is not None and value not in self.choices:
            raise CommandError(f"{where} must be one of {', '.join(map(str, self.choices))}, got {_shown(value)}")
        if self.min_value is not None and value < self.min_value:
            raise CommandError(f"{where} must be >= {self.min_value}, got {value}")
        if self.max_value is not None and value > self.max_value:
            raise CommandError(f"{where} must be <= {self.max_value}, got {value}")
        return value


@dataclass(frozen=True)
class CommandSpec:
    name: str
    help: str
    args: tuple[Argument, ...] = ()
    session: bool = False  # applied by Session.command on the control tick

    def parse(self, request: dict) -> dict:
        """The request's arguments, checked and with defaults filled in."""
        known = {a.name for a in self.args}
        extra = sorted(k for k in request if k not in known and k not in ENVELOPE_KEYS)
        if extra:
            takes = ", ".join(sorted(known)) if known else "no arguments"
            raise CommandError(f"{self.name}: unknown argument(s) {', '.join(map(repr, extra))} (takes {takes})")
        out = {}
        for arg in self.args:
            if arg.name in request and request[arg.name] is not None:
                out[arg.name] = arg.check(self.name, request[arg.name])
            elif arg.required:
                raise CommandError(f"{self.name}: argument {arg.name!r} is required")
            else:
                out[arg.name] = arg.default
        return out


# Keys of a request that are not arguments: the command's name and the client's request id.
ENVELOPE_KEYS = ("cmd", "id")

TASK_MAX_CHARS = 500
SHUTDOWN_MODES = ("save", "discard")

_SPECS = (
    CommandSpec("hello", "protocol version, rig, config and dataset paths, the process's scheduling"),
    CommandSpec("status", "one snapshot of the session (state, episodes, loop figures, devices)"),
    CommandSpec("subscribe", "a stream of snapshots and events (messages, alerts, episodes) until the connection closes", (
        Argument("rate_hz", float, "snapshots per second", default=15.0, min_value=0.5, max_value=30.0),
        Argument("since", int, "replay the events after this sequence number (0: every event kept)", default=None,
                 min_value=0),
    )),
    CommandSpec("start", "start recording an episode (engages first if needed)", session=True),
    CommandSpec("save", "save the episode being recorded", session=True),
    CommandSpec("discard", "discard the episode being recorded", session=True),
    CommandSpec("toggle", "start, or save while recording (the leader's right button)", session=True),
    CommandSpec("engage", "ramp the follower to the leader's pose and follow it", session=True),
    CommandSpec("disengage", "stop following; the follower holds its pose", session=True),
    CommandSpec("estop", "emergency stop: the stop frame is sent at once", session=True),
    CommandSpec("reset", "recover after an emergency stop (on the real arm this removes motor power)", session=True),
    CommandSpec("set_task", "the task description of the next episodes", (
        Argument("task", str, "the task description", required=True, max_length=TASK_MAX_CHARS),
    )),
    CommandSpec("reconnect_cameras", "re-open every camera whose stream ended"),
    CommandSpec("shutdown", "end the episode in progress (save or discard), finish the standardized copies, exit", (
        Argument("mode", str, "what to do with the episode in progress", default=None, choices=SHUTDOWN_MODES),
    )),
)

COMMANDS: dict[str, CommandSpec] = {spec.name: spec for spec in _SPECS}
SESSION_COMMANDS: tuple[str, ...] = tuple(spec.name for spec in _SPECS if spec.session)


def parse_request(request: object) -> tuple[CommandSpec, dict]:
    """A request object -> its command and checked arguments; CommandError says what is wrong."""
    if not isinstance(request, dict):
        raise CommandError(f'expected a JSON object like {{"cmd": "status"}}, got {_shown(request)}')
    name = request.get("cmd")
    if not isinstance(name, str):
        raise CommandError(f'expected "cmd" to name a command, got {_shown(name)}')
    spec = COMMANDS.get(name)
    if spec is None:
        raise CommandError(f"unknown command {name!r}; allowed: {', '.join(COMMANDS)}")
    return spec, spec.parse(request)


def _shown(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
