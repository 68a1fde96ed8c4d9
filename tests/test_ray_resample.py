"""`isr-teleop resample --executor ray` on a local Ray instance: the copy equals the process pool's
(data and metadata byte for byte, video frame for frame), a killed driver resumes, Ctrl-C cancels
the tasks and leaves a resumable destination, a task that raises is retried and then named, a
crashed worker is retried by Ray, a worker that does not see the storage says so, and a missing Ray
or an unreachable cluster is said at once.

One Ray instance serves the whole file (started once per test session: it costs seconds); the two
command-line runs that are killed or interrupted start in their own processes (one of them starts
its own local instance, as the command does by default). The source dataset is a small
simulated-rig recording: the synthetic operator's motions, both cameras rendered, 3 episodes of 60
frames at 64x48 pixels.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from ray_faults import FailingSelector, attempts_made, with_fault
from recording_helpers import REAL_TIME_PROCESSES, wait_until
from synthetic_datasets import default_offline_selector

from app.datasets.features import build_features, image_key
from app.datasets.layout import (
    committed_episodes,
    episode_row,
    iter_video_frames,
    read_info,
    video_file_path,
    video_window,
)
from app.datasets.writer import EpisodeDatasetWriter
from app.frontends.cli import main
from app.standardize.errors import EpisodeFailedError, ExecutorUnavailableError, StagingNotSharedError
from app.standardize.executors import StagingJob, build_staging_episode
from app.standardize.ray_executor import TASK_NAME_PREFIX
from app.standardize.resample import resample_dataset, staging_root

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

REPO = Path(__file__).resolve().parents[1]
CAMERAS = ("front", "wrist")
FPS = 30
EPISODES, FRAMES = 3, 60
WIDTH, HEIGHT = 64, 48
T0_NS = 1_700_000_000_000_000_000


# ── the source dataset ──────────────────────────────────────────────────────────────────


def build_small_rig_dataset(root: Path, *, episodes: int = EPISODES, frames: int = FRAMES, seed: int = 0) -> Path:
    """A raw dataset as the recorder writes it, small: each episode is one of the synthetic
    operator's pick-and-place motions squeezed into `frames` ticks, the cameras rendered and
    scaled down to 64x48 (the renderer's frame stamp needs a wider frame)."""
    import cv2

    from isr.kinematics import PiperKinematics
    from sim_drivers.camera import SimCameraSource
    from sim_drivers.operator import SyntheticOperator

    kinematics = PiperKinematics()
    operator = SyntheticOperator(seed=seed, idle_s=1.0, duration_scale=0.3, kinematics=kinematics)
    cameras = {name: SimCameraSource(name, lambda: (np.zeros(6), 0.0), width=256, height=192, kinematics=kinematics)
               for name in CAMERAS}
    # A keyframe every 2 frames (lerobot's default): the copies decode and re-encode, the work a
    # cluster is for (all-intra sources are copied by packet, through the same code path).
    writer = EpisodeDatasetWriter(root, fps=FPS, features=build_features(CAMERAS, HEIGHT, WIDTH), encoder_threads=1,
                                  crf=23, gop=2)
    for k in range(episodes):
        window = operator.episode_schedule(k)
        writer.open()
        for i in range(frames):
            sample = operator.sample(window.start_s + window.duration_s * i / (frames - 1))
            joints = np.asarray(sample.joints_rad, dtype=np.float64)
            gripper_m = 0.07 * sample.gripper
            state = np.append(joints, gripper_m).astype(np.float32)
            tick_ns = T0_NS + k * 10**11 + i * 10**9 // FPS
            frame = {
                "observation.state": state,
                "action": state.copy(),
                "observation.ee_pos": kinematics.ee_positions(joints).astype(np.float32),
                "capture_time_ns": np.array([tick_ns, tick_ns + 10**6] + [tick_ns + 2 * 10**6] * len(CAMERAS),
                                            dtype=np.int64),
                "task": f"pick and place {k % 2}",
            }
            for name, camera in cameras.items():
                image = camera.render(joints, gripper_m, frame_index=i)
                frame[image_key(name)] = cv2.resize(image, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
            writer.add_frame(frame)
        writer.save()
    writer.close()
    return root


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    return build_small_rig_dataset(tmp_path_factory.mktemp("rig") / "raw")


# ── the Ray instance ────────────────────────────────────────────────────────────────────


@pytest.fixture(scope="module")
def ray_instance():
    """One local Ray instance for this module (shut down after it: idle Ray workers would take CPU
    from the tests that follow). Four logical CPUs on this 2-core machine: a task asks
    for two (as an episode keeps about 1.4 cores busy), so two tasks run at once, as with
    --workers 2 on a local instance. A small object store: tasks return a few kB."""
    import ray
    import ray_faults

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray.init(address="local", num_cpus=4, object_store_memory=128 * 2**20, include_dashboard=False,
             logging_level="WARNING")
    # The fault-injecting selectors live in a test module that Ray's workers cannot import: send them by value.
    ray.cloudpickle.register_pickle_by_value(ray_faults)
    try:
        yield ray
    finally:
        ray.shutdown()


@pytest.fixture(scope="module")
def pool_copy(source, tmp_path_factory) -> Path:
    """The reference: the process pool's copy with two workers (through staging, as Ray's is)."""
    dst = tmp_path_factory.mktemp("pool") / "isr"
    result = resample_dataset(source, dst, default_offline_selector(source), workers=2, executor="pool")
    assert result.written == list(range(EPISODES))
    return dst


# ── comparing two copies ────────────────────────────────────────────────────────────────


def dataset_files(root: Path) -> dict[str, Path]:
    return {str(p.relative_to(root)): p for p in sorted(root.rglob("*")) if p.is_file()}


def decoded_frames(root: Path, episode_index: int, key: str) -> np.ndarray:
    info = read_info(root)
    row = episode_row(root, episode_index)
    start, end = video_window(row, key)
    return np.stack(list(iter_video_frames(video_file_path(root, info, row, key), start, end, info["fps"])))


def assert_same_copy(copy: Path, reference: Path) -> None:
    """Data and metadata byte for byte; the videos frame for frame (their bytes may differ only
    where an encoder is not deterministic)."""
    files, expected = dataset_files(copy), dataset_files(reference)
    assert sorted(files) == sorted(expected)
    for name, path in files.items():
        if not name.startswith("videos/"):
            assert path.read_bytes() == expected[name].read_bytes(), name
    episodes = len(committed_episodes(reference))
    assert len(committed_episodes(copy)) == episodes
    for k in range(episodes):
        for camera in CAMERAS:
            assert np.array_equal(decoded_frames(copy, k, image_key(camera)),
                                  decoded_frames(reference, k, image_key(camera))), (k, camera)
    assert not staging_root(copy).exists()


def process_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (OSError, IndexError):
        return False
    return state != "Z"  # a zombie has ended


def resample_tasks_running() -> list[int]:
    """Pids of Ray workers on this machine running a resample task (the task name is their title)."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            if proc.name.isdigit() and (proc / "cmdline").read_bytes().startswith(b"ray::" + TASK_NAME_PREFIX.encode()):
                pids.append(int(proc.name))
        except OSError:
            pass
    return [pid for pid in pids if process_alive(pid)]


# ── the tests ───────────────────────────────────────────────────────────────────────────


def test_ray_copy_equals_the_pool_copy(ray_instance, source, pool_copy, tmp_path):
    dst = tmp_path / "isr"
    result = resample_dataset(source, dst, default_offline_selector(source), workers=2, executor="ray")
    assert result.written == list(range(EPISODES)) and result.workers == 2
    assert_same_copy(dst, pool_copy)
    # Nothing left to do: a second run writes nothing (and needs no task).
    again = resample_dataset(source, dst, default_offline_selector(source), workers=2, executor="ray")
    assert again.written == [] and again.already_done == EPISODES


def test_failed_tasks_are_retried(ray_instance, source, pool_copy, tmp_path):
    """Episode 1's worker dies on the first attempt (Ray retries it: max_retries); episode 2 raises
    on the first attempt (the driver resubmits it). The copy is the same."""
    marks = tmp_path / "marks"
    selector = with_fault(default_offline_selector(source), FailingSelector, marks,
                          faults=((1, "exit", 1), (2, "raise", 1)))
    result = resample_dataset(source, tmp_path / "isr", selector, workers=2, executor="ray", retries=1)
    assert result.written == list(range(EPISODES))
    assert attempts_made(marks, 1) == 2 and attempts_made(marks, 2) == 2
    assert_same_copy(tmp_path / "isr", pool_copy)


@REAL_TIME_PROCESSES
def test_a_task_failing_for_good_is_named_and_the_run_resumes(ray_instance, source, pool_copy, tmp_path, capsys):
    dst, marks = tmp_path / "isr", tmp_path / "marks"
    selector = with_fault(default_offline_selector(source), FailingSelector, marks, faults=((2, "raise", 99),))
    with pytest.raises(EpisodeFailedError) as failure:
        resample_dataset(source, dst, selector, workers=2, executor="ray", retries=2)
    message = str(failure.value)
    assert failure.value.episode_index == 2 and failure.value.attempts == 3, message
    assert attempts_made(marks, 2) == 3, message
    assert "episode 2 of" in message and "failed 3 times" in message
    assert "RuntimeError: injected failure 3 of episode 2" in message
    assert "keeps its 2 finished episode(s)" in message and "rerun the same command" in message
    # The episodes before the failed one were appended; nothing half-written is left.
    assert len(committed_episodes(dst)) == 2 and not staging_root(dst).exists()

    # The same command (here: the same settings, without the fault) continues from episode 2.
    code = main(["resample", str(source), str(dst), "--executor", "ray", "--workers", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 0, err
    assert f"2 episode(s) already standardized; {EPISODES - 2} to go" in err
    assert_same_copy(dst, pool_copy)


def test_failure_is_named_by_the_command_line(ray_instance, source, tmp_path, capsys, monkeypatch):
    marks = tmp_path / "marks"
    failing = with_fault(default_offline_selector(source), FailingSelector, marks, faults=((0, "raise", 99),))
    monkeypatch.setattr("app.frontends.cli._selector_from", lambda args, root: failing)
    code = main(["resample", str(source), str(tmp_path / "isr"), "--executor", "ray", "--retries", "1",
                 "--no-progress"])
    err = capsys.readouterr().err
    assert code == 1
    assert "dataset error: episode 0 of" in err and "failed 2 times" in err and "injected failure 2" in err
    assert "Traceback" not in err
    assert not (tmp_path / "isr" / "meta" / "info.json").exists()  # nothing was finished, nothing claimed


def start_blocked_run(source: Path, dst: Path, marks: Path, *extra: str) -> subprocess.Popen:
    """`isr-teleop resample SRC DST --executor ray` in its own process group (as a terminal runs
    it), its selector blocking inside episode 1."""
    # The script runs from tests/: this checkout's packages first, as for `python -m app` from it.
    path = os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])])
    env = dict(os.environ, HF_HUB_OFFLINE="1", PYTHONUNBUFFERED="1", PYTHONPATH=path)
    return subprocess.Popen(
        [sys.executable, str(REPO / "tests" / "ray_faults.py"), "block", "1", str(marks), "--", "resample", str(source),
         str(dst), "--executor", "ray", "--no-progress", *extra],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)


def wait_blocked_after_first_episode(proc: subprocess.Popen, dst: Path, marks: Path) -> int:
    """Episode 0 committed and episode 1's task blocked: the run cannot get further. Its pid."""
    def ready():
        return proc.poll() is not None or ((marks / "blocked.pid").exists() and (dst / "meta" / "info.json").exists()
                                           and len(committed_episodes(dst)) == 1)
    try:
        wait_until(ready, 120, interval=0.02, what="episode 0 committed and episode 1 blocked")
    except AssertionError:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError(proc.communicate(timeout=30)[0].decode()) from None
    assert proc.poll() is None, proc.communicate(timeout=30)[0].decode()
    return int((marks / "blocked.pid").read_text())


@REAL_TIME_PROCESSES
def test_killed_driver_resumes(ray_instance, source, pool_copy, tmp_path):
    """The driver SIGKILLed mid-run on a running cluster (the session's instance, reached by its
    address: it outlives the driver, as a cluster does). Ray ends the dead driver's tasks, and
    rerunning the same command completes the copy."""
    dst, marks = tmp_path / "isr", tmp_path / "marks"
    address = ray_instance.get_runtime_context().gcs_address
    proc = start_blocked_run(source, dst, marks, "--address", address, "--workers", "1")
    blocked = wait_blocked_after_first_episode(proc, dst, marks)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    # Ray ends the tasks of a dead driver (the blocked one included): no writer is left behind.
    wait_until(lambda: not process_alive(blocked) and not resample_tasks_running(), 60,
               what="Ray to end the killed driver's tasks")
    assert len(committed_episodes(dst)) == 1

    result = resample_dataset(source, dst, default_offline_selector(source), workers=2, executor="ray")
    assert result.already_done == 1 and result.written == list(range(1, EPISODES))
    assert_same_copy(dst, pool_copy)


@REAL_TIME_PROCESSES
def test_ctrl_c_cancels_the_tasks_and_leaves_a_resumable_copy(ray_instance, source, pool_copy, tmp_path):
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while episode 1's task is
    blocked, on the run's own local Ray instance (no --address): the blocked task is cancelled (its
    worker ends), the command says how to continue and exits 130, the copy keeps episode 0."""
    dst, marks = tmp_path / "isr", tmp_path / "marks"
    proc = start_blocked_run(source, dst, marks, "--workers", "1")
    blocked = wait_blocked_after_first_episode(proc, dst, marks)
    os.killpg(proc.pid, signal.SIGINT)
    try:
        output = proc.communicate(timeout=150)[0].decode()
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        raise AssertionError("no exit 150 s after Ctrl-C: " + proc.communicate(timeout=30)[0].decode()) from None
    assert proc.returncode == 130, output
    assert "interrupted: " in output and "rerun the same command to continue" in output
    assert "Traceback" not in output
    wait_until(lambda: not process_alive(blocked), 30, what="the cancelled task's worker to end")
    assert len(committed_episodes(dst)) == 1 and not staging_root(dst).exists()

    result = resample_dataset(source, dst, default_offline_selector(source), workers=2, executor="ray")
    assert result.already_done == 1 and result.written == list(range(1, EPISODES))
    assert_same_copy(dst, pool_copy)


def test_the_pool_retries_a_raising_episode_too(source, tmp_path):
    """The retry loop is the executors' common one; with one pool worker it runs in this process."""
    marks = tmp_path / "marks"
    selector = with_fault(default_offline_selector(source), FailingSelector, marks, faults=((1, "raise", 1),))
    result = resample_dataset(source, tmp_path / "isr", selector, workers=1, executor="pool", retries=1)
    assert result.written == list(range(EPISODES)) and attempts_made(marks, 1) == 2
    assert len(committed_episodes(tmp_path / "isr")) == EPISODES


def test_a_worker_that_does_not_see_the_storage_names_its_host(source, tmp_path):
    job = StagingJob(str(source), str(tmp_path / "not-shared" / "episode-000000"), 0,
                     default_offline_selector(source), "h264")
    with pytest.raises(StagingNotSharedError, match=rf"staging directory {tmp_path / 'not-shared'} does not exist "
                                                    rf"on worker host {socket.gethostname()}.*shared storage"):
        build_staging_episode(job)


# ── bad input ───────────────────────────────────────────────────────────────────────────


def test_missing_ray_names_the_extra(source, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as where it is not installed
    code = main(["resample", str(source), str(tmp_path / "isr"), "--executor", "ray", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and "--executor ray needs Ray" in err and "pip install 'isr-teleop[cluster]'" in err
    assert not (tmp_path / "isr").exists()
    with pytest.raises(ExecutorUnavailableError, match=r"isr-teleop\[cluster\]"):
        resample_dataset(source, tmp_path / "isr", default_offline_selector(source), executor="ray")
    assert not (tmp_path / "isr").exists()


def test_unreachable_or_malformed_address_is_named(source, tmp_path, capsys):
    with socket.socket() as unused:  # a port nobody listens on: bound, never listening
        unused.bind(("127.0.0.1", 0))
        port = unused.getsockname()[1]
        code = main(["resample", str(source), str(tmp_path / "isr"), "--executor", "ray", "--address",
                     f"127.0.0.1:{port}", "--no-progress"])
    err = capsys.readouterr().err
    assert code == 2 and f"cannot reach the Ray cluster at 127.0.0.1:{port}" in err and "ray start --head" in err
    code = main(["resample", str(source), str(tmp_path / "isr"), "--executor", "ray", "--address", "headnode",
                 "--no-progress"])
    assert code == 2 and "--address 'headnode': give 'auto'" in capsys.readouterr().err
    code = main(["resample", str(source), str(tmp_path / "isr"), "--address", "auto", "--no-progress"])
    assert code == 2 and "--address names a Ray cluster; it needs --executor ray" in capsys.readouterr().err
    code = main(["resample", str(source), str(tmp_path / "isr"), "--executor", "ray", "--retries", "-1",
                 "--no-progress"])
    assert code == 2 and "--retries must be 0 or more" in capsys.readouterr().err
    assert not (tmp_path / "isr").exists()
