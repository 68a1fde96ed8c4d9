"""The simulated rig in its own process: `isr-teleop sim-rig` publishes where each device is, the
real drivers reach it through a pty, a unix_can bus and shared memory, faults go over its control
socket, it stops cleanly on SIGTERM and with its owner, and the recording side starts one, uses a
running one or says clearly why it cannot."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import pytest
from recording_helpers import REPO, sim_config, wait_until, write_sim_config

from app.recording.sim_rig import connect_sim_rig, spec_for
from drivers.alicia_d import AliciaD, AliciaDConfig
from drivers.cameras import Camera, CameraConfig
from drivers.cameras.shared_memory import SharedMemoryFrameSource
from drivers.piper import Piper, PiperConfig
from drivers.unix_can import ensure_registered
from sim_drivers import rig_publication as pub
from sim_drivers.camera import decode_frame_index
from sim_drivers.rig_control import SimRigClient, SimRigCommandError
from sim_drivers.rig_spec import CameraSpec, SimRigSpec, SimRigSpecError


def _start(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "app", "sim-rig", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))


def _published(runtime_dir: Path, proc: subprocess.Popen) -> pub.SimRigPublication:
    def ready():
        assert proc.poll() is None, proc.stdout.read()
        try:
            return pub.read_publication(runtime_dir)
        except pub.SimRigNotRunning:
            return None

    return wait_until(ready, 60, what="the sim-rig's publication")


# --------------------------------------------------------------------------- spec and publication
def test_spec_round_trips_through_json_and_names_bad_values(tmp_path):
    spec = spec_for(sim_config(tmp_path))
    assert SimRigSpec.from_json(spec.to_json()) == spec
    assert [c.name for c in spec.cameras] == ["front", "wrist"] and spec.cameras[0].width == 320
    assert spec.leader_joints([0.5, 0.5, -0.5, 0.1, 0.2, 0.3]) == pytest.approx([0.5, -0.5, 0.5, -0.1, -0.2, -0.3])
    with pytest.raises(SimRigSpecError, match=r"cameras\[0\].view = 'top'"):
        SimRigSpec(runtime_dir=tmp_path, cameras=(CameraSpec("front", view="top"),))
    with pytest.raises(SimRigSpecError, match="names must be unique"):
        SimRigSpec(runtime_dir=tmp_path, cameras=(CameraSpec("a"), CameraSpec("a")))
    with pytest.raises(SimRigSpecError, match="leader_gain"):
        SimRigSpec(runtime_dir=tmp_path, leader_gain=(1, 0, 1, 1, 1, 1))
    with pytest.raises(SimRigSpecError, match="version 7"):
        SimRigSpec.from_dict({**spec.to_dict(), "version": 7})
    with pytest.raises(SimRigSpecError, match="device_realtime_priority"):
        SimRigSpec(runtime_dir=tmp_path, device_realtime_priority=100)


def test_simulated_devices_are_scheduled_below_the_recording_process(tmp_path):
    config = sim_config(tmp_path)
    spec = spec_for(config)
    assert config.timing.realtime_priority == 40
    assert spec.device_realtime_priority == 30 and spec.device_nice == config.timing.nice
    never = replace(config, timing=replace(config.timing, realtime_priority=0))
    assert spec_for(never).device_realtime_priority == 0  # a process asking for no SCHED_FIFO gets none
    low = replace(config, timing=replace(config.timing, realtime_priority=5))
    assert spec_for(low).device_realtime_priority == 1
    with pytest.raises(SimRigSpecError, match="unexpected keyword argument 'colour'"):
        SimRigSpec.from_dict({**spec.to_dict(), "colour": "red"})
    with pytest.raises(SimRigSpecError, match="not valid JSON"):
        SimRigSpec.from_json("{")


def test_a_missing_stale_or_garbled_publication_is_named(tmp_path):
    with pytest.raises(pub.SimRigNotRunning, match="no simulated rig runs in .*isr-teleop sim-rig"):
        pub.read_publication(tmp_path)
    (tmp_path / pub.PUBLICATION_FILE).write_text("not json")
    with pytest.raises(pub.PublicationError, match="is not a sim-rig publication"):
        pub.read_publication(tmp_path)
    (tmp_path / pub.PUBLICATION_FILE).write_text(json.dumps({"version": 99}))
    with pytest.raises(pub.PublicationError, match="version 99"):
        pub.read_publication(tmp_path)
    left = pub.SimRigPublication(pid=123456, owner_pid=None, started_at=0.0, runtime_dir=str(tmp_path),
                                 control_socket="x", leader_port="x", leader_tty="x", leader_protocol="g3",
                                 can_interface="unix_can", can_channel="x", can_bitrate=1_000_000, cameras=(), spec={})
    pub.write_publication(left)  # as a killed sim-rig leaves it: nobody holds the lock
    with pytest.raises(pub.StalePublication, match=r"is stale: the simulated rig that wrote it \(pid 123456\)"):
        pub.read_publication(tmp_path)
    lock = pub.RuntimeDirLock(tmp_path)
    lock.acquire()
    try:
        with pytest.raises(pub.SimRigBusy, match=f"another simulated rig \\(pid {os.getpid()}\\) runs in"):
            pub.RuntimeDirLock(tmp_path).acquire()
    finally:
        lock.release()


# --------------------------------------------------------------------------- the process
def test_sim_rig_process_serves_the_real_drivers_takes_faults_and_stops_on_sigterm(tmp_path):
    config_path = write_sim_config(tmp_path / "rig.toml", tmp_path / "data", "unused")
    runtime_dir = tmp_path / "sim"
    proc = _start("--config", str(config_path))
    drivers = []
    try:
        publication = _published(runtime_dir, proc)
        assert publication.pid == proc.pid and publication.owner_pid is None
        assert Path(publication.leader_port).resolve() == Path(publication.leader_tty)

        # A second one on the same directory is refused, naming the first.
        second = _start("--config", str(config_path))
        assert second.wait(60) == 1
        assert f"another simulated rig (pid {proc.pid}) runs in {runtime_dir}" in second.stdout.read()

        ensure_registered()
        leader = AliciaD(AliciaDConfig(port=publication.leader_port))
        follower = Piper(PiperConfig(interface=publication.can_interface, channel=publication.can_channel))
        endpoint = publication.camera("wrist")
        camera = Camera(CameraConfig(name="wrist", backend="sim", width=endpoint.width, height=endpoint.height),
                        source=SharedMemoryFrameSource(endpoint.shared_memory, endpoint.width, endpoint.height))
        for device in (leader, follower, camera):
            device.connect()
            drivers.append(device)
        assert leader.info.protocol == "g3" and follower.firmware == "S-V1.8-8"
        follower.enable()
        frame = camera.wait_for_frame(timeout=10)
        assert decode_frame_index(frame.image) == frame.device_frame_number
        wait_until(lambda: leader.latest() is not None and not follower.state().stale, 10, what="live devices")

        client = SimRigClient(publication.control_socket)
        status = client.call("status")
        assert status["follower"]["enabled_mask"] == 0x3F and status["cameras"]["wrist"]["frames_published"] > 0
        client.inject("follower", "silence", seconds=30)
        wait_until(lambda: follower.state().stale, 10, what="the follower to fall silent")
        client.inject("follower", "clear")
        wait_until(lambda: not follower.state().stale, 10, what="the follower back")
        client.inject("leader", "garbage", n=40)
        wait_until(lambda: client.call("status")["leader"]["pending_faults"] == 0, 10, what="the garbage sent")
        client.call("camera", name="wrist", action="unplug")
        wait_until(lambda: camera.stats().status == "unplugged", 10, what="the unplug")
        client.call("camera", name="wrist", action="replug")
        camera.connect()
        assert camera.wait_for_frame(timeout=10) is not None
        client.call("camera", name="wrist", action="stall", seconds=1.5)  # late, not gone: stale, then back
        wait_until(lambda: camera.stats().stale, 10, what="the stall")
        wait_until(lambda: not camera.stats().stale and camera.stats().status == "streaming", 10, what="frames again")
        for bad, reason in ((dict(cmd="dance"), "unknown command 'dance'"),
                            (dict(cmd="inject", device="follower", fault="fire"), "unknown follower fault 'fire'"),
                            (dict(cmd="inject", device="cameras", fault="x"), "device must be 'leader' or 'follower'"),
                            (dict(cmd="inject", device="follower", fault="silence", seconds=1), "go in \"args\""),
                            (dict(cmd="inject", device="follower", fault="motor_fault", args={"motor": 9}),
                             "motor 9 is not 1..6"),
                            (dict(cmd="camera", name="top", action="unplug"), "no camera 'top'"),
                            (dict(cmd="camera", name="wrist", action="shake"), "action must be one of")):
            with pytest.raises(SimRigCommandError, match=reason):
                client.call(**bad)

        proc.send_signal(signal.SIGTERM)
        assert proc.wait(30) == 0, proc.stdout.read()
        output = proc.stdout.read()
        assert "serial port" in output and "simulated rig stopped (SIGTERM)" in output
        # Everything it published is gone, and the drivers see their devices go.
        assert not (runtime_dir / pub.PUBLICATION_FILE).exists() and not os.path.lexists(publication.leader_port)
        assert not os.path.exists(f"/dev/shm/{endpoint.shared_memory}")
        wait_until(lambda: camera.stats().status == "unplugged" and follower.state().stale, 10, what="devices gone")
    finally:
        for device in reversed(drivers):
            device.disconnect()
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_sim_rig_ends_with_its_owner_and_the_recording_side_starts_and_reuses_one(tmp_path):
    config = sim_config(tmp_path)
    runtime_dir = config.sim_rig.runtime_dir
    runtime_dir.mkdir()
    spec_path = runtime_dir / "spec.json"
    spec_path.write_text(spec_for(config).to_json())

    owner = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])
    proc = _start("--spec", str(spec_path), "--owner-pid", str(owner.pid))
    try:
        _published(runtime_dir, proc)
        with pytest.raises(pub.SimRigBusy, match=f"serves another recording process \\(pid {owner.pid}\\)"):
            connect_sim_rig(config)
        owner.kill()
        owner.wait()
        assert proc.wait(30) == 0
        assert f"its owner (pid {owner.pid}) is gone" in proc.stdout.read()
    finally:
        for p in (owner, proc):
            if p.poll() is None:
                p.kill()
                p.wait()

    connection = connect_sim_rig(config)  # nothing runs: it starts one, its own child
    try:
        assert connection.started_here and connection.publication.owner_pid == os.getpid()
        again = connect_sim_rig(config)  # the running one is used as it is
        assert again.pid == connection.pid and not again.started_here
        again.close()  # not ours to stop
        assert connection.process.poll() is None
        other = dataclasses.replace(config, cameras=config.cameras[:1])
        with pytest.raises(pub.SimRigError, match="serves cameras .* this config wants"):
            connect_sim_rig(other)
    finally:
        connection.close()
    assert connection.process.poll() == 0
    with pytest.raises(pub.SimRigNotRunning):
        pub.read_publication(runtime_dir)


def test_a_stale_publication_is_replaced_and_a_failed_start_says_why(tmp_path):
    config = sim_config(tmp_path)
    runtime_dir = config.sim_rig.runtime_dir
    runtime_dir.mkdir()
    pub.write_publication(pub.SimRigPublication(
        pid=123456, owner_pid=None, started_at=0.0, runtime_dir=str(runtime_dir), control_socket="x",
        leader_port="x", leader_tty="x", leader_protocol="g3", can_interface="unix_can", can_channel="x",
        can_bitrate=1_000_000, cameras=(), spec={}))
    connection = connect_sim_rig(config)
    try:
        assert connection.started_here and connection.publication.pid == connection.process.pid
    finally:
        connection.close()

    (runtime_dir / pub.CAN_SOCKET).mkdir()  # something in the way of the CAN bus's socket
    with pytest.raises(pub.SimRigError, match=r"the simulated rig did not start \(exit status 1\): sim-rig error:"):
        connect_sim_rig(config)
