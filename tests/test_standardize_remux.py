"""The standardized copy made by copying packets: from all-intra raw videos the kept frames' compressed
packets are copied unchanged (no decoding, no second lossy generation), LeRobot reads the copy frame
for frame with both of its video backends, and sources that are not all-intra are re-encoded."""

from __future__ import annotations

import os

import av
import numpy as np
import pytest

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from app.datasets.editing import stats_of_episodes  # noqa: E402
from app.datasets.errors import DatasetIntegrityError
from app.datasets.features import build_features
from app.datasets.layout import (
    committed_episodes,
    episode_row,
    iter_video_frames,
    read_info,
    video_file_path,
    video_window,
)
from app.datasets.reader import read_episode
from app.datasets.video import NotAllIntraError, copy_frame_packets
from app.datasets.writer import EpisodeDatasetWriter
from app.standardize.copy import complete_pending, read_isr_meta, standardize_episode
from app.standardize.selectors import every_nth_selector

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FPS = 30
H, W = 48, 64
LENGTH = 30
CAMERAS = ("observation.images.front", "observation.images.wrist")


def image(i: int, camera: int) -> np.ndarray:
    """A gradient that shifts with the frame, so every frame compresses to a packet of its own."""
    y, x = np.mgrid[0:H, 0:W]
    value = (x * 3 + y * 2 + 7 * i + 90 * camera) % 256
    return np.repeat(value[..., None], 3, axis=2).astype(np.uint8)


def make_frame(i: int, episode: int) -> dict:
    return {
        "observation.state": np.array([episode, i, 0, 0, 0, 0, 0.05], dtype=np.float32),
        "action": np.array([episode, -i, 0, 0, 0, 0, 0.05], dtype=np.float32),
        "observation.images.front": image(i, 0),
        "observation.images.wrist": image(i, 1),
        "observation.ee_pos": np.array([0.3, 0.01 * i, 0.2], dtype=np.float32),
        "capture_time_ns": np.full(4, 1_700_000_000_000_000_000 + i * 33_333_333, dtype=np.int64),
        "task": f"task {episode}",
    }


def write_raw(root, *, gops: tuple[int, ...]) -> None:
    """One episode per entry of `gops`, each written with that keyframe interval."""
    for gop in gops:
        writer = EpisodeDatasetWriter(root, fps=FPS, features=build_features(("front", "wrist"), H, W), gop=gop,
                                      preset="ultrafast", crf=23)
        index = writer.open()
        for i in range(LENGTH):
            writer.add_frame(make_frame(i, index))
        writer.save()


def window_packets(root, episode_index: int, key: str) -> list[bytes]:
    info, row = read_info(root), episode_row(root, episode_index)
    from_s, to_s = video_window(row, key)
    with av.open(str(video_file_path(root, info, row, key))) as container:
        stream = container.streams.video[0]
        packets = [p for p in container.demux(stream) if p.pts is not None and p.size > 0]
        return [bytes(p) for p in packets if from_s - 0.5 / FPS <= float(p.pts * stream.time_base) < to_s - 0.5 / FPS]


def window_frames(root, episode_index: int, key: str) -> list[np.ndarray]:
    info, row = read_info(root), episode_row(root, episode_index)
    return list(iter_video_frames(video_file_path(root, info, row, key), *video_window(row, key), FPS))


@pytest.fixture(scope="module")
def remuxed(tmp_path_factory):
    """An all-intra raw dataset of two episodes and its standardized copy (every third frame)."""
    base = tmp_path_factory.mktemp("remux")
    raw, isr = base / "raw", base / "isr"
    write_raw(raw, gops=(1, 1))
    results = complete_pending(raw, isr, every_nth_selector(3))
    return raw, isr, results


def test_every_kept_frame_is_the_raw_packet_of_its_source_frame(remuxed):
    raw, isr, results = remuxed
    assert [r.info["video"] for r in results] == ["remux", "remux"]
    for k in (0, 1):
        source = read_episode(isr, k).columns["source_frame_index"].astype(int).tolist()
        assert source == list(range(0, LENGTH, 3)) + [LENGTH - 1]
        for key in CAMERAS:
            raw_packets, copy_packets = window_packets(raw, k, key), window_packets(isr, k, key)
            assert len(raw_packets) == LENGTH and len(copy_packets) == len(source)
            assert all(copy_packets[j] == raw_packets[s] for j, s in enumerate(source)), key
            raw_frames, copy_frames = window_frames(raw, k, key), window_frames(isr, k, key)
            assert all(np.array_equal(copy_frames[j], raw_frames[s]) for j, s in enumerate(source)), key


def test_the_copy_is_a_lerobot_dataset_with_its_videos_described(remuxed):
    _, isr, _ = remuxed
    info = read_info(isr)
    front = info["features"]["observation.images.front"]["info"]
    assert front["video.codec"] == "h264" and front["video.g"] == 1 and front["video.fps"] == FPS
    rows = committed_episodes(isr)
    assert [r["length"] for r in rows] == [11, 11] and info["total_frames"] == 22
    for row in rows:
        for key in CAMERAS:  # each episode its own file, the window from 0 at frame i = i / fps
            assert video_window(row, key) == pytest.approx((0.0, 11 / FPS))
    meta = read_isr_meta(isr)
    assert [meta["episodes"][k]["video"] for k in ("0", "1")] == ["remux", "remux"]
    assert not any("video_reason" in e for e in meta["episodes"].values())
    # Image stats of the copy from lerobot's sample of its frames, counted as all of them.
    stats = stats_of_episodes(isr, rows)[0]["observation.images.front"]
    kept = np.stack([image(i, 0) for i in read_episode(isr, 0).columns["source_frame_index"].astype(int)])
    np.testing.assert_allclose(stats["mean"].reshape(-1), kept.mean(axis=(0, 1, 2)) / 255, atol=0.02)
    assert stats["count"].tolist() == [11 * H * W]
    assert not [p for p in isr.iterdir() if p.name.startswith("tmp")]


@pytest.mark.parametrize("backend", ["pyav", "torchcodec"])
def test_lerobot_reads_the_copy_frame_exact_by_timestamp(remuxed, backend, monkeypatch):
    opened = []
    if backend == "torchcodec":
        try:
            import torchcodec.decoders
        except (ImportError, OSError, RuntimeError) as exc:
            pytest.fail(f"torchcodec cannot load ({exc}); it needs FFmpeg's shared libraries: on Debian "
                        "`apt-get install libavdevice59` (make test installs them)")

        class CountingDecoder(torchcodec.decoders.VideoDecoder):  # proves torchcodec did the decoding
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                opened.append(self.metadata)

        monkeypatch.setattr(torchcodec.decoders, "VideoDecoder", CountingDecoder)
    from lerobot.datasets import LeRobotDataset

    raw, isr, _ = remuxed
    deltas = [-2 / FPS, -1 / FPS, 0.0]
    ds = LeRobotDataset("local/isr", root=isr, video_backend=backend, return_uint8=True,
                        delta_timestamps={key: deltas for key in CAMERAS})
    assert len(ds) == 22
    decoded = {(k, key): window_frames(raw, k, key) for k in (0, 1) for key in CAMERAS}
    for index in range(len(ds)):
        item = ds[index]
        k, j = int(item["episode_index"]), int(item["frame_index"])
        source = read_episode(isr, k).columns["source_frame_index"].astype(int)
        for key in CAMERAS:
            frames = item[key]
            assert frames.shape == (3, 3, H, W) and frames.dtype.is_floating_point is False
            for d, frame in zip((-2, -1, 0), frames, strict=True):
                expected = decoded[(k, key)][source[max(0, j + d)]]  # padded with the first frame
                assert np.array_equal(frame.permute(1, 2, 0).numpy(), expected), (backend, index, key, d)
    if backend == "torchcodec":
        assert len(opened) == 4  # both cameras' files of both episodes
        assert all(m.average_fps == FPS and m.num_frames == 11 for m in opened)


def test_a_gop_2_source_is_re_encoded_and_the_reason_recorded(tmp_path):
    raw, isr = tmp_path / "raw", tmp_path / "isr"
    write_raw(raw, gops=(2,))
    result = standardize_episode(raw, isr, 0, every_nth_selector(3))
    entry = read_isr_meta(isr)["episodes"]["0"]
    assert result.info["video"] == entry["video"] == "reencode"
    assert entry["video_reason"].startswith("observation.images.front: frame 1 of the episode")
    assert "not all-intra" in entry["video_reason"]
    source = read_episode(isr, 0).columns["source_frame_index"].astype(int)
    raw_frames, copy_frames = window_frames(raw, 0, CAMERAS[0]), window_frames(isr, 0, CAMERAS[0])
    assert len(copy_frames) == len(source) == 11
    # A second lossy generation: close to the raw frames, not identical packets.
    assert max(np.abs(c.astype(int) - raw_frames[s].astype(int)).mean() for c, s in zip(copy_frames, source)) < 6
    assert read_info(isr)["features"][CAMERAS[0]]["info"]["video.g"] == 2


def test_each_episode_gets_the_method_its_source_allows(tmp_path):
    raw, isr = tmp_path / "raw", tmp_path / "isr"
    write_raw(raw, gops=(2, 1, 2))  # an older recording resumed with all-intra video, and back
    results = complete_pending(raw, isr, every_nth_selector(4))
    assert [r.info["video"] for r in results] == ["reencode", "remux", "reencode"]
    assert [e["video"] for e in read_isr_meta(isr)["episodes"].values()] == ["reencode", "remux", "reencode"]
    source = read_episode(isr, 1).columns["source_frame_index"].astype(int)
    assert window_packets(isr, 1, CAMERAS[1]) == [window_packets(raw, 1, CAMERAS[1])[s] for s in source]
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/isr", root=isr, video_backend="pyav")
    assert ds.num_episodes == 3 and ds[len(ds) - 1]["observation.images.wrist"].shape == (3, H, W)


def test_re_encoding_can_be_asked_for(tmp_path):
    raw, isr = tmp_path / "raw", tmp_path / "isr"
    write_raw(raw, gops=(1,))
    result = standardize_episode(raw, isr, 0, every_nth_selector(3), video="reencode")
    assert result.info["video"] == "reencode" and result.info["video_reason"] == "re-encoding was asked for"
    with pytest.raises(ValueError, match="video must be one of auto, reencode"):
        standardize_episode(raw, tmp_path / "other", 0, every_nth_selector(3), video="copy")


def test_frames_decoded_on_the_way_are_the_copys_frames_at_those_positions(remuxed, tmp_path):
    raw, _, _ = remuxed
    info, row = read_info(raw), episode_row(raw, 0)
    key = CAMERAS[1]
    keep, dst, decoded = np.arange(0, LENGTH, 3), tmp_path / "copy.mp4", []
    copy_frame_packets(video_file_path(raw, info, row, key), *video_window(row, key), FPS, keep, dst,
                       window_frames=LENGTH, decode=[0, 4, 9], on_frame=decoded.append)
    copied = list(iter_video_frames(dst, 0.0, len(keep) / FPS, FPS))
    assert len(decoded) == 3
    assert all(np.array_equal(frame, copied[j]) for frame, j in zip(decoded, (0, 4, 9)))
    with pytest.raises(ValueError, match="decode needs on_frame"):
        copy_frame_packets(video_file_path(raw, info, row, key), *video_window(row, key), FPS, keep,
                           tmp_path / "other.mp4", window_frames=LENGTH, decode=[0])


def test_a_remuxed_episodes_image_stats_are_those_of_lerobots_sample_of_the_copys_frames(tmp_path):
    from app.datasets import lerobot_api
    from app.datasets.video import decode_frames_at

    raw, isr = tmp_path / "raw", tmp_path / "isr"
    writer = EpisodeDatasetWriter(raw, fps=FPS, features=build_features(("front", "wrist"), H, W), gop=1,
                                  preset="ultrafast", crf=23)
    writer.open()
    for i in range(300):
        writer.add_frame(make_frame(i, 0))
    writer.save()
    [result] = complete_pending(raw, isr, every_nth_selector(2))
    kept = result.kept
    sample = lerobot_api.stats_sample_positions(kept)
    assert result.info["video"] == "remux" and 100 <= len(sample) < kept  # a sample, not every frame
    rows = committed_episodes(isr)
    stored = stats_of_episodes(isr, rows)[0]
    for key in CAMERAS:
        path = video_file_path(isr, read_info(isr), rows[0], key)
        expected = lerobot_api.image_stats(decode_frames_at(path, sample), kept)
        for name in ("mean", "std", "min", "max"):
            np.testing.assert_allclose(stored[key][name].reshape(-1), expected[name] / 255, rtol=1e-5, err_msg=name)
        assert stored[key]["count"].tolist() == expected["count"].tolist() == [kept * H * W]


# ── the checks at the copy ─────────────────────────────────────────────────────────────


def test_a_window_with_another_frame_count_is_an_error_and_leaves_no_file(remuxed, tmp_path):
    raw, _, _ = remuxed
    info, row = read_info(raw), episode_row(raw, 0)
    src = video_file_path(raw, info, row, CAMERAS[0])
    dst = tmp_path / "copy.mp4"
    with pytest.raises(DatasetIntegrityError, match="holds 30 frames, the episode has 31 rows"):
        copy_frame_packets(src, *video_window(row, CAMERAS[0]), FPS, np.arange(0, 30, 3), dst, window_frames=31)
    assert not dst.exists()
    assert copy_frame_packets(src, *video_window(row, CAMERAS[0]), FPS, np.arange(0, 30, 3), dst,
                              window_frames=30) == 10


def test_a_gop_2_window_is_refused_packet_by_packet(tmp_path):
    write_raw(tmp_path / "raw", gops=(2,))
    info, row = read_info(tmp_path / "raw"), episode_row(tmp_path / "raw", 0)
    src = video_file_path(tmp_path / "raw", info, row, CAMERAS[0])
    with pytest.raises(NotAllIntraError, match="frame 1 of the episode"):
        copy_frame_packets(src, *video_window(row, CAMERAS[0]), FPS, np.array([0, 2]), tmp_path / "c.mp4",
                           window_frames=LENGTH)
    assert not (tmp_path / "c.mp4").exists()


def test_an_episodes_own_all_intra_file_is_copied_from_the_kept_frames_bytes(remuxed, tmp_path, monkeypatch):
    """The file's sample table vouches for the window (every frame a keyframe lasting one frame, the
    frame count), so only the kept frames' bytes are read, and no packet is demuxed."""
    import app.datasets.video as video

    raw, _, _ = remuxed
    info, row = read_info(raw), episode_row(raw, 0)
    key = CAMERAS[0]

    def read_in_order(*args, **kwargs):
        raise AssertionError("every packet of the window was read")

    monkeypatch.setattr(video, "_kept_packets_in_order", read_in_order)
    keep, dst = np.array([0, 1, 7, 20, 29]), tmp_path / "copy.mp4"
    assert copy_frame_packets(video_file_path(raw, info, row, key), *video_window(row, key), FPS, keep, dst,
                              window_frames=LENGTH) == len(keep)
    raw_packets = window_packets(raw, 0, key)
    with av.open(str(dst)) as container:
        copied = [bytes(p) for p in container.demux(container.streams.video[0]) if p.size > 0]
    assert copied == [raw_packets[k] for k in keep]


def test_a_frame_away_from_its_time_sends_the_copy_back_to_reading_every_packet(tmp_path):
    """A whole all-intra file whose frame 20 is stored two thirds of a frame late: its sample table
    cannot vouch for frame k being sample k, so the packets are read in order from the start, and the
    copy is still each kept frame's own packet."""
    from fractions import Fraction

    src = tmp_path / "late_frame.mp4"
    with av.open(str(src), "w") as out:
        stream = out.add_stream("h264", FPS, options={"g": "1"})
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        stream.codec_context.time_base = Fraction(1, 3 * FPS)
        for i in range(LENGTH):
            frame = av.VideoFrame.from_ndarray(image(i, 0), format="rgb24")
            frame.pts, frame.time_base = 3 * i + (2 if i == 20 else 0), Fraction(1, 3 * FPS)
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    keep = np.array([3, 20, 25])
    dst = tmp_path / "copy.mp4"
    assert copy_frame_packets(src, 0.0, LENGTH / FPS, FPS, keep, dst, window_frames=LENGTH) == 3
    with av.open(str(src)) as container:
        packets = [bytes(p) for p in container.demux(container.streams.video[0]) if p.size > 0]
    with av.open(str(dst)) as container:
        copied = [bytes(p) for p in container.demux(container.streams.video[0]) if p.size > 0]
    assert copied == [packets[k] for k in keep]


def test_a_window_that_is_part_of_a_file_is_copied_from_its_own_frames(tmp_path):
    """Datasets of other tools put several episodes in one video file: the kept frames are then found
    by reading the window's packets in order, and are the window's, not the file's first frames."""
    src = tmp_path / "two_episodes.mp4"
    with av.open(str(src), "w") as out:
        stream = out.add_stream("h264", FPS, options={"g": "1"})
        stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
        for i in range(2 * LENGTH):
            frame = av.VideoFrame.from_ndarray(image(i, 0), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    keep = np.array([0, 5, 29])
    dst = tmp_path / "copy.mp4"
    assert copy_frame_packets(src, 1.0, 2.0, FPS, keep, dst, window_frames=LENGTH) == 3
    with av.open(str(src)) as container:
        packets = [bytes(p) for p in container.demux(container.streams.video[0]) if p.size > 0]
    with av.open(str(dst)) as container:
        copied = [bytes(p) for p in container.demux(container.streams.video[0]) if p.size > 0]
    assert copied == [packets[LENGTH + k] for k in keep]


def test_the_writer_refuses_an_encoded_video_with_a_frame_missing_and_keeps_the_dataset(remuxed, tmp_path):
    raw, _, _ = remuxed
    info, row = read_info(raw), episode_row(raw, 0)
    writer = EpisodeDatasetWriter(tmp_path / "ds", fps=FPS, features=build_features(("front", "wrist"), H, W))
    writer.open(encoded_videos={"video.codec": "h264", "video.g": 1})
    for key in CAMERAS:
        keep = np.arange(0, 30, 3) if key == CAMERAS[0] else np.arange(0, 27, 3)  # wrist: one short
        copy_frame_packets(video_file_path(raw, info, row, key), *video_window(row, key), FPS, keep,
                           writer.encoded_video_path(key), window_frames=LENGTH)
    with pytest.raises(ValueError, match="takes its videos as encoded files"):
        writer.add_frame(make_frame(0, 0))
    for i in range(0, 30, 3):
        frame = make_frame(i, 0)
        for key in CAMERAS:
            del frame[key]
        writer.add_frame(frame)
    with pytest.raises(DatasetIntegrityError, match="the encoded observation.images.wrist video holds 9 frames, "
                                                    "the episode has 10 rows"):
        writer.save()
    assert not writer.is_open
    assert not (tmp_path / "ds" / "meta" / "episodes").exists()
    assert not [p for p in (tmp_path / "ds").iterdir() if p.name.startswith("tmp")]


def test_a_missing_encoded_video_is_named(tmp_path):
    writer = EpisodeDatasetWriter(tmp_path / "ds", fps=FPS, features=build_features(("front",), H, W))
    writer.open(encoded_videos={"video.codec": "h264", "video.g": 1})
    frame = make_frame(0, 0)
    del frame["observation.images.front"], frame["observation.images.wrist"]
    frame["capture_time_ns"] = frame["capture_time_ns"][:3]
    writer.add_frame(frame)
    with pytest.raises(DatasetIntegrityError, match="no encoded video for observation.images.front"):
        writer.save()
    with pytest.raises(RuntimeError, match="open\\(encoded_videos=...\\) first"):
        writer.encoded_video_path("observation.images.front")
