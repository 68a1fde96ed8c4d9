"""`isr-teleop resample` on datasets shaped like the simulated rig's recordings (steady, hesitant and
hurried operators) and on a foreign-looking dataset: the offline copy equals the one the recorder's
copy worker writes,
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
from recording_helpers import data_frame, load_lerobot, video_stamps, wait_until
from synthetic_datasets import default_offline_selector

from app.config import load_config
from app.datasets.features import JOINT_NAMES
from app.datasets.layout import committed_episodes, read_info
from app.datasets.writer import EpisodeDatasetWriter
from app.frontends.cli import main
from app.standardize.copy import read_isr_meta
from app.standardize.errors import MissingFeatureError
from app.standardize.resample import DestinationError, UnsupportedDatasetVersionError, resample_dataset, staging_root
from app.standardize.sources import make_selector, resolve_position_source

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def sim_dataset(synthetic_recording) -> Path:
    return synthetic_recording


@pytest.fixture(scope="session")
def parallel_copy(sim_dataset, tmp_path_factory) -> Path:
    dst = tmp_path_factory.mktemp("offline") / "parallel"
    result = resample_dataset(sim_dataset / "raw", dst, default_offline_selector(sim_dataset / "raw"), workers=2)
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
    assert int(last["episode_index"]) == 2 and last["observation.images.wrist"].shape == (3, 240, 320)


def test_one_worker_writes_the_same_copy(sim_dataset, parallel_copy, tmp_path):
    dst = tmp_path / "sequential"
    result = resample_dataset(sim_dataset / "raw", dst, default_offline_selector(sim_dataset / "raw"), workers=1)
    assert result.written == [0, 1, 2]
    assert source_indices(dst) == source_indices(parallel_copy)
    a, b = data_frame(dst), data_frame(parallel_copy)
    for key in ("index", "episode_index", "task_index", "frame_index"):
        assert np.array_equal(a[key].to_numpy(), b[key].to_numpy()), key
    # Nothing left to do: a second run writes nothing and changes nothing.
    again = resample_dataset(sim_dataset / "raw", dst, default_offline_selector(sim_dataset / "raw"), workers=2)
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
    result = resample_dataset(raw_dir, dst, default_offline_selector(raw_dir), workers=1)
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


def _write_foreign_dataset(root: Path, episodes: int = 2, *, robot_type: str = "piper_foreign",
                           gripper_full_open: float = 0.07, capture_times: bool = False) -> Path:
    """A dataset from another tool: joints and a gripper feature, no end-effector positions, one camera;
    optionally a one-column ``capture_time_ns`` (ticks 40 ms apart, not 1/fps)."""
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
    if capture_times:
        features["capture_time_ns"] = {"dtype": "int64", "shape": (1,), "names": None}
    writer = EpisodeDatasetWriter(root, fps=FOREIGN_FPS, features=features, robot_type=robot_type,
                                  encoder_threads=1, preset="ultrafast")
    for k in range(episodes):
        window = operator.episode_schedule(k)
        writer.open()
        for i in range(int(window.duration_s * FOREIGN_FPS)):
            sample = operator.sample(window.start_s + i / FOREIGN_FPS)
            gripper_m = 0.07 * sample.gripper
            frame = {
                "observation.joints": sample.joints_rad.astype(np.float32),
                "observation.gripper": np.array([gripper_full_open * sample.gripper], dtype=np.float32),
                "action": np.append(sample.joints_rad, gripper_m).astype(np.float32),
                "observation.images.cam": camera.render(sample.joints_rad, gripper_m, frame_index=i),
                "task": f"foreign task {k % 2}",
            }
            if capture_times:
                frame["capture_time_ns"] = np.array([1_700_000_000_000_000_000 + i * 40_000_000], dtype=np.int64)
            writer.add_frame(frame)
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
        resample_dataset(old, tmp_path / "dst", default_offline_selector(sim_dataset / "raw"))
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
        resample_dataset(raw_dir, tmp_path / "raw_copy", default_offline_selector(raw_dir))
    # The same source with other ISR settings would mix two standardizations.
    with pytest.raises(DestinationError, match=r"other settings \(params.lambda_acc: stored 0.01, requested 0.03\)"):
        resample_dataset(raw_dir, parallel_copy, default_offline_selector(raw_dir, lambda_acc=0.03))
    # Some unrelated directory.
    (tmp_path / "notes").mkdir()
    (tmp_path / "notes" / "todo.txt").write_text("x")
    code, err = _cli(capsys, raw_dir, tmp_path / "notes")
    assert code == 1 and "is not a LeRobot dataset" in err
    assert (tmp_path / "notes" / "todo.txt").exists()


# ── datasets from other tools, without surprises ───────────────────────────────────────


def test_a_one_column_capture_time_feature_gives_the_times(tmp_path, capsys):
    src = _write_foreign_dataset(tmp_path / "timed", episodes=1, capture_times=True)
    code, _err = _cli(capsys, src, tmp_path / "copy", "--workers", "1", "--state-feature", "observation.joints",
                      "--gripper", "observation.gripper")
    assert code == 0
    entry = read_isr_meta(tmp_path / "copy")["episodes"]["0"]
    assert entry["timestamps"] == "capture_time_ns[:, 0]"  # 40 ms ticks, not frame_index / fps


def test_a_gripper_in_other_units_is_scaled_by_its_own_range_and_a_clipping_scale_is_refused(tmp_path, capsys):
    src = _write_foreign_dataset(tmp_path / "unit", episodes=1, gripper_full_open=1.0)
    flags = ("--workers", "1", "--state-feature", "observation.joints", "--gripper", "observation.gripper")
    code, err = _cli(capsys, src, tmp_path / "clipped", *flags, "--gripper-max", "0.07")
    assert code == 2
    assert "--gripper-max 0.07 would clip the gripper signal observation.gripper[:, 0]" in err
    assert "values reach 1" in err and "Give --gripper-max 1" in err
    code, err = _cli(capsys, src, tmp_path / "copy", *flags)
    assert code == 0 and "fully open = 1, the dataset's largest value" in err
    entry = read_isr_meta(tmp_path / "copy")["episodes"]["0"]
    assert entry["gripper"] == "observation.gripper[:, 0] / 1.0"
    assert entry.get("forced_frames", 0) > 0  # the gripper's open/close events were found and kept


def test_kinematics_are_said_and_refused_for_another_robot_unless_asked(tmp_path, capsys):
    src = _write_foreign_dataset(tmp_path / "arm", episodes=1, robot_type="so100")
    renamed = tmp_path / "arm-state"
    shutil.copytree(src, renamed)
    # Make the joints the default state feature, as many LeRobot datasets name them.
    info = read_info(renamed)
    info["features"]["observation.state"] = info["features"].pop("observation.joints")
    (renamed / "meta" / "info.json").write_text(json.dumps(info))
    for path in (renamed / "data").rglob("*.parquet"):
        import pyarrow.parquet as pq

        table = pq.read_table(path)
        pq.write_table(table.rename_columns(["observation.state" if c == "observation.joints" else c
                                             for c in table.column_names]), path)
    code, err = _cli(capsys, renamed, tmp_path / "refused", "--workers", "1")
    assert code == 1 and "robot type is 'so100', not a Piper" in err and "--piper-fk" in err
    code, err = _cli(capsys, renamed, tmp_path / "copy", "--workers", "1", "--piper-fk", "--gripper", "none")
    assert code == 0
    assert "positions: Piper FK (tcp) of observation.state[:, 0:6] (rad) (the dataset has no end-effector" in err
    meta = read_isr_meta(tmp_path / "copy")
    assert meta["offline"]["positions_from_kinematics"] is True
    assert meta["episodes"]["0"]["positions_from_kinematics"] is True


def test_other_settings_are_refused_naming_stored_and_requested(foreign, tmp_path, capsys):
    flags = ("--workers", "1", "--state-feature", "observation.joints", "--gripper", "none")
    assert _cli(capsys, foreign, tmp_path / "copy", *flags)[0] == 0
    code, err = _cli(capsys, foreign, tmp_path / "copy", *flags, "--d-target", "0.08")
    assert code == 1 and "params.d_target: stored 0.05, requested 0.08" in err

