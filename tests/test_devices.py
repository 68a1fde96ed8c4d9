"""`isr-teleop devices`: on the simulated rig it finds the simulated leader and follower through the
same read-only probes as on a real rig; the report says what is wrong with what it finds."""

from __future__ import annotations

import json
import os

from recording_helpers import write_sim_config

from app.config import CONFIG_DIR, load_config
from app.frontends.cli import main
from app.frontends.devices import format_report
from drivers import discovery


def test_the_simulated_rig_is_found_and_its_config_lines_printed(tmp_path, capsys):
    path = write_sim_config(tmp_path / "rig.toml", tmp_path / "data", f"devices-{os.getpid()}")
    assert main(["devices", "--config", str(path), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["simulated"] is True
    leaders = [p["alicia_d"] for p in report["serial_ports"] if p["alicia_d"]]
    assert leaders and leaders[0]["serial"] == "ADLS2026SIM00001" and leaders[0]["protocol"] == "g3"
    (can,) = [c for c in report["can_interfaces"] if c["operstate"] == "simulated"]
    assert can["kind"] == "unix_can" and can["bitrate"] == 1_000_000  # the sim-rig process's bus
    assert can["piper"]["firmware"] == "S-V1.8-8" and can["piper"]["feedback_seen"]
    assert f'port = "{leaders[0]["port"]}"' in "\n".join(report["config_lines"])


def test_the_report_names_a_wrong_bitrate_and_missing_devices():
    report = discovery.DeviceReport(
        realsense=discovery.RealSenseListing((), "pyrealsense2 is not installed"),
        serial_ports=(discovery.SerialPort("/dev/ttyUSB0", "USB serial", vid=0x1A86, pid=0x55D3,
                                           probe_note="no Alicia-D: no answer within 0.5 s"),),
        can_interfaces=(discovery.CanInterface("can0", "up", True, kind="can", bitrate=500_000,
                                               can_state="ERROR-ACTIVE", probe_note="no Piper answered"),),
    )
    text = format_report(report, load_config(CONFIG_DIR / "piper_alicia.toml"))
    assert "500000 bit/s (the Piper needs 1000000)" in text
    assert "/dev/ttyUSB0  USB 1a86:55d3" in text and "no Alicia-D: no answer" in text
    assert "none (pyrealsense2 is not installed)" in text
    assert "# no Alicia-D leader answered on any serial port" in text
