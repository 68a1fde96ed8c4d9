"""Every non-public lerobot name the product relies on exists, with the parameters it is called with,
and a missing one is a hard error naming it: a lerobot upgrade that renames one fails here."""

from __future__ import annotations

import inspect
import queue
import threading
from importlib.metadata import version

import numpy as np
import pytest

from app.datasets import lerobot_api
from app.datasets.features import build_features
from app.datasets.layout import newest_episode_rows
from app.datasets.writer import EpisodeDatasetWriter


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


def test_the_run_time_attributes_exist_on_a_real_writer_session(tmp_path):
    features = build_features(("front",), height=32, width=32)
    meta = lerobot_api.create_metadata(repo_id="local/contract", fps=30, robot_type="piper", root=tmp_path / "ds",
                                       features={k: {**v, "shape": tuple(v["shape"])} for k, v in features.items()})
    encoder = lerobot_api.rgb_encoder_config(vcodec="h264", crf=30, preset="ultrafast", gop=2)
    session = lerobot_api.open_writer(meta, encoder_config=encoder, encoder_threads=1, queue_maxsize=30)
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


def test_a_missing_name_is_a_hard_error_naming_it():
    class Renamed:  # what an upgrade that renamed the encoder's queues would leave
        _threads: dict = {}
        _dropped_frames: dict = {}

    session = lerobot_api.WriterSession(meta=None, writer=None, encoder=Renamed())
    with pytest.raises(lerobot_api.LerobotContractError, match="_frame_queues"):
        session.encoder_backlog()
    with pytest.raises(lerobot_api.LerobotContractError, match="lerobot.datasets.utils.no_such_rule is missing"):
        lerobot_api.lerobot_name("lerobot.datasets.utils", "no_such_rule")
