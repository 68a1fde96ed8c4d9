"""Datasets shaped like the simulated rig's recordings, written directly (no real-time recording):
the synthetic operator's motions cycling steady / hesitant / hurried, both cameras rendered with
their frame stamps, written through the recorder's own writer; and the standardized copy written by
the same code the recorder's copy worker runs. Tests that check logic on recorded data use these;
the recording itself is covered by the end-to-end tests. The offline benchmark uses them too."""

from __future__ import annotations

from pathlib import Path

import numpy as np

FPS = 30
CAMERAS = ("front", "wrist")
T0_NS = 1_700_000_000_000_000_000
GRIPPER_STROKE_M = 0.07
STYLES = ("steady", "hesitant", "hurried")  # the synthetic operator's styles, by episode index mod 3


def synthetic_episode_frames(operator, episode_index: int, cameras: dict, kinematics, *, fps: int = FPS,
                             task: str = "Pick up the red block and place it on the green target."):
    """Frames of one episode as the recorder would add them: the operator's motion between its
    start and stop presses, the follower exactly on the leader, both cameras rendered."""
    from app.datasets.features import image_key

    window = operator.episode_schedule(episode_index)
    n = max(2, int(window.duration_s * fps))
    for i in range(n):
        sample = operator.sample(window.start_s + i / fps)
        joints = np.asarray(sample.joints_rad, dtype=np.float64)
        gripper_m = GRIPPER_STROKE_M * sample.gripper
        state = np.append(joints, gripper_m).astype(np.float32)
        tick_ns = T0_NS + int(round((window.start_s + i / fps) * 1e9))
        frame = {
            "observation.state": state,
            "action": state.copy(),
            "observation.ee_pos": kinematics.ee_positions(joints).astype(np.float32),
            "capture_time_ns": np.array([tick_ns, tick_ns + 1_000_000] + [tick_ns + 2_000_000] * len(cameras),
                                        dtype=np.int64),
            "task": task,
        }
        for name, camera in cameras.items():
            frame[image_key(name)] = camera.render(joints, gripper_m, frame_index=i)
        yield frame


def build_synthetic_source(root: Path, episodes: int, *, width: int = 640, height: int = 480,
                           duration_scale: float = 0.3, seed: int = 0, **writer_kwargs) -> Path:
    """A raw dataset of `episodes` synthetic episodes at `root` (resumes a partial build)."""
    from app.datasets.features import build_features
    from app.datasets.layout import episode_count
    from app.datasets.writer import EpisodeDatasetWriter
    from isr.kinematics import PiperKinematics
    from sim_drivers.camera import SimCameraSource
    from sim_drivers.operator import SyntheticOperator

    kinematics = PiperKinematics()
    operator = SyntheticOperator(seed=seed, idle_s=1.0, duration_scale=duration_scale, kinematics=kinematics)
    cameras = {name: SimCameraSource(name, lambda: (np.zeros(6), 0.0), width=width, height=height,
                                     kinematics=kinematics) for name in CAMERAS}
    writer = EpisodeDatasetWriter(root, fps=FPS, features=build_features(CAMERAS, height, width),
                                  **{"encoder_threads": 1, "crf": 23, **writer_kwargs})
    while episode_count(root) < episodes:
        index = writer.open()
        try:
            for frame in synthetic_episode_frames(operator, index, cameras, kinematics):
                writer.add_frame(frame)
            writer.save()
        finally:
            writer.close()
    return root


def build_synthetic_recording(dataset_dir: Path, episodes: int = 3, *, width: int = 320, height: int = 240,
                              duration_scale: float = 0.15) -> Path:
    """``dataset_dir/raw`` as the recorder writes it and ``dataset_dir/isr``, the standardized copy the
    recorder's copy worker writes (the configured ISR settings, the same function)."""
    from app.config import load_config
    from app.standardize.copy import complete_pending
    from app.standardize.worker import isr_selector

    config = load_config()
    raw, isr = dataset_dir / "raw", dataset_dir / "isr"
    build_synthetic_source(raw, episodes, width=width, height=height, duration_scale=duration_scale,
                           preset=config.dataset.video_preset, gop=config.dataset.gop)
    complete_pending(raw, isr, isr_selector(config.isr, gripper_max_m=config.gripper.stroke_max_m),
                     vcodec=config.dataset.video_codec, writer_kwargs={"preset": config.dataset.video_preset})
    return dataset_dir


def default_offline_selector(raw: Path, **overrides):
    """What `isr-teleop resample` uses on `raw` with the default config and no flags."""
    from app.config import load_config
    from app.datasets.layout import read_info
    from app.standardize.sources import make_selector, resolve_position_source

    return make_selector(load_config().isr, resolve_position_source(read_info(raw)["features"]), **overrides)
