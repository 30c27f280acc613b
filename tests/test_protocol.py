"""Wire protocol: CRC, COBS, message layouts, and property tests on the decoder."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from drivers.protocol import (
    CRC,
    HEADER,
    MAX_ENCODED,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    STATE_BERRY,
    STATE_STORED_MAX,
    STATE_STORED_SHIFT,
    Ack,
    DeviceHeartbeat,
    Enable,
    FaultReport,
    FaultSource,
    Frame,
    FrameDecoder,
    FrameError,
    GripperStateMsg,
    GripperStore,
    GripperUnload,
    Heartbeat,
    Hello,
    HelloReply,
    JointStateMsg,
    Message,
    MsgType,
    Nak,
    NakCode,
    Setpoint,
    cobs_decode,
    cobs_encode,
    crc16,
    decode_frame,
    encode_frame,
)

# ----- building blocks -------------------------------------------------------------------


def test_crc16_ccitt_false_check_value() -> None:
    assert crc16(b"123456789") == 0x29B1
    assert crc16(b"") == 0xFFFF


@given(st.binary(max_size=700))
def test_cobs_round_trip_and_no_zero_bytes(data: bytes) -> None:
    encoded = cobs_encode(data)
    assert 0 not in encoded
    assert len(encoded) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(encoded) == data


@pytest.mark.parametrize("bad", [b"", b"\x00", b"\x05ab", b"\x02\x00"])
def test_cobs_decode_rejects_malformed(bad: bytes) -> None:
    with pytest.raises(FrameError) as info:
        cobs_decode(bad)
    assert info.value.reason == "cobs"


def test_every_message_type_is_registered_once() -> None:
    assert set(MESSAGE_TYPES) == {int(t) for t in MsgType}
    assert all(cls.TYPE == t for t, cls in MESSAGE_TYPES.items())


def test_hello_carries_version_and_heartbeat_timeout() -> None:
    frame = decode_frame(encode_frame(Hello(heartbeat_timeout=0.3), seq=7)[:-1])
    assert frame == Frame(Hello(PROTOCOL_VERSION, 0.3), 7, 0)
    with pytest.raises(ValueError, match="heartbeat_timeout"):
        Hello(heartbeat_timeout=100.0).pack()


@given(st.booleans(), st.integers(0, STATE_STORED_MAX))
def test_gripper_state_carries_the_store_count_in_flag_bits_4_to_7(present: bool,
                                                                    stored: int) -> None:
    flags = (STATE_BERRY if present else 0) | stored << STATE_STORED_SHIFT
    msg = GripperStateMsg(1.0, (0.1, 0.2, 0.3), (0.0, 0.0), 0.5, flags, 0, "")
    back = decode_frame(encode_frame(msg, 7)[:-1]).message
    assert back.stored == stored and bool(back.flags & STATE_BERRY) == present
    # a host that predates the store reads the berry flag as before
    assert (back.flags & 0x01) == (1 if present else 0)


def test_store_and_unload_are_empty_commands() -> None:
    for cls, code in ((GripperStore, 0x0A), (GripperUnload, 0x0B)):
        assert cls.COMMAND and int(cls.TYPE) == code and cls().pack() == b""
        assert MESSAGE_TYPES[cls.TYPE] is cls


def test_setpoint_layout_is_nine_little_endian_float32() -> None:
    sp = Setpoint.of(np.array([0.1, -0.2, 0.3]), np.array([1.0, 2.0, 0.25]), np.zeros(3))
    body = cobs_decode(encode_frame(sp, seq=0x1234)[:-1])
    mtype, flags, seq, length = HEADER.unpack_from(body)
    assert (mtype, flags, seq, length) == (0x10, 0, 0x1234, 36)
    values = struct.unpack_from("<9f", body, HEADER.size)
    assert np.allclose(values[:3], [0.1, -0.2, 0.3], atol=1e-7)
    assert CRC.unpack_from(body, len(body) - 2)[0] == crc16(body[:-2])


def test_encode_rejects_bad_sequence_numbers() -> None:
    with pytest.raises(ValueError, match="u16"):
        encode_frame(Enable(), seq=70000)


def _body(mtype: int, payload: bytes, seq: int = 1, length: int | None = None) -> bytes:
    n = len(payload) if length is None else length
    body = HEADER.pack(mtype, 0, seq, n) + payload
    return body + CRC.pack(crc16(body))


@pytest.mark.parametrize(
    ("body", "reason"),
    [
        (b"\x01\x02", "short"),
        (_body(0x7E, b""), "unknown_type"),
        (_body(int(MsgType.SETPOINT), b"\x00" * 35), "payload"),
        (_body(int(MsgType.ENABLE), b"", length=3), "length"),
        (_body(int(MsgType.ENABLE), b"")[:-1] + b"\x55", "crc"),
        (_body(int(MsgType.NAK), struct.pack("<HBB", 1, 2, 99) + b"\x00"), "payload"),
    ],
)
def test_decode_names_the_reason(body: bytes, reason: str) -> None:
    with pytest.raises(FrameError) as info:
        decode_frame(cobs_encode(body))
    assert info.value.reason == reason
    decoder = FrameDecoder()
    assert decoder.feed(cobs_encode(body) + b"\x00") == []
    assert decoder.rejected == {reason: 1}


def test_decoder_discards_overlong_runs_and_recovers() -> None:
    decoder = FrameDecoder()
    good = encode_frame(Enable(), seq=3)
    frames = decoder.feed(b"\x01" * (MAX_ENCODED + 10) + b"\x00" + good)
    assert frames == [Frame(Enable(), 3, 0)]
    assert decoder.rejected == {"overlong": 1}


# ----- strategies --------------------------------------------------------------------------

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
f64 = st.floats(allow_nan=False, allow_infinity=False)
u16 = st.integers(0, 0xFFFF)
u32 = st.integers(0, 0xFFFFFFFF)
text = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126), max_size=48)
vec3 = st.tuples(f32, f32, f32)

messages: st.SearchStrategy[Message] = st.one_of(
    st.builds(Hello, st.just(PROTOCOL_VERSION), st.integers(1, 65535).map(lambda ms: ms / 1000)),
    st.builds(HelloReply, u16, u16, text),
    st.sampled_from([cls() for cls in MESSAGE_TYPES.values()
                     if cls.COMMAND and cls is not Hello]),
    st.builds(Setpoint, vec3, vec3, vec3),
    st.builds(Heartbeat, f64),
    st.builds(DeviceHeartbeat, f64, u32, u32, u32, u32),
    st.builds(JointStateMsg, f64, vec3, vec3, st.integers(0, 15), text),
    st.builds(GripperStateMsg, f64, vec3, st.tuples(f32, f32), f32, st.integers(0, 255),
              st.integers(0, 3), text),
    st.builds(FaultReport, st.sampled_from([int(s) for s in FaultSource]), st.booleans(),
              text),
    st.builds(Ack, u16, st.integers(0, 255)),
    st.builds(Nak, u16, st.integers(0, 255), st.sampled_from([int(c) for c in NakCode]), text),
)


def _chunks(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, last = [], 0
    for p in [*points, len(data)]:
        out.append(data[last:p])
        last = p
    return out


# ----- properties --------------------------------------------------------------------------


@given(messages, u16, st.integers(0, 1))
def test_encode_decode_round_trip(message: Message, seq: int, flags: int) -> None:
    wire = encode_frame(message, seq, flags)
    assert wire.endswith(b"\x00") and 0 not in wire[:-1]
    assert decode_frame(wire[:-1]) == Frame(message, seq, flags)


@given(st.lists(st.tuples(messages, u16), max_size=8), st.lists(st.integers(0, 10_000)))
def test_stream_round_trip_in_arbitrary_chunks(items: list[tuple[Message, int]],
                                               cuts: list[int]) -> None:
    stream = b"".join(encode_frame(m, s) for m, s in items)
    decoder = FrameDecoder()
    got = [f for chunk in _chunks(stream, cuts) for f in decoder.feed(chunk)]
    assert [(f.message, f.seq) for f in got] == items
    assert decoder.rejected_total == 0


@given(st.lists(st.binary(max_size=300), max_size=10))
def test_arbitrary_bytes_never_crash_the_decoder(chunks: list[bytes]) -> None:
    decoder = FrameDecoder()
    for chunk in chunks:
        for frame in decoder.feed(chunk):
            assert isinstance(frame, Frame)
            assert isinstance(frame.message, Message)
    # whatever came before, a valid frame after a delimiter is decoded
    assert decoder.feed(b"\x00" + encode_frame(Enable(), 9)) == [Frame(Enable(), 9, 0)]


@settings(derandomize=True, max_examples=300, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.tuples(messages, u16), min_size=1, max_size=6),
       st.lists(st.integers(0, 2**31), min_size=1, max_size=8), st.lists(st.integers(0, 999)))
def test_no_corrupted_frame_is_ever_accepted(items: list[tuple[Message, int]], flips: list[int],
                                             cuts: list[int]) -> None:
    """Flip bits anywhere in a stream of valid frames: every frame the decoder accepts is
    one that was sent, unchanged."""
    stream = bytearray(b"".join(encode_frame(m, s) for m, s in items))
    for bit in flips:
        bit %= len(stream) * 8
        stream[bit // 8] ^= 1 << (bit % 8)
    sent = {(m, s) for m, s in items}
    decoder = FrameDecoder()
    for chunk in _chunks(bytes(stream), cuts):
        for frame in decoder.feed(chunk):
            assert (frame.message, frame.seq) in sent


@given(messages, u16, st.lists(st.integers(0, 2**31), min_size=1, max_size=3, unique=True))
def test_up_to_three_bit_errors_inside_a_frame_are_always_detected(
    message: Message, seq: int, flips: list[int]
) -> None:
    """CRC-16/CCITT has Hamming distance 4 at these lengths: 1 to 3 flipped bits of the
    frame body are always caught."""
    body = bytearray(cobs_decode(encode_frame(message, seq)[:-1]))
    positions = {f % (len(body) * 8) for f in flips}
    for bit in positions:
        body[bit // 8] ^= 1 << (bit % 8)
    with pytest.raises(FrameError):
        decode_frame(cobs_encode(bytes(body)))
