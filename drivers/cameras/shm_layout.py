"""Layout of a camera's frame ring in shared memory: the pure codec (offsets, pack/unpack on a
buffer; no shared memory or clock here).

    header (128 bytes)
      0   8s   magic b"ISRFRAME"
      8   u32  layout version (1)
      12  u32  slot count
      16  u32  width (px)     20  u32  height (px)     24  u32  channels     28  u32  zero
      32  f64  frame rate the writer delivers (frames/s)
      40  u32  writer's process id
      44  u32  state: 0 streaming, 1 closed (the camera is unplugged)
      48  u64  generation: +1 at every (re)open, so a reader knows its stream ended in between
      56  u64  sequence number of the newest complete frame (0: none yet; counts from 1)
    slot i at 128 + i * slot_stride
      0   u64  sequence number of the frame in the slot (0 while it is being written)
      8   u64  the camera's own frame number (a gap means frames were lost)
      16  i64  capture time, CLOCK_MONOTONIC ns     24  i64  time it was published, CLOCK_MONOTONIC ns
      64  ...  pixels, height x width x channels uint8, row-major

A writer marks a slot as being written (sequence 0), fills it, sets its sequence, then the
header's newest sequence. A reader copies the newest slot and reads its sequence again: if it
changed, the writer came round to that slot during the copy and the copy is thrown away.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

MAGIC = b"ISRFRAME"
VERSION = 1
HEADER_SIZE = 128
SLOT_HEADER_SIZE = 64
_ALIGN = 64

STATE_STREAMING = 0
STATE_CLOSED = 1

_HEADER = struct.Struct("<8sIIIIIIdIIQQ")
_GENERATION = struct.Struct("<Q")
_STATE = struct.Struct("<I")
_SLOT = struct.Struct("<QQqq")
_U64 = struct.Struct("<Q")
_OFFSET_STATE = 44
_OFFSET_GENERATION = 48
_OFFSET_LATEST = 56


class ShmLayoutError(ValueError):
    """A buffer that does not hold a frame ring of this layout (or not the expected one)."""


@dataclass(frozen=True)
class RingLayout:
    width: int
    height: int
    channels: int = 3
    slots: int = 4

    def __post_init__(self) -> None:
        for key in ("width", "height", "channels", "slots"):
            value = getattr(self, key)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ShmLayoutError(f"{key} must be a positive integer, got {value!r}")
        if self.slots < 2:
            raise ShmLayoutError(f"slots must be >= 2 (one being written, one being read), got {self.slots}")

    @property
    def frame_bytes(self) -> int:
        return self.width * self.height * self.channels

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        return (self.height, self.width, self.channels)

    @property
    def slot_stride(self) -> int:
        raw = SLOT_HEADER_SIZE + self.frame_bytes
        return (raw + _ALIGN - 1) // _ALIGN * _ALIGN

    @property
    def size(self) -> int:
        return HEADER_SIZE + self.slots * self.slot_stride

    def slot_offset(self, index: int) -> int:
        return HEADER_SIZE + (index % self.slots) * self.slot_stride

    def pixel_offset(self, index: int) -> int:
        return self.slot_offset(index) + SLOT_HEADER_SIZE

    def slot_of(self, sequence: int) -> int:
        """The slot holding frame ``sequence`` (>= 1)."""
        return (sequence - 1) % self.slots


@dataclass(frozen=True)
class RingHeader:
    layout: RingLayout
    fps: float
    writer_pid: int
    state: int
    generation: int
    latest: int


@dataclass(frozen=True)
class SlotMeta:
    sequence: int
    frame_number: int
    capture_ns: int
    publish_ns: int


def write_header(buffer, layout: RingLayout, *, fps: float, writer_pid: int, generation: int = 1) -> None:
    """A fresh ring: no frame yet, streaming, every slot empty."""
    if len(buffer) < layout.size:
        raise ShmLayoutError(f"buffer of {len(buffer)} bytes is smaller than the ring ({layout.size} bytes)")
    if not fps > 0:
        raise ShmLayoutError(f"fps must be > 0, got {fps!r}")
    _HEADER.pack_into(buffer, 0, MAGIC, VERSION, layout.slots, layout.width, layout.height, layout.channels, 0,
                      float(fps), int(writer_pid), STATE_STREAMING, int(generation), 0)
    for index in range(layout.slots):
        _SLOT.pack_into(buffer, layout.slot_offset(index), 0, 0, 0, 0)


def read_header(buffer) -> RingHeader:
    if len(buffer) < HEADER_SIZE:
        raise ShmLayoutError(f"{len(buffer)} bytes cannot hold a frame ring (its header alone is {HEADER_SIZE})")
    (magic, version, slots, width, height, channels, zero, fps, pid, state, generation,
     latest) = _HEADER.unpack_from(buffer, 0)
    if magic != MAGIC:
        raise ShmLayoutError(f"not a frame ring: starts with {magic!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise ShmLayoutError(f"frame ring layout version {version}, this reader knows {VERSION}")
    if zero != 0 or state not in (STATE_STREAMING, STATE_CLOSED) or not fps > 0:
        raise ShmLayoutError("malformed frame ring header (reserved field, state or fps)")
    try:
        layout = RingLayout(width=width, height=height, channels=channels, slots=slots)
    except ShmLayoutError as exc:
        raise ShmLayoutError(f"malformed frame ring header: {exc}") from None
    if len(buffer) < layout.size:
        raise ShmLayoutError(f"frame ring of {len(buffer)} bytes, its header describes {layout.size}")
    return RingHeader(layout=layout, fps=fps, writer_pid=pid, state=state, generation=generation, latest=latest)


def read_latest(buffer) -> int:
    return _U64.unpack_from(buffer, _OFFSET_LATEST)[0]


def write_latest(buffer, sequence: int) -> None:
    _U64.pack_into(buffer, _OFFSET_LATEST, sequence)


def read_state(buffer) -> tuple[int, int]:
    """(state, generation)."""
    return _STATE.unpack_from(buffer, _OFFSET_STATE)[0], _GENERATION.unpack_from(buffer, _OFFSET_GENERATION)[0]


def write_state(buffer, state: int, generation: int) -> None:
    if state not in (STATE_STREAMING, STATE_CLOSED):
        raise ShmLayoutError(f"unknown ring state {state!r}")
    _GENERATION.pack_into(buffer, _OFFSET_GENERATION, generation)
    _STATE.pack_into(buffer, _OFFSET_STATE, state)


def begin_slot(buffer, layout: RingLayout, index: int) -> None:
    """Marks a slot as being written (readers of it throw their copy away)."""
    _U64.pack_into(buffer, layout.slot_offset(index), 0)


def finish_slot(buffer, layout: RingLayout, index: int, meta: SlotMeta) -> None:
    """Writes the slot's metadata; its sequence last, once the pixels are in place."""
    offset = layout.slot_offset(index)
    _SLOT.pack_into(buffer, offset, 0, meta.frame_number, meta.capture_ns, meta.publish_ns)
    _U64.pack_into(buffer, offset, meta.sequence)


def read_slot(buffer, layout: RingLayout, index: int) -> SlotMeta:
    return SlotMeta(*_SLOT.unpack_from(buffer, layout.slot_offset(index)))


def read_slot_sequence(buffer, layout: RingLayout, index: int) -> int:
    return _U64.unpack_from(buffer, layout.slot_offset(index))[0]
