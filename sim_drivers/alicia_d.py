"""Simulated Alicia-D leader on a pseudo-terminal.

The real :class:`drivers.alicia_d.AliciaD` opens :attr:`SimAliciaD.port` (the pty slave)
with pyserial and cannot tell the difference: replies are built with the same codec,
byte for byte. Protocol "g3" answers requests (firmware 6.1): status, version,
temperature, velocity, gripper type and self-check (the last two as the vendor SDK sends
them); "g2"/"g1" stream the legacy joint and gripper/button frames at ``legacy_rate_hz``
instead.
"""

from __future__ import annotations

import collections
import os
import random
import select
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Callable, Literal

import numpy as np

from drivers.alicia_d import codec

SimProtocol = Literal["g3", "g2", "g1"]
FaultName = Literal["garbage", "bitflip", "truncate", "silence", "bad_raw", "gripper_raw", "error_reply"]

DEFAULT_SERIAL = "ADLS2026SIM00001"
_DEFAULT_FIRMWARE = {"g3": "6.1.0", "g2": "6.0.0", "g1": "5.4.0"}


@dataclass(frozen=True, eq=False)
class LeaderPose:
    """What the operator is doing with the leader.

    ``gripper`` is openness 0..1 (1.0 = trigger released); ``left_button`` is the held
    dead-man key, ``right_button`` the episode start/stop key.
    """

    joints_rad: np.ndarray
    gripper: float = 1.0
    left_button: bool = False
    right_button: bool = False

    def __post_init__(self) -> None:
        joints = np.array(self.joints_rad, dtype=np.float64).reshape(-1)
        if joints.shape != (6,):
            raise ValueError(f"LeaderPose.joints_rad must have 6 values, got shape {joints.shape}")
        joints.setflags(write=False)
        object.__setattr__(self, "joints_rad", joints)


def _zero_pose() -> LeaderPose:
    return LeaderPose(np.zeros(6))


@dataclass
class _Faults:
    garbage: bytearray = field(default_factory=bytearray)
    bitflips: int = 0
    bitflip_anywhere: bool = False
    truncations: int = 0
    silent_until: float = 0.0
    raw_override: tuple[int, ...] = ()
    raw_override_count: int = 0
    gripper_raw_override: int = 0
    gripper_raw_override_count: int = 0
    error_replies: list[bytes] = field(default_factory=list)


class SimAliciaD:
    """A simulated leader arm serving a pty from one thread.

    Records what the host sent: ``torque_enabled`` (None until commanded),
    ``torque_commands``, ``zero_requests``, ``status_polls``, ``version_queries``,
    ``velocity_queries``, ``self_check_requests``, ``unknown_commands`` and ``commands`` (a
    Counter of (cmd, func)).

    ``velocities_raw`` (u16 words, see ``codec.VelocityReport``) and ``self_check_mask`` are
    what the velocity and self-check replies report; a still, healthy arm by default.
    """

    def __init__(
        self,
        pose_source: Callable[[], LeaderPose] = _zero_pose,
        *,
        protocol: SimProtocol = "g3",
        serial: str = DEFAULT_SERIAL,
        firmware: str | None = None,
        hardware: str | None = None,
        legacy_rate_hz: float = 200.0,
        legacy_gripper_closed_raw: int = codec.LEGACY_GRIPPER_CLOSED_RAW_50MM,
        temperatures_c: tuple[int, ...] = (35, 35, 36, 34, 33, 33),
        velocities_raw: tuple[int, ...] = (0,) * 6,
        self_check_mask: int = 0,
        answer_legacy_version: bool = True,
        seed: int = 0,
    ) -> None:
        if protocol not in ("g3", "g2", "g1"):
            raise ValueError(f"protocol must be 'g3', 'g2' or 'g1', got {protocol!r}")
        if legacy_rate_hz <= 0:
            raise ValueError(f"legacy_rate_hz must be > 0, got {legacy_rate_hz}")
        self.pose_source = pose_source
        self.protocol: SimProtocol = protocol
        self.serial = serial
        self.firmware = firmware or _DEFAULT_FIRMWARE[protocol]
        self.hardware = hardware or self.firmware
        self.legacy_rate_hz = legacy_rate_hz
        self.legacy_gripper_closed_raw = legacy_gripper_closed_raw
        self.temperatures_c = temperatures_c
        self.velocities_raw = velocities_raw
        self.self_check_mask = self_check_mask
        self.answer_legacy_version = answer_legacy_version
        self._rng = random.Random(seed)
        self._lock = threading.Lock()
        self._faults = _Faults()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._master_fd: int | None = None
        self._slave_fd: int | None = None
        self._wake_r: int | None = None
        self._wake_w: int | None = None
        self.port: str | None = None
        # What the host sent
        self.commands: collections.Counter[tuple[int, int | None]] = collections.Counter()
        self.torque_enabled: bool | None = None
        self.torque_commands: list[bool] = []
        self.zero_requests = 0
        self.status_polls = 0
        self.version_queries = 0
        self.velocity_queries = 0
        self.self_check_requests = 0
        self.unknown_commands = 0
        self.host_check_failures = 0
        # What the simulator did
        self.replies_sent = 0
        self.stream_frames_sent = 0
        self.requests_ignored_silent = 0
        self.bytes_lost = 0  # nobody reading and the pty buffer full, as on a real UART
        self.last_error: str | None = None

    # ================================================================================
    # Lifecycle
    # ================================================================================

    def __enter__(self) -> "SimAliciaD":
        self.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.stop()

    def io_thread_ids(self) -> dict[str, int]:
        thread = self._thread
        return {"sim-alicia-d": thread.native_id} if thread is not None and thread.native_id else {}

    @property
    def slave_fd(self) -> int | None:
        """The simulator's own descriptor of the pty slave (open while it runs)."""
        return self._slave_fd

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self) -> None:
        """Create the pty (``.port`` becomes its slave path) and serve it. Idempotent."""
        if self.running:
            return
        master_fd, slave_fd = os.openpty()
        # Raw slave: no echo, no CR/LF translation, before anyone opens it.
        tty.setraw(slave_fd)
        os.set_blocking(master_fd, False)
        self._master_fd, self._slave_fd = master_fd, slave_fd
        self._wake_r, self._wake_w = os.pipe()
        # The simulator keeps its own slave fd open so the master never reads EIO while
        # the host has the port closed (e.g. between reconnects).
        self.port = os.ttyname(slave_fd)
        self._stop.clear()
        # Dummy-byte requests: the host's self-check request says LEN = 0 but carries one byte.
        self._parser = codec.StreamParser(
            "g3" if self.protocol == "g3" else "legacy", accept_dummy_byte_requests=self.protocol == "g3"
        )
        self._thread = threading.Thread(target=self._serve, name=f"sim-alicia-d[{self.port}]", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop serving and close the pty (the host sees the device vanish). Idempotent."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        self._wake()
        thread.join(timeout=2.0)
        self._thread = None
        for name in ("_master_fd", "_slave_fd", "_wake_r", "_wake_w"):
            fd = getattr(self, name)
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, name, None)

    def _wake(self) -> None:
        if self._wake_w is not None:
            try:
                os.write(self._wake_w, b"\x00")
            except OSError:
                pass

    # ================================================================================
    # Fault injection
    # ================================================================================

    def inject(self, fault: FaultName, **kwargs: object) -> None:
        """Inject a fault into the outgoing byte stream.

        * ``inject("garbage", n=32)``: n random bytes before the next reply/stream frame;
        * ``inject("bitflip", count=1, anywhere=False)``: flip one random bit in each of
          the next ``count`` frames (in the payload/check, or anywhere with ``anywhere``);
        * ``inject("truncate", count=1)``: send only a random prefix of the next frames;
        * ``inject("silence", seconds=0.5)``: ignore requests and stop streaming;
        * ``inject("bad_raw", joints_raw=[...6 u16...], count=1)``: correctly framed replies
          carrying these joint counts (e.g. > 4095), for the driver's plausibility checks;
        * ``inject("gripper_raw", raw=1050, count=1)``: status replies whose gripper word is
          ``raw`` (e.g. a trigger that reads above 1000);
        * ``inject("error_reply", frame=b"...")`` or ``inject("error_reply", code=1, param=0)``:
          send that 0xEE frame (raw bytes, or built in the project's layout) instead of the
          next reply.
        """
        with self._lock:
            if fault == "garbage":
                count = int(kwargs.get("n", 32))
                self._faults.garbage += bytes(self._rng.randrange(256) for _ in range(count))
            elif fault == "bitflip":
                self._faults.bitflips += int(kwargs.get("count", 1))
                self._faults.bitflip_anywhere = bool(kwargs.get("anywhere", False))
            elif fault == "truncate":
                self._faults.truncations += int(kwargs.get("count", 1))
            elif fault == "bad_raw":
                values = tuple(int(v) for v in kwargs["joints_raw"])  # type: ignore[union-attr]
                if len(values) != 6:
                    raise ValueError(f"bad_raw needs 6 joint raws, got {len(values)}")
                self._faults.raw_override = values
                self._faults.raw_override_count += int(kwargs.get("count", 1))
            elif fault == "gripper_raw":
                raw = int(kwargs["raw"])  # type: ignore[call-overload]
                if not 0 <= raw <= 0xFFFF:
                    raise ValueError(f"gripper_raw must fit in u16, got {raw}")
                self._faults.gripper_raw_override = raw
                self._faults.gripper_raw_override_count += int(kwargs.get("count", 1))  # type: ignore[call-overload]
            elif fault == "error_reply":
                if "frame" in kwargs:
                    frame = bytes(kwargs["frame"])  # type: ignore[arg-type]
                else:
                    frame = codec.encode_error_reply(int(kwargs.get("code", 0)), int(kwargs.get("param", 0)))  # type: ignore[call-overload]
                self._faults.error_replies.append(frame)
            elif fault == "silence":
                seconds = float(kwargs.get("seconds", 0.5))
                self._faults.silent_until = max(self._faults.silent_until, time.monotonic() + seconds)
            else:
                raise ValueError(
                    f"unknown fault {fault!r}; use garbage, bitflip, truncate, silence, bad_raw, gripper_raw or error_reply"
                )
        self._wake()

    @property
    def silent(self) -> bool:
        with self._lock:
            return time.monotonic() < self._faults.silent_until

    def pending_faults(self) -> int:
        """Frames still to be corrupted plus garbage bytes still to be sent."""
        with self._lock:
            f = self._faults
            return (
                f.bitflips
                + f.truncations
                + len(f.garbage)
                + f.raw_override_count
                + f.gripper_raw_override_count
                + len(f.error_replies)
            )

    def _apply_faults(self, frame: bytes) -> bytes:
        with self._lock:
            f = self._faults
            out = bytearray(f.garbage)
            f.garbage.clear()
            body = bytearray(frame)
            if f.bitflips > 0:
                f.bitflips -= 1
                # Default: inside CMD..CHK, so the footer still matches and the check must catch it.
                lo, hi = (0, len(body) - 1) if f.bitflip_anywhere else (1, len(body) - 2)
                index = self._rng.randint(lo, hi)
                body[index] ^= 1 << self._rng.randrange(8)
            if f.truncations > 0:
                f.truncations -= 1
                body = body[: self._rng.randint(1, len(body) - 1)]
            out += body
            return bytes(out)

    # ================================================================================
    # Serving
    # ================================================================================

    def _serve(self) -> None:
        assert self._master_fd is not None and self._wake_r is not None
        master, wake = self._master_fd, self._wake_r
        streaming = self.protocol != "g3"
        period = 1.0 / self.legacy_rate_hz
        next_emit = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_emit - time.monotonic()) if streaming else None
            try:
                readable, _, _ = select.select([master, wake], [], [], timeout)
            except (OSError, ValueError):
                break
            if wake in readable:
                os.read(wake, 4096)
            if master in readable:
                try:
                    data = os.read(master, 4096)
                except BlockingIOError:
                    data = b""
                except OSError as exc:
                    self.last_error = f"pty read failed: {exc}"
                    break
                if data:
                    self._guarded(self._on_host_bytes, data)
            if streaming and time.monotonic() >= next_emit:
                self._guarded(self._emit_legacy_stream)
                next_emit += period
                now = time.monotonic()
                if now - next_emit > period:  # fell behind: skip, do not burst
                    next_emit = now + period

    def _guarded(self, handler: Callable[..., None], *args: bytes) -> None:
        try:
            handler(*args)
        except Exception as exc:  # a bad fault/pose must not kill the device thread
            self.last_error = f"{handler.__name__} failed: {type(exc).__name__}: {exc}"

    def _write(self, data: bytes) -> None:
        if self._master_fd is None:
            return
        try:
            written = os.write(self._master_fd, data)
        except BlockingIOError:
            written = 0
        except OSError as exc:
            self.last_error = f"pty write failed: {exc}"
            return
        self.bytes_lost += len(data) - written

    def _send(self, frame: bytes) -> None:
        with self._lock:
            if self._faults.error_replies:
                frame = self._faults.error_replies.pop(0)  # in place of this reply
        self._write(self._apply_faults(frame))

    def _pose(self) -> LeaderPose | None:
        try:
            return self.pose_source()
        except Exception as exc:  # a broken pose source must not kill the device thread
            self.last_error = f"pose_source failed: {type(exc).__name__}: {exc}"
            return None

    def _on_host_bytes(self, data: bytes) -> None:
        checks_before = self._parser.check_failures
        frames = self._parser.feed(data)
        silent = self.silent
        new_check_failures = self._parser.check_failures - checks_before
        self.host_check_failures += new_check_failures
        if self.protocol == "g3" and not silent:
            for _ in range(new_check_failures):
                self._send(codec.encode_error_reply(0x01, 0x00))
        for frame in frames:
            self.commands[(frame.cmd, frame.func)] += 1
            if silent:
                self.requests_ignored_silent += 1
                self._record_side_effects(frame)
                continue
            if frame.generation == "g3":
                self._answer_g3(frame)
            else:
                self._answer_legacy(frame)

    def _record_side_effects(self, frame: codec.Frame) -> None:
        """Torque and zero act even while the link back to the host is silent."""
        if frame.generation == "g3":
            if frame.cmd == codec.CMD_TORQUE and frame.data:
                self._set_torque(frame.data[0] != 0)
            elif frame.cmd == codec.CMD_ZERO:
                self.zero_requests += 1
        else:
            if frame.cmd == codec.LEGACY_CMD_TORQUE and frame.data:
                self._set_torque(frame.data[0] != 0)
            elif frame.cmd == codec.LEGACY_CMD_ZERO:
                self.zero_requests += 1

    def _set_torque(self, on: bool) -> None:
        self.torque_enabled = on
        self.torque_commands.append(on)

    def _answer_g3(self, frame: codec.Frame) -> None:
        key = (frame.cmd, frame.func)
        if key == (codec.CMD_READ, codec.FUNC_STATUS):
            self.status_polls += 1
            pose = self._pose()
            if pose is not None:
                self._send(self._status_reply(pose))
                self.replies_sent += 1
        elif frame.cmd == codec.CMD_VERSION:
            self.version_queries += 1
            self._send(codec.encode_version_reply(self.serial, self.hardware, self.firmware))
            self.replies_sent += 1
        elif key == (codec.CMD_READ, codec.FUNC_TEMPERATURE):
            self._send(codec.encode_temperature_reply(self.temperatures_c))
            self.replies_sent += 1
        elif key == (codec.CMD_READ, codec.FUNC_VELOCITY):
            self.velocity_queries += 1
            self._send(codec.encode_velocity_reply(self.velocities_raw))
            self.replies_sent += 1
        elif key == (codec.CMD_SELF_CHECK, codec.FUNC_DEFAULT):
            self.self_check_requests += 1
            self._send(codec.encode_self_check_reply(self.self_check_mask))
            self.replies_sent += 1
        elif key == (codec.CMD_GRIPPER_TYPE, codec.FUNC_GRIPPER_TYPE):
            self._send(codec.encode_g3(codec.CMD_GRIPPER_TYPE, codec.FUNC_GRIPPER_TYPE, b"\x00"))
            self.replies_sent += 1
        elif frame.cmd in (codec.CMD_TORQUE, codec.CMD_ZERO):
            self._record_side_effects(frame)  # no reply, as on the real firmware
        else:
            self.unknown_commands += 1
            self._send(codec.encode_error_reply(0x03, frame.cmd))
            self.replies_sent += 1

    def _answer_legacy(self, frame: codec.Frame) -> None:
        if frame.cmd == codec.LEGACY_CMD_VERSION:
            self.version_queries += 1
            if self.answer_legacy_version:
                self._send(codec.encode_legacy_version_reply(self.firmware))
                self.replies_sent += 1
        elif frame.cmd in (codec.LEGACY_CMD_TORQUE, codec.LEGACY_CMD_ZERO):
            self._record_side_effects(frame)
        else:
            self.unknown_commands += 1

    def _joints_raw(self, pose: LeaderPose) -> list[int]:
        with self._lock:
            if self._faults.raw_override_count > 0:
                self._faults.raw_override_count -= 1
                return list(self._faults.raw_override)
        return [codec.rad_to_raw(float(q)) for q in pose.joints_rad]

    def _status_reply(self, pose: LeaderPose) -> bytes:
        joints_raw = self._joints_raw(pose)
        gripper_raw = int(round(min(max(pose.gripper, 0.0), 1.0) * codec.GRIPPER_RAW_MAX))
        with self._lock:
            if self._faults.gripper_raw_override_count > 0:
                self._faults.gripper_raw_override_count -= 1
                gripper_raw = self._faults.gripper_raw_override
        status = (codec.STATUS_RIGHT_BUTTON if pose.right_button else 0) | (
            codec.STATUS_LEFT_BUTTON if pose.left_button else 0
        )
        return codec.encode_status_reply(joints_raw, gripper_raw, status)

    def _emit_legacy_stream(self) -> None:
        if self.silent:
            return
        pose = self._pose()
        if pose is None:
            return
        generation: Literal["g1", "g2"] = "g2" if self.protocol == "g2" else "g1"
        joints_raw = self._joints_raw(pose)
        pot = codec.openness_to_legacy_pot(pose.gripper, self.legacy_gripper_closed_raw)
        self._send(codec.encode_legacy_joints(codec.legacy_servos_from_joints(joints_raw), generation=generation))
        self._send(
            codec.encode_legacy_gripper(pot, pose.left_button, pose.right_button, range_raw=pot, generation=generation)
        )
        self.stream_frames_sent += 2
