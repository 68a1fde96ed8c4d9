"""The TUI as an operator runs it: `isr-teleop tui` in a terminal starts the recording daemon and
attaches. Killing the TUI (SIGKILL, and its terminal closing) while an episode records does not
touch the recording: the episode goes on, the leader's button still starts and saves episodes, and
a TUI started again attaches and shows them."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import sys

from recording_helpers import REAL_TIME_PROCESSES, REPO, TerminalProcess, load_lerobot, wait_until, write_sim_config

from app.frontends.client import DaemonClient
from app.frontends.control import send_command, socket_is_live
from app.frontends.tui.app import QuitDialog, TeleopApp


@REAL_TIME_PROCESSES
def test_killing_the_tui_leaves_the_recording_running_and_a_new_tui_attaches(tmp_path):
    daemons: list[int] = []
    try:
        _check_killing_the_tui(tmp_path, daemons)
    finally:
        # Whatever failed, no daemon (nor its copy worker and sim-rig: its process group) outlives the test.
        for pid in daemons:
            if _alive(pid):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(pid, signal.SIGKILL)


def _check_killing_the_tui(tmp_path, daemons: list[int]) -> None:
    root = tmp_path / "data"
    config_path = write_sim_config(tmp_path / "rig.toml", root, f"tui-kill-{os.getpid()}")
    socket_path = tmp_path / f"tui-kill-{os.getpid()}.sock"
    tui = TerminalProcess([sys.executable, "-m", "app", "tui", "--config", str(config_path)], cwd=REPO)
    daemon_pid = None
    try:
        wait_until(lambda: socket_path.exists() and socket_is_live(socket_path), 90, what="the daemon's socket")
        daemon_pid = send_command(socket_path, "hello")["pid"]
        daemons.append(daemon_pid)
        assert daemon_pid != tui.proc.pid
        # The synthetic operator presses the leader's button: wait for an episode in progress.
        wait_until(lambda: send_command(socket_path, "status")["state"] == "recording", 60, what="recording")
        status = send_command(socket_path, "status")
        number, frames = status["episode_number"], status["episodes"][-1]["frames"]
        tui.kill_with_its_terminal()

        # The episode goes on and is saved by the operator's next press; later ones start and save.
        def saved_episodes():
            return send_command(socket_path, "status")["episodes"]

        # (On a starved machine a device can go stale and abort an episode; that is the rig, not the TUI:
        # then the next one is the one that must be saved.)
        wait_until(lambda: any(e["number"] >= number and e["state"] == "saved" and e["frames"] > frames
                               for e in saved_episodes()), 60, what="the episode in progress saved")
        saved = max(e["number"] for e in saved_episodes() if e["state"] == "saved")
        wait_until(lambda: any(e["number"] > saved and e["state"] == "recording" for e in saved_episodes()), 60,
                   what="a further episode started by the leader's button")
    finally:
        if tui.proc.poll() is None:
            tui.kill_with_its_terminal()

    # A TUI started again attaches to the running daemon and shows its episodes; quitting it stops
    # the daemon (it was started by a TUI), after saving the episode in progress.
    client = DaemonClient(socket_path).start()
    app = TeleopApp(client)

    async def attach_show_and_quit() -> None:
        async with app.run_test(size=(150, 46)) as pilot:
            while app.phase != "running" or client.snapshot is None:
                await pilot.pause(0.05)
            assert client.hello["pid"] == daemon_pid and client.hello["launched_by"] == "tui"
            # Between two episodes the operator pauses: wait for the next one, then for the screen to show it.
            table = app.main_screen.query_one("#episodes")
            while client.snapshot.state != "recording" or not table.rows or table.rows[-1].state != "recording":
                await pilot.pause(0.05)
            assert sum(r.state == "saved" for r in table.rows) >= 1
            await pilot.press("q")
            while not isinstance(app.screen, QuitDialog):
                await pilot.pause(0.05)
            await pilot.press("s")
            while app.is_running:
                await pilot.pause(0.1)

    try:
        asyncio.run(asyncio.wait_for(attach_show_and_quit(), 180))
    finally:
        client.close()
    assert app.return_code == 0
    wait_until(lambda: not _alive(daemon_pid), 30, what="the daemon to exit")
    log = (root / "crash" / "isr-teleop-daemon.log").read_text(errors="replace")
    # The daemon's last word on this run's episodes: the one in progress at the quit was saved
    # (or, on a starved machine, aborted by a device gone stale, as above).
    final = {e.number: e for e in client.snapshot.episodes}
    last = final[max(final)]
    assert last.state == "saved" or last.state == "aborted", (last, log[-3000:])
    saved = sum(e.state == "saved" for e in final.values())
    raw, isr = load_lerobot(root / "crash" / "raw"), load_lerobot(root / "crash" / "isr")
    assert raw.meta.total_episodes == saved >= 1, (saved, log[-3000:])
    assert isr.meta.total_episodes == raw.meta.total_episodes


def _alive(pid: int) -> bool:
    """Running (an exited daemon whose parent, the killed TUI, is gone may linger as a zombie)."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            return stat.read().rsplit(")", 1)[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


def _thread_niceness(pid: int) -> list[int]:
    nices = []
    for entry in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(ProcessLookupError):
            nices.append(os.getpriority(os.PRIO_PROCESS, int(entry)))
    return nices


def test_the_estop_key_is_sent_from_the_terminal_input_thread_once_and_typing_stays_typing(tmp_path):
    """The real terminal driver: x sends the e-stop before the key reaches the app's loop, and only
    once; in the task dialog x is a letter and ctrl+x the e-stop; the thread that reads the keys keeps
    the caller's priority while the rest of the screen runs at UI_NICENESS."""
    from fake_daemon import FakeDaemon

    from app.frontends.tui.terminal_driver import UI_NICENESS

    with FakeDaemon(tmp_path / "fake.sock") as daemon:
        tui = TerminalProcess([sys.executable, "-m", "app", "tui", "--attach", "--socket", str(daemon.socket_path)],
                              cwd=REPO)
        try:
            wait_until(lambda: b"pick_place" in tui.output, 60, what="the TUI's first snapshot on screen")
            mine, nices = os.getpriority(os.PRIO_PROCESS, 0), _thread_niceness(tui.proc.pid)
            assert nices.count(mine) == 1, nices  # the input thread alone
            assert nices.count(min(19, mine + UI_NICENESS)) == len(nices) - 1, nices
            tui.press(b"x")
            wait_until(lambda: daemon.backend.command_names == ["estop"], 10, what="the e-stop")
            tui.press(b"t")
            wait_until(lambda: b"Enter saves" in tui.output, 10, what="the task dialog")
            tui.press(b"x")  # typed into the task
            tui.press(b"\x18")  # ctrl+x
            wait_until(lambda: daemon.backend.command_names == ["estop", "estop"], 10, what="the e-stop over typing")
            tui.press(b"\r")  # Enter: the task is set, through the app's loop after every key before it
            wait_until(lambda: "set_task" in daemon.backend.command_names, 10, what="the task set")
            assert daemon.backend.command_names == ["estop", "estop", "set_task"]
            assert daemon.backend.task.endswith("x")
        finally:
            tui.kill_with_its_terminal()
