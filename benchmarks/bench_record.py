"""Recording benchmark on the simulated rig: this application's write path beside LeRobot's default.

Prints a Markdown report (command line, machine, one column per run and episode length).
Usage:  .venv/bin/python benchmarks/bench_record.py [--durations 30,120,300 | --quick] [--frontends headless,tui]
            [--sim-rig own,in-process] [--gops 1,2] [--runs RUN,...] [--estop-trials 20] [--session-s 600]
            [--camera-size 640x480] [--engage-ramp-s 2] [--json out.json]

Setup: the simulated rig of `config/sim.toml` (two 640x480 cameras at 30 Hz, the Alicia-D leader on a
pty, the Piper on a CAN bus; `--camera-size` makes the cameras smaller and `--engage-ramp-s` the
follower's ramp to the leader at each engage shorter, for a quick check that the benchmark runs). The
synthetic operator keeps moving the arm (so the cameras see motion, as in a demonstration), but its
button presses are ignored (`[operator] press_buttons = false`): the
benchmark starts and saves every episode itself, at exactly the requested length. Each write path runs
in its own worker process, so memory and CPU figures are not mixed, and records one unreported warm-up
episode first (first-use costs such as creating the dataset are not what a long session pays per
episode).

Where the simulated devices run (`--sim-rig`, each its own run, side by side): **own** — in the
sim-rig process (`isr-teleop sim-rig`, as the product runs them), so the recording process carries
the drivers alone, as on the real rig: the leader on a pty, the follower on a unix_can bus, the
cameras read from shared memory; **in-process** — inside the recording process (`[sim_rig]
in_recording_process = true`: renderers in the camera threads, a python-can virtual bus), as before
the sim-rig process existed.

Write paths:
- **isr-teleop**, as labs run it: the recording daemon (`isr-teleop record --headless`) in its own
  process, driven over its control socket by this benchmark's client (2 Hz status polls); with the
  front end **headless** nothing else is attached, with **tui** the real TUI (`isr-teleop tui
  --attach`) runs in a pseudo-terminal beside it, drawing the 15 Hz snapshot stream. The 30 Hz tick
  queues one frame per tick to the raw-writer thread (streaming encoding), `save` commits the
  episode, and the standardized (ISR) copy is written by the daemon's background worker process.
  The next episode starts only after that copy is done, so every figure belongs to one episode;
  the per-episode timing comes from the raw dataset's `meta/recording.json`. After the episodes,
  `--estop-trials` e-stops measure key press (TUI) or `ctl estop` (headless) -> the stop frame on
  the bus. `--session-s` adds an operator session: the synthetic operator records on its own (its
  buttons start and save episodes) with the TUI attached, and every episode is reported.
  `--gops 1,2` runs the headless daemon once per raw keyframe interval (`[dataset] gop`): with gop 1
  (all-intra, the default) the standardized copy copies the kept frames' packets (remux), with gop
  2 it decodes and re-encodes them; the TUI run uses the first value.
- **LeRobot default**: the same Session and rig do the teleoperation (the tick maps the leader to
  the follower, not recording), and a separate 30 Hz loop with absolute deadlines reads follower
  state, command and both cameras' latest frames and calls `LeRobotDataset.add_frame` per tick, on
  a dataset made as lerobot-record makes it: `LeRobotDataset.create(use_videos=True,
  image_writer_threads=4 per camera, streaming_encoding=False)` with the default RGB encoder
  (libsvtav1), so every frame becomes a PNG during recording and `save_episode()` encodes the AV1
  videos. The loop calls `save_episode()` itself, as lerobot-record does: the next episode cannot
  start before it returns.

Measured per episode:
- loop period error p50/p99/max and overruns (the tick is late by more than a period), from the
  episode's `EpisodeTiming`;
- camera frames skipped (captured, never recorded) and repeated (a tick recorded the previous
  frame again), from the timing; plus the cameras' own `dropped` counter (skipped by the source +
  overwritten unread) over the episode;
- save-to-ready: save pressed -> the writer can start the next episode (`EpisodeRecord.save_latency_s`
  for isr-teleop, `save_episode()` duration for LeRobot), and, for isr-teleop, save pressed -> the
  copy worker reports the standardized copy of this episode done, and how the copy's video was made
  (`"video"` in the copy's meta/isr.json: remux or reencode);
- raw video size per minute of episode (both cameras' files) and the CPU of the daemon's video encoder
  threads while recording (isr-teleop: lerobot's per-camera streaming encoder threads, named after
  their camera by the writer);
- CPU in cores (CPU seconds / wall seconds) of the worker process and its children, while recording
  and from save to ready (LeRobot) or to copy done (isr-teleop): getrusage(RUSAGE_SELF) and
  (RUSAGE_CHILDREN, which holds reaped children such as LeRobot's encoding pool) deltas, plus
  /proc/<pid>/stat of children still alive (the copy worker never exits during a run); and the CPU
  other processes on the machine used meanwhile (/proc/stat busy time minus ours);
- RSS: /proc/self/status VmRSS every 0.5 s; peak while recording, at 10 s and at the end of the
  episode (is memory flat in episode length?); and the peak of its RSS + its children's private
  memory (smaps_rollup) through the save: forked children share pages RSS would count twice.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import resource
import shlex
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from machine import cpu_model, usable_cores  # noqa: E402 - beside this script

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(1, str(REPO / "tests"))  # recording_helpers.sim_config: the rig on its own CAN channel

CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024
MODES = ("isr-teleop", "lerobot")
FRONTENDS = ("headless", "tui")
# One run per write path and front end, each in its own worker process (and its own daemon).
BASE_RUNS = ("isr-teleop:headless", "isr-teleop:tui", "lerobot")
RUN_TITLES = {"isr-teleop:headless": "isr-teleop headless", "isr-teleop:tui": "isr-teleop + TUI",
              "lerobot": "LeRobot default", "session": "operator session + TUI"}
# Where the simulated devices run: the sim-rig process, or inside the recording process.
PLACEMENTS = ("own", "in-process")
PLACEMENT_TITLES = {"own": "sim-rig process", "in-process": "sims in-process"}
RIG_CAMERA_SIZE = (640, 480)  # config/sim.toml's, as the D435s record
# A run is its base and tags: "isr-teleop:headless@gop2@own" is the headless daemon with raw keyframe
# interval 2, the simulators in the sim-rig process. The runs of a default invocation:
RUNS = tuple(f"{base}@{placement}" for placement in PLACEMENTS for base in BASE_RUNS)
GOP_SUFFIX = "@gop"
ENCODER_THREAD = "video encoder "  # app.datasets.lerobot_api.ENCODER_THREAD_PREFIX, without importing the app here
STATUS_POLL_S = 0.1  # how often an episode's save and copy are polled for
TARGET_REMUX_COPY_S = 1.0  # save pressed -> standardized copy done, by remux, for any episode length


def run_parts(run: str) -> tuple[str, int | None, str]:
    """(base, gop or None, placement) of a run name; placement "own" when it names none."""
    base, *tags = run.split("@")
    gop = next((int(t[3:]) for t in tags if t.startswith("gop")), None)
    placement = next((t for t in tags if t in PLACEMENTS), "own")
    return base, gop, placement


def run_title(run: str) -> str:
    base, gop, placement = run_parts(run)
    named = any(t in PLACEMENTS for t in run.split("@")[1:])
    return (RUN_TITLES.get(base, base) + (f" gop {gop}" if gop is not None else "")
            + (f" · {PLACEMENT_TITLES[placement]}" if named else ""))


def run_gop(run: str, default: int) -> int:
    gop = run_parts(run)[1]
    return default if gop is None else gop


def short_runtime_dir() -> Path:
    """A sim-rig runtime directory short enough for its Unix sockets (the work directory may be deep)."""
    return Path(tempfile.mkdtemp(prefix="isr-bench-sim-"))
TARGET_MAX_MS = 25.0
# The machine-stall probe: a 10 ms sleep waking 20 ms late or more is a stall of the machine; a late
# tick within 0.3 s of one (the daemon's and the probe's clocks are the same CLOCK_MONOTONIC) is its.
STALL_PROBE_INTERVAL_S = 0.01
STALL_PROBE_THRESHOLD_S = 0.02
STALL_MATCH_S = 0.3
# The machine-speed probe: a loop of this many additions (about 1 ms of CPU) every this many seconds.
SPEED_PROBE_INTERVAL_S = 0.05
SPEED_PROBE_LOOP = 20_000
TARGET_ESTOP_P99_MS = 20.0
RSS_SAMPLE_S = 0.5
RSS_REFERENCE_S = 10.0
# Targets of the recording path (printed beside the numbers).
TARGET_P99_MS = 2.0
TARGET_SAVE_TO_READY_S = 1.0
# RSS counts as flat when the end of an episode is within this much of its 10 s value, and the
# longest episode ends within this much of the shortest one.
FLAT_RSS_MB = 50.0
# Other processes using more than this many cores on average means the numbers are not clean.
OTHER_LOAD_CORES = 0.2


# ====================================================================================
# Measurement helpers
# ====================================================================================


def _stat_cpu_s(pid: int) -> float | None:
    """utime + stime + cutime + cstime of a live process (its reaped children included)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = stat[stat.rindex(")") + 2 :].split()  # the name (field 2) may contain spaces
    return sum(int(v) for v in fields[11:15]) / CLK_TCK  # fields 14-17 of proc(5)


def _rss_mb(pid: int | str = "self") -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


def _private_mb(pid: int | str = "self") -> float | None:
    """Private (unshared) memory of a process: what a child adds on top of its parent. RSS would
    count a forked child's pages shared with the parent (LeRobot's encoding pool) twice, and PSS
    depends on unrelated processes mapping the same libraries."""
    try:
        total = 0
        for line in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
            if line.startswith(("Private_Clean:", "Private_Dirty:")):
                total += int(line.split()[1])
        return total / 1024
    except (OSError, ValueError, IndexError):
        return None


def descendants(pid: int | None = None) -> list[int]:
    """Live child processes of `pid` (default: this process), recursively."""
    pid = os.getpid() if pid is None else pid
    out: list[int] = []
    stack = [pid]
    while stack:
        parent = stack.pop()
        try:
            tasks = os.listdir(f"/proc/{parent}/task")
        except OSError:
            continue
        for tid in tasks:
            try:
                kids = Path(f"/proc/{parent}/task/{tid}/children").read_text().split()
            except OSError:
                continue
            for kid in map(int, kids):
                if kid not in out:
                    out.append(kid)
                    stack.append(kid)
    return out


def direct_children(pid: int) -> list[int]:
    """Live child processes of ``pid`` (not their children)."""
    out: list[int] = []
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tasks:
        try:
            out += [int(kid) for kid in Path(f"/proc/{pid}/task/{tid}/children").read_text().split()]
        except OSError:
            continue
    return out


def _cmdline(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return b""


def host_busy_s() -> float | None:
    """Busy CPU seconds of the whole machine since boot (/proc/stat), to see competing load."""
    try:
        fields = [int(v) for v in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return None
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0)  # idle + iowait
    return (sum(fields[:8]) - idle) / CLK_TCK  # guest time is already counted in user/nice


class CpuMeter:
    """CPU seconds of this process and all its children between start() and stop()."""

    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.self0 = resource.getrusage(resource.RUSAGE_SELF)
        self.reaped0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.live0 = {pid: cpu for pid in descendants() if (cpu := _stat_cpu_s(pid)) is not None}
        self.host0 = host_busy_s()

    def stop(self) -> dict:
        wall = time.monotonic() - self.t0
        self_ru = resource.getrusage(resource.RUSAGE_SELF)
        reaped = resource.getrusage(resource.RUSAGE_CHILDREN)
        live = {pid: cpu for pid in descendants() if (cpu := _stat_cpu_s(pid)) is not None}
        own = (self_ru.ru_utime + self_ru.ru_stime) - (self.self0.ru_utime + self.self0.ru_stime)
        children = (reaped.ru_utime + reaped.ru_stime) - (self.reaped0.ru_utime + self.reaped0.ru_stime)
        for pid, cpu in live.items():
            children += cpu - self.live0.get(pid, 0.0)
        for pid, cpu in self.live0.items():
            if pid not in live:  # reaped meanwhile: RUSAGE_CHILDREN holds its whole lifetime
                children -= cpu
        host1 = host_busy_s()
        total = own + max(children, 0.0)
        others = None
        if self.host0 is not None and host1 is not None and wall > 0:
            others = max(0.0, (host1 - self.host0) - total) / wall
        return {
            "wall_s": wall,
            "self_cores": own / wall if wall > 0 else None,
            "children_cores": max(children, 0.0) / wall if wall > 0 else None,
            "cores": total / wall if wall > 0 else None,
            "other_processes_cores": others,
        }


class RssSampler:
    """VmRSS of a process (default: this one) and of its children every `interval` s, from a thread."""

    def __init__(self, interval: float = RSS_SAMPLE_S, pid: int | None = None) -> None:
        self.interval = interval
        self.pid = pid
        # (t, VmRSS of this process, VmRSS of this process + private memory of its children), MB
        self.samples: list[tuple[float, float, float]] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rss-sampler", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def sample(self) -> None:
        own = _rss_mb(self.pid or "self") or 0.0
        tree = own + sum(_private_mb(pid) or 0.0 for pid in descendants(self.pid))
        with self._lock:
            self.samples.append((time.monotonic(), own, tree))

    def _run(self) -> None:
        while not self._stop.is_set():
            self.sample()
            self._stop.wait(self.interval)

    def window(self, t0: float, t1: float) -> list[tuple[float, float, float]]:
        with self._lock:
            return [s for s in self.samples if t0 <= s[0] <= t1]


def rss_summary(sampler: RssSampler, t_start: float, t_save: float, t_done: float) -> dict:
    recording = sampler.window(t_start, t_save)
    through_save = sampler.window(t_start, t_done)
    out = {"samples": len(recording), "peak_mb": None, "at_ref_mb": None, "ref_s": None, "end_mb": None,
           "peak_with_children_mb": None}
    if not recording:
        return out
    out["peak_mb"] = max(s[1] for s in recording)
    out["end_mb"] = recording[-1][1]
    # The 10 s value, or the middle of a shorter episode.
    ref = min(RSS_REFERENCE_S, (t_save - t_start) / 2)
    out["ref_s"] = ref
    out["at_ref_mb"] = min(recording, key=lambda s: abs(s[0] - t_start - ref))[1]
    out["peak_with_children_mb"] = max(s[2] for s in through_save)
    return out


def late_ticks(timing, skip_s: float = 1.0) -> dict | None:
    """Where in the episode the worst tick fell, and the p99 without the first `skip_s` (a writer
    opening at the start of an episode shows up there, a steady-state cost everywhere)."""
    if timing is None or not timing.period_errors_s:
        return None
    errors = np.abs(np.asarray(timing.period_errors_s)) * 1e3
    worst = int(np.argmax(errors))
    rest = errors[int(skip_s / timing.period_s):]
    return {"worst_ms": float(errors[worst]), "worst_at_s": worst * timing.period_s,
            "p99_after_first_s_ms": float(np.percentile(rest, 99)) if rest.size else None,
            "ticks_over_2ms": int((errors > 2.0).sum()), "ticks_over_10ms": int((errors > 10.0).sum())}


def camera_counters(rig) -> dict[str, dict]:
    out = {}
    for name, cam in rig.cameras.items():
        stats = cam.stats()
        out[name] = {"dropped": stats.dropped, "skipped_by_source": stats.skipped_by_source,
                     "overwritten_unread": stats.overwritten_unread, "frames": stats.frames}
    return out


def camera_deltas(before: dict, after: dict) -> dict[str, dict]:
    return {name: {k: after[name][k] - before[name][k] for k in after[name]} for name in after}


def machine_info() -> dict:
    model = cpu_model()
    usable = usable_cores()
    mem_mb = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                mem_mb = int(line.split()[1]) // 1024
    versions = {}
    for package in ("lerobot", "av", "torch"):
        with contextlib.suppress(Exception):
            from importlib.metadata import version

            versions[package] = version(package)
    return {
        "nproc": usable,
        "cpu_count": os.cpu_count(),
        "cpu_model": model,
        "mem_total_mb": mem_mb,
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "platform": platform.platform(),
        "packages": versions,
    }


def _raise_interrupt(signum, frame):  # noqa: ARG001 - signal handler signature
    raise KeyboardInterrupt


def _log(message: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {message}", file=sys.stderr, flush=True)


# ====================================================================================
# Worker: one write path, every episode length, in this process
# ====================================================================================


def _wait(predicate, timeout: float, what: str, interval: float = 0.01):
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(interval)


def _start_rig_session(config, *, with_writers: bool):
    """A Session on the simulated rig, engaged (the follower tracks the moving leader)."""
    from app.recording.session import Session, SessionState

    session = Session(config)
    if with_writers:
        session.open()
    else:
        session.connect()  # the tick teleoperates; nothing of the session records
    # The operator's own start/stop presses would toggle recording; the benchmark decides instead.
    session.rig.leader.pop_right_presses = lambda: 0
    session.start_loop()
    # The loop and the devices' threads scheduled as the daemon schedules them (the simulated
    # devices' threads get SCHED_FIFO where this can), so the write paths differ in writing only.
    from app.recording.scheduling import schedule_threads

    session.wait_for_loop_start(10)
    timing = config.timing
    scheduling = schedule_threads(session.critical_thread_ids(), realtime_priority=timing.realtime_priority,
                                  nice=timing.nice).summary()
    session.command("engage")
    _wait(lambda: session.state == SessionState.TELEOP, 30, "the session to engage")
    _log(f"rig connected and engaged (writers: {with_writers}; scheduling: {scheduling})")
    return session


def _episode_result(duration: float, timing: dict | None, cameras: dict, cpu_rec: dict, cpu_save: dict,
                    rss: dict, **extra) -> dict:
    timing = timing or {}
    minutes = (timing.get("duration_s") or duration) / 60
    result = {
        "duration_s": duration,
        "frames": timing.get("ticks"),
        "achieved_hz": timing.get("achieved_hz"),
        "period_error_ms": timing.get("period_error"),
        "overruns": timing.get("overruns"),
        "overruns_per_min": (timing["overruns"] / minutes) if timing.get("overruns") is not None and minutes else None,
        "camera_skipped_frames": timing.get("camera_skipped_frames"),
        "camera_repeated_frames": timing.get("camera_repeated_frames"),
        "camera_stats": cameras,
        "cpu_recording": cpu_rec,
        "cpu_after_save": cpu_save,
        "rss": rss,
        "timing": timing,
    }
    result.update(extra)
    return result


class _ProbeThread:
    """A daemon thread of this benchmark process that watches the machine from `start()` to `stop()`."""

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)

    def start(self):
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(2.0)

    def _run(self) -> None:
        raise NotImplementedError


class MachineStallProbe(_ProbeThread):
    """Stalls of the whole machine, seen from outside the product: a thread of this benchmark process
    sleeps `interval` s in a loop and notes every wake-up at least `threshold` s late (this process
    is an ordinary one, mostly asleep, so on an otherwise working machine it wakes on time). A late
    tick of the daemon at such a moment is the machine's (the hypervisor, the kernel), not the product's."""

    def __init__(self, interval: float = STALL_PROBE_INTERVAL_S, threshold: float = STALL_PROBE_THRESHOLD_S) -> None:
        self.interval = interval
        self.threshold = threshold
        self.stalls: list[tuple[float, float]] = []  # (time.monotonic() at the late wake-up, how late, s)
        super().__init__("stall-probe")

    def _run(self) -> None:
        while not self._stop.is_set():
            before = time.monotonic()
            time.sleep(self.interval)
            late = time.monotonic() - before - self.interval
            if late >= self.threshold:
                self.stalls.append((time.monotonic(), late))

    def attribute(self, started_at: float | None, late_ticks: list) -> dict:
        """Which of an episode's ticks later than 10 ms ([s from its first tick, ms]) fell within
        STALL_MATCH_S of a machine stall; the worst of the others."""
        if started_at is None:
            return {"during_stall": None, "worst_other_ms": None, "stalls": None}
        stalls = list(self.stalls)
        during, others = 0, []
        for at_s, ms in late_ticks:
            t = started_at + at_s
            if any(abs(t - when) <= STALL_MATCH_S + lateness for when, lateness in stalls):
                during += 1
            else:
                others.append(ms)
        end = started_at + (max((a for a, _ in late_ticks), default=0.0))
        return {"during_stall": during, "worst_other_ms": max(others) if others else None,
                "stalls": [[round(when - started_at, 2), round(lateness * 1e3, 1)] for when, lateness in stalls
                           if started_at - 1.0 <= when <= end + 1.0]}


class MachineSpeedProbe(_ProbeThread):
    """How fast the machine runs, seen from outside the product: every `interval` s a thread of this
    benchmark process runs the same pure-Python loop and notes its CPU time. A virtual machine whose
    host is busy runs it slower (a shared core, a descheduled vCPU charged to whoever ran), and every
    process's CPU time for the same work grows with it; a run queue does not change it. Speed is the
    fastest sample's CPU time over a sample's: 1.0 = as fast as this machine went in the benchmark."""

    def __init__(self, interval: float = SPEED_PROBE_INTERVAL_S, loop: int = SPEED_PROBE_LOOP) -> None:
        self.interval = interval
        self.loop = loop
        self.samples: list[tuple[float, float]] = []  # (time.monotonic() at the end, CPU s of the loop)
        super().__init__("speed-probe")

    def _run(self) -> None:
        while not self._stop.wait(self.interval):
            start = time.thread_time()
            total = 0
            for i in range(self.loop):
                total += i
            self.samples.append((time.monotonic(), time.thread_time() - start))

    def speed(self, start: float, end: float) -> dict:
        """Median and slowest speed of the samples taken from `start` to `end` (time.monotonic())."""
        samples = list(self.samples)
        fastest = min((cpu for _, cpu in samples if cpu > 0), default=None)
        window = sorted(cpu for when, cpu in samples if start <= when <= end and cpu > 0)
        if fastest is None or not window:
            return {"median": None, "slowest": None, "median_loop_ms": None, "samples": len(window)}
        median = window[len(window) // 2]
        # The loop's own CPU time compares runs with each other: a run slow from start to end is slow
        # against its own fastest sample only as far as its spells differ.
        return {"median": fastest / median, "slowest": fastest / window[-1], "median_loop_ms": median * 1e3,
                "samples": len(window)}


class EpisodeAborted(RuntimeError):
    """The session aborted the episode (a device went stale, the writer fell behind)."""


class TooManyAborts(RuntimeError):
    def __init__(self, aborts: list[str]):
        super().__init__(f"{len(aborts)} attempts aborted: {aborts}")
        self.aborts = aborts


def _with_retries(args, mode: str, record) -> dict:
    """An aborted episode is recorded again (up to --retries times); the aborts are reported with
    the episode that succeeded, because an abort is itself a result (the rig starved of CPU)."""
    aborts = []
    while True:
        try:
            result = record()
        except EpisodeAborted as exc:
            aborts.append(str(exc))
            _log(f"{mode}: episode aborted ({exc})")
            if len(aborts) > args.retries:
                raise TooManyAborts(aborts) from None
            continue
        result["aborted_attempts"] = aborts
        return result


def _aborted_result(duration: float, exc: TooManyAborts) -> dict:
    """What is reported for an episode length every attempt of which was aborted."""
    return {"duration_s": duration, "failed": str(exc), "aborted_attempts": exc.aborts}


def _thread_cpu_s(pid: int, names: dict[int, str] | None = None) -> dict[str, float]:
    """CPU seconds of each thread of a live process, by name: ``names`` (native id -> Python thread
    name) where given, else the kernel's (Python does not name OS threads; those are C threads)."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue
        name = (names or {}).get(int(tid)) or f"{stat[stat.index('(') + 1: stat.rindex(')')]} (C threads)"
        fields = stat[stat.rindex(")") + 2:].split()
        out[name] = out.get(name, 0.0) + (int(fields[11]) + int(fields[12])) / CLK_TCK
    return out


class ProcessCpu:
    """CPU of named processes (and of each thread of the first) between start and stop, in cores."""

    def __init__(self, pids: dict[str, int | None], thread_names: dict[int, str] | None = None):
        self.pids = {name: pid for name, pid in pids.items() if pid}
        self.thread_names = thread_names or {}
        self.t0 = time.monotonic()
        self.cpu0 = {name: _stat_cpu_s(pid) or 0.0 for name, pid in self.pids.items()}
        first = next(iter(self.pids.values()), None)
        self.threads0 = _thread_cpu_s(first, self.thread_names) if first else {}
        self.host0 = host_busy_s()
        self.self0 = _stat_cpu_s(os.getpid()) or 0.0

    def stop(self) -> dict:
        wall = max(time.monotonic() - self.t0, 1e-9)
        out = {"wall_s": wall, "processes": {}, "threads": {}, "other_processes_cores": None}
        for name, pid in self.pids.items():
            cpu = _stat_cpu_s(pid)
            out["processes"][name] = None if cpu is None else (cpu - self.cpu0[name]) / wall
        host1 = host_busy_s()
        if self.host0 is not None and host1 is not None:
            ours = sum(v or 0.0 for v in out["processes"].values()) * wall
            ours += (_stat_cpu_s(os.getpid()) or 0.0) - self.self0  # this benchmark's own client
            out["other_processes_cores"] = max(0.0, (host1 - self.host0) - ours) / wall
        first = next(iter(self.pids.values()), None)
        if first:
            for thread, cpu in _thread_cpu_s(first, self.thread_names).items():
                used = (cpu - self.threads0.get(thread, 0.0)) / wall
                if used >= 0.005:
                    out["threads"][thread] = used
        return out


def _sim_config_text(workdir: Path, *, name: str, socket_path: Path, channel: str, idle_s: float,
                     press_buttons: bool, gop: int = 1, placement: str = "own", runtime_dir: Path | None = None,
                     realtime: bool = True, camera_size: tuple[int, int] = RIG_CAMERA_SIZE,
                     engage_ramp_s: float | None = None) -> str:
    """config/sim.toml for one benchmark daemon: its own CAN channel, socket, sim-rig directory and
    dataset root, the raw videos' keyframe interval, both cameras' size, the engage ramp (None: the
    config's) and the simulators where ``placement`` says; without ``realtime``, no thread asks for
    SCHED_FIFO (runs sharing the machine at once)."""
    import re

    text = (REPO / "config" / "sim.toml").read_text()
    values = {("follower", "channel"): f'"{channel}"', ("dataset", "root"): f'"{workdir}"',
              ("dataset", "name"): f'"{name}"', ("daemon", "socket_path"): f'"{socket_path}"',
              ("dataset", "gop"): str(int(gop)),
              ("operator", "idle_s"): repr(float(idle_s)),
              ("operator", "press_buttons"): "true" if press_buttons else "false",
              ("sim_rig", "in_recording_process"): "true" if placement == "in-process" else "false",
              ("sim_rig", "runtime_dir"): f'"{runtime_dir or short_runtime_dir()}"'}
    if not realtime:
        values[("timing", "realtime_priority")] = "0"
    if engage_ramp_s is not None:
        values[("safety", "engage_ramp_s")] = repr(float(engage_ramp_s))
    sized = {"width": str(camera_size[0]), "height": str(camera_size[1])}
    resized = 0
    lines = text.splitlines()
    section = ""
    for i, line in enumerate(lines):
        header = re.match(r"^\[+([\w.]+)\]+", line)
        if header:
            section = header.group(1)
            continue
        key = re.match(r"^(\w+) = ", line)
        if key and (section, key.group(1)) in values:
            lines[i] = f"{key.group(1)} = {values.pop((section, key.group(1)))}"
        elif key and section == "cameras" and key.group(1) in sized:  # each [[cameras]] table
            lines[i] = f"{key.group(1)} = {sized[key.group(1)]}"
            resized += 1
    assert not values, f"keys not found in config/sim.toml: {values}"
    assert resized == 4, f"expected two cameras' width and height in config/sim.toml, found {resized} of them"
    text = "\n".join(lines) + "\n"
    return text


class DaemonUnderTest:
    """`isr-teleop record --headless` as a lab runs it, optionally with the TUI attached in a terminal,
    and the benchmark's own client on the same socket (polling at 2 Hz, as a light ctl would)."""

    def __init__(self, workdir: Path, *, frontend: str, idle_s: float, press_buttons: bool, gop: int = 1,
                 placement: str = "own", realtime: bool = True, camera_size: tuple[int, int] = RIG_CAMERA_SIZE,
                 engage_ramp_s: float | None = None):
        from app.frontends.client import DaemonClient
        from app.frontends.daemon_process import DaemonProcess, daemon_command

        workdir.mkdir(parents=True, exist_ok=True)
        # Unix socket paths are limited to 107 bytes; the work directory may be deep.
        self.socket_path = Path(tempfile.mkdtemp(prefix="isr-bench-")) / "daemon.sock"
        self.placement = placement
        self.workdir = workdir
        self.runtime_dir = short_runtime_dir()
        config_path = workdir / "rig.toml"
        config_path.write_text(_sim_config_text(workdir / "data", name="bench", socket_path=self.socket_path,
                                                channel=f"bench-can-{os.getpid()}", idle_s=idle_s,
                                                press_buttons=press_buttons, gop=gop, placement=placement,
                                                runtime_dir=self.runtime_dir, realtime=realtime,
                                                camera_size=camera_size, engage_ramp_s=engage_ramp_s))
        self.gop = gop
        self.raw_dir = workdir / "data" / "bench" / "raw"
        self.isr_dir = workdir / "data" / "bench" / "isr"
        self.daemon = DaemonProcess(daemon_command(config_path=config_path, root=workdir / "data", name="bench",
                                                   socket_path=self.socket_path),
                                    socket_path=self.socket_path, log_path=workdir / "daemon.log").start()
        self.client = None
        self.tui = None
        try:
            if not self.daemon.wait_for_socket(120):
                raise RuntimeError(f"the daemon did not start: {self.daemon.failure_reason()}")
            self.client = DaemonClient(self.socket_path, rate_hz=2.0).start()
            _wait(lambda: self.client.snapshot is not None and self.client.snapshot.state == "teleop", 120,
                  "the daemon to engage")
            if frontend == "tui":
                from recording_helpers import TerminalProcess

                self.tui = TerminalProcess([sys.executable, "-m", "app", "tui", "--attach", "--socket",
                                            str(self.socket_path)], cwd=REPO)
                _wait(lambda: self.client.request("hello")["clients"] >= 2, 60, "the TUI to attach")
                time.sleep(2.0)  # its first full draw
        except BaseException:
            self.close()  # a daemon that never got going is stopped, not left running after the run
            raise
        _log(f"daemon pid {self.daemon.pid} engaged; front end: {frontend}; simulators: "
             f"{PLACEMENT_TITLES[placement]}; scheduling: {self.client.request('hello')['scheduling']['summary']}")

    def cpu_meter(self) -> "ProcessCpu":
        return ProcessCpu(self.pids(), self.thread_names())

    def thread_names(self) -> dict[int, str]:
        """The daemon's Python threads by native id (its hello reply)."""
        threads = self.client.request("hello")["threads"]
        return {tid: name for name, tid in threads.items() if tid}

    def raw_video_bytes(self, episode_index: int) -> int:
        """Both cameras' raw video files of one episode (each episode is a writer session of its own)."""
        from app.datasets.features import video_keys
        from app.datasets.layout import episode_row, read_info, video_file_path

        info, row = read_info(self.raw_dir), episode_row(self.raw_dir, episode_index)
        return sum(video_file_path(self.raw_dir, info, row, key).stat().st_size for key in video_keys(info["features"]))

    def copy_video_method(self, episode_index: int) -> str | None:
        from app.standardize.copy import read_isr_meta

        return read_isr_meta(self.isr_dir)["episodes"].get(str(episode_index), {}).get("video")

    def pids(self) -> dict[str, int | None]:
        daemon_pid = self.daemon.pid
        children = direct_children(daemon_pid)
        sim_rig = next((pid for pid in children if b"sim-rig" in _cmdline(pid)), None)
        # The daemon forks its copy worker itself (same command line); a daemon that could not (it ran
        # threads at start-up) has it forked from its dataset-worker fork server (app.startup).
        own = _cmdline(daemon_pid)
        workers = [pid for pid in children if own and _cmdline(pid) == own]
        fork_server = next((pid for pid in children if b"multiprocessing.forkserver" in _cmdline(pid)), None)
        if not workers and fork_server is not None:
            workers = direct_children(fork_server)
        return {"daemon": daemon_pid, "copy worker": workers[0] if workers else None, "sim-rig": sim_rig,
                "tui": self.tui.proc.pid if self.tui is not None else None}

    def status(self) -> dict:
        return self.client.request("status", timeout=10)

    def command(self, name: str, **args) -> dict:
        reply = self.client.request(name, timeout=10, **args)
        if not reply.get("ok"):
            raise RuntimeError(f"{name}: {reply.get('error')}")
        return reply

    def timing(self, episode_index: int) -> dict | None:
        from app.datasets.recording_meta import read_recording_meta

        return read_recording_meta(self.raw_dir).get("episodes", {}).get(str(episode_index))

    def estop_latency(self, trials: int) -> tuple[list[float], list[float]]:
        """Key (TUI) or ctl (headless) -> the e-stop frame on the bus, per trial, in ms, and of that the
        daemon's part (its socket thread handling the line -> the frame sent); the arm is reset and
        engaged again between trials."""
        latencies, in_daemon = [], []
        self.client.pop_events()
        for _ in range(trials):
            t0 = time.monotonic()
            if self.tui is not None:
                self.tui.press(b"x")
            else:
                self.client.send("estop")
            event = _wait(lambda: next((e for e in self.client.pop_events() if e.kind == "estop"), None), 10,
                          "the e-stop event")
            if event.data.get("sent_monotonic") is not None:
                latencies.append((event.data["sent_monotonic"] - t0) * 1e3)
                in_daemon.append((event.data["sent_monotonic"] - event.data["requested_monotonic"]) * 1e3)
            _wait(lambda: self.status()["state"] == "estop", 10, "the e-stop state")
            self.command("reset")
            _wait(lambda: self.status()["state"] == "idle", 30, "the reset")
            self.command("engage")
            _wait(lambda: self.status()["state"] == "teleop", 30, "engaged again")
        return latencies, in_daemon

    def close(self) -> None:
        try:
            if self.daemon.poll() is None:
                try:
                    self.client.request("shutdown", mode="discard", timeout=10)
                except Exception:  # noqa: BLE001 - no client yet, or none answering: the signal below stops it
                    pass
                if self.daemon.wait(300 if self.client is not None else 5) is None:
                    self.daemon.terminate()
        finally:
            if self.client is not None:
                self.client.close()
            if self.tui is not None:
                self.tui.kill_with_its_terminal()
            import shutil

            with contextlib.suppress(OSError):  # the sim-rig's log beside the daemon's
                shutil.copy(self.runtime_dir / "sim-rig.log", self.workdir / "sim-rig.log")
            shutil.rmtree(self.runtime_dir, ignore_errors=True)


def run_isr_teleop(args, workdir: Path, results: list[dict]) -> None:
    """The product's write path as labs run it: the daemon process, headless or with the TUI."""
    frontend = args.frontend
    rig = DaemonUnderTest(workdir / f"isr-teleop-{frontend}", frontend=frontend, idle_s=args.operator_idle_s,
                          press_buttons=False, gop=args.gop, placement=args.placement, realtime=not args.parallel,
                          camera_size=args.camera_size, engage_ramp_s=args.engage_ramp_s)
    sampler = RssSampler(pid=rig.daemon.pid)
    sampler.start()
    probe = MachineStallProbe().start()
    speed = MachineSpeedProbe().start()
    try:
        def record(duration: float) -> dict:
            _wait(lambda: rig.status()["ready"], args.copy_timeout, "the daemon to be ready")
            count = len(rig.status()["episodes"])
            cpu = rig.cpu_meter()
            t_start = time.monotonic()
            rig.command("start")
            _wait(lambda: len(rig.status()["episodes"]) > count, 10, "recording to start")
            encoders: dict[int, str] = {}

            def learn_encoder_threads() -> None:
                # They start with the episode's first frame; their names let the CPU rows single them out.
                if not encoders:
                    encoders.update({t: n for t, n in rig.thread_names().items() if n.startswith(ENCODER_THREAD)})
                    cpu.thread_names.update(encoders)

            while time.monotonic() - t_start < duration:
                episode = rig.status()["episodes"][-1]
                if episode["state"] != "recording":
                    raise EpisodeAborted(f"{episode['state']} after {time.monotonic() - t_start:.1f} s: "
                                         f"{episode['message']}")
                learn_encoder_threads()
                time.sleep(max(0.0, min(0.5, duration - (time.monotonic() - t_start))))
            learn_encoder_threads()
            cpu_rec = cpu.stop()
            t_save = time.monotonic()
            cpu = rig.cpu_meter()
            rig.command("save")
            # Polled at 10 Hz: each status reply costs the daemon interpreter time, so faster polling
            # would slow down the save it measures; the figures come from the daemon's own clock.
            episode = _wait(lambda: (lambda e: e if e["state"] not in ("recording", "saving") else None)(
                rig.status()["episodes"][count]), args.copy_timeout, "the save", interval=STATUS_POLL_S)
            if episode["state"] == "aborted":
                raise EpisodeAborted(f"aborted at the save: {episode['message']}")
            if episode["state"] != "saved":
                raise RuntimeError(f"episode not saved ({episode['state']}): {episode['message']}")
            t_ready = time.monotonic()
            episode = _wait(lambda: (lambda e: e if e["isr_frames"] is not None else None)(
                rig.status()["episodes"][count]), args.copy_timeout, "the standardized copy", interval=STATUS_POLL_S)
            t_copy = time.monotonic()
            cpu_save = cpu.stop()
            timing = rig.timing(episode["episode_index"]) or {}
            frames = timing.get("ticks") or episode["frames"]
            encoder_cores = sum(v for k, v in cpu_rec["threads"].items() if k.startswith(ENCODER_THREAD))
            return _episode_result(
                duration, timing, {}, _cores(cpu_rec), _cores(cpu_save),
                rss_summary(sampler, t_start, t_save, t_copy),
                late_ticks=timing.get("late_ticks"),
                machine_stalls=probe.attribute(timing.get("started_at"),
                                               (timing.get("late_ticks") or {}).get("over_10ms_at") or []),
                save_to_ready_s=timing.get("save_latency_s"),
                save_to_ready_observed_s=t_ready - t_save,
                copy_done_s=episode.get("copy_latency_s") or t_copy - t_save,
                isr_kept=episode["isr_frames"], isr_total=episode["frames"],
                episode_index=episode["episode_index"], process_cpu=cpu_rec, process_cpu_after_save=cpu_save,
                gop=rig.gop,
                copy_video=rig.copy_video_method(episode["episode_index"]),
                copy_selected_early=episode.get("copy_selected_early"),
                machine_speed_recording=speed.speed(t_start, t_save),
                machine_speed_save=speed.speed(t_save, t_copy),
                raw_video_mb_per_min=rig.raw_video_bytes(episode["episode_index"]) / 1e6 / (frames / 30 / 60),
                encoder_cores=encoder_cores,
                encoder_ms_per_frame=(encoder_cores * cpu_rec["wall_s"] * 1e3 / (frames * len(encoders))
                                      if encoders else None),
            )

        if args.warmup_s > 0:
            _log(f"isr-teleop {frontend}: warm-up episode of {args.warmup_s:g} s")
            _with_retries(args, "isr-teleop", lambda: record(args.warmup_s))
        for duration in args.durations:
            _log(f"isr-teleop {frontend}: episode of {duration:g} s")
            try:
                results.append(_with_retries(args, "isr-teleop", lambda: record(duration)))
            except TooManyAborts as exc:  # the longer episodes are still worth measuring
                results.append(_aborted_result(duration, exc))
                _log(f"isr-teleop {frontend}: {duration:g} s not measured: {exc}")
                continue
            r = results[-1]
            _log(f"isr-teleop {frontend} gop {args.gop}: {duration:g} s done: p99 {r['period_error_ms']['p99_ms']:.2f} "
                 f"ms, max {r['period_error_ms']['max_ms']:.1f} ms, copy ({r['copy_video']}) {r['copy_done_s']:.2f} s "
                 f"(machine speed {_fmt((r.get('machine_speed_save') or {}).get('median'), 2)}), "
                 f"raw video {r['raw_video_mb_per_min']:.1f} MB/min; late ticks > 10 ms during machine stalls: "
                 f"{(r.get('machine_stalls') or {}).get('during_stall')} of {(r.get('late_ticks') or {}).get('over_10ms')}")
        if args.estop_trials:
            _log(f"isr-teleop {frontend}: {args.estop_trials} e-stops")
            latencies, in_daemon = rig.estop_latency(args.estop_trials)
            results.append({"estop_latency_ms": latencies, "estop_in_daemon_ms": in_daemon, "duration_s": "estop"})
    finally:
        probe.stop()
        speed.stop()
        sampler.stop()
        rig.close()


def _cores(cpu: dict) -> dict:
    """ProcessCpu figures in the shape of CpuMeter's: the daemon is 'self', the rest 'children'."""
    processes = cpu["processes"]
    own = processes.get("daemon") or 0.0
    others = sum(v or 0.0 for k, v in processes.items() if k != "daemon")
    return {"wall_s": cpu["wall_s"], "self_cores": own, "children_cores": others, "cores": own + others,
            "other_processes_cores": cpu["other_processes_cores"]}


def run_operator_session(args, workdir: Path, results: list[dict]) -> None:
    """The synthetic operator records on its own for --session-s with the TUI attached, as an
    operator's session would go: every episode it saves or that is aborted is reported."""
    rig = DaemonUnderTest(workdir / "session", frontend="tui", idle_s=4.0, press_buttons=True,
                          placement=args.placement, realtime=not args.parallel, camera_size=args.camera_size,
                          engage_ramp_s=args.engage_ramp_s)
    try:
        cpu = rig.cpu_meter()
        deadline = time.monotonic() + args.session_s
        while time.monotonic() < deadline:
            time.sleep(1.0)
            if rig.daemon.poll() is not None:
                raise RuntimeError(f"the daemon exited: {rig.daemon.failure_reason()}")
        cpu_session = cpu.stop()
        episodes = rig.status()["episodes"]
        for episode in episodes:
            timing = rig.timing(episode["episode_index"]) if episode["episode_index"] is not None else None
            results.append({"number": episode["number"], "state": episode["state"], "frames": episode["frames"],
                            "message": episode["message"], "timing": timing})
        results.append({"session_cpu": cpu_session, "duration_s": "session"})
    finally:
        rig.close()


class LeRobotLoop:
    """lerobot-record's per-tick work on the rig: observation + action -> add_frame, at fps with
    absolute deadlines (missed slots are skipped, as the session's tick does)."""

    def __init__(self, session, dataset, task: str):
        from isr.kinematics import PiperKinematics

        self.session = session
        self.dataset = dataset
        self.task = task
        self.kinematics = PiperKinematics()
        self.realtime_offset_ns = time.time_ns() - time.monotonic_ns()

    def record(self, duration: float, save_at: list[float]):
        """Records for `duration` s, then saves; returns (timing summary, save_episode seconds)."""
        from app.recording.timing import EpisodeTiming

        cfg = self.session.config
        rig = self.session.rig
        period = cfg.period_s
        timing = EpisodeTiming(period)
        t_end = time.monotonic() + duration
        next_deadline = time.monotonic() + period
        while True:
            delay = next_deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            now = time.monotonic()
            if now >= t_end:
                break
            error = now - next_deadline
            overran = error > period
            if overran:
                next_deadline += int(error // period) * period
            next_deadline += period
            leader = rig.leader.latest()
            follower = rig.follower.state()
            frame = {}
            times = [self._ns(now), self._ns(follower.t_monotonic)]
            for cam in cfg.cameras:
                latest = rig.cameras[cam.name].latest()
                frame[f"observation.images.{cam.name}"] = latest.image
                times.append(self._ns(latest.t_monotonic))
                timing.add_camera(cam.name, now - latest.t_monotonic, latest.index)
            state = np.empty(7, dtype=np.float32)
            state[:6] = follower.joints_rad
            state[6] = follower.gripper_m
            action = np.empty(7, dtype=np.float32)
            action[:6] = self.session.last_command
            action[6] = self.session.last_command_gripper
            frame["observation.state"] = state
            frame["action"] = action
            frame["observation.ee_pos"] = self.kinematics.ee_positions(
                np.asarray(follower.joints_rad, dtype=np.float64)[None, :])[0].astype(np.float32)
            frame["capture_time_ns"] = np.asarray(times, dtype=np.int64)
            frame["task"] = self.task
            self.dataset.add_frame(frame)
            leader_age = (now - leader.t_monotonic) if leader is not None else float("inf")
            timing.add_tick(error, overran, leader_age, now - follower.t_monotonic, now)
        save_at.append(time.monotonic())
        start = time.perf_counter()
        self.dataset.save_episode()  # what lerobot-record calls; the loop waits for it
        return timing, time.perf_counter() - start

    def _ns(self, monotonic_s: float) -> int:
        return int(monotonic_s * 1e9) + self.realtime_offset_ns


def run_lerobot(args, workdir: Path, results: list[dict]) -> None:
    from dataclasses import replace

    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from recording_helpers import sim_config

    from app.datasets.features import ROBOT_TYPE

    config = sim_config(workdir / "lerobot-rig", operator_idle_s=args.operator_idle_s,
                        camera_size=args.camera_size)
    config = replace(config, operator=replace(config.operator, press_buttons=False),
                     sim_rig=replace(config.sim_rig, in_recording_process=args.placement == "in-process",
                                     runtime_dir=short_runtime_dir()))
    if args.parallel:  # runs sharing the machine at once: no SCHED_FIFO (see --parallel)
        config = replace(config, timing=replace(config.timing, realtime_priority=0))
    sampler = RssSampler()
    sampler.start()
    session = None
    dataset = None
    try:
        session = _start_rig_session(config, with_writers=False)
        features = {k: {**v, "shape": tuple(v["shape"])} for k, v in session.features.items()}
        # lerobot-record's defaults: 4 image-writer threads per camera, no processes, PNG path,
        # RGBEncoderConfig() = libsvtav1 (rgb_encoder=None), one episode per encoding batch.
        dataset = LeRobotDataset.create(
            "local/bench_lerobot_default", fps=config.fps, features=features,
            root=workdir / "lerobot" / "dataset", robot_type=ROBOT_TYPE, use_videos=True,
            image_writer_processes=0, image_writer_threads=4 * len(config.cameras),
            streaming_encoding=False,
        )
        loop = LeRobotLoop(session, dataset, config.task)

        def record(duration: float) -> dict:
            box: dict = {}
            save_at: list[float] = []
            before = camera_counters(session.rig)

            def run():
                try:
                    box["result"] = loop.record(duration, save_at)
                except BaseException as exc:  # noqa: BLE001 - re-raised in the caller
                    box["error"] = exc

            cpu = CpuMeter()
            t_start = time.monotonic()
            # A thread of its own, like the session's tick, so this thread can meter it.
            thread = threading.Thread(target=run, name="lerobot-record-loop", daemon=True)
            thread.start()
            _wait(lambda: save_at or not thread.is_alive(), duration + 60, "the recording loop", 0.005)
            cpu_rec = cpu.stop()
            after = camera_counters(session.rig)
            cpu = CpuMeter()
            t_save = save_at[0] if save_at else time.monotonic()
            thread.join(args.copy_timeout)
            if thread.is_alive():
                raise TimeoutError("save_episode() did not return")
            if "error" in box:
                raise box["error"]
            t_done = time.monotonic()
            cpu_save = cpu.stop()
            timing, save_s = box["result"]
            return _episode_result(duration, timing.summary(), camera_deltas(before, after), cpu_rec, cpu_save,
                                   rss_summary(sampler, t_start, t_save, t_done),
                                   late_ticks=late_ticks(timing),
                                   save_to_ready_s=save_s, save_to_ready_observed_s=t_done - t_save,
                                   copy_done_s=None)

        if args.warmup_s > 0:
            _log(f"lerobot: warm-up episode of {args.warmup_s:g} s")
            record(args.warmup_s)
        for duration in args.durations:
            _log(f"lerobot: episode of {duration:g} s")
            results.append(record(duration))
            r = results[-1]
            _log(f"lerobot: {duration:g} s done: p99 {r['period_error_ms']['p99_ms']:.2f} ms, "
                 f"save_episode {r['save_to_ready_s']:.1f} s")
    finally:
        if dataset is not None:
            try:
                dataset.finalize()  # lerobot's __del__ safety net hangs with image-writer threads
            except Exception as exc:  # noqa: BLE001 - shutdown continues
                _log(f"lerobot: finalize failed: {type(exc).__name__}: {exc}")
        if session is not None:
            session.close(save_in_progress=False, wait_for_copies=False)
        sampler.stop()
        import shutil

        shutil.rmtree(config.sim_rig.runtime_dir, ignore_errors=True)


def worker_main(args) -> int:
    import logging

    from app.startup import configure_process

    configure_process(logging.WARNING)
    signal.signal(signal.SIGTERM, _raise_interrupt)  # the parent's terminate shuts down cleanly
    workdir = Path(args.workdir)
    out = {"mode": args.worker, "episodes": [], "error": None}
    try:
        base, _gop, args.placement = run_parts(args.worker)
        if base.startswith("isr-teleop:"):
            args.frontend = base.split(":", 1)[1]
            args.gop = run_gop(args.worker, args.gops[0])
            runner = run_isr_teleop
        else:
            runner = {"lerobot": run_lerobot, "session": run_operator_session}[base]
        runner(args, workdir, out["episodes"])  # episodes done so far are reported even after a failure
    except KeyboardInterrupt:
        out["error"] = "interrupted"
    except Exception as exc:  # noqa: BLE001 - reported in the table, not a traceback
        import traceback

        traceback.print_exc()
        out["error"] = f"{type(exc).__name__}: {exc}"
    Path(args.worker_out).write_text(json.dumps(out, default=str))
    return 0 if out["error"] is None else 1


# ====================================================================================
# Report
# ====================================================================================


def _fmt(value, digits: int = 1, unit: str = "") -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "—"
    if isinstance(value, int):
        return f"{value}{unit}"
    return f"{value:.{digits}f}{unit}"


def _mark(ok: bool | None) -> str:
    return "" if ok is None else (" ✓" if ok else " ✗")


def _sum(d: dict | None) -> int | None:
    return None if d is None else int(sum(d.values()))


def _per_camera(d: dict | None) -> str:
    if d is None:
        return "—"
    return f"{sum(d.values())} (" + ", ".join(f"{k} {v}" for k, v in d.items()) + ")"


def rss_flat(episodes: list[dict]) -> tuple[bool | None, str]:
    """Flat: each episode ends within FLAT_RSS_MB of its 10 s value, and the longest episode's
    peak is within FLAT_RSS_MB of the shortest one's."""
    rows = [e for e in episodes if not e.get("failed") and e["rss"].get("end_mb") is not None]
    if not rows:
        return None, "no samples"
    growth = [e["rss"]["end_mb"] - e["rss"]["at_ref_mb"] for e in rows]
    spread = rows[-1]["rss"]["peak_mb"] - rows[0]["rss"]["peak_mb"]
    ok = max(growth) < FLAT_RSS_MB and spread < FLAT_RSS_MB
    return ok, f"growth within an episode ≤ {max(growth):+.0f} MB, peak {rows[-1]['duration_s']:g} s vs " \
               f"{rows[0]['duration_s']:g} s {spread:+.0f} MB"


def table(durations: list[float], runs: dict[str, dict]) -> str:
    columns = []  # (run, episode dict or None)
    for d in durations:
        for mode, run in runs.items():
            if run_parts(mode)[0] == "session":
                continue
            episode = next((e for e in run["episodes"] if e["duration_s"] == d), None)
            columns.append((mode, d, episode))
    header = "| metric | target | " + " | ".join(f"{run_title(m)} {d:g} s" for m, d, _ in columns) + " |"
    lines = [header, "|" + "---|" * (2 + len(columns))]

    def row(label: str, target: str, cell):
        cells = []
        for mode, _d, e in columns:
            cells.append("—" if e is None or e.get("failed") else cell(mode, e))
        lines.append(f"| {label} | {target} | " + " | ".join(cells) + " |")

    def pe(key):
        return lambda m, e: _fmt((e["period_error_ms"] or {}).get(key), 2)

    def aborts(m, e):
        attempts = e.get("aborted_attempts") or []
        text = f"{len(attempts)}: " + "; ".join(attempts) if attempts else "0"
        return ("**every attempt aborted**, " + text) if e.get("failed") else text

    lines.append("| aborted attempts (recorded again) | 0 | " + " | ".join(
        "—" if e is None else aborts(m, e) for m, _d, e in columns) + " |")
    row("frames recorded", "30 Hz × length", lambda m, e: f"{_fmt(e['frames'])} ({_fmt(e['achieved_hz'], 2)} Hz)")
    row("loop period error p50 (ms)", "", pe("p50_ms"))
    row("loop period error p99 (ms)", f"< {TARGET_P99_MS:g}", lambda m, e: _fmt(
        (e["period_error_ms"] or {}).get("p99_ms"), 2)
        + _mark((e["period_error_ms"] or {}).get("p99_ms", 1e9) < TARGET_P99_MS))
    row("loop period error max (ms)", f"< {TARGET_MAX_MS:g} (with the TUI)", lambda m, e: _fmt(
        (e["period_error_ms"] or {}).get("max_ms"), 1) + (_mark((e["period_error_ms"] or {}).get("max_ms", 1e9)
                                                              < TARGET_MAX_MS) if m.startswith("isr") else ""))
    def late(m, e):
        lt = e.get("late_ticks")
        if not lt:
            return "—"
        return (f"{_fmt(lt['p99_after_first_s_ms'], 2)}; worst at {lt['worst_at_s']:.1f} s; "
                f">2 ms: {lt.get('over_2ms', lt.get('ticks_over_2ms'))}, "
                f">10 ms: {lt.get('over_10ms', lt.get('ticks_over_10ms'))}")

    row("p99 without the first second (ms); worst tick at; late ticks", "", late)

    def stalled(m, e):
        ms = e.get("machine_stalls")
        if not ms or ms.get("during_stall") is None:
            return "—"
        late_count = (e.get("late_ticks") or {}).get("over_10ms", 0)
        other = ms["worst_other_ms"]
        worst_other = "none" if other is None else f"{_fmt(other, 1)} ms" + _mark(other < TARGET_MAX_MS)
        return (f"{ms['during_stall']} of {late_count}; machine stalls {len(ms['stalls'])}; "
                f"worst of the others: {worst_other}")

    row("ticks > 10 ms late during a machine-wide stall; worst of the other late ticks",
        f"others < {TARGET_MAX_MS:g}", stalled)
    def follower_age(m, e):
        age = (e.get("timing") or {}).get("follower_age") or {}
        return f"{_fmt(age.get('p99_ms'), 1)} / {_fmt(age.get('max_ms'), 1)}"

    # The session aborts an episode when the follower's feedback is older than its timeout; the
    # LeRobot loop records on, so this row shows what the same starvation did there.
    row("follower feedback age at the tick p99 / max (ms)", "< 100 (session aborts beyond)", follower_age)

    def leader_age(m, e):
        age = (e.get("timing") or {}).get("leader_age") or {}
        return f"{_fmt(age.get('p99_ms'), 1)} / {_fmt(age.get('max_ms'), 1)}"

    row("leader sample age at the tick p99 / max (ms)", "< 100 (the follower holds beyond)", leader_age)
    row("overruns per minute", "", lambda m, e: f"{_fmt(e['overruns_per_min'], 1)} ({_fmt(e['overruns'])})")

    row("camera frames skipped (timing)", "0", lambda m, e: _per_camera(e["camera_skipped_frames"])
        + _mark(_sum(e["camera_skipped_frames"]) == 0))
    row("camera frames repeated (timing)", "0", lambda m, e: _per_camera(e["camera_repeated_frames"])
        + _mark(_sum(e["camera_repeated_frames"]) == 0))
    def stats_dropped(m, e):
        cams = e["camera_stats"].values()
        if not cams:
            return "n/a (in the daemon)"
        total = sum(c["dropped"] for c in cams)
        return (f"{total} (source skipped {sum(c['skipped_by_source'] for c in cams)}, overwritten unread "
                f"{sum(c['overwritten_unread'] for c in cams)})" + _mark(total == 0))

    row("camera stats dropped, both cameras", "0", stats_dropped)
    row("save-to-ready (s)", f"< {TARGET_SAVE_TO_READY_S:g}", lambda m, e: _fmt(e["save_to_ready_s"], 2)
        + _mark(e["save_to_ready_s"] is not None and e["save_to_ready_s"] < TARGET_SAVE_TO_READY_S))
    def copy_done(m, e):
        if not m.startswith("isr-teleop"):
            return "n/a (no copy)"
        remux = e.get("copy_video") == "remux"
        return _fmt(e["copy_done_s"], 2) + (_mark(e["copy_done_s"] < TARGET_REMUX_COPY_S) if remux else "")

    row("save pressed → standardized copy done (s)", f"< {TARGET_REMUX_COPY_S:g} by remux", copy_done)
    def machine_speed(m, e):
        if not m.startswith("isr-teleop"):
            return "n/a"
        def speed(window: dict) -> str:
            return (f"{_fmt(window.get('median'), 2)} / {_fmt(window.get('slowest'), 2)} "
                    f"({_fmt(window.get('median_loop_ms'), 2)} ms)")

        return f"{speed(e.get('machine_speed_recording') or {})}; {speed(e.get('machine_speed_save') or {})}"

    row("machine speed while recording; save → copy done (median / slowest, × the run's fastest; "
        "the probe loop's median CPU time)", "", machine_speed)
    row("standardized copy's video (meta/isr.json); its frames selected", "remux at gop 1; during the raw save",
        lambda m, e: (f"{e.get('copy_video') or '—'} (raw gop {e.get('gop', '—')}); "
                      + {True: "during the raw save", False: "after the commit"}.get(e.get("copy_selected_early"), "—")
                      if m.startswith("isr-teleop") else "n/a"))
    row("raw video, both cameras (MB per minute)", "", lambda m, e: _fmt(e.get("raw_video_mb_per_min"), 1)
        if m.startswith("isr-teleop") else "n/a")
    row("lerobot's video encoder threads while recording: encode + its frame stats (cores; ms per frame "
        "per camera)", "", lambda m, e: (
        f"{_fmt(e.get('encoder_cores'), 3)}; {_fmt(e.get('encoder_ms_per_frame'), 2)}"
        if m.startswith("isr-teleop") and e.get("encoder_cores") is not None else "—"))
    row("ISR frames kept / recorded", "", lambda m, e: f"{e['isr_kept']} / {e['isr_total']}"
        if e.get("isr_kept") is not None else "—")

    def cpu(window):
        def cell(m, e):
            c = e[window]
            return f"{_fmt(c['cores'], 2)} ({_fmt(c['self_cores'], 2)} + {_fmt(c['children_cores'], 2)} children)"
        return cell

    row("CPU while recording (cores: process + children)", "", cpu("cpu_recording"))
    row("CPU save → ready / copy done (cores)", "", cpu("cpu_after_save"))
    row("wall time save → ready / copy done (s)", "", lambda m, e: _fmt(e["cpu_after_save"]["wall_s"], 1))
    def per_process(window):
        def cell(m, e):
            cpu = e.get(window)
            if not cpu:
                return "—"
            return ", ".join(f"{k} {_fmt(v, 2)}" for k, v in cpu["processes"].items())
        return cell

    def per_thread(window):
        def cell(m, e):
            cpu = e.get(window)
            if not cpu:
                return "—"
            top = sorted(cpu["threads"].items(), key=lambda kv: -kv[1])[:8]
            return ", ".join(f"{k} {v:.2f}" for k, v in top)
        return cell

    row("CPU per process while recording (cores)", "", per_process("process_cpu"))
    row("daemon's busiest threads while recording (cores)", "", per_thread("process_cpu"))
    row("CPU per process save → copy done (cores)", "", per_process("process_cpu_after_save"))
    row("daemon's busiest threads save → copy done (cores)", "", per_thread("process_cpu_after_save"))
    row("other processes' CPU while recording (cores)", "", lambda m, e: _fmt(
        e["cpu_recording"]["other_processes_cores"], 2))
    row("peak RSS while recording (MB)", "", lambda m, e: _fmt(e["rss"]["peak_mb"], 0))
    row("RSS at 10 s → end of episode (MB)", "flat", lambda m, e: (
        f"{_fmt(e['rss']['at_ref_mb'], 0)} → {_fmt(e['rss']['end_mb'], 0)}"
        + ("" if e["rss"]["ref_s"] is None or e["rss"]["ref_s"] >= RSS_REFERENCE_S
           else f" (at {e['rss']['ref_s']:.1f} s)")))
    row("peak RSS + children's private memory, recording + save (MB)", "", lambda m, e: _fmt(
        e["rss"].get("peak_with_children_mb"), 0))
    flat_cells = []
    for mode, run in runs.items():
        episodes = [e for e in run.get("episodes", []) if "rss" in e or e.get("failed")]
        if episodes and run_parts(mode)[0] != "session":
            ok, why = rss_flat(episodes)
            verdict = "unknown" if ok is None else ("flat" if ok else "NOT flat")
            flat_cells.append(f"{run_title(mode)}: {verdict}{_mark(ok)} ({why})")
    return "\n".join(lines) + "\n\nRSS flat in episode length (target): " + "; ".join(flat_cells)


def report(args, machine: dict, load_start, load_end, runs: dict, command: str) -> str:
    out = ["# Recording benchmark: isr-teleop vs LeRobot's default write path", ""]
    out.append(f"Command: `{command}`")
    out.append("")
    pk = ", ".join(f"{k} {v}" for k, v in machine["packages"].items())
    out.append(f"Machine: nproc {machine['nproc']}, {machine['cpu_model']}, {machine['mem_total_mb']} MB RAM, "
               f"{machine['python']}, {machine['platform']}; {pk}")
    out.append(f"Load average (1/5/15 min): at start {' / '.join(f'{v:.2f}' for v in load_start)}, "
               f"at end {' / '.join(f'{v:.2f}' for v in load_end)} (the end figure includes this benchmark)")
    others = [e["cpu_recording"]["other_processes_cores"] for r in runs.values() for e in r["episodes"]
              if "cpu_recording" in e and e["cpu_recording"]["other_processes_cores"] is not None]
    competing = load_start[0] > OTHER_LOAD_CORES or (others and max(others) > OTHER_LOAD_CORES)
    if competing:
        out.append("")
        out.append(f"**Note: other processes competed for the CPU** (load average {load_start[0]:.2f} before the "
                   f"benchmark started; other processes used up to {max(others or [0]):.2f} cores while recording, "
                   "see the row below). On a "
                   f"{machine['nproc']}-core machine this inflates period errors, save times and copy times; "
                   "re-run on an idle machine for clean figures.")
    out.append("")
    width, height = args.camera_size
    sized = ("" if tuple(args.camera_size) == RIG_CAMERA_SIZE
             else " (--camera-size: not the rig's, the figures are not comparable)")
    out.append(f"Rig: simulated (config/sim.toml), 2 cameras {width}×{height}{sized} at 30 Hz, "
               f"operator moving (idle {args.operator_idle_s:g} s between its demonstrations, its button presses "
               f"ignored); {args.warmup_s:g} s warm-up episode per run not reported. Simulated devices: "
               "'sim-rig process' = in `isr-teleop sim-rig` (the recording process holds the drivers alone: pty, "
               "unix_can bus, shared-memory cameras), 'sims in-process' = inside the recording process (renderers "
               "in its camera threads, a python-can virtual bus). isr-teleop: the daemon "
               "process (headless, or with the TUI attached in a terminal), h264 streaming encode in its writer "
               f"thread (raw keyframe interval: gop {', '.join(map(str, args.gops))}; 1 = every frame a keyframe, "
               "copied by packet into the standardized copy), ISR copy in a nice-10 child process; LeRobot "
               "default: PNG per frame (8 image-writer threads), libsvtav1 encode in save_episode().")
    if args.parallel:
        out.append("")
        out.append("**--parallel: the write paths ran at the same time and competed for the CPU; "
                   "these figures only show that the benchmark runs.**")
    out.append("")
    out.append(table(args.durations, runs))
    estops = estop_table(runs)
    if estops:
        out += ["", "E-stop latency: key press in the TUI (or `ctl estop` headless) → the stop frame on the bus, "
                    "from the daemon's own timestamp (CLOCK_MONOTONIC is shared across processes); the arm is "
                    "reset and engaged again between trials.", "", estops]
    for mode, run in runs.items():
        if run_parts(mode)[0] == "session":
            out += ["", session_table(run, args)]
    for mode, run in runs.items():
        if run.get("error"):
            out.append("")
            out.append(f"**{run_title(mode)} failed:** {run['error']}")
    return "\n".join(out)


def estop_table(runs: dict) -> str:
    lines = []
    for mode, run in runs.items():
        entry = next((e for e in run.get("episodes", []) if "estop_latency_ms" in e), None)
        if not entry or not entry["estop_latency_ms"]:
            continue
        values = np.asarray(entry["estop_latency_ms"])
        p99 = float(np.percentile(values, 99))
        in_daemon = np.asarray(entry.get("estop_in_daemon_ms") or [np.nan])
        lines.append(f"| {run_title(mode)} | {len(values)} | {np.percentile(values, 50):.2f} | {p99:.2f}"
                     f"{_mark(p99 < TARGET_ESTOP_P99_MS)} | {values.max():.2f} | {np.percentile(in_daemon, 50):.2f} / "
                     f"{in_daemon.max():.2f} |")
    if not lines:
        return ""
    return "\n".join([f"| front end | trials | p50 (ms) | p99 (ms), target < {TARGET_ESTOP_P99_MS:g} | max (ms) | "
                      "of which in the daemon, p50 / max (ms) |", "|---|---:|---:|---:|---:|---:|", *lines])


def session_table(run: dict, args) -> str:
    """The synthetic operator's own session with the TUI attached: every episode, and the worst."""
    episodes = [e for e in run.get("episodes", []) if "state" in e]
    cpu = next((e["session_cpu"] for e in run.get("episodes", []) if "session_cpu" in e), None)
    saved = [e for e in episodes if e["state"] == "saved" and e.get("timing")]
    aborted = [e for e in episodes if e["state"] == "aborted"]
    out = [f"Operator session: the synthetic operator records on its own for {args.session_s:g} s with the TUI "
           "attached (idle 4 s between demonstrations, its buttons start and save episodes).", ""]
    out.append("| episode | state | frames | period error p99 / max (ms) | camera repeated + skipped "
               "(front, wrist) | note |")
    out.append("|---:|---|---:|---:|---|---|")
    for e in episodes:
        t = e.get("timing") or {}
        pe = t.get("period_error") or {}
        rep_ = t.get("camera_repeated_frames") or {}
        skip = t.get("camera_skipped_frames") or {}
        cams = ", ".join(f"{rep_.get(c, 0) + skip.get(c, 0)}" for c in sorted(set(rep_) | set(skip)))
        p99, mx = pe.get("p99_ms"), pe.get("max_ms")
        out.append(f"| {e['number']} | {e['state']} | {e['frames']} | {_fmt(p99, 2)} / {_fmt(mx, 1)} | "
                   f"{cams or '—'} | {e.get('message') or ''} |")
    worst_p99 = max((e["timing"]["period_error"]["p99_ms"] for e in saved), default=None)
    worst_max = max((e["timing"]["period_error"]["max_ms"] for e in saved), default=None)
    worst_cam = max((e["timing"]["camera_repeated_frames"].get(c, 0) + e["timing"]["camera_skipped_frames"].get(c, 0)
                     for e in saved for c in e["timing"]["camera_repeated_frames"]), default=None)
    out.append("")
    out.append(f"Session summary: {len(saved)} saved, {len(aborted)} aborted{_mark(not aborted)} (target 0); "
               f"worst p99 {_fmt(worst_p99, 2)} ms{_mark(worst_p99 is not None and worst_p99 < TARGET_P99_MS)}, "
               f"worst max {_fmt(worst_max, 1)} ms{_mark(worst_max is not None and worst_max < TARGET_MAX_MS)}, "
               f"worst camera repeated + skipped per camera per episode {_fmt(worst_cam)}"
               f"{_mark(worst_cam is not None and worst_cam <= 1)} (target ≤ 1)"
               + ("; CPU: " + ", ".join(f"{k} {_fmt(v, 2)}" for k, v in cpu["processes"].items()) if cpu else ""))
    return "\n".join(out)


# ====================================================================================
# Main
# ====================================================================================


def _durations(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated seconds, got {text!r}") from None
    if not values or any(v <= 0 for v in values):
        raise argparse.ArgumentTypeError("durations must be positive")
    return values


def _camera_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT, e.g. 320x240, got {text!r}") from None
    from sim_drivers.camera import stamp_frame_index

    try:  # the frame stamp's own rule for the smallest frame it fits in
        stamp_frame_index(np.zeros((max(height, 1), max(width, 1), 3), np.uint8), 0)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"{text}: {exc}") from None
    return width, height


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--durations", type=_durations, default=_durations("30,120,300"),
                   help="episode lengths in seconds, comma-separated (default 30,120,300)")
    p.add_argument("--quick", action="store_true", help="episodes of 5 and 10 s (overrides --durations)")
    p.add_argument("--modes", default=",".join(MODES),
                   help=f"write paths to run, comma-separated (default {','.join(MODES)})")
    p.add_argument("--frontends", default=",".join(FRONTENDS),
                   help="isr-teleop's front ends, each its own daemon run: headless (ctl only) and/or tui "
                        "(the TUI attached in a terminal); default both")
    p.add_argument("--sim-rig", default=",".join(PLACEMENTS),
                   help="where the simulated devices run, each its own run: own (the sim-rig process, as the "
                        "product runs them) and/or in-process (inside the recording process); default both")
    p.add_argument("--runs", default=None,
                   help="exactly these runs, comma-separated, instead of --modes x --frontends x --sim-rig x --gops, "
                        "e.g. isr-teleop:headless@own,isr-teleop:tui@in-process,lerobot@own")
    p.add_argument("--gops", default="1",
                   help="raw keyframe intervals ([dataset] gop), comma-separated: one headless daemon run per "
                        "value when more than one is given, e.g. 1,2 for remux against re-encode (default 1)")
    p.add_argument("--estop-trials", type=int, default=20,
                   help="e-stops per isr-teleop run after its episodes, key/ctl -> frame on the bus (default 20)")
    p.add_argument("--session-s", type=float, default=0.0,
                   help="also run an operator session of this many seconds with the TUI attached, the "
                        "synthetic operator pressing the leader's buttons (default 0: none; 600 = 10 min)")
    p.add_argument("--warmup-s", type=float, default=3.0,
                   help="unreported warm-up episode per write path (0 = none; default 3)")
    p.add_argument("--operator-idle-s", type=float, default=1.0,
                   help="synthetic operator's rest between demonstrations (default 1; large = arm at rest)")
    p.add_argument("--retries", type=int, default=3,
                   help="times an episode the session aborted is recorded again (default 3)")
    p.add_argument("--copy-timeout", type=float, default=900.0,
                   help="seconds to wait for a save or a standardized copy (default 900)")
    p.add_argument("--camera-size", type=_camera_size, default=RIG_CAMERA_SIZE,
                   help="both cameras' WIDTHxHEIGHT (default 640x480, the rig's); smaller ones cost less to render "
                        "and encode, for checking that the benchmark runs (no smaller than the frame stamp needs)")
    p.add_argument("--engage-ramp-s", type=float, default=None,
                   help="seconds the follower ramps to the leader's pose at each engage (default: config/sim.toml's); "
                        "the e-stop trials engage again after each stop")
    p.add_argument("--parallel", action="store_true",
                   help="run the write paths at the same time (quicker, but they compete for the CPU, so "
                        "the figures are not comparable; for checking that the benchmark runs). No thread asks "
                        "for SCHED_FIFO then: several real-time rigs on one machine starve each other's "
                        "ordinary threads")
    p.add_argument("--workdir", type=Path, default=None,
                   help="where the datasets go (default: a temporary directory, removed afterwards)")
    p.add_argument("--keep", action="store_true", help="keep the datasets written")
    p.add_argument("--json", type=Path, default=None, help="also write the results as JSON here")
    p.add_argument("--from-json", type=Path, default=None,
                   help="print the report of a run saved with --json, without running anything")
    p.add_argument("--worker", help=argparse.SUPPRESS)
    p.add_argument("--worker-out", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.quick:
        args.durations = [5.0, 10.0]
    args.modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    bad = [m for m in args.modes if m not in MODES]
    if bad:
        p.error(f"unknown mode(s) {bad}; choose from {MODES}")
    args.frontends = [f.strip() for f in args.frontends.split(",") if f.strip()]
    bad = [f for f in args.frontends if f not in FRONTENDS]
    if bad:
        p.error(f"unknown front end(s) {bad}; choose from {FRONTENDS}")
    try:
        args.gops = [int(g) for g in str(args.gops).split(",") if g.strip()]
    except ValueError:
        p.error(f"--gops: expected comma-separated integers, got {args.gops!r}")
    if not args.gops or any(g < 1 for g in args.gops):
        p.error("--gops: keyframe intervals must be >= 1")
    args.sim_rig = [v.strip() for v in args.sim_rig.split(",") if v.strip()]
    bad = [v for v in args.sim_rig if v not in PLACEMENTS]
    if bad or not args.sim_rig:
        p.error(f"unknown --sim-rig placement(s) {bad}; choose from {PLACEMENTS}")
    if args.runs is not None:
        args.runs = [r.strip() for r in args.runs.split(",") if r.strip()]
        bad = [r for r in args.runs if run_parts(r)[0] not in BASE_RUNS]
        if bad:
            p.error(f"unknown run(s) {bad}; a run is one of {', '.join(BASE_RUNS)} with tags @own or @in-process "
                    "and, for isr-teleop:headless, @gopN")
    else:
        args.runs = []
        for placement in args.sim_rig:
            for run in BASE_RUNS:
                if run.split(":")[0] not in args.modes or (":" in run and run.split(":")[1] not in args.frontends):
                    continue
                if run == "isr-teleop:headless" and len(args.gops) > 1:
                    args.runs += [f"{run}{GOP_SUFFIX}{g}@{placement}" for g in args.gops]
                else:
                    args.runs.append(f"{run}@{placement}")
    if args.session_s > 0:
        args.runs.append(f"session@{args.sim_rig[0]}")
    return args


def _worker_command(args, mode: str, workdir: Path) -> list[str]:
    return [sys.executable, str(Path(__file__).resolve()), "--worker", mode,
           "--workdir", str(workdir), "--durations", ",".join(f"{d:g}" for d in args.durations),
           "--warmup-s", str(args.warmup_s), "--operator-idle-s", str(args.operator_idle_s),
           "--copy-timeout", str(args.copy_timeout), "--retries", str(args.retries),
           "--estop-trials", str(args.estop_trials), "--session-s", str(args.session_s),
           "--gops", ",".join(map(str, args.gops)), "--camera-size", "x".join(map(str, args.camera_size)),
           *(["--engage-ramp-s", str(args.engage_ramp_s)] if args.engage_ramp_s is not None else []),
           *(["--parallel"] if args.parallel else [])]


def run_workers(args, workdir: Path) -> tuple[dict[str, dict], bool]:
    """One worker process per write path, one after the other unless --parallel.
    Returns the results and whether the run was interrupted."""
    procs: dict[str, subprocess.Popen] = {}
    interrupted = False
    try:
        for mode in args.runs:
            directory = workdir / mode.replace(":", "-").replace("@", "-")
            directory.mkdir(parents=True, exist_ok=True)
            _log(f"{mode}: starting worker (episodes {', '.join(f'{d:g}' for d in args.durations)} s)")
            procs[mode] = subprocess.Popen(
                [*_worker_command(args, mode, directory), "--worker-out", str(directory / "result.json")],
                cwd=REPO)
            if not args.parallel:
                procs[mode].wait()
        for proc in procs.values():
            proc.wait()
    except KeyboardInterrupt:
        interrupted = True
        _log("interrupted: workers shut down")
    finally:
        for proc in procs.values():
            if proc.poll() is None:  # interrupted: each worker shuts its rig and writers down
                proc.terminate()
        for proc in procs.values():
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    runs = {}
    for mode, proc in procs.items():
        try:
            runs[mode] = json.loads((workdir / mode.replace(":", "-").replace("@", "-") / "result.json").read_text())
        except (OSError, ValueError):
            runs[mode] = {"mode": mode, "episodes": [],
                          "error": f"worker exited with code {proc.returncode} and no results"}
    return runs, interrupted


def main(argv=None) -> int:
    args = parse_args(argv)
    if args.worker:
        return worker_main(args)
    if args.from_json is not None:
        saved = json.loads(args.from_json.read_text())
        saved_args = argparse.Namespace(**{**vars(args), **saved["args"]})
        print(report(saved_args, saved["machine"], saved["loadavg_start"], saved["loadavg_end"],
                     saved["results"], saved["command"]))
        return 0
    command = shlex.join(getattr(sys, "orig_argv", [sys.executable, *sys.argv]))
    machine = machine_info()
    load_start = os.getloadavg()
    created = args.workdir is None
    workdir = Path(tempfile.mkdtemp(prefix="bench_record_")) if created else args.workdir
    workdir.mkdir(parents=True, exist_ok=True)
    previous_term = signal.signal(signal.SIGTERM, _raise_interrupt)
    try:
        runs, interrupted = run_workers(args, workdir)
    finally:
        signal.signal(signal.SIGTERM, previous_term)
        if created and not args.keep:
            import shutil

            shutil.rmtree(workdir, ignore_errors=True)
        elif args.keep or not created:
            _log(f"datasets kept in {workdir}")
    load_end = os.getloadavg()
    print(report(args, machine, load_start, load_end, runs, command))
    if args.json is not None:
        args.json.write_text(json.dumps({
            "command": command, "machine": machine, "loadavg_start": load_start, "loadavg_end": load_end,
            "args": {k: str(v) if isinstance(v, Path) else v for k, v in vars(args).items()},
            "targets": {"period_error_p99_ms": TARGET_P99_MS, "dropped_frames": 0,
                        "save_to_ready_s": TARGET_SAVE_TO_READY_S, "rss_flat_mb": FLAT_RSS_MB,
                        "remux_copy_done_s": TARGET_REMUX_COPY_S},
            "results": runs,
        }, indent=2, default=str))
    if interrupted:
        return 130
    return 1 if any(r.get("error") for r in runs.values()) else 0


if __name__ == "__main__":
    sys.exit(main())
