"""Shared helpers of the end-to-end recording tests: configs on tmp roots, waiting on the
session without fixed sleeps, reading the datasets back."""

from __future__ import annotations

import itertools
import os
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from app.config import load_config, with_overrides

_channels = itertools.count()


def sim_config(root: Path, *, name: str = "ds", operator_idle_s: float = 1000.0, time_scale: float = 1.0,
                **dataset_overrides):
    """The simulated rig on its own CAN channel and socket. A large ``operator_idle_s`` keeps
    the synthetic operator at rest, so only the test's commands start and stop episodes."""
    config = with_overrides(load_config(), root=root, name=name)
    channel = f"test-can-{os.getpid()}-{next(_channels)}"
    return replace(
        config,
        follower=replace(config.follower, channel=channel),
        operator=replace(config.operator, idle_s=operator_idle_s, time_scale=time_scale),
        daemon=replace(config.daemon, socket_path=root / f"ctl-{channel}.sock"),
        dataset=replace(config.dataset, **dataset_overrides),
        safety=replace(config.safety, engage_ramp_s=0.5),
    )


def wait_until(predicate, timeout: float = 30.0, interval: float = 0.02, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(interval)


def record_frames(session, frames: int, timeout: float = 30.0) -> None:
    """Lets the running session record at least ``frames`` frames of the current episode."""
    wait_until(lambda: session._episode is not None and session._episode.frames >= frames, timeout,
               what=f"{frames} recorded frames")


def data_frame(dataset_dir: Path):
    import pandas as pd

    files = sorted((dataset_dir / "data").rglob("*.parquet"))
    return pd.concat([pd.read_parquet(f) for f in files], ignore_index=True).sort_values(["episode_index",
                                                                                         "frame_index"])


def load_lerobot(dataset_dir: Path):
    os.environ["HF_HUB_OFFLINE"] = "1"
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    return LeRobotDataset(f"local/{dataset_dir.parent.name}_{dataset_dir.name}", root=dataset_dir)


def video_stamps(dataset_dir: Path, episode_index: int, key: str) -> list[int]:
    """Frame stamps decoded from one episode's video window."""
    from app.datasets import episode_row, iter_video_frames, read_info, video_file_path, video_window
    from sim_drivers.camera import decode_frame_index

    info = read_info(dataset_dir)
    row = episode_row(dataset_dir, episode_index)
    start, end = video_window(row, key)
    path = video_file_path(dataset_dir, info, row, key)
    return [decode_frame_index(np.asarray(img)) for img in iter_video_frames(path, start, end, info["fps"])]
