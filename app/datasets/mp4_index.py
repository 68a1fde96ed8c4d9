"""What an MP4 file's own index says about its video track, read from the box tree without touching
the media data: how many samples (frames) it has and whether every one is a sync sample (keyframe).

The sample table of an MP4 (ISO/IEC 14496-12, ``moov/trak/mdia/minf/stbl``) lists the sync samples
in ``stss``; a track without ``stss`` has only sync samples. So whether a whole video is all-intra is
a matter of a few boxes instead of demuxing every packet. Anything this reader does not follow (a
fragmented MP4, whose samples live in ``moof`` boxes; an unreadable or truncated box tree; another
container) gives None, and callers read the packets instead.

:func:`video_sample_table` reads the rest of the sample table too: where each sample's bytes are
(``stsz`` sizes, ``stco``/``co64`` chunk offsets, ``stsc`` samples per chunk) and its timing
(``stts`` durations, ``ctts`` composition offsets), so that an all-intra video's frames can be
copied by reading their bytes, without a demuxer.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np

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


@dataclass(frozen=True)
class SampleTable:
    """Where the samples of a video track are in the file, and their timing in track time units."""

    offsets: np.ndarray  # int64, byte offset of each sample in the file
    sizes: np.ndarray  # int64, bytes of each sample
    durations: np.ndarray  # int64, each sample's duration (stts)
    composition_offsets: np.ndarray  # int64, presentation minus decoding time of each sample (ctts; zeros without)
    sync_samples: int
    timescale: int  # track time units per second (mdhd)

    @property
    def samples(self) -> int:
        return len(self.sizes)

    @property
    def all_intra(self) -> bool:
        return self.samples > 0 and self.sync_samples == self.samples


def _full_box_entries(moov: bytes, box: tuple[int, int], fmt: str, fields: int) -> np.ndarray:
    """The entry table of a full box laid out as version+flags (4), entry count (4), entries of
    `fields` big-endian values of `fmt` ('u4', 'i4' or 'u8'): entries x fields, int64."""
    (count,) = struct.unpack_from(">I", moov, box[0] + 4)
    itemsize = int(fmt[1])
    start, end = box[0] + 8, box[0] + 8 + count * fields * itemsize
    if end > box[1]:
        raise ValueError("box entries overrun the box")
    return np.frombuffer(moov, dtype=">" + fmt, count=count * fields, offset=start).astype(np.int64).reshape(count, fields)


def _runs(counts_values: np.ndarray, total: int) -> np.ndarray:
    """Run-length (count, value) entries (stts, ctts) expanded to one value per sample."""
    values = np.repeat(counts_values[:, 1], counts_values[:, 0])
    if len(values) != total:
        raise ValueError(f"runs cover {len(values)} samples, the track has {total}")
    return values


def _video_stbl(moov: bytes) -> tuple[tuple[int, int], tuple[int, int]] | None:
    """(mdhd, stbl) payload spans of the first video track."""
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
        mdhd = _child(moov, *mdia, b"mdhd")
        minf = _child(moov, *mdia, b"minf")
        stbl = _child(moov, *minf, b"stbl") if minf is not None else None
        if mdhd is None or stbl is None:
            return None
        return mdhd, stbl
    return None


def _sample_counts(moov: bytes, stbl: tuple[int, int]) -> tuple[int, int] | None:
    stsz = _child(moov, *stbl, b"stsz")
    if stsz is None:
        return None
    # stsz: version+flags (4), sample_size (4), sample_count (4)
    (samples,) = struct.unpack_from(">I", moov, stsz[0] + 8)
    stss = _child(moov, *stbl, b"stss")
    if stss is None:
        return samples, samples  # no stss: every sample is a sync sample
    # stss: version+flags (4), entry_count (4), one sample number per sync sample
    (sync,) = struct.unpack_from(">I", moov, stss[0] + 4)
    return samples, min(sync, samples)


def _moov_without_fragments(path: Path) -> bytes | None:
    moov = _read_moov(Path(path))
    if moov is None or _child(moov, 0, len(moov), b"mvex") is not None:  # mvex: fragments follow
        return None
    return moov


def video_track_index(path: str | Path) -> VideoTrackIndex | None:
    """Sample and sync-sample counts of the first video track of the MP4 at `path`, from its index;
    None when the file is not an MP4 this reader follows (callers then read the packets)."""
    try:
        moov = _moov_without_fragments(Path(path))
        found = _video_stbl(moov) if moov is not None else None
        counts = _sample_counts(moov, found[1]) if found is not None else None
        return VideoTrackIndex(*counts) if counts is not None else None
    except (OSError, ValueError, struct.error):
        return None


def video_sample_table(path: str | Path) -> SampleTable | None:
    """The sample table of the first video track of the MP4 at `path`; None when the file is not an
    MP4 this reader follows or its table does not add up (a sample past the end of the file, runs
    that do not cover every sample)."""
    try:
        path = Path(path)
        moov = _moov_without_fragments(path)
        found = _video_stbl(moov) if moov is not None else None
        if found is None:
            return None
        mdhd, stbl = found
        counts = _sample_counts(moov, stbl)
        if counts is None:
            return None
        samples, sync = counts
        # mdhd: version+flags (4), then creation and modification times (4 or 8 each), timescale (4)
        timescale_at = mdhd[0] + (20 if moov[mdhd[0]] == 1 else 12)
        (timescale,) = struct.unpack_from(">I", moov, timescale_at)
        stsz = _child(moov, *stbl, b"stsz")
        (uniform_size,) = struct.unpack_from(">I", moov, stsz[0] + 4)
        if uniform_size:
            sizes = np.full(samples, uniform_size, dtype=np.int64)
        else:
            if stsz[0] + 12 + 4 * samples > stsz[1]:
                return None
            sizes = np.frombuffer(moov, dtype=">u4", count=samples, offset=stsz[0] + 12).astype(np.int64)
        stco, co64 = _child(moov, *stbl, b"stco"), _child(moov, *stbl, b"co64")
        if (stco is None) == (co64 is None):
            return None
        chunk_offsets = _full_box_entries(moov, stco or co64, "u4" if stco else "u8", 1)[:, 0]
        stsc = _child(moov, *stbl, b"stsc")
        stts = _child(moov, *stbl, b"stts")
        if stsc is None or stts is None:
            return None
        # stsc: runs of chunks (first chunk, 1-based; samples per chunk; description index)
        runs = _full_box_entries(moov, stsc, "u4", 3)
        if len(runs) == 0 or runs[0, 0] != 1 or np.any(np.diff(runs[:, 0]) <= 0):
            return None
        run_ends = np.append(runs[1:, 0], len(chunk_offsets) + 1)
        per_chunk = np.repeat(runs[:, 1], run_ends - runs[:, 0])
        if len(per_chunk) != len(chunk_offsets) or per_chunk.sum() != samples:
            return None
        chunk_of_sample = np.repeat(np.arange(len(chunk_offsets)), per_chunk)
        first_in_chunk = np.cumsum(per_chunk) - per_chunk
        before = np.cumsum(sizes) - sizes  # bytes of the samples before each one
        offsets = chunk_offsets[chunk_of_sample] + before - before[first_in_chunk][chunk_of_sample]
        if samples and (offsets.min() < 0 or (offsets + sizes).max() > path.stat().st_size):
            return None
        durations = _runs(_full_box_entries(moov, stts, "u4", 2), samples)
        ctts = _child(moov, *stbl, b"ctts")
        # ctts version 1 offsets are signed
        composition = (_runs(_full_box_entries(moov, ctts, "i4" if moov[ctts[0]] == 1 else "u4", 2), samples)
                       if ctts is not None else np.zeros(samples, dtype=np.int64))
        return SampleTable(offsets, sizes, durations, composition, sync, timescale)
    except (OSError, ValueError, struct.error):
        return None
