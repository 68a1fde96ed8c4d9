"""The Piper follower arm over python-can: connect, firmware, enable, stream commands, watch feedback.

Receiving runs on a `can.Notifier` thread that hands every frame to `PiperListener`, which
decodes it with the pure codec into a lock-protected store (latest values, per-ID receive
times and rates, counters). Nothing the bus delivers is dropped silently: every frame ends up
in exactly one of decoded / unknown / malformed / implausible / error counters.

Send failures: `command()` returns False and the failure is counted, remembered
(`stats().last_send_error`) and makes `state()` stale for `bus_error_hold_s`, so a control loop
that checks `state().stale` each tick sees it. With `raise_on_send_error=True` it raises
`PiperBusError` instead. `emergency_stop()` always raises if the stop frame could not be sent.

Faults the arm reports (motor status bits, gripper status, 0x2A1 status and error code) are
decoded into `FollowerState` (`active_faults`, `fault_summary`) but acted on by nobody here:
whether a fault aborts a session is the application's decision. `stale` stays about freshness.

`disconnect()` neither disables nor stops the arm: removing motor power drops it, so that is
left to an explicit `disable()` / `emergency_stop()` by the application.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Callable, Sequence

import can
import numpy as np

from . import codec
from .faults import Fault, MotorFault, describe_faults
from .codec import (
    ArmStatus,
    EndPoseFrame,
    FirmwareAssembler,
    FirmwareChunk,
    FirmwareInfo,
    GripperCommand,
    GripperFeedback,
    JointFeedbackFrame,
    LimitReply,
    MotionCtrl1,
    ModeCommand,
    MotorEnable,
    MotorHighSpeed,
    MotorLowSpeed,
    PiperCodecError,
)
from .limits import GRIPPER_EFFORT_MAX_NM, GRIPPER_MAX_M, JOINT_LIMITS_RAD, clamp_joints, limit_arrays, validate_joint_limits

log = logging.getLogger(__name__)

JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")
ALL_MOTORS_MASK = 0x3F

# SDK sanity filters: values beyond these are treated as corrupt frames, not as the arm's pose.
_MAX_PLAUSIBLE_JOINT_MDEG = 300_000
_MAX_PLAUSIBLE_POSITION_UM = 1_000_000
_MAX_PLAUSIBLE_ANGLE_MDEG = 361_000
_MAX_PLAUSIBLE_GRIPPER_UM = 150_000

_FIRMWARE_CHUNK_GAP_S = 0.2  # a longer pause between 0x4AF chunks starts a new reply


class PiperError(Exception):
    """Base class of the Piper driver's errors."""


class PiperBusError(PiperError):
    """A frame could not be sent (or the bus is not open)."""


class PiperNotConnectedError(PiperBusError):
    pass


class PiperFirmwareError(PiperError):
    """The firmware version could not be read and the configuration requires it."""


class PiperEnableError(PiperError):
    """Motors did not confirm enable in time; `missing_motors` are 1-based joint numbers."""

    def __init__(self, message: str, missing_motors: tuple[int, ...], gripper_missing: bool = False) -> None:
        super().__init__(message)
        self.missing_motors = missing_motors
        self.gripper_missing = gripper_missing


@dataclass(frozen=True)
class PiperConfig:
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int = 1_000_000  # fixed by the arm; only passed to real interfaces
    # 0x151 byte 2 in every command cycle: % of the joints' maximum speed (1..100; ignored in MIT/JS
    # mode). The piper_sdk joint-streaming demos send 100.
    speed_percent: int = 100
    mit_mode: bool = False  # False: `01 01 SS 00` position-velocity; True: `01 01 SS AD` JS follower mode
    # 0x151 byte 5 (fw >= V1.5-2), sent once per enable(): "not_set" (0x00, the arm keeps its stored
    # setting, as piper_sdk's default), "horizontal" (0x01), "left_side" (0x02), "right_side" (0x03).
    installation_position: str = "not_set"
    feedback_timeout_s: float = 0.1  # no joint feedback within this age -> state is stale
    enable_timeout_s: float = 2.0
    gripper_effort_nm: float = 1.0
    joint_limits_rad: tuple[tuple[float, float], ...] = JOINT_LIMITS_RAD
    gripper_max_m: float = GRIPPER_MAX_M
    # --- beyond the shared contract -------------------------------------------------------
    gripper_present: bool = True  # False: enable() does not wait for the gripper's enable bit
    feedback_id_offset: int = 0  # 0x470 byte 1: 0x00, 0x10 (2Ax -> 2Bx) or 0x20 (2Ax -> 2Cx)
    control_id_offset: int = 0  # 0x470 byte 2: 0x00, 0x10 (15x -> 16x) or 0x20 (15x -> 17x)
    firmware_timeout_s: float = 0.5  # the reply takes 25-100 ms on a real arm
    require_firmware: bool = False  # True: connect() fails if the version cannot be read
    enable_retry_period_s: float = 0.01  # 0x471 `07 02` resend period while enabling
    raise_on_send_error: bool = False  # see the module docstring
    send_timeout_s: float = 0.02  # per frame; a full TX queue means the bus is in trouble
    bus_error_hold_s: float = 0.5  # an error frame or failed send keeps state stale this long
    rate_window_s: float = 1.0  # window of the per-ID receive-rate estimate
    bus_kwargs: dict = field(default_factory=dict)  # passed through to can.Bus

    def __post_init__(self) -> None:
        def need(ok: bool, key: str, value: object, allowed: str) -> None:
            if not ok:
                raise ValueError(f"PiperConfig.{key} = {value!r}: {allowed}")

        need(isinstance(self.interface, str) and bool(self.interface), "interface", self.interface, "a python-can interface name")
        need(self.bitrate == 1_000_000, "bitrate", self.bitrate, "the Piper only runs at 1000000 bit/s")
        need(
            isinstance(self.speed_percent, int) and not isinstance(self.speed_percent, bool) and 1 <= self.speed_percent <= 100,
            "speed_percent",
            self.speed_percent,
            "an integer 1..100 (% of maximum joint speed; 0 would stop the arm)",
        )
        need(
            self.installation_position in codec.INSTALL_POSITIONS,
            "installation_position",
            self.installation_position,
            "one of " + ", ".join(f"{name!r}" for name in codec.INSTALL_POSITIONS),
        )
        for key in ("feedback_timeout_s", "enable_timeout_s", "firmware_timeout_s", "enable_retry_period_s", "send_timeout_s", "rate_window_s"):
            value = getattr(self, key)
            need(isinstance(value, (int, float)) and math.isfinite(value) and value > 0, key, value, "a finite number > 0")
        need(math.isfinite(self.bus_error_hold_s) and self.bus_error_hold_s >= 0, "bus_error_hold_s", self.bus_error_hold_s, "a finite number >= 0")
        need(0.0 <= self.gripper_effort_nm <= GRIPPER_EFFORT_MAX_NM, "gripper_effort_nm", self.gripper_effort_nm, f"0..{GRIPPER_EFFORT_MAX_NM} N*m")
        need(0.0 < self.gripper_max_m <= 0.1, "gripper_max_m", self.gripper_max_m, "in (0, 0.1] m (70 or 100 mm grippers)")
        need(self.feedback_id_offset in codec.ALLOWED_ID_OFFSETS, "feedback_id_offset", self.feedback_id_offset, "0x00, 0x10 or 0x20")
        need(self.control_id_offset in codec.ALLOWED_ID_OFFSETS, "control_id_offset", self.control_id_offset, "0x00, 0x10 or 0x20")
        object.__setattr__(self, "joint_limits_rad", validate_joint_limits(self.joint_limits_rad))


@dataclass(frozen=True)
class MotorStatus:
    """Joint motor 1..6 as its driver reports it (0x261-0x266, current from 0x251-0x256).

    Readings are NaN and `age_s` is inf until the motor's first 0x26x frame; `faults` are those of
    the newest frame (see `drivers.piper.faults`), `status_bits` its raw byte 5.
    """

    motor: int
    voltage_v: float = math.nan
    driver_temp_c: float = math.nan
    motor_temp_c: float = math.nan
    bus_current_a: float = math.nan  # 0x26x bytes 6-7
    current_a: float = math.nan  # 0x25x bytes 2-3 (motor phase current, signed)
    enabled: bool = False
    status_bits: int = 0
    faults: tuple[MotorFault, ...] = ()
    age_s: float = math.inf


@dataclass(frozen=True)
class FollowerState:
    """One snapshot of the follower.

    Faults: `motors[i].faults` (0x26x), `gripper_faults` (0x2A8) and `arm_faults` (0x2A1) hold what
    the newest frame of each source reports; `active_faults` lists them all, `fault_summary` is the
    one-line text for a message. A fault stays listed only while the arm keeps reporting it; how
    old a motor's report is, is `motors[i].age_s`.
    """

    joints_rad: np.ndarray  # (6,) measured, from 0x2A5-0x2A7
    gripper_m: float  # measured opening, from 0x2A8
    ctrl_mode: int  # 0x2A1 byte 0 (1 = CAN command mode)
    arm_status: int  # 0x2A1 byte 1 (0 normal, 1 e-stop, 4 target exceeds limit, ...)
    error_bits: int  # 0x2A1 bytes 6-7 (high byte: joint limit bits, low byte: joint comms bits)
    enabled_mask: int  # bit i = motor i+1 enabled (0x261-0x266 byte 5 bit 6)
    feedback_age_s: float  # age of the oldest of the three joint frames; inf if none yet
    rates_hz: dict[int, float]  # protocol ID (offset removed) -> receive rate
    stale: bool
    stale_reason: str | None
    # time.monotonic() at receipt of the newest complete joint set (like LeaderSample.t_monotonic);
    # the snapshot time while no joint feedback has arrived yet (stale is then True).
    t_monotonic: float
    mode_feed: int = 0  # 0x2A1 byte 2: move mode echo
    motion_status: int = 0  # 0 reached target, 1 moving
    gripper_enabled: bool = False
    gripper_effort_nm: float = 0.0
    joint_velocity_rad_s: np.ndarray | None = None  # from 0x251-0x256
    flange_pose: tuple[float, ...] | None = None  # x, y, z (m), rx, ry, rz (rad); R = Rz*Ry*Rx
    joints_t_monotonic: float = math.nan  # receipt time of the newest J5/J6 frame (completes a set)
    rx_age_s: dict[int, float] = field(default_factory=dict)  # protocol ID -> time since last receipt
    snapshot_t_monotonic: float = math.nan  # when state() built this snapshot
    motors: tuple[MotorStatus, ...] = ()  # motor 1..6 in order, once connected
    gripper_status_bits: int = 0  # 0x2A8 byte 6, raw
    gripper_faults: tuple[MotorFault, ...] = ()  # from 0x2A8 byte 6, reported as motor 7
    arm_faults: tuple[Fault, ...] = ()  # from 0x2A1: the status code and the per-joint error bits

    @property
    def active_faults(self) -> tuple[Fault, ...]:
        """Every active fault: arm-level first, then by motor (1..6, gripper last)."""
        arm_level = [f for f in self.arm_faults if not isinstance(f, MotorFault)]
        per_motor = [f for f in self.arm_faults if isinstance(f, MotorFault)]
        per_motor += [f for m in self.motors for f in m.faults]
        per_motor += self.gripper_faults
        per_motor.sort(key=lambda f: f.motor)  # stable: 0x2A1 bits stay before 0x26x bits of a motor
        return (*arm_level, *per_motor)

    @property
    def has_fault(self) -> bool:
        return bool(self.arm_faults or self.gripper_faults or any(m.faults for m in self.motors))

    @property
    def fault_summary(self) -> str | None:
        """One line naming every active fault and its motor, e.g. for an abort message; None without faults."""
        return describe_faults(self.active_faults)

    @property
    def all_enabled(self) -> bool:
        return self.enabled_mask == ALL_MOTORS_MASK

    @property
    def estopped(self) -> bool:
        return self.arm_status == codec.ARM_STATUS_ESTOP

    @property
    def limit_error_mask(self) -> int:
        return (self.error_bits >> 8) & 0x3F

    @property
    def comm_error_mask(self) -> int:
        return self.error_bits & 0x3F


@dataclass(frozen=True)
class PiperStats:
    frames_received: int  # = decoded + unknown + malformed + implausible + error frames
    decoded_frames: int
    unknown_frames: int  # IDs the arm does not send, remote/extended/FD frames
    malformed_frames: int  # known ID, wrong length
    implausible_frames: int  # decoded, but outside the SDK sanity ranges
    error_frames: int  # msg.is_error_frame
    foreign_control_frames: int  # control IDs from another node (e.g. a leader arm on the bus)
    listener_errors: int  # unexpected exceptions inside the listener (should stay 0)
    bus_receive_errors: int
    commands_sent: int
    send_errors: int
    clamped_commands: int  # commands with at least one joint or the gripper outside the limits
    clamped_joint_mask: int  # joints that have ever been clamped (bit i = joint i+1)
    refused_commands: int  # non-finite or wrong shape: nothing sent
    enable_frames_sent: int
    firmware_timeouts: int
    last_send_error: str | None
    last_malformed: str | None


@dataclass(frozen=True)
class CommandRecord:
    """The last command that went out completely (after clamping).

    `gripper_sent` is False for a cycle sent before enable() (or after disable()/reset()): the
    gripper frame is left out then, see `Piper.command`.
    """

    t_monotonic: float
    joints_rad: np.ndarray
    gripper_m: float
    gripper_sent: bool = True


class _Rate:
    """Receive rate of one ID over a rolling window (reset per window; decays during silence)."""

    __slots__ = ("window_start", "count", "rate", "last")

    def __init__(self, now: float) -> None:
        self.window_start = now
        self.count = 0
        self.rate = 0.0
        self.last = now

    def tick(self, now: float, window: float) -> None:
        self.last = now
        self.count += 1
        elapsed = now - self.window_start
        if elapsed >= window:
            self.rate = self.count / elapsed
            self.window_start = now
            self.count = 0

    def value(self, now: float, window: float) -> float:
        elapsed = now - self.window_start
        if self.rate > 0.0 and elapsed <= 1.5 * window:
            return self.rate
        return self.count / elapsed if elapsed > 0 else 0.0


class PiperListener(can.Listener):
    """Hands frames to the owning Piper; never lets an exception reach the Notifier thread."""

    def __init__(self, owner: "Piper") -> None:
        self._owner = owner
        self.thread_id: int | None = None

    def on_message_received(self, msg: can.Message) -> None:
        # The Notifier's thread calls this: its id lets the application schedule that thread.
        self.thread_id = threading.get_native_id()
        self._owner._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        self._owner._on_receive_error(exc)


class Piper:
    """AgileX Piper follower arm. See the module docstring for the error policy."""

    observation_features = {f"{name}.pos": "rad" for name in JOINT_NAMES} | {"gripper.pos": "m"}
    action_features = observation_features

    def __init__(self, config: PiperConfig | None = None) -> None:
        self.config = config or PiperConfig()
        cfg = self.config
        self._lower, self._upper = limit_arrays(cfg.joint_limits_rad)
        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self.listener = PiperListener(self)

        self._lock = threading.Lock()
        self._changed = threading.Condition(self._lock)  # notified on joint set, status, 26x, firmware
        self._send_lock = threading.Lock()

        self._mode_command = ModeCommand(
            codec.CTRL_MODE_CAN,
            codec.MOVE_MODE_J,
            cfg.speed_percent,
            codec.MIT_FLAG_MIT if cfg.mit_mode else codec.MIT_FLAG_POSITION_VELOCITY,
        )
        self._install_pos = codec.INSTALL_POSITIONS[cfg.installation_position]
        self._effort_mnm = codec.nm_to_mnm(cfg.gripper_effort_nm)
        self.firmware = "unknown"
        self.hardware = "unknown"
        self.firmware_info: FirmwareInfo | None = None
        # The gripper control byte (0x159 byte 6) has no "no change" code: 0x00 would switch off a
        # gripper that something else enabled, 0x01 would enable it while the joints still ignore
        # targets. So command() sends no gripper frame at all until enable() has succeeded (None),
        # and again none after disable()/reset(), which power the gripper down with the joints.
        self._gripper_code: int | None = None
        self._reset_store()

    # --- store --------------------------------------------------------------------------------
    def _reset_store(self) -> None:
        with self._lock:
            self._joints_mdeg = [0] * 6
            self._joint_rx = [-math.inf] * 3
            self._joints_complete_t = math.nan
            self._status: ArmStatus | None = None
            self._status_rx = -math.inf
            self._pose_raw = [0] * 6
            self._pose_rx = [-math.inf] * 3
            self._gripper: GripperFeedback | None = None
            self._gripper_rx = -math.inf
            self._speed_mrad_s = [0] * 6
            self._current_ma: list[int | None] = [None] * 6
            self._low: list[MotorLowSpeed | None] = [None] * 6
            self._low_status = [0] * 6
            self._low_rx = [-math.inf] * 6
            self._limit_replies: dict[int, LimitReply] = {}
            self._assembler = FirmwareAssembler()
            self._firmware_chunk_t = -math.inf
            self._firmware_seq = 0
            self._rates: dict[int, _Rate] = {}
            self._error_frame_times: deque[float] = deque(maxlen=4096)
            self._last_send_error_t = -math.inf
            self._last_receive_error_t = -math.inf
            self._last_receive_error: str | None = None
            self._last_command: CommandRecord | None = None
            self._counts = dict.fromkeys(
                (
                    "frames_received",
                    "decoded_frames",
                    "unknown_frames",
                    "malformed_frames",
                    "implausible_frames",
                    "error_frames",
                    "foreign_control_frames",
                    "listener_errors",
                    "bus_receive_errors",
                    "commands_sent",
                    "send_errors",
                    "clamped_commands",
                    "clamped_joint_mask",
                    "refused_commands",
                    "enable_frames_sent",
                    "firmware_timeouts",
                ),
                0,
            )
            self._last_send_error: str | None = None
            self._last_malformed: str | None = None
            self._handlers: dict[type, Callable[[object, float], bool]] = {
                JointFeedbackFrame: self._on_joints,
                ArmStatus: self._on_status,
                MotorHighSpeed: self._on_high_speed,
                MotorLowSpeed: self._on_low_speed,
                EndPoseFrame: self._on_pose,
                GripperFeedback: self._on_gripper,
                FirmwareChunk: self._on_firmware_chunk,
                LimitReply: self._on_limit_reply,
            }

    # --- receive path (Notifier thread) ---------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        now = time.monotonic()
        try:
            self._handle_frame(msg, now)
        except Exception:  # a bug here must not kill the Notifier thread and freeze the state
            with self._lock:
                self._counts["listener_errors"] += 1
            log.exception("Piper listener failed on %r", msg)

    def _handle_frame(self, msg: can.Message, now: float) -> None:
        counts = self._counts
        if msg.is_error_frame:
            with self._lock:
                counts["frames_received"] += 1
                counts["error_frames"] += 1
                self._error_frame_times.append(now)
            return
        if msg.is_remote_frame or msg.is_extended_id or msg.is_fd:
            with self._lock:
                counts["frames_received"] += 1
                counts["unknown_frames"] += 1
            return
        arbitration_id = msg.arbitration_id
        try:
            decoded = codec.decode_feedback(arbitration_id, msg.data, feedback_offset=self.config.feedback_id_offset)
        except PiperCodecError as exc:
            with self._lock:
                counts["frames_received"] += 1
                counts["malformed_frames"] += 1
                self._last_malformed = str(exc)
            return
        with self._lock:
            counts["frames_received"] += 1
            if decoded is None:
                counts["unknown_frames"] += 1
                if codec.command_protocol_id(arbitration_id, self.config.control_id_offset) is not None:
                    counts["foreign_control_frames"] += 1
                return
            if not self._handlers[type(decoded)](decoded, now):
                counts["implausible_frames"] += 1
                return
            counts["decoded_frames"] += 1
            base = decoded.base_id()
            rate = self._rates.get(base)
            if rate is None:
                rate = self._rates[base] = _Rate(now)
            rate.tick(now, self.config.rate_window_s)

    # Handlers run with self._lock held; they return False for an implausible value.
    def _on_joints(self, m: JointFeedbackFrame, now: float) -> bool:
        if abs(m.first_mdeg) > _MAX_PLAUSIBLE_JOINT_MDEG or abs(m.second_mdeg) > _MAX_PLAUSIBLE_JOINT_MDEG:
            return False
        self._joints_mdeg[2 * m.index] = m.first_mdeg
        self._joints_mdeg[2 * m.index + 1] = m.second_mdeg
        self._joint_rx[m.index] = now
        if m.index == 2:
            self._joints_complete_t = now
            self._changed.notify_all()
        return True

    def _on_status(self, m: ArmStatus, now: float) -> bool:
        self._status = m
        self._status_rx = now
        self._changed.notify_all()
        return True

    def _on_high_speed(self, m: MotorHighSpeed, now: float) -> bool:
        self._speed_mrad_s[m.motor - 1] = m.speed_mrad_s
        self._current_ma[m.motor - 1] = m.current_ma
        return True

    def _on_low_speed(self, m: MotorLowSpeed, now: float) -> bool:
        self._low[m.motor - 1] = m
        self._low_status[m.motor - 1] = m.status_bits
        self._low_rx[m.motor - 1] = now
        self._changed.notify_all()
        return True

    def _on_pose(self, m: EndPoseFrame, now: float) -> bool:
        limits = {0: (_MAX_PLAUSIBLE_POSITION_UM,) * 2, 1: (_MAX_PLAUSIBLE_POSITION_UM, _MAX_PLAUSIBLE_ANGLE_MDEG), 2: (_MAX_PLAUSIBLE_ANGLE_MDEG,) * 2}[m.index]
        if abs(m.first) > limits[0] or abs(m.second) > limits[1]:
            return False
        self._pose_raw[2 * m.index] = m.first
        self._pose_raw[2 * m.index + 1] = m.second
        self._pose_rx[m.index] = now
        return True

    def _on_gripper(self, m: GripperFeedback, now: float) -> bool:
        if abs(m.stroke_um) > _MAX_PLAUSIBLE_GRIPPER_UM:
            return False
        self._gripper = m
        self._gripper_rx = now
        self._changed.notify_all()
        return True

    def _on_firmware_chunk(self, m: FirmwareChunk, now: float) -> bool:
        if now - self._firmware_chunk_t > _FIRMWARE_CHUNK_GAP_S:
            self._assembler.reset()
        self._firmware_chunk_t = now
        info = self._assembler.feed(m.data)
        if info is not None:
            self.firmware_info = info
            self._firmware_seq += 1
            self._changed.notify_all()
        return True

    def _on_limit_reply(self, m: LimitReply, now: float) -> bool:
        self._limit_replies[m.motor] = m
        self._changed.notify_all()
        return True

    def _on_receive_error(self, exc: Exception) -> None:
        with self._lock:
            self._counts["bus_receive_errors"] += 1
            self._last_receive_error_t = time.monotonic()
            self._last_receive_error = f"{type(exc).__name__}: {exc}"
        # The Notifier retries recv() at once; pause so a dead bus does not spin a core.
        time.sleep(0.05)

    # --- lifecycle ------------------------------------------------------------------------------
    @property
    def is_connected(self) -> bool:
        return self._bus is not None

    def connect(self) -> None:
        """Open the bus, start receiving, read the firmware version."""
        if self._bus is not None:
            return
        cfg = self.config
        kwargs = dict(cfg.bus_kwargs)
        if cfg.interface != "virtual":
            kwargs.setdefault("bitrate", cfg.bitrate)
        self._reset_store()
        self._bus = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
        self._notifier = can.Notifier(self._bus, [self.listener], timeout=0.1)
        try:
            info = self.read_firmware(cfg.firmware_timeout_s)
            if info is None:
                message = f"no firmware reply on 0x4AF within {cfg.firmware_timeout_s} s"
                if cfg.require_firmware:
                    raise PiperFirmwareError(message + " (require_firmware is set)")
                log.warning("%s; firmware reported as 'unknown'", message)
        except BaseException:
            self.disconnect()
            raise

    def disconnect(self) -> None:
        """Stop receiving and close the bus. Does not disable the arm (that would drop it)."""
        notifier, bus = self._notifier, self._bus
        self._notifier = None
        self._bus = None
        if notifier is not None:
            notifier.stop(timeout=1.0)
        if bus is not None:
            bus.shutdown()

    def io_thread_ids(self) -> dict[str, int]:
        """Native ids of the threads receiving this arm's frames (known once a frame arrived)."""
        tid = self.listener.thread_id if self._notifier is not None else None
        return {"can-receive": tid} if tid is not None else {}

    def __enter__(self) -> "Piper":
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.disconnect()

    # --- send path --------------------------------------------------------------------------------
    def _to_can(self, message: codec.Message) -> can.Message:
        arbitration_id, data = codec.encode(
            message, control_offset=self.config.control_id_offset, feedback_offset=self.config.feedback_id_offset
        )
        return can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)

    def _send_all(self, messages: Sequence[codec.Message]) -> bool:
        """Send in order, stopping at the first failure (the rest would only pile up behind it)."""
        bus = self._bus
        if bus is None:
            raise PiperNotConnectedError("Piper is not connected; call connect() first")
        frames = [self._to_can(m) for m in messages]
        with self._send_lock:
            for frame in frames:
                try:
                    bus.send(frame, timeout=self.config.send_timeout_s)
                except can.CanError as exc:
                    with self._lock:
                        self._counts["send_errors"] += 1
                        self._last_send_error = f"{frame.arbitration_id:#05x}: {type(exc).__name__}: {exc}"
                        self._last_send_error_t = time.monotonic()
                    return False
        return True

    def _send_critical(self, message: codec.Message, what: str, attempts: int = 3) -> None:
        for _ in range(attempts):
            if self._send_all([message]):
                return
        raise PiperBusError(f"{what} could not be sent after {attempts} attempts: {self._last_send_error}")

    def command(self, joints_rad: Sequence[float] | np.ndarray, gripper_m: float) -> bool:
        """Send one command cycle: 0x151 mode, 0x155-0x157 joints, 0x159 gripper.

        The gripper frame (code 0x01, enable) goes out only once enable()/recover() succeeded; before
        that and after disable()/reset() the cycle has no gripper frame, because the protocol has no
        "no change" code and 0x00 would switch off a gripper enabled by someone else. Joints outside
        the limits are clamped (and counted); NaN/inf or a wrong shape raises
        ValueError and nothing is sent. Returns False if a frame could not be sent (unless
        `raise_on_send_error`, which raises PiperBusError).
        """
        try:
            q = np.asarray(joints_rad, dtype=np.float64)
            gripper = float(gripper_m)
        except (TypeError, ValueError) as exc:
            self._count("refused_commands")
            raise ValueError(f"command needs 6 joint angles and a gripper opening: {exc}") from None
        if q.shape != (6,):
            self._count("refused_commands")
            raise ValueError(f"command needs 6 joint angles (rad), got shape {q.shape}")
        if not (np.all(np.isfinite(q)) and math.isfinite(gripper)):
            self._count("refused_commands")
            raise ValueError(f"refusing non-finite command: joints={q.tolist()}, gripper={gripper}")
        clamped, outside_mask = clamp_joints(q, self._lower, self._upper)
        gripper_clamped = min(max(gripper, 0.0), self.config.gripper_max_m)
        if outside_mask or gripper_clamped != gripper:
            with self._lock:
                self._counts["clamped_commands"] += 1
                self._counts["clamped_joint_mask"] |= outside_mask
        mdeg = [codec.rad_to_mdeg(v) for v in clamped.tolist()]
        gripper_code = self._gripper_code
        frames: list[codec.Message] = [self._mode_command, *codec.joint_target_frames(mdeg)]
        if gripper_code is not None:
            frames.append(GripperCommand(codec.m_to_um(gripper_clamped), self._effort_mnm, gripper_code))
        ok = self._send_all(frames)
        if ok:
            record = CommandRecord(time.monotonic(), clamped, gripper_clamped, gripper_sent=gripper_code is not None)
            with self._lock:
                self._counts["commands_sent"] += 1
                self._last_command = record
        elif self.config.raise_on_send_error:
            raise PiperBusError(f"command not sent: {self._last_send_error}")
        return ok

    def send_mode(self) -> bool:
        """Send only the 0x151 mode frame (CAN command, MOVE J, configured speed and MIT flag)."""
        return self._send_all([self._mode_command])

    def send_installation_position(self) -> bool:
        """One 0x151 frame carrying the configured installation position (byte 5); True if sent.

        Nothing is sent for "not_set". enable() calls this once: the setting is not repeated in
        every cycle, since whether the firmware rewrites its stored value on each frame is unknown.
        """
        if self._install_pos == codec.INSTALL_POS_NOT_SET:
            return False
        mode = self._mode_command
        return self._send_all(
            [ModeCommand(mode.ctrl_mode, mode.move_mode, mode.speed_percent, mode.mit_flag, install_pos=self._install_pos)]
        )

    def emergency_stop(self) -> None:
        """0x150 01: damped descent and latched e-stop; raises PiperBusError if it cannot be sent."""
        self._send_critical(MotionCtrl1(codec.ESTOP_STOP), "emergency stop (0x150 01)")

    def reset(self) -> None:
        """0x150 02: clears e-stop, mode and errors and REMOVES MOTOR POWER (the arm falls)."""
        self._gripper_code = None
        self._send_critical(MotionCtrl1(codec.ESTOP_RESUME), "reset (0x150 02)")

    def disable(self) -> None:
        """0x471 07 01: disable all motors (the arm falls)."""
        self._gripper_code = None
        self._send_critical(MotorEnable(codec.MOTOR_ALL, False), "disable (0x471 07 01)")

    def _count(self, key: str) -> None:
        with self._lock:
            self._counts[key] += 1

    # --- firmware / limits queries --------------------------------------------------------------
    def read_firmware(self, timeout_s: float | None = None) -> FirmwareInfo | None:
        """Send 0x4AF and wait for the 11-frame reply; updates .firmware / .hardware."""
        timeout_s = self.config.firmware_timeout_s if timeout_s is None else timeout_s
        with self._lock:
            self._assembler.reset()
            seq = self._firmware_seq
        if not self._send_all([codec.FirmwareQuery()]):
            with self._lock:
                self._counts["firmware_timeouts"] += 1
            return None
        with self._changed:
            got = self._changed.wait_for(lambda: self._firmware_seq != seq, timeout=timeout_s)
            if not got:
                self._counts["firmware_timeouts"] += 1
                return None
            info = self.firmware_info
        assert info is not None
        self.firmware = info.software or "unknown"
        self.hardware = info.hardware or "unknown"
        return info

    def read_joint_limits(self, timeout_s: float = 0.5) -> dict[int, tuple[float, float, int]]:
        """Ask each motor for its flash limits (0x472 -> 0x473): motor -> (min_rad, max_rad, max_speed_raw)."""
        with self._lock:
            self._limit_replies.clear()
        self._send_all([codec.LimitQuery(motor) for motor in range(1, 7)])
        with self._changed:
            self._changed.wait_for(lambda: len(self._limit_replies) >= 6, timeout=timeout_s)
            replies = dict(self._limit_replies)
        return {
            motor: (math.radians(r.min_angle_ddeg / 10), math.radians(r.max_angle_ddeg / 10), r.max_speed_raw)
            for motor, r in sorted(replies.items())
        }

    # --- enable -----------------------------------------------------------------------------------
    def _enabled_mask_since(self, since: float) -> tuple[int, int]:
        """(enable bits seen in 26x frames received after `since`, mask of motors heard from since)."""
        enabled = heard = 0
        for i in range(6):
            if self._low_rx[i] > since:
                heard |= 1 << i
                if self._low_status[i] & codec.STATUS_BIT_ENABLED:
                    enabled |= 1 << i
        return enabled, heard

    def enable(self, timeout_s: float | None = None) -> None:
        """Repeat 0x471 `07 02` every enable_retry_period_s until all six motors report enabled.

        Confirmation only counts 0x26x frames received after the second enable frame, so a frame
        already in flight before a reset cannot confirm early. Then enables the gripper (clearing a
        latched error first). Sends the configured installation position once, ahead of the enable
        frames. Raises PiperEnableError naming the motors that did not enable.
        """
        cfg = self.config
        timeout_s = cfg.enable_timeout_s if timeout_s is None else timeout_s
        self.send_installation_position()
        start = time.monotonic()
        deadline = start + timeout_s
        confirm_after = math.inf
        sends = 0
        next_send = start
        while True:
            self._send_all([MotorEnable(codec.MOTOR_ALL, True)])
            sends += 1
            self._count("enable_frames_sent")
            if sends == 2:
                confirm_after = time.monotonic()
            with self._lock:
                enabled, heard = self._enabled_mask_since(confirm_after)
            if enabled == ALL_MOTORS_MASK:
                break
            now = time.monotonic()
            if now >= deadline:
                missing = tuple(i + 1 for i in range(6) if not enabled & (1 << i))
                silent = tuple(i + 1 for i in range(6) if not heard & (1 << i))
                detail = f"; no 0x26x feedback from motor(s) {', '.join(map(str, silent))}" if silent else ""
                raise PiperEnableError(
                    f"motor(s) {', '.join(map(str, missing))} did not enable within {timeout_s:.2f} s "
                    f"(enabled mask {enabled:#08b}, {sends} enable frames sent){detail}",
                    missing,
                )
            next_send += cfg.enable_retry_period_s
            time.sleep(max(0.0, min(next_send, deadline) - now))
        if cfg.gripper_present:
            self._enable_gripper(max(deadline - time.monotonic(), 0.2))
        self._gripper_code = codec.GRIPPER_ENABLE

    def _enable_gripper(self, timeout_s: float) -> None:
        with self._lock:
            gripper = self._gripper
        stroke_um = gripper.stroke_um if gripper is not None else 0
        stroke_um = max(0, min(stroke_um, codec.m_to_um(self.config.gripper_max_m)))
        # A gripper with a latched error ignores a plain enable, so the vendor demos clear first with
        # 0x02 (disable + clear). A gripper that already reports enabled and fault-free is left on:
        # switching it off for a moment would drop what it holds.
        if gripper is None or not gripper.enabled or gripper.faults:
            self._send_all([GripperCommand(stroke_um, self._effort_mnm, codec.GRIPPER_DISABLE_CLEAR)])
        deadline = time.monotonic() + timeout_s
        while True:
            sent_at = time.monotonic()
            self._send_all([GripperCommand(stroke_um, self._effort_mnm, codec.GRIPPER_ENABLE)])
            with self._changed:
                self._changed.wait_for(
                    lambda: self._gripper_rx > sent_at and self._gripper is not None and self._gripper.enabled,
                    timeout=min(0.05, max(deadline - time.monotonic(), 0.0)),
                )
                ok = self._gripper_rx > sent_at and self._gripper is not None and self._gripper.enabled
            if ok:
                return
            if time.monotonic() >= deadline:
                raise PiperEnableError(f"gripper did not enable within {timeout_s:.2f} s", (), gripper_missing=True)

    def recover(self, timeout_s: float | None = None) -> FollowerState:
        """After an e-stop or a fault: reset (the arm falls!), enable again, re-send mode + hold pose.

        Returns once the arm echoes CAN mode and is out of e-stop; raises PiperEnableError or
        PiperError on timeout.
        """
        timeout_s = self.config.enable_timeout_s if timeout_s is None else timeout_s
        self.reset()
        self.enable(timeout_s)  # sends the enable frame at least twice, as the maintainer advises
        deadline = time.monotonic() + timeout_s
        while True:
            snapshot = self.state()
            sent_at = time.monotonic()
            # Hold where the arm is now: its old target may be far from where it fell to.
            self.command(snapshot.joints_rad, snapshot.gripper_m)
            with self._changed:
                self._changed.wait_for(lambda: self._status_rx > sent_at, timeout=0.05)
                status = self._status if self._status_rx > sent_at else None
            if status is not None and status.ctrl_mode == codec.CTRL_MODE_CAN and status.arm_status != codec.ARM_STATUS_ESTOP:
                return self.state()
            if time.monotonic() >= deadline:
                raise PiperError(
                    f"arm did not return to CAN command mode within {timeout_s:.2f} s "
                    f"(last status: {status})"
                )

    # --- state ------------------------------------------------------------------------------------
    def state(self) -> FollowerState:
        now = time.monotonic()
        cfg = self.config
        with self._lock:
            return self._snapshot(now, cfg)

    def _snapshot(self, now: float, cfg: PiperConfig) -> FollowerState:
        oldest_joint_rx = min(self._joint_rx)
        age = now - oldest_joint_rx if oldest_joint_rx > -math.inf else math.inf
        reasons = []
        if self._bus is None:
            reasons.append("not connected")
        if age == math.inf:
            reasons.append("no joint feedback received yet")
        elif age > cfg.feedback_timeout_s:
            reasons.append(f"no joint feedback for {age * 1000:.0f} ms (timeout {cfg.feedback_timeout_s * 1000:.0f} ms)")
        hold = cfg.bus_error_hold_s
        recent_errors = sum(1 for t in self._error_frame_times if now - t <= hold)
        if recent_errors:
            reasons.append(f"{recent_errors} CAN error frame(s) in the last {hold:.1f} s")
        if now - self._last_send_error_t <= hold:
            reasons.append(f"send failed {now - self._last_send_error_t:.2f} s ago ({self._last_send_error})")
        if now - self._last_receive_error_t <= hold:
            reasons.append(f"receive failed {now - self._last_receive_error_t:.2f} s ago ({self._last_receive_error})")
        status = self._status or ArmStatus()
        gripper = self._gripper
        enabled_mask = sum(1 << i for i in range(6) if self._low_status[i] & codec.STATUS_BIT_ENABLED)
        motors = tuple(self._motor_status(i, now) for i in range(6))
        pose = None
        if min(self._pose_rx) > -math.inf:
            p = self._pose_raw
            pose = (p[0] * 1e-6, p[1] * 1e-6, p[2] * 1e-6, *(math.radians(v / 1000) for v in p[3:]))
        window = cfg.rate_window_s
        return FollowerState(
            joints_rad=np.array([codec.mdeg_to_rad(v) for v in self._joints_mdeg]),
            gripper_m=codec.um_to_m(gripper.stroke_um) if gripper else 0.0,
            ctrl_mode=status.ctrl_mode,
            arm_status=status.arm_status,
            error_bits=status.err_code,
            enabled_mask=enabled_mask,
            feedback_age_s=age,
            rates_hz={base: r.value(now, window) for base, r in sorted(self._rates.items())},
            rx_age_s={base: now - r.last for base, r in sorted(self._rates.items())},
            stale=bool(reasons),
            stale_reason="; ".join(reasons) or None,
            t_monotonic=self._joints_complete_t if math.isfinite(self._joints_complete_t) else now,
            mode_feed=status.mode_feed,
            motion_status=status.motion_status,
            gripper_enabled=bool(gripper and gripper.enabled),
            gripper_effort_nm=gripper.effort_mnm / 1000 if gripper else 0.0,
            joint_velocity_rad_s=np.array(self._speed_mrad_s, dtype=np.float64) / 1000.0,
            flange_pose=pose,
            joints_t_monotonic=self._joints_complete_t,
            snapshot_t_monotonic=now,
            motors=motors,
            gripper_status_bits=gripper.status_bits if gripper else 0,
            gripper_faults=gripper.faults if gripper else (),
            arm_faults=status.faults,
        )

    def _motor_status(self, index: int, now: float) -> MotorStatus:
        current_ma = self._current_ma[index]
        current_a = math.nan if current_ma is None else current_ma / 1000
        low = self._low[index]
        if low is None:
            return MotorStatus(index + 1, current_a=current_a)
        return MotorStatus(
            motor=low.motor,
            voltage_v=low.voltage_dv / 10,
            driver_temp_c=float(low.driver_temp_c),
            motor_temp_c=float(low.motor_temp_c),
            bus_current_a=low.bus_current_ma / 1000,
            current_a=current_a,
            enabled=low.enabled,
            status_bits=low.status_bits,
            faults=low.faults,
            age_s=now - self._low_rx[index],
        )

    def wait_for_state(self, predicate: Callable[[FollowerState], bool], timeout_s: float) -> FollowerState | None:
        """Block until a feedback update makes predicate(state) true; None on timeout.

        Checked after every complete joint set, status, gripper and 0x26x frame (with the store
        locked: the predicate must not call back into this Piper), so a benchmark
        can time command-to-feedback latency as `state.joints_t_monotonic - last_command().t_monotonic`.
        """
        deadline = time.monotonic() + timeout_s
        cfg = self.config
        with self._changed:
            while True:
                snapshot = self._snapshot(time.monotonic(), cfg)
                if predicate(snapshot):
                    return snapshot
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return None
                self._changed.wait(remaining)

    def last_command(self) -> CommandRecord | None:
        with self._lock:
            return self._last_command

    def stats(self) -> PiperStats:
        with self._lock:
            return PiperStats(**self._counts, last_send_error=self._last_send_error, last_malformed=self._last_malformed)
