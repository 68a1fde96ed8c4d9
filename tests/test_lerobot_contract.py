"""Every non-public lerobot name the product relies on exists, with the parameters it is called with,
and a missing one is a hard error naming it: a lerobot upgrade that renames one fails here."""

from __future__ import annotations

import inspect
import queue
import threading
from importlib.metadata import version
from pathlib import Path

import numpy as np
import pytest

from app.datasets import lerobot_api
from app.datasets.features import build_features
from app.datasets.layout import newest_episode_rows
from app.datasets.writer import EpisodeDatasetWriter

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests


def test_the_installed_lerobot_is_the_supported_release():
    assert version("lerobot").startswith(lerobot_api.SUPPORTED_LEROBOT + ".")


@pytest.mark.parametrize("module, dotted", [(m, n) for m, names in lerobot_api.CONTRACT.items() for n in names])
def test_each_name_exists_and_takes_the_parameters_the_product_passes(module, dotted):
    obj = lerobot_api.lerobot_name(module, dotted)
    wanted = lerobot_api.CONTRACT[module][dotted]
    if wanted is None:
        return
    parameters = inspect.signature(obj).parameters
    missing = [p for p in wanted if p not in parameters]
    assert not missing, f"{module}.{dotted}{inspect.signature(obj)} lacks {missing}"


def _one_camera_writer(root: Path, *, gop: int) -> lerobot_api.WriterSession:
    """lerobot's writer, as the product opens it, on a new one-camera (32 x 32) dataset at `root`."""
    features = build_features(("front",), height=32, width=32)
    meta = lerobot_api.create_metadata(repo_id="local/contract", fps=30, robot_type="piper", root=root,
                                       features={k: {**v, "shape": tuple(v["shape"])} for k, v in features.items()})
    encoder = lerobot_api.rgb_encoder_config(vcodec="h264", crf=30, preset="ultrafast", gop=gop)
    return lerobot_api.open_writer(meta, encoder_config=encoder, encoder_threads=1, queue_maxsize=30)


def test_the_run_time_attributes_exist_on_a_real_writer_session(tmp_path):
    session = _one_camera_writer(tmp_path / "ds", gop=2)
    try:
        attributes = lerobot_api.INSTANCE_ATTRIBUTES
        for name in attributes["LeRobotDatasetMetadata"]:
            lerobot_api.attribute(session.meta, name)
        for name in attributes["DatasetWriter"]:
            lerobot_api.attribute(session.writer, name)
        for name in attributes["StreamingVideoEncoder"]:
            lerobot_api.attribute(session.encoder, name)
        frame = {"observation.images.front": np.zeros((32, 32, 3), np.uint8), "task": "t",
                 "observation.state": np.zeros(7, np.float32), "action": np.zeros(7, np.float32),
                 "observation.ee_pos": np.zeros(3, np.float32), "capture_time_ns": np.zeros(3, np.int64)}
        session.add_frame(frame)
        # What back-pressure and the drop check read: a bounded queue and a live thread per camera.
        (queued, size, alive), = session.encoder_backlog()
        assert 0 <= queued <= size == 30 and alive
        queues = lerobot_api.attribute(session.encoder, "_frame_queues")
        assert all(isinstance(q, queue.Queue) for q in queues.values())
        assert all(isinstance(t, threading.Thread) for t in lerobot_api.attribute(session.encoder, "_threads").values())
        assert session.dropped_frames() == {}
        # What the periodic writeback flushes: the encoder's own file, in a temp dir of the dataset.
        (path,) = session.encoding_video_paths()
        assert path.parent.parent == tmp_path / "ds" and lerobot_api.ENCODER_TEMP_DIR.match(path.parent.name)
        assert path.suffix == ".mp4"
        session.save_episode()
        assert session.latest_episode["episode_index"] in (0, [0])
    finally:
        session.finalize()


def test_resume_through_the_append_only_metadata(tmp_path):
    root = tmp_path / "ds"
    writer = EpisodeDatasetWriter(root, fps=30, features=build_features(("front",), height=32, width=32),
                                  preset="ultrafast")
    for _ in range(2):
        writer.open()
        for _ in range(3):
            writer.add_frame({"observation.images.front": np.zeros((32, 32, 3), np.uint8), "task": "t",
                              "observation.state": np.zeros(7, np.float32), "action": np.zeros(7, np.float32),
                              "observation.ee_pos": np.zeros(3, np.float32), "capture_time_ns": np.zeros(3, np.int64)})
        writer.save()
    meta = lerobot_api.append_only_metadata("local/contract", root, newest_episode_rows)
    assert meta.total_episodes == 2 and len(meta.episodes) >= 1


def test_remembered_task_indices_are_lerobots_and_a_new_task_gets_its_own(tmp_path):
    """The writer's metadata remembers task indices (lerobot looks one up per saved frame); what it
    returns is lerobot's own answer, for tasks known before and added since."""
    root = tmp_path / "ds"
    writer = EpisodeDatasetWriter(root, fps=30, features=build_features(("front",), height=32, width=32),
                                  preset="ultrafast")
    for task in ("pick", "place", "pick"):
        writer.open()
        for _ in range(3):
            writer.add_frame({"observation.images.front": np.zeros((32, 32, 3), np.uint8), "task": task,
                              "observation.state": np.zeros(7, np.float32), "action": np.zeros(7, np.float32),
                              "observation.ee_pos": np.zeros(3, np.float32), "capture_time_ns": np.zeros(3, np.int64)})
        writer.save()
    writer.close()
    from lerobot.datasets import LeRobotDataset

    ds = LeRobotDataset("local/tasks", root=root)
    assert [int(ds[i]["task_index"]) for i in range(0, 9, 3)] == [0, 1, 0]
    assert [ds[i]["task"] for i in range(0, 9, 3)] == ["pick", "place", "pick"]


def test_a_missing_name_is_a_hard_error_naming_it():
    class Renamed:  # what an upgrade that renamed the encoder's queues would leave
        _threads: dict = {}
        _dropped_frames: dict = {}

    session = lerobot_api.WriterSession(meta=None, writer=None, encoder=Renamed())
    with pytest.raises(lerobot_api.LerobotContractError, match="_frame_queues"):
        session.encoder_backlog()
    with pytest.raises(lerobot_api.LerobotContractError, match="lerobot.datasets.utils.no_such_rule is missing"):
        lerobot_api.lerobot_name("lerobot.datasets.utils", "no_such_rule")


def test_image_stats_agree_with_lerobots_streaming_encoder_statistics():
    from lerobot.datasets.compute_stats import RunningQuantileStats, auto_downsample_height_width

    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (480, 640, 3), dtype=np.uint8) // (k + 1) for k in range(6)]
    tracker = RunningQuantileStats()  # what lerobot's encoder thread does with every frame it encodes
    for frame in frames:
        small = auto_downsample_height_width(frame.transpose(2, 0, 1))
        tracker.update(small.transpose(1, 2, 0).reshape(-1, 3))
    expected = tracker.get_statistics()
    ours = lerobot_api.image_stats(frames, frames_in_video=len(frames))
    assert set(ours) == set(expected)
    moments = ("min", "max", "mean", "std", "count")  # (lerobot's quantile dtypes vary with the data)
    assert {k: ours[k].dtype for k in moments} == {k: expected[k].dtype for k in moments}
    for key in ("min", "max", "mean", "std"):  # lerobot's running float32 sums against exact counts
        np.testing.assert_allclose(ours[key], expected[key], rtol=1e-4, err_msg=key)
    for key in set(expected) - {"min", "max", "mean", "std", "count"}:  # quantiles: within one pixel level
        np.testing.assert_allclose(ours[key], expected[key], atol=1.0, err_msg=key)
    np.testing.assert_array_equal(ours["count"], expected["count"])
    # A sample stands for the whole video in the count.
    assert lerobot_api.image_stats(frames[:2], frames_in_video=30)["count"].tolist() == [30 * 120 * 160]
    assert lerobot_api.image_stats(frames[:1], frames_in_video=1) is None  # as lerobot's encoder


def _encoded_video_session(root: Path) -> lerobot_api.WriterSession:
    """lerobot's writer on a new one-camera (32 x 32) dataset at `root`, taking its video as a file."""
    features = build_features(("front",), height=32, width=32)
    meta = lerobot_api.create_metadata(repo_id="local/contract", fps=30, robot_type="piper", root=root,
                                       features={k: {**v, "shape": tuple(v["shape"])} for k, v in features.items()})
    encoder = lerobot_api.rgb_encoder_config(vcodec="h264", crf=30, preset="ultrafast", gop=1)
    return lerobot_api.open_writer(meta, encoder_config=encoder, encoder_threads=1, queue_maxsize=30,
                                   encoded_video_keys=["observation.images.front"])


def _write_encoded_video(files: lerobot_api.EncodedVideoFiles, frames: int) -> None:
    import av

    with av.open(str(files.path("observation.images.front")), "w") as out:
        stream = out.add_stream("h264", 30, options={"g": "1"})
        stream.width = stream.height = 32
        stream.pix_fmt = "yuv420p"
        for i in range(frames):
            frame = av.VideoFrame.from_ndarray(np.full((32, 32, 3), 40 * i % 256, np.uint8), format="rgb24")
            frame.pts = i
            out.mux(stream.encode(frame))
        out.mux(stream.encode())
    files.set_stats("observation.images.front", lerobot_api.image_stats(
        [np.full((32, 32, 3), 40 * i % 256, np.uint8) for i in range(frames)], frames))


def test_lerobots_writer_takes_encoded_videos_through_the_encoder_protocol(tmp_path):
    session = _encoded_video_session(tmp_path / "ds")
    files = session.encoded_videos
    try:
        _write_encoded_video(files, 3)
        for _ in range(3):
            session.add_frame({"observation.images.front": np.zeros((32, 32, 3), np.uint8), "task": "t",
                               "observation.state": np.zeros(7, np.float32), "action": np.zeros(7, np.float32),
                               "observation.ee_pos": np.zeros(3, np.float32),
                               "capture_time_ns": np.zeros(3, np.int64)})
        assert files.frames_fed == {"observation.images.front": 3}
        assert session.encoder_backlog() == [] and session.dropped_frames() == {}
        session.save_episode()
    finally:
        session.finalize()
    placed = tmp_path / "ds" / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4"
    assert placed.is_file() and not [p for p in (tmp_path / "ds").iterdir() if p.name.startswith("tmp")]
    ds_info = lerobot_api.lerobot_name("lerobot.datasets.io_utils", "load_info")(tmp_path / "ds")
    assert ds_info["features"]["observation.images.front"]["info"]["video.g"] == 1


def test_rows_added_in_one_step_are_what_lerobots_add_frame_makes_of_them(tmp_path):
    import pyarrow.parquet as pq

    frames = 6
    rng = np.random.default_rng(3)
    rows = {"observation.state": rng.standard_normal((frames, 7)).astype(np.float32),
            "action": rng.standard_normal((frames, 7)).astype(np.float32),
            "observation.ee_pos": rng.standard_normal((frames, 3)).astype(np.float32),
            "capture_time_ns": rng.integers(0, 2**40, (frames, 3), dtype=np.int64)}
    image = np.zeros((32, 32, 3), np.uint8)
    buffers, tables = [], []
    for name in ("per-row", "one-step"):
        session = _encoded_video_session(tmp_path / name)
        try:
            _write_encoded_video(session.encoded_videos, frames)
            if name == "per-row":
                for i in range(frames):
                    session.add_frame({**{k: v[i] for k, v in rows.items()}, "observation.images.front": image,
                                       "task": "t"})
            else:
                session.add_frames({**{k: v[0] for k, v in rows.items()}, "observation.images.front": image,
                                    "task": "t"}, {k: v[1:] for k, v in rows.items()}, frames)
            assert session.encoded_videos.frames_fed == {"observation.images.front": frames}
            buffer = lerobot_api.attribute(session.writer, "episode_buffer")
            buffers.append({k: (v if not isinstance(v, list) else [np.asarray(x).tolist() if x is not None else None
                                                                   for x in v]) for k, v in buffer.items()})
            session.save_episode()
        finally:
            session.finalize()
        tables.append(pq.read_table(sorted((tmp_path / name / "data").rglob("*.parquet"))[0]))
    assert buffers[0] == buffers[1]
    assert tables[0].equals(tables[1])
    session = _encoded_video_session(tmp_path / "wrong")
    try:
        with pytest.raises(ValueError, match="observation.state"):
            session.add_frames({**{k: v[0] for k, v in rows.items()}, "observation.images.front": image, "task": "t"},
                               {**{k: v[1:] for k, v in rows.items()},
                                "observation.state": rows["observation.state"][1:, :3]}, frames)
    finally:
        session.finalize()


def _episode_columns(features: dict, frames: int, first_index: int = 0) -> dict:
    """An episode's columns as lerobot's save_episode hands them to its episode-data step."""
    rng = np.random.default_rng(7)
    columns = {}
    for key, ft in features.items():
        if ft["dtype"] == "video":
            continue
        shape = tuple(ft["shape"])
        if ft["dtype"] == "float32":
            columns[key] = rng.standard_normal((frames, *shape)).astype(np.float32)
        elif ft["dtype"] == "int64":
            columns[key] = rng.integers(0, 2**40, (frames, *shape), dtype=np.int64)
    for key in ("timestamp",):
        columns[key] = (np.arange(frames) / 30).astype(np.float32)
    for key, value in (("frame_index", np.arange(frames)), ("index", np.arange(first_index, first_index + frames)),
                       ("episode_index", np.zeros(frames, np.int64)), ("task_index", np.zeros(frames, np.int64))):
        columns[key] = value.astype(np.int64)
    for key, column in list(columns.items()):
        if column.ndim == 2 and column.shape[1] == 1:
            columns[key] = column.reshape(frames)
    return columns


def test_episode_columns_handed_as_arrow_make_the_table_lerobots_own_path_makes():
    import datasets

    features = build_features(("front", "wrist"), height=32, width=32)
    meta_features = {k: {**v, "shape": tuple(v["shape"])} for k, v in features.items()}
    meta_features.update({"timestamp": {"dtype": "float32", "shape": (1,), "names": None},
                          "frame_index": {"dtype": "int64", "shape": (1,), "names": None},
                          "episode_index": {"dtype": "int64", "shape": (1,), "names": None},
                          "index": {"dtype": "int64", "shape": (1,), "names": None},
                          "task_index": {"dtype": "int64", "shape": (1,), "names": None}})
    hf_features = lerobot_api.lerobot_name("lerobot.datasets.feature_utils",
                                           "get_hf_features_from_features")(meta_features)
    columns = _episode_columns(meta_features, 257)
    slow = datasets.Dataset.from_dict({k: columns[k] for k in hf_features}, features=hf_features, split="train")
    arrow = {k: lerobot_api.arrow_column(columns[k], hf_features[k]) for k in hf_features}
    assert all(v is not None for v in arrow.values()), [k for k, v in arrow.items() if v is None]
    fast = datasets.Dataset.from_dict(arrow, features=hf_features, split="train")
    assert fast.features == slow.features
    assert fast.data.table.schema.equals(slow.data.table.schema, check_metadata=True)
    assert fast.data.table.equals(slow.data.table)
    # What the product leaves to lerobot: text, and shapes it does not write.
    assert lerobot_api.arrow_column(["a", "b"], datasets.Value("string")) is None
    assert lerobot_api.arrow_column(np.zeros((3, 2, 2), np.float32), hf_features["observation.state"]) is None


def test_a_writer_handing_arrow_columns_saves_episodes_lerobot_reads_back(tmp_path):
    session = _one_camera_writer(tmp_path / "ds", gop=1)
    assert lerobot_api.attribute(session.writer, "_save_episode_data").writes_arrow_columns
    states = []
    try:
        for episode, frames in enumerate((5, 7)):
            for i in range(frames):
                state = np.full(7, episode * 100 + i, np.float32)
                states.append(state)
                session.add_frame({"observation.images.front": np.zeros((32, 32, 3), np.uint8), "task": "t",
                                   "observation.state": state, "action": state,
                                   "observation.ee_pos": np.zeros(3, np.float32),
                                   "capture_time_ns": np.full(3, i, np.int64)})
            session.save_episode()
    finally:
        session.finalize()
    import pyarrow.parquet as pq

    table = pq.read_table(sorted((tmp_path / "ds" / "data").rglob("*.parquet"))[0])
    assert table.column("index").to_pylist() == list(range(12))  # the second episode continues the first
    assert table.column("episode_index").to_pylist() == [0] * 5 + [1] * 7
    assert np.array_equal(np.array(table.column("observation.state").to_pylist(), np.float32), np.stack(states))
