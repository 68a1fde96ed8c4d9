"""The operator's TUI.

Snapshot tests drive the app with a fake session that returns fixed values, so every run draws
the same screen. One live test drives a full collection on the simulated rig by key presses —
engage, record, save, discard and re-record, e-stop, quit — and then checks the datasets on disk.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import os
import time
import uuid
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from app.config import load_config, with_overrides
from app.mapping import JointMapping
from app.session import EpisodeRecord, Snapshot
from app.tui.app import MainScreen, QuitDialog, TaskDialog, TeleopApp
from app.tui.preview import build_preview, isr_params
from app.tui.widgets import EpisodeTable, IsrPreviewPanel, JointPanel, MessageLog, StateBanner

SIZE = (150, 46)

# --------------------------------------------------------------------------- a fake session
LEADER_POSE = np.array([0.35, 0.15, -1.40, 0.05, -1.19, 0.30])  # J2 near, J5 at a limit


def _leader(connected=True, stale=False):
    stats = SimpleNamespace(connected=connected, achieved_hz=200.0, sample_age_s=0.004 if not stale else 1.8,
                            stale=stale, timeouts=3, resyncs=0, rejected_implausible=0, port_errors=0,
                            reconnects=0, last_error=None)
    info = SimpleNamespace(serial="ADLS2026SIM00001", firmware="6.1.0", protocol="g3")
    return SimpleNamespace(stats=lambda: stats, info=info)


def _follower(estopped=False):
    state = SimpleNamespace(stale=False, stale_reason=None, estopped=estopped, rates_hz={0x2A5: 200.0},
                            feedback_age_s=0.003)
    stats = SimpleNamespace(malformed_frames=0, error_frames=0, send_errors=0, bus_receive_errors=0,
                            clamped_commands=0, refused_commands=0, last_send_error=None)
    return SimpleNamespace(state=lambda: state, stats=lambda: stats, firmware="S-V1.8-8", connected=True)


def _camera(status="streaming", error=None):
    stats = SimpleNamespace(status=status, achieved_fps=30.0 if status == "streaming" else 0.0,
                            latest_age_s=0.012 if status == "streaming" else 2.4, dropped=0, last_error=error)
    return SimpleNamespace(stats=lambda: stats)


def _saved(number, index, frames, isr_frames):
    return EpisodeRecord(number=number, started_at=0.0, state="saved", episode_index=index, frames=frames,
                         duration_s=frames / 30.0, isr_frames=isr_frames)


class FakeSession:
    """The Session interface the TUI uses, frozen in one scenario."""

    def __init__(self, scenario: str = "idle"):
        config = with_overrides(load_config(), root=Path("/lab/data"), name="pick_place")
        self.config = config
        self.mapping = JointMapping(config.mapping, config.gripper)
        self.scenario = scenario
        self.commands: list[str] = []
        self.closed_with: tuple | None = None
        cameras = {"front": _camera(), "wrist": _camera()}
        leader = _leader()
        self.state = "idle"
        self.elapsed = 0.0
        self.episodes: list[EpisodeRecord] = []
        self.isr_progress = None
        self.messages = ["connected: leader ADLS2026SIM00001 fw 6.1.0, follower S-V1.8-8, cameras front, wrist"]
        follower_estopped = False
        if scenario == "recording":
            self.state, self.elapsed = "recording", 12.4
            self.episodes = [_saved(1, 0, 412, 63), _saved(2, 1, 388, 58),
                             EpisodeRecord(number=3, started_at=0.0, frames=372, duration_s=12.4)]
            self.messages += ["engaged: the follower tracks the leader", "episode 2 saved as index 1 (388 frames, 0.41 s)",
                              "recording episode 3"]
        elif scenario == "saved":
            self.state = "teleop"
            self.episodes = [_saved(1, 0, 412, 63), _saved(2, 1, 388, None)]
            self.isr_progress = (1, 120, 388)
            self.messages += ["episode 1 saved as index 0 (412 frames, 0.44 s)",
                              "episode 2 saved as index 1 (388 frames, 0.41 s)"]
        elif scenario == "estop":
            self.state = "estop"
            follower_estopped = True
            aborted = EpisodeRecord(number=2, started_at=0.0, state="aborted", frames=150, duration_s=5.0,
                                    message="emergency stop")
            self.episodes = [_saved(1, 0, 412, 63), aborted]
            self.messages += ["recording episode 2", "episode 2: emergency stop",
                              "EMERGENCY STOP: the follower is stopped; reset to continue"]
        elif scenario == "camera_fault":
            self.state = "teleop"
            cameras["wrist"] = _camera("unplugged", "end of stream: the source returned no frame (unplugged?)")
            fault = ("camera 'wrist' is stale (frame age 0.31 s); episode aborted — check its cable and "
                     "connection")
            aborted = EpisodeRecord(number=2, started_at=0.0, state="aborted", frames=95, duration_s=3.2,
                                    message=fault)
            self.episodes = [_saved(1, 0, 412, 63), aborted]
            self.messages += ["recording episode 2", f"episode 2: {fault}", fault]
        self.rig = SimpleNamespace(leader=leader, follower=_follower(follower_estopped), cameras=cameras,
                                   describe=lambda: {"simulated": True})
        self.task = config.task

    # lifecycle: nothing to open in a fake
    def open(self):
        pass

    def start_loop(self):
        pass

    def close(self, *, save_in_progress=True, wait_for_copies=True):
        self.closed_with = (save_in_progress, wait_for_copies)

    def command(self, name, **_):
        self.commands.append(name)

    def set_task(self, task):
        if not task.strip():
            raise ValueError("the task description must not be empty")
        self.config = dataclasses.replace(self.config, task=task.strip())

    def snapshot(self) -> Snapshot:
        moving = self.state in ("teleop", "recording")
        follower = LEADER_POSE - 0.01 if moving else LEADER_POSE * 0.0 + np.array([0, 0.2, -0.2, 0, 0, 0])
        command = LEADER_POSE if moving else follower
        pending = sum(1 for e in self.episodes if e.state == "saved" and e.isr_frames is None)
        return Snapshot(
            state=self.state, task=self.config.task, episode_elapsed_s=self.elapsed,
            leader_joints=self.mapping.leader_joints(LEADER_POSE), leader_gripper=0.42, leader_age_s=0.004,
            follower_joints=follower, follower_gripper=0.0294 if moving else 0.07, follower_age_s=0.003,
            command_joints=command, command_gripper=0.0294 if moving else 0.07, loop_hz=30.0,
            period_error_p99_ms=2.9, overruns=0, saved_episodes=sum(e.state == "saved" for e in self.episodes),
            isr_pending=pending, isr_progress=self.isr_progress, episodes=list(self.episodes),
            messages=list(self.messages), ready=pending == 0 and self.state not in ("recording", "saving"))


def synthetic_preview(episode_index: int):
    """A pick-and-place path with a pause and a slow approach, resampled by ISR: fixed numbers."""
    import isr

    fps = 30
    waypoints = np.array([[0.22, 0.0, 0.22], [0.30, 0.10, 0.13], [0.30, 0.10, 0.03], [0.30, 0.10, 0.13],
                          [0.25, -0.12, 0.13], [0.25, -0.12, 0.035], [0.22, 0.0, 0.22]])
    durations = [2.0, 1.8, 0.6, 2.4, 1.2, 2.0]
    pieces, grip = [], []
    for k, duration in enumerate(durations):
        s = np.linspace(0.0, 1.0, int(duration * fps), endpoint=False)
        s = s ** 3 * (10 - 15 * s + 6 * s ** 2)
        pieces.append(waypoints[k] + s[:, None] * (waypoints[k + 1] - waypoints[k]))
        grip.append(np.full(len(s), 0.4 if 2 <= k <= 4 else 1.0))
        if k == 1:  # the operator hesitates above the block
            pieces.append(np.repeat(waypoints[k + 1][None, :], 40, axis=0))
            grip.append(np.full(40, 1.0))
    positions = np.concatenate(pieces)
    gripper = np.concatenate(grip)
    times = np.arange(len(positions)) / fps
    params = isr_params(load_config().isr)
    kept = isr.resample(positions, times, params=params, gripper=gripper, keyframes="constrained").indices
    return build_preview(episode_index, positions, times, kept, gripper, params=params, fps=fps,
                         meta={"cost": 1.234, "keyframes": "constrained"})


def fake_app(scenario: str) -> TeleopApp:
    return TeleopApp(FakeSession(scenario), preview_loader=synthetic_preview, sub_title="pick_place · simulated rig")


async def settle(pilot) -> None:
    """Lets the refresh timers run and the preview worker finish."""
    await pilot.pause(0.3)
    await pilot.app.workers.wait_for_complete()
    await pilot.pause(0.1)


# --------------------------------------------------------------------------- snapshots
@pytest.mark.parametrize("scenario", ["idle", "recording", "saved", "estop", "camera_fault"])
def test_main_screen_snapshot(snap_compare, scenario):
    assert snap_compare(fake_app(scenario), terminal_size=SIZE, run_before=settle)


# --------------------------------------------------------------------------- keys on the fake session
def run_async(test):
    """Runs an async test on a fresh event loop (no pytest asyncio plugin needed)."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        return asyncio.run(test(*args, **kwargs))

    return wrapper


async def _running(pilot):
    await pilot.pause(0.2)
    assert pilot.app.phase == "running"


@run_async
async def test_keys_send_the_session_commands():
    app = fake_app("idle")
    session = app.session
    async with app.run_test(size=SIZE) as pilot:
        await _running(pilot)
        await pilot.press("e", "space", "right", "r", "x")
        assert session.commands == ["engage", "toggle", "save", "reset", "estop"]
        session.commands.clear()
        await pilot.press("left")  # not recording: nothing is discarded, nothing starts
        assert session.commands == []
        session.state = "recording"
        await pilot.pause(0.2)
        await pilot.press("left")
        assert session.commands == ["discard", "start"]
        session.commands.clear()
        session.state = "teleop"
        await pilot.pause(0.2)
        await pilot.press("e")
        assert session.commands == ["disengage"]


@run_async
async def test_task_dialog_sets_the_task_and_estop_works_while_it_is_open():
    app = fake_app("idle")
    session = app.session
    async with app.run_test(size=SIZE) as pilot:
        await _running(pilot)
        await pilot.press("t")
        assert isinstance(app.screen, TaskDialog)
        await pilot.press("ctrl+u", *"Stack the box", "space")  # typed text keeps its x and space
        assert "estop" not in session.commands and "toggle" not in session.commands
        await pilot.press("ctrl+x")
        assert session.commands == ["estop"]
        await pilot.press("backspace", "enter")
        assert not isinstance(app.screen, TaskDialog)
        assert session.config.task == "Stack the box"
        await pilot.pause(0.2)
        assert "Stack the box" in str(app.screen.query_one("#figures").render())


@run_async
async def test_quit_while_recording_asks_and_saves():
    app = fake_app("recording")
    session = app.session
    async with app.run_test(size=SIZE) as pilot:
        await _running(pilot)
        await pilot.press("escape")
        assert isinstance(app.screen, QuitDialog)
        await pilot.press("escape")  # Esc in the dialog: keep recording
        assert isinstance(app.screen, MainScreen) and session.closed_with is None
        await pilot.press("ctrl+q")  # Textual's own quit key asks too
        assert isinstance(app.screen, QuitDialog)
        await pilot.press("x")  # the e-stop also works over the dialog
        assert session.commands == ["estop"]
        await pilot.press("s")
        await pilot.pause(0.3)
    assert session.closed_with == (True, True)
    assert app.return_code == 0


@run_async
async def test_quit_when_nothing_is_pending_closes_at_once():
    app = fake_app("idle")
    async with app.run_test(size=SIZE) as pilot:
        await _running(pilot)
        await pilot.press("q")
        await pilot.pause(0.3)
    assert app.session.closed_with == (False, True)


class FailingSession(FakeSession):
    def open(self):
        raise RuntimeError("leader: cannot open /dev/ttyACM0: [Errno 2] No such file or directory")


@run_async
async def test_startup_failure_shows_the_error_not_a_traceback():
    app = TeleopApp(FailingSession("idle"), preview_loader=synthetic_preview, sub_title="")
    async with app.run_test(size=SIZE) as pilot:
        await pilot.pause(0.3)
        message = str(app.screen.query_one("#startup-message").render())
        assert "cannot open /dev/ttyACM0" in message
        await pilot.press("q")
        await pilot.pause(0.3)
    assert app.session.closed_with is not None
    assert app.return_code == 1


# --------------------------------------------------------------------------- the simulated rig, live
def live_config(root: Path):
    config = with_overrides(load_config(), root=root, name="tui_live")
    # Small frames, and staleness limits that tolerate a loaded 2-core host: faults are not what
    # this test is about (the fake-session snapshots show them).
    cameras = tuple(dataclasses.replace(c, width=320, height=240, stale_after_s=2.0 if c.name == "wrist" else 4.0)
                    for c in config.cameras)
    return dataclasses.replace(
        config,
        cameras=cameras,
        leader=dataclasses.replace(config.leader, stale_after_s=3.0),
        follower=dataclasses.replace(config.follower, channel=f"tui-test-{uuid.uuid4().hex[:8]}",
                                     feedback_timeout_s=4.0),
        # The synthetic operator never presses the leader's buttons: only the keys drive the session.
        operator=dataclasses.replace(config.operator, idle_s=1000.0),
        safety=dataclasses.replace(config.safety, engage_ramp_s=0.5),
    )


async def wait_for(pilot, predicate, what: str, timeout: float = 30.0) -> None:
    started = deadline = time.monotonic()
    deadline += timeout
    while not predicate():
        if time.monotonic() > deadline:
            messages = pilot.app.session.snapshot().messages[-8:]
            raise AssertionError(f"timed out waiting for {what}; session messages: {messages}")
        await pilot.pause(0.1)
    print(f"{what}: {time.monotonic() - started:.1f} s")


@pytest.fixture()
def keys_without_idle_wait(monkeypatch):
    """Pilot.press waits, after each key, for the process to go idle (at most 1 s, twice). A process
    running the 30 Hz tick, camera threads and the dataset writer never does, so every key would
    cost 2 s; a short sleep is enough for the app to take the key before the test looks."""
    import textual.app

    async def brief_pause(min_sleep: float = 0.0, max_sleep: float = 1.0) -> None:
        await asyncio.sleep(0.02)

    monkeypatch.setattr(textual.app, "wait_for_idle", brief_pause)


@run_async
async def test_full_collection_on_the_simulated_rig(tmp_path, keys_without_idle_wait):
    from app.session import Session
    from app.standardize import read_episode

    config = live_config(tmp_path)
    session = Session(config)
    app = TeleopApp(session)
    snap = session.snapshot
    screen = app.main_screen
    async with app.run_test(size=SIZE) as pilot:
        await wait_for(pilot, lambda: app.phase != "connecting", "the session to open", 90)
        assert app.phase == "running", session.messages
        await pilot.pause(0.6)
        rig_text = str(screen.query_one("#rig").render())
        assert "ADLS2026SIM00001" in str([r.identity for r in screen.query_one("#rig").rows]), rig_text

        # The task for this run, typed in the dialog.
        await pilot.press("t", "ctrl+u", *"Stack the red block", "enter")
        await wait_for(pilot, lambda: session.config.task == "Stack the red block", "the task")

        await pilot.press("e")
        await wait_for(pilot, lambda: snap().state == "teleop", "engaged")

        # Episode 1: record, save (→).
        await pilot.press("space")
        await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 30, "episode 1")
        assert screen.query_one(StateBanner).state == "recording"
        await pilot.press("right")
        await wait_for(pilot, lambda: snap().episodes[0].state == "saved", "episode 1 saved")

        # Episode 2: record, then ← discards it and records it again as episode 3, saved.
        await pilot.press("space")
        await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 10, "episode 2")
        await pilot.press("left")
        await wait_for(pilot, lambda: len(snap().episodes) == 3 and snap().state == "recording", "re-recording")
        assert snap().episodes[1].state == "discarded"
        await wait_for(pilot, lambda: snap().episodes[-1].frames >= 30, "episode 3")
        await pilot.press("right")
        await wait_for(pilot, lambda: snap().episodes[2].state == "saved", "episode 3 saved")

        # The preview of a standardized copy appears once it is written, with the copy's figures.
        panel = screen.query_one(IsrPreviewPanel)
        await wait_for(pilot, lambda: panel.preview is not None, "the ISR preview", 60)
        shown_preview = panel.preview
        record = snap().episodes[0 if shown_preview.episode_index == 0 else 2]
        assert shown_preview.raw_frames == record.frames
        assert shown_preview.kept_frames == record.isr_frames
        assert screen.query_one(JointPanel).size.height >= 8  # the live views keep their size

        # The wrist camera's cable is pulled while recording: the episode is aborted, the screen
        # says what happened and what to do, and c brings the camera back.
        await pilot.press("space")
        await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 5, "episode 4")
        session.rig.sim.camera_sources["wrist"].close()
        await wait_for(pilot, lambda: snap().episodes[-1].state == "aborted", "the abort")
        alerts = screen.query_one("#alerts")
        await wait_for(pilot, lambda: any("camera wrist unplugged" in a for a in alerts.alerts), "the alert")
        await wait_for(pilot, lambda: any("camera 'wrist' is stale" in line
                                          for line in screen.query_one(MessageLog).lines), "the message")
        await pilot.press("c")
        await wait_for(pilot, lambda: session.rig.cameras["wrist"].stats().status == "streaming", "the camera")
        await wait_for(pilot, lambda: not any("camera" in a for a in alerts.alerts), "the alert to clear")
        await pilot.press("space")  # the first press after an abort acknowledges it (as the leader's button)
        await wait_for(pilot, lambda: "abort acknowledged" in snap().messages[-1], "the acknowledgement")

        # E-stop, then reset.
        await pilot.press("x")
        await wait_for(pilot, lambda: snap().state == "estop", "the e-stop")
        await pilot.pause(0.3)
        assert any("EMERGENCY STOP" in a for a in screen.query_one("#alerts").alerts)
        await pilot.press("r")
        await wait_for(pilot, lambda: snap().state == "idle", "the reset")

        # Record once more and quit while recording: the dialog asks, d discards it, then the
        # session closes after writing every standardized copy.
        await pilot.press("space")
        await wait_for(pilot, lambda: snap().state == "recording", "episode 5")
        await pilot.press("q")
        await wait_for(pilot, lambda: isinstance(app.screen, QuitDialog), "the quit dialog")
        await pilot.press("d")
        await wait_for(pilot, lambda: session.state.value == "disconnected", "the session to close", 90)
        await pilot.pause(0.2)

        shown = screen.query_one(EpisodeTable).rows
        assert [r.state for r in shown[:3]] == ["saved", "discarded", "saved"]
        assert any("saved as index 1" in line for line in screen.query_one(MessageLog).lines) or \
            any("saved as index 1" in m for m in session.messages)
    assert app.return_code == 0

    records = [e for e in session.episodes if e.state == "saved"]
    assert [e.episode_index for e in records] == [0, 1]
    assert all(e.isr_frames is not None for e in records)
    for record in records:
        raw = read_episode(config.raw_dir, record.episode_index)
        copy = read_episode(config.isr_dir, record.episode_index)
        assert raw.length == record.frames
        assert copy.length == record.isr_frames
        assert raw.task == copy.task == "Stack the red block"
        kept = np.asarray(copy.columns["source_frame_index"]).reshape(-1)
        assert kept[0] == 0 and kept[-1] == raw.length - 1

    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    for directory in (config.raw_dir, config.isr_dir):
        dataset = LeRobotDataset(f"local/{directory.name}", root=directory)
        assert dataset.meta.total_episodes == 2


# --------------------------------------------------------------------------- views
def test_limit_levels_by_share_of_the_range():
    from app.tui.widgets import limit_level

    assert limit_level(0.0, -1.0, 1.0) == "ok"
    assert limit_level(0.9, -1.0, 1.0) == "near"  # 5 % of the range from the limit
    assert limit_level(-0.99, -1.0, 1.0) == "at"
    assert limit_level(1.2, -1.0, 1.0) == "at"  # beyond it
    assert limit_level(None, -1.0, 1.0) == "ok"


def test_episode_rows_name_the_copy_being_written():
    from app.tui.widgets import episode_rows

    snapshot = FakeSession("saved").snapshot()
    snapshot.episodes.append(_saved(3, 2, 300, None))
    snapshot.isr_progress = (None, 40, 388)  # a worker that does not say which episode
    copies = [row.copy for row in episode_rows(snapshot)]
    assert copies == ["written", "writing 40/388", "queued"]


def test_alerts_say_what_to_do():
    from app.tui.widgets import rig_alerts, rig_rows

    session = FakeSession("camera_fault")
    session.rig.leader = _leader(stale=True)
    alerts = rig_alerts(rig_rows(session.rig, session.config), "teleop")
    assert any("leader stale" in a and "USB cable" in a for a in alerts)
    assert any("camera wrist unplugged" in a and "press c" in a for a in alerts)
    assert rig_alerts(rig_rows(FakeSession("idle").rig, session.config), "estop")[0].startswith("EMERGENCY STOP")
