"""Alicia-D serial codec: bytes <-> typed messages, no I/O.

Three wire generations exist (see the protocol notes):

* G3 (firmware 6.1): ``AA CMD FUNC LEN DATA[LEN] CHK FF``, CHK = low byte of CRC-32
  over CMD..DATA. Request/response only.
* G2 (6.0) and G1 (<= 5.x), together called "legacy": ``AA CMD LEN DATA[LEN] CS FF``,
  CS = sum(DATA) mod 2. The device streams joint (0x14 / 0x04) and gripper/button
  (0x12 / 0x02) frames unsolicited.

Framing is length driven because data bytes may legitimately be 0xAA or 0xFF
(raw 2047 = ``FF 07``): a candidate is taken from its LEN, then footer and check are
verified; on any mismatch exactly one byte is dropped and the scan restarts.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Literal, Sequence

HEADER = 0xAA
FOOTER = 0xFF

# --- G3 command ids / sub-functions -------------------------------------------------
CMD_VERSION = 0x01
CMD_ZERO = 0x03
CMD_GRIPPER_TYPE = 0x04
CMD_TORQUE = 0x05
CMD_READ = 0x06
CMD_ERROR = 0xEE
CMD_SELF_CHECK = 0xFE

FUNC_DEFAULT = 0x00
FUNC_STATUS = 0x00
FUNC_TEMPERATURE = 0x01
FUNC_VELOCITY = 0x02
FUNC_GRIPPER_TYPE = 0x0E

DUMMY_DATA = b"\xfe"  # requests without a payload still carry one dummy byte

# --- legacy (G1/G2) command ids ------------------------------------------------------
LEGACY_CMD_JOINTS_G1 = 0x04
LEGACY_CMD_JOINTS_G2 = 0x14
LEGACY_CMD_GRIPPER_G1 = 0x02
LEGACY_CMD_GRIPPER_G2 = 0x12
LEGACY_CMD_VERSION = 0x0A
LEGACY_CMD_TORQUE = 0x13
LEGACY_CMD_ZERO = 0x03
LEGACY_CMD_REGISTER_WRITE = 0x05
LEGACY_CMD_ERROR = 0xEE

LEGACY_JOINT_COMMANDS = (LEGACY_CMD_JOINTS_G1, LEGACY_CMD_JOINTS_G2)
LEGACY_GRIPPER_COMMANDS = (LEGACY_CMD_GRIPPER_G1, LEGACY_CMD_GRIPPER_G2)

# The legacy check is a single parity bit, so framing only accepts command ids that the
# legacy firmware (or the host talking to it) actually uses; anything else is noise.
LEGACY_KNOWN_COMMANDS = frozenset(
    {
        LEGACY_CMD_JOINTS_G1,
        LEGACY_CMD_JOINTS_G2,
        LEGACY_CMD_GRIPPER_G1,
        LEGACY_CMD_GRIPPER_G2,
        LEGACY_CMD_VERSION,
        LEGACY_CMD_TORQUE,
        LEGACY_CMD_ZERO,
        LEGACY_CMD_REGISTER_WRITE,
        LEGACY_CMD_ERROR,
    }
)
# Exact LEN for legacy frames whose layout is known; others only need LEN <= max.
LEGACY_EXPECTED_LEN = {
    LEGACY_CMD_JOINTS_G1: 18,
    LEGACY_CMD_JOINTS_G2: 18,
    LEGACY_CMD_GRIPPER_G2: 7,
}

RAW_MAX = 4095
RAW_PER_TURN = 4096
GRIPPER_RAW_MAX = 1000
STATUS_DATA_LEN = 15
VERSION_DATA_LEN = 24
SERIAL_LEN = 16
LEGACY_SERVO_COUNT = 9

# Status byte (G3 status frame, DATA[14])
STATUS_RIGHT_BUTTON = 0x01  # "locked" key; its rising edge starts/stops an episode
STATUS_LEFT_BUTTON = 0x10  # "sync" key; held as a dead-man / enable switch
STATUS_OVERHEAT = 0xE1
STATUS_OVERHEAT_PROTECT = 0xE2
BUTTON_STATUS_VALUES = frozenset({0x00, 0x01, 0x10, 0x11})

ERROR_CODE_NAMES = {
    0x00: "header/footer/length",
    0x01: "checksum",
    0x02: "mode",
    0x03: "invalid id",
}

# Legacy gripper potentiometer: 2048 = released; the fully squeezed count depends on the
# gripper fitted (3290 for the 50 mm gripper, 3600 for 100 mm).
LEGACY_GRIPPER_OPEN_RAW = 2048
LEGACY_GRIPPER_CLOSED_RAW_50MM = 3290
LEGACY_GRIPPER_CLOSED_RAW_100MM = 3600

Generation = Literal["g3", "legacy"]
ParserMode = Literal["g3", "legacy", "auto"]

DEFAULT_MAX_DATA_LEN = 64


class FrameDecodeError(ValueError):
    """A frame passed framing and check but its payload does not fit the command."""


# ====================================================================================
# Checks and raw encoders
# ====================================================================================


def g3_check(body: bytes) -> int:
    """Low byte of CRC-32 over CMD, FUNC, LEN and DATA."""
    return zlib.crc32(body) & 0xFF


def legacy_check(data: bytes) -> int:
    """Sum of the DATA bytes mod 2 (a single parity bit)."""
    return sum(data) & 0x01


def encode_g3(cmd: int, func: int, data: bytes) -> bytes:
    if len(data) > 0xFF:
        raise ValueError(f"G3 payload too long: {len(data)} > 255 bytes")
    body = bytes((cmd & 0xFF, func & 0xFF, len(data))) + bytes(data)
    return bytes((HEADER,)) + body + bytes((g3_check(body), FOOTER))


def encode_legacy(cmd: int, data: bytes) -> bytes:
    if len(data) > 0xFF:
        raise ValueError(f"legacy payload too long: {len(data)} > 255 bytes")
    return bytes((HEADER, cmd & 0xFF, len(data))) + bytes(data) + bytes((legacy_check(data), FOOTER))


# ====================================================================================
# Requests the host sends
# ====================================================================================


def build_version_query() -> bytes:
    """``AA 01 00 01 FE 23 FF``: serial number, hardware and firmware."""
    return encode_g3(CMD_VERSION, FUNC_DEFAULT, DUMMY_DATA)


def build_status_poll() -> bytes:
    """``AA 06 00 01 FE 9A FF``: joints, gripper and buttons (21-byte reply)."""
    return encode_g3(CMD_READ, FUNC_STATUS, DUMMY_DATA)


def build_temperature_poll() -> bytes:
    """``AA 06 01 01 FE AD FF``."""
    return encode_g3(CMD_READ, FUNC_TEMPERATURE, DUMMY_DATA)


def build_velocity_poll() -> bytes:
    """``AA 06 02 01 FE F4 FF``."""
    return encode_g3(CMD_READ, FUNC_VELOCITY, DUMMY_DATA)


def build_gripper_type_query() -> bytes:
    """``AA 04 0E 01 FE 1B FF``."""
    return encode_g3(CMD_GRIPPER_TYPE, FUNC_GRIPPER_TYPE, DUMMY_DATA)


def build_torque(on: bool) -> bytes:
    """``AA 05 00 01 01 F9 FF`` (on) / ``AA 05 00 01 00 6F FF`` (off); no reply."""
    return encode_g3(CMD_TORQUE, FUNC_DEFAULT, b"\x01" if on else b"\x00")


def build_zero_current_pose() -> bytes:
    """``AA 03 00 01 FE A8 FF``: IRREVERSIBLY redefines the current pose as zero."""
    return encode_g3(CMD_ZERO, FUNC_DEFAULT, DUMMY_DATA)


def build_self_check() -> bytes:
    """``AA FE 00 00 FE 93 FF``: firmware quirk, LEN=0 yet one data byte is sent.

    The CRC covers ``FE 00 00 FE``. Such a frame does not satisfy length-driven framing,
    so it is only ever built, never parsed.
    """
    body = bytes((CMD_SELF_CHECK, 0x00, 0x00)) + DUMMY_DATA
    return bytes((HEADER,)) + body + bytes((g3_check(body), FOOTER))


def build_legacy_version_query() -> bytes:
    """``AA 0A 01 00 00 FF``."""
    return encode_legacy(LEGACY_CMD_VERSION, b"\x00")


def build_legacy_torque(on: bool) -> bytes:
    """``AA 13 01 01 01 FF`` (on) / ``AA 13 01 00 00 FF`` (off)."""
    return encode_legacy(LEGACY_CMD_TORQUE, b"\x01" if on else b"\x00")


def build_legacy_zero_current_pose() -> bytes:
    """``AA 03 01 00 00 FF``: irreversible, like the G3 zero command."""
    return encode_legacy(LEGACY_CMD_ZERO, b"\x00")


# ====================================================================================
# Unit conversions
# ====================================================================================


def raw_to_rad(raw: int) -> float:
    """raw 0..4095 -> rad; raw 2048 = 0 rad, 4096 counts per turn."""
    return raw / RAW_PER_TURN * 2.0 * math.pi - math.pi


def rad_to_raw(rad: float) -> int:
    """Inverse of :func:`raw_to_rad` (truncating, like the vendor), clipped to 0..4095."""
    raw = int((rad + math.pi) / (2.0 * math.pi) * RAW_PER_TURN)
    return min(max(raw, 0), RAW_MAX)


def legacy_pot_to_openness(pot_raw: int, closed_raw: int = LEGACY_GRIPPER_CLOSED_RAW_50MM) -> float:
    """Legacy trigger potentiometer -> openness 0..1 (1 = released at raw 2048)."""
    span = closed_raw - LEGACY_GRIPPER_OPEN_RAW
    openness = 1.0 - (pot_raw - LEGACY_GRIPPER_OPEN_RAW) / span
    return min(max(openness, 0.0), 1.0)


def openness_to_legacy_pot(openness: float, closed_raw: int = LEGACY_GRIPPER_CLOSED_RAW_50MM) -> int:
    openness = min(max(openness, 0.0), 1.0)
    return int(round(LEGACY_GRIPPER_OPEN_RAW + (1.0 - openness) * (closed_raw - LEGACY_GRIPPER_OPEN_RAW)))


def format_version_number(number: int) -> str:
    """Decimal digits spell the version: 610 -> "6.1.0", 6103 -> "6.1.03", 61 -> "6.1"."""
    digits = str(number)
    if len(digits) >= 3:
        return f"{digits[0]}.{digits[1]}.{digits[2:]}"
    return ".".join(digits)


def parse_version_field(field: bytes) -> str:
    """A 4-byte version field: u32 LE number, or ASCII digits such as "0610".

    The ASCII form is what an earlier alicia_d_sdk release parsed (its `_parse_version_data`
    read both fields as four ASCII characters, "0610" -> "6.1.0"); the SDK switched to the u32
    reading in Dec 2025. Four ASCII digits read as a u32 would be a version of 808 million or
    more, so the two readings cannot be confused.
    """
    if len(field) != 4:
        raise FrameDecodeError(f"version field must be 4 bytes, got {len(field)}")
    if all(0x30 <= b <= 0x39 for b in field):
        return format_version_number(int(field.decode("ascii")))
    return format_version_number(int.from_bytes(field, "little"))


def version_number(text: str) -> int:
    """"6.1.0" -> 610 (inverse of :func:`format_version_number`)."""
    digits = text.replace(".", "")
    if not digits.isdigit():
        raise ValueError(f"version must be dotted decimal digits, got {text!r}")
    return int(digits)


# ====================================================================================
# Framing
# ====================================================================================


@dataclass(frozen=True)
class Frame:
    """One frame that passed length, footer and check. ``func`` is None for legacy."""

    generation: Generation
    cmd: int
    func: int | None
    data: bytes
    raw: bytes

    def __len__(self) -> int:
        return len(self.raw)


@dataclass(frozen=True)
class ParserCounters:
    """Snapshot of a parser's counters.

    Invariants (checked by the fuzz tests):
    ``bytes_in == bytes_in_frames + bytes_dropped + bytes_buffered`` and
    ``resyncs == check_failures + footer_failures + malformed``;
    ``bytes_dropped == bytes_skipped + resyncs`` (each rejected candidate drops its header byte).
    """

    bytes_in: int
    frames: int
    bytes_in_frames: int
    check_failures: int
    footer_failures: int
    malformed: int
    resyncs: int
    bytes_skipped: int
    bytes_dropped: int
    bytes_buffered: int


_INCOMPLETE = 0
_VALID = 1
_BAD_CHECK = 2
_BAD_FOOTER = 3
_MALFORMED = 4


class StreamParser:
    """Incremental frame parser: ``feed(data)`` returns every complete frame buffered.

    ``mode`` selects the generation: "g3", "legacy" or "auto" (G3 is tried first at each
    header; a legacy frame is accepted when G3 cannot validate there). Frames whose LEN
    exceeds ``max_data_len`` are rejected at once, so a corrupted LEN cannot stall the
    stream, and the buffer never holds more than one incomplete frame
    (< max_data_len + 6 bytes).

    ``accept_dummy_byte_requests``: also accept a G3 frame that says LEN = 0 yet carries one
    data byte covered by the CRC, the form of the self-check request ``AA FE 00 00 FE 93 FF``
    that hosts send. Only a device (the simulator) needs it; replies never take that form.
    """

    def __init__(
        self,
        mode: ParserMode = "g3",
        *,
        max_data_len: int = DEFAULT_MAX_DATA_LEN,
        accept_dummy_byte_requests: bool = False,
    ) -> None:
        if mode not in ("g3", "legacy", "auto"):
            raise ValueError(f"parser mode must be 'g3', 'legacy' or 'auto', got {mode!r}")
        if not 1 <= max_data_len <= 255:
            raise ValueError(f"max_data_len must be in 1..255, got {max_data_len}")
        self.mode: ParserMode = mode
        self.max_data_len = max_data_len
        self.accept_dummy_byte_requests = accept_dummy_byte_requests
        self._buffer = bytearray()
        self.bytes_in = 0
        self.frames = 0
        self.bytes_in_frames = 0
        self.check_failures = 0
        self.footer_failures = 0
        self.malformed = 0
        self.bytes_skipped = 0

    # -- counters ---------------------------------------------------------------------
    @property
    def resyncs(self) -> int:
        return self.check_failures + self.footer_failures + self.malformed

    @property
    def bytes_dropped(self) -> int:
        return self.bytes_skipped + self.resyncs

    @property
    def bytes_buffered(self) -> int:
        return len(self._buffer)

    @property
    def max_frame_len(self) -> int:
        return self.max_data_len + 6

    def counters(self) -> ParserCounters:
        return ParserCounters(
            bytes_in=self.bytes_in,
            frames=self.frames,
            bytes_in_frames=self.bytes_in_frames,
            check_failures=self.check_failures,
            footer_failures=self.footer_failures,
            malformed=self.malformed,
            resyncs=self.resyncs,
            bytes_skipped=self.bytes_skipped,
            bytes_dropped=self.bytes_dropped,
            bytes_buffered=self.bytes_buffered,
        )

    def set_mode(self, mode: ParserMode) -> None:
        """Switch generation (after detection) keeping buffered bytes and counters."""
        if mode not in ("g3", "legacy", "auto"):
            raise ValueError(f"parser mode must be 'g3', 'legacy' or 'auto', got {mode!r}")
        self.mode = mode

    def clear(self) -> None:
        """Forget buffered bytes (counted as skipped, so the accounting still balances)."""
        self.bytes_skipped += len(self._buffer)
        self._buffer.clear()

    # -- parsing ----------------------------------------------------------------------
    def feed(self, data: bytes) -> list[Frame]:
        self.bytes_in += len(data)
        buffer = self._buffer
        buffer += data
        frames: list[Frame] = []
        position = 0
        end = len(buffer)
        while position < end:
            header_at = buffer.find(HEADER, position)
            if header_at < 0:
                self.bytes_skipped += end - position
                position = end
                break
            self.bytes_skipped += header_at - position
            position = header_at
            verdict, frame = self._candidate(buffer, position)
            if verdict == _INCOMPLETE:
                break
            if verdict == _VALID:
                assert frame is not None
                frames.append(frame)
                self.frames += 1
                self.bytes_in_frames += len(frame.raw)
                position += len(frame.raw)
                continue
            if verdict == _BAD_CHECK:
                self.check_failures += 1
            elif verdict == _BAD_FOOTER:
                self.footer_failures += 1
            else:
                self.malformed += 1
            position += 1  # drop only the header byte: the real frame may start inside
        del buffer[:position]
        return frames

    def _candidate(self, buffer: bytearray, at: int) -> tuple[int, Frame | None]:
        if self.mode == "g3":
            return self._g3_candidate(buffer, at)
        if self.mode == "legacy":
            return self._legacy_candidate(buffer, at)
        g3_verdict, g3_frame = self._g3_candidate(buffer, at)
        if g3_verdict == _VALID:
            return g3_verdict, g3_frame
        legacy_verdict, legacy_frame = self._legacy_candidate(buffer, at)
        if legacy_verdict == _VALID:
            return legacy_verdict, legacy_frame
        if _INCOMPLETE in (g3_verdict, legacy_verdict):
            return _INCOMPLETE, None
        # Both readings rejected: report the most specific reason either one reached.
        for reason in (_BAD_CHECK, _BAD_FOOTER):
            if reason in (g3_verdict, legacy_verdict):
                return reason, None
        return _MALFORMED, None

    def _g3_candidate(self, buffer: bytearray, at: int) -> tuple[int, Frame | None]:
        available = len(buffer) - at
        if available < 4:
            return _INCOMPLETE, None
        length = buffer[at + 3]
        if length > self.max_data_len:
            return _MALFORMED, None
        total = length + 6
        if available < total:
            return _INCOMPLETE, None
        if buffer[at + total - 1] != FOOTER:
            if length == 0 and self.accept_dummy_byte_requests:
                return self._dummy_byte_candidate(buffer, at)
            return _BAD_FOOTER, None
        body = bytes(buffer[at + 1 : at + 4 + length])
        if g3_check(body) != buffer[at + 4 + length]:
            return _BAD_CHECK, None
        raw = bytes(buffer[at : at + total])
        return _VALID, Frame("g3", body[0], body[1], body[3:], raw)

    def _dummy_byte_candidate(self, buffer: bytearray, at: int) -> tuple[int, Frame | None]:
        # AA CMD FUNC 00 DUMMY CHK FF, CHK over CMD FUNC 00 DUMMY.
        if len(buffer) - at < 7:
            return _INCOMPLETE, None
        if buffer[at + 6] != FOOTER:
            return _BAD_FOOTER, None
        body = bytes(buffer[at + 1 : at + 5])
        if g3_check(body) != buffer[at + 5]:
            return _BAD_CHECK, None
        return _VALID, Frame("g3", body[0], body[1], body[3:], bytes(buffer[at : at + 7]))

    def _legacy_candidate(self, buffer: bytearray, at: int) -> tuple[int, Frame | None]:
        available = len(buffer) - at
        if available < 3:
            return _INCOMPLETE, None
        cmd = buffer[at + 1]
        length = buffer[at + 2]
        if cmd not in LEGACY_KNOWN_COMMANDS or length > self.max_data_len:
            return _MALFORMED, None
        expected = LEGACY_EXPECTED_LEN.get(cmd)
        if expected is not None and length != expected:
            return _MALFORMED, None
        total = length + 5
        if available < total:
            return _INCOMPLETE, None
        if buffer[at + total - 1] != FOOTER:
            return _BAD_FOOTER, None
        data = bytes(buffer[at + 3 : at + 3 + length])
        if legacy_check(data) != buffer[at + 3 + length]:
            return _BAD_CHECK, None
        raw = bytes(buffer[at : at + total])
        return _VALID, Frame("legacy", cmd, None, data, raw)


def frame_is_valid(raw: bytes) -> bool:
    """Independent re-check of a complete frame (used by tests and the simulator)."""
    if len(raw) < 5 or raw[0] != HEADER or raw[-1] != FOOTER:
        return False
    if len(raw) >= 6 and raw[3] + 6 == len(raw) and g3_check(raw[1:-2]) == raw[-2]:
        return True
    return raw[2] + 5 == len(raw) and legacy_check(raw[3:-2]) == raw[-2]


# ====================================================================================
# Typed messages
# ====================================================================================


@dataclass(frozen=True)
class StatusReport:
    """G3 status frame (CMD 0x06 FUNC 0x00): six joints, gripper and status byte."""

    joints_raw: tuple[int, ...]
    gripper_raw: int
    status: int

    @property
    def joints_rad(self) -> tuple[float, ...]:
        return tuple(raw_to_rad(raw) for raw in self.joints_raw)

    @property
    def gripper_openness(self) -> float:
        """1.0 = trigger released, 0.0 = fully squeezed (raw clipped to 0..1000)."""
        return min(max(self.gripper_raw, 0), GRIPPER_RAW_MAX) / GRIPPER_RAW_MAX

    @property
    def buttons_valid(self) -> bool:
        """False for overheat codes (0xE1/0xE2), whose bit 0 is not the right button."""
        return self.status in BUTTON_STATUS_VALUES

    @property
    def right_button(self) -> bool:
        return self.buttons_valid and bool(self.status & STATUS_RIGHT_BUTTON)

    @property
    def left_button(self) -> bool:
        return self.buttons_valid and bool(self.status & STATUS_LEFT_BUTTON)

    @property
    def overheat(self) -> bool:
        return self.status in (STATUS_OVERHEAT, STATUS_OVERHEAT_PROTECT)


@dataclass(frozen=True)
class VersionReport:
    serial: str
    hardware: str
    firmware: str


@dataclass(frozen=True)
class TemperatureReport:
    celsius: tuple[int, ...]


@dataclass(frozen=True)
class LegacyJointReport:
    """Legacy 0x14/0x04 frame: nine servo raws.

    Servo map: s1 = J1, s2 = J1 copy, s3 = J2, s4 = J2 mounted mirrored (s3 + s4 = 4095),
    s5 = J3, s6 = J3 mirrored, s7 = J4, s8 = J5, s9 = J6. The primary servos carry the
    joint angle with the same sign and zero as G3 (raw 2048 = 0 rad); the copies are only
    used as a consistency check (``mirror_error``).
    """

    generation: Literal["g1", "g2"]
    servos_raw: tuple[int, ...]

    @property
    def joints_raw(self) -> tuple[int, ...]:
        s = self.servos_raw
        return (s[0], s[2], s[4], s[6], s[7], s[8])

    @property
    def joints_rad(self) -> tuple[float, ...]:
        return tuple(raw_to_rad(raw) for raw in self.joints_raw)

    @property
    def mirror_error(self) -> int:
        """Largest disagreement (counts) between a primary servo and its copy."""
        s = self.servos_raw
        return max(abs(s[0] - s[1]), abs(s[2] + s[3] - RAW_MAX), abs(s[4] + s[5] - RAW_MAX))


@dataclass(frozen=True)
class LegacyGripperReport:
    """Legacy 0x12/0x02 frame ``AA 12 07 01 rngL rngH potL potH SYNC LOCK CS FF``.

    The trigger is the potentiometer word; SYNC is the left (dead-man) key and LOCK the
    right (episode) key, as in G3's bit 0x10 / 0x01.
    """

    generation: Literal["g1", "g2"]
    range_raw: int
    pot_raw: int
    left_button: bool
    right_button: bool

    buttons_valid: bool = True

    def openness(self, closed_raw: int = LEGACY_GRIPPER_CLOSED_RAW_50MM) -> float:
        return legacy_pot_to_openness(self.pot_raw, closed_raw)


@dataclass(frozen=True)
class LegacyVersionReport:
    firmware: str


# Where the error code sits in an 0xEE frame is unconfirmed for G3: no captured G3 error frame
# exists. Two readings are decoded side by side so a real frame shows which one holds:
#   "project":    code = DATA[0], param = DATA[1] (the layout the simulator sends);
#   "vendor_sdk": code = frame[3], param = frame[4], as alicia_d_sdk 6.1.0 `_parse_error_data`
#                 reads it. That code dates from G1 framing, where frame[3] is DATA[0]; in G3
#                 framing frame[3] is LEN, so for G3 the two readings differ. For legacy frames
#                 they agree.
ErrorCodeLayout = Literal["project", "vendor_sdk"]
ERROR_CODE_LAYOUTS: tuple[str, ...] = ("project", "vendor_sdk")
_VENDOR_ERROR_MIN_FRAME = 7  # the vendor parser refuses shorter error frames


def _error_text(code: int | None, param: int | None) -> str:
    if code is None:
        return "no code"
    name = ERROR_CODE_NAMES.get(code, "unknown")
    return f"code 0x{code:02X} ({name})" + ("" if param is None else f", param 0x{param:02X}")


@dataclass(frozen=True)
class ErrorReport:
    """Error frame (CMD 0xEE), decoded in both candidate layouts (see ERROR_CODE_LAYOUTS).

    ``code``/``param`` follow the "project" layout (DATA[0], DATA[1]; None when absent),
    ``vendor_code``/``vendor_param`` the "vendor_sdk" layout (frame[3], frame[4]; None when the
    frame is shorter than the vendor parser accepts). ``raw`` is the whole frame.
    """

    generation: Generation
    code: int | None
    param: int | None
    vendor_code: int | None = None
    vendor_param: int | None = None
    raw: bytes = b""

    @property
    def description(self) -> str:
        """The project reading's name for the code, e.g. "checksum"."""
        if self.code is None:
            return "no error code"
        return ERROR_CODE_NAMES.get(self.code, f"unknown error 0x{self.code:02X}")

    @property
    def layouts_agree(self) -> bool:
        return (self.code, self.param) == (self.vendor_code, self.vendor_param)

    @property
    def hex(self) -> str:
        return self.raw.hex(" ").upper()

    def summary(self, layout: ErrorCodeLayout = "project") -> str:
        """One line: the chosen reading first, the other when it differs, then the raw bytes."""
        project = _error_text(self.code, self.param)
        vendor = _error_text(self.vendor_code, self.vendor_param)
        first, other, other_name = (project, vendor, "vendor-SDK") if layout == "project" else (vendor, project, "project")
        text = f"device error {first}"
        if not self.layouts_agree:
            text += f" [{other_name} reading: {other}]"
        return f"{text}; raw {self.hex}"


@dataclass(frozen=True)
class VelocityReport:
    """Velocity reply (CMD 0x06 FUNC 0x02): one u16 LE per servo, raw as sent.

    Units are ticks/s (4096 ticks per turn), as the vendor SDK converts them. Bit 15 as the sign
    (Feetech's Present_Speed convention) is an inference; the vendor SDK treats every word as
    unsigned and clips above 5000. ``raw`` keeps the words so either reading can be applied.
    """

    raw: tuple[int, ...]

    @property
    def ticks_per_s(self) -> tuple[int, ...]:
        """Signed with bit 15 as the sign (inferred, see the class docstring)."""
        return tuple(-(w & 0x7FFF) if w & 0x8000 else w for w in self.raw)

    @property
    def deg_per_s(self) -> tuple[float, ...]:
        return tuple(t * 360.0 / RAW_PER_TURN for t in self.ticks_per_s)


SELF_CHECK_BITS = 10  # the vendor SDK decodes ten bits, LSB first


@dataclass(frozen=True)
class SelfCheckReport:
    """Self-check reply (CMD 0xFE FUNC 0x00): a u16 LE servo-health mask.

    Which servo each bit stands for, and whether a set bit means healthy or failed, is not
    documented; the vendor SDK only lists ten bits LSB first. Kept raw for that reason.
    """

    mask: int

    @property
    def bits(self) -> tuple[bool, ...]:
        return tuple(bool(self.mask >> i & 1) for i in range(SELF_CHECK_BITS))


Message = (
    StatusReport
    | VersionReport
    | TemperatureReport
    | LegacyJointReport
    | LegacyGripperReport
    | LegacyVersionReport
    | ErrorReport
    | VelocityReport
    | SelfCheckReport
)


def _u16_words(data: bytes, count: int) -> tuple[int, ...]:
    return tuple(int.from_bytes(data[2 * i : 2 * i + 2], "little") for i in range(count))


def decode_status(frame: Frame) -> StatusReport:
    if frame.generation != "g3" or frame.cmd != CMD_READ or frame.func != FUNC_STATUS:
        raise FrameDecodeError("not a G3 status frame")
    if len(frame.data) < STATUS_DATA_LEN:  # a 16-byte variant is mentioned; extra bytes ignored
        raise FrameDecodeError(f"status frame needs >= {STATUS_DATA_LEN} data bytes, got {len(frame.data)}")
    words = _u16_words(frame.data, 7)
    return StatusReport(joints_raw=words[:6], gripper_raw=words[6], status=frame.data[14])


def decode_version(frame: Frame) -> VersionReport:
    if frame.generation != "g3" or frame.cmd != CMD_VERSION:
        raise FrameDecodeError("not a G3 version frame")
    if len(frame.data) < VERSION_DATA_LEN:
        raise FrameDecodeError(f"version frame needs {VERSION_DATA_LEN} data bytes, got {len(frame.data)}")
    serial = frame.data[:SERIAL_LEN].split(b"\x00", 1)[0].decode("ascii", errors="replace").strip()
    return VersionReport(
        serial=serial,
        hardware=parse_version_field(frame.data[16:20]),
        firmware=parse_version_field(frame.data[20:24]),
    )


def decode_temperature(frame: Frame) -> TemperatureReport:
    if frame.generation != "g3" or frame.cmd != CMD_READ or frame.func != FUNC_TEMPERATURE:
        raise FrameDecodeError("not a G3 temperature frame")
    return TemperatureReport(celsius=tuple(frame.data))


def _legacy_generation(cmd: int) -> Literal["g1", "g2"]:
    return "g2" if cmd in (LEGACY_CMD_JOINTS_G2, LEGACY_CMD_GRIPPER_G2) else "g1"


def decode_legacy_joints(frame: Frame) -> LegacyJointReport:
    if frame.generation != "legacy" or frame.cmd not in LEGACY_JOINT_COMMANDS:
        raise FrameDecodeError("not a legacy joint frame")
    if len(frame.data) != 2 * LEGACY_SERVO_COUNT:
        raise FrameDecodeError(f"legacy joint frame needs 18 data bytes, got {len(frame.data)}")
    return LegacyJointReport(_legacy_generation(frame.cmd), _u16_words(frame.data, LEGACY_SERVO_COUNT))


def decode_legacy_gripper(frame: Frame) -> LegacyGripperReport:
    if frame.generation != "legacy" or frame.cmd not in LEGACY_GRIPPER_COMMANDS:
        raise FrameDecodeError("not a legacy gripper frame")
    if len(frame.data) < 7:
        raise FrameDecodeError(f"legacy gripper frame needs 7 data bytes, got {len(frame.data)}")
    d = frame.data
    return LegacyGripperReport(
        generation=_legacy_generation(frame.cmd),
        range_raw=int.from_bytes(d[1:3], "little"),
        pot_raw=int.from_bytes(d[3:5], "little"),
        left_button=d[5] == 1,
        right_button=d[6] == 1,
        # Key bytes are 0/1; anything else is corruption the 1-bit check cannot see.
        buttons_valid=d[5] in (0, 1) and d[6] in (0, 1),
    )


def decode_legacy_version(frame: Frame) -> LegacyVersionReport:
    if frame.generation != "legacy" or frame.cmd != LEGACY_CMD_VERSION:
        raise FrameDecodeError("not a legacy version frame")
    if len(frame.data) < 3:
        raise FrameDecodeError(f"legacy version frame needs 3 data bytes, got {len(frame.data)}")
    return LegacyVersionReport(firmware=".".join(str(b) for b in frame.data[:3]))


def decode_error(frame: Frame) -> ErrorReport:
    """Both readings of an error frame; never raises for a short payload, so no error frame is lost."""
    if frame.cmd != CMD_ERROR:
        raise FrameDecodeError("not an error frame")
    data, raw = frame.data, frame.raw
    vendor_ok = len(raw) >= _VENDOR_ERROR_MIN_FRAME
    return ErrorReport(
        generation=frame.generation,
        code=data[0] if data else None,
        param=data[1] if len(data) > 1 else None,
        vendor_code=raw[3] if vendor_ok else None,
        vendor_param=raw[4] if vendor_ok else None,
        raw=bytes(raw),
    )


def decode_velocity(frame: Frame) -> VelocityReport:
    if frame.generation != "g3" or frame.cmd != CMD_READ or frame.func != FUNC_VELOCITY:
        raise FrameDecodeError("not a G3 velocity frame")
    if len(frame.data) % 2:
        raise FrameDecodeError(f"velocity frame needs an even number of data bytes, got {len(frame.data)}")
    return VelocityReport(_u16_words(frame.data, len(frame.data) // 2))


def decode_self_check(frame: Frame) -> SelfCheckReport:
    if frame.generation != "g3" or frame.cmd != CMD_SELF_CHECK:
        raise FrameDecodeError("not a G3 self-check frame")
    if len(frame.data) < 2:
        raise FrameDecodeError(f"self-check frame needs >= 2 data bytes, got {len(frame.data)}")
    return SelfCheckReport(int.from_bytes(frame.data[:2], "little"))


def decode(frame: Frame) -> Message | None:
    """Typed message for a frame, or None for commands without a decoder here.

    Raises FrameDecodeError when a known command carries a payload of the wrong size.
    """
    if frame.cmd == CMD_ERROR:
        return decode_error(frame)
    if frame.generation == "g3":
        if frame.cmd == CMD_READ and frame.func == FUNC_STATUS:
            return decode_status(frame)
        if frame.cmd == CMD_READ and frame.func == FUNC_TEMPERATURE:
            return decode_temperature(frame)
        if frame.cmd == CMD_READ and frame.func == FUNC_VELOCITY:
            return decode_velocity(frame)
        if frame.cmd == CMD_SELF_CHECK and frame.data != DUMMY_DATA:
            return decode_self_check(frame)  # (a one-byte 0xFE frame is the request, not a reply)
        if frame.cmd == CMD_VERSION:
            return decode_version(frame)
        return None
    if frame.cmd in LEGACY_JOINT_COMMANDS:
        return decode_legacy_joints(frame)
    if frame.cmd in LEGACY_GRIPPER_COMMANDS:
        return decode_legacy_gripper(frame)
    if frame.cmd == LEGACY_CMD_VERSION:
        return decode_legacy_version(frame)
    return None


# ====================================================================================
# Replies a device sends (used by the simulator and tests)
# ====================================================================================


def _check_u16(value: int, what: str) -> int:
    # Encoders accept any u16 (not just 0..4095) so tests can build implausible frames.
    if not 0 <= value <= 0xFFFF:
        raise ValueError(f"{what} must fit in u16, got {value}")
    return value


def encode_status_reply(joints_raw: Sequence[int], gripper_raw: int, status: int) -> bytes:
    if len(joints_raw) != 6:
        raise ValueError(f"need 6 joint raws, got {len(joints_raw)}")
    words = [_check_u16(int(v), "joint raw") for v in joints_raw]
    words.append(_check_u16(int(gripper_raw), "gripper raw"))
    data = b"".join(w.to_bytes(2, "little") for w in words) + bytes((status & 0xFF,))
    return encode_g3(CMD_READ, FUNC_STATUS, data)


def encode_version_reply(serial: str, hardware: str, firmware: str) -> bytes:
    serial_bytes = serial.encode("ascii")[:SERIAL_LEN].ljust(SERIAL_LEN, b"\x00")
    data = (
        serial_bytes
        + version_number(hardware).to_bytes(4, "little")
        + version_number(firmware).to_bytes(4, "little")
    )
    return encode_g3(CMD_VERSION, FUNC_DEFAULT, data)


def encode_temperature_reply(celsius: Sequence[int]) -> bytes:
    return encode_g3(CMD_READ, FUNC_TEMPERATURE, bytes(int(c) & 0xFF for c in celsius))


def encode_velocity_reply(raw_speeds: Sequence[int]) -> bytes:
    """One u16 LE per servo (ticks/s; bit 15 = negative, see VelocityReport)."""
    data = b"".join(_check_u16(int(v), "velocity raw").to_bytes(2, "little") for v in raw_speeds)
    return encode_g3(CMD_READ, FUNC_VELOCITY, data)


def velocity_raw(ticks_per_s: int) -> int:
    """Signed ticks/s -> the u16 word (sign in bit 15, inferred like VelocityReport's reading)."""
    magnitude = min(abs(int(ticks_per_s)), 0x7FFF)
    return magnitude | 0x8000 if ticks_per_s < 0 else magnitude


def encode_self_check_reply(mask: int) -> bytes:
    """``AA FE 00 02 <mask LE> CRC FF``: an ordinary G3 frame (only the request has the LEN quirk)."""
    return encode_g3(CMD_SELF_CHECK, FUNC_DEFAULT, _check_u16(int(mask), "self-check mask").to_bytes(2, "little"))


def encode_error_reply(code: int, param: int, *, generation: Generation = "g3") -> bytes:
    data = bytes((code & 0xFF, param & 0xFF))
    if generation == "g3":
        return encode_g3(CMD_ERROR, FUNC_DEFAULT, data)
    return encode_legacy(LEGACY_CMD_ERROR, data)


def legacy_servos_from_joints(joints_raw: Sequence[int]) -> tuple[int, ...]:
    """Six joint raws -> the nine servo raws of a legacy joint frame."""
    j = [int(v) for v in joints_raw]
    if len(j) != 6:
        raise ValueError(f"need 6 joint raws, got {len(j)}")
    return (j[0], j[0], j[1], max(RAW_MAX - j[1], 0), j[2], max(RAW_MAX - j[2], 0), j[3], j[4], j[5])


def encode_legacy_joints(servos_raw: Sequence[int], *, generation: Literal["g1", "g2"] = "g2") -> bytes:
    if len(servos_raw) != LEGACY_SERVO_COUNT:
        raise ValueError(f"need 9 servo raws, got {len(servos_raw)}")
    data = b"".join(_check_u16(int(v), "servo raw").to_bytes(2, "little") for v in servos_raw)
    cmd = LEGACY_CMD_JOINTS_G2 if generation == "g2" else LEGACY_CMD_JOINTS_G1
    return encode_legacy(cmd, data)


def encode_legacy_gripper(
    pot_raw: int,
    left_button: bool,
    right_button: bool,
    *,
    range_raw: int = 0,
    generation: Literal["g1", "g2"] = "g2",
) -> bytes:
    data = (
        b"\x01"
        + _check_u16(int(range_raw), "range raw").to_bytes(2, "little")
        + _check_u16(int(pot_raw), "pot raw").to_bytes(2, "little")
        + bytes((int(bool(left_button)), int(bool(right_button))))
    )
    cmd = LEGACY_CMD_GRIPPER_G2 if generation == "g2" else LEGACY_CMD_GRIPPER_G1
    return encode_legacy(cmd, data)


def encode_legacy_version_reply(firmware: str) -> bytes:
    parts = [int(p) for p in firmware.split(".")[:3]]
    parts += [0] * (3 - len(parts))
    return encode_legacy(LEGACY_CMD_VERSION, bytes(p & 0xFF for p in parts))
