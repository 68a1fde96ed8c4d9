"""CAN frames on a byte stream: the pure codec of the `unix_can` bus (no sockets here).

A connection starts with the bus's greeting (what it is, the protocol version, its bit rate);
after that each direction carries records, one per CAN frame:

    offset  size  field
    0       4     arbitration id (u32, little endian)
    4       1     flags: bit 0 extended id, 1 remote, 2 error frame, 3 CAN FD, 4 bit-rate switch,
                  5 error-state indicator; bits 6-7 are zero
    5       1     data length in bytes (DLC for a remote frame, which carries no data)
    6       2     zero
    8       8     timestamp (f64, seconds since the epoch, set by the sender)
    16      n     data (n = the length; 0 for a remote frame)

Every record is checked on the way in (id range, length, reserved bits), so a corrupt stream is
an error naming what is wrong instead of frames that were never sent.
"""

from __future__ import annotations

import struct

import can

GREETING_MAGIC = b"ISRCAN"
PROTOCOL_VERSION = 1
_GREETING = struct.Struct("<6sBBI")  # magic, version, zero, bit rate
GREETING_SIZE = _GREETING.size

_HEADER = struct.Struct("<IBBHd")
HEADER_SIZE = _HEADER.size

FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BITRATE_SWITCH = 0x10
FLAG_ERROR_STATE = 0x20
_KNOWN_FLAGS = 0x3F

MAX_STANDARD_ID = 0x7FF
MAX_EXTENDED_ID = 0x1FFFFFFF
CLASSIC_MAX_LENGTH = 8
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
MAX_RECORD_SIZE = HEADER_SIZE + 64


class CanFramingError(ValueError):
    """Bytes that are not a valid greeting or frame record; the message says which field is wrong."""


def encode_greeting(bitrate: int) -> bytes:
    if not 0 < bitrate < 2**32:
        raise CanFramingError(f"bit rate {bitrate!r} does not fit the greeting (1..2**32-1 bit/s)")
    return _GREETING.pack(GREETING_MAGIC, PROTOCOL_VERSION, 0, bitrate)


def decode_greeting(data: bytes) -> int:
    """The bus's bit rate, from the first bytes a connection receives."""
    if len(data) != GREETING_SIZE:
        raise CanFramingError(f"greeting of {len(data)} bytes, expected {GREETING_SIZE}")
    magic, version, zero, bitrate = _GREETING.unpack(data)
    if magic != GREETING_MAGIC:
        raise CanFramingError(f"not a unix_can bus: greeting starts with {magic!r}, expected {GREETING_MAGIC!r}")
    if version != PROTOCOL_VERSION:
        raise CanFramingError(f"unix_can protocol version {version}, this side speaks {PROTOCOL_VERSION}")
    if zero != 0 or bitrate == 0:
        raise CanFramingError("malformed greeting (reserved byte set or bit rate 0)")
    return bitrate


def _flags_of(msg: can.Message) -> int:
    flags = 0
    if msg.is_extended_id:
        flags |= FLAG_EXTENDED
    if msg.is_remote_frame:
        flags |= FLAG_REMOTE
    if msg.is_error_frame:
        flags |= FLAG_ERROR
    if msg.is_fd:
        flags |= FLAG_FD
    if msg.bitrate_switch:
        flags |= FLAG_BITRATE_SWITCH
    if msg.error_state_indicator:
        flags |= FLAG_ERROR_STATE
    return flags


def _check(arbitration_id: int, flags: int, length: int, reserved: int) -> None:
    if flags & ~_KNOWN_FLAGS:
        raise CanFramingError(f"unknown flag bits {flags & ~_KNOWN_FLAGS:#04x}")
    if reserved:
        raise CanFramingError(f"reserved field is {reserved:#06x}, expected 0")
    limit = MAX_EXTENDED_ID if flags & FLAG_EXTENDED else MAX_STANDARD_ID
    if not 0 <= arbitration_id <= limit:
        kind = "an extended" if flags & FLAG_EXTENDED else "a standard"
        raise CanFramingError(f"arbitration id {arbitration_id:#x} out of range for {kind} id (max {limit:#x})")
    if flags & FLAG_FD:
        if flags & FLAG_REMOTE:
            raise CanFramingError("a CAN FD frame cannot be a remote frame")
        if length not in FD_LENGTHS:
            raise CanFramingError(f"CAN FD data length {length} is not one of {sorted(FD_LENGTHS)}")
    else:
        if flags & (FLAG_BITRATE_SWITCH | FLAG_ERROR_STATE):
            raise CanFramingError("bit-rate switch / error-state flags need a CAN FD frame")
        if length > CLASSIC_MAX_LENGTH:
            raise CanFramingError(f"data length {length} exceeds {CLASSIC_MAX_LENGTH} for a classic CAN frame")


def encode_frame(msg: can.Message, timestamp: float | None = None) -> bytes:
    """One record for ``msg``; ``timestamp`` (default the message's own) is what receivers see."""
    flags = _flags_of(msg)
    data = b"" if msg.is_remote_frame else bytes(msg.data or b"")
    length = msg.dlc if msg.is_remote_frame else len(data)
    _check(int(msg.arbitration_id), flags, length, 0)
    stamp = float(msg.timestamp if timestamp is None else timestamp)
    return _HEADER.pack(int(msg.arbitration_id), flags, length, 0, stamp) + data


def _record_size(buffer: bytes | bytearray | memoryview, offset: int) -> int:
    """Size of the record starting at ``offset`` (its header must be in ``buffer``), validated."""
    arbitration_id, flags, length, reserved, _stamp = _HEADER.unpack_from(buffer, offset)
    _check(arbitration_id, flags, length, reserved)
    return HEADER_SIZE + (0 if flags & FLAG_REMOTE else length)


def split_records(buffer: bytes | bytearray) -> tuple[list[bytes], int]:
    """Complete records at the start of ``buffer`` (validated, undecoded) and how many bytes they
    take; what follows is the start of an incomplete record. The bus's hub forwards records as they
    are, so it checks them here without building messages."""
    view = memoryview(buffer)
    records = []
    offset = 0
    total = len(buffer)
    while total - offset >= HEADER_SIZE:
        size = _record_size(view, offset)
        if total - offset < size:
            break
        records.append(bytes(view[offset:offset + size]))
        offset += size
    return records, offset


def _message(view, offset: int, channel: object) -> tuple[can.Message, int]:
    """The message of the record at ``offset`` (complete in ``view``) and the record's size."""
    arbitration_id, flags, length, reserved, stamp = _HEADER.unpack_from(view, offset)
    _check(arbitration_id, flags, length, reserved)
    remote = bool(flags & FLAG_REMOTE)
    size = HEADER_SIZE + (0 if remote else length)
    if len(view) - offset < size:
        raise CanFramingError(f"record holds {len(view) - offset - HEADER_SIZE} data bytes, its header says {length}")
    message = can.Message(
        timestamp=stamp,
        arbitration_id=arbitration_id,
        is_extended_id=bool(flags & FLAG_EXTENDED),
        is_remote_frame=remote,
        is_error_frame=bool(flags & FLAG_ERROR),
        is_fd=bool(flags & FLAG_FD),
        bitrate_switch=bool(flags & FLAG_BITRATE_SWITCH),
        error_state_indicator=bool(flags & FLAG_ERROR_STATE),
        dlc=length,
        data=b"" if remote else bytes(view[offset + HEADER_SIZE:offset + size]),
        channel=channel,
        check=False,  # checked above, in this protocol's own words
    )
    return message, size


def decode_record(record: bytes | memoryview, channel: object = None) -> can.Message:
    """The message of one complete record."""
    message, size = _message(memoryview(record), 0, channel)
    if size != len(record):
        raise CanFramingError(f"record of {len(record)} bytes, its header says {size}")
    return message


class FrameDecoder:
    """Turns a byte stream into messages, across arbitrary chunk boundaries."""

    def __init__(self, channel: object = None) -> None:
        self.channel = channel
        self._pending = bytearray()

    @property
    def pending_bytes(self) -> int:
        """Bytes of an incomplete record held for the next chunk."""
        return len(self._pending)

    def feed(self, chunk: bytes) -> list[can.Message]:
        self._pending += chunk
        view = memoryview(self._pending)
        messages = []
        offset = 0
        total = len(view)
        try:
            while total - offset >= HEADER_SIZE:
                if total - offset < _record_size(view, offset):
                    break
                message, size = _message(view, offset, self.channel)
                messages.append(message)
                offset += size
        finally:
            view.release()  # a bytearray with a live view cannot be resized
        del self._pending[:offset]
        return messages
