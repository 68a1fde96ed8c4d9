"""Safety of the control tick, driven tick by tick with a fake clock and fake devices:
engage ramp, step limit, stale-leader hold, joint limits, e-stop from every state, and the
abort of an episode whose camera or follower goes stale."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pytest

from app.config import load_config
from app.recording.mapping import JointMapping
from app.recording.session import Session, SessionState
from drivers.alicia_d import LeaderSample
from drivers.cameras import CameraFrame
from drivers.piper import FollowerState

CONFIG = load_config()
PERIOD = CONFIG.period_s
STEP = np.asarray(CONFIG.safety.max_step_rad)
MAPPING = JointMapping(CONFIG.mapping, CONFIG.gripper)


class FakeLeader:
    def __init__(self):
        self.sample: LeaderSample | None = None
        self.presses = 0
        self.seq = 0

    def set(self, follower_joints, t, gripper=1.0, left=True):
        self.seq += 1
        self.sample = LeaderSample(joints_rad=MAPPING.leader_joints(np.asarray(follower_joints, float)),
                                   gripper=gripper, left_button=left, right_button=False,
                                   t_monotonic=t, seq=self.seq)

    def latest(self):
        return self.sample

    def pop_right_presses(self):
        n, self.presses = self.presses, 0
        return n


class FakeFollower:
    def __init__(self, joints):
        self.joints = np.asarray(joints, float)
        self.gripper = 0.0
        self.commands: list[np.ndarray] = []
        self.estops = 0
        self.recovered = 0
        self.stale = False
        self.t = 0.0

    def state(self):
        return FollowerState(joints_rad=self.joints.copy(), gripper_m=self.gripper, ctrl_mode=1, arm_status=0,
                             error_bits=0, enabled_mask=0x3F, feedback_age_s=0.005, rates_hz={},
                             stale=self.stale, stale_reason="no feedback for 0.2 s" if self.stale else None,
                             t_monotonic=self.t)

    def command(self, joints, gripper):
        self.commands.append(np.asarray(joints, float).copy())
        self.joints = np.asarray(joints, float).copy()  # a perfect follower
        self.gripper = gripper
        return True

    def emergency_stop(self):
        self.estops += 1

    def recover(self):
        self.recovered += 1
        return self.state()


class FakeCamera:
    def __init__(self):
        self.index = 0
        self.t = 0.0
        self.image = np.zeros((480, 640, 3), np.uint8)

    def latest(self):
        return CameraFrame(image=self.image, t_monotonic=self.t, index=self.index)

    def latest_by(self, t_monotonic):
        return self.latest()

    def newest_arrival(self):
        return self.t

    def wait_for_frame(self, after_index=-1, timeout=None):
        return None  # a fake camera never delivers between ticks


@dataclass
class FakeRig:
    leader: FakeLeader
    follower: FakeFollower
    cameras: dict
    mapping: JointMapping = MAPPING
    is_connected: bool = True
    config: object = CONFIG
    sim: object = None

    def describe(self):
        return {"simulated": "fake"}

    def connect(self, **_):
        pass

    def disconnect(self):
        pass


@dataclass
class FakeRecorder:
    frames: list = field(default_factory=list)
    begun: int = 0
    ended: list = field(default_factory=list)

    def begin(self, task):
        self.begun += 1

    def add(self, frame):
        self.frames.append(frame)
        return True

    def end(self, *, save, reason="", timing=None):
        self.ended.append((save, reason))


REST = np.array([0.0, 0.2, -0.2, 0.0, 0.0, 0.0])
POSE = np.array([0.6, 1.2, -0.9, 0.3, -0.3, 0.5])


@pytest.fixture()
def rig():
    return FakeRig(FakeLeader(), FakeFollower(REST), {"front": FakeCamera(), "wrist": FakeCamera()})


@pytest.fixture()
def session(rig):
    s = Session(CONFIG, rig=rig)
    s.recorder = FakeRecorder()
    s.connect()
    return s


class Clock:
    def __init__(self, rig):
        self.t = 100.0
        self.rig = rig

    def tick(self, session, n=1, leader_pose=None, fresh_leader=True):
        for _ in range(n):
            self.t += PERIOD
            if leader_pose is not None and fresh_leader:
                self.rig.leader.set(leader_pose, self.t - 0.002)
            self.rig.follower.t = self.t - 0.003
            for cam in self.rig.cameras.values():
                cam.index += 1
                cam.t = self.t - 0.01
            session.tick(self.t)


def assert_no_jump(commands, start):
    previous = start
    for c in commands:
        assert np.all(np.abs(c - previous) <= STEP + 1e-9), "a command jumped"
        assert np.all(c >= np.asarray(CONFIG.safety.joint_min_rad) - 1e-12)
        assert np.all(c <= np.asarray(CONFIG.safety.joint_max_rad) + 1e-12)
        previous = c


def test_idle_holds_the_follower(session, rig):
    clock = Clock(rig)
    clock.tick(session, 10, leader_pose=POSE)
    assert session.state == SessionState.IDLE
    assert all(np.allclose(c, REST) for c in rig.follower.commands)


def test_engage_ramps_smoothly_to_the_leader(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    session.command("engage")
    ramp_ticks = int(CONFIG.safety.engage_ramp_s / PERIOD)
    clock.tick(session, ramp_ticks + 30, leader_pose=POSE)
    assert session.state == SessionState.TELEOP
    commands = rig.follower.commands
    assert_no_jump(commands, REST)
    assert np.allclose(commands[-1], POSE, atol=1e-9)
    # The ramp starts gently: the first engaged steps are far below the step limit.
    first_steps = np.abs(commands[2] - commands[1])
    assert first_steps.max() < 0.2 * STEP.min()


def test_a_start_refused_for_stale_feedback_is_not_kept_for_a_later_engage(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    rig.follower.stale = True
    session.command("start")  # from idle: engage first, refused while the feedback is stale
    clock.tick(session, 2, leader_pose=POSE)
    assert session.state == SessionState.IDLE
    assert any("cannot engage" in m for m in session.messages)
    rig.follower.stale = False
    session.command("engage")  # a plain engage later engages, and records nothing
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 30, leader_pose=POSE)
    assert session.state == SessionState.TELEOP and session.recorder.begun == 0


def test_step_limit_when_the_leader_jumps(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=REST)
    session.command("engage")
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 5, leader_pose=REST)
    assert session.state == SessionState.TELEOP
    start = rig.follower.commands[-1]
    n = len(rig.follower.commands)
    clock.tick(session, 40, leader_pose=POSE)  # the leader "teleports"
    assert_no_jump(rig.follower.commands[n:], start)
    assert np.allclose(rig.follower.commands[-1], POSE)


def test_joint_limits_clamp_the_mapped_pose(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=REST)
    session.command("engage")
    beyond = np.array([3.5, 3.5, 0.5, 2.5, 2.0, 3.0])  # every joint beyond its limit
    clock.tick(session, 200, leader_pose=beyond)
    final = rig.follower.commands[-1]
    assert np.allclose(final, np.clip(beyond, CONFIG.safety.joint_min_rad, CONFIG.safety.joint_max_rad))
    assert_no_jump(rig.follower.commands, REST)


def test_stale_leader_holds_the_follower(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=REST)
    session.command("engage")
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 5, leader_pose=REST)
    clock.tick(session, 5, leader_pose=POSE)
    held = rig.follower.commands[-1].copy()
    n = len(rig.follower.commands)
    clock.tick(session, 30, leader_pose=POSE, fresh_leader=False)  # no new samples: they age out
    after = rig.follower.commands[n:]
    stale_from = int(np.ceil(CONFIG.leader.stale_after_s / PERIOD))
    assert all(np.allclose(c, after[stale_from]) for c in after[stale_from:])
    assert not np.allclose(after[-1], POSE)  # it stopped short of the leader's last pose
    assert np.all(np.abs(after[stale_from] - held) <= (stale_from + 1) * STEP)


def test_deadman_required_holds_without_left_button(rig):
    from dataclasses import replace

    config = replace(CONFIG, leader=replace(CONFIG.leader, require_deadman=True))
    session = Session(config, rig=rig)
    session.recorder = FakeRecorder()
    session.connect()
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=REST)
    session.command("engage")
    for _ in range(120):
        clock.t += PERIOD
        rig.leader.set(POSE, clock.t, left=False)
        session.tick(clock.t)
    assert all(np.allclose(c, REST) for c in rig.follower.commands)


@pytest.mark.parametrize("state_name", ["idle", "engaging", "teleop", "recording"])
def test_estop_from_every_state(session, rig, state_name):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    if state_name != "idle":
        session.command("engage")
        clock.tick(session, 3, leader_pose=POSE)
    if state_name in ("teleop", "recording"):
        clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 40, leader_pose=POSE)
        assert session.state == SessionState.TELEOP
    if state_name == "recording":
        session.command("start")
        clock.tick(session, 5, leader_pose=POSE)
        assert session.state == SessionState.RECORDING
    assert session.state.value == state_name
    session.command("estop")
    assert rig.follower.estops == 1  # sent at once, not at the next tick
    n = len(rig.follower.commands)
    clock.tick(session, 30, leader_pose=POSE)
    assert session.state == SessionState.ESTOP
    assert len(rig.follower.commands) == n  # no motion command after the stop
    if state_name == "recording":
        assert session.recorder.ended == [(False, "emergency stop")]
        assert session.episodes[-1].state == "aborted"
    session.command("start")
    clock.tick(session, 3, leader_pose=POSE)
    assert session.state == SessionState.ESTOP  # ignored until reset
    session.command("reset")
    clock.tick(session, 1, leader_pose=POSE)
    assert session.state == SessionState.IDLE and rig.follower.recovered == 1


def test_recording_writes_one_frame_per_tick(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    session.command("start")  # from idle: engages first, then records
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 60, leader_pose=POSE)
    assert session.state == SessionState.RECORDING
    frames = session.recorder.frames
    assert len(frames) > 0
    n = len(frames)
    clock.tick(session, 17, leader_pose=POSE)
    assert len(frames) == n + 17
    frame = frames[-1]
    assert frame["observation.state"].dtype == np.float32 and frame["observation.state"].shape == (7,)
    assert np.allclose(frame["action"][:6], rig.follower.commands[-1], atol=1e-6)
    assert frame["capture_time_ns"].dtype == np.int64 and frame["capture_time_ns"].shape == (4,)
    assert frame["observation.ee_pos"].shape == (3,)
    assert set(k for k in frame if k.startswith("observation.images.")) == {
        "observation.images.front", "observation.images.wrist"}
    rig.leader.presses = 1  # the right button saves
    clock.tick(session, 1, leader_pose=POSE)
    assert session.recorder.ended == [(True, "")]
    assert session.state == SessionState.SAVING


def test_stale_camera_aborts_the_episode(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    session.command("start")
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 60, leader_pose=POSE)
    assert session.state == SessionState.RECORDING
    rig.cameras["wrist"].t = clock.t - 5.0
    clock.t += PERIOD
    rig.leader.set(POSE, clock.t)
    session.tick(clock.t)
    assert session.state == SessionState.TELEOP  # the application keeps running
    assert session.episodes[-1].state == "aborted"
    assert "camera 'wrist' is stale" in session.messages[-1]
    assert session.recorder.ended[-1][0] is False
    # The operator's next button press is the "stop" they planned: it acknowledges the abort.
    rig.leader.presses = 1
    clock.tick(session, 1, leader_pose=POSE)
    assert session.state == SessionState.TELEOP and "abort acknowledged" in session.messages[-1]
    rig.leader.presses = 1
    clock.tick(session, 1, leader_pose=POSE)
    assert session.state == SessionState.RECORDING


def test_stale_follower_aborts_the_episode(session, rig):
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    session.command("start")
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 60, leader_pose=POSE)
    rig.follower.stale = True
    clock.tick(session, 1, leader_pose=POSE)
    assert session.state == SessionState.TELEOP
    assert "follower feedback lost" in session.messages[-1]


def _recording(session, rig) -> Clock:
    """The session recording, past its engage ramp, on a fake clock."""
    clock = Clock(rig)
    clock.tick(session, 1, leader_pose=POSE)
    session.command("start")
    clock.tick(session, int(CONFIG.safety.engage_ramp_s / PERIOD) + 60, leader_pose=POSE)
    assert session.state == SessionState.RECORDING
    return clock


def _next_tick_with_a_fresh_wrist_frame(session, rig, clock: Clock) -> None:
    clock.t += PERIOD
    rig.leader.set(POSE, clock.t)
    rig.follower.t = clock.t
    rig.cameras["wrist"].index += 1
    rig.cameras["wrist"].t = clock.t - 0.01
    session.tick(clock.t)


def test_a_frame_due_within_jitter_is_waited_for_not_repeated(session, rig):
    clock = _recording(session, rig)
    late = rig.cameras["front"]
    waited = []

    def next_frame(after_index=-1, timeout=None):
        waited.append(timeout)
        return CameraFrame(image=late.image, t_monotonic=clock.t + 0.002, index=after_index + 1)

    late.wait_for_frame = next_frame
    # The front camera does not advance: its next frame is a millisecond late at this tick.
    _next_tick_with_a_fresh_wrist_frame(session, rig, clock)
    assert waited and waited[0] <= PERIOD / 3
    assert session._timing.camera_repeats["front"] == 0


def test_a_frame_that_arrives_during_the_tick_is_left_for_the_next_one(session, rig):
    # The tick asks for the frame that had arrived by its own start: one coming in while the tick
    # works (e.g. its leader read) belongs to the next tick, so neither tick skips or repeats.
    clock = _recording(session, rig)
    front = rig.cameras["front"]
    asked = []
    recorded_before = front.index
    fresh = CameraFrame(image=front.image, t_monotonic=clock.t + PERIOD - 0.01, index=recorded_before + 1)
    newer = CameraFrame(image=front.image, t_monotonic=clock.t + PERIOD + 0.001, index=recorded_before + 2)

    def latest_by(t_monotonic):
        asked.append(t_monotonic)
        return newer if newer.t_monotonic <= t_monotonic else fresh

    front.latest_by = latest_by
    _next_tick_with_a_fresh_wrist_frame(session, rig, clock)
    assert asked == [clock.t]
    assert session._last_frame_index["front"] == recorded_before + 1
    assert session._timing.camera_skipped["front"] == 0
