"""Depth (off unless configured): a RealSense camera with `depth = true` adds its depth map as its
own video feature, recorded through lerobot's depth encoder and copied packet by packet into the
standardized copy."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import ConfigError, parse_config
from app.datasets.features import build_features, depth_key, depth_keys
from app.datasets.writer import EpisodeDatasetWriter
from app.standardize.copy import read_isr_meta, standardize_episode
from app.standardize.selectors import every_nth_selector


def _frame(i: int, depth: np.ndarray) -> dict:
    return {"observation.images.front": np.full((48, 64, 3), i * 10 % 255, np.uint8),
            depth_key("front"): depth[..., None], "observation.state": np.zeros(7, np.float32),
            "action": np.zeros(7, np.float32), "observation.ee_pos": np.zeros(3, np.float32),
            "capture_time_ns": np.array([i, i, i], np.int64), "task": "t"}


def test_a_depth_camera_adds_a_depth_map_feature():
    features = build_features(("front", "wrist"), 48, 64, depth_cameras=("front",))
    assert depth_keys(features) == ["observation.images.front_depth"]
    assert features["observation.images.front_depth"]["shape"] == (48, 64, 1)
    with pytest.raises(ValueError, match="depth camera 'side' is not one of the cameras"):
        build_features(("front",), depth_cameras=("side",))


def test_depth_is_only_for_realsense_cameras():
    data = {"rig": {"simulated": True}, "cameras": [{"name": "front", "backend": "sim", "depth": True}]}
    with pytest.raises(ConfigError, match="only the realsense backend has a depth stream"):
        parse_config(data)


def test_depth_is_recorded_in_millimetres_and_copied_packet_by_packet(tmp_path):
    import os

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    raw = tmp_path / "raw"
    writer = EpisodeDatasetWriter(raw, fps=30, features=build_features(("front",), 48, 64, depth_cameras=("front",)),
                                  gop=1, preset="ultrafast")
    depth = [np.full((48, 64), 400 + 50 * i, np.uint16) for i in range(9)]  # 0.4 m .. 0.8 m
    writer.open()
    for i, d in enumerate(depth):
        writer.add_frame(_frame(i, d))
    saved = writer.save()
    assert saved.video_frames[depth_key("front")] == 9

    dataset = LeRobotDataset("local/depth", root=raw)
    loaded = dataset[4][depth_key("front")]
    # Back in millimetres (lerobot's depth encoder quantizes logarithmically: 12 bits over 1 cm .. 10 m).
    assert tuple(loaded.shape) == (1, 48, 64)
    assert float(loaded.min()) == pytest.approx(600, abs=2) and float(loaded.max()) == pytest.approx(600, abs=2)

    isr = tmp_path / "isr"
    standardize_episode(raw, isr, 0, every_nth_selector(4))
    entry = read_isr_meta(isr)["episodes"]["0"]
    assert entry["video"] == "remux"
    copy = LeRobotDataset("local/depth_isr", root=isr)
    assert len(copy) == 3
