"""`isr-teleop devices`: what is plugged in, which serial port is the leader, which CAN interface
has the follower, which camera serial is which — and the config lines that select them.

Everything is probed read-only (`drivers.discovery`): the Alicia-D answers its version query, the
Piper its firmware query; nothing is enabled, moved, torqued or re-zeroed. On the simulated rig the
sim-rig process (the one running, or one started for the probe) is probed the same way, through its
pty and its CAN bus, so the command shows what a real rig would show.
"""

from __future__ import annotations

import contextlib
import json
import sys
from dataclasses import asdict, replace

from app.config import RigConfig
from drivers import discovery


@contextlib.contextmanager
def simulated_devices(config: RigConfig):
    """The sim-rig's publication (where its leader, bus and cameras are), from the one running or from
    one started for as long as the probe takes."""
    from app.recording.sim_rig import connect_sim_rig

    connection = connect_sim_rig(config)
    try:
        yield connection.publication
    finally:
        connection.close()


def probe(config: RigConfig, *, do_probe: bool = True, timeout_s: float = 0.5) -> discovery.DeviceReport:
    """This machine's devices; on the simulated rig, the sim-rig's leader and follower as well."""
    if not config.simulated:
        return discovery.discover(probe=do_probe, timeout_s=timeout_s)
    with simulated_devices(config) as rig:
        report = discovery.discover(probe=do_probe, timeout_s=timeout_s, extra_serial_ports=[rig.leader_port])
        piper = discovery.probe_piper(rig.can_interface, rig.can_channel) if do_probe else None
        simulated = discovery.CanInterface(
            name=rig.can_channel, operstate="simulated", is_up=True, kind=rig.can_interface, bitrate=rig.can_bitrate,
            piper=piper, probe_note=None if piper else ("no Piper answered" if do_probe else "not probed"))
    return replace(report, can_interfaces=report.can_interfaces + (simulated,))


def format_report(report: discovery.DeviceReport, config: RigConfig) -> str:
    lines = ["RealSense cameras:"]
    if report.realsense.cameras:
        for camera in report.realsense.cameras:
            lines.append(f"  serial {camera.serial}  {camera.name}  firmware {camera.firmware or '?'}  "
                         f"USB {camera.usb_type or '?'}")
    else:
        lines.append(f"  none ({report.realsense.unavailable_reason or 'none plugged in'})")
    if config.simulated:
        lines.append("  simulated: " + ", ".join(f"{c.name} ({c.width}x{c.height} @ {c.fps} fps, rendered)"
                                                  for c in config.cameras))
    lines.append("Serial ports:")
    for port in report.serial_ports:
        usb = f"USB {port.usb_id}" if port.usb_id else "not USB"
        what = (f"Alicia-D {port.alicia_d.role}: serial {port.alicia_d.serial or '(legacy firmware: none)'}, "
                f"firmware {port.alicia_d.firmware or '?'}, protocol {port.alicia_d.protocol}, "
                f"{port.alicia_d.baudrate} baud" if port.alicia_d else (port.probe_note or "not probed"))
        lines.append(f"  {port.device}  {usb}  {port.description}  -> {what}")
    if not report.serial_ports:
        lines.append("  none")
    lines.append("CAN interfaces:")
    for can in report.can_interfaces:
        state = can.can_state or can.operstate
        bitrate = f"{can.bitrate} bit/s" if can.bitrate else "bitrate unknown"
        if can.bitrate is not None and can.bitrate != 1_000_000:
            bitrate += " (the Piper needs 1000000)"
        what = (f"Piper: firmware {can.piper.firmware or 'no reply'}, "
                f"{'feedback streaming' if can.piper.feedback_seen else 'no joint feedback'}"
                if can.piper else (can.probe_note or "not probed"))
        lines.append(f"  {can.name}  {can.kind or '?'}  {state}  {bitrate}  -> {what}")
    if not report.can_interfaces:
        lines.append("  none (no CAN adapter, or its driver is not loaded)")
    lines.append("")
    lines.append("Config lines (config/piper_alicia.toml) for what was found:")
    names = tuple(c.name for c in config.cameras) or ("front", "wrist")
    lines += ["  " + line if line else "" for line in discovery.suggested_config_lines(report, names)]
    return "\n".join(lines)


def run_devices(config: RigConfig, *, as_json: bool = False, do_probe: bool = True, timeout_s: float = 0.5) -> int:
    report = probe(config, do_probe=do_probe, timeout_s=timeout_s)
    if as_json:
        names = tuple(c.name for c in config.cameras) or ("front", "wrist")
        out = asdict(report)
        out["simulated"] = config.simulated
        out["config_lines"] = discovery.suggested_config_lines(report, names)
        json.dump(out, sys.stdout, indent=2)
        sys.stdout.write("\n")
    else:
        print(format_report(report, config))
    return 0
