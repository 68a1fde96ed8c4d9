"""The unix_can byte framing: every kind of frame survives a round trip, a stream decodes the same
however it is cut, and each malformed field is an error naming it."""

from __future__ import annotations

import struct

import can
import pytest

from drivers.unix_can import framing
from drivers.unix_can.framing import CanFramingError, FrameDecoder, decode_record, encode_frame, split_records

FRAMES = [
    can.Message(arbitration_id=0x2A5, data=bytes(range(8)), is_extended_id=False, timestamp=12.5),
    can.Message(arbitration_id=0x1ABCDEF0, data=b"\x01\x02", is_extended_id=True, timestamp=1.0),
    can.Message(arbitration_id=0x151, data=b"", is_extended_id=False),
    can.Message(arbitration_id=0x4AF, is_remote_frame=True, dlc=8, is_extended_id=False),
    can.Message(arbitration_id=0x004, is_error_frame=True, data=bytearray(8), is_extended_id=False),
    can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                error_state_indicator=True, is_extended_id=False),
]


def _same(a: can.Message, b: can.Message) -> bool:
    return (a.arbitration_id, a.is_extended_id, a.is_remote_frame, a.is_error_frame, a.is_fd, a.bitrate_switch,
            a.error_state_indicator, a.dlc, bytes(a.data or b""), a.timestamp) == (
            b.arbitration_id, b.is_extended_id, b.is_remote_frame, b.is_error_frame, b.is_fd, b.bitrate_switch,
            b.error_state_indicator, b.dlc, bytes(b.data or b""), b.timestamp)


@pytest.mark.parametrize("msg", FRAMES, ids=lambda m: f"{m.arbitration_id:#x}")
def test_every_kind_of_frame_round_trips(msg):
    record = encode_frame(msg)
    assert len(record) == framing.HEADER_SIZE + (0 if msg.is_remote_frame else len(msg.data))
    back = decode_record(record, channel="bus")
    assert _same(back, msg) and back.channel == "bus"


def test_a_stream_decodes_the_same_however_it_is_cut():
    stream = b"".join(encode_frame(m) for m in FRAMES)
    for cut in range(len(stream) + 1):
        decoder = FrameDecoder()
        got = decoder.feed(stream[:cut]) + decoder.feed(stream[cut:])
        assert len(got) == len(FRAMES) and all(_same(a, b) for a, b in zip(got, FRAMES)), cut
        assert decoder.pending_bytes == 0
    decoder = FrameDecoder()
    got = [m for byte in stream for m in decoder.feed(bytes([byte]))]  # one byte at a time
    assert len(got) == len(FRAMES)


def test_split_records_returns_whole_records_and_what_they_take():
    stream = encode_frame(FRAMES[0]) + encode_frame(FRAMES[1])
    records, used = split_records(stream + stream[:5])
    assert records == [encode_frame(FRAMES[0]), encode_frame(FRAMES[1])] and used == len(stream)


def test_greeting_round_trip_and_refusals():
    assert framing.decode_greeting(framing.encode_greeting(1_000_000)) == 1_000_000
    with pytest.raises(CanFramingError, match="not a unix_can bus"):
        framing.decode_greeting(b"HTTP/1.1 200")
    with pytest.raises(CanFramingError, match="protocol version 9"):
        framing.decode_greeting(struct.pack("<6sBBI", b"ISRCAN", 9, 0, 500_000))
    with pytest.raises(CanFramingError, match="greeting of 3 bytes"):
        framing.decode_greeting(b"ISR")


def _record(arbitration_id=0x100, flags=0, length=0, reserved=0, data=b""):
    return struct.pack("<IBBHd", arbitration_id, flags, length, reserved, 0.0) + data


@pytest.mark.parametrize("record, message", [
    (_record(flags=0x40), "unknown flag bits"),
    (_record(reserved=1), "reserved field"),
    (_record(arbitration_id=0x800), "out of range for a standard id"),
    (_record(arbitration_id=0x20000000, flags=framing.FLAG_EXTENDED), "out of range for an extended id"),
    (_record(length=9, data=bytes(9)), "exceeds 8"),
    (_record(flags=framing.FLAG_FD, length=13, data=bytes(13)), "CAN FD data length 13"),
    (_record(flags=framing.FLAG_FD | framing.FLAG_REMOTE), "cannot be a remote frame"),
    (_record(flags=framing.FLAG_BITRATE_SWITCH), "need a CAN FD frame"),
])
def test_each_malformed_field_is_named(record, message):
    with pytest.raises(CanFramingError, match=message):
        FrameDecoder().feed(record)
    with pytest.raises(CanFramingError, match=message):
        split_records(record)


def test_a_short_record_is_refused_and_a_message_too_long_for_its_kind_cannot_be_encoded():
    with pytest.raises(CanFramingError, match="its header says"):
        decode_record(_record(length=8, data=b"\x00" * 3))
    with pytest.raises(CanFramingError, match="exceeds 8"):
        encode_frame(can.Message(arbitration_id=1, data=bytes(12), is_fd=False, check=False))
