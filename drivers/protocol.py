"""The host <-> firmware wire protocol, version 1 (see ``docs/protocol.md``).

A frame on the wire is ``COBS(header | payload | crc16) 0x00``:

* ``header`` (5 bytes, little-endian): ``type u8, flags u8, seq u16, length u8`` where
  ``length`` is the payload length in bytes;
* ``payload``: the message's fixed layout (``struct``, little-endian, SI units as float32
  unless stated), at most :data:`MAX_PAYLOAD` bytes;
* ``crc16``: CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, xorout 0,
  check value ``0x29B1`` for ``b"123456789"``) over header and payload, little-endian.

Everything here is pure: :func:`encode_frame` / :func:`decode_frame` turn one message into
one frame and back, :class:`FrameDecoder` accepts arbitrary byte chunks and yields the
valid messages, counting what it rejected by reason.
"""

from __future__ import annotations

import enum
import struct
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

PROTOCOL_VERSION = 1
"""Wire protocol version carried by HELLO; a device refuses any other major version."""

DELIMITER = 0x00
HEADER = struct.Struct("<BBHB")
CRC = struct.Struct("<H")
MAX_PAYLOAD = 200
"""Largest payload [bytes]; the largest frame is ``MAX_FRAME`` bytes before COBS."""
MAX_FRAME = HEADER.size + MAX_PAYLOAD + CRC.size
MAX_ENCODED = MAX_FRAME + MAX_FRAME // 254 + 2
"""Longest COBS-encoded frame [bytes, without the delimiter]; longer runs are rejected."""
MAX_TEXT = 48
"""Longest reason / name text [bytes, ASCII]."""

FLAG_RETRANSMIT = 0x01
"""Header flag: this frame repeats an earlier one with the same sequence number."""


# --------------------------------------------------------------------------------------
# CRC-16/CCITT-FALSE
# --------------------------------------------------------------------------------------


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
        table.append(crc & 0xFFFF)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (check value ``crc16(b"123456789") == 0x29B1``)."""
    table = _CRC_TABLE
    for b in bytes(data):
        crc = ((crc << 8) & 0xFFFF) ^ table[(crc >> 8) ^ b]
    return crc


# --------------------------------------------------------------------------------------
# COBS
# --------------------------------------------------------------------------------------


class FrameError(ValueError):
    """A frame could not be decoded; ``reason`` is a short machine-readable word."""

    def __init__(self, reason: str, detail: str) -> None:
        self.reason = reason
        super().__init__(f"{reason}: {detail}")


def cobs_encode(data: bytes | bytearray) -> bytes:
    """Consistent Overhead Byte Stuffing: the result contains no zero byte and is at most
    ``len(data) // 254 + 1`` bytes longer."""
    out = bytearray(b"\x00")
    code_at = 0
    code = 1
    for b in bytes(data):
        if b == 0:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
            continue
        out.append(b)
        code += 1
        if code == 0xFF:
            out[code_at] = code
            code_at = len(out)
            out.append(0)
            code = 1
    out[code_at] = code
    return bytes(out)


def cobs_decode(data: bytes) -> bytes:
    """Inverse of :func:`cobs_encode`; raises :class:`FrameError` ("cobs") when malformed."""
    out = bytearray()
    i = 0
    n = len(data)
    if n == 0:
        raise FrameError("cobs", "empty frame")
    while i < n:
        code = data[i]
        if code == 0:
            raise FrameError("cobs", f"zero code byte at offset {i}")
        end = i + code
        if end > n:
            raise FrameError("cobs", f"code byte {code} at offset {i} runs past the end ({n})")
        block = data[i + 1 : end]
        if 0 in block:
            raise FrameError("cobs", "zero byte inside a block")
        out += block
        i = end
        if code < 0xFF and i < n:
            out.append(0)
    return bytes(out)


# --------------------------------------------------------------------------------------
# Messages
# --------------------------------------------------------------------------------------


class MsgType(enum.IntEnum):
    """Message type ids (header byte 0)."""

    HELLO = 0x01
    ENABLE = 0x02
    DISABLE = 0x03
    HOME = 0x04
    STOP = 0x05
    GRIPPER_OPEN = 0x06
    GRIPPER_CLOSE = 0x07
    GRIPPER_CUT = 0x08
    ESTOP = 0x09
    GRIPPER_STORE = 0x0A
    GRIPPER_UNLOAD = 0x0B
    SETPOINT = 0x10
    HEARTBEAT = 0x11
    JOINT_STATE = 0x20
    GRIPPER_STATE = 0x21
    FAULT_REPORT = 0x22
    DEVICE_HEARTBEAT = 0x23
    ACK = 0x40
    NAK = 0x41
    HELLO_REPLY = 0x42
    SIM_STEP = 0x70
    SIM_TIME = 0x71


class NakCode(enum.IntEnum):
    """Why the device refused a command (NAK payload)."""

    BAD_STATE = 1  # e.g. not enabled, not homed
    ESTOP = 2  # the emergency stop is engaged
    FAULT = 3  # a drive / gripper fault is latched
    BAD_PAYLOAD = 4  # malformed or out-of-range payload
    UNSUPPORTED = 5  # unknown command or protocol version
    FAILED = 6  # the command ran and failed


class FaultSource(enum.IntEnum):
    """Which part of the device a FAULT_REPORT is about."""

    ARM = 1
    GRIPPER = 2
    LINK = 3
    ESTOP = 4


CUTTER_CODES = {"idle": 0, "cutting": 1, "done": 2, "jammed": 3}
CUTTER_NAMES = {v: k for k, v in CUTTER_CODES.items()}

STATE_ENABLED = 0x01
STATE_HOMED = 0x02
STATE_ESTOP = 0x04
STATE_FAULT = 0x08
STATE_BERRY = 0x01  # gripper flags
#: Gripper flags bits 4-7: the berries in the gripper's internal store (0-15; a firmware
#: without a store sends 0, a host that does not know them ignores them).
STATE_STORED_SHIFT = 4
STATE_STORED_MAX = 0x0F

SIM_ADVANCE = 0x01  # SIM_STEP mode bits
SIM_SAMPLE_ARM = 0x02
SIM_SAMPLE_GRIPPER = 0x04


def _text(value: str) -> bytes:
    raw = value.encode("ascii", "replace")[:MAX_TEXT]
    return bytes([len(raw)]) + raw


def _untext(data: bytes, offset: int) -> str:
    if offset >= len(data):
        raise FrameError("payload", "missing text length")
    n = data[offset]
    raw = data[offset + 1 : offset + 1 + n]
    if n > MAX_TEXT or len(raw) != n or offset + 1 + n != len(data):
        raise FrameError("payload", f"bad text field (length {n})")
    try:
        return raw.decode("ascii")
    except UnicodeDecodeError:
        raise FrameError("payload", "text is not ASCII") from None


def non_finite(
    fields: Iterable[tuple[str, float | Iterable[float], tuple[str, ...]]],
) -> str | None:
    """The first telemetry value that is not finite, as ``"<field> <element> = <value>"``,
    or ``None``. ``fields`` are ``(name, values, element names)``; an empty tuple of
    element names means a scalar. No working device sends NaN or infinity: the drivers
    report such telemetry as a device fault (``docs/protocol.md``)."""
    for name, values, elements in fields:
        arr = np.atleast_1d(np.asarray(values, dtype=float))
        bad = ~np.isfinite(arr)
        if bad.any():
            i = int(np.argmax(bad))
            element = f" {elements[i]}" if elements else ""
            return f"{name}{element} = {arr[i]}"
    return None


def _f32(values: np.ndarray | Iterable[float], n: int) -> tuple[float, ...]:
    arr = np.asarray(values, dtype=np.float64).reshape(-1)
    if arr.shape != (n,):
        raise ValueError(f"expected {n} values, got shape {arr.shape}")
    return tuple(float(x) for x in arr.astype(np.float32))


@dataclass(frozen=True)
class Message:
    """Base of all messages. ``seq`` is filled in by whoever sends it (0 until then)."""

    TYPE: ClassVar[MsgType]
    COMMAND: ClassVar[bool] = False  # acknowledged and retransmitted

    def pack(self) -> bytes:  # pragma: no cover - overridden
        return b""

    @classmethod
    def unpack(cls, payload: bytes) -> Message:
        if payload:
            raise FrameError("payload", f"{cls.TYPE.name} takes no payload ({len(payload)} B)")
        return cls()


def _fixed(fmt: str) -> struct.Struct:
    return struct.Struct("<" + fmt)


def _check_len(cls: type[Message], payload: bytes, size: int, exact: bool = True) -> None:
    if (exact and len(payload) != size) or len(payload) < size:
        raise FrameError(
            "payload", f"{cls.TYPE.name} payload is {len(payload)} B, expected {size} B"
        )


@dataclass(frozen=True)
class Hello(Message):
    """Host -> device, command: open a session. ``heartbeat_timeout`` [s] is how long the
    device waits for host traffic before it stops the arm (sent as u16 milliseconds)."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    COMMAND: ClassVar[bool] = True
    LAYOUT: ClassVar[struct.Struct] = _fixed("HH")
    version: int = PROTOCOL_VERSION
    heartbeat_timeout: float = 0.25

    def pack(self) -> bytes:
        ms = round(self.heartbeat_timeout * 1000)
        if not 1 <= ms <= 65535:
            raise ValueError(f"heartbeat_timeout {self.heartbeat_timeout} s not in 1 ms..65 s")
        return self.LAYOUT.pack(self.version, ms)

    @classmethod
    def unpack(cls, payload: bytes) -> Hello:
        _check_len(cls, payload, cls.LAYOUT.size)
        version, ms = cls.LAYOUT.unpack(payload)
        return cls(version, ms / 1000.0)


@dataclass(frozen=True)
class HelloReply(Message):
    """Device -> host, reply to HELLO: the device's protocol version and firmware name."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY
    LAYOUT: ClassVar[struct.Struct] = _fixed("HH")
    ack_seq: int = 0
    version: int = PROTOCOL_VERSION
    firmware: str = ""

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.ack_seq, self.version) + _text(self.firmware)

    @classmethod
    def unpack(cls, payload: bytes) -> HelloReply:
        _check_len(cls, payload, cls.LAYOUT.size + 1, exact=False)
        ack_seq, version = cls.LAYOUT.unpack_from(payload)
        return cls(ack_seq, version, _untext(payload, cls.LAYOUT.size))


@dataclass(frozen=True)
class Enable(Message):
    """Command: power the drives and hold; clears a latched drive or link fault."""

    TYPE: ClassVar[MsgType] = MsgType.ENABLE
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class Disable(Message):
    """Command: remove drive power."""

    TYPE: ClassVar[MsgType] = MsgType.DISABLE
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class Home(Message):
    """Command: home the arm; the reply comes when homing is done."""

    TYPE: ClassVar[MsgType] = MsgType.HOME
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class Stop(Message):
    """Command: decelerate to rest within the limits; the reply comes at rest."""

    TYPE: ClassVar[MsgType] = MsgType.STOP
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class GripperOpen(Message):
    """Command: start opening the fingers."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_OPEN
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class GripperClose(Message):
    """Command: start closing the fingers down to ``opening`` (fraction, 0 = fully closed;
    sent as u16 in 1/10000; an empty payload, as v1 hosts before partial closes sent it,
    means fully closed)."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_CLOSE
    COMMAND: ClassVar[bool] = True
    LAYOUT: ClassVar[struct.Struct] = _fixed("H")
    opening: float = 0.0

    def pack(self) -> bytes:
        if not 0.0 <= self.opening <= 1.0:
            raise ValueError(f"opening {self.opening} not in [0, 1]")
        return self.LAYOUT.pack(round(self.opening * 10000))

    @classmethod
    def unpack(cls, payload: bytes) -> GripperClose:
        if not payload:
            return cls()
        _check_len(cls, payload, cls.LAYOUT.size)
        (raw,) = cls.LAYOUT.unpack(payload)
        if raw > 10000:
            raise FrameError("payload", f"GRIPPER_CLOSE opening {raw / 10000} > 1")
        return cls(raw / 10000.0)


@dataclass(frozen=True)
class GripperCut(Message):
    """Command: start a cut."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_CUT
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class GripperStore(Message):
    """Command: start moving the cut berry in the closed cup into the internal store."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_STORE
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class GripperUnload(Message):
    """Command: start emptying the internal store (over the punnet)."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_UNLOAD
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class EStop(Message):
    """Command: engage the (software) emergency stop; the drives stop and hold."""

    TYPE: ClassVar[MsgType] = MsgType.ESTOP
    COMMAND: ClassVar[bool] = True


@dataclass(frozen=True)
class Setpoint(Message):
    """Host -> device, streamed (no ACK): one joint setpoint, ``(3,)`` float32 each:
    position ``(rad, rad, m)``, velocity ``(rad/s, rad/s, m/s)``, acceleration
    ``(rad/s^2, rad/s^2, m/s^2)``."""

    TYPE: ClassVar[MsgType] = MsgType.SETPOINT
    LAYOUT: ClassVar[struct.Struct] = _fixed("9f")
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    acceleration: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @classmethod
    def of(cls, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray) -> Setpoint:
        """Build from arrays, rounding each value to float32 (what goes on the wire)."""
        return cls(_f32(position, 3), _f32(velocity, 3), _f32(acceleration, 3))  # type: ignore[arg-type]

    def pack(self) -> bytes:
        return self.LAYOUT.pack(*self.position, *self.velocity, *self.acceleration)

    @classmethod
    def unpack(cls, payload: bytes) -> Setpoint:
        _check_len(cls, payload, cls.LAYOUT.size)
        v = cls.LAYOUT.unpack(payload)
        return cls(v[0:3], v[3:6], v[6:9])  # type: ignore[arg-type]


@dataclass(frozen=True)
class Heartbeat(Message):
    """Host -> device, streamed: the host is alive. ``host_time`` [s] (float64)."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    LAYOUT: ClassVar[struct.Struct] = _fixed("d")
    host_time: float = 0.0

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.host_time)

    @classmethod
    def unpack(cls, payload: bytes) -> Heartbeat:
        _check_len(cls, payload, cls.LAYOUT.size)
        return cls(*cls.LAYOUT.unpack(payload))


@dataclass(frozen=True)
class DeviceHeartbeat(Message):
    """Device -> host, streamed: device uptime [s] (float64) and its receive counters
    (valid frames, rejected frames, setpoints applied, setpoints refused) as u32."""

    TYPE: ClassVar[MsgType] = MsgType.DEVICE_HEARTBEAT
    LAYOUT: ClassVar[struct.Struct] = _fixed("dIIII")
    device_time: float = 0.0
    rx_frames: int = 0
    rx_rejected: int = 0
    setpoints_applied: int = 0
    setpoints_refused: int = 0

    def pack(self) -> bytes:
        m = 0xFFFFFFFF
        return self.LAYOUT.pack(self.device_time, self.rx_frames & m, self.rx_rejected & m,
                                self.setpoints_applied & m, self.setpoints_refused & m)

    @classmethod
    def unpack(cls, payload: bytes) -> DeviceHeartbeat:
        _check_len(cls, payload, cls.LAYOUT.size)
        return cls(*cls.LAYOUT.unpack(payload))


@dataclass(frozen=True)
class JointStateMsg(Message):
    """Device -> host, streamed: the arm's state. ``device_time`` [s] float64, position and
    velocity ``(3,)`` float32 (SI), ``flags`` (``STATE_*`` bits), then the fault reason text
    (empty = no fault)."""

    TYPE: ClassVar[MsgType] = MsgType.JOINT_STATE
    LAYOUT: ClassVar[struct.Struct] = _fixed("d6fB")
    device_time: float = 0.0
    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    velocity: tuple[float, float, float] = (0.0, 0.0, 0.0)
    flags: int = 0
    fault: str = ""

    @property
    def enabled(self) -> bool:
        return bool(self.flags & STATE_ENABLED)

    @property
    def homed(self) -> bool:
        return bool(self.flags & STATE_HOMED)

    @property
    def estop(self) -> bool:
        return bool(self.flags & STATE_ESTOP)

    def pack(self) -> bytes:
        head = self.LAYOUT.pack(self.device_time, *self.position, *self.velocity, self.flags)
        return head + _text(self.fault)

    @classmethod
    def unpack(cls, payload: bytes) -> JointStateMsg:
        _check_len(cls, payload, cls.LAYOUT.size + 1, exact=False)
        v = cls.LAYOUT.unpack_from(payload)
        return cls(v[0], v[1:4], v[4:7], v[7], _untext(payload, cls.LAYOUT.size))  # type: ignore[arg-type]


@dataclass(frozen=True)
class GripperStateMsg(Message):
    """Device -> host, streamed: the gripper's sensors. ``device_time`` [s] float64,
    three IR readings ``[0, 1]``, berry offset ``(x, y)`` [m], finger opening ``[0, 1]``
    (float32 each), flags (``STATE_BERRY``; bits 4-7 the berries in the store,
    :attr:`stored`), cutter code (``CUTTER_CODES``), fault text."""

    TYPE: ClassVar[MsgType] = MsgType.GRIPPER_STATE
    LAYOUT: ClassVar[struct.Struct] = _fixed("d6fBB")
    device_time: float = 0.0
    ir: tuple[float, float, float] = (0.0, 0.0, 0.0)
    berry_offset: tuple[float, float] = (0.0, 0.0)
    finger_opening: float = 1.0
    flags: int = 0
    cutter: int = 0
    fault: str = ""

    @property
    def stored(self) -> int:
        """The berries in the gripper's internal store (flags bits 4-7)."""
        return (self.flags >> STATE_STORED_SHIFT) & STATE_STORED_MAX

    def pack(self) -> bytes:
        head = self.LAYOUT.pack(self.device_time, *self.ir, *self.berry_offset,
                                self.finger_opening, self.flags, self.cutter)
        return head + _text(self.fault)

    @classmethod
    def unpack(cls, payload: bytes) -> GripperStateMsg:
        _check_len(cls, payload, cls.LAYOUT.size + 1, exact=False)
        v = cls.LAYOUT.unpack_from(payload)
        if v[8] not in CUTTER_NAMES:
            raise FrameError("payload", f"unknown cutter code {v[8]}")
        return cls(v[0], v[1:4], v[4:6], v[6], v[7], v[8], _untext(payload, cls.LAYOUT.size))  # type: ignore[arg-type]


@dataclass(frozen=True)
class FaultReport(Message):
    """Device -> host, streamed (repeated while active): a fault or e-stop event.
    ``source`` (:class:`FaultSource`), ``active`` (1 raised, 0 cleared), reason text."""

    TYPE: ClassVar[MsgType] = MsgType.FAULT_REPORT
    LAYOUT: ClassVar[struct.Struct] = _fixed("BB")
    source: int = FaultSource.ARM
    active: bool = True
    reason: str = ""

    def pack(self) -> bytes:
        return self.LAYOUT.pack(int(self.source), int(self.active)) + _text(self.reason)

    @classmethod
    def unpack(cls, payload: bytes) -> FaultReport:
        _check_len(cls, payload, cls.LAYOUT.size + 1, exact=False)
        source, active = cls.LAYOUT.unpack_from(payload)
        if source not in FaultSource._value2member_map_ or active > 1:
            raise FrameError("payload", f"bad fault source {source} / active {active}")
        return cls(source, bool(active), _untext(payload, cls.LAYOUT.size))


@dataclass(frozen=True)
class Ack(Message):
    """Device -> host: the command with sequence number ``ack_seq`` was executed."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    LAYOUT: ClassVar[struct.Struct] = _fixed("HB")
    ack_seq: int = 0
    ack_type: int = 0

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.ack_seq, self.ack_type)

    @classmethod
    def unpack(cls, payload: bytes) -> Ack:
        _check_len(cls, payload, cls.LAYOUT.size)
        return cls(*cls.LAYOUT.unpack(payload))


@dataclass(frozen=True)
class Nak(Message):
    """Device -> host: the command ``ack_seq`` was refused (``code``, :class:`NakCode`)
    with a reason text."""

    TYPE: ClassVar[MsgType] = MsgType.NAK
    LAYOUT: ClassVar[struct.Struct] = _fixed("HBB")
    ack_seq: int = 0
    ack_type: int = 0
    code: int = NakCode.FAILED
    reason: str = ""

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.ack_seq, self.ack_type, int(self.code)) + _text(self.reason)

    @classmethod
    def unpack(cls, payload: bytes) -> Nak:
        _check_len(cls, payload, cls.LAYOUT.size + 1, exact=False)
        ack_seq, ack_type, code = cls.LAYOUT.unpack_from(payload)
        if code not in NakCode._value2member_map_:
            raise FrameError("payload", f"unknown NAK code {code}")
        return cls(ack_seq, ack_type, code, _untext(payload, cls.LAYOUT.size))


@dataclass(frozen=True)
class SimStep(Message):
    """Host -> device, command, **simulation only** (hardware-in-the-loop in lockstep, see
    ``docs/protocol.md``): with ``SIM_ADVANCE`` in ``mode``, advance the simulated robot by
    ``advance`` seconds (float64); then, for ``SIM_SAMPLE_ARM`` / ``SIM_SAMPLE_GRIPPER``,
    read that device once and send its telemetry. Answered with SIM_TIME. Real firmware
    answers NAK UNSUPPORTED."""

    TYPE: ClassVar[MsgType] = MsgType.SIM_STEP
    COMMAND: ClassVar[bool] = True
    LAYOUT: ClassVar[struct.Struct] = _fixed("dB")
    advance: float = 0.0
    mode: int = 0

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.advance, self.mode)

    @classmethod
    def unpack(cls, payload: bytes) -> SimStep:
        _check_len(cls, payload, cls.LAYOUT.size)
        return cls(*cls.LAYOUT.unpack(payload))


@dataclass(frozen=True)
class SimTime(Message):
    """Device -> host, reply to SIM_STEP ``ack_seq``: the simulated time [s] (float64)
    after the step."""

    TYPE: ClassVar[MsgType] = MsgType.SIM_TIME
    LAYOUT: ClassVar[struct.Struct] = _fixed("Hd")
    ack_seq: int = 0
    sim_time: float = 0.0

    def pack(self) -> bytes:
        return self.LAYOUT.pack(self.ack_seq, self.sim_time)

    @classmethod
    def unpack(cls, payload: bytes) -> SimTime:
        _check_len(cls, payload, cls.LAYOUT.size)
        return cls(*cls.LAYOUT.unpack(payload))


MESSAGE_TYPES: dict[int, type[Message]] = {
    cls.TYPE: cls
    for cls in (Hello, HelloReply, Enable, Disable, Home, Stop, GripperOpen, GripperClose,
                GripperCut, GripperStore, GripperUnload, EStop, Setpoint, Heartbeat,
                DeviceHeartbeat, JointStateMsg, GripperStateMsg, FaultReport, Ack, Nak, SimStep,
                SimTime)
}
REPLY_TYPES = (Ack, Nak, HelloReply, SimTime)


# --------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Frame:
    """A decoded frame: the message, its sequence number and header flags."""

    message: Message
    seq: int
    flags: int = 0


def encode_frame(message: Message, seq: int, flags: int = 0) -> bytes:
    """The bytes on the wire for ``message`` with sequence number ``seq`` (u16), delimiter
    included."""
    payload = message.pack()
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"{message.TYPE.name} payload {len(payload)} B > {MAX_PAYLOAD} B")
    if not 0 <= seq <= 0xFFFF:
        raise ValueError(f"sequence number {seq} is not a u16")
    body = HEADER.pack(int(message.TYPE), flags & 0xFF, seq, len(payload)) + payload
    body += CRC.pack(crc16(body))
    return cobs_encode(body) + b"\x00"


def decode_frame(encoded: bytes) -> Frame:
    """Decode one frame (COBS bytes without the delimiter); raises :class:`FrameError`
    naming the reason: ``cobs``, ``short``, ``crc``, ``length``, ``unknown_type``,
    ``payload``."""
    body = cobs_decode(encoded)
    if len(body) < HEADER.size + CRC.size:
        raise FrameError("short", f"{len(body)} B is shorter than header and CRC")
    (crc,) = CRC.unpack_from(body, len(body) - CRC.size)
    if crc16(body[: -CRC.size]) != crc:
        raise FrameError("crc", f"CRC mismatch (frame says 0x{crc:04X})")
    mtype, flags, seq, length = HEADER.unpack_from(body)
    payload = body[HEADER.size : -CRC.size]
    if length != len(payload):
        raise FrameError("length", f"header says {length} B, payload is {len(payload)} B")
    cls = MESSAGE_TYPES.get(mtype)
    if cls is None:
        raise FrameError("unknown_type", f"type id 0x{mtype:02X}")
    try:
        message = cls.unpack(payload)
    except struct.error as exc:  # pragma: no cover - lengths are checked first
        raise FrameError("payload", str(exc)) from None
    return Frame(message, seq, flags)


@dataclass
class FrameDecoder:
    """Incremental decoder: feed it any byte chunks, get back the valid frames.

    Bytes are collected up to each 0x00 delimiter; a run longer than
    :data:`MAX_ENCODED` is discarded up to the next delimiter (reason ``overlong``). Every
    rejected frame is counted in ``rejected`` by reason; ``accepted`` counts valid ones.
    """

    rejected: Counter[str] = field(default_factory=Counter)
    accepted: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _overlong: bool = False

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Consume ``data``; return the frames completed by it, in order."""
        out: list[Frame] = []
        chunk = bytes(data)
        start = 0
        while True:
            end = chunk.find(b"\x00", start)
            if end < 0:
                self._append(chunk[start:])
                return out
            self._append(chunk[start:end])
            frame = self._finish()
            if frame is not None:
                out.append(frame)
            start = end + 1

    def _append(self, part: bytes) -> None:
        if self._overlong:
            return
        self._buf += part
        if len(self._buf) > MAX_ENCODED:
            self._overlong = True
            self._buf.clear()

    def _finish(self) -> Frame | None:
        if self._overlong:
            self._overlong = False
            self.rejected["overlong"] += 1
            return None
        if not self._buf:
            return None  # back-to-back delimiters: idle line, not an error
        raw = bytes(self._buf)
        self._buf.clear()
        try:
            frame = decode_frame(raw)
        except FrameError as exc:
            self.rejected[exc.reason] += 1
            return None
        self.accepted += 1
        return frame

    def reset(self) -> None:
        """Forget a partial frame (after a reconnect); counters are kept."""
        self._buf.clear()
        self._overlong = False

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())
