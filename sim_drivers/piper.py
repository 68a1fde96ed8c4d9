"""A simulated AgileX Piper on a python-can bus (normally `virtual`), speaking the real protocol.

The real `drivers.piper.Piper` runs against it unchanged. Behaviour mirrored from the protocol
notes (section 5): feedback streams at the arm's rates whether or not motors are enabled; motion
needs all six motors enabled and 0x151 = CAN command mode + MOVE J; joints track their targets
like a servo with time constant `tracking_time_constant_s` (a constant lag on smooth targets),
within per-joint speed (scaled by the speed % byte) and acceleration limits; a target outside the
joint limits raises arm_status 4 with the joint's bit in 0x2A1 byte 6 and the joint stops at the
limit; 0x150 01 latches an e-stop (motion stops, then a slow damped descent; targets ignored) and
0x150 02 resets (ctrl_mode 0, all motors disabled, gravity-loaded joints fall toward rest).

Faults for tests and demos (see `SimPiper.inject`): bus faults (`silence`, `error_frames`), a
motor that refuses to enable (`stuck_motor`), and the arm's own fault reports, each sent in the
bytes the real arm uses: per-motor status bits and readings in 0x261-0x266 (`motor_fault`,
`motor_reading`), gripper status bits in 0x2A8 (`gripper_fault`), and the 0x2A1 status code and
error-code bits (`arm_status`, `error_code`). The reported faults have no physical effect on the
simulated joints; `clear` removes every injected fault.

python-can's virtual bus only links buses in the same process, so the simulator and the driver
live in one process.
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass
from typing import Sequence

import can
import numpy as np

from drivers.piper import codec, faults
from drivers.piper.codec import (
    FirmwareQuery,
    GripperCommand,
    JointTargetFrame,
    LimitQuery,
    LimitReply,
    MotionCtrl1,
    ModeCommand,
    MotorEnable,
    PiperCodecError,
)
from drivers.piper.limits import GRIPPER_MAX_M, JOINT_LIMITS_RAD

FAULTS = (
    "silence",
    "error_frames",
    "stuck_motor",
    "motor_fault",
    "motor_reading",
    "gripper_fault",
    "arm_status",
    "error_code",
    "clear",
)

# What a healthy motor reports in 0x261-0x266 (the real capture: 48.0 V, 25 °C, 25 °C, 0 A).
_DEFAULT_READING = (480, 25, 25, 0)  # voltage 0.1 V, driver °C, motor °C, bus current mA

# Joints that gravity pulls toward the folded rest pose when they lose power (shoulder, elbow).
_GRAVITY_JOINTS = (1, 2)
_REST_POSE = (0.0,) * 6

# Modified (Craig) DH of the SDK, new offsets (fw >= S-V1.6-3): alpha_{i-1}, a_{i-1} (m), d_i (m), offset_i.
_DH = (
    (0.0, 0.0, 0.123, 0.0),
    (-math.pi / 2, 0.0, 0.0, math.radians(-172.22)),
    (0.0, 0.28503, 0.0, math.radians(-102.78)),
    (math.pi / 2, -0.02198, 0.25075, 0.0),
    (-math.pi / 2, 0.0, 0.0, 0.0),
    (math.pi / 2, 0.0, 0.091, 0.0),
)


def flange_pose(joints_rad: Sequence[float]) -> tuple[float, float, float, float, float, float]:
    """Flange (link6) pose from the SDK DH model: x, y, z (m), rx, ry, rz (rad) with R = Rz*Ry*Rx."""
    t = np.eye(4)
    for (alpha, a, d, offset), q in zip(_DH, joints_rad):
        theta = q + offset
        ca, sa, ct, st = math.cos(alpha), math.sin(alpha), math.cos(theta), math.sin(theta)
        t = t @ np.array(
            (
                (ct, -st, 0.0, a),
                (st * ca, ct * ca, -sa, -sa * d),
                (st * sa, ct * sa, ca, ca * d),
                (0.0, 0.0, 0.0, 1.0),
            )
        )
    r = t[:3, :3]
    pitch = math.atan2(-r[2, 0], math.hypot(r[0, 0], r[1, 0]))
    yaw = math.atan2(r[1, 0], r[0, 0])
    roll = math.atan2(r[2, 1], r[2, 2])
    return float(t[0, 3]), float(t[1, 3]), float(t[2, 3]), roll, pitch, yaw


def _motor_number(kwargs: dict, fault: str) -> int:
    motor = int(kwargs["motor"])
    if not 1 <= motor <= 6:
        raise ValueError(f"{fault}: motor {motor} is not 1..6")
    return motor


def _fault_kind(value: object) -> faults.FaultKind:
    if isinstance(value, faults.FaultKind):
        return value
    text = str(value).strip()
    for kind in faults.FaultKind:
        if text.lower() in (kind.value, kind.name.lower()):
            return kind
    raise ValueError(f"unknown fault kind {value!r}; one of {', '.join(k.value for k in faults.FaultKind)}")


def _status_bit(kwargs: dict, table: dict[int, faults.FaultKind], fault: str) -> int:
    """The status-byte bit for `fault=` (a FaultKind, named through `table`) or a raw `bit=` 0..7."""
    if "bit" in kwargs:
        bit = int(kwargs["bit"])
        if not 0 <= bit <= 7:
            raise ValueError(f"{fault}: bit {bit} is not 0..7")
        return 1 << bit
    kind = _fault_kind(kwargs["fault"])
    for bit, named in table.items():
        if named is kind:
            return 1 << bit
    raise ValueError(f"{fault}: {kind.value!r} has no bit here; one of {', '.join(k.value for k in table.values())}")


def _reading(current: list[int], kwargs: dict) -> list[int]:
    """New 0x26x readings (wire units) from the given keyword values, range-checked for their fields."""
    voltage_dv, driver_c, motor_c, bus_ma = current
    if "voltage_v" in kwargs:
        voltage_dv = int(round(float(kwargs["voltage_v"]) * 10))
    if "driver_temp_c" in kwargs:
        driver_c = int(round(float(kwargs["driver_temp_c"])))
    if "motor_temp_c" in kwargs:
        motor_c = int(round(float(kwargs["motor_temp_c"])))
    if "bus_current_a" in kwargs:
        bus_ma = int(round(float(kwargs["bus_current_a"]) * 1000))
    for name, value, lo, hi in (
        ("voltage_v", voltage_dv, 0, 0xFFFF),
        ("driver_temp_c", driver_c, -(2**15), 2**15 - 1),
        ("motor_temp_c", motor_c, -128, 127),
        ("bus_current_a", bus_ma, 0, 0xFFFF),
    ):
        if not lo <= value <= hi:
            raise ValueError(f"motor_reading: {name} out of range for its wire field ({value} not in {lo}..{hi})")
    return [voltage_dv, driver_c, motor_c, bus_ma]


def _per_joint(value: float | Sequence[float], name: str) -> list[float]:
    values = [float(value)] * 6 if np.isscalar(value) else [float(v) for v in value]  # type: ignore[union-attr]
    if len(values) != 6 or not all(math.isfinite(v) and v > 0 for v in values):
        raise ValueError(f"{name}: expected a positive number or six of them, got {value!r}")
    return values


@dataclass(frozen=True)
class SimPiperStatus:
    joints_rad: np.ndarray
    velocities_rad_s: np.ndarray
    targets_rad: np.ndarray  # after clamping to the limits (what the joints actually track)
    gripper_m: float
    gripper_target_m: float
    gripper_enabled: bool
    enabled_mask: int
    ctrl_mode: int
    move_mode: int
    speed_percent: int
    arm_status: int
    estopped: bool
    limit_mask: int  # joints whose last target was outside the limits
    installation_pos: int = codec.INSTALL_POS_NOT_SET  # last non-zero 0x151 byte 5 received


@dataclass(frozen=True)
class SimPiperStats:
    ticks: int
    overruns: int  # ticks that started more than one period late
    frames_sent: int
    send_errors: int
    commands_received: int
    malformed_commands: int
    unknown_frames: int
    ignored_motion_commands: int  # joint/gripper targets refused (not enabled, wrong mode, e-stop)
    error_frames_sent: int
    stream_cpu_s: float  # CPU time of the streaming thread (time.thread_time)
    stream_wall_s: float

    @property
    def stream_cpu_fraction(self) -> float:
        return self.stream_cpu_s / self.stream_wall_s if self.stream_wall_s > 0 else 0.0


class _CommandListener(can.Listener):
    def __init__(self, owner: "SimPiper") -> None:
        self._owner = owner

    def on_message_received(self, msg: can.Message) -> None:
        self._owner.command_thread_id = threading.get_native_id()  # the Notifier's, for its scheduling
        self._owner._on_frame(msg)

    def on_error(self, exc: Exception) -> None:
        time.sleep(0.05)  # a closed bus raises on every recv(); do not spin


class SimPiper:
    def __init__(
        self,
        channel: str = "isr-sim-can",
        interface: str = "virtual",
        *,
        initial_joints_rad: Sequence[float] | None = None,
        initial_gripper_m: float = 0.0,
        max_speed_rad_s: float | Sequence[float] = 3.0,
        max_accel_rad_s2: float | Sequence[float] = 10.0,
        gripper_speed_m_s: float = 0.1,
        tracking_time_constant_s: float = 0.05,
        feedback_hz: float = 200.0,
        slow_feedback_divider: int = 5,  # 0x261-0x266 every 5th tick: 40 Hz at 200 Hz
        fall_speed_rad_s: float = 1.0,
        estop_descent_rad_s: float = 0.05,
        joint_limits_rad: Sequence[Sequence[float]] = JOINT_LIMITS_RAD,
        gripper_max_m: float = GRIPPER_MAX_M,
        hardware: str = "H-V1.2-1",
        software: str = "S-V1.8-8",
        answer_firmware: bool = True,
        feedback_id_offset: int = 0,
        control_id_offset: int = 0,
        bus_kwargs: dict | None = None,
    ) -> None:
        self.channel = channel
        self.interface = interface
        self._bus_kwargs = dict(bus_kwargs or {})
        self._vmax = _per_joint(max_speed_rad_s, "max_speed_rad_s")
        self._amax = _per_joint(max_accel_rad_s2, "max_accel_rad_s2")
        if not (feedback_hz > 0 and slow_feedback_divider >= 1 and gripper_speed_m_s > 0 and tracking_time_constant_s > 0):
            raise ValueError(
                "feedback_hz, gripper_speed_m_s and tracking_time_constant_s must be > 0, slow_feedback_divider >= 1"
            )
        self._tau = float(tracking_time_constant_s)
        self._period = 1.0 / feedback_hz
        self._slow_divider = int(slow_feedback_divider)
        self._gripper_speed = float(gripper_speed_m_s)
        self._fall_speed = float(fall_speed_rad_s)
        self._estop_descent = float(estop_descent_rad_s)
        self._lower = [float(lo) for lo, _ in joint_limits_rad]
        self._upper = [float(hi) for _, hi in joint_limits_rad]
        # Limit checks in wire units, so a target the driver clamped exactly to a limit never counts as outside.
        self._lower_mdeg = [codec.rad_to_mdeg(v) for v in self._lower]
        self._upper_mdeg = [codec.rad_to_mdeg(v) for v in self._upper]
        self._gripper_max = float(gripper_max_m)
        self._firmware_chunks = codec.build_firmware_reply(hardware, software)
        self._answer_firmware = answer_firmware
        self._feedback_offset = feedback_id_offset
        self._control_offset = control_id_offset

        initial = [0.0] * 6 if initial_joints_rad is None else [float(v) for v in initial_joints_rad]
        if len(initial) != 6:
            raise ValueError(f"initial_joints_rad: expected 6 values, got {len(initial)}")
        self._lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._pos = [min(max(v, lo), hi) for v, lo, hi in zip(initial, self._lower, self._upper)]
        self._vel = [0.0] * 6
        self._target = list(self._pos)
        self._gripper = min(max(float(initial_gripper_m), 0.0), self._gripper_max)
        self._gripper_target = self._gripper
        self._gripper_enabled = False
        self._gripper_effort_mnm = 0
        self._enabled = [False] * 6
        self._limp = [False] * 6  # lost power after being enabled: gravity joints fall
        self._stuck: set[int] = set()
        self._ctrl_mode = codec.CTRL_MODE_STANDBY
        self._move_mode = codec.MOVE_MODE_P
        self._speed_percent = 0
        self._mit_flag = codec.MIT_FLAG_POSITION_VELOCITY
        self._estop = False
        self._limit_mask = 0
        self._silence_until = -math.inf
        self._pending_error_frames = 0
        self._install_pos = codec.INSTALL_POS_NOT_SET
        self._clear_reported_faults()
        self._counts = dict.fromkeys(
            (
                "ticks",
                "overruns",
                "frames_sent",
                "send_errors",
                "commands_received",
                "malformed_commands",
                "unknown_frames",
                "ignored_motion_commands",
                "error_frames_sent",
            ),
            0,
        )
        self._stream_cpu_s = 0.0
        self._stream_started = math.nan
        self._stream_last = math.nan
        self._pose_cache_key: tuple[int, ...] | None = None
        self._pose_raw = (0,) * 6

        self._bus: can.BusABC | None = None
        self._notifier: can.Notifier | None = None
        self._thread: threading.Thread | None = None
        self.command_thread_id: int | None = None  # known once a command frame arrived
        self._stop = threading.Event()
        self._build_frames()

    # --- frames -----------------------------------------------------------------------------------
    def _build_frames(self) -> None:
        """Pre-built Message objects whose payload is overwritten in place each tick (cheap at 3 kHz)."""

        def frame(base_id: int, group: str) -> can.Message:
            offset = self._feedback_offset if group == "feedback" else 0
            return can.Message(arbitration_id=base_id + offset, data=bytearray(8), is_extended_id=False)

        self._f_status = frame(codec.ID_ARM_STATUS, "feedback")
        self._f_pose = [frame(i, "feedback") for i in codec.END_POSE_IDS]
        self._f_joints = [frame(i, "feedback") for i in codec.JOINT_FEEDBACK_IDS]
        self._f_gripper = frame(codec.ID_GRIPPER_FEEDBACK, "feedback")
        self._f_high = [frame(i, "fixed") for i in codec.HIGH_SPEED_IDS]
        self._f_low = [frame(i, "fixed") for i in codec.LOW_SPEED_IDS]
        self._fast_frames = [self._f_status, *self._f_pose, *self._f_joints, self._f_gripper, *self._f_high]

    # --- lifecycle ----------------------------------------------------------------------------------
    def start(self) -> "SimPiper":
        if self._bus is not None:
            return self
        self._bus = can.Bus(interface=self.interface, channel=self.channel, receive_own_messages=False, **self._bus_kwargs)
        self._notifier = can.Notifier(self._bus, [_CommandListener(self)], timeout=0.1)
        self._stop.clear()
        self._thread = threading.Thread(target=self._stream, name=f"SimPiper stream {self.channel}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._notifier is not None:
            self._notifier.stop(timeout=1.0)
            self._notifier = None
        if self._bus is not None:
            self._bus.shutdown()
            self._bus = None

    def io_thread_ids(self) -> dict[str, int]:
        """Native ids of the streaming thread and the command receiver (once known)."""
        out = {}
        if self._thread is not None and self._thread.native_id:
            out["sim-piper-stream"] = self._thread.native_id
        if self.command_thread_id is not None:
            out["sim-piper-commands"] = self.command_thread_id
        return out

    def __enter__(self) -> "SimPiper":
        return self.start()

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    # --- what the renderer and tests read --------------------------------------------------------
    @property
    def joints_rad(self) -> np.ndarray:
        with self._lock:
            return np.array(self._pos)

    @property
    def gripper_m(self) -> float:
        with self._lock:
            return self._gripper

    def pose(self) -> tuple[np.ndarray, float]:
        """(joints_rad, gripper_m) read together: the camera renderer's pose source."""
        with self._lock:
            return np.array(self._pos), self._gripper

    def status(self) -> SimPiperStatus:
        with self._lock:
            return SimPiperStatus(
                joints_rad=np.array(self._pos),
                velocities_rad_s=np.array(self._vel),
                targets_rad=np.array([min(max(t, lo), hi) for t, lo, hi in zip(self._target, self._lower, self._upper)]),
                gripper_m=self._gripper,
                gripper_target_m=self._gripper_target,
                gripper_enabled=self._gripper_enabled,
                enabled_mask=self._enabled_mask(),
                ctrl_mode=self._ctrl_mode,
                move_mode=self._move_mode,
                speed_percent=self._speed_percent,
                arm_status=self._arm_status(),
                estopped=self._estop,
                limit_mask=self._limit_mask,
                installation_pos=self._install_pos,
            )

    def stats(self) -> SimPiperStats:
        with self._lock:
            wall = (self._stream_last - self._stream_started) if math.isfinite(self._stream_started) else 0.0
            return SimPiperStats(**self._counts, stream_cpu_s=self._stream_cpu_s, stream_wall_s=max(wall, 0.0))

    # --- faults ---------------------------------------------------------------------------------------
    def _clear_reported_faults(self) -> None:
        self._motor_fault_bits = [0] * 6  # OR-ed into 0x26x byte 5
        self._motor_readings = [list(_DEFAULT_READING) for _ in range(6)]
        self._gripper_fault_bits = 0  # OR-ed into 0x2A8 byte 6
        self._arm_status_override: int | None = None  # replaces 0x2A1 byte 1
        self._error_code_bits = 0  # OR-ed into 0x2A1 bytes 6-7

    def inject(self, fault: str, /, **kwargs: object) -> None:
        """Inject a fault; it lasts until `inject("clear")`.

        * ``silence(seconds=1.0)``: no feedback frames for that long;
        * ``error_frames(count=1)``: CAN error frames on the bus;
        * ``stuck_motor(motor)``: motor 1..6 refuses to enable (and drops out if enabled);
        * ``motor_fault(motor, fault=FaultKind | its value | its name)`` or ``motor_fault(motor, bit=N)``:
          set that bit in the motor's 0x26x status byte;
        * ``motor_reading(motor, voltage_v=, driver_temp_c=, motor_temp_c=, bus_current_a=)``: what the
          motor's 0x26x frame reports (any subset);
        * ``gripper_fault(fault=...)`` or ``gripper_fault(bit=N)``: set that bit in 0x2A8 byte 6;
        * ``arm_status(code)``: 0x2A1 byte 1 reads `code` (e.g. 0x07 collision) instead of the
          simulated state;
        * ``error_code(bits)``: OR `bits` into the 0x2A1 bytes 6-7 error code (high byte: J1..J6
          angle limit, low byte: J1..J6 communication error);
        * ``clear``: all of the above off.
        """
        with self._lock:
            if fault == "silence":
                self._silence_until = time.monotonic() + float(kwargs.get("seconds", 1.0))  # type: ignore[arg-type]
            elif fault == "error_frames":
                self._pending_error_frames += int(kwargs.get("count", 1))  # type: ignore[call-overload]
            elif fault == "stuck_motor":
                motor = _motor_number(kwargs, fault)
                self._stuck.add(motor - 1)
                self._set_enabled(motor - 1, False)
            elif fault == "motor_fault":
                motor = _motor_number(kwargs, fault)
                self._motor_fault_bits[motor - 1] |= _status_bit(kwargs, faults.MOTOR_STATUS_FAULT_BITS, fault)
            elif fault == "motor_reading":
                motor = _motor_number(kwargs, fault)
                self._motor_readings[motor - 1] = _reading(self._motor_readings[motor - 1], kwargs)
            elif fault == "gripper_fault":
                self._gripper_fault_bits |= _status_bit(kwargs, faults.GRIPPER_STATUS_FAULT_BITS, fault)
            elif fault == "arm_status":
                code = int(kwargs["code"])  # type: ignore[call-overload]
                if not 0 <= code <= 0xFF:
                    raise ValueError(f"arm_status: code {code} does not fit in a byte")
                self._arm_status_override = code
            elif fault == "error_code":
                bits = int(kwargs["bits"])  # type: ignore[call-overload]
                if not 0 <= bits <= 0xFFFF:
                    raise ValueError(f"error_code: bits {bits:#x} do not fit in 16 bits")
                self._error_code_bits |= bits
            elif fault == "clear":
                self._stuck.clear()
                self._silence_until = -math.inf
                self._pending_error_frames = 0
                self._clear_reported_faults()
            else:
                raise ValueError(f"unknown fault {fault!r}; one of {', '.join(FAULTS)}")

    # --- command path (Notifier thread) --------------------------------------------------------------
    def _on_frame(self, msg: can.Message) -> None:
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            with self._lock:
                self._counts["unknown_frames"] += 1
            return
        try:
            command = codec.decode_command(msg.arbitration_id, msg.data, control_offset=self._control_offset)
        except PiperCodecError:
            with self._lock:
                self._counts["malformed_commands"] += 1
            return
        if command is None:
            with self._lock:
                self._counts["unknown_frames"] += 1
            return
        replies: list[can.Message] = []
        with self._lock:
            self._counts["commands_received"] += 1
            self._apply(command, replies)
        for reply in replies:
            self._send(reply)

    def _motion_allowed(self) -> bool:
        return (
            not self._estop
            and all(self._enabled)
            and self._ctrl_mode == codec.CTRL_MODE_CAN
            and self._move_mode == codec.MOVE_MODE_J
        )

    def _set_enabled(self, joint: int, on: bool) -> None:
        if on and joint in self._stuck:
            return
        if on and not self._enabled[joint]:
            self._target[joint] = self._pos[joint]  # hold where it is, not at some stale target
        if not on and self._enabled[joint]:
            self._limp[joint] = True
        if on:
            self._limp[joint] = False
        self._enabled[joint] = on

    def _apply(self, command: codec.CommandMessage, replies: list[can.Message]) -> None:
        if isinstance(command, JointTargetFrame):
            if not self._motion_allowed():
                self._counts["ignored_motion_commands"] += 1
                return
            for joint, mdeg in ((2 * command.index, command.first_mdeg), (2 * command.index + 1, command.second_mdeg)):
                bit = 1 << joint
                if mdeg < self._lower_mdeg[joint] or mdeg > self._upper_mdeg[joint]:
                    self._limit_mask |= bit
                else:
                    self._limit_mask &= ~bit
                self._target[joint] = codec.mdeg_to_rad(mdeg)
        elif isinstance(command, ModeCommand):
            if self._estop:
                self._counts["ignored_motion_commands"] += 1
                return
            self._ctrl_mode = command.ctrl_mode
            self._move_mode = command.move_mode
            self._speed_percent = command.speed_percent
            self._mit_flag = command.mit_flag
            if command.install_pos != codec.INSTALL_POS_NOT_SET:
                self._install_pos = command.install_pos
        elif isinstance(command, GripperCommand):
            if self._estop:
                self._counts["ignored_motion_commands"] += 1
                return
            self._gripper_enabled = command.code in (codec.GRIPPER_ENABLE, codec.GRIPPER_ENABLE_CLEAR)
            if command.set_zero == codec.GRIPPER_SET_ZERO:
                self._gripper = self._gripper_target = 0.0
            if self._gripper_enabled and self._ctrl_mode == codec.CTRL_MODE_CAN:
                self._gripper_target = min(max(codec.um_to_m(command.stroke_um), 0.0), self._gripper_max)
                self._gripper_effort_mnm = command.effort_mnm
            elif self._gripper_enabled:
                self._counts["ignored_motion_commands"] += 1
        elif isinstance(command, MotorEnable):
            if command.motor in (codec.MOTOR_ALL, codec.MOTOR_ALL_DOC):
                for joint in range(6):
                    self._set_enabled(joint, command.enable)
                self._gripper_enabled = command.enable  # "EnableArm(7) also enables the gripper"
            else:
                self._set_enabled(command.motor - 1, command.enable)
        elif isinstance(command, MotionCtrl1):
            if command.estop == codec.ESTOP_STOP:
                self._estop = True
            elif command.estop == codec.ESTOP_RESUME:
                self._estop = False
                self._ctrl_mode = codec.CTRL_MODE_STANDBY
                self._move_mode = codec.MOVE_MODE_P
                self._limit_mask = 0
                for joint in range(6):
                    self._set_enabled(joint, False)
                self._gripper_enabled = False
        elif isinstance(command, FirmwareQuery):
            if self._answer_firmware:
                replies.extend(
                    can.Message(arbitration_id=codec.ID_FIRMWARE, data=chunk, is_extended_id=False)
                    for chunk in self._firmware_chunks
                )
        elif isinstance(command, LimitQuery):
            if 1 <= command.motor <= 6 and command.kind == 0x01:
                j = command.motor - 1
                reply = LimitReply(
                    command.motor,
                    int(round(math.degrees(self._upper[j]) * 10)),
                    int(round(math.degrees(self._lower[j]) * 10)),
                    int(round(self._vmax[j] * 1000)),
                )
                arbitration_id, data = codec.encode(reply)
                replies.append(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))

    # --- physics ----------------------------------------------------------------------------------------
    def _enabled_mask(self) -> int:
        return sum(1 << i for i in range(6) if self._enabled[i])

    def _arm_status(self) -> int:
        if self._arm_status_override is not None:
            return self._arm_status_override
        if self._estop:
            return codec.ARM_STATUS_ESTOP
        if self._limit_mask:
            return codec.ARM_STATUS_TARGET_EXCEEDS_LIMIT
        return codec.ARM_STATUS_NORMAL

    def _step(self, dt: float) -> None:
        """Advance joints and gripper by dt (lock held)."""
        tracking = self._motion_allowed()
        # MIT/JS follower mode ignores the speed byte.
        scale = 1.0 if self._mit_flag == codec.MIT_FLAG_MIT else self._speed_percent / 100.0
        pos, vel = self._pos, self._vel
        for j in range(6):
            a = self._amax[j]
            p, v = pos[j], vel[j]
            if tracking:
                goal = min(max(self._target[j], self._lower[j]), self._upper[j])
                vmax = self._vmax[j] * scale
            elif self._estop or self._limp[j]:
                # Stop first, then sag toward rest: slowly under e-stop damping, quickly unpowered.
                goal = _REST_POSE[j] if j in _GRAVITY_JOINTS else p
                vmax = self._estop_descent if self._estop else self._fall_speed
                if not self._estop and self._limp[j] and j in _GRAVITY_JOINTS:
                    a = max(a, 20.0)
            else:
                goal, vmax = p, 0.0  # powered but not commanded (or never powered): hold
            err = goal - p
            if err == 0.0 and v == 0.0:
                continue
            mag = abs(err)
            # Servo-like: proportional (a constant lag of tau on smooth targets), capped by the speed
            # limit and by the speed from which the acceleration limit can still stop at the goal.
            v_wanted = math.copysign(min(vmax, mag / self._tau, math.sqrt(2.0 * a * mag), mag / dt), err)
            dv = min(max(v_wanted - v, -a * dt), a * dt)
            v += dv
            p += v * dt
            if (goal - p) * err < 0.0 or (mag < 1e-7 and abs(v) < a * dt):
                p, v = goal, 0.0  # arrived (or stepped past it): settle exactly
            pos[j] = min(max(p, self._lower[j]), self._upper[j])
            vel[j] = v
        gripper_goal = self._gripper_target if self._gripper_enabled and not self._estop else self._gripper
        step = self._gripper_speed * dt
        self._gripper += min(max(gripper_goal - self._gripper, -step), step)

    # --- streaming thread -------------------------------------------------------------------------------
    def _send(self, msg: can.Message) -> None:
        bus = self._bus
        if bus is None:
            return
        try:
            with self._send_lock:
                bus.send(msg)
            self._counts["frames_sent"] += 1  # only this thread and the Notifier write it; a lost increment is harmless
        except can.CanError:
            self._counts["send_errors"] += 1

    def _fill_frames(self, slow: bool) -> tuple[list[can.Message], int]:
        """Write the current state into the pre-built frames (lock held); returns those to send."""
        pack = struct.pack_into
        joints_mdeg = [codec.rad_to_mdeg(p) for p in self._pos]
        status_code = self._arm_status()
        moving = any(abs(v) > 1e-4 for v in self._vel)
        pack(
            ">BBBBBBH",
            self._f_status.data,
            0,
            self._ctrl_mode,
            status_code,
            self._move_mode,
            0,
            1 if moving else 0,
            0,
            ((self._limit_mask & 0x3F) << 8) | self._error_code_bits,
        )
        key = tuple(joints_mdeg)
        if key != self._pose_cache_key:
            x, y, z, rx, ry, rz = flange_pose(self._pos)
            self._pose_raw = (
                int(round(x * 1e6)),
                int(round(y * 1e6)),
                int(round(z * 1e6)),
                codec.rad_to_mdeg(rx),
                codec.rad_to_mdeg(ry),
                codec.rad_to_mdeg(rz),
            )
            self._pose_cache_key = key
        pose = self._pose_raw
        for i in range(3):
            pack(">ii", self._f_pose[i].data, 0, pose[2 * i], pose[2 * i + 1])
            pack(">ii", self._f_joints[i].data, 0, joints_mdeg[2 * i], joints_mdeg[2 * i + 1])
        gripper_status = (
            codec.STATUS_BIT_HOMED | (codec.STATUS_BIT_ENABLED if self._gripper_enabled else 0) | self._gripper_fault_bits
        )
        effort = self._gripper_effort_mnm if self._gripper_enabled else 0
        pack(">ihBB", self._f_gripper.data, 0, codec.m_to_um(self._gripper), effort, gripper_status, 0)
        for j in range(6):
            pack(">hhi", self._f_high[j].data, 0, int(round(self._vel[j] * 1000)), 0, int(round(self._pos[j] * 1000)))
        frames = self._fast_frames
        if slow:
            for j in range(6):
                bits = (codec.STATUS_BIT_ENABLED if self._enabled[j] else 0) | self._motor_fault_bits[j]
                voltage_dv, driver_c, motor_c, bus_ma = self._motor_readings[j]
                pack(">HhbBH", self._f_low[j].data, 0, voltage_dv, driver_c, motor_c, bits, bus_ma)
            frames = frames + self._f_low
        errors, self._pending_error_frames = self._pending_error_frames, 0
        return frames, errors

    def _stream(self) -> None:
        cpu_start = time.thread_time()
        start = last = time.monotonic()
        with self._lock:
            self._stream_started = start
        deadline = start
        tick = 0
        while not self._stop.is_set():
            now = time.monotonic()
            elapsed = min(now - last, 0.5)
            last = now
            # After a scheduling stall, catch up in tick-sized steps so simulated time stays real
            # time without one big integration step.
            substeps = max(1, math.ceil(elapsed / self._period - 0.5))
            with self._lock:
                if elapsed > 0:
                    for _ in range(substeps):
                        self._step(elapsed / substeps)
                silent = now < self._silence_until
                frames, error_frames = self._fill_frames(slow=tick % self._slow_divider == 0)
                if silent:
                    frames = []
            for _ in range(error_frames):
                self._send(can.Message(arbitration_id=0x004, is_error_frame=True, data=bytearray(8), is_extended_id=False))
                self._counts["error_frames_sent"] += 1
            for frame in frames:
                self._send(frame)
            tick += 1
            deadline += self._period
            now = time.monotonic()
            late = now - deadline
            if late > self._period:
                # Far behind (e.g. the machine stalled): skip the missed ticks instead of bursting them.
                self._counts["overruns"] += 1
                deadline = now
            with self._lock:
                self._counts["ticks"] = tick
                self._stream_cpu_s = time.thread_time() - cpu_start
                self._stream_last = now
            if late < 0:
                self._stop.wait(-late)
