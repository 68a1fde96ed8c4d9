"""What a simulated rig simulates: its cameras, the synthetic operator and the leader's joint map,
as plain data with a JSON form (the recording process hands it to the sim-rig process it starts).

The operator moves in the follower's joint space; the leader reports the pose that maps onto it,
``leader_i = (follower_i - offset_i) / gain_i`` with the rig's ``follower_i = gain_i * leader_i +
offset_i``.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path

from sim_drivers.camera import VIEWS
from sim_drivers.operator import STYLE_PROFILES

SPEC_VERSION = 1
LEADER_PROTOCOLS = ("g3", "g2", "g1")
_CAMERA_NAME = re.compile(r"^[A-Za-z0-9_-]{1,16}$")


class SimRigSpecError(ValueError):
    """A spec value is missing or out of range; the message names the key."""


@dataclass(frozen=True)
class CameraSpec:
    name: str
    view: str = "front"
    width: int = 640
    height: int = 480
    fps: float = 30.0


@dataclass(frozen=True)
class OperatorSpec:
    seed: int = 0
    styles: tuple[str, ...] = tuple(STYLE_PROFILES)
    idle_s: float = 4.0
    time_scale: float = 1.0
    press_buttons: bool = True


@dataclass(frozen=True)
class SimRigSpec:
    runtime_dir: Path
    cameras: tuple[CameraSpec, ...] = ()
    operator: OperatorSpec = field(default_factory=OperatorSpec)
    leader_gain: tuple[float, ...] = (1.0, -1.0, -1.0, -1.0, -1.0, -1.0)
    leader_offset_rad: tuple[float, ...] = (0.0,) * 6
    leader_protocol: str = "g3"
    can_bitrate: int = 1_000_000
    # Scheduling of the simulated devices' threads (hardware answers whatever else the host does):
    # SCHED_FIFO at this priority where permitted (0: never ask), else this niceness.
    device_nice: int = 0
    device_realtime_priority: int = 0
    follower_start_rad: tuple[float, ...] | None = None  # the simulated arm's pose at start (None: all zero)

    def __post_init__(self) -> None:
        object.__setattr__(self, "runtime_dir", Path(self.runtime_dir))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        object.__setattr__(self, "leader_gain", tuple(float(v) for v in self.leader_gain))
        object.__setattr__(self, "leader_offset_rad", tuple(float(v) for v in self.leader_offset_rad))
        if self.follower_start_rad is not None:
            object.__setattr__(self, "follower_start_rad", tuple(float(v) for v in self.follower_start_rad))
        self._validate()

    def _validate(self) -> None:
        def need(ok: bool, key: str, value: object, allowed: str) -> None:
            if not ok:
                raise SimRigSpecError(f"sim-rig spec: {key} = {value!r}: {allowed}")

        need(str(self.runtime_dir) != "", "runtime_dir", self.runtime_dir, "a directory path")
        names = [c.name for c in self.cameras]
        need(len(set(names)) == len(names), "cameras", names, "names must be unique")
        for i, cam in enumerate(self.cameras):
            need(isinstance(cam.name, str) and bool(_CAMERA_NAME.match(cam.name)), f"cameras[{i}].name", cam.name,
                 "1-16 letters, digits, _ or - (it names a shared-memory ring)")
            need(cam.view in VIEWS, f"cameras[{i}].view", cam.view, f"one of {', '.join(VIEWS)}")
            for key, lo, hi in (("width", 256, 8192), ("height", 64, 8192)):
                value = getattr(cam, key)
                need(isinstance(value, int) and lo <= value <= hi, f"cameras[{i}].{key}", value,
                     f"an integer in {lo}..{hi} px")
            need(0 < cam.fps <= 240, f"cameras[{i}].fps", cam.fps, "in (0, 240] frames/s")
        op = self.operator
        need(bool(op.styles) and all(s in STYLE_PROFILES for s in op.styles), "operator.styles", op.styles,
             f"a non-empty list of {', '.join(STYLE_PROFILES)}")
        need(op.idle_s >= 0, "operator.idle_s", op.idle_s, ">= 0 s")
        need(op.time_scale > 0, "operator.time_scale", op.time_scale, "> 0")
        need(len(self.leader_gain) == 6 and all(math.isfinite(g) and g != 0 for g in self.leader_gain),
             "leader_gain", self.leader_gain, "six finite, non-zero numbers")
        need(len(self.leader_offset_rad) == 6 and all(math.isfinite(v) for v in self.leader_offset_rad),
             "leader_offset_rad", self.leader_offset_rad, "six finite numbers (rad)")
        need(self.leader_protocol in LEADER_PROTOCOLS, "leader_protocol", self.leader_protocol,
             f"one of {', '.join(LEADER_PROTOCOLS)}")
        need(self.can_bitrate > 0, "can_bitrate", self.can_bitrate, "> 0 bit/s")
        need(-20 <= self.device_nice <= 19, "device_nice", self.device_nice, "-20..19")
        need(isinstance(self.device_realtime_priority, int) and 0 <= self.device_realtime_priority <= 99,
             "device_realtime_priority", self.device_realtime_priority, "an integer in 0..99")
        need(self.follower_start_rad is None or (len(self.follower_start_rad) == 6
                                                 and all(math.isfinite(v) for v in self.follower_start_rad)),
             "follower_start_rad", self.follower_start_rad, "six finite numbers (rad), or absent")

    # ------------------------------------------------------------------ JSON
    def to_dict(self) -> dict:
        out = asdict(self)
        out["runtime_dir"] = str(self.runtime_dir)
        out["version"] = SPEC_VERSION
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict) -> "SimRigSpec":
        if not isinstance(data, dict):
            raise SimRigSpecError(f"sim-rig spec must be a JSON object, got {type(data).__name__}")
        data = dict(data)
        version = data.pop("version", None)
        if version != SPEC_VERSION:
            raise SimRigSpecError(f"sim-rig spec version {version!r}; this program reads version {SPEC_VERSION}")
        try:
            cameras = tuple(CameraSpec(**c) for c in data.pop("cameras", ()))
            op = data.pop("operator", {})
            operator = OperatorSpec(**{**op, "styles": tuple(op.get("styles", OperatorSpec.styles))})
            return cls(cameras=cameras, operator=operator, **data)
        except TypeError as exc:  # an unknown or missing key
            raise SimRigSpecError(f"sim-rig spec: {exc}") from None

    @classmethod
    def from_json(cls, text: str) -> "SimRigSpec":
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise SimRigSpecError(f"sim-rig spec is not valid JSON: {exc}") from None
        return cls.from_dict(data)

    @classmethod
    def read(cls, path: str | Path) -> "SimRigSpec":
        try:
            text = Path(path).read_text()
        except OSError as exc:
            raise SimRigSpecError(f"cannot read sim-rig spec {path}: {exc.strerror or exc}") from None
        return cls.from_json(text)

    def leader_joints(self, follower_joints) -> list[float]:
        """The leader pose whose mapping is ``follower_joints``."""
        return [(q - o) / g for q, o, g in zip(follower_joints, self.leader_offset_rad, self.leader_gain)]

    def differences(self, other: "SimRigSpec") -> list[str]:
        """What of ``other`` a recording process would see differently (empty: interchangeable)."""
        out = []
        mine, theirs = self.to_dict(), other.to_dict()
        for key in sorted(set(mine) | set(theirs)):
            if key in ("runtime_dir", "version"):
                continue
            if mine.get(key) != theirs.get(key):
                out.append(f"{key}: {theirs.get(key)!r} (wanted {mine.get(key)!r})")
        return out
