"""drivers.discovery: each probe against a fake, and the serial and CAN probes against the simulated
Alicia-D (its real protocol on a pty) and the simulated Piper (on a python-can virtual bus)."""

from __future__ import annotations

import itertools
import os
import sys
import tomllib
import tty
import types

import pytest
from serial.tools.list_ports_common import ListPortInfo

from drivers.alicia_d import AliciaDError
from drivers.discovery import (
    AliciaDIdentity,
    CanInterface,
    DeviceReport,
    IpLinkDetails,
    PiperIdentity,
    RealSenseCamera,
    RealSenseListing,
    SerialPort,
    list_can_interfaces,
    list_realsense_cameras,
    list_serial_ports,
    parse_ip_link_json,
    probe_alicia_d,
    probe_piper,
    suggested_config_lines,
)
from sim_drivers.alicia_d import DEFAULT_SERIAL, SimAliciaD
from sim_drivers.piper import SimPiper

_channels = itertools.count()


# ---------------------------------------------------------------------------------- RealSense
def _fake_pyrealsense2(devices: list[dict[str, str]] | None = None, fail: str | None = None):
    """A pyrealsense2 stand-in: `camera_info` fields and a context listing `devices`."""
    camera_info = types.SimpleNamespace(serial_number="serial_number", name="name", firmware_version="firmware_version",
                                        usb_type_descriptor="usb_type_descriptor", product_line="product_line",
                                        product_id="product_id", physical_port="physical_port")

    class Device:
        def __init__(self, fields):
            self.fields = fields

        def supports(self, field):
            return field in self.fields

        def get_info(self, field):
            return self.fields[field]

    class Context:
        def query_devices(self):
            if fail:
                raise RuntimeError(fail)
            return [Device(fields) for fields in devices or []]

    return types.SimpleNamespace(camera_info=camera_info, context=Context)


def test_realsense_cameras_are_listed_with_serial_model_firmware_and_usb_type():
    rs = _fake_pyrealsense2([
        {"serial_number": "213622070001", "name": "Intel RealSense D435", "firmware_version": "5.16.0.1",
         "usb_type_descriptor": "3.2", "product_line": "D400"},
        {"serial_number": "213622070002", "name": "Intel RealSense D435", "usb_type_descriptor": "2.1"},
    ])
    listing = list_realsense_cameras(rs)
    assert listing.unavailable_reason is None
    assert listing.cameras == (
        RealSenseCamera("213622070001", "Intel RealSense D435", "5.16.0.1", "3.2", "D400"),
        RealSenseCamera("213622070002", "Intel RealSense D435", "", "2.1"),
    )


def test_no_realsense_listing_says_why(monkeypatch):
    assert list_realsense_cameras(_fake_pyrealsense2([])) == RealSenseListing(())
    failing = list_realsense_cameras(_fake_pyrealsense2(fail="failed to open usb interface"))
    assert failing.cameras == () and "failed to open usb interface" in failing.unavailable_reason
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    missing = list_realsense_cameras()
    assert missing.cameras == () and "pip install" in missing.unavailable_reason


def test_the_real_librealsense_lists_without_error():
    listing = list_realsense_cameras()  # no camera on a test machine; one plugged in is listed
    assert listing.unavailable_reason is None
    assert all(camera.serial for camera in listing.cameras)


# ---------------------------------------------------------------------------------- serial ports
def _port(device, vid=None, pid=None, description="n/a", serial_number=None):
    info = ListPortInfo(device, skip_link_detection=True)
    info.vid, info.pid, info.description, info.serial_number = vid, pid, description, serial_number
    return info


def test_serial_ports_list_usb_ids_and_only_usb_ports_are_probed():
    probed = []

    def prober(device, timeout_s):
        probed.append((device, timeout_s))
        if device == "/dev/ttyACM0":
            return AliciaDIdentity(device, "ADLS2026A0000042", "6.1.0", "6.1.0", "g3", 1_000_000)
        raise AliciaDError(f"no Alicia-D protocol detected on {device!r}")

    ports = list_serial_ports(
        lister=lambda: [_port("/dev/ttyS0"), _port("/dev/ttyACM0", 0x1A86, 0x55D3, "USB Single Serial", "5434"),
                        _port("/dev/ttyUSB0", 0x0403, 0x6001, "FT232R USB UART")],
        prober=prober, timeout_s=0.2,
    )
    by_device = {port.device: port for port in ports}
    assert probed == [("/dev/ttyACM0", 0.2), ("/dev/ttyUSB0", 0.2)]
    assert by_device["/dev/ttyS0"].probe_note.startswith("not probed") and by_device["/dev/ttyS0"].usb_id is None
    leader = by_device["/dev/ttyACM0"]
    assert leader.usb_id == "1a86:55d3" and leader.usb_serial_number == "5434"
    assert leader.description == "USB Single Serial"
    assert leader.alicia_d.serial == "ADLS2026A0000042" and leader.alicia_d.role == "leader"
    assert by_device["/dev/ttyUSB0"].alicia_d is None and "no Alicia-D" in by_device["/dev/ttyUSB0"].probe_note


def test_serial_ports_without_probing_touch_no_port():
    def prober(device, timeout_s):
        raise AssertionError("probed although probe=False")

    ports = list_serial_ports(lister=lambda: [_port("/dev/ttyACM0", 0x1A86, 0x55D3)], probe=False, prober=prober)
    assert ports == [SerialPort("/dev/ttyACM0", vid=0x1A86, pid=0x55D3)]


def test_the_simulated_alicia_d_is_identified_on_its_pty_without_torque_or_zero():
    with SimAliciaD() as sim:
        ports = list_serial_ports(lister=lambda: [], extra_ports=[sim.port], timeout_s=1.0)
        identity = probe_alicia_d(sim.port, timeout_s=1.0)
        assert sim.version_queries >= 2  # once per probe
        assert sim.torque_commands == [] and sim.torque_enabled is None and sim.zero_requests == 0
    assert identity == AliciaDIdentity(sim.port, DEFAULT_SERIAL, sim.firmware, sim.hardware, "g3", 1_000_000)
    assert identity.firmware == "6.1.0" and identity.role == "leader"
    assert ports[0].device == sim.port and ports[0].alicia_d == identity


def test_a_legacy_alicia_d_is_recognised_from_its_stream():
    with SimAliciaD(protocol="g2") as sim:
        identity = probe_alicia_d(sim.port, timeout_s=1.0)
        assert sim.torque_commands == [] and sim.zero_requests == 0
    assert identity.protocol == "g2" and identity.serial == "" and identity.role == "unknown"
    assert identity.firmware == sim.firmware


def test_a_follower_alicia_d_is_reported_as_one():
    with SimAliciaD(serial="ADFS2026SIM00009") as sim:
        identity = probe_alicia_d(sim.port, timeout_s=1.0)
    assert identity.role == "follower"


def test_a_silent_port_is_no_alicia_d_and_says_what_was_tried():
    master, slave = os.openpty()
    tty.setraw(slave)
    try:
        with pytest.raises(AliciaDError, match="no Alicia-D protocol detected"):
            probe_alicia_d(os.ttyname(slave), timeout_s=0.1)
        with pytest.raises(AliciaDError, match="cannot open"):
            probe_alicia_d("/dev/ttyNOPE0", timeout_s=0.1)
    finally:
        os.close(master)
        os.close(slave)


# ---------------------------------------------------------------------------------- CAN
IP_LINK_JSON = """[
 {"ifindex":1,"ifname":"lo","flags":["LOOPBACK","UP"],"operstate":"UNKNOWN","link_type":"loopback"},
 {"ifindex":5,"ifname":"can0","flags":["NOARP","UP","LOWER_UP","ECHO"],"operstate":"UP","link_type":"can",
  "linkinfo":{"info_kind":"can","info_data":{"ctrlmode":[],"state":"ERROR-ACTIVE","berr_counter":{"tx":0,"rx":0},
   "restart_ms":100,"bittiming":{"bitrate":1000000,"sample_point":"0.750","tq":62,"prop_seg":5,"phase_seg1":6,
   "phase_seg2":4,"sjw":1,"brp":3},"clock":48000000}},"parentbus":"usb","parentdev":"1-1:1.0"},
 {"ifindex":6,"ifname":"can1","flags":["NOARP","ECHO"],"operstate":"DOWN","link_type":"can",
  "linkinfo":{"info_kind":"can","info_data":{"state":"STOPPED","restart_ms":0}}},
 {"ifindex":7,"ifname":"vcan0","flags":["NOARP","UP","LOWER_UP"],"operstate":"UNKNOWN","link_type":"can",
  "linkinfo":{"info_kind":"vcan"}}
]"""


def test_ip_link_json_gives_kind_state_bitrate_and_parent():
    details = parse_ip_link_json(IP_LINK_JSON)
    assert details["can0"] == IpLinkDetails("can", "ERROR-ACTIVE", 1_000_000, 100, "usb", "1-1:1.0")
    assert details["can1"] == IpLinkDetails("can", "STOPPED", None, 0)
    assert details["vcan0"] == IpLinkDetails("vcan")
    assert parse_ip_link_json("") == {}
    with pytest.raises(ValueError):
        parse_ip_link_json("{}")


@pytest.fixture
def fake_sysfs(tmp_path):
    """/sys/class/net with two CAN interfaces up (can0, vcan0), one down (can1) and an Ethernet."""
    for name, kind, operstate, flags in (("can0", 280, "up", "0x40c1"), ("can1", 280, "down", "0x80"),
                                         ("vcan0", 280, "unknown", "0xc1"), ("eth0", 1, "up", "0x1003")):
        (tmp_path / name).mkdir()
        (tmp_path / name / "type").write_text(f"{kind}\n")
        (tmp_path / name / "operstate").write_text(f"{operstate}\n")
        (tmp_path / name / "flags").write_text(f"{flags}\n")
    return tmp_path


def test_can_interfaces_from_sysfs_and_ip_and_a_piper_on_the_one_that_answers(fake_sysfs):
    probed = []

    def prober(interface, channel, listen_s):
        probed.append((interface, channel, listen_s))
        if channel == "can0":
            return PiperIdentity(interface, channel, "S-V1.8-8", "H-V1.2-1", True, (0x2A1, 0x2A5))
        return None

    interfaces = list_can_interfaces(sysfs_net=fake_sysfs, ip_link_json=lambda: IP_LINK_JSON,
                                     prober=prober, listen_s=0.2)
    by_name = {can.name: can for can in interfaces}
    assert sorted(by_name) == ["can0", "can1", "vcan0"]
    assert probed == [("socketcan", "can0", 0.2), ("socketcan", "vcan0", 0.2)]  # not can1: it is down
    can0 = by_name["can0"]
    assert (can0.is_up, can0.operstate, can0.kind, can0.bitrate, can0.can_state) == (True, "up", "can", 1_000_000, "ERROR-ACTIVE")
    assert can0.parent_bus == "usb" and can0.piper.firmware == "S-V1.8-8" and can0.probe_note is None
    assert not by_name["can1"].is_up and "is down" in by_name["can1"].probe_note
    assert "sudo ip link set can1 up type can bitrate 1000000" in by_name["can1"].probe_note
    vcan = by_name["vcan0"]
    assert vcan.is_up and vcan.kind == "vcan" and vcan.bitrate is None and vcan.piper is None
    assert "no Piper answered" in vcan.probe_note


def test_without_ip_the_can_interfaces_are_still_listed_and_the_note_says_why(fake_sysfs):
    def no_ip():
        raise FileNotFoundError(2, "No such file or directory", "ip")

    interfaces = list_can_interfaces(sysfs_net=fake_sysfs, ip_link_json=no_ip, probe=False)
    assert [can.name for can in interfaces] == ["can0", "can1", "vcan0"]
    for can in interfaces:
        assert can.bitrate is None and can.kind is None and "not installed" in can.details_note
        assert can.piper is None and can.probe_note is None


def test_a_bus_that_cannot_be_opened_is_reported_not_raised(fake_sysfs):
    def prober(interface, channel, listen_s):
        raise OSError(19, "No such device")

    interfaces = list_can_interfaces(sysfs_net=fake_sysfs, ip_link_json=lambda: IP_LINK_JSON, prober=prober)
    assert "No such device" in interfaces[0].probe_note
    assert list_can_interfaces(sysfs_net=fake_sysfs / "missing") == []


def test_the_simulated_piper_answers_with_its_firmware_and_is_left_disabled():
    channel = f"discovery-{os.getpid()}-{next(_channels)}"
    with SimPiper(channel=channel, interface="virtual") as sim:
        identity = probe_piper("virtual", channel, listen_s=1.0, firmware_timeout_s=1.0)
        status, stats = sim.status(), sim.stats()
    assert identity.firmware == "S-V1.8-8" and identity.hardware == "H-V1.2-1"
    assert identity.feedback_seen and 0x2A5 in identity.frame_ids and identity.other_frames == 0
    assert (identity.interface, identity.channel) == ("virtual", channel)
    assert stats.commands_received == 1  # the firmware query, nothing else
    assert status.enabled_mask == 0 and not status.gripper_enabled and status.speed_percent == 0


def test_a_silent_bus_has_no_piper():
    channel = f"discovery-silent-{os.getpid()}-{next(_channels)}"
    assert probe_piper("virtual", channel, listen_s=0.05, firmware_timeout_s=0.05) is None


# ---------------------------------------------------------------------------------- config lines
def _report(**overrides) -> DeviceReport:
    fields = dict(
        realsense=RealSenseListing((RealSenseCamera("213622070001", "Intel RealSense D435", "5.16.0.1", "3.2"),
                                    RealSenseCamera("213622070002", "Intel RealSense D435", "5.16.0.1", "2.1"),
                                    RealSenseCamera("213622070003", "Intel RealSense D405"))),
        serial_ports=(
            SerialPort("/dev/ttyS0", probe_note="not probed: not a USB serial port"),
            SerialPort("/dev/ttyUSB1", alicia_d=AliciaDIdentity("/dev/ttyUSB1", "ADFS2026A0000001", "6.1.0", "", "g3",
                                                                 1_000_000)),
            SerialPort("/dev/ttyACM0", vid=0x1A86, pid=0x55D3,
                       alicia_d=AliciaDIdentity("/dev/ttyACM0", "ADLS2026A0000042", "6.1.0", "", "g3", 1_000_000)),
        ),
        can_interfaces=(
            CanInterface("can0", "down", False, probe_note="not probed: can0 is down"),
            CanInterface("can1", "up", True, piper=PiperIdentity("socketcan", "can1", "S-V1.8-8", "H-V1.2-1", True)),
        ),
    )
    fields.update(overrides)
    return DeviceReport(**fields)


def test_config_lines_select_the_leader_the_piper_and_each_camera():
    lines = suggested_config_lines(_report())
    parsed = tomllib.loads("\n".join(lines))
    assert parsed["leader"] == {"port": "/dev/ttyACM0"}  # the follower-serial arm is not the leader
    assert parsed["follower"] == {"interface": "socketcan", "channel": "can1"}
    assert parsed["cameras"] == [
        {"name": "front", "backend": "realsense", "serial": "213622070001"},
        {"name": "wrist", "backend": "realsense", "serial": "213622070002"},
        {"name": "camera_3", "backend": "realsense", "serial": "213622070003"},
    ]
    text = "\n".join(lines)
    assert "ADLS2026A0000042" in text and "S-V1.8-8" in text and "5.16.0.1" in text
    assert "wrist: on a USB 2.1 link" in text


def test_config_lines_say_what_was_not_found_and_an_older_leaders_baud_rate():
    old_leader = SerialPort("/dev/ttyUSB0", alicia_d=AliciaDIdentity("/dev/ttyUSB0", "", "5.4.0", "", "g1", 921_600))
    report = _report(realsense=RealSenseListing((), "pyrealsense2 is not installed"), serial_ports=(old_leader,),
                     can_interfaces=())
    lines = suggested_config_lines(report)
    parsed = tomllib.loads("\n".join(lines))
    assert parsed["leader"] == {"port": "/dev/ttyUSB0", "baudrate": 921_600}
    assert parsed["follower"] == {} and "cameras" not in parsed
    text = "\n".join(lines)
    assert "no Piper answered" in text and "pyrealsense2 is not installed" in text
    assert "no serial (legacy firmware)" in text
    nothing = tomllib.loads("\n".join(suggested_config_lines(_report(serial_ports=()))))
    assert nothing["leader"] == {}
