"""`isr-teleop resample` on datasets recorded by the simulated rig (steady, hesitant and hurried
operators) and on a foreign-looking dataset: the offline copy equals the recorder's on-line copy,
one worker equals several, a SIGKILLed run resumes to the same copy, and the errors are clear."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from recording_helpers import data_frame, load_lerobot, sim_config, video_stamps, wait_until

from app.config import load_config
from app.datasets.features import JOINT_NAMES
from app.datasets.layout import committed_episodes, read_info
from app.datasets.writer import EpisodeDatasetWriter
from app.frontends.cli import main
from app.recording.session import Session
from app.standardize.copy import read_isr_meta
from app.standardize.errors import MissingFeatureError
from app.standardize.resample import DestinationError, UnsupportedDatasetVersionError, resample_dataset, staging_root
from app.standardize.sources import make_selector, resolve_position_source

REPO = Path(__file__).resolve().parents[1]
STYLES = ("steady", "hesitant", "hurried")
_RECORDED: dict[str, Path] = {}


def recorded_sim_dataset(tmp_path_factory) -> Path:
    """Three episodes recorded by the synthetic operator on the simulated rig, cycling its styles;
    the recorder's own standardized copy beside them. Recorded once per test session (shared with
    test_report), at 3x time so an episode takes a few seconds. On a loaded machine the session may
    abort an episode (late follower feedback); the operator then moves on to its next style, so the
    recording is retried once to get steady, hesitant, hurried as episodes 0, 1, 2."""
    if "root" not in _RECORDED:
        for attempt in range(2):
            root = tmp_path_factory.mktemp("sim_recording")
            config = sim_config(root, operator_idle_s=1.0, time_scale=3.0)
            session = Session(config)
            try:
                session.open()
                session.start_loop()
                session.command("engage")
                wait_until(lambda: session.saved_count >= len(STYLES), 150, what="three operator-driven episodes")
            finally:
                session.close(save_in_progress=False, wait_for_copies=True)
            # Episode record n (1-based) is the operator's n-th demonstration, style (n - 1) mod 3.
            styles = [STYLES[(r.number - 1) % len(STYLES)] for r in session.episodes if r.state == "saved"]
            _RECORDED.update(root=config.raw_dir.parent, styles=styles[:len(STYLES)])
            if _RECORDED["styles"] == list(STYLES):
                break
    return _RECORDED["root"]


def recorded_styles() -> list[str]:
    """The operator style of each recorded episode (steady, hesitant, hurried unless a retry failed)."""
    return _RECORDED["styles"]


@pytest.fixture(scope="session")
def sim_dataset(tmp_path_factory) -> Path:
    return recorded_sim_dataset(tmp_path_factory)


def default_selector(raw: Path, **overrides):
    return make_selector(load_config().isr, resolve_position_source(read_info(raw)["features"]), **overrides)


@pytest.fixture(scope="session")
def parallel_copy(sim_dataset, tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("offline") / "parallel"
    result = resample_dataset(sim_dataset / "raw", dst, default_selector(sim_dataset / "raw"), workers=2)
    assert result.written == [0, 1, 2] and result.already_done == 0
    return dst


def source_indices(dataset: Path) -> dict[int, list[int]]:
    frame = data_frame(dataset)
    return {int(k): np.stack(g["source_frame_index"].to_numpy()).reshape(-1).astype(int).tolist()
            for k, g in frame.groupby("episode_index")}


def test_parallel_copy_equals_the_recorders_online_copy(sim_dataset, parallel_copy):
    raw_dir, online = sim_dataset / "raw", sim_dataset / "isr"
    assert len(committed_episodes(raw_dir)) == 3
    # The on-line copy used the same config, capture times and gripper: the same frames are kept.
    assert source_indices(parallel_copy) == source_indices(online)

    raw, copy = data_frame(raw_dir), data_frame(parallel_copy)
    for k in range(3):
        raw_k, copy_k = raw[raw.episode_index == k], copy[copy.episode_index == k]
        source = np.stack(copy_k["source_frame_index"].to_numpy()).reshape(-1).astype(int)
        assert source[0] == 0 and source[-1] == len(raw_k) - 1 and len(source) < len(raw_k)
        assert np.array_equal(copy_k["frame_index"].to_numpy(), np.arange(len(copy_k)))  # re-timed
        np.testing.assert_allclose(copy_k["timestamp"].to_numpy(), np.arange(len(copy_k)) / 30, atol=1e-4)
        for key in ("observation.state", "action", "observation.ee_pos", "capture_time_ns"):
            assert np.array_equal(np.stack(copy_k[key].to_numpy()), np.stack(raw_k[key].to_numpy())[source]), key
        # Images from the same source frames: the stamp rendered into each frame survives encoding.
        raw_stamps = video_stamps(raw_dir, k, "observation.images.front")
        assert video_stamps(parallel_copy, k, "observation.images.front") == [raw_stamps[i] for i in source]
    assert sorted(copy["index"]) == list(range(len(copy)))  # global frame index runs on across episodes

    meta = read_isr_meta(parallel_copy)
    assert (parallel_copy / meta["source"]).resolve() == raw_dir.resolve()
    # The recorder writes all-intra video, so both copies are the raw packets, through staging and append.
    assert [meta["episodes"][str(k)]["video"] for k in range(3)] == ["remux"] * 3
    assert [read_isr_meta(online)["episodes"][str(k)]["video"] for k in range(3)] == ["remux"] * 3
    assert meta["offline"]["positions"] == "observation.ee_pos[:, 0:3]"
    for k, rows in source_indices(parallel_copy).items():
        entry = meta["episodes"][str(k)]
        assert entry["kept"] == len(rows) and entry["keyframes"] == "constrained"
        assert entry["timestamps"] == "capture_time_ns[:, 0]"
    assert not staging_root(parallel_copy).exists()

    dataset = load_lerobot(parallel_copy)
    assert dataset.meta.total_episodes == 3 and len(dataset) == len(copy)
    assert dataset.meta.stats["index"]["max"][0] == len(copy) - 1
    last = dataset[len(dataset) - 1]
    assert int(last["episode_index"]) == 2 and last["observation.images.wrist"].shape == (3, 480, 640)


def test_one_worker_writes_the_same_copy(sim_dataset, parallel_copy, tmp_path):
    dst = tmp_path / "sequential"
    result = resample_dataset(sim_dataset / "raw", dst, default_selector(sim_dataset / "raw"), workers=1)
    assert result.written == [0, 1, 2]
    assert source_indices(dst) == source_indices(parallel_copy)
    a, b = data_frame(dst), data_frame(parallel_copy)
    for key in ("index", "episode_index", "task_index", "frame_index"):
        assert np.array_equal(a[key].to_numpy(), b[key].to_numpy()), key
    # Nothing left to do: a second run writes nothing and changes nothing.
    again = resample_dataset(sim_dataset / "raw", dst, default_selector(sim_dataset / "raw"), workers=2)
    assert again.written == [] and again.already_done == 3


def test_killed_run_resumes_to_the_same_copy(sim_dataset, parallel_copy, tmp_path):
    raw_dir, dst = sim_dataset / "raw", tmp_path / "killed"
    env = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "resample", str(raw_dir), str(dst), "--workers", "2", "--no-progress"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        wait_until(lambda: proc.poll() is not None or (dst / "meta" / "info.json").exists()
                   and len(committed_episodes(dst)) >= 1, 120, interval=0.01, what="the first committed episode")
    finally:
        with_group = proc.poll() is None
        if with_group:
            os.killpg(proc.pid, signal.SIGKILL)  # the run and its pool workers, mid-way
        output = proc.communicate(timeout=30)[0].decode()
    assert with_group, "the run finished before it could be killed:\n" + output
    assert proc.returncode == -signal.SIGKILL
    killed_at = len(committed_episodes(dst))
    assert 1 <= killed_at <= 3

    time.sleep(0.2)
    result = resample_dataset(raw_dir, dst, default_selector(raw_dir), workers=2)
    assert result.already_done + len(result.written) == 3
    assert source_indices(dst) == source_indices(parallel_copy)
    assert sorted(data_frame(dst)["index"]) == list(range(sum(map(len, source_indices(dst).values()))))
    assert set(read_isr_meta(dst)["episodes"]) == {"0", "1", "2"}
    assert not staging_root(dst).exists()
    dataset = load_lerobot(dst)
    assert dataset.meta.total_episodes == 3
    assert int(dataset[len(dataset) - 1]["episode_index"]) == 2


# ── a dataset from another tool: joints and gripper in their own features, no ee/capture times ──


FOREIGN_FPS = 30


def _write_foreign_dataset(root: Path, episodes: int = 2) -> Path:
    from isr.kinematics import PiperKinematics
    from sim_drivers.camera import SimCameraSource
    from sim_drivers.operator import SyntheticOperator

    kinematics = PiperKinematics()
    operator = SyntheticOperator(seed=3, idle_s=0.5, duration_scale=0.2, kinematics=kinematics)
    camera = SimCameraSource("front", lambda: (np.zeros(6), 0.0), width=256, height=192, kinematics=kinematics)
    features = {
        "observation.joints": {"dtype": "float32", "shape": (6,), "names": list(JOINT_NAMES[:6])},
        "observation.gripper": {"dtype": "float32", "shape": (1,), "names": None},
        "action": {"dtype": "float32", "shape": (7,), "names": list(JOINT_NAMES)},
        "observation.images.cam": {"dtype": "video", "shape": (192, 256, 3), "names": ["height", "width", "channels"]},
    }
    writer = EpisodeDatasetWriter(root, fps=FOREIGN_FPS, features=features, robot_type="piper_foreign",
                                  encoder_threads=1)
    for k in range(episodes):
        window = operator.episode_schedule(k)
        writer.open()
        for i in range(int(window.duration_s * FOREIGN_FPS)):
            sample = operator.sample(window.start_s + i / FOREIGN_FPS)
            gripper_m = 0.07 * sample.gripper
            writer.add_frame({
                "observation.joints": sample.joints_rad.astype(np.float32),
                "observation.gripper": np.array([gripper_m], dtype=np.float32),
                "action": np.append(sample.joints_rad, gripper_m).astype(np.float32),
                "observation.images.cam": camera.render(sample.joints_rad, gripper_m, frame_index=i),
                "task": f"foreign task {k % 2}",
            })
        writer.save()
    return root


@pytest.fixture(scope="module")
def foreign(tmp_path_factory) -> Path:
    return _write_foreign_dataset(tmp_path_factory.mktemp("foreign") / "ds")


def test_foreign_dataset_uses_fk_and_frame_times(foreign, tmp_path):
    import isr
    from app.datasets.reader import read_episode

    features = read_info(foreign)["features"]
    with pytest.raises(MissingFeatureError, match="observation.joints"):  # no default positions: it says what there is
        resolve_position_source(features)
    source = resolve_position_source(features, state_feature="observation.joints", gripper="observation.gripper")
    selector = make_selector(load_config().isr, source)
    result = resample_dataset(foreign, tmp_path / "copy", selector, workers=1)
    assert result.written == [0, 1]

    meta = read_isr_meta(tmp_path / "copy")
    kinematics = isr.kinematics.PiperKinematics()
    for k in (0, 1):
        entry = meta["episodes"][str(k)]
        assert entry["timestamps"] == "frame_index/fps"
        assert entry["position_key"] == "Piper FK (tcp) of observation.joints[:, 0:6] (rad)"
        assert entry["gripper"] == "observation.gripper[:, 0] / 0.07"
        assert entry["video"] == "reencode"  # written with lerobot's keyframe every 2 frames
        episode = read_episode(foreign, k)
        expected = isr.resample(kinematics.ee_positions(episode.columns["observation.joints"].astype(np.float64)),
                                np.arange(episode.length) / FOREIGN_FPS, params=selector.params,
                                gripper=np.clip(episode.columns["observation.gripper"] / 0.07, 0, 1),
                                keyframes="constrained").indices
        assert source_indices(tmp_path / "copy")[k] == expected.tolist()
    copy = load_lerobot(tmp_path / "copy")
    assert copy.meta.total_tasks == 2 and copy.meta.robot_type == "piper_foreign"


def test_parallel_append_keeps_task_indices(foreign, tmp_path):
    source = resolve_position_source(read_info(foreign)["features"], state_feature="observation.joints",
                                     gripper="none")
    dst = tmp_path / "copy"
    resample_dataset(foreign, dst, make_selector(load_config().isr, source), workers=2)
    frame = data_frame(dst)
    tasks = {int(k): sorted(set(g["task_index"])) for k, g in frame.groupby("episode_index")}
    assert tasks == {0: [0], 1: [1]}
    assert [row["tasks"] for row in committed_episodes(dst)] == [["foreign task 0"], ["foreign task 1"]]


# ── clear errors ────────────────────────────────────────────────────────────────────────


def _cli(capsys, *args) -> tuple[int, str]:
    code = main(["resample", *map(str, args), "--no-progress"])
    return code, capsys.readouterr().err


def test_missing_feature_is_named(sim_dataset, tmp_path, capsys):
    code, err = _cli(capsys, sim_dataset / "raw", tmp_path / "x", "--ee-feature", "observation.tcp")
    assert code == 1 and "end-effector feature 'observation.tcp' is not in the dataset" in err
    assert "observation.ee_pos (3,)" in err  # and lists what the dataset has
    code, err = _cli(capsys, sim_dataset / "raw", tmp_path / "x", "--gripper", "observation.state:9")
    assert code == 1 and "gripper feature 'observation.state' has shape (7,)" in err
    assert not (tmp_path / "x").exists()


def test_not_a_v3_dataset(sim_dataset, tmp_path, capsys):
    old = tmp_path / "old"
    (old / "meta").mkdir(parents=True)
    info = read_info(sim_dataset / "raw")
    (old / "meta" / "info.json").write_text(json.dumps(dict(info, codebase_version="v2.1")))
    with pytest.raises(UnsupportedDatasetVersionError, match="LeRobot v2.1 dataset; resample reads v3.0 only"):
        resample_dataset(old, tmp_path / "dst", default_selector(sim_dataset / "raw"))
    code, err = _cli(capsys, tmp_path / "nothing", tmp_path / "dst")
    assert code == 1 and "is not a directory" in err
    code, err = _cli(capsys, sim_dataset, tmp_path / "dst")
    assert code == 1 and f"the recorder's raw dataset is {sim_dataset / 'raw'}" in err


def test_destination_holding_a_different_dataset(sim_dataset, foreign, parallel_copy, tmp_path, capsys):
    raw_dir = sim_dataset / "raw"
    # Another dataset's copy: other features.
    foreign_source = resolve_position_source(read_info(foreign)["features"], state_feature="observation.joints")
    other = tmp_path / "other"
    resample_dataset(foreign, other, make_selector(load_config().isr, foreign_source), workers=1)
    code, err = _cli(capsys, raw_dir, other)
    assert code == 1 and f"destination {other} holds a different dataset" in err
    # A raw dataset is not a standardized copy.
    shutil.copytree(raw_dir, tmp_path / "raw_copy")
    with pytest.raises(DestinationError, match=r"features not in the dataset: \['source_frame_index'\]"):
        resample_dataset(raw_dir, tmp_path / "raw_copy", default_selector(raw_dir))
    # The same source with other ISR settings would mix two standardizations.
    with pytest.raises(DestinationError, match="other settings \\(params differ"):
        resample_dataset(raw_dir, parallel_copy, default_selector(raw_dir, lambda_acc=0.03))
    # Some unrelated directory.
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("x")
    code, err = _cli(capsys, raw_dir, tmp_path / "notes")
    assert code == 1 and "is not a LeRobot dataset" in err
    assert (tmp_path / "notes" / "todo.txt").exists()
