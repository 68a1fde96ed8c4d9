"""The MP4 index reader: sample and keyframe counts of the video track from the box tree, checked
against what demuxing every packet finds, and None for files it does not follow."""

from __future__ import annotations

import av
import numpy as np
import pytest

from app.datasets.mp4_index import video_sample_table, video_track_index

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30


def write_video(path, frames: int, *, gop: int, container_options: dict | None = None) -> None:
    with av.open(str(path), "w", options=container_options or {}) as out:
        stream = out.add_stream("h264", FPS, options={"g": str(gop), "bf": "0"})
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(np.full((48, 64, 3), (7 * i) % 256, np.uint8), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())


def demuxed(path) -> tuple[int, int]:
    with av.open(str(path)) as container:
        packets = [p for p in container.demux(container.streams.video[0]) if p.size > 0]
        return len(packets), sum(p.is_keyframe for p in packets)


@pytest.mark.parametrize("gop", [1, 2, 10])
def test_the_index_counts_what_demuxing_finds(tmp_path, gop):
    path = tmp_path / "v.mp4"
    write_video(path, 25, gop=gop)
    index = video_track_index(path)
    assert (index.samples, index.sync_samples) == demuxed(path)
    assert index.samples == 25 and index.all_intra == (gop == 1)


@pytest.mark.parametrize("gop, frames", [(1, 25), (2, 25), (10, 25), (1, 700)])
def test_the_sample_table_places_and_times_every_packet_as_demuxing_finds_it(tmp_path, gop, frames):
    path = tmp_path / "v.mp4"
    write_video(path, frames, gop=gop)  # 700 frames: the muxer writes several chunks
    table = video_sample_table(path)
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        packets = [p for p in container.demux(stream) if p.size > 0]
        time_base = stream.time_base
    assert table.samples == len(packets) == frames
    assert table.all_intra == (gop == 1) and table.sync_samples == sum(p.is_keyframe for p in packets)
    assert table.offsets.tolist() == [p.pos for p in packets]
    assert table.sizes.tolist() == [p.size for p in packets]
    assert table.timescale == time_base.denominator and time_base.numerator == 1
    assert table.durations[:-1].tolist() == [p.duration for p in packets][:-1]
    assert not table.composition_offsets.any()
    data = path.read_bytes()
    assert [data[o:o + n] for o, n in zip(table.offsets, table.sizes)] == [bytes(p) for p in packets]


def test_files_it_does_not_follow_give_none(tmp_path):
    mkv = tmp_path / "v.mkv"
    write_video(mkv, 10, gop=1)
    assert video_track_index(mkv) is None
    fragmented = tmp_path / "fragmented.mp4"  # samples in moof boxes, not in moov's tables
    write_video(fragmented, 10, gop=1, container_options={"movflags": "frag_keyframe+empty_moov"})
    assert video_track_index(fragmented) is None and video_sample_table(fragmented) is None
    whole = tmp_path / "whole.mp4"
    write_video(whole, 10, gop=1)
    cut = tmp_path / "cut.mp4"  # the moov box is at the end, so a cut file has none
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size - 100])
    assert video_track_index(cut) is None and video_sample_table(cut) is None
    assert video_track_index(tmp_path / "missing.mp4") is None and video_sample_table(tmp_path / "missing.mp4") is None
    (tmp_path / "text.mp4").write_text("not a video")
    assert video_track_index(tmp_path / "text.mp4") is None and video_sample_table(tmp_path / "text.mp4") is None
    assert video_sample_table(mkv) is None


def test_a_sample_table_pointing_past_the_end_of_the_file_gives_none(tmp_path):
    whole = tmp_path / "whole.mp4"
    write_video(whole, 10, gop=1, container_options={"movflags": "faststart"})  # moov first, then the media
    assert video_sample_table(whole) is not None
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size - 100])  # its last sample is cut short
    assert video_track_index(cut) is not None  # the counts are still there
    assert video_sample_table(cut) is None
