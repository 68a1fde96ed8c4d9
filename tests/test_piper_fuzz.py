"""Random CAN frames into the Piper codec and listener: nothing escapes, every frame is accounted for."""

from __future__ import annotations

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.piper import Piper, PiperConfig, codec
from drivers.piper.codec import PiperCodecError

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

KNOWN_FEEDBACK = [
    codec.ID_ARM_STATUS,
    *codec.END_POSE_IDS,
    *codec.JOINT_FEEDBACK_IDS,
    codec.ID_GRIPPER_FEEDBACK,
    *codec.HIGH_SPEED_IDS,
    *codec.LOW_SPEED_IDS,
    codec.ID_FIRMWARE,
    codec.ID_LIMIT_REPLY,
]
KNOWN_COMMANDS = [codec.ID_MOTION_CTRL_1, codec.ID_MODE, *codec.JOINT_TARGET_IDS, codec.ID_GRIPPER_CMD, codec.ID_MOTOR_ENABLE, codec.ID_LIMIT_QUERY]

arbitration_ids = st.one_of(
    st.sampled_from(KNOWN_FEEDBACK + KNOWN_COMMANDS),
    st.sampled_from(KNOWN_FEEDBACK).map(lambda i: i + 0x10),  # relocated IDs
    st.integers(min_value=0, max_value=0x7FF),
)
payloads = st.binary(min_size=0, max_size=8)
frames = st.builds(
    lambda arbitration_id, data, kind: can.Message(
        arbitration_id=arbitration_id,
        data=data,
        is_extended_id=kind == "extended",
        is_error_frame=kind == "error",
        is_remote_frame=kind == "remote",
    ),
    arbitration_ids,
    payloads,
    st.sampled_from(["data"] * 8 + ["extended", "error", "remote"]),
)


@settings(max_examples=400, deadline=None)
@given(arbitration_ids, payloads, st.sampled_from(codec.ALLOWED_ID_OFFSETS))
def test_codec_decoders_return_a_message_none_or_raise_codec_error(arbitration_id, data, offset):
    for decode, kwargs in ((codec.decode_feedback, {"feedback_offset": offset}), (codec.decode_command, {"control_offset": offset})):
        try:
            message = decode(arbitration_id, data, **kwargs)
        except PiperCodecError:
            continue
        if message is not None:
            # Whatever decodes must encode back to the same bytes (padding aside).
            again_id, again = codec.encode(message, control_offset=offset, feedback_offset=offset)
            assert again_id == arbitration_id
            assert len(data) == 8 or message == codec.FirmwareQuery()
            if len(data) == 8 and not isinstance(message, codec.FirmwareQuery):
                assert again[: len(_used_bytes(message))] == data[: len(_used_bytes(message))]


def _used_bytes(message) -> bytes:
    # Padding bytes (struct 'x') are not carried by the typed message, so compare only the used prefix.
    used = {codec.MotionCtrl1: 3, codec.ModeCommand: 6, codec.MotorEnable: 2, codec.LimitQuery: 2, codec.LimitReply: 7}
    return b"\x00" * used.get(type(message), 8)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(frames, min_size=1, max_size=80))
def test_listener_never_raises_and_counts_every_frame(batch):
    piper = Piper(PiperConfig(interface="virtual", channel="fuzz-unused"))
    for msg in batch:
        piper.listener.on_message_received(msg)
    stats = piper.stats()
    assert stats.listener_errors == 0
    assert stats.frames_received == len(batch)
    assert stats.frames_received == (
        stats.decoded_frames + stats.unknown_frames + stats.malformed_frames + stats.implausible_frames + stats.error_frames
    )
    assert stats.error_frames == sum(m.is_error_frame for m in batch)
    expected_malformed = sum(
        1
        for m in batch
        if not (m.is_error_frame or m.is_remote_frame or m.is_extended_id)
        and m.arbitration_id in KNOWN_FEEDBACK
        and len(m.data) != 8
    )
    assert stats.malformed_frames == expected_malformed
    state = piper.state()  # the store stays readable whatever arrived
    assert state.joints_rad.shape == (6,)
    assert state.stale  # never connected


def test_listener_drops_implausible_joint_values_like_the_sdk():
    piper = Piper(PiperConfig(interface="virtual", channel="fuzz-unused"))
    arbitration_id, data = codec.encode(codec.JointFeedbackFrame(0, 301_000, 0))
    piper.listener.on_message_received(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    stats = piper.stats()
    assert stats.implausible_frames == 1 and stats.decoded_frames == 0
    assert piper.state().joints_rad[0] == 0.0


def test_listener_counts_foreign_control_frames():
    piper = Piper(PiperConfig(interface="virtual", channel="fuzz-unused"))
    arbitration_id, data = codec.encode(codec.ModeCommand())
    piper.listener.on_message_received(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
    stats = piper.stats()
    assert stats.unknown_frames == 1 and stats.foreign_control_frames == 1
