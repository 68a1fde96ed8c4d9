"""The shared-memory frame ring's layout, on a plain buffer: sizes and offsets, the header and slot
round trips, and each malformed header refused with its reason."""

from __future__ import annotations

import struct

import pytest

from drivers.cameras import shm_layout as ring
from drivers.cameras.shm_layout import RingLayout, ShmLayoutError, SlotMeta


def test_slots_are_aligned_and_the_ring_holds_them_all():
    layout = RingLayout(width=640, height=480, channels=3, slots=4)
    assert layout.frame_bytes == 640 * 480 * 3 and layout.frame_shape == (480, 640, 3)
    assert layout.slot_stride % 64 == 0 and layout.slot_stride >= ring.SLOT_HEADER_SIZE + layout.frame_bytes
    assert layout.size == ring.HEADER_SIZE + 4 * layout.slot_stride
    assert [layout.slot_of(s) for s in (1, 2, 4, 5, 9)] == [0, 1, 3, 0, 0]
    assert layout.pixel_offset(5) == layout.pixel_offset(1) == layout.slot_offset(1) + ring.SLOT_HEADER_SIZE


def test_header_and_slots_round_trip():
    layout = RingLayout(width=320, height=240, slots=3)
    buffer = bytearray(layout.size)
    ring.write_header(buffer, layout, fps=30.0, writer_pid=4242, generation=7)
    header = ring.read_header(buffer)
    assert (header.layout, header.fps, header.writer_pid, header.generation, header.latest, header.state) == (
        layout, 30.0, 4242, 7, 0, ring.STATE_STREAMING)
    meta = SlotMeta(sequence=5, frame_number=41, capture_ns=-1_000, publish_ns=123_456_789)
    index = layout.slot_of(5)
    ring.begin_slot(buffer, layout, index)
    assert ring.read_slot_sequence(buffer, layout, index) == 0  # readers see it as being written
    ring.finish_slot(buffer, layout, index, meta)
    ring.write_latest(buffer, 5)
    assert ring.read_slot(buffer, layout, index) == meta and ring.read_latest(buffer) == 5
    ring.write_state(buffer, ring.STATE_CLOSED, 8)
    assert ring.read_state(buffer) == (ring.STATE_CLOSED, 8)


def _header(**changes) -> bytearray:
    layout = RingLayout(width=64, height=32, slots=2)
    buffer = bytearray(layout.size)
    ring.write_header(buffer, layout, fps=30.0, writer_pid=1)
    offsets = {"magic": (0, "8s"), "version": (8, "I"), "slots": (12, "I"), "zero": (28, "I"), "fps": (32, "d"),
               "state": (44, "I")}
    for key, value in changes.items():
        offset, fmt = offsets[key]
        struct.pack_into("<" + fmt, buffer, offset, value)
    return buffer


@pytest.mark.parametrize("changes, message", [
    ({"magic": b"NOTFRAME"}, "not a frame ring"),
    ({"version": 2}, "layout version 2"),
    ({"zero": 1}, "malformed frame ring header"),
    ({"state": 5}, "malformed frame ring header"),
    ({"fps": 0.0}, "malformed frame ring header"),
    ({"slots": 1}, "slots must be >= 2"),
    ({"slots": 3}, "its header describes"),  # a third slot would run past the buffer
])
def test_a_malformed_header_is_refused_with_its_reason(changes, message):
    with pytest.raises(ShmLayoutError, match=message):
        ring.read_header(_header(**changes))


def test_buffers_too_small_and_bad_values_are_refused():
    with pytest.raises(ShmLayoutError, match="cannot hold a frame ring"):
        ring.read_header(bytearray(10))
    layout = RingLayout(width=64, height=32)
    with pytest.raises(ShmLayoutError, match="smaller than the ring"):
        ring.write_header(bytearray(100), layout, fps=30.0, writer_pid=1)
    with pytest.raises(ShmLayoutError, match="fps must be > 0"):
        ring.write_header(bytearray(layout.size), layout, fps=0.0, writer_pid=1)
    with pytest.raises(ShmLayoutError, match="width must be a positive integer"):
        RingLayout(width=0, height=32)
    with pytest.raises(ShmLayoutError, match="unknown ring state"):
        ring.write_state(bytearray(layout.size), 3, 1)
