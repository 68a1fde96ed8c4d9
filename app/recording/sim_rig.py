"""The recording process's side of the simulated rig in its own process: use the sim-rig that runs
in the config's runtime directory, or start one (and stop it again at the end).

A sim-rig this process starts is its child, in its process group, told to end with it
(``--owner-pid``): a killed recording process does not leave a rig streaming behind. One started by
hand (`isr-teleop sim-rig`) is used as it is and left running.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

from app.config import RigConfig
from drivers.cameras.shared_memory import process_alive
from sim_drivers import rig_publication as pub
from sim_drivers.rig_control import SimRigClient
from sim_drivers.rig_spec import CameraSpec, OperatorSpec, SimRigSpec

log = logging.getLogger(__name__)

_POLL_S = 0.02
_STOP_TIMEOUT_S = 10.0


#: How far below the recording process's SCHED_FIFO priority the simulated devices' threads run.
SIM_DEVICE_PRIORITY_BELOW = 10


def spec_for(config: RigConfig) -> SimRigSpec:
    """What the sim-rig must simulate for this config."""
    op = config.operator
    return SimRigSpec(
        runtime_dir=config.sim_rig.runtime_dir,
        cameras=tuple(CameraSpec(name=c.name, view=c.name if c.name in ("front", "wrist") else "front",
                                 width=c.width, height=c.height, fps=float(c.fps)) for c in config.cameras),
        operator=OperatorSpec(seed=op.seed, styles=tuple(op.styles), idle_s=op.idle_s, time_scale=op.time_scale,
                              press_buttons=op.press_buttons),
        leader_gain=tuple(config.mapping.gain),
        leader_offset_rad=tuple(config.mapping.offset_rad),
        leader_protocol="g3" if config.leader.protocol in ("auto", "g3") else "g2",
        # Simulated hardware answers on time whatever else the host runs (the TUI, the copy worker,
        # previews): its threads get SCHED_FIFO below the recording process's critical threads, which
        # preempt them, else the same niceness as those. At nice -5 the renders were delivered up to
        # 50 ms late beside the TUI and the copy, and the tick recorded repeated frames for it. The
        # tick's phase lock keeps it half a frame period from the cameras' renders, so a render
        # holding both cores never meets a tick waiting for a normal thread's GIL.
        device_nice=config.timing.nice,
        device_realtime_priority=max(1, config.timing.realtime_priority - SIM_DEVICE_PRIORITY_BELOW)
        if config.timing.realtime_priority > 0 else 0,
    )


def sim_rig_command(spec_path: Path, owner_pid: int | None) -> list[str]:
    cmd = [sys.executable, "-m", "app", "sim-rig", "--spec", str(spec_path)]
    if owner_pid is not None:
        cmd += ["--owner-pid", str(owner_pid)]
    return cmd


class SimRigConnection:
    """A running sim-rig this process uses: where its devices are, its control channel, and the
    child process when this process started it."""

    def __init__(self, publication: pub.SimRigPublication, process: subprocess.Popen | None, log_path: Path | None):
        self.publication = publication
        self.process = process
        self.log_path = log_path
        self.client = SimRigClient(publication.control_socket)
        self._exited = threading.Event()
        if process is not None:
            threading.Thread(target=self._reap, name="sim-rig reaper", daemon=True).start()

    @property
    def pid(self) -> int:
        return self.publication.pid

    @property
    def started_here(self) -> bool:
        return self.process is not None

    def _reap(self) -> None:
        # Reaped at once, so a killed sim-rig is seen as gone (not a zombie) by whoever checks.
        code = self.process.wait()
        self._exited.set()
        if code != 0:
            log.warning("the simulated rig (pid %d) exited with status %d; its log: %s", self.process.pid, code,
                        self.log_path)

    def restart_operator(self) -> None:
        """The synthetic operator's day starts now (it moves the leader in the sim-rig)."""
        self.client.call("operator", action="restart")

    def close(self) -> None:
        """Stops the sim-rig if this process started it."""
        proc = self.process
        if proc is None or proc.poll() is not None:
            return
        proc.terminate()
        if not self._exited.wait(_STOP_TIMEOUT_S):
            log.warning("the simulated rig (pid %d) did not stop within %.0f s; killing it", proc.pid,
                        _STOP_TIMEOUT_S)
            proc.kill()
            self._exited.wait(_STOP_TIMEOUT_S)


def _check_usable(publication: pub.SimRigPublication, spec: SimRigSpec) -> None:
    owner = publication.owner_pid
    if owner is not None and owner != os.getpid() and process_alive(owner):
        raise pub.SimRigBusy(f"the simulated rig in {publication.runtime_dir} (pid {publication.pid}) serves another "
                             f"recording process (pid {owner}); stop that one or set another [sim_rig].runtime_dir")
    running = SimRigSpec.from_dict(publication.spec)
    cameras = running.to_dict()["cameras"]
    if cameras != spec.to_dict()["cameras"]:
        raise pub.SimRigError(f"the simulated rig in {publication.runtime_dir} (pid {publication.pid}) serves cameras "
                              f"{cameras}, this config wants {spec.to_dict()['cameras']}; stop it (it is used "
                              "as it runs) or set another [sim_rig].runtime_dir")
    for difference in spec.differences(running):
        log.warning("the running simulated rig (pid %d) differs from this config: %s", publication.pid, difference)


def _wait_gone(runtime_dir: Path, timeout_s: float) -> None:
    """A rig whose owner died is shutting down: wait until it let go of the directory."""
    deadline = time.monotonic() + timeout_s
    while pub.lock_holder(runtime_dir) is not None:
        if time.monotonic() > deadline:
            raise pub.SimRigBusy(f"the simulated rig in {runtime_dir} (pid {pub.lock_holder(runtime_dir)}) does not "
                                 "stop; stop it by hand")
        time.sleep(_POLL_S)


def find_sim_rig(config: RigConfig) -> pub.SimRigPublication | None:
    """The publication of a usable sim-rig running for this config, else None (start one)."""
    runtime_dir = config.sim_rig.runtime_dir
    deadline = time.monotonic() + config.sim_rig.start_timeout_s
    while True:
        try:
            publication = pub.read_publication(runtime_dir)
        except pub.StalePublication as exc:
            log.info("%s; starting a new one", exc)
            return None
        except pub.SimRigNotRunning:
            if pub.lock_holder(runtime_dir) is None:
                return None
            if time.monotonic() > deadline:  # started by someone else and never came up
                raise
            time.sleep(_POLL_S)
            continue
        except pub.PublicationError:
            if pub.lock_holder(runtime_dir) is None:
                return None  # garbage left behind; the new rig writes its own
            raise
        owner = publication.owner_pid
        if owner is not None and owner != os.getpid() and not process_alive(owner):
            _wait_gone(Path(runtime_dir), config.sim_rig.start_timeout_s)
            return None
        return publication


class PendingSimRig:
    """A sim-rig being connected to: one already running (``connection`` given), or a child process
    launched and not yet published. ``wait()`` gives the connection. Launching first and waiting
    later lets the recording process import its dataset stack while the sim-rig starts."""

    def __init__(self, *, connection: SimRigConnection | None = None, process: subprocess.Popen | None = None,
                 runtime_dir: Path | None = None, log_path: Path | None = None, log_offset: int = 0,
                 timeout_s: float = 0.0):
        self._connection = connection
        self._process = process
        self._runtime_dir = runtime_dir
        self._log_path = log_path
        self._log_offset = log_offset
        self._deadline = time.monotonic() + timeout_s
        self._timeout_s = timeout_s

    def wait(self) -> SimRigConnection:
        if self._connection is not None:
            return self._connection
        proc, log_path = self._process, self._log_path
        while True:
            try:
                publication = pub.read_publication(self._runtime_dir)
                if publication.pid == proc.pid:
                    log.info("simulated rig started (pid %d) in %s", proc.pid, self._runtime_dir)
                    self._connection = SimRigConnection(publication, proc, log_path)
                    return self._connection
            except pub.SimRigNotRunning:
                pass
            code = proc.poll()
            if code is not None:
                raise pub.SimRigError(f"the simulated rig did not start (exit status {code}): "
                                      f"{_last_line(log_path, self._log_offset)}")
            if time.monotonic() > self._deadline:
                self.cancel()
                raise pub.SimRigError(f"the simulated rig did not come up within {self._timeout_s:g} s "
                                      f"(log: {log_path}): {_last_line(log_path, self._log_offset)}")
            time.sleep(_POLL_S)

    def cancel(self) -> None:
        """Stops a sim-rig launched here that was never waited for (the recording process gave up)."""
        if self._connection is not None:
            self._connection.close()
        elif self._process is not None and self._process.poll() is None:
            self._process.kill()
            self._process.wait()


def launch_sim_rig(spec: SimRigSpec, *, timeout_s: float) -> PendingSimRig:
    """Launches a new sim-rig for ``spec``, a child of this process that ends with it; it must
    publish itself within ``timeout_s`` of now."""
    runtime_dir = Path(spec.runtime_dir)
    runtime_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    spec_path = runtime_dir / pub.SPEC_FILE
    spec_path.write_text(spec.to_json())
    log_path = runtime_dir / pub.LOG_FILE
    with open(log_path, "ab") as log_file:
        offset = log_file.tell()
        proc = subprocess.Popen(sim_rig_command(spec_path, os.getpid()), stdin=subprocess.DEVNULL, stdout=log_file,
                                stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    return PendingSimRig(process=proc, runtime_dir=runtime_dir, log_path=log_path, log_offset=offset,
                         timeout_s=timeout_s)


def start_sim_rig(spec: SimRigSpec, *, timeout_s: float) -> SimRigConnection:
    """A new sim-rig for ``spec``, a child of this process that ends with it."""
    return launch_sim_rig(spec, timeout_s=timeout_s).wait()


def _last_line(path: Path, offset: int) -> str:
    try:
        with open(path, "rb") as f:
            f.seek(offset)
            lines = [line.strip() for line in f.read().decode(errors="replace").splitlines() if line.strip()]
    except OSError:
        return "no output"
    for line in reversed(lines):
        if line.lower().startswith(("error:", "config error:", "sim-rig error:")):
            return line
    return lines[-1] if lines else "no output"


def open_sim_rig(config: RigConfig) -> PendingSimRig:
    """Begins connecting to the sim-rig for this config: the one running in its runtime directory,
    else a new child launched now."""
    spec = spec_for(config)
    publication = find_sim_rig(config)
    if publication is not None:
        _check_usable(publication, spec)
        log.info("using the simulated rig already running (pid %d) in %s", publication.pid, publication.runtime_dir)
        return PendingSimRig(connection=SimRigConnection(publication, None, None))
    return launch_sim_rig(spec, timeout_s=config.sim_rig.start_timeout_s)


def connect_sim_rig(config: RigConfig) -> SimRigConnection:
    """The sim-rig for this config: the one running in its runtime directory, else a new child."""
    return open_sim_rig(config).wait()
