"""Alicia-D codec: canned bytes from the protocol notes, framing and decoders."""

import math

import pytest

from drivers.alicia_d import codec

STATUS_ZERO = bytes.fromhex("AA 06 00 0F 00 08 00 08 00 08 00 08 00 08 00 08 E8 03 00 22 FF")
STATUS_ZERO_LEFT = bytes.fromhex("AA 06 00 0F 00 08 00 08 00 08 00 08 00 08 00 08 E8 03 10 46 FF")
LEGACY_G2_DUMP = bytes.fromhex("AA 14 12 A9 07 A9 07 E6 0C 19 03 6D 06 92 09 2F 07 ED 04 81 08 00 FF")


@pytest.mark.parametrize(
    "built, expected",
    [
        (codec.build_version_query(), "AA 01 00 01 FE 23 FF"),
        (codec.build_status_poll(), "AA 06 00 01 FE 9A FF"),
        (codec.build_temperature_poll(), "AA 06 01 01 FE AD FF"),
        (codec.build_velocity_poll(), "AA 06 02 01 FE F4 FF"),
        (codec.build_torque(True), "AA 05 00 01 01 F9 FF"),
        (codec.build_torque(False), "AA 05 00 01 00 6F FF"),
        (codec.build_zero_current_pose(), "AA 03 00 01 FE A8 FF"),
        (codec.build_gripper_type_query(), "AA 04 0E 01 FE 1B FF"),
        (codec.build_self_check(), "AA FE 00 00 FE 93 FF"),
        (codec.build_legacy_version_query(), "AA 0A 01 00 00 FF"),
        (codec.build_legacy_torque(True), "AA 13 01 01 01 FF"),
        (codec.build_legacy_torque(False), "AA 13 01 00 00 FF"),
        (codec.build_legacy_zero_current_pose(), "AA 03 01 00 00 FF"),
    ],
)
def test_canned_commands_match_reference_bytes(built, expected):
    assert built == bytes.fromhex(expected)


def test_status_reply_encoding_matches_reference_examples():
    assert codec.encode_status_reply([2048] * 6, 1000, 0x00) == STATUS_ZERO
    assert codec.encode_status_reply([2048] * 6, 1000, codec.STATUS_LEFT_BUTTON) == STATUS_ZERO_LEFT


def parse_one(raw: bytes, mode="g3") -> codec.Frame:
    parser = codec.StreamParser(mode)
    frames = parser.feed(raw)
    assert len(frames) == 1, parser.counters()
    assert parser.bytes_buffered == 0
    return frames[0]


def test_all_zero_status_frame_decodes():
    report = codec.decode(parse_one(STATUS_ZERO))
    assert isinstance(report, codec.StatusReport)
    assert report.joints_raw == (2048,) * 6
    assert report.joints_rad == (0.0,) * 6
    assert report.gripper_openness == 1.0
    assert not report.left_button and not report.right_button and not report.overheat


def test_left_button_variant_sets_only_left():
    report = codec.decode(parse_one(STATUS_ZERO_LEFT))
    assert report.left_button and not report.right_button


@pytest.mark.parametrize(
    "status, left, right, overheat",
    [(0x00, False, False, False), (0x01, False, True, False), (0x10, True, False, False), (0x11, True, True, False),
     (0xE1, False, False, True), (0xE2, False, False, True), (0x40, False, False, False)],
)
def test_status_byte_bits(status, left, right, overheat):
    report = codec.decode(parse_one(codec.encode_status_reply([2048] * 6, 500, status)))
    # 0xE1 has bit 0 set but is an overheat code: it must not read as a right press.
    assert (report.left_button, report.right_button, report.overheat) == (left, right, overheat)


def test_joint_raw_to_rad_mapping():
    assert codec.raw_to_rad(0) == pytest.approx(-math.pi)
    assert codec.raw_to_rad(2048) == 0.0
    assert codec.raw_to_rad(4095) == pytest.approx(math.pi * 2047 / 2048)
    for raw in (0, 1, 1000, 2047, 2048, 3000, 4095):
        assert codec.rad_to_raw(codec.raw_to_rad(raw) + 1e-9) == raw
    assert codec.rad_to_raw(10.0) == 4095 and codec.rad_to_raw(-10.0) == 0


def test_legacy_g2_dump_fuses_to_reference_degrees():
    frame = parse_one(LEGACY_G2_DUMP, mode="legacy")
    report = codec.decode(frame)
    assert isinstance(report, codec.LegacyJointReport)
    assert report.generation == "g2"
    assert report.servos_raw == (1961, 1961, 3302, 793, 1645, 2450, 1839, 1261, 2177)
    # Convention: the primary servo of each pair (s1, s3, s5) carries the joint with the
    # same sign and zero as G3; s4 and s6 are mounted mirrored (s + mirror = 4095).
    assert report.joints_raw == (1961, 3302, 1645, 1839, 1261, 2177)
    assert report.mirror_error == 0
    degrees = [round(math.degrees(q), 1) for q in report.joints_rad]
    assert degrees == [-7.6, 110.2, -35.4, -18.4, -69.2, 11.3]


def test_legacy_joint_round_trip_and_mirror_error():
    servos = codec.legacy_servos_from_joints([100, 2000, 3000, 5, 4095, 2047])
    report = codec.decode(parse_one(codec.encode_legacy_joints(servos, generation="g1"), mode="legacy"))
    assert report.generation == "g1" and report.joints_raw == (100, 2000, 3000, 5, 4095, 2047)
    skewed = list(servos)
    skewed[3] += 40  # mirrored J2 servo disagrees by 40 counts
    assert codec.decode(parse_one(codec.encode_legacy_joints(skewed), mode="legacy")).mirror_error == 40


def test_legacy_gripper_frame_layout():
    raw = codec.encode_legacy_gripper(2669, left_button=True, right_button=False, range_raw=0x1234)
    assert raw[:4] == bytes.fromhex("AA 12 07 01") and len(raw) == 12
    assert raw[4:8] == bytes.fromhex("34 12 6D 0A")
    report = codec.decode(parse_one(raw, mode="legacy"))
    assert isinstance(report, codec.LegacyGripperReport)
    assert report.left_button and not report.right_button and report.pot_raw == 2669
    assert report.openness() == pytest.approx(0.5, abs=1e-3)
    assert codec.legacy_pot_to_openness(2048) == 1.0 and codec.legacy_pot_to_openness(3290) == 0.0
    assert codec.legacy_pot_to_openness(3600, closed_raw=3600) == 0.0


def test_version_frame_numeric_and_ascii_forms():
    numeric = codec.encode_version_reply("ADLS250100000001", "6.1.0", "6.1.0")
    assert len(numeric) == 30 and numeric[:4] == bytes.fromhex("AA 01 00 18")
    report = codec.decode(parse_one(numeric))
    assert report == codec.VersionReport("ADLS250100000001", "6.1.0", "6.1.0")
    # Nov 2025 firmware sent the versions as ASCII digits.
    ascii_form = codec.encode_g3(codec.CMD_VERSION, 0, b"ADLS250100000002" + b"0610" + b"0612")
    assert codec.decode(parse_one(ascii_form)) == codec.VersionReport("ADLS250100000002", "6.1.0", "6.1.2")


@pytest.mark.parametrize("number, text", [(610, "6.1.0"), (6103, "6.1.03"), (61, "6.1"), (6, "6"), (700, "7.0.0")])
def test_version_number_formatting(number, text):
    assert codec.format_version_number(number) == text


def test_short_serial_is_nul_padded_and_stripped():
    report = codec.decode(parse_one(codec.encode_version_reply("ADLS1", "6.1.0", "6.1.1")))
    assert report.serial == "ADLS1" and report.firmware == "6.1.1"


def test_temperature_and_error_frames():
    temperatures = codec.decode(parse_one(codec.encode_temperature_reply([30, 31, 32, 33, 34, 35])))
    assert temperatures == codec.TemperatureReport((30, 31, 32, 33, 34, 35))
    error = codec.decode(parse_one(codec.encode_error_reply(0x03, 0x42)))
    assert (error.generation, error.code, error.param, error.description) == ("g3", 0x03, 0x42, "invalid id")
    legacy_error = codec.decode(parse_one(codec.encode_error_reply(0x01, 0x14, generation="legacy"), mode="legacy"))
    assert legacy_error.code == 0x01 and legacy_error.generation == "legacy"


def test_legacy_version_reply():
    assert codec.decode(parse_one(codec.encode_legacy_version_reply("6.0.2"), mode="legacy")).firmware == "6.0.2"


def test_data_bytes_equal_to_header_and_footer_frame_correctly():
    # raw 2047 = FF 07, raw 0x07AA = AA 07: header/footer values inside the payload.
    raw = codec.encode_status_reply([2047, 0x07AA, 0x0AAA, 0x0FFF, 0x00FF, 0x00AA], 0x00FF, 0x00)
    assert raw.count(0xAA) > 2 and raw.count(0xFF) > 2
    parser = codec.StreamParser("g3")
    frames = parser.feed(raw + raw)
    assert [codec.decode(f).joints_raw for f in frames] == [(2047, 0x07AA, 0x0AAA, 0x0FFF, 0x00FF, 0x00AA)] * 2
    assert parser.resyncs == 0 and parser.bytes_dropped == 0


def test_every_buffered_frame_is_returned_at_once():
    parser = codec.StreamParser("g3")
    frames = parser.feed(STATUS_ZERO + STATUS_ZERO_LEFT + STATUS_ZERO[:10])
    assert len(frames) == 2  # no one-poll lag
    assert parser.bytes_buffered == 10
    assert len(parser.feed(STATUS_ZERO[10:])) == 1


def test_byte_by_byte_feed_gives_same_frames():
    stream = STATUS_ZERO + b"\x00\xaa\x13" + STATUS_ZERO_LEFT
    parser = codec.StreamParser("g3")
    frames = [f for b in stream for f in parser.feed(bytes([b]))]
    assert [f.raw for f in frames] == [STATUS_ZERO, STATUS_ZERO_LEFT]
    counters = parser.counters()
    assert counters.bytes_in == counters.bytes_in_frames + counters.bytes_dropped + counters.bytes_buffered


def test_junk_prefix_and_bad_check_resync_by_one_byte():
    corrupted = bytearray(STATUS_ZERO)
    corrupted[6] ^= 0x01
    parser = codec.StreamParser("g3")
    frames = parser.feed(b"\x01\x02" + bytes(corrupted) + STATUS_ZERO_LEFT)
    assert [f.raw for f in frames] == [STATUS_ZERO_LEFT]
    assert parser.check_failures == 1
    assert parser.bytes_skipped == 2 + len(corrupted) - 1
    assert parser.bytes_dropped == len(corrupted) + 2


def test_bad_footer_counted():
    corrupted = STATUS_ZERO[:-1] + b"\x00"
    parser = codec.StreamParser("g3")
    assert parser.feed(corrupted + STATUS_ZERO) == [codec.Frame("g3", 6, 0, STATUS_ZERO[4:-2], STATUS_ZERO)]
    assert parser.footer_failures == 1


def test_truncated_frame_followed_by_good_frame_recovers():
    parser = codec.StreamParser("g3")
    frames = parser.feed(STATUS_ZERO[:12] + STATUS_ZERO_LEFT)
    assert [f.raw for f in frames] == [STATUS_ZERO_LEFT]
    assert parser.resyncs == 1


def test_oversized_len_rejected_immediately_so_stream_does_not_stall():
    parser = codec.StreamParser("g3", max_data_len=64)
    frames = parser.feed(bytes.fromhex("AA 06 00 F0") + STATUS_ZERO)
    assert [f.raw for f in frames] == [STATUS_ZERO]
    assert parser.malformed == 1


def test_buffer_is_bounded_by_longest_frame():
    parser = codec.StreamParser("g3", max_data_len=40)
    for _ in range(50):
        parser.feed(bytes.fromhex("AA 06 00 28") + b"\x00" * 30)
        assert parser.bytes_buffered < parser.max_frame_len


def test_auto_mode_parses_both_generations():
    parser = codec.StreamParser("auto")
    gripper = codec.encode_legacy_gripper(2048, False, True)
    frames = parser.feed(LEGACY_G2_DUMP + STATUS_ZERO + gripper + codec.encode_version_reply("ADLS1", "6.1.0", "6.1.0"))
    assert [(f.generation, f.cmd) for f in frames] == [("legacy", 0x14), ("g3", 0x06), ("legacy", 0x12), ("g3", 0x01)]
    assert parser.resyncs == 0


def test_g3_parser_ignores_legacy_and_legacy_parser_ignores_g3():
    g3 = codec.StreamParser("g3")
    assert g3.feed(LEGACY_G2_DUMP) == []
    legacy = codec.StreamParser("legacy")
    assert legacy.feed(STATUS_ZERO) == []


def test_legacy_parity_failure_rejected():
    corrupted = bytearray(LEGACY_G2_DUMP)
    corrupted[-2] ^= 0x01
    parser = codec.StreamParser("legacy")
    assert parser.feed(bytes(corrupted)) == []
    assert parser.check_failures == 1


def test_legacy_check_only_sees_lowest_bits():
    # Documents the weakness the driver's plausibility checks exist for.
    corrupted = bytearray(LEGACY_G2_DUMP)
    corrupted[4] ^= 0x08  # J1 high byte: +2048 counts, parity unchanged
    frames = codec.StreamParser("legacy").feed(bytes(corrupted))
    assert len(frames) == 1 and codec.decode(frames[0]).mirror_error == 2048


def test_wrong_payload_size_raises_decode_error():
    short_status = codec.encode_g3(codec.CMD_READ, codec.FUNC_STATUS, b"\x00" * 10)
    with pytest.raises(codec.FrameDecodeError):
        codec.decode(parse_one(short_status))
    short_version = codec.encode_g3(codec.CMD_VERSION, 0, b"ADLS")
    with pytest.raises(codec.FrameDecodeError):
        codec.decode(parse_one(short_version))


def test_longer_status_variant_accepted():
    raw = codec.encode_g3(codec.CMD_READ, codec.FUNC_STATUS, STATUS_ZERO[4:-2] + b"\x00")
    assert codec.decode(parse_one(raw)).joints_raw == (2048,) * 6


def test_unknown_command_decodes_to_none():
    assert codec.decode(parse_one(codec.encode_g3(0x42, 0x00, b"\x00"))) is None


def test_frame_is_valid_independent_check():
    assert codec.frame_is_valid(STATUS_ZERO) and codec.frame_is_valid(LEGACY_G2_DUMP)
    assert not codec.frame_is_valid(STATUS_ZERO[:-2] + b"\x00\xff")


def test_invalid_parser_mode_rejected():
    with pytest.raises(ValueError, match="parser mode"):
        codec.StreamParser("g4")


# ====================================================================================
# Velocity and self-check (requested by the vendor SDK)
# ====================================================================================


def test_velocity_reply_bytes_and_units():
    raw = codec.encode_velocity_reply([0, 4096, codec.velocity_raw(-2048), 50, 5000, 1])
    assert raw[:4] == bytes.fromhex("AA 06 02 0C") and len(raw) == 18 and codec.frame_is_valid(raw)
    assert raw[4:16] == bytes.fromhex("0000 0010 0088 3200 8813 0100")
    report = codec.decode(parse_one(raw))
    assert isinstance(report, codec.VelocityReport)
    assert report.raw == (0, 4096, 0x8800, 50, 5000, 1)
    assert report.ticks_per_s == (0, 4096, -2048, 50, 5000, 1)
    assert report.deg_per_s[:3] == (0.0, 360.0, -180.0)


def test_velocity_reply_with_an_odd_payload_is_refused():
    with pytest.raises(codec.FrameDecodeError, match="even number"):
        codec.decode(parse_one(codec.encode_g3(codec.CMD_READ, codec.FUNC_VELOCITY, b"\x01\x02\x03")))


def test_self_check_request_needs_the_dummy_byte_option():
    request = codec.build_self_check()
    plain = codec.StreamParser("g3")
    assert plain.feed(request) == [] and plain.footer_failures == 1
    device_side = codec.StreamParser("g3", accept_dummy_byte_requests=True)
    frames = device_side.feed(request + STATUS_ZERO)
    assert [(f.cmd, f.func, f.data, f.raw) for f in frames[:1]] == [(codec.CMD_SELF_CHECK, 0x00, b"\xfe", request)]
    assert frames[1].raw == STATUS_ZERO and device_side.resyncs == 0
    assert codec.decode(frames[0]) is None  # the request itself carries no report


def test_dummy_byte_option_still_rejects_a_corrupted_request():
    corrupted = bytearray(codec.build_self_check())
    corrupted[4] ^= 0x01
    parser = codec.StreamParser("g3", accept_dummy_byte_requests=True)
    assert parser.feed(bytes(corrupted) + STATUS_ZERO) == [parse_one(STATUS_ZERO)]
    assert parser.check_failures == 1


def test_self_check_reply_bytes_and_bits():
    raw = codec.encode_self_check_reply(0x0201)
    assert raw[:6] == bytes.fromhex("AA FE 00 02 01 02") and codec.frame_is_valid(raw)
    report = codec.decode(parse_one(raw))
    assert report == codec.SelfCheckReport(0x0201)
    assert len(report.bits) == 10 and report.bits[0] and report.bits[9] and not any(report.bits[1:9])


# ====================================================================================
# Error frames: both candidate layouts
# ====================================================================================


def test_g3_error_frame_is_read_in_both_layouts_and_kept_raw():
    raw = codec.encode_error_reply(0x01, 0x00)  # AA EE 00 02 01 00 CRC FF
    report = codec.decode(parse_one(raw))
    assert (report.code, report.param) == (0x01, 0x00)  # project: DATA[0], DATA[1]
    assert (report.vendor_code, report.vendor_param) == (0x02, 0x01)  # vendor SDK: frame[3] (= LEN), frame[4]
    assert not report.layouts_agree and report.raw == raw
    assert report.summary() == (
        "device error code 0x01 (checksum), param 0x00 [vendor-SDK reading: code 0x02 (mode), param 0x01]; "
        f"raw {raw.hex(' ').upper()}"
    )
    assert report.summary("vendor_sdk").startswith("device error code 0x02 (mode), param 0x01 [project reading: code 0x01")


def test_legacy_error_frame_layouts_agree():
    raw = codec.encode_error_reply(0x03, 0x14, generation="legacy")
    report = codec.decode(parse_one(raw, mode="legacy"))
    assert report.layouts_agree and (report.vendor_code, report.vendor_param) == (0x03, 0x14)
    assert report.summary() == f"device error code 0x03 (invalid id), param 0x14; raw {raw.hex(' ').upper()}"


def test_error_frame_without_payload_is_still_reported():
    raw = codec.encode_g3(codec.CMD_ERROR, 0x00, b"")
    report = codec.decode(parse_one(raw))
    assert report.code is None and report.vendor_code is None and report.raw == raw
    assert report.description == "no error code" and "raw AA EE 00 00" in report.summary()
