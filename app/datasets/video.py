"""Episode videos at the level of compressed packets (PyAV only): copying kept frames without decoding.

In an all-intra video (every frame a keyframe, as the recorder writes with ``gop = 1``) each frame is
one self-contained packet, so a subset of the frames is made by copying their packets in order with
new timestamps: no decoding, no second lossy generation, pixels identical to the source's.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Collection, Iterator, Sequence
from fractions import Fraction
from pathlib import Path

import av
import numpy as np

from app.datasets.errors import DatasetError, DatasetIntegrityError
from app.datasets.mp4_index import video_sample_table, video_track_index


class NotAllIntraError(DatasetError):
    """A video window holds a frame that is not a keyframe (or frames out of order), so its frames
    cannot be copied packet by packet; they must be decoded and encoded again."""


def _window_packets(container, stream, from_s: float, to_s: float, fps: float) -> Iterator[av.Packet]:
    """The packets of `stream` whose presentation time lies in [from_s, to_s), in file order.

    Half a frame of slack absorbs rounding of the window ends (as count_video_frames).
    """
    half = 0.5 / fps
    seconds_per_tick = float(stream.time_base)  # a float: Fraction arithmetic per packet costs more than the copy
    # Lands on the keyframe at or before the window (in an all-intra video: its first frame), wherever
    # the container was read to before.
    start = max(0, round(from_s / seconds_per_tick) - 1) if from_s > half else 0
    container.seek(start, stream=stream, backward=True)
    for packet in container.demux(stream):
        if packet.pts is None or packet.size == 0:
            continue
        t = packet.pts * seconds_per_tick
        if t < from_s - half:
            continue
        if t >= to_s - half:
            return
        yield packet


def whole_file_frames(stream, from_s: float, to_s: float, fps: float) -> int | None:
    """The frame count of the file's own index (an MP4's sample table) when the window [from_s, to_s)
    spans the whole file at a constant `fps` (every frame then lies in it); None when only the packets
    can tell."""
    frames, start, duration = stream.frames, stream.start_time, stream.duration
    if not frames or start is None or not duration:
        return None
    half = 0.5 / fps
    seconds_per_tick = float(stream.time_base)
    first_s, end_s = start * seconds_per_tick, (start + duration) * seconds_per_tick
    if abs(first_s - from_s) < half and abs(end_s - to_s) < half and abs(end_s - first_s - frames / fps) < half:
        return int(frames)
    return None


def _kept_packets_from_the_table(src: Path, stream, from_s: float, to_s: float, fps: float, keep: np.ndarray,
                                 window_frames: int) -> Iterator[av.Packet] | None:
    """The kept frames' packets read straight from the file's bytes, when its sample table vouches for
    the window: the window is the whole file, the table lists `window_frames` samples, every one a
    sync sample lasting one frame (1 / fps), each shown in decoding order (no composition offsets), so
    sample k is frame k. None when any of that does not hold (the packets are then demuxed in order)."""
    if len(keep) and (keep[0] < 0 or keep[-1] >= window_frames or np.any(np.diff(keep) <= 0)):
        return None  # not positions of the window in order: the in-order path tells what is wrong
    table = video_sample_table(src)
    if table is None or not table.all_intra or table.samples != window_frames:
        return None
    if whole_file_frames(stream, from_s, to_s, fps) != window_frames:
        return None
    # The last sample's duration only ends the file, which whole_file_frames has checked.
    if np.any(table.durations[:-1] * fps != table.timescale) or np.any(table.composition_offsets):
        return None
    return _read_samples(src, table.offsets[keep], table.sizes[keep])


def _read_samples(src: Path, offsets: np.ndarray, sizes: np.ndarray) -> Iterator[av.Packet]:
    with open(src, "rb", buffering=0) as f:
        fd = f.fileno()
        for offset, size in zip(offsets.tolist(), sizes.tolist(), strict=True):
            data = os.pread(fd, size, offset)
            if len(data) != size:
                raise DatasetIntegrityError(f"{src}: the sample at byte {offset} is cut short")
            packet = av.Packet(data)
            packet.is_keyframe = True  # the table lists it as a sync sample
            yield packet


def _kept_packets_in_order(src: Path, container, stream, from_s: float, to_s: float, fps: float,
                           keep: np.ndarray, window_frames: int) -> Iterator[av.Packet]:
    """The kept frames' packets, found by reading every packet of the window in order and checking
    that each is a keyframe; DatasetIntegrityError at the end when the window holds other than
    `window_frames` frames."""
    position = kept = 0
    previous_pts = None
    for packet in _window_packets(container, stream, from_s, to_s, fps):
        if not packet.is_keyframe:
            raise NotAllIntraError(f"frame {position} of the episode in {src.name} (from {from_s:.3f} s) is not "
                                   "a keyframe: the video is not all-intra")
        if previous_pts is not None and packet.pts <= previous_pts:
            raise NotAllIntraError(f"{src.name}: frame {position} of the window is stored out of order")
        previous_pts = packet.pts
        if kept < len(keep) and keep[kept] == position:
            yield packet
            kept += 1
        position += 1
    if position != window_frames:
        raise DatasetIntegrityError(f"{src}: the window [{from_s:.3f}, {to_s:.3f}) s holds {position} frames, "
                                    f"the episode has {window_frames} rows")


def copy_frame_packets(src: Path, from_s: float, to_s: float, fps: int, keep: np.ndarray, dst: Path, *,
                       window_frames: int, decode: Collection[int] = (),
                       on_frame: Callable[[np.ndarray], None] | None = None) -> int:
    """Write frames `keep` (sorted positions in the window [from_s, to_s) of the video `src`) to the new
    video `dst`, each frame's compressed packet copied byte for byte, kept frame j at j / fps.

    The copy takes the source stream's codec parameters (extradata, size, pixel format, colour), so
    decoders read it as they read the source. Returns the number of packets written. Raises
    NotAllIntraError when a frame of the window is not a keyframe (nothing usable is left at `dst`),
    DatasetIntegrityError when the window holds other than `window_frames` frames. When the window is
    a whole MP4 whose sample table lists every frame as a keyframe (each episode's own file, recorded
    all-intra), only the kept frames' bytes are read, at the places the table gives; otherwise every
    packet of the window is demuxed.

    `decode`: frames of the copy (positions j, not source positions) decoded from their packets on
    the way, each passed to `on_frame` as RGB (H x W x 3 uint8), in order: the copy's image stats
    without reading the copy back. Intra frames decode on their own, so only those packets are decoded.
    """
    keep = np.asarray(keep, dtype=np.int64)
    decode = frozenset(int(j) for j in decode)
    if decode and on_frame is None:
        raise ValueError("decode needs on_frame")
    time_base = Fraction(1, int(fps))
    written = 0
    try:
        with av.open(str(src)) as source, av.open(str(dst), "w") as out:
            stream = source.streams.video[0]
            copy = out.add_stream_from_template(template=stream, opaque=True)
            copy.time_base = time_base
            if decode:
                # One frame at a time, each on its own: the decoder's slice threads only add overhead
                # (0.86 against 0.56 ms a 640x480 frame), and each camera has a thread of its own.
                stream.codec_context.thread_count = 1
            kept = _kept_packets_from_the_table(src, stream, from_s, to_s, fps, keep, window_frames)
            if kept is None:
                kept = _kept_packets_in_order(src, source, stream, from_s, to_s, fps, keep, window_frames)
            for packet in kept:
                if written in decode:
                    for frame in stream.decode(packet):
                        on_frame(frame.to_ndarray(format="rgb24"))
                packet.stream = copy
                packet.time_base = time_base
                packet.pts = packet.dts = written
                packet.duration = 1
                out.mux(packet)
                written += 1
            if decode:
                for frame in stream.decode(None):  # a decoder that holds frames back gives them now
                    on_frame(frame.to_ndarray(format="rgb24"))
    except BaseException:
        dst.unlink(missing_ok=True)
        raise
    return written


def frame_packet(path: Path, from_s: float, to_s: float, fps: float, position: int) -> bytes | None:
    """The compressed packet of frame `position` of the window [from_s, to_s) of `path` (None past its end)."""
    with av.open(str(path)) as container:
        for n, packet in enumerate(_window_packets(container, container.streams.video[0], from_s, to_s, fps)):
            if n == position:
                return bytes(packet)
    return None


def packet_count(path: Path) -> int:
    """Frames of the whole video `path`, without decoding: from an MP4's index, else its non-empty packets."""
    index = video_track_index(path)
    if index is not None:
        return index.samples
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return sum(1 for p in container.demux(stream) if p.pts is not None and p.size > 0)


def is_all_intra(path: Path) -> bool:
    """Every frame of the whole video `path` a keyframe: from an MP4's index, else from its packets."""
    index = video_track_index(path)
    if index is not None:
        return index.all_intra
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return all(p.is_keyframe for p in container.demux(stream) if p.pts is not None and p.size > 0)


def decode_frames_at(path: Path, positions: Sequence[int]) -> Iterator[np.ndarray]:
    """Frames number `positions` (in presentation order) of the whole video `path`, RGB uint8 H x W x 3,
    in order. In an all-intra video only those frames' packets are decoded; otherwise every frame up
    to the last one asked for."""
    wanted = {int(p) for p in positions}
    if not wanted:
        return
    last = max(wanted)
    all_intra = is_all_intra(path)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if not all_intra:
            for position, frame in enumerate(container.decode(stream)):
                if position in wanted:
                    yield frame.to_ndarray(format="rgb24")
                if position >= last:
                    return
            return
        # Intra frames decode on their own and in file order, so every frame out is a wanted one.
        position = 0
        for packet in container.demux(stream):
            if packet.pts is None or packet.size == 0:
                continue
            if position in wanted:
                for frame in stream.decode(packet):
                    yield frame.to_ndarray(format="rgb24")
            position += 1
            if position > last:
                break
        for frame in stream.decode(None):
            yield frame.to_ndarray(format="rgb24")
