"""Rig configuration: TOML -> typed, validated dataclasses.

Every tunable of the product lives in a TOML file under ``config/``. It is validated once at
start-up; an error names the key, the offending value and what is allowed, so an operator can
fix the file without reading code.
"""

from __future__ import annotations

import importlib.resources
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

# config/ of the source tree, installed as the package isr_teleop_config (pyproject.toml), so an
# installed product finds its default config and robot model from any working directory.
CONFIG_DIR = Path(str(importlib.resources.files("isr_teleop_config")))
DEFAULT_CONFIG = CONFIG_DIR / "sim.toml"

JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")

# Piper joint limits (rad), the SDK values from the protocol notes §3.
PIPER_JOINT_MIN_RAD = (-2.6179938, 0.0, -2.9670597, -1.7453292, -1.2217304, -2.0943951)
PIPER_JOINT_MAX_RAD = (2.6179938, 3.1415926, 0.0, 1.7453292, 1.2217304, 2.0943951)

# The one published Alicia-D -> Piper map (Synria / D-Robotics teleop scripts): piper_i = k_i * alicia_i.
ALICIA_D_TO_PIPER_FACTORS = (0.854, -1.083, -0.971, -0.589, -0.834, -0.557)
# 1:1 with the leader's motor directions (motor_dir of the same scripts).
IDENTITY_SIGNS = (1.0, -1.0, -1.0, -1.0, -1.0, -1.0)

MAPPING_PRESETS = ("one_to_one", "alicia_d_to_piper")
KEYFRAME_MODES = ("reference", "constrained", "none")
VIDEO_CODECS = ("h264", "libsvtav1", "hevc", "libaom-av1", "auto")
# Codecs whose encoder writes every frame as a self-contained keyframe at gop 1 (checked with the
# PyAV/FFmpeg lerobot installs). "auto" may pick a hardware encoder, where that is not known.
ALL_INTRA_CODECS = ("h264", "libsvtav1", "hevc", "libaom-av1")
# Longest keyframe interval accepted: 10 s at 30 Hz; reading one frame may decode up to that many.
MAX_GOP = 300
CAMERA_BACKENDS = ("sim", "opencv", "realsense")
SIGTERM_ACTIONS = ("save", "discard")
# The Piper's installation position (0x151 byte 5) and the Alicia-D error-frame layouts, as the
# drivers name them (drivers.piper.INSTALL_POSITIONS, drivers.alicia_d codec.ErrorCodeLayout).
INSTALLATION_POSITIONS = ("not_set", "horizontal", "left_side", "right_side")
ERROR_CODE_LAYOUTS = ("project", "vendor_sdk")
OPERATOR_STYLES = ("steady", "hesitant", "hurried")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type or out of range."""


# --------------------------------------------------------------------------- typed sections
@dataclass(frozen=True)
class LeaderSettings:
    port: str = "sim"
    baudrate: int = 1_000_000
    poll_hz: float = 200.0
    protocol: str = "auto"
    stale_after_s: float = 0.1
    require_deadman: bool = False
    error_code_layout: str = "project"  # which reading of an error frame leads (both are logged)


@dataclass(frozen=True)
class FollowerSettings:
    interface: str = "virtual"
    channel: str = "isr-sim-can"
    speed_percent: int = 100
    mit_mode: bool = False
    feedback_timeout_s: float = 0.1
    enable_timeout_s: float = 3.0
    gripper_effort_nm: float = 1.0
    installation_position: str = "not_set"  # not_set (the arm keeps its setting) | horizontal | left_side | right_side


@dataclass(frozen=True)
class CameraSettings:
    name: str
    backend: str = "sim"
    width: int = 640
    height: int = 480
    fps: int = 30
    device: str | int | None = None
    serial: str | None = None
    stale_after_s: float = 0.25
    file: Path | None = None  # realsense: a recording (.bag/.db3) played through the camera's pipeline
    depth: bool = False  # realsense: record the depth stream too, aligned to colour (millimetres)
    frame_timeout_s: float = 1.0  # no frame for this long ends the stream (the camera reconnects)
    pace_files: bool = True  # a recording or video file plays at its recorded rate, as a camera would


@dataclass(frozen=True)
class MappingSettings:
    """follower_i = sign_i * scale_i * leader_i + offset_i (rad)."""

    preset: str = "one_to_one"
    sign: tuple[float, ...] = IDENTITY_SIGNS
    scale: tuple[float, ...] = (1.0,) * 6
    offset_rad: tuple[float, ...] = (0.0,) * 6

    @property
    def gain(self) -> tuple[float, ...]:
        return tuple(s * k for s, k in zip(self.sign, self.scale))


@dataclass(frozen=True)
class SafetySettings:
    joint_min_rad: tuple[float, ...] = PIPER_JOINT_MIN_RAD
    joint_max_rad: tuple[float, ...] = PIPER_JOINT_MAX_RAD
    max_step_rad: tuple[float, ...] = (0.06,) * 6  # per control tick: 1.8 rad/s at 30 Hz
    gripper_max_step_m: float = 0.006
    engage_ramp_s: float = 2.0
    engage_tolerance_rad: float = 0.02


@dataclass(frozen=True)
class GripperSettings:
    """Leader trigger openness 0..1 -> follower stroke (m)."""

    stroke_min_m: float = 0.0
    stroke_max_m: float = 0.07


@dataclass(frozen=True)
class ISRSettings:
    d_target: float = 0.05
    lambda_vel: float = 1.0
    lambda_acc: float = 0.01
    keyframes: str = "constrained"
    gripper_threshold: float = 0.05
    gripper_merge_gap: int = 20
    use_capture_times: bool = True


@dataclass(frozen=True)
class DatasetSettings:
    root: Path = Path("data")
    name: str = "demo"
    video_codec: str = "h264"
    encoder_threads: int = 1
    crf: int = 23
    video_preset: str | None = None  # encoder speed preset (h264: ultrafast..veryslow); None: writer default
    # Keyframe interval of the raw videos in frames. 1 (all-intra): the standardized copy copies the
    # kept frames' compressed packets instead of decoding and re-encoding them.
    gop: int = 1


@dataclass(frozen=True)
class DaemonSettings:
    socket_path: Path = Path("/tmp/isr-teleop.sock")
    on_sigterm: str = "save"
    auto_engage: bool = True


@dataclass(frozen=True)
class TimingSettings:
    """Scheduling of the recording process's control tick and device I/O threads."""

    realtime_priority: int = 40  # SCHED_FIFO priority where permitted; 0 = never ask for it
    nice: int = -5  # niceness asked for instead when SCHED_FIFO is not permitted
    # Niceness of the recording process's whole session where the kernel shares the CPU between
    # sessions first (autogroup scheduling); 0 = leave it (see app.recording.scheduling).
    session_nice: int = -5
    switch_interval_s: float = 0.001  # the interpreter's thread switch interval (default 5 ms)


@dataclass(frozen=True)
class OperatorSettings:
    """The synthetic demonstrator of the simulated rig."""

    seed: int = 0
    styles: tuple[str, ...] = OPERATOR_STYLES
    idle_s: float = 4.0
    time_scale: float = 1.0
    press_buttons: bool = True  # false: it moves the leader but leaves start/stop to the keys or ctl


# Unix socket paths (the sim-rig's control and CAN sockets live in its runtime directory) hold at
# most 107 bytes on Linux.
MAX_SOCKET_PATH_BYTES = 107
SIM_RIG_SOCKET_NAMES = ("control.sock", "can.sock")


@dataclass(frozen=True)
class SimRigSettings:
    """Where the simulated devices run (simulated rig only)."""

    in_recording_process: bool = False  # true: inside the recording process (for comparisons only)
    runtime_dir: Path = Path("/tmp/isr-teleop-sim")  # publication, control socket, CAN socket, leader link
    start_timeout_s: float = 30.0


@dataclass(frozen=True)
class RigConfig:
    source: Path
    simulated: bool
    fps: int
    robot_type: str
    task: str
    task_key: str
    leader: LeaderSettings
    follower: FollowerSettings
    cameras: tuple[CameraSettings, ...]
    mapping: MappingSettings
    safety: SafetySettings
    gripper: GripperSettings
    isr: ISRSettings
    isr_by_task: dict[str, ISRSettings] = field(default_factory=dict)
    dataset: DatasetSettings = DatasetSettings()
    daemon: DaemonSettings = DaemonSettings()
    operator: OperatorSettings = OperatorSettings()
    timing: TimingSettings = TimingSettings()
    sim_rig: SimRigSettings = SimRigSettings()

    @property
    def period_s(self) -> float:
        return 1.0 / self.fps

    @property
    def raw_dir(self) -> Path:
        return self.dataset.root / self.dataset.name / "raw"

    @property
    def isr_dir(self) -> Path:
        return self.dataset.root / self.dataset.name / "isr"


# --------------------------------------------------------------------------- validation helpers
class _Section:
    """Reads one TOML table, remembering the dotted key path for error messages."""

    def __init__(self, data: Any, path: str):
        if not isinstance(data, dict):
            raise ConfigError(f"[{path}] must be a table, got {data!r}")
        self.data = data
        self.path = path
        self.used: set[str] = set()

    def key(self, name: str) -> str:
        return f"{self.path}.{name}" if self.path else name

    def _get(self, name: str, default: Any) -> Any:
        self.used.add(name)
        return self.data.get(name, default)

    def number(self, name: str, default: float, *, lo: float | None = None, hi: float | None = None,
               lo_open: bool = False) -> float:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ConfigError(f"{self.key(name)} = {value!r}: expected a finite number")
        if lo is not None and (value <= lo if lo_open else value < lo):
            raise ConfigError(f"{self.key(name)} = {value!r}: must be {'>' if lo_open else '>='} {lo}")
        if hi is not None and value > hi:
            raise ConfigError(f"{self.key(name)} = {value!r}: must be <= {hi}")
        return float(value)

    def integer(self, name: str, default: int, *, lo: int | None = None, hi: int | None = None) -> int:
        value = self._get(name, default)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{self.key(name)} = {value!r}: expected an integer")
        if lo is not None and value < lo:
            raise ConfigError(f"{self.key(name)} = {value!r}: must be >= {lo}")
        if hi is not None and value > hi:
            raise ConfigError(f"{self.key(name)} = {value!r}: must be <= {hi}")
        return value

    def boolean(self, name: str, default: bool) -> bool:
        value = self._get(name, default)
        if not isinstance(value, bool):
            raise ConfigError(f"{self.key(name)} = {value!r}: expected true or false")
        return value

    def string(self, name: str, default: str | None, *, choices: tuple[str, ...] | None = None) -> str:
        value = self._get(name, default)
        if value is None:
            raise ConfigError(f"{self.key(name)} is required")
        if not isinstance(value, str) or not value:
            raise ConfigError(f"{self.key(name)} = {value!r}: expected a non-empty string")
        if choices is not None and value not in choices:
            raise ConfigError(f"{self.key(name)} = {value!r}: allowed values are {', '.join(choices)}")
        return value

    def vector(self, name: str, default: tuple[float, ...], *, length: int = 6) -> tuple[float, ...]:
        value = self._get(name, default)
        if not isinstance(value, (list, tuple)) or len(value) != length:
            raise ConfigError(f"{self.key(name)} = {value!r}: expected a list of {length} numbers")
        out = []
        for item in value:
            if isinstance(item, bool) or not isinstance(item, (int, float)) or not math.isfinite(item):
                raise ConfigError(f"{self.key(name)} = {value!r}: every entry must be a finite number")
            out.append(float(item))
        return tuple(out)

    def table(self, name: str) -> "_Section":
        self.used.add(name)
        return _Section(self.data.get(name, {}), self.key(name))

    def check_unknown(self) -> None:
        unknown = sorted(set(self.data) - self.used)
        if unknown:
            raise ConfigError(f"unknown key(s) in [{self.path or 'top level'}]: {', '.join(unknown)}")


# --------------------------------------------------------------------------- section parsers
def _leader(s: _Section) -> LeaderSettings:
    out = LeaderSettings(
        port=s.string("port", "sim"),
        baudrate=s.integer("baudrate", 1_000_000, lo=9600),
        poll_hz=s.number("poll_hz", 200.0, lo=1.0, hi=1000.0),
        protocol=s.string("protocol", "auto", choices=("auto", "g3", "legacy")),
        stale_after_s=s.number("stale_after_s", 0.1, lo=0.0, lo_open=True, hi=5.0),
        require_deadman=s.boolean("require_deadman", False),
        error_code_layout=s.string("error_code_layout", "project", choices=ERROR_CODE_LAYOUTS),
    )
    s.check_unknown()
    return out


def _follower(s: _Section) -> FollowerSettings:
    out = FollowerSettings(
        interface=s.string("interface", "virtual", choices=("socketcan", "virtual", "pcan", "slcan", "kvaser")),
        channel=s.string("channel", "isr-sim-can"),
        speed_percent=s.integer("speed_percent", 100, lo=1, hi=100),
        mit_mode=s.boolean("mit_mode", False),
        feedback_timeout_s=s.number("feedback_timeout_s", 0.1, lo=0.0, lo_open=True, hi=5.0),
        enable_timeout_s=s.number("enable_timeout_s", 3.0, lo=0.0, lo_open=True, hi=60.0),
        gripper_effort_nm=s.number("gripper_effort_nm", 1.0, lo=0.0, hi=5.0),
        installation_position=s.string("installation_position", "not_set", choices=INSTALLATION_POSITIONS),
    )
    s.check_unknown()
    return out


def _camera(s: _Section, base_dir: Path) -> CameraSettings:
    backend = s.string("backend", "sim", choices=CAMERA_BACKENDS)
    device = s._get("device", None)
    if device is not None and (isinstance(device, bool) or not isinstance(device, (str, int))):
        raise ConfigError(f"{s.key('device')} = {device!r}: expected a device path or an index")
    serial = s._get("serial", None)
    if serial is not None and not isinstance(serial, str):
        raise ConfigError(f"{s.key('serial')} = {serial!r}: expected the serial number as a string")
    recording = _optional_string(s, "file")
    if recording is not None and backend != "realsense":
        raise ConfigError(f"{s.key('file')} = {recording!r}: only the realsense backend plays recordings; an opencv "
                          "camera reads a video file through `device`")
    if backend == "realsense" and not serial and recording is None:
        raise ConfigError(f"{s.key('serial')} is required when backend = \"realsense\" (or `file`, a recording)")
    file_path = None
    if recording is not None:
        # Relative to the config file, so a rig's recordings can sit beside its config.
        file_path = Path(recording).expanduser()
        file_path = file_path if file_path.is_absolute() else (base_dir / file_path).resolve()
        if not file_path.is_file():
            raise ConfigError(f"{s.key('file')} = {recording!r}: no such recording ({file_path})")
    if backend == "opencv" and device is None:
        raise ConfigError(f"{s.key('device')} is required when backend = \"opencv\"")
    out = CameraSettings(
        name=s.string("name", None),
        backend=backend,
        width=s.integer("width", 640, lo=16, hi=4096),
        height=s.integer("height", 480, lo=16, hi=4096),
        fps=s.integer("fps", 30, lo=1, hi=240),
        device=device,
        serial=serial,
        stale_after_s=s.number("stale_after_s", 0.25, lo=0.0, lo_open=True, hi=10.0),
        file=file_path,
        depth=s.boolean("depth", False),
        frame_timeout_s=s.number("frame_timeout_s", 1.0, lo=0.0, lo_open=True, hi=60.0),
        pace_files=s.boolean("pace_files", True),
    )
    if out.depth and backend != "realsense":
        raise ConfigError(f"{s.key('depth')} = true: only the realsense backend has a depth stream")
    if "/" in out.name or "." in out.name:
        raise ConfigError(f"{s.key('name')} = {out.name!r}: must not contain '/' or '.'")
    s.check_unknown()
    return out


def _mapping(s: _Section) -> MappingSettings:
    preset = s.string("preset", "one_to_one", choices=MAPPING_PRESETS)
    if preset == "alicia_d_to_piper":
        default_sign = tuple(1.0 if k > 0 else -1.0 for k in ALICIA_D_TO_PIPER_FACTORS)
        default_scale = tuple(abs(k) for k in ALICIA_D_TO_PIPER_FACTORS)
    else:
        default_sign, default_scale = IDENTITY_SIGNS, (1.0,) * 6
    sign = s.vector("sign", default_sign)
    if any(v not in (-1.0, 1.0) for v in sign):
        raise ConfigError(f"{s.key('sign')} = {list(sign)!r}: every entry must be 1 or -1")
    scale = s.vector("scale", default_scale)
    if any(v <= 0.0 for v in scale):
        raise ConfigError(f"{s.key('scale')} = {list(scale)!r}: every entry must be > 0")
    out = MappingSettings(preset=preset, sign=sign, scale=scale, offset_rad=s.vector("offset_rad", (0.0,) * 6))
    s.check_unknown()
    return out


def _safety(s: _Section) -> SafetySettings:
    lo = s.vector("joint_min_rad", PIPER_JOINT_MIN_RAD)
    hi = s.vector("joint_max_rad", PIPER_JOINT_MAX_RAD)
    for i, (a, b, pa, pb) in enumerate(zip(lo, hi, PIPER_JOINT_MIN_RAD, PIPER_JOINT_MAX_RAD)):
        if a >= b:
            raise ConfigError(f"{s.key('joint_min_rad')}[{i}] = {a} must be below joint_max_rad[{i}] = {b}")
        if a < pa - 1e-9 or b > pb + 1e-9:
            raise ConfigError(
                f"safety limits of joint {i + 1} = [{a}, {b}] rad: must lie within the Piper's "
                f"range [{pa}, {pb}] rad")
    step = s.vector("max_step_rad", (0.06,) * 6)
    if any(v <= 0.0 or v > 0.5 for v in step):
        raise ConfigError(f"{s.key('max_step_rad')} = {list(step)!r}: every entry must be in (0, 0.5] rad per tick")
    out = SafetySettings(
        joint_min_rad=lo,
        joint_max_rad=hi,
        max_step_rad=step,
        gripper_max_step_m=s.number("gripper_max_step_m", 0.006, lo=0.0, lo_open=True, hi=0.07),
        engage_ramp_s=s.number("engage_ramp_s", 2.0, lo=0.0, lo_open=True, hi=30.0),
        engage_tolerance_rad=s.number("engage_tolerance_rad", 0.02, lo=0.0, lo_open=True, hi=0.5),
    )
    s.check_unknown()
    return out


def _gripper(s: _Section) -> GripperSettings:
    out = GripperSettings(
        stroke_min_m=s.number("stroke_min_m", 0.0, lo=0.0, hi=0.1),
        stroke_max_m=s.number("stroke_max_m", 0.07, lo=0.0, lo_open=True, hi=0.1),
    )
    if out.stroke_min_m >= out.stroke_max_m:
        raise ConfigError(f"{s.key('stroke_min_m')} = {out.stroke_min_m} must be below stroke_max_m = {out.stroke_max_m}")
    s.check_unknown()
    return out


def _isr(s: _Section, base: ISRSettings) -> ISRSettings:
    out = ISRSettings(
        d_target=s.number("d_target", base.d_target, lo=0.0, lo_open=True),
        lambda_vel=s.number("lambda_vel", base.lambda_vel, lo=0.0),
        lambda_acc=s.number("lambda_acc", base.lambda_acc, lo=0.0),
        keyframes=s.string("keyframes", base.keyframes, choices=KEYFRAME_MODES),
        gripper_threshold=s.number("gripper_threshold", base.gripper_threshold, lo=0.0, lo_open=True, hi=1.0),
        gripper_merge_gap=s.integer("gripper_merge_gap", base.gripper_merge_gap, lo=0),
        use_capture_times=s.boolean("use_capture_times", base.use_capture_times),
    )
    return out


def _optional_string(s: _Section, name: str) -> str | None:
    value = s._get(name, None)
    if value is not None and (not isinstance(value, str) or not value):
        raise ConfigError(f"{s.key(name)} = {value!r}: expected a non-empty string")
    return value


def _gop(s: _Section, codec: str) -> int:
    """All-intra (1) where the codec is known to do it, else lerobot's 2."""
    gop = s.integer("gop", 1 if codec in ALL_INTRA_CODECS else 2, lo=1, hi=MAX_GOP)
    if gop == 1 and codec not in ALL_INTRA_CODECS:
        raise ConfigError(f"{s.key('gop')} = 1: all-intra video is verified for {', '.join(ALL_INTRA_CODECS)}, "
                          f"not for video_codec = {codec!r} (it may pick a hardware encoder); name one of those "
                          "codecs or set gop >= 2")
    return gop


def _dataset(s: _Section, base_dir: Path) -> DatasetSettings:
    root = Path(s.string("root", "data")).expanduser()
    if not root.is_absolute():
        root = (base_dir / root).resolve()
    name = s.string("name", "demo")
    if "/" in name or name in (".", ".."):
        raise ConfigError(f"{s.key('name')} = {name!r}: must be a plain directory name")
    codec = s.string("video_codec", "h264", choices=VIDEO_CODECS)
    out = DatasetSettings(
        root=root,
        name=name,
        video_codec=codec,
        encoder_threads=s.integer("encoder_threads", 1, lo=1, hi=16),
        crf=s.integer("crf", 23, lo=0, hi=63),
        video_preset=_optional_string(s, "video_preset"),
        gop=_gop(s, codec),
    )
    x264_presets = ("ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower",
                    "veryslow")
    if out.video_preset is not None and out.video_codec in ("h264", "hevc") and out.video_preset not in x264_presets:
        raise ConfigError(f"{s.key('video_preset')} = {out.video_preset!r}: for {out.video_codec} allowed "
                          f"values are {', '.join(x264_presets)}")
    if out.video_preset is not None and out.video_codec not in ("h264", "hevc") and not out.video_preset.isdigit():
        raise ConfigError(f"{s.key('video_preset')} = {out.video_preset!r}: for {out.video_codec} give the "
                          "encoder's numeric preset (e.g. \"12\") or remove the key")
    s.check_unknown()
    return out


def _daemon(s: _Section) -> DaemonSettings:
    out = DaemonSettings(
        socket_path=Path(s.string("socket_path", "/tmp/isr-teleop.sock")).expanduser(),
        on_sigterm=s.string("on_sigterm", "save", choices=SIGTERM_ACTIONS),
        auto_engage=s.boolean("auto_engage", True),
    )
    s.check_unknown()
    return out


def _timing(s: _Section) -> TimingSettings:
    out = TimingSettings(
        realtime_priority=s.integer("realtime_priority", 40, lo=0, hi=99),
        nice=s.integer("nice", -5, lo=-20, hi=19),
        session_nice=s.integer("session_nice", -5, lo=-20, hi=19),
        switch_interval_s=s.number("switch_interval_s", 0.001, lo=0.0001, hi=0.1),
    )
    s.check_unknown()
    return out


def _operator(s: _Section) -> OperatorSettings:
    styles = s._get("styles", list(OPERATOR_STYLES))
    if not isinstance(styles, list) or not styles or any(x not in OPERATOR_STYLES for x in styles):
        raise ConfigError(f"{s.key('styles')} = {styles!r}: a non-empty list of {', '.join(OPERATOR_STYLES)}")
    out = OperatorSettings(
        seed=s.integer("seed", 0),
        styles=tuple(styles),
        idle_s=s.number("idle_s", 4.0, lo=0.5, hi=1e6),
        time_scale=s.number("time_scale", 1.0, lo=0.05, hi=20.0),
        press_buttons=s.boolean("press_buttons", True),
    )
    s.check_unknown()
    return out


def _sim_rig(s: _Section, base_dir: Path) -> SimRigSettings:
    runtime_dir = Path(s.string("runtime_dir", "/tmp/isr-teleop-sim")).expanduser()
    if not runtime_dir.is_absolute():
        runtime_dir = (base_dir / runtime_dir).resolve()
    longest = max(len(str(runtime_dir / name).encode()) for name in SIM_RIG_SOCKET_NAMES)
    if longest > MAX_SOCKET_PATH_BYTES:
        raise ConfigError(f"{s.key('runtime_dir')} = {str(runtime_dir)!r}: its sockets' paths would be {longest} "
                          f"bytes, at most {MAX_SOCKET_PATH_BYTES} fit a Unix socket; choose a shorter directory")
    out = SimRigSettings(
        in_recording_process=s.boolean("in_recording_process", False),
        runtime_dir=runtime_dir,
        start_timeout_s=s.number("start_timeout_s", 30.0, lo=0.0, lo_open=True, hi=600.0),
    )
    s.check_unknown()
    return out


# --------------------------------------------------------------------------- entry points
def parse_config(data: dict, source: Path = DEFAULT_CONFIG, *, base_dir: Path | None = None) -> RigConfig:
    """Validates a parsed TOML document. Relative dataset roots resolve against ``base_dir``
    (default: the current working directory), as a user typing a path would expect."""
    top = _Section(data, "")
    rig = top.table("rig")
    simulated = rig.boolean("simulated", True)
    fps = rig.integer("fps", 30, lo=1, hi=240)
    robot_type = rig.string("robot_type", "piper")
    rig.check_unknown()

    task_table = top.table("task")
    task_key = task_table.string("key", "place_cover")
    task = task_table.string("description", "Pick up the block and place it on the target.")
    task_table.check_unknown()

    isr_table = top.table("isr")
    base_isr = _isr(isr_table, ISRSettings())
    tasks_table = isr_table.table("tasks")
    isr_by_task: dict[str, ISRSettings] = {}
    for key in tasks_table.data:
        tasks_table.used.add(key)
        sub = tasks_table.table(key)
        isr_by_task[key] = _isr(sub, base_isr)
        sub.check_unknown()
    isr_table.check_unknown()
    isr = isr_by_task.get(task_key, base_isr)

    cams_raw = top._get("cameras", [])
    if not isinstance(cams_raw, list):
        raise ConfigError("[[cameras]] must be an array of tables")
    cameras = tuple(_camera(_Section(c, f"cameras[{i}]"), source.parent) for i, c in enumerate(cams_raw))
    names = [c.name for c in cameras]
    if len(set(names)) != len(names):
        raise ConfigError(f"cameras: names must be unique, got {names}")
    for c in cameras:
        if c.fps < fps:
            raise ConfigError(f"camera {c.name!r}: fps = {c.fps} is below rig.fps = {fps}")
        if c.backend == "sim" and not simulated:
            raise ConfigError(f"camera {c.name!r}: backend \"sim\" needs rig.simulated = true")

    leader = _leader(top.table("leader"))
    follower = _follower(top.table("follower"))
    if simulated and follower.interface != "virtual":
        raise ConfigError(f"follower.interface = {follower.interface!r}: the simulated rig needs \"virtual\"")
    if simulated and leader.port != "sim":
        raise ConfigError(f"leader.port = {leader.port!r}: the simulated rig needs \"sim\"")
    if not simulated and leader.port == "sim":
        raise ConfigError("leader.port = \"sim\": a real rig needs the serial device path (e.g. /dev/ttyACM0)")

    config = RigConfig(
        source=source,
        simulated=simulated,
        fps=fps,
        robot_type=robot_type,
        task=task,
        task_key=task_key,
        leader=leader,
        follower=follower,
        cameras=cameras,
        mapping=_mapping(top.table("mapping")),
        safety=_safety(top.table("safety")),
        gripper=_gripper(top.table("gripper")),
        isr=isr,
        isr_by_task=isr_by_task,
        dataset=_dataset(top.table("dataset"), base_dir or Path.cwd()),
        daemon=_daemon(top.table("daemon")),
        operator=_operator(top.table("operator")),
        timing=_timing(top.table("timing")),
        sim_rig=_sim_rig(top.table("sim_rig"), base_dir or Path.cwd()),
    )
    top.check_unknown()
    return config


def load_config(path: str | Path | None = None, *, base_dir: Path | None = None) -> RigConfig:
    path = Path(path) if path is not None else DEFAULT_CONFIG
    try:
        text = path.read_text()
    except OSError as exc:
        raise ConfigError(f"cannot read config {path}: {exc.strerror or exc}") from exc
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return parse_config(data, path, base_dir=base_dir)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from None


def with_overrides(config: RigConfig, *, root: Path | None = None, name: str | None = None) -> RigConfig:
    """Command-line overrides of the dataset location (the only documented overrides)."""
    from dataclasses import replace

    ds = config.dataset
    if root is not None:
        ds = replace(ds, root=Path(root).expanduser().resolve())
    if name is not None:
        if "/" in name or not name:
            raise ConfigError(f"--name {name!r}: must be a plain directory name")
        ds = replace(ds, name=name)
    return replace(config, dataset=ds)
