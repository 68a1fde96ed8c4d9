"""The MP4 index reader: sample and keyframe counts of the video track from the box tree, checked
against what demuxing every packet finds, and None for files it does not follow."""

from __future__ import annotations

import av
import numpy as np
import pytest

from app.datasets.mp4_index import video_track_index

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


def test_files_it_does_not_follow_give_none(tmp_path):
    mkv = tmp_path / "v.mkv"
    write_video(mkv, 10, gop=1)
    assert video_track_index(mkv) is None
    fragmented = tmp_path / "fragmented.mp4"  # samples in moof boxes, not in moov's tables
    write_video(fragmented, 10, gop=1, container_options={"movflags": "frag_keyframe+empty_moov"})
    assert video_track_index(fragmented) is None
    whole = tmp_path / "whole.mp4"
    write_video(whole, 10, gop=1)
    cut = tmp_path / "cut.mp4"  # the moov box is at the end, so a cut file has none
    cut.write_bytes(whole.read_bytes()[: whole.stat().st_size - 100])
    assert video_track_index(cut) is None
    assert video_track_index(tmp_path / "missing.mp4") is None
    (tmp_path / "text.mp4").write_text("not a video")
    assert video_track_index(tmp_path / "text.mp4") is None
