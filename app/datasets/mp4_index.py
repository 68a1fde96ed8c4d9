"""What an MP4 file's own index says about its video track, read from the box tree without touching
the media data: how many samples (frames) it has and whether every one is a sync sample (keyframe).

The sample table of an MP4 (ISO/IEC 14496-12, ``moov/trak/mdia/minf/stbl``) lists the sync samples
in ``stss``; a track without ``stss`` has only sync samples. So whether a whole video is all-intra is
a matter of a few boxes instead of demuxing every packet. Anything this reader does not follow (a
fragmented MP4, whose samples live in ``moof`` boxes; an unreadable or truncated box tree; another
container) gives None, and callers read the packets instead.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

# A moov box larger than this is not one this product writes (a 5-minute episode's is about 40 kB).
_MAX_MOOV_BYTES = 64 << 20


@dataclass(frozen=True)
class VideoTrackIndex:
    samples: int  # frames of the first video track
    sync_samples: int  # of them, keyframes

    @property
    def all_intra(self) -> bool:
        return self.samples > 0 and self.sync_samples == self.samples


def _box_header(header: bytes, offset: int, end: int) -> tuple[bytes, int, int]:
    """(type, header size, box size) of the box whose first bytes (up to 16) are `header`, at `offset`
    in a parent (or file) ending at `end`; ValueError when the box does not fit."""
    if len(header) < 8:
        raise ValueError(f"truncated box header at {offset}")
    size, kind = struct.unpack_from(">I4s", header)
    header_size = 8
    if size == 1:
        if len(header) < 16:
            raise ValueError(f"truncated box header at {offset}")
        (size,) = struct.unpack_from(">Q", header, 8)
        header_size = 16
    elif size == 0:
        size = end - offset  # to the end of its parent
    if size < header_size or offset + size > end:
        raise ValueError(f"box {kind!r} at {offset} overruns its parent")
    return kind, header_size, size


def _boxes(data: bytes, start: int = 0, end: int | None = None):
    """(type, payload start, payload end) of the boxes laid end to end in data[start:end]."""
    end = len(data) if end is None else end
    offset = start
    while offset + 8 <= end:
        kind, header_size, size = _box_header(data[offset:offset + 16], offset, end)
        yield kind, offset + header_size, offset + size
        offset += size


def _child(data: bytes, start: int, end: int, kind: bytes) -> tuple[int, int] | None:
    for child_kind, child_start, child_end in _boxes(data, start, end):
        if child_kind == kind:
            return child_start, child_end
    return None


def _read_moov(path: Path) -> bytes | None:
    """The payload of the file's top-level moov box (None when there is none). The top-level boxes
    are stepped over by their headers: the media data (mdat) is never read."""
    with open(path, "rb") as f:
        file_size = f.seek(0, 2)
        offset = 0
        while offset + 8 <= file_size:
            f.seek(offset)
            kind, header_size, size = _box_header(f.read(16), offset, file_size)
            if kind == b"moov":
                if size > _MAX_MOOV_BYTES:
                    return None
                f.seek(offset + header_size)
                payload = f.read(size - header_size)
                return payload if len(payload) == size - header_size else None
            if kind == b"moof":
                return None  # fragmented: the sample tables are not all in moov
            offset += size
    return None


def video_track_index(path: str | Path) -> VideoTrackIndex | None:
    """Sample and sync-sample counts of the first video track of the MP4 at `path`, from its index;
    None when the file is not an MP4 this reader follows (callers then read the packets)."""
    try:
        moov = _read_moov(Path(path))
        if moov is None or _child(moov, 0, len(moov), b"mvex") is not None:  # mvex: fragments follow
            return None
        for kind, start, end in _boxes(moov):
            if kind != b"trak":
                continue
            mdia = _child(moov, start, end, b"mdia")
            if mdia is None:
                continue
            hdlr = _child(moov, *mdia, b"hdlr")
            # hdlr: version+flags (4), pre_defined (4), handler_type (4)
            if hdlr is None or moov[hdlr[0] + 8:hdlr[0] + 12] != b"vide":
                continue
            minf = _child(moov, *mdia, b"minf")
            stbl = _child(moov, *minf, b"stbl") if minf is not None else None
            stsz = _child(moov, *stbl, b"stsz") if stbl is not None else None
            if stsz is None:
                return None
            # stsz: version+flags (4), sample_size (4), sample_count (4)
            (samples,) = struct.unpack_from(">I", moov, stsz[0] + 8)
            stss = _child(moov, *stbl, b"stss")
            if stss is None:
                return VideoTrackIndex(samples, samples)  # no stss: every sample is a sync sample
            # stss: version+flags (4), entry_count (4), one sample number per sync sample
            (sync,) = struct.unpack_from(">I", moov, stss[0] + 4)
            return VideoTrackIndex(samples, min(sync, samples))
        return None
    except (OSError, ValueError, struct.error):
        return None
