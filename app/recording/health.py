"""The rig's health as the operator reads it: one row per device, and alerts that say what to do.

Built in the recording process from the drivers' own counters at a low rate (reading them takes
locks on driver threads), published in the session's snapshots, and drawn by any front end.
"""

from __future__ import annotations

import math

from app.recording.snapshot import DeviceRow, Health
from drivers.piper import ArmFault, ArmFaultKind, describe_faults

JOINT_FEEDBACK_ID = 0x2A5  # the follower's first joint-feedback frame: its rate is the feedback rate


def format_age(seconds: float | None) -> str:
    if seconds is None or not math.isfinite(seconds):
        return "none yet"
    if seconds < 1.0:
        return f"{seconds * 1e3:.0f} ms"
    return f"{seconds:.1f} s"


def _nonzero(counters: dict[str, int]) -> str:
    shown = [f"{name} {value}" for name, value in counters.items() if value]
    return ", ".join(shown) if shown else "none"


def leader_row(leader) -> DeviceRow:
    if leader is None:
        return DeviceRow("leader", Health.FAULT, "not connected", "", "", "", "")
    stats = leader.stats()
    try:
        info = leader.info
        identity = f"{info.serial or 'no serial'} · fw {info.firmware or '?'} {info.protocol}"
    except Exception:  # noqa: BLE001 - no version read yet
        identity = "—"
    if not stats.connected:
        health, status = Health.FAULT, "disconnected"
    elif stats.stale:
        health, status = Health.FAULT, "stale"
    else:
        health, status = Health.OK, "connected"
    errors = _nonzero({"timeouts": stats.timeouts, "resyncs": stats.resyncs,
                       "rejected": stats.rejected_implausible, "gripper clamped": stats.gripper_clamps,
                       "error frames": stats.error_frames, "port errors": stats.port_errors,
                       "reconnects": stats.reconnects})
    return DeviceRow("leader", health, status, f"{stats.achieved_hz:.0f} Hz", format_age(stats.sample_age_s),
                     errors, identity, stats.last_error or "")


def follower_faults(state) -> tuple:
    """The faults a follower reports, without the emergency stop it is in because it was sent one."""
    if not state.has_fault:
        return ()
    return tuple(f for f in state.active_faults
                 if not (isinstance(f, ArmFault) and f.kind == ArmFaultKind.EMERGENCY_STOP))


def follower_row(follower, channel: str) -> DeviceRow:
    if follower is None:
        return DeviceRow("follower", Health.FAULT, "not connected", "", "", "", "")
    state = follower.state()
    stats = follower.stats()
    if not follower.is_connected:
        health, status = Health.FAULT, "disconnected"
    elif state.stale:
        health, status = Health.FAULT, "no feedback"
    elif follower_faults(state):
        health, status = Health.FAULT, "fault"
    elif state.estopped:
        health, status = Health.WARN, "e-stopped"
    elif not state.all_enabled:
        health, status = Health.WARN, "motors disabled"
    else:
        health, status = Health.OK, "connected"
    errors = _nonzero({"malformed": stats.malformed_frames, "error frames": stats.error_frames,
                       "send errors": stats.send_errors, "receive errors": stats.bus_receive_errors,
                       "clamped": stats.clamped_commands, "refused": stats.refused_commands})
    rate = state.rates_hz.get(JOINT_FEEDBACK_ID, 0.0)
    problem = state.stale_reason or describe_faults(follower_faults(state)) or stats.last_send_error or ""
    return DeviceRow("follower", health, status, f"{rate:.0f} Hz", format_age(state.feedback_age_s), errors,
                     f"fw {follower.firmware} · {channel}", problem)


def camera_row(name: str, camera, settings) -> DeviceRow:
    if camera is None:
        return DeviceRow(f"camera {name}", Health.FAULT, "not connected", "", "", "", "")
    stats = camera.stats()
    health = {"streaming": Health.OK, "starting": Health.WARN}.get(stats.status, Health.FAULT)
    errors = _nonzero({"dropped": stats.dropped})
    identity = "—"
    if settings is not None:
        identity = settings.backend + (f" SN {settings.serial}" if settings.serial else
                                       f" {settings.device}" if settings.device is not None else "")
    return DeviceRow(f"camera {name}", health, stats.status, f"{stats.achieved_fps:.0f} fps",
                     format_age(stats.latest_age_s), errors, identity, stats.last_error or "")


def rig_rows(rig, config) -> tuple[DeviceRow, ...]:
    channel = getattr(rig, "follower_channel", config.follower.channel)  # the sim-rig's bus, when it has one
    rows = [leader_row(rig.leader), follower_row(rig.follower, channel)]
    for cam in config.cameras:
        rows.append(camera_row(cam.name, rig.cameras.get(cam.name), cam))
    return tuple(rows)


def rig_alerts(rows: tuple[DeviceRow, ...], state: str) -> tuple[str, ...]:
    """One line per fault, saying what happened and what to do."""
    out = []
    if state == "estop":
        out.append("EMERGENCY STOP: the follower is stopped. Press r to reset, then e to engage.")
    follower = next((r for r in rows if r.name == "follower"), None)
    if follower is not None and follower.status == "motors disabled" and state == "idle":
        out.append("The follower's motors are disabled (power-cycled, or its bus came back): press r to enable "
                   "them, then e to engage.")
    if state == "fault":
        out.append("FOLLOWER FAULT: the follower holds. Support the arm, clear the cause, press r to reset "
                   "(on the real arm a reset removes motor power), then e to engage.")
    for row in rows:
        if row.health != Health.FAULT or row.status == "not connected":
            continue
        why = f" ({row.problem})" if row.problem else ""
        if row.name == "leader":
            out.append(f"leader {row.status}{why}, last sample {row.age} ago: the follower holds its pose — "
                       "check the leader's USB cable and power.")
        elif row.name == "follower" and row.status == "fault":
            out.append(f"follower fault{why}: recording is aborted until it is cleared and reset.")
        elif row.name == "follower":
            out.append(f"follower: {row.status}{why}: recording aborts while feedback is lost — check the CAN "
                       "cable and the arm's power; press r if it e-stopped.")
        else:
            out.append(f"{row.name} {row.status}{why}: recording aborts until it streams again — check its "
                       "cable, then press c to reconnect it.")
    return tuple(out)
