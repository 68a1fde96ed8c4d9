"""Property tests: the Alicia-D stream parser under random bytes, bit flips and truncation."""

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.alicia_d import codec

pytestmark = pytest.mark.batch  # CPU-bound, no clock to keep: it yields the CPU to the real-time tests

FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

raw12 = st.integers(min_value=0, max_value=4095)
status_frames = st.builds(
    codec.encode_status_reply,
    st.lists(raw12, min_size=6, max_size=6),
    st.integers(min_value=0, max_value=1000),
    st.sampled_from([0x00, 0x01, 0x10, 0x11, 0xE1]),
)
legacy_joint_frames = st.builds(
    lambda servos, gen: codec.encode_legacy_joints(servos, generation=gen),
    st.lists(raw12, min_size=9, max_size=9),
    st.sampled_from(["g1", "g2"]),
)
legacy_gripper_frames = st.builds(
    lambda pot, left, right: codec.encode_legacy_gripper(pot, left, right, range_raw=pot),
    raw12,
    st.booleans(),
    st.booleans(),
)


def chunked(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts} | {0, len(data)})
    return [data[a:b] for a, b in zip(points, points[1:])]


def feed_all(parser: codec.StreamParser, chunks: list[bytes]) -> list[codec.Frame]:
    frames: list[codec.Frame] = []
    for chunk in chunks:
        frames += parser.feed(chunk)
        assert parser.bytes_buffered < parser.max_frame_len
    return frames


def flush(parser: codec.StreamParser) -> list[codec.Frame]:
    """Zero padding completes (and so rejects) any candidate waiting for more bytes."""
    return parser.feed(bytes(parser.max_frame_len))


def assert_accounting(parser: codec.StreamParser) -> None:
    c = parser.counters()
    assert c.bytes_in == c.bytes_in_frames + c.bytes_dropped + c.bytes_buffered
    assert c.bytes_dropped == c.bytes_skipped + c.resyncs
    assert c.resyncs == c.check_failures + c.footer_failures + c.malformed


def assert_frame_checks(frame: codec.Frame, mode: str) -> None:
    raw = frame.raw
    assert raw[0] == codec.HEADER and raw[-1] == codec.FOOTER
    if frame.generation == "g3":
        assert mode in ("g3", "auto")
        assert raw[3] + 6 == len(raw) and codec.g3_check(raw[1:-2]) == raw[-2]
        assert frame.data == raw[4:-2]
    else:
        assert mode in ("legacy", "auto")
        assert raw[2] + 5 == len(raw) and codec.legacy_check(raw[3:-2]) == raw[-2]
        assert frame.data == raw[3:-2]
    assert codec.frame_is_valid(raw)


@FUZZ
@given(data=st.binary(max_size=600), cuts=st.lists(st.integers(0, 600), max_size=12),
       mode=st.sampled_from(["g3", "legacy", "auto"]))
def test_random_bytes_never_raise_and_are_accounted_for(data, cuts, mode):
    parser = codec.StreamParser(mode)
    frames = feed_all(parser, chunked(data, cuts)) + flush(parser)
    for frame in frames:
        assert_frame_checks(frame, mode)
        try:
            codec.decode(frame)
        except codec.FrameDecodeError:
            pass  # typed refusal is fine; anything else escaping is a bug
    assert parser.frames == len(frames)
    assert_accounting(parser)


@FUZZ
@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 400), max_size=12),
       mode=st.sampled_from(["g3", "legacy"]))
def test_chunking_does_not_change_the_result(data, cuts, mode):
    whole = codec.StreamParser(mode)
    pieces = codec.StreamParser(mode)
    assert whole.feed(data) == feed_all(pieces, chunked(data, cuts))
    assert whole.counters() == pieces.counters()


@FUZZ
@given(
    frames=st.lists(status_frames, min_size=1, max_size=12),
    flips=st.lists(st.tuples(st.integers(0, 11), st.integers(1, 19), st.integers(0, 7)), max_size=6),
    cuts=st.lists(st.integers(0, 300), max_size=10),
)
def test_single_bit_flips_in_status_frames_are_all_caught(frames, flips, cuts):
    # One flipped bit per frame anywhere in CMD..CHK: the 8-bit CRC catches every such
    # error for 21-byte status frames, so exactly the untouched frames come out.
    flipped: dict[int, tuple[int, int]] = {}
    for frame_index, byte_index, bit in flips:
        if frame_index < len(frames):
            flipped[frame_index] = (byte_index, bit)
    stream = bytearray()
    for i, frame in enumerate(frames):
        frame = bytearray(frame)
        if i in flipped:
            byte_index, bit = flipped[i]
            frame[byte_index] ^= 1 << bit
        stream += frame
    parser = codec.StreamParser("g3")
    out = feed_all(parser, chunked(bytes(stream), cuts)) + flush(parser)
    assert [f.raw for f in out] == [f for i, f in enumerate(frames) if i not in flipped]
    assert parser.resyncs >= len(flipped)
    assert_accounting(parser)


@FUZZ
@given(
    frames=st.lists(st.one_of(legacy_joint_frames, legacy_gripper_frames), min_size=1, max_size=12),
    flips=st.lists(st.tuples(st.integers(0, 11), st.integers(3, 21), st.just(0)), max_size=6),
    cuts=st.lists(st.integers(0, 300), max_size=10),
)
def test_lsb_flips_in_legacy_payload_fail_parity(frames, flips, cuts):
    # sum(DATA) mod 2 is the XOR of the bytes' lowest bits: it sees a flip of bit 0 and
    # nothing else (higher flips are left to the driver's plausibility checks).
    flipped: dict[int, tuple[int, int]] = {}
    for frame_index, byte_index, bit in flips:
        if frame_index < len(frames) and byte_index <= len(frames[frame_index]) - 2:
            flipped[frame_index] = (byte_index, bit)
    stream = bytearray()
    for i, frame in enumerate(frames):
        frame = bytearray(frame)
        if i in flipped:
            byte_index, bit = flipped[i]
            frame[byte_index] ^= 1 << bit
        stream += frame
    parser = codec.StreamParser("legacy")
    out = feed_all(parser, chunked(bytes(stream), cuts)) + flush(parser)
    assert [f.raw for f in out] == [f for i, f in enumerate(frames) if i not in flipped]
    assert parser.check_failures >= len(flipped)
    assert_accounting(parser)


@FUZZ
@given(
    frames=st.lists(status_frames, min_size=1, max_size=12),
    truncations=st.dictionaries(st.integers(0, 11), st.integers(1, 20), max_size=5),
    cuts=st.lists(st.integers(0, 300), max_size=10),
)
def test_truncated_frames_cost_only_themselves(frames, truncations, cuts):
    truncated = {i: keep for i, keep in truncations.items() if i < len(frames)}
    stream = b"".join(frame[: truncated[i]] if i in truncated else frame for i, frame in enumerate(frames))
    parser = codec.StreamParser("g3")
    out = feed_all(parser, chunked(stream, cuts)) + flush(parser)
    assert [f.raw for f in out] == [f for i, f in enumerate(frames) if i not in truncated]
    assert_accounting(parser)


@FUZZ
@given(
    frames=st.lists(st.one_of(status_frames, legacy_joint_frames, legacy_gripper_frames), min_size=1, max_size=10),
    garbage=st.lists(st.binary(max_size=40), max_size=10),
    cuts=st.lists(st.integers(0, 600), max_size=10),
)
def test_garbage_between_frames_in_auto_mode(frames, garbage, cuts):
    stream = bytearray()
    for i, frame in enumerate(frames):
        if i < len(garbage):
            stream += garbage[i]
        stream += frame
    parser = codec.StreamParser("auto")
    out = feed_all(parser, chunked(bytes(stream), cuts)) + flush(parser)
    for frame in out:
        assert_frame_checks(frame, "auto")
    # Garbage may (rarely) contain a frame of its own, but no real frame is lost.
    recovered = [f.raw for f in out]
    position = 0
    for frame in frames:
        assert frame in recovered[position:], "a well-formed frame was lost after garbage"
        position = recovered.index(frame, position) + 1
    assert_accounting(parser)


@FUZZ
@given(data=st.binary(max_size=400), cuts=st.lists(st.integers(0, 600), max_size=12),
       positions=st.lists(st.integers(0, 400), max_size=4))
def test_dummy_byte_requests_are_found_in_noise_and_bytes_stay_accounted(data, cuts, positions):
    request = codec.build_self_check()
    stream, inserted = bytearray(), 0
    previous = 0
    for at in sorted({min(p, len(data)) for p in positions}):
        stream += data[previous:at] + request
        previous = at
        inserted += 1
    stream += data[previous:]
    # Noise may swallow a request whose header lands inside a candidate; delimit each request so
    # the count is exact: a run of zeros is never a frame and completes any pending candidate.
    stream = bytes(stream).replace(request, bytes(codec.DEFAULT_MAX_DATA_LEN + 6) + request)
    parser = codec.StreamParser("g3", accept_dummy_byte_requests=True)
    frames = feed_all(parser, chunked(stream, cuts)) + flush(parser)
    assert_accounting(parser)
    requests = [f for f in frames if f.raw == request]
    assert len(requests) >= inserted
    assert all(codec.decode(f) is None for f in requests)  # a request, not a self-check reply
