"""What is plugged in: RealSense cameras, serial ports (which one is an Alicia-D), CAN interfaces
(which one has a Piper), and the rig-config lines that select them.

Every probe is read-only. On a serial port only the Alicia-D driver's own connect-time queries go
out (the version query, then status polls until the port is closed again; never torque, zero or
motion). On a CAN bus only the Piper's firmware query goes out, and its feedback is listened to;
the arm is never enabled, moded or moved. Each probe is a plain function that can be replaced by a
fake (the listing functions take it as an argument), and every result is a plain dataclass.
"""

from __future__ import annotations

import json
import math
import subprocess
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from drivers.alicia_d import AliciaD, AliciaDConfig, AliciaDError
from drivers.piper import Piper, PiperConfig

#: Baud rates tried on each serial port: firmware 6.x talks at 1 000 000, older firmware at 921 600.
ALICIA_D_BAUDRATES = (1_000_000, 921_600)
#: sysfs `type` of a CAN network interface (ARPHRD_CAN).
ARPHRD_CAN = 280
_IFF_UP = 0x1


# ==================================================================================== RealSense
@dataclass(frozen=True)
class RealSenseCamera:
    serial: str
    name: str
    firmware: str = ""
    usb_type: str = ""  # "3.2", "2.1", ...: the link the camera enumerated on
    product_line: str = ""
    physical_port: str = ""


@dataclass(frozen=True)
class RealSenseListing:
    """`cameras` found; `unavailable_reason` says why none could be looked for (pyrealsense2 missing,
    the SDK failing), and is None when the list is simply what is plugged in."""

    cameras: tuple[RealSenseCamera, ...]
    unavailable_reason: str | None = None


def list_realsense_cameras(rs_module: Any = None) -> RealSenseListing:
    """The RealSense devices librealsense sees. `rs_module` replaces pyrealsense2 (tests)."""
    from drivers.cameras.realsense_source import INSTALL_HINT, read_camera_info

    rs = rs_module
    if rs is None:
        try:
            import pyrealsense2 as rs
        except ImportError as exc:
            return RealSenseListing((), f"pyrealsense2 is not installed ({exc}): {INSTALL_HINT}")
    try:
        devices = list(rs.context().query_devices())
    except RuntimeError as exc:
        return RealSenseListing((), f"librealsense could not list devices: {exc}")
    cameras = []
    for device in devices:
        info = read_camera_info(rs, device)
        cameras.append(RealSenseCamera(
            serial=info.get("serial", ""),
            name=info.get("name", ""),
            firmware=info.get("firmware", ""),
            usb_type=info.get("usb_type", ""),
            product_line=info.get("product_line", ""),
            physical_port=info.get("physical_port", ""),
        ))
    return RealSenseListing(tuple(cameras))


# ==================================================================================== serial ports
@dataclass(frozen=True)
class AliciaDIdentity:
    """What an Alicia-D said about itself. Legacy (G1/G2) firmware reports no serial number."""

    port: str
    serial: str
    firmware: str
    hardware: str
    protocol: str  # "g3", "g2" or "g1"
    baudrate: int

    @property
    def role(self) -> str:
        """"leader" (serial ADL...), "follower" (ADF...) or "unknown" (no or another serial)."""
        if self.serial.startswith("ADL"):
            return "leader"
        if self.serial.startswith("ADF"):
            return "follower"
        return "unknown"


@dataclass(frozen=True)
class SerialPort:
    """One serial port and, if it was probed, what answered. `probe_note` says why nothing did
    (or why the port was not probed); both it and `alicia_d` are None when probing was off."""

    device: str
    description: str = ""
    vid: int | None = None
    pid: int | None = None
    usb_serial_number: str | None = None
    manufacturer: str | None = None
    product: str | None = None
    location: str | None = None
    alicia_d: AliciaDIdentity | None = None
    probe_note: str | None = None

    @property
    def usb_id(self) -> str | None:
        """"1a86:55d3" style, None for a port that is not on USB."""
        return None if self.vid is None or self.pid is None else f"{self.vid:04x}:{self.pid:04x}"


def probe_alicia_d(
    port: str,
    *,
    baudrates: Sequence[int] = ALICIA_D_BAUDRATES,
    timeout_s: float = 0.5,
    device_factory: Callable[[AliciaDConfig], Any] = AliciaD,
) -> AliciaDIdentity:
    """Ask `port` whether it is an Alicia-D, at each baud rate in turn, through the driver's own
    connect (version query; a legacy device is recognised from the stream it sends by itself).
    Torque is left alone and nothing else is sent. Raises AliciaDError when nothing answered."""
    failures = []
    for baudrate in baudrates:
        config = AliciaDConfig(
            port=port,
            baudrate=int(baudrate),
            detect_timeout_s=timeout_s,
            version_retry_s=max(timeout_s / 3.0, 0.01),
            legacy_version_timeout_s=min(0.3, timeout_s),
            torque_on_connect=None,
            reconnect=False,
            reject_follower_serial=False,  # report a follower arm as one instead of failing
        )
        device = device_factory(config)
        try:
            device.connect()
            info = device.info
        except AliciaDError as exc:
            failures.append(str(exc))
            continue
        finally:
            device.disconnect()
        return AliciaDIdentity(port=port, serial=info.serial, firmware=info.firmware, hardware=info.hardware,
                               protocol=info.protocol, baudrate=int(baudrate))
    raise AliciaDError("; ".join(dict.fromkeys(failures)) or f"no baud rate to try on {port!r}")


def _system_serial_ports() -> list:
    from serial.tools import list_ports

    return list(list_ports.comports())


def list_serial_ports(
    *,
    probe: bool = True,
    probe_non_usb: bool = False,
    extra_ports: Iterable[str] = (),
    timeout_s: float = 0.5,
    lister: Callable[[], Iterable[Any]] = _system_serial_ports,
    prober: Callable[..., AliciaDIdentity] = probe_alicia_d,
) -> list[SerialPort]:
    """Serial ports (`serial.tools.list_ports` by default) with their USB ids, and which of them
    answer as an Alicia-D. Only USB ports are probed unless `probe_non_usb` (built-in UARTs such as
    /dev/ttyS0 are many, and never the leader's CH343 bridge); `extra_ports` (e.g. a pty) are
    always probed. `prober(port, timeout_s=...)` replaces the Alicia-D probe (tests)."""
    ports: list[SerialPort] = []
    seen: set[str] = set()
    for info in lister():
        device = str(getattr(info, "device", "") or "")
        if not device or device in seen:
            continue
        seen.add(device)
        ports.append(SerialPort(
            device=device,
            description=_text(getattr(info, "description", None)) or "",
            vid=getattr(info, "vid", None),
            pid=getattr(info, "pid", None),
            usb_serial_number=_text(getattr(info, "serial_number", None)),
            manufacturer=_text(getattr(info, "manufacturer", None)),
            product=_text(getattr(info, "product", None)),
            location=_text(getattr(info, "location", None)),
        ))
    for device in extra_ports:
        if device not in seen:
            seen.add(device)
            ports.append(SerialPort(device=device, description="given by hand"))
    if not probe:
        return ports
    extra = set(extra_ports)
    probed = []
    for port in ports:
        if port.vid is None and not probe_non_usb and port.device not in extra:
            probed.append(replace(port, probe_note="not probed: not a USB serial port"))
            continue
        try:
            identity = prober(port.device, timeout_s=timeout_s)
        except (AliciaDError, OSError, ValueError) as exc:
            probed.append(replace(port, probe_note=f"no Alicia-D: {exc}"))
        else:
            probed.append(replace(port, alicia_d=identity))
    return probed


# ==================================================================================== CAN
@dataclass(frozen=True)
class IpLinkDetails:
    """What `ip -details -json link show` says about one link (CAN fields only)."""

    kind: str | None = None  # linkinfo.info_kind: "can", "vcan", ...
    can_state: str | None = None  # "ERROR-ACTIVE", "ERROR-PASSIVE", "BUS-OFF", "STOPPED", ...
    bitrate: int | None = None  # None when not configured (vcan, or a can link never set up)
    restart_ms: int | None = None
    parent_bus: str | None = None  # "usb" for a USB-CAN adapter
    parent_dev: str | None = None


@dataclass(frozen=True)
class PiperIdentity:
    """What answered on a CAN bus. `firmware`/`hardware` come from the 0x4AF reply (None when it
    did not answer); `feedback_seen` means a full set of joint feedback (0x2A5-0x2A7) arrived;
    `frame_ids` are the Piper IDs heard, `other_frames` counts frames the Piper codec did not know
    (another device, or an arm with shifted feedback IDs)."""

    interface: str
    channel: str
    firmware: str | None
    hardware: str | None
    feedback_seen: bool
    frame_ids: tuple[int, ...] = ()
    other_frames: int = 0


@dataclass(frozen=True)
class CanInterface:
    """One CAN network interface. `details_note` says why kind/bitrate/state are unknown;
    `probe_note` why no Piper was found (or why the bus was not probed)."""

    name: str
    operstate: str  # sysfs operstate: "up", "down", "unknown" (a vcan that is up says "unknown")
    is_up: bool  # the interface's UP flag
    kind: str | None = None
    bitrate: int | None = None
    can_state: str | None = None
    parent_bus: str | None = None
    parent_dev: str | None = None
    details_note: str | None = None
    piper: PiperIdentity | None = None
    probe_note: str | None = None


def parse_ip_link_json(text: str) -> dict[str, IpLinkDetails]:
    """`ip -details -json link show` output → details by interface name. Fields ip does not print
    (older iproute2, a vcan) stay None."""
    links = json.loads(text) if text.strip() else []
    if not isinstance(links, list):
        raise ValueError("ip -json link output is not a list of links")
    details: dict[str, IpLinkDetails] = {}
    for link in links:
        if not isinstance(link, dict) or not link.get("ifname"):
            continue
        linkinfo = link.get("linkinfo") or {}
        data = linkinfo.get("info_data") or {}
        bittiming = data.get("bittiming") or {}
        bitrate = bittiming.get("bitrate")
        restart_ms = data.get("restart_ms")
        details[str(link["ifname"])] = IpLinkDetails(
            kind=linkinfo.get("info_kind"),
            can_state=data.get("state"),
            bitrate=int(bitrate) if isinstance(bitrate, (int, float)) and bitrate > 0 else None,
            restart_ms=int(restart_ms) if isinstance(restart_ms, (int, float)) else None,
            parent_bus=link.get("parentbus"),
            parent_dev=link.get("parentdev"),
        )
    return details


def run_ip_link_json() -> str:
    """Raw `ip -details -json link show`. Raises FileNotFoundError without iproute2 and
    subprocess.CalledProcessError / TimeoutExpired when it fails."""
    done = subprocess.run(["ip", "-details", "-json", "link", "show"], capture_output=True, text=True,
                          timeout=5.0, check=True)
    return done.stdout


def probe_piper(
    interface: str,
    channel: str,
    *,
    listen_s: float = 0.3,
    firmware_timeout_s: float = 0.3,
    bus_kwargs: dict | None = None,
    device_factory: Callable[[PiperConfig], Any] = Piper,
) -> PiperIdentity | None:
    """Whether a Piper answers on `interface`/`channel`: the driver's connect sends the firmware
    query (0x4AF) and waits for the reply, then the feedback the arm streams on its own is listened
    to for up to `listen_s`. Never enabled, moded or moved; disconnect leaves the arm as it was.
    None when the bus is silent. Opening the bus may raise (can.CanError, OSError)."""
    config = PiperConfig(interface=interface, channel=channel, firmware_timeout_s=firmware_timeout_s,
                         require_firmware=False, bus_kwargs=dict(bus_kwargs or {}))
    piper = device_factory(config)
    piper.connect()
    try:
        info = piper.firmware_info
        state = piper.wait_for_state(lambda s: math.isfinite(s.feedback_age_s), listen_s)
        feedback_seen = state is not None
        state = state if state is not None else piper.state()
        stats = piper.stats()
    finally:
        piper.disconnect()
    ids = tuple(sorted(state.rates_hz))
    if info is None and not ids:
        return None
    return PiperIdentity(
        interface=interface,
        channel=channel,
        firmware=(info.software or None) if info is not None else None,
        hardware=(info.hardware or None) if info is not None else None,
        feedback_seen=feedback_seen,
        frame_ids=ids,
        other_frames=int(stats.unknown_frames),
    )


def _read_sysfs(path: Path) -> str | None:
    try:
        return path.read_text().strip()
    except OSError:
        return None


def list_can_interfaces(
    *,
    sysfs_net: str | Path = "/sys/class/net",
    ip_link_json: Callable[[], str] = run_ip_link_json,
    probe: bool = True,
    listen_s: float = 0.3,
    prober: Callable[..., PiperIdentity | None] = probe_piper,
) -> list[CanInterface]:
    """CAN interfaces (sysfs `type` 280) with state and bitrate, and whether a Piper answers on
    each one that is up. `ip` is optional: without it the bitrate and CAN state are unknown and
    `details_note` says so. `prober("socketcan", name, listen_s=...)` replaces the Piper probe."""
    root = Path(sysfs_net)
    names = sorted(entry.name for entry in root.iterdir()) if root.is_dir() else []
    can_names = [name for name in names if _read_sysfs(root / name / "type") == str(ARPHRD_CAN)]
    if not can_names:
        return []
    details: dict[str, IpLinkDetails] = {}
    details_note = None
    try:
        details = parse_ip_link_json(ip_link_json())
    except FileNotFoundError:
        details_note = "the ip command (iproute2) is not installed: bitrate and CAN state unknown"
    except (subprocess.SubprocessError, OSError, ValueError) as exc:
        details_note = f"ip -details -json link show failed ({exc}): bitrate and CAN state unknown"
    interfaces = []
    for name in can_names:
        flags_text = _read_sysfs(root / name / "flags")
        operstate = _read_sysfs(root / name / "operstate") or "unknown"
        try:
            is_up = bool(int(flags_text, 16) & _IFF_UP) if flags_text else operstate == "up"
        except ValueError:
            is_up = operstate == "up"
        link = details.get(name)
        note = details_note
        if link is None and note is None:
            note = f"ip did not list {name}"
        link = link or IpLinkDetails()
        piper, probe_note = None, None
        if probe:
            if not is_up:
                probe_note = (f"not probed: {name} is down; bring it up with "
                              f"'sudo ip link set {name} up type can bitrate 1000000'")
            else:
                try:
                    piper = prober("socketcan", name, listen_s=listen_s)
                except Exception as exc:  # noqa: BLE001 - python-can raises several kinds; report, go on
                    probe_note = f"could not open {name}: {type(exc).__name__}: {exc}"
                else:
                    if piper is None:
                        probe_note = f"no Piper answered on {name} within {listen_s:g} s"
        interfaces.append(CanInterface(
            name=name, operstate=operstate, is_up=is_up, kind=link.kind, bitrate=link.bitrate,
            can_state=link.can_state, parent_bus=link.parent_bus, parent_dev=link.parent_dev,
            details_note=note, piper=piper, probe_note=probe_note,
        ))
    return interfaces


# ==================================================================================== all together
@dataclass(frozen=True)
class DeviceReport:
    realsense: RealSenseListing
    serial_ports: tuple[SerialPort, ...]
    can_interfaces: tuple[CanInterface, ...]


def discover(*, probe: bool = True, timeout_s: float = 0.5, listen_s: float = 0.3,
             extra_serial_ports: Iterable[str] = ()) -> DeviceReport:
    """Everything above, on this machine."""
    return DeviceReport(
        realsense=list_realsense_cameras(),
        serial_ports=tuple(list_serial_ports(probe=probe, timeout_s=timeout_s, extra_ports=extra_serial_ports)),
        can_interfaces=tuple(list_can_interfaces(probe=probe, listen_s=listen_s)),
    )


def suggested_config_lines(report: DeviceReport, camera_names: Sequence[str] = ("front", "wrist")) -> list[str]:
    """The `config/piper_alicia.toml` lines that select what was found: `[leader] port` (and
    `baudrate` when the leader answered at another rate than 1 000 000), `[follower]
    interface/channel`, one `[[cameras]]` table per RealSense (named from `camera_names`, then
    camera_3, ...). What was not found becomes a comment saying so."""
    lines: list[str] = []
    leaders = [port.alicia_d for port in report.serial_ports
               if port.alicia_d is not None and port.alicia_d.role != "follower"]
    lines.append("[leader]")
    if leaders:
        leader = leaders[0]
        lines.append(f"port = {_toml_string(leader.port)}  # Alicia-D {_alicia_text(leader)}")
        if leader.baudrate != ALICIA_D_BAUDRATES[0]:
            lines.append(f"baudrate = {leader.baudrate}")
        for other in leaders[1:]:
            lines.append(f"# also answering: port = {_toml_string(other.port)}  # {_alicia_text(other)}")
    else:
        lines.append("# no Alicia-D leader answered on any serial port: set port by hand")
    lines.append("")
    lines.append("[follower]")
    pipers = [can.piper for can in report.can_interfaces if can.piper is not None]
    if pipers:
        piper = pipers[0]
        lines.append(f"interface = {_toml_string('socketcan')}")
        lines.append(f"channel = {_toml_string(piper.channel)}  # Piper {_piper_text(piper)}")
        for other in pipers[1:]:
            lines.append(f"# also answering: channel = {_toml_string(other.channel)}  # Piper {_piper_text(other)}")
    else:
        lines.append("# no Piper answered on any CAN interface that is up: set interface/channel by hand")
    cameras = report.realsense.cameras
    if not cameras:
        reason = report.realsense.unavailable_reason or "none plugged in"
        lines += ["", f"# no RealSense camera found ({reason})"]
    for number, camera in enumerate(cameras, start=1):
        name = camera_names[number - 1] if number <= len(camera_names) else f"camera_{number}"
        lines += [
            "",
            "[[cameras]]",
            f"name = {_toml_string(name)}",
            f"backend = {_toml_string('realsense')}",
            f"serial = {_toml_string(camera.serial)}  # {_camera_text(camera)}",
        ]
        if camera.usb_type.startswith("2"):
            lines.append(f"# {name}: on a USB {camera.usb_type} link; colour and depth at 30 fps want a USB 3 port")
    return lines


# ==================================================================================== helpers
def _text(value: Any) -> str | None:
    return None if value in (None, "", "n/a") else str(value)


def _toml_string(value: str) -> str:
    return json.dumps(str(value))  # a JSON string is a valid TOML basic string


def _alicia_text(identity: AliciaDIdentity) -> str:
    serial = f"serial {identity.serial}" if identity.serial else "no serial (legacy firmware)"
    firmware = f"firmware {identity.firmware}" if identity.firmware else "firmware unknown"
    return f"{serial}, {firmware}, protocol {identity.protocol}"


def _piper_text(identity: PiperIdentity) -> str:
    firmware = f"firmware {identity.firmware}" if identity.firmware else "no firmware reply"
    feedback = "feedback streaming" if identity.feedback_seen else "no joint feedback"
    return f"{firmware}, {feedback}"


def _camera_text(camera: RealSenseCamera) -> str:
    parts = [camera.name or "RealSense"]
    if camera.firmware:
        parts.append(f"firmware {camera.firmware}")
    if camera.usb_type:
        parts.append(f"USB {camera.usb_type}")
    return ", ".join(parts)


__all__ = [
    "ALICIA_D_BAUDRATES",
    "AliciaDIdentity",
    "CanInterface",
    "DeviceReport",
    "IpLinkDetails",
    "PiperIdentity",
    "RealSenseCamera",
    "RealSenseListing",
    "SerialPort",
    "discover",
    "list_can_interfaces",
    "list_realsense_cameras",
    "list_serial_ports",
    "parse_ip_link_json",
    "probe_alicia_d",
    "probe_piper",
    "run_ip_link_json",
    "suggested_config_lines",
]
