"""The operator's TUI, a client of the recording daemon.

Snapshot and key tests attach the real app, through the real socket client, to a stand-in daemon
(:mod:`fake_daemon`) serving fixed snapshots, so every run draws the same screen. The live test
drives a full collection on the simulated rig by key presses against the real daemon — engage,
record, save, discard and re-record, a camera pulled and reconnected, e-stop, quit — and then
checks the datasets on disk.
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
import os
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from fake_daemon import FakeDaemon, fake_rig, saved

from app.config import load_config
from app.frontends.client import DaemonClient
from app.frontends.control import send_command
from app.frontends.tui.app import MainScreen, QuitDialog, StartupErrorScreen, TaskDialog, TeleopApp
from app.frontends.tui.preview import build_preview
from app.frontends.tui.widgets import EpisodeTable, IsrPreviewPanel, JointPanel, MessageLog, StateBanner
from app.recording.snapshot import EpisodeView
from app.standardize.signals import isr_params

SIZE = (150, 46)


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


def run_async(test):
    """Runs an async test on a fresh event loop (no pytest asyncio plugin needed)."""

    @functools.wraps(test)
    def wrapper(*args, **kwargs):
        return asyncio.run(test(*args, **kwargs))

    return wrapper


async def wait_for(pilot, predicate, what: str, timeout: float = 30.0) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            lines = list(pilot.app.message_lines)[-8:]
            raise AssertionError(f"timed out waiting for {what}; messages: {lines}")
        await pilot.pause(0.05)


@pytest.fixture()
def fake_daemon(tmp_path, request):
    scenario = getattr(request, "param", "idle")
    with FakeDaemon(tmp_path / "fake.sock", scenario) as daemon:
        yield daemon


def attached_app(daemon: FakeDaemon, **kwargs) -> TeleopApp:
    client = DaemonClient(daemon.socket_path).start()
    return TeleopApp(client, preview_loader=synthetic_preview, sub_title="pick_place · simulated rig", **kwargs)


async def attached(pilot) -> None:
    """Until the first snapshot and the events sent with it are on the screen."""
    app = pilot.app
    await wait_for(pilot, lambda: app.phase == "running" and app.limits is not None, "the first snapshot")
    await wait_for(pilot, lambda: app.message_lines, "the events")
    await pilot.pause(0.3)  # two refreshes of the screen


# --------------------------------------------------------------------------- snapshots
@pytest.mark.parametrize("scenario", ["idle", "recording", "saved", "estop", "camera_fault", "follower_fault"])
def test_main_screen_snapshot(snap_compare, tmp_path, scenario):
    daemon = FakeDaemon(tmp_path / "fake.sock", scenario).__enter__()
    app = attached_app(daemon)

    async def settle(pilot) -> None:
        await attached(pilot)
        await pilot.app.workers.wait_for_complete()
        await pilot.pause(0.1)

    try:
        assert snap_compare(app, terminal_size=SIZE, run_before=settle)
    finally:
        app.client.close()
        daemon.__exit__()


# --------------------------------------------------------------------------- keys, over the socket
def sent(daemon: FakeDaemon) -> list[str]:
    return daemon.backend.command_names


@run_async
async def test_keys_send_the_daemon_commands(tmp_path):
    with FakeDaemon(tmp_path / "fake.sock") as daemon:
        app = attached_app(daemon)
        async with app.run_test(size=SIZE) as pilot:
            await attached(pilot)
            await pilot.press("e", "space", "right", "r", "x")
            await wait_for(pilot, lambda: len(sent(daemon)) == 5, "five commands")
            assert sent(daemon) == ["engage", "toggle", "save", "reset", "estop"]
            daemon.backend.commands.clear()
            await pilot.press("left")  # not recording: nothing is discarded, nothing starts
            await pilot.pause(0.2)
            assert sent(daemon) == []
            daemon.backend.state = "recording"
            daemon.backend.episodes = (EpisodeView(number=1, state="recording"),)
            await wait_for(pilot, lambda: app.client.snapshot.state == "recording", "recording")
            await pilot.press("left")
            await wait_for(pilot, lambda: len(sent(daemon)) == 2, "discard and start")
            assert sent(daemon) == ["discard", "start"]
            daemon.backend.commands.clear()
            daemon.backend.state = "teleop"
            await wait_for(pilot, lambda: app.client.snapshot.state == "teleop", "teleop")
            await pilot.press("e")
            await wait_for(pilot, lambda: sent(daemon) == ["disengage"], "disengage")
            await pilot.press("c")
            await wait_for(pilot, lambda: sent(daemon)[-1:] == ["reconnect_cameras"], "reconnect")
        app.client.close()


@run_async
async def test_task_dialog_sets_the_task_and_estop_works_while_it_is_open(tmp_path):
    with FakeDaemon(tmp_path / "fake.sock") as daemon:
        app = attached_app(daemon)
        async with app.run_test(size=SIZE) as pilot:
            await attached(pilot)
            await pilot.press("t")
            assert isinstance(app.screen, TaskDialog)
            await pilot.press("ctrl+u", *"Stack the box", "space")  # typed text keeps its x and space
            await pilot.pause(0.1)
            assert "estop" not in sent(daemon) and "toggle" not in sent(daemon)
            await pilot.press("ctrl+x")
            await wait_for(pilot, lambda: sent(daemon) == ["estop"], "the e-stop")
            await pilot.press("backspace", "enter")
            assert not isinstance(app.screen, TaskDialog)
            await wait_for(pilot, lambda: daemon.backend.task == "Stack the box", "the task")
            await wait_for(pilot, lambda: "Stack the box" in str(app.screen.query_one("#figures").render()),
                           "the task on screen")
        app.client.close()


@run_async
async def test_the_terminal_driver_is_told_which_keys_are_the_estop_on_each_screen(tmp_path):
    """What the real terminal driver asks on its input thread before a key reaches the loop: x is the
    e-stop on the main screen and over dialogs, a letter while the task is typed; ctrl+x always."""
    with FakeDaemon(tmp_path / "fake.sock", "recording", launched_by="tui") as daemon:
        app = attached_app(daemon)
        async with app.run_test(size=SIZE) as pilot:
            await attached(pilot)
            assert app.is_estop_key("x") and app.is_estop_key("ctrl+x")
            assert not app.is_estop_key("r") and not app.is_estop_key("X")
            await pilot.press("t")
            assert isinstance(app.screen, TaskDialog)
            assert not app.is_estop_key("x") and app.is_estop_key("ctrl+x")
            await pilot.press("escape")
            await pilot.press("q")
            assert isinstance(app.screen, QuitDialog)
            assert app.is_estop_key("x")
            app.send_estop()  # from this thread, as the driver does from its own
            await wait_for(pilot, lambda: sent(daemon) == ["estop"], "the e-stop")
            await pilot.press("escape")
        app.client.close()


@run_async
async def test_quitting_a_daemon_started_by_the_tui_asks_while_recording_then_shuts_it_down(tmp_path):
    with FakeDaemon(tmp_path / "fake.sock", "recording", launched_by="tui") as daemon:
        app = attached_app(daemon)
        async with app.run_test(size=SIZE) as pilot:
            await attached(pilot)
            await pilot.press("escape")
            assert isinstance(app.screen, QuitDialog)
            await pilot.press("escape")  # Esc in the dialog: keep recording
            assert isinstance(app.screen, MainScreen) and "shutdown" not in sent(daemon)
            await pilot.press("ctrl+q")  # Textual's own quit key asks too
            assert isinstance(app.screen, QuitDialog)
            await pilot.press("x")  # the e-stop also works over the dialog
            await wait_for(pilot, lambda: "estop" in sent(daemon), "the e-stop")
            await pilot.press("s")
            await wait_for(pilot, lambda: "shutdown" in sent(daemon), "the shutdown")
            await wait_for(pilot, lambda: not app.is_running, "the app to exit after the daemon closed", 10)
        app.client.close()
    assert daemon.backend.commands[-1] == ("shutdown", {"mode": "save"})
    assert app.return_code == 0


@run_async
async def test_quitting_an_attached_screen_leaves_the_daemon_running(tmp_path):
    with FakeDaemon(tmp_path / "fake.sock", "recording") as daemon:
        app = attached_app(daemon, detach_on_quit=True)
        async with app.run_test(size=SIZE) as pilot:
            await attached(pilot)
            await pilot.press("q")
            await pilot.pause(0.3)
        app.client.close()
        assert "shutdown" not in sent(daemon)
        assert send_command(daemon.socket_path, "status")["state"] == "recording"  # still serving
        assert app.return_code == 0


@run_async
async def test_daemon_failure_is_shown_with_its_reason(tmp_path):
    with FakeDaemon(tmp_path / "fake.sock") as daemon:
        daemon.backend.events.append("failed", "start-up failed: AliciaDConnectionError: cannot open /dev/ttyACM0",
                                     {"reason": "AliciaDConnectionError: cannot open /dev/ttyACM0"})
        app = attached_app(daemon)
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(pilot, lambda: isinstance(app.screen, StartupErrorScreen), "the error screen")
            assert "cannot open /dev/ttyACM0" in str(app.screen.query_one("#startup-message").render())
            await pilot.press("q")
            await pilot.pause(0.2)
        app.client.close()
    assert app.return_code == 1


class StartingDaemonProcess:
    """The daemon process a TUI launched, still running, its socket not open yet."""
    log_path = "daemon.log"

    def poll(self):
        return None

    def failure_reason(self) -> str:
        return ""


@run_async
async def test_a_daemon_the_tui_started_is_shown_starting_until_its_socket_opens(tmp_path):
    path = tmp_path / "fake.sock"
    client = DaemonClient(path).start()
    app = TeleopApp(client, daemon=StartingDaemonProcess(), preview_loader=synthetic_preview)
    async with app.run_test(size=SIZE) as pilot:
        await wait_for(pilot, lambda: any("starting the recording daemon" in a
                                          for a in app.screen.query_one("#alerts").alerts), "the starting alert")
        assert app.phase == "connecting"
        with FakeDaemon(path, "idle"):  # the daemon opens its socket
            await attached(pilot)
            assert not any("starting the recording daemon" in a for a in app.screen.query_one("#alerts").alerts)
    client.close()


@run_async
async def test_connection_loss_is_shown_and_the_screen_reattaches(tmp_path):
    path = tmp_path / "fake.sock"
    daemon = FakeDaemon(path, "recording").__enter__()
    app = attached_app(daemon)
    async with app.run_test(size=SIZE) as pilot:
        await attached(pilot)
        daemon.__exit__()  # the daemon's socket goes away (the daemon restarting)
        await wait_for(pilot, lambda: app.phase == "lost", "the lost connection")
        await wait_for(pilot, lambda: any("connection to the recording daemon lost" in a
                                          for a in app.screen.query_one("#alerts").alerts), "the alert")
        seen = len(app.message_lines)
        daemon = FakeDaemon(path, "recording").__enter__()  # same run id: nothing is shown twice
        await wait_for(pilot, lambda: app.phase == "running", "the reconnect")
        await pilot.pause(0.3)
        assert len(app.message_lines) == seen
        assert app.client.connections == 2
    app.client.close()
    daemon.__exit__()


# --------------------------------------------------------------------------- views
def test_limit_levels_by_share_of_the_range():
    from app.frontends.tui.widgets import limit_level

    assert limit_level(0.0, -1.0, 1.0) == "ok"
    assert limit_level(0.9, -1.0, 1.0) == "near"  # 5 % of the range from the limit
    assert limit_level(-0.99, -1.0, 1.0) == "at"
    assert limit_level(1.2, -1.0, 1.0) == "at"  # beyond it
    assert limit_level(None, -1.0, 1.0) == "ok"


def test_episode_rows_name_the_copy_being_written():
    from fake_daemon import FakeBackend

    from app.frontends.tui.widgets import episode_rows

    snapshot = FakeBackend("saved").snapshot()
    snapshot = dataclasses.replace(snapshot, episodes=snapshot.episodes + (saved(3, 2, 300, None),),
                                   isr_progress=(None, 40, 388))  # a worker that does not say which episode
    copies = [row.copy for row in episode_rows(snapshot)]
    assert copies == ["written", "writing 40/388", "queued"]


def test_alerts_say_what_to_do():
    from app.recording.health import rig_alerts, rig_rows

    config = load_config()
    rig = fake_rig("camera_fault", leader_stale=True)
    alerts = rig_alerts(rig_rows(rig, config), "teleop")
    assert any("leader stale" in a and "USB cable" in a for a in alerts)
    assert any("camera wrist unplugged" in a and "press c" in a for a in alerts)
    assert rig_alerts(rig_rows(fake_rig("idle"), config), "estop")[0].startswith("EMERGENCY STOP")


# --------------------------------------------------------------------------- the real daemon, live
def live_config(root: Path):
    from recording_helpers import sim_config

    config = sim_config(root, name="tui_live")
    # Small frames, and staleness limits that tolerate a loaded 2-core host: faults are not what
    # this test is about (the fake-daemon snapshots show them).
    cameras = tuple(dataclasses.replace(c, width=320, height=240, stale_after_s=2.0 if c.name == "wrist" else 4.0)
                    for c in config.cameras)
    return dataclasses.replace(
        config,
        cameras=cameras,
        leader=dataclasses.replace(config.leader, stale_after_s=3.0),
        follower=dataclasses.replace(config.follower, feedback_timeout_s=4.0),
        daemon=dataclasses.replace(config.daemon, auto_engage=False),
    )


@pytest.fixture()
def keys_without_idle_wait(monkeypatch):
    """Pilot.press waits, after each key, for the process to go idle (at most 1 s, twice). With the
    daemon in this process (its tick, camera threads and writer) it never does, so every key would
    cost 2 s; a short sleep is enough for the app to take the key before the test looks."""
    import textual.app

    async def brief_pause(min_sleep: float = 0.0, max_sleep: float = 1.0) -> None:
        await asyncio.sleep(0.02)

    monkeypatch.setattr(textual.app, "wait_for_idle", brief_pause)


@run_async
async def test_full_collection_on_the_simulated_rig(tmp_path, keys_without_idle_wait):
    from app.datasets.reader import read_episode
    from app.frontends.daemon import Daemon

    config = live_config(tmp_path)
    daemon = Daemon(config, launched_by="tui")
    thread = threading.Thread(target=daemon.run, daemon=True)
    thread.start()
    session = daemon.session
    client = DaemonClient(config.daemon.socket_path).start()
    app = TeleopApp(client)
    screen = app.main_screen

    def snap():
        return client.snapshot

    try:
        async with app.run_test(size=SIZE) as pilot:
            await wait_for(pilot, lambda: app.phase == "running", "the daemon to open the session", 90)
            await wait_for(pilot, lambda: snap().devices, "the rig's health")
            await pilot.pause(0.3)
            assert "ADLS2026SIM00001" in str([r.identity for r in screen.query_one("#rig").rows])

            # The task for this run, typed in the dialog.
            await pilot.press("t", "ctrl+u", *"Stack the red block", "enter")
            await wait_for(pilot, lambda: snap().task == "Stack the red block", "the task")

            await pilot.press("e")
            await wait_for(pilot, lambda: snap().state == "teleop", "engaged")

            # Episode 1: record, save (→).
            await pilot.press("space")
            await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 30,
                           "episode 1")
            await wait_for(pilot, lambda: screen.query_one(StateBanner).state == "recording", "the banner")
            await pilot.press("right")
            await wait_for(pilot, lambda: snap().episodes[0].state == "saved", "episode 1 saved")

            # Episode 2: record, then ← discards it and records it again as episode 3, saved.
            await pilot.press("space")
            await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 10,
                           "episode 2")
            await pilot.press("left")
            await wait_for(pilot, lambda: len(snap().episodes) == 3 and snap().state == "recording", "re-recording")
            assert snap().episodes[1].state == "discarded"
            await wait_for(pilot, lambda: snap().episodes[-1].frames >= 30, "episode 3")
            await pilot.press("right")
            await wait_for(pilot, lambda: snap().episodes[2].state == "saved", "episode 3 saved")

            # The preview of a standardized copy appears once it is written, computed in its own
            # process from the datasets on disk.
            panel = screen.query_one(IsrPreviewPanel)
            await wait_for(pilot, lambda: panel.preview is not None, "the ISR preview", 90)
            shown_preview = panel.preview
            record = snap().episodes[0 if shown_preview.episode_index == 0 else 2]
            assert shown_preview.raw_frames == record.frames
            assert shown_preview.kept_frames == record.isr_frames
            assert screen.query_one(JointPanel).size.height >= 8  # the live views keep their size

            # The wrist camera's cable is pulled while recording: the episode is aborted, the screen
            # says what happened and what to do, and c brings the camera back.
            await pilot.press("space")
            await wait_for(pilot, lambda: snap().state == "recording" and snap().episodes[-1].frames >= 5,
                           "episode 4")
            sim_rig = session.rig.sim_rig.client  # the simulated devices run in their own process
            sim_rig.call("camera", name="wrist", action="unplug")
            await wait_for(pilot, lambda: snap().episodes[-1].state == "aborted", "the abort")
            alerts = screen.query_one("#alerts")
            await wait_for(pilot, lambda: any("camera wrist unplugged" in a for a in alerts.alerts), "the alert")
            await wait_for(pilot, lambda: any("camera 'wrist' is stale" in line
                                              for line in screen.query_one(MessageLog).lines), "the message")
            sim_rig.call("camera", name="wrist", action="replug")  # plugged back in, then c reconnects it
            await pilot.press("c")
            await wait_for(pilot, lambda: any(r.name == "camera wrist" and r.status == "streaming"
                                              for r in snap().devices), "the camera")
            await wait_for(pilot, lambda: not any("camera" in a for a in alerts.alerts), "the alert to clear")
            await pilot.press("space")  # the first press after an abort acknowledges it (as the leader's button)
            await wait_for(pilot, lambda: "abort acknowledged" in snap().messages[-1], "the acknowledgement")

            # E-stop, then reset.
            await pilot.press("x")
            await wait_for(pilot, lambda: snap().state == "estop", "the e-stop")
            await wait_for(pilot, lambda: any("EMERGENCY STOP" in a for a in alerts.alerts), "the e-stop alert")
            assert session.rig.follower.state().estopped
            await pilot.press("r")
            await wait_for(pilot, lambda: snap().state == "idle", "the reset")

            # Record once more and quit while recording: the dialog asks, d discards it, then the
            # daemon writes every standardized copy and exits, and the screen with it.
            await pilot.press("space")
            await wait_for(pilot, lambda: snap().state == "recording", "episode 5")
            await pilot.pause(0.2)
            shown = screen.query_one(EpisodeTable).rows
            assert [r.state for r in shown[:3]] == ["saved", "discarded", "saved"]
            await pilot.press("q")
            await wait_for(pilot, lambda: isinstance(app.screen, QuitDialog), "the quit dialog")
            await pilot.press("d")
            await wait_for(pilot, lambda: not app.is_running, "the daemon to exit", 120)
    finally:
        client.close()
        daemon.request_stop("test over")
        thread.join(120)
    assert app.return_code == 0
    assert not thread.is_alive()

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
