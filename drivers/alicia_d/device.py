"""Alicia-D leader arm device: owns the serial port and the poll thread.

The leader is read, never driven: it normally runs with torque off so the operator can
move it freely, and ``connect()`` leaves the torque alone unless the config says
otherwise. The re-zero command is irreversible and is only sent by
:meth:`AliciaD.rezero_current_pose` with :data:`REZERO_CONFIRMATION`.

Gripper convention: ``LeaderSample.gripper`` is the trigger OPENNESS in 0..1, where
1.0 = trigger released (open) and 0.0 = fully squeezed. On G3 it is raw/1000; on legacy
firmware it is derived from the trigger potentiometer (2048 = released,
``legacy_gripper_closed_raw`` = squeezed).
"""

from __future__ import annotations

import collections
import logging
import math
import select
import threading
import time
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np
import serial

from drivers.alicia_d import codec

log = logging.getLogger(__name__)

REZERO_CONFIRMATION = "I understand this cannot be undone"

ProtocolChoice = Literal["auto", "g3", "legacy"]
DetectedProtocol = Literal["g3", "g2", "g1"]

# Legacy devices stream on their own; the reader waits this long per slice so that
# disconnect() is noticed promptly.
_LEGACY_LISTEN_SLICE_S = 0.05
# Read timeout for platforms whose serial object has no selectable file descriptor.
_FALLBACK_READ_TIMEOUT_S = 0.002
_TIMING_HISTORY = 4096


class AliciaDError(RuntimeError):
    """Base error of the Alicia-D driver."""


class AliciaDConnectionError(AliciaDError):
    """The port cannot be opened or no Alicia-D protocol answered in time."""


@dataclass(frozen=True)
class AliciaDConfig:
    """Leader arm settings. Units are in the names.

    ``baudrate``: 1 000 000 for firmware 6.x; older (<6.x) firmware may need 921 600.
    ``protocol``: "auto" (G3 version query, else listen for a legacy G1/G2 stream),
    "g3" or "legacy".
    ``max_joint_speed_rad_s`` / ``jump_margin_rad``: a sample whose joints moved more than
    ``max_joint_speed_rad_s * dt + jump_margin_rad`` since the last accepted sample is
    rejected as corrupted (dt is floored at ``min_jump_dt_s`` because several frames can
    arrive in one read).
    ``button_debounce_samples``: a button state must repeat in this many consecutive
    frames before it counts, so a single corrupted status byte cannot start an episode.
    ``torque_on_connect``: None leaves the torque as it is.
    ``error_code_layout``: which reading of an 0xEE error frame leads in ``last_device_error``
    ("project": DATA[0]/DATA[1]; "vendor_sdk": frame[3]/frame[4] as alicia_d_sdk reads it). The
    G3 layout is unconfirmed; both readings and the raw bytes are always kept, so a real error
    frame shows which one to set here.
    ``error_frame_history``: how many of the latest error frames ``LeaderStats`` keeps as hex.
    """

    port: str
    baudrate: int = 1_000_000
    poll_hz: float = 200.0
    protocol: ProtocolChoice = "auto"
    max_joint_speed_rad_s: float = 20.0
    jump_margin_rad: float = 0.05
    min_jump_dt_s: float = 0.005
    detect_timeout_s: float = 2.0
    version_retry_s: float = 0.25
    legacy_detect_frames: int = 3
    legacy_version_timeout_s: float = 0.3
    legacy_mirror_tolerance_raw: int = 64
    legacy_gripper_closed_raw: int = codec.LEGACY_GRIPPER_CLOSED_RAW_50MM
    button_debounce_samples: int = 2
    torque_on_connect: bool | None = None
    write_timeout_s: float = 0.1
    reconnect: bool = True
    reconnect_interval_s: float = 0.5
    stale_after_s: float = 0.1
    stats_window_s: float = 1.0
    reject_follower_serial: bool = True
    error_code_layout: codec.ErrorCodeLayout = "project"
    error_frame_history: int = 16

    def __post_init__(self) -> None:
        def require(ok: bool, key: str, allowed: str) -> None:
            if not ok:
                raise ValueError(f"AliciaDConfig.{key}={getattr(self, key)!r}: must be {allowed}")

        require(isinstance(self.port, str) and bool(self.port), "port", "a non-empty device path")
        require(self.baudrate > 0, "baudrate", "> 0 (1000000 for firmware 6.x, 921600 for older)")
        require(0.0 < self.poll_hz <= 1000.0, "poll_hz", "in (0, 1000] Hz")
        require(self.protocol in ("auto", "g3", "legacy"), "protocol", "'auto', 'g3' or 'legacy'")
        require(self.max_joint_speed_rad_s > 0.0, "max_joint_speed_rad_s", "> 0 rad/s")
        require(self.jump_margin_rad >= 0.0, "jump_margin_rad", ">= 0 rad")
        require(self.min_jump_dt_s >= 0.0, "min_jump_dt_s", ">= 0 s")
        require(self.detect_timeout_s > 0.0, "detect_timeout_s", "> 0 s")
        require(self.version_retry_s > 0.0, "version_retry_s", "> 0 s")
        require(self.legacy_detect_frames >= 1, "legacy_detect_frames", ">= 1")
        require(self.legacy_version_timeout_s >= 0.0, "legacy_version_timeout_s", ">= 0 s")
        require(0 <= self.legacy_mirror_tolerance_raw <= 4095, "legacy_mirror_tolerance_raw", "in 0..4095 counts")
        require(
            self.legacy_gripper_closed_raw > codec.LEGACY_GRIPPER_OPEN_RAW,
            "legacy_gripper_closed_raw",
            f"> {codec.LEGACY_GRIPPER_OPEN_RAW} counts (3290 for 50 mm, 3600 for 100 mm)",
        )
        require(self.button_debounce_samples >= 1, "button_debounce_samples", ">= 1")
        require(self.write_timeout_s > 0.0, "write_timeout_s", "> 0 s")
        require(self.reconnect_interval_s > 0.0, "reconnect_interval_s", "> 0 s")
        require(self.stale_after_s > 0.0, "stale_after_s", "> 0 s")
        require(self.stats_window_s > 0.0, "stats_window_s", "> 0 s")
        require(
            self.error_code_layout in codec.ERROR_CODE_LAYOUTS,
            "error_code_layout",
            " or ".join(repr(v) for v in codec.ERROR_CODE_LAYOUTS),
        )
        require(
            isinstance(self.error_frame_history, int) and 1 <= self.error_frame_history <= 1024,
            "error_frame_history",
            "an integer in 1..1024",
        )


@dataclass(frozen=True)
class LeaderInfo:
    serial: str
    firmware: str
    hardware: str
    protocol: DetectedProtocol


@dataclass(frozen=True, eq=False)
class LeaderSample:
    """One accepted reading.

    ``gripper`` is OPENNESS 0..1: 1.0 = trigger released (open), 0.0 = fully squeezed.
    ``left_button`` is the held dead-man/enable key; ``right_button`` is the episode key
    (use :meth:`AliciaD.pop_right_presses` for its presses). ``t_monotonic`` is the host's
    time.monotonic() when the bytes were read; ``seq`` counts accepted samples from 1.
    """

    joints_rad: np.ndarray
    gripper: float
    left_button: bool
    right_button: bool
    t_monotonic: float
    seq: int
    overheat: bool = False


@dataclass(frozen=True)
class LeaderStats:
    """Counters since connect() plus timing over the last ``stats_window_s``.

    Framing: ``frames`` accepted; ``check_failures`` / ``footer_failures`` /
    ``malformed_frames`` (LEN too large, unknown legacy id) are rejected candidates, each
    one a ``resyncs`` (one byte dropped); ``bytes_skipped`` are bytes before a header;
    ``bytes_dropped`` = skipped + resyncs. ``joint_frames`` = ``samples`` +
    joint-frame rejections; ``rejections`` names each plausibility reason
    (``rejected_implausible`` is their sum). ``timeouts``: G3 polls with no status reply
    before the next poll was due (device silent, corrupted reply, or host overloaded).
    ``achieved_hz`` and ``interval_p50/p99_s`` come from the receipt times of accepted
    samples; ``round_trip_*`` is poll write -> reply read; ``sample_age_s`` is now minus
    the latest sample's receipt time, and ``stale`` means it exceeds ``stale_after_s``.
    ``last_error`` describes the last serial problem (None while all is well).
    Gripper: a G3 trigger word above 1000 is clamped to 1000 and the sample kept;
    ``gripper_clamps`` counts those samples and ``gripper_raw_max`` is the highest word seen
    (a trigger that reads high shows here). Device error frames (0xEE): ``error_frames``
    counts them, ``last_device_error`` describes the latest in both candidate layouts, and
    ``recent_error_frames`` holds the latest ones as hex (oldest first); every one is also
    logged with its raw bytes.
    """

    connected: bool
    protocol: str | None
    polls: int
    frames: int
    joint_frames: int
    samples: int
    check_failures: int
    footer_failures: int
    malformed_frames: int
    resyncs: int
    bytes_dropped: int
    bytes_skipped: int
    rejected_implausible: int
    rejections: dict[str, int]
    timeouts: int
    decode_errors: int
    error_frames: int
    last_device_error: str | None
    unknown_status_bytes: int
    overruns: int
    write_timeouts: int
    port_errors: int
    reconnects: int
    achieved_hz: float
    sample_age_s: float | None
    stale: bool
    interval_p50_s: float | None
    interval_p99_s: float | None
    round_trip_p50_s: float | None
    round_trip_p99_s: float | None
    last_error: str | None
    overheat: bool
    gripper_clamps: int = 0
    gripper_raw_max: int | None = None
    recent_error_frames: tuple[str, ...] = ()


class _DebouncedButton:
    """A button whose new state must repeat ``required`` times before it is taken."""

    def __init__(self, required: int) -> None:
        self.required = required
        self.state = False
        self._candidate_count = 0

    def update(self, pressed: bool) -> bool:
        """Feed one observation; returns True on a debounced rising edge."""
        if pressed == self.state:
            self._candidate_count = 0
            return False
        self._candidate_count += 1
        if self._candidate_count < self.required:
            return False
        self.state = pressed
        self._candidate_count = 0
        return pressed


def _wrapped_difference(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    # Wrist joints are continuous: a step across +-pi is a small motion, not a jump.
    return (a - b + math.pi) % (2.0 * math.pi) - math.pi


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


JOINT_NAMES = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")


class AliciaD:
    """Alicia-D leader arm over USB serial.

    Usage::

        with AliciaD(AliciaDConfig(port="/dev/ttyACM0")) as leader:
            sample = leader.latest()
    """

    # Feature name -> unit, in LeaderSample order (joints_rad[0..5], gripper, buttons).
    observation_features: dict[str, str] = {
        **{name: "rad" for name in JOINT_NAMES},
        "gripper": "openness 0..1 (1 = trigger released, 0 = fully squeezed)",
        "left_button": "bool, held (dead-man / enable)",
        "right_button": "bool; presses via pop_right_presses() start/stop episodes",
    }

    def __init__(self, config: AliciaDConfig) -> None:
        self.config = config
        self._serial: serial.Serial | None = None
        self._select_fd: int | None = None
        self._parser = codec.StreamParser("auto")
        self._info: LeaderInfo | None = None
        self._lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._reset_state()

    def _reset_state(self) -> None:
        self._latest: LeaderSample | None = None
        self._seq = 0
        self._left = _DebouncedButton(self.config.button_debounce_samples)
        self._right = _DebouncedButton(self.config.button_debounce_samples)
        self._right_presses = 0
        self._last_joints: np.ndarray | None = None
        self._last_joints_t = 0.0
        self._gripper = 1.0
        self._overheat = False
        self._polls = 0
        self._status_replies = 0
        self._joint_frames = 0
        self._timeouts = 0
        self._decode_errors = 0
        self._error_frames = 0
        self._last_device_error: str | None = None
        self._recent_error_frames: collections.deque[str] = collections.deque(maxlen=self.config.error_frame_history)
        self._pending_log: list[str] = []  # written after the lock is released
        self._gripper_clamps = 0
        self._gripper_raw_max: int | None = None
        self._unknown_status = 0
        self._rejections: collections.Counter[str] = collections.Counter()
        self._overruns = 0
        self._write_timeouts = 0
        self._port_errors = 0
        self._reconnects = 0
        self._last_error: str | None = None
        self._sample_times: collections.deque[float] = collections.deque(maxlen=_TIMING_HISTORY)
        self._round_trips: collections.deque[float] = collections.deque(maxlen=_TIMING_HISTORY)
        self._torque_commanded: bool | None = None

    # ================================================================================
    # Lifecycle
    # ================================================================================

    def __enter__(self) -> "AliciaD":
        self.connect()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.disconnect()

    @property
    def is_connected(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def connect(self) -> None:
        """Open the port, detect the protocol generation and start the poll thread.

        Raises AliciaDConnectionError if the port cannot be opened or nothing answers
        within ``detect_timeout_s``.
        """
        if self.is_connected:
            return
        self._reset_state()
        self._parser = codec.StreamParser("auto" if self.config.protocol == "auto" else self.config.protocol)
        port = self._open_port()
        self._serial = port
        try:
            self._info = self._detect(port)
        except BaseException:
            self._close_port()
            raise
        self._parser.set_mode("g3" if self._info.protocol == "g3" else "legacy")
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"alicia-d-poll[{self.config.port}]", daemon=True)
        self._thread.start()
        if self.config.torque_on_connect is not None:
            self.set_torque(self.config.torque_on_connect)

    def disconnect(self) -> None:
        """Stop the poll thread and close the port (torque is left as it is)."""
        self._stop.set()
        thread = self._thread
        if thread is not None:
            thread.join(timeout=2.0)
        self._thread = None
        self._close_port()

    def io_thread_ids(self) -> dict[str, int]:
        """Native id of the poll thread, for the application's scheduling."""
        thread = self._thread
        return {"leader-poll": thread.native_id} if thread is not None and thread.native_id else {}

    @property
    def info(self) -> LeaderInfo:
        if self._info is None:
            raise AliciaDError("not connected: call connect() first")
        return self._info

    # ================================================================================
    # Readings
    # ================================================================================

    def latest(self) -> LeaderSample | None:
        with self._lock:
            return self._latest

    def pop_right_presses(self) -> int:
        """Debounced rising edges of the right (episode) button since the last call."""
        with self._lock:
            presses, self._right_presses = self._right_presses, 0
            return presses

    @property
    def left_button_held(self) -> bool:
        with self._lock:
            return self._left.state

    @property
    def torque_commanded(self) -> bool | None:
        """Last torque command sent (the device does not acknowledge it); None = untouched."""
        return self._torque_commanded

    def stats(self) -> LeaderStats:
        now = time.monotonic()
        with self._lock:
            parser = self._parser
            window_start = now - self.config.stats_window_s
            recent = [t for t in self._sample_times if t >= window_start]
            if len(recent) >= 2 and recent[-1] > recent[0]:
                achieved_hz = (len(recent) - 1) / (recent[-1] - recent[0])
            else:
                achieved_hz = 0.0
            intervals = list(np.diff(recent)) if len(recent) >= 2 else []
            round_trips = list(self._round_trips)[-len(recent) :] if recent else []
            age = None if self._latest is None else now - self._latest.t_monotonic
            return LeaderStats(
                connected=self._serial is not None and self.is_connected,
                protocol=None if self._info is None else self._info.protocol,
                polls=self._polls,
                frames=parser.frames,
                joint_frames=self._joint_frames,
                samples=self._seq,
                check_failures=parser.check_failures,
                footer_failures=parser.footer_failures,
                malformed_frames=parser.malformed,
                resyncs=parser.resyncs,
                bytes_dropped=parser.bytes_dropped,
                bytes_skipped=parser.bytes_skipped,
                rejected_implausible=sum(self._rejections.values()),
                rejections=dict(self._rejections),
                timeouts=self._timeouts,
                decode_errors=self._decode_errors,
                error_frames=self._error_frames,
                last_device_error=self._last_device_error,
                unknown_status_bytes=self._unknown_status,
                overruns=self._overruns,
                write_timeouts=self._write_timeouts,
                port_errors=self._port_errors,
                reconnects=self._reconnects,
                achieved_hz=achieved_hz,
                sample_age_s=age,
                stale=age is None or age > self.config.stale_after_s,
                interval_p50_s=_percentile(intervals, 50),
                interval_p99_s=_percentile(intervals, 99),
                round_trip_p50_s=_percentile(round_trips, 50),
                round_trip_p99_s=_percentile(round_trips, 99),
                last_error=self._last_error,
                overheat=self._overheat,
                gripper_clamps=self._gripper_clamps,
                gripper_raw_max=self._gripper_raw_max,
                recent_error_frames=tuple(self._recent_error_frames),
            )

    # ================================================================================
    # Commands
    # ================================================================================

    def set_torque(self, on: bool) -> None:
        """Torque on holds the arm; off lets the operator move it (normal leader use).

        Fire and forget: the firmware sends no acknowledgement.
        """
        legacy = self.info.protocol != "g3"
        self._send(codec.build_legacy_torque(on) if legacy else codec.build_torque(on))
        self._torque_commanded = bool(on)

    def rezero_current_pose(self, confirm: str) -> None:
        """IRREVERSIBLY make the current pose the joint zero.

        The factory calibration cannot be restored without Synria's jig, so this only
        sends when ``confirm`` equals :data:`REZERO_CONFIRMATION`.
        """
        if confirm != REZERO_CONFIRMATION:
            raise ValueError(f"re-zero refused: pass confirm={REZERO_CONFIRMATION!r} to overwrite the calibration")
        legacy = self.info.protocol != "g3"
        self._send(codec.build_legacy_zero_current_pose() if legacy else codec.build_zero_current_pose())

    def _send(self, frame: bytes) -> None:
        port = self._serial
        if port is None or not self.is_connected:
            raise AliciaDError(f"Alicia-D on {self.config.port} is not connected")
        try:
            self._write(port, frame)
        except (serial.SerialException, OSError) as exc:
            raise AliciaDError(f"write to {self.config.port} failed: {exc}") from exc

    def _write(self, port: serial.Serial, frame: bytes) -> None:
        with self._write_lock:
            port.write(frame)

    # ================================================================================
    # Port handling
    # ================================================================================

    def _open_port(self) -> serial.Serial:
        port = serial.Serial()
        port.port = self.config.port
        port.baudrate = self.config.baudrate
        port.bytesize = serial.EIGHTBITS
        port.parity = serial.PARITY_NONE
        port.stopbits = serial.STOPBITS_ONE
        port.xonxoff = False
        port.rtscts = False
        port.dsrdtr = False
        port.timeout = 0  # reads never block: waiting is done in select() with a deadline
        port.write_timeout = self.config.write_timeout_s
        # Set before open so the lines never glitch; some controllers ignore TX while DTR is low.
        port.dtr = True
        port.rts = False
        try:
            port.exclusive = True
        except (AttributeError, ValueError):
            pass  # not supported on this platform
        try:
            port.open()
            port.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise AliciaDConnectionError(
                f"cannot open Alicia-D port {self.config.port!r} at {self.config.baudrate} baud: {exc}"
            ) from exc
        try:
            self._select_fd = port.fileno()
        except (AttributeError, NotImplementedError, OSError):
            self._select_fd = None
            port.timeout = _FALLBACK_READ_TIMEOUT_S
        return port

    def _close_port(self) -> None:
        port, self._serial = self._serial, None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                pass

    def _read_available(self, port: serial.Serial, timeout_s: float) -> bytes:
        """Bytes that arrive within ``timeout_s`` (b"" if none); blocks without spinning."""
        if self._select_fd is not None:
            readable, _, _ = select.select([self._select_fd], [], [], max(timeout_s, 0.0))
            if not readable:
                return b""
            waiting = port.in_waiting
            # readable with nothing waiting means hang-up: read() then raises SerialException
            return port.read(waiting if waiting > 0 else 1)
        return port.read(max(port.in_waiting, 1))

    # ================================================================================
    # Detection
    # ================================================================================

    def _detect(self, port: serial.Serial) -> LeaderInfo:
        cfg = self.config
        want_g3 = cfg.protocol in ("auto", "g3")
        want_legacy = cfg.protocol in ("auto", "legacy")
        start = time.monotonic()
        deadline = start + cfg.detect_timeout_s
        next_query = start
        legacy_seen: collections.Counter[str] = collections.Counter()
        while True:
            now = time.monotonic()
            if now >= deadline:
                break
            if want_g3 and now >= next_query:
                self._write_during_detect(port, codec.build_version_query())
                next_query = now + cfg.version_retry_s
            wake_at = min(deadline, next_query) if want_g3 else deadline
            data = self._read_available(port, wake_at - time.monotonic())
            for frame in self._parser.feed(data):
                if frame.cmd == codec.CMD_ERROR:
                    with self._lock:
                        self._on_error_report(codec.decode_error(frame))
                    self._flush_log()
                    continue
                if frame.generation == "g3" and frame.cmd == codec.CMD_VERSION:
                    try:
                        version = codec.decode_version(frame)
                    except codec.FrameDecodeError:
                        continue
                    self._check_leader_serial(version.serial)
                    return LeaderInfo(version.serial, version.firmware, version.hardware, "g3")
                if want_legacy and frame.generation == "legacy" and (
                    frame.cmd in codec.LEGACY_JOINT_COMMANDS or frame.cmd in codec.LEGACY_GRIPPER_COMMANDS
                ):
                    generation = "g2" if frame.cmd in (codec.LEGACY_CMD_JOINTS_G2, codec.LEGACY_CMD_GRIPPER_G2) else "g1"
                    legacy_seen[generation] += 1
                    if legacy_seen[generation] >= cfg.legacy_detect_frames:
                        return self._legacy_info(port, generation)
        tried = []
        if want_g3:
            tried.append("sent the G3 version query")
        if want_legacy:
            tried.append("listened for a G1/G2 joint stream")
        raise AliciaDConnectionError(
            f"no Alicia-D protocol detected on {cfg.port!r} within {cfg.detect_timeout_s:.1f} s "
            f"({' and '.join(tried)}); check the cable, power and baud rate "
            f"({cfg.baudrate}; firmware 6.x uses 1000000, older firmware 921600)"
        )

    def _write_during_detect(self, port: serial.Serial, frame: bytes) -> None:
        try:
            self._write(port, frame)
        except (serial.SerialException, OSError) as exc:
            raise AliciaDConnectionError(f"write to {self.config.port!r} failed during detection: {exc}") from exc

    def _check_leader_serial(self, serial_number: str) -> None:
        if self.config.reject_follower_serial and serial_number.startswith("ADF"):
            raise AliciaDConnectionError(
                f"device on {self.config.port!r} reports serial {serial_number!r}: that is an Alicia-D "
                "follower arm, not the leader (leader serials start with 'ADL')"
            )

    def _legacy_info(self, port: serial.Serial, generation: Literal["g1", "g2"]) -> LeaderInfo:
        """Legacy firmware has no serial number; its version query is answered by some units."""
        firmware = ""
        if self.config.legacy_version_timeout_s > 0:
            self._write_during_detect(port, codec.build_legacy_version_query())
            deadline = time.monotonic() + self.config.legacy_version_timeout_s
            while not firmware and (remaining := deadline - time.monotonic()) > 0:
                for frame in self._parser.feed(self._read_available(port, remaining)):
                    if frame.generation == "legacy" and frame.cmd == codec.LEGACY_CMD_VERSION:
                        try:
                            firmware = codec.decode_legacy_version(frame).firmware
                        except codec.FrameDecodeError:
                            continue
        return LeaderInfo(serial="", firmware=firmware, hardware="", protocol=generation)

    # ================================================================================
    # Poll thread
    # ================================================================================

    def _run(self) -> None:
        period = 1.0 / self.config.poll_hz
        polling = self.info.protocol == "g3"
        next_poll = time.monotonic()
        while not self._stop.is_set():
            port = self._serial
            if port is None:
                self._reopen_after_error()
                next_poll = time.monotonic()
                continue
            try:
                if polling:
                    self._poll_cycle(port, deadline=next_poll + period)
                else:
                    self._listen(port, until=time.monotonic() + _LEGACY_LISTEN_SLICE_S)
            except serial.SerialTimeoutException as exc:
                with self._lock:
                    self._write_timeouts += 1
                    self._last_error = f"write timeout: {exc}"
            except (serial.SerialException, OSError) as exc:
                self._on_port_error(exc)
                continue
            except Exception as exc:  # keep reading whatever goes wrong; report it instead
                with self._lock:
                    self._last_error = f"internal error: {type(exc).__name__}: {exc}"
                self._stop.wait(period)
            if polling:
                next_poll += period
                now = time.monotonic()
                if now - next_poll > period:  # lost more than a whole slot: realign, don't burst
                    with self._lock:
                        self._overruns += 1
                    next_poll = now

    def _poll_cycle(self, port: serial.Serial, deadline: float) -> None:
        """Send one joint poll, then read (and use) everything until the next poll is due."""
        self._write(port, codec.build_status_poll())
        sent_at = time.monotonic()
        with self._lock:
            self._polls += 1
            replies_before = self._status_replies
        answered = False
        while (remaining := deadline - time.monotonic()) > 0:
            data = self._read_available(port, remaining)
            if not data:
                continue
            received_at = time.monotonic()
            with self._lock:
                self._ingest(data, received_at)
                if not answered and self._status_replies > replies_before:
                    answered = True
                    self._round_trips.append(received_at - sent_at)
                queued_log = bool(self._pending_log)
            if queued_log:
                self._flush_log()
        if not answered:
            with self._lock:
                self._timeouts += 1

    def _listen(self, port: serial.Serial, until: float) -> None:
        while (remaining := until - time.monotonic()) > 0 and not self._stop.is_set():
            data = self._read_available(port, remaining)
            if data:
                received_at = time.monotonic()
                with self._lock:
                    self._ingest(data, received_at)
                    queued_log = bool(self._pending_log)
                if queued_log:
                    self._flush_log()

    def _on_port_error(self, exc: BaseException) -> None:
        with self._lock:
            self._port_errors += 1
            self._last_error = f"serial error on {self.config.port}: {exc}"
        self._close_port()

    def _reopen_after_error(self) -> None:
        if not self.config.reconnect:
            self._stop.wait(self.config.reconnect_interval_s)
            return
        if self._stop.wait(self.config.reconnect_interval_s):
            return
        try:
            port = self._open_port()
        except AliciaDConnectionError as exc:
            with self._lock:
                self._last_error = f"reconnect failed: {exc}"
            return
        with self._lock:
            self._parser.clear()
            self._reconnects += 1
            self._last_error = f"reconnected after: {self._last_error}"
        self._serial = port

    # ================================================================================
    # Frame handling (called with self._lock held)
    # ================================================================================

    def _ingest(self, data: bytes, received_at: float) -> None:
        for frame in self._parser.feed(data):
            try:
                message = codec.decode(frame)
            except codec.FrameDecodeError:
                self._decode_errors += 1
                continue
            if isinstance(message, codec.StatusReport):
                self._status_replies += 1
                self._joint_frames += 1
                self._on_status(message, received_at)
            elif isinstance(message, codec.LegacyJointReport):
                self._joint_frames += 1
                self._on_legacy_joints(message, received_at)
            elif isinstance(message, codec.LegacyGripperReport):
                self._on_legacy_gripper(message)
            elif isinstance(message, codec.ErrorReport):
                self._on_error_report(message)

    def _on_error_report(self, report: codec.ErrorReport) -> None:
        self._error_frames += 1
        self._last_device_error = report.summary(self.config.error_code_layout)
        self._recent_error_frames.append(report.hex)
        self._pending_log.append(f"Alicia-D on {self.config.port}: {self._last_device_error}")

    def _flush_log(self) -> None:
        """Log what _ingest queued; called without the lock so a slow log handler cannot stall readers."""
        with self._lock:
            lines, self._pending_log = self._pending_log, []
        for line in lines:
            log.warning("%s", line)

    def _reject(self, reason: str) -> None:
        self._rejections[reason] += 1

    def _joints_plausible(self, joints_raw: tuple[int, ...], received_at: float) -> np.ndarray | None:
        if max(joints_raw) > codec.RAW_MAX:
            self._reject("joint_raw_out_of_range")
            return None
        joints = np.array([codec.raw_to_rad(raw) for raw in joints_raw], dtype=np.float64)
        if self._last_joints is not None:
            dt = max(received_at - self._last_joints_t, self.config.min_jump_dt_s)
            limit = self.config.max_joint_speed_rad_s * dt + self.config.jump_margin_rad
            if np.any(np.abs(_wrapped_difference(joints, self._last_joints)) > limit):
                self._reject("joint_jump")
                return None
        return joints

    def _update_buttons(self, left: bool, right: bool) -> None:
        self._left.update(left)
        if self._right.update(right):
            self._right_presses += 1

    def _on_status(self, report: codec.StatusReport, received_at: float) -> None:
        joints = self._joints_plausible(report.joints_raw, received_at)
        if joints is None:
            return
        # A trigger that reads a little above its range must not cost the whole sample (the
        # follower would hold as if the leader had gone stale): the openness is clipped to 1.0.
        raw = report.gripper_raw
        if self._gripper_raw_max is None or raw > self._gripper_raw_max:
            self._gripper_raw_max = raw
        if raw > codec.GRIPPER_RAW_MAX:
            self._gripper_clamps += 1
        if report.buttons_valid:
            self._update_buttons(report.left_button, report.right_button)
        elif not report.overheat:
            self._unknown_status += 1  # hold the buttons: this byte's bits are not button bits
        self._overheat = report.overheat
        self._gripper = report.gripper_openness
        self._publish(joints, received_at)

    def _on_legacy_joints(self, report: codec.LegacyJointReport, received_at: float) -> None:
        if max(report.servos_raw) > codec.RAW_MAX:
            self._reject("joint_raw_out_of_range")
            return
        if report.mirror_error > self.config.legacy_mirror_tolerance_raw:
            self._reject("mirror_mismatch")
            return
        joints = self._joints_plausible(report.joints_raw, received_at)
        if joints is not None:
            self._publish(joints, received_at)

    def _on_legacy_gripper(self, report: codec.LegacyGripperReport) -> None:
        if report.pot_raw > codec.RAW_MAX:
            self._reject("gripper_raw_out_of_range")
            return
        if not report.buttons_valid:
            self._reject("button_byte")
            return
        self._gripper = report.openness(self.config.legacy_gripper_closed_raw)
        self._update_buttons(report.left_button, report.right_button)

    def _publish(self, joints: np.ndarray, received_at: float) -> None:
        joints.setflags(write=False)
        self._last_joints = joints
        self._last_joints_t = received_at
        self._seq += 1
        self._sample_times.append(received_at)
        self._latest = LeaderSample(
            joints_rad=joints,
            gripper=self._gripper,
            left_button=self._left.state,
            right_button=self._right.state,
            t_monotonic=received_at,
            seq=self._seq,
            overheat=self._overheat,
        )


# ====================================================================================
# Benchmark helper
# ====================================================================================


@dataclass(frozen=True)
class LeaderTiming:
    """What a consumer reading ``latest()`` at ``probe_hz`` sees."""

    duration_s: float
    samples: int
    achieved_hz: float
    age_p50_s: float
    age_p99_s: float
    age_max_s: float
    interval_p50_s: float | None
    interval_p99_s: float | None
    process_cpu_s: float
    ages_s: np.ndarray = field(repr=False)


def measure_timing(
    leader: AliciaD,
    duration_s: float = 2.0,
    probe_hz: float = 1000.0,
    clock: Callable[[], float] = time.monotonic,
) -> LeaderTiming:
    """Probe ``leader.latest()`` at ``probe_hz`` (absolute deadlines) for ``duration_s``.

    Sample age = probe time - sample receipt time; achieved rate from the seq counter.
    ``process_cpu_s`` is this process's CPU time over the run (driver thread included).
    """
    period = 1.0 / probe_hz
    ages: list[float] = []
    receipt_times: list[float] = []
    first = leader.latest()
    first_seq = 0 if first is None else first.seq
    last_seq = first_seq
    cpu_start = time.process_time()
    start = clock()
    next_probe = start
    while (now := clock()) < start + duration_s:
        sample = leader.latest()
        if sample is not None:
            ages.append(now - sample.t_monotonic)
            if sample.seq != last_seq:
                receipt_times.append(sample.t_monotonic)
                last_seq = sample.seq
        next_probe += period
        delay = next_probe - clock()
        if delay > 0:
            time.sleep(delay)
    elapsed = clock() - start
    cpu = time.process_time() - cpu_start
    age_array = np.asarray(ages, dtype=np.float64)
    intervals = np.diff(receipt_times)
    return LeaderTiming(
        duration_s=elapsed,
        samples=last_seq - first_seq,
        achieved_hz=(last_seq - first_seq) / elapsed if elapsed > 0 else 0.0,
        age_p50_s=float(np.percentile(age_array, 50)) if ages else math.nan,
        age_p99_s=float(np.percentile(age_array, 99)) if ages else math.nan,
        age_max_s=float(age_array.max()) if ages else math.nan,
        interval_p50_s=float(np.percentile(intervals, 50)) if intervals.size else None,
        interval_p99_s=float(np.percentile(intervals, 99)) if intervals.size else None,
        process_cpu_s=cpu,
        ages_s=age_array,
    )
