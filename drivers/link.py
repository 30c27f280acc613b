"""A framed serial link to a device's firmware on pyserial (protocol: ``drivers.protocol``).

:class:`SerialLink` opens any pyserial URL or device path (exclusively where the backend
supports it) and runs two threads:

* a reader, which decodes frames, matches replies (ACK / NAK / HELLO_REPLY) to pending
  commands by sequence number, keeps the latest message of every telemetry type and calls
  subscribers; on a read or write error it closes the port, fails pending commands with
  :class:`LinkClosed` and reopens the same path every ``reconnect_interval`` seconds;
* a heartbeat sender, which sends HEARTBEAT every ``heartbeat_interval`` seconds while
  connected and repeats the HELLO handshake after each reconnect.

``request`` sends a command and waits for its reply, retransmitting the same frame (same
sequence number, ``FLAG_RETRANSMIT``) every ``retry_interval`` seconds up to
``max_retries`` times; it raises :class:`LinkTimeout` when no reply came within the
timeout, and the device's refusals as typed errors (e-stop -> ``EmergencyStop``, latched
fault -> ``DeviceFault``, anything else -> :class:`CommandRefused`). ``send`` streams a
message with no acknowledgement.
"""

from __future__ import annotations

import itertools
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TypeVar

import serial

from drivers.protocol import (
    FLAG_RETRANSMIT,
    PROTOCOL_VERSION,
    REPLY_TYPES,
    Frame,
    FrameDecoder,
    Heartbeat,
    Hello,
    HelloReply,
    Message,
    MsgType,
    Nak,
    NakCode,
    encode_frame,
)
from harvester.hardware import DeviceFault, EmergencyStop, HardwareError
from harvester.logs import get_logger

log = get_logger(__name__)

M = TypeVar("M", bound=Message)
Subscriber = Callable[[Frame, float], None]


class LinkError(HardwareError):
    """The serial link failed."""


class LinkTimeout(LinkError):
    """No reply (or no telemetry) within the allowed time."""


class LinkClosed(LinkError):
    """The link is not connected (closed, unplugged, or the port cannot be opened)."""


class ProtocolMismatch(LinkError):
    """The device speaks another protocol version."""


class CommandRefused(HardwareError):
    """The device refused a command (NAK); ``code`` is the :class:`NakCode`."""

    def __init__(self, message: str, code: int) -> None:
        self.code = code
        super().__init__(message)


@dataclass(frozen=True)
class LinkConfig:
    """Link timing. All times in seconds."""

    baudrate: int = 1_000_000
    read_timeout: float = 0.005
    write_timeout: float = 0.5
    retry_interval: float = 0.05
    max_retries: int = 5
    command_timeout: float = 1.0
    heartbeat_interval: float = 0.05
    heartbeat_timeout: float = 0.25
    reconnect_interval: float = 0.1
    handshake: bool = True

    def __post_init__(self) -> None:
        for name in ("read_timeout", "write_timeout", "retry_interval", "command_timeout",
                     "heartbeat_interval", "heartbeat_timeout", "reconnect_interval"):
            value = getattr(self, name)
            if not value > 0:
                raise ValueError(f"LinkConfig.{name} must be > 0 s, got {value!r}")
        if self.max_retries < 0:
            raise ValueError(f"LinkConfig.max_retries must be >= 0, got {self.max_retries}")
        if self.heartbeat_timeout <= self.heartbeat_interval:
            raise ValueError(
                f"LinkConfig.heartbeat_timeout ({self.heartbeat_timeout} s) must exceed "
                f"heartbeat_interval ({self.heartbeat_interval} s)"
            )


@dataclass(frozen=True)
class LinkEvent:
    """Something that happened to the link: ``kind`` in ``connected``, ``disconnected``,
    ``reconnected``, ``timeout``, ``handshake_failed``; ``time`` on the link's clock [s]."""

    time: float
    kind: str
    detail: str = ""


@dataclass
class LinkStats:
    """Counters since the link was created."""

    tx_frames: int = 0
    tx_bytes: int = 0
    rx_frames: int = 0
    rx_bytes: int = 0
    retransmissions: int = 0
    timeouts: int = 0
    disconnects: int = 0
    reconnects: int = 0
    stray_replies: int = 0


@dataclass
class _Pending:
    event: threading.Event = field(default_factory=threading.Event)
    reply: Message | None = None
    error: LinkError | None = None


def _nak_error(request: Message, nak: Nak) -> HardwareError:
    text = f"device refused {request.TYPE.name}: {nak.reason or NakCode(nak.code).name}"
    if nak.code == NakCode.ESTOP:
        return EmergencyStop(text)
    if nak.code == NakCode.FAULT:
        return DeviceFault(text)
    return CommandRefused(text, nak.code)


class SerialLink:
    """One framed serial connection to a device (see the module docstring)."""

    def __init__(
        self,
        url: str,
        config: LinkConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        name: str = "link",
    ) -> None:
        if not url:
            raise ValueError("serial port is empty: give a device path or a pyserial URL")
        self.url = url
        self.config = config or LinkConfig()
        self.clock = clock
        self.name = name
        self.stats = LinkStats()
        self.decoder = FrameDecoder()
        self.events: list[LinkEvent] = []
        self.device_version: int | None = None
        self.firmware: str = ""
        self._port: serial.SerialBase | None = None
        self._seq: dict[object, itertools.count[int]] = {}
        self._seq_lock = threading.Lock()
        self._write_lock = threading.Lock()
        self._state_lock = threading.Lock()
        self._pending: dict[int, _Pending] = {}
        self._latest: dict[type[Message], tuple[Message, float]] = {}
        self._subscribers: dict[type[Message], list[Subscriber]] = defaultdict(list)
        self._connected = threading.Event()
        self._closing = threading.Event()
        self._need_hello = False
        self._last_rx = -float("inf")
        self._threads: list[threading.Thread] = []

    # ----- lifecycle ------------------------------------------------------------------

    def open(self) -> SerialLink:
        """Open the port, start the threads and (unless disabled) do the HELLO handshake."""
        if self._threads:
            raise LinkError(f"{self.name}: already open")
        self._closing.clear()
        self._attach(self._open_port())
        self._event("connected", self.url)
        self._threads = [
            threading.Thread(target=self._read_loop, name=f"{self.name}-reader", daemon=True),
            threading.Thread(target=self._beat_loop, name=f"{self.name}-heartbeat", daemon=True),
        ]
        for t in self._threads:
            t.start()
        if self.config.handshake:
            try:
                self.hello()
            except BaseException:
                self.close()
                raise
        return self

    def close(self) -> None:
        """Stop the threads and close the port (idempotent)."""
        self._closing.set()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join(timeout=2.0)
        self._threads = []
        port, self._port = self._port, None
        self._connected.clear()
        if port is not None:
            try:
                port.close()
            except Exception:  # closing a broken port must not fail
                pass
        self._fail_pending(LinkClosed(f"{self.name}: link closed"))

    def __enter__(self) -> SerialLink:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def connected(self) -> bool:
        return self._connected.is_set()

    def wait_connected(self, timeout: float) -> bool:
        """Block up to ``timeout`` seconds until connected (and handshaken)."""
        deadline = self.clock() + timeout
        while self.clock() < deadline:
            if self._connected.is_set() and not self._need_hello:
                return True
            time.sleep(0.005)
        return self._connected.is_set() and not self._need_hello

    def silent_for(self) -> float:
        """Seconds since the last valid frame from the device (inf if none yet)."""
        return self.clock() - self._last_rx

    # ----- sending --------------------------------------------------------------------

    def next_seq(self, message: Message) -> int:
        """The next sequence number for ``message``: commands share one counter, every
        streamed type has its own (so the receiver sees lost frames as gaps)."""
        key = "command" if message.COMMAND else message.TYPE
        with self._seq_lock:
            counter = self._seq.setdefault(key, itertools.count())
            return next(counter) & 0xFFFF

    def send(self, message: Message) -> int:
        """Stream ``message`` without acknowledgement; returns its sequence number."""
        if message.COMMAND:
            raise ValueError(f"{message.TYPE.name} is a command; use request()")
        if not self._connected.is_set():
            raise LinkClosed(f"{self.name}: not connected to {self.url!r}")
        seq = self.next_seq(message)
        self._write(encode_frame(message, seq))
        return seq

    def request(
        self,
        message: Message,
        timeout: float | None = None,
        retry_interval: float | None = None,
        max_retries: int | None = None,
    ) -> Message:
        """Send a command and return the device's reply (ACK or HELLO_REPLY).

        Retransmits every ``retry_interval`` seconds, at most ``max_retries`` times, then
        keeps waiting until ``timeout`` [s] has passed since the first send.
        """
        if not message.COMMAND:
            raise ValueError(f"{message.TYPE.name} is a streamed message; use send()")
        cfg = self.config
        timeout = cfg.command_timeout if timeout is None else timeout
        interval = cfg.retry_interval if retry_interval is None else retry_interval
        retries = cfg.max_retries if max_retries is None else max_retries
        seq = self.next_seq(message)
        slot = _Pending()
        with self._state_lock:
            self._pending[seq] = slot
        first = encode_frame(message, seq)
        again = encode_frame(message, seq, FLAG_RETRANSMIT)
        start = self.clock()
        deadline = start + timeout
        sends = 0
        try:
            while True:
                if sends <= retries:
                    self._write(first if sends == 0 else again)
                    if sends:
                        self.stats.retransmissions += 1
                    sends += 1
                now = self.clock()
                until = deadline if sends > retries else min(deadline, now + interval)
                slot.event.wait(max(0.0, until - now))
                if slot.error is not None:
                    raise slot.error
                if slot.reply is not None:
                    break
                if self.clock() >= deadline:
                    self.stats.timeouts += 1
                    text = (f"{self.name}: no reply to {message.TYPE.name} (seq {seq}) after "
                            f"{sends} sends in {self.clock() - start:.3f} s")
                    self._event("timeout", text)
                    raise LinkTimeout(text)
        finally:
            with self._state_lock:
                self._pending.pop(seq, None)
        reply = slot.reply
        if isinstance(reply, Nak):
            raise _nak_error(message, reply)
        return reply

    def hello(self) -> HelloReply:
        """The HELLO handshake: check the device's protocol version, tell it the heartbeat
        timeout."""
        try:
            reply = self.request(Hello(PROTOCOL_VERSION, self.config.heartbeat_timeout))
        except LinkError as exc:
            self._event("handshake_failed", str(exc))
            raise
        if not isinstance(reply, HelloReply):
            raise ProtocolMismatch(f"{self.name}: HELLO answered with {reply.TYPE.name}")
        if reply.version != PROTOCOL_VERSION:
            raise ProtocolMismatch(
                f"{self.name}: device speaks protocol version {reply.version}, "
                f"host speaks {PROTOCOL_VERSION}"
            )
        self.device_version = reply.version
        self.firmware = reply.firmware
        self._need_hello = False
        return reply

    # ----- receiving ------------------------------------------------------------------

    def latest(self, cls: type[M]) -> tuple[M, float] | None:
        """The latest message of type ``cls`` and its receive time (link clock), if any."""
        item = self._latest.get(cls)
        return item  # type: ignore[return-value]

    def subscribe(self, cls: type[Message], callback: Subscriber) -> None:
        """Call ``callback(frame, receive_time)`` (in the reader thread) for every valid
        frame carrying a ``cls`` message. Keep it short."""
        self._subscribers[cls].append(callback)

    # ----- internals ------------------------------------------------------------------

    def _open_port(self) -> serial.SerialBase:
        kwargs = dict(baudrate=self.config.baudrate, timeout=self.config.read_timeout,
                      write_timeout=self.config.write_timeout)
        try:
            try:
                port = serial.serial_for_url(self.url, exclusive=True, **kwargs)
            except (TypeError, ValueError) as exc:
                if "exclusive" not in str(exc):
                    raise
                port = serial.serial_for_url(self.url, **kwargs)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise LinkClosed(f"{self.name}: cannot open serial port {self.url!r}: {exc}") from exc
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):  # pragma: no cover - best effort
            pass
        return port

    def _attach(self, port: serial.SerialBase) -> None:
        self.decoder.reset()
        self._port = port
        self._connected.set()

    def _event(self, kind: str, detail: str = "") -> None:
        self.events.append(LinkEvent(self.clock(), kind, detail))
        log.info("serial_link", link=self.name, kind=kind, detail=detail)

    def _write(self, frame: bytes) -> None:
        port = self._port
        if port is None or not self._connected.is_set():
            raise LinkClosed(f"{self.name}: not connected to {self.url!r}")
        with self._write_lock:
            try:
                port.write(frame)
            except serial.SerialTimeoutException as exc:
                raise LinkTimeout(f"{self.name}: write timed out: {exc}") from exc
            except Exception as exc:  # pyserial raises several kinds
                self._lost(port, f"write failed: {exc}")
                raise LinkClosed(f"{self.name}: write failed: {exc}") from exc
        self.stats.tx_frames += 1
        self.stats.tx_bytes += len(frame)

    def _lost(self, port: serial.SerialBase, reason: str) -> None:
        with self._state_lock:
            if self._port is not port:
                return
            self._port = None
            self._connected.clear()
        try:
            port.close()
        except Exception:
            pass
        self.stats.disconnects += 1
        self._event("disconnected", reason)
        self._fail_pending(LinkClosed(f"{self.name}: disconnected ({reason})"))

    def _fail_pending(self, error: LinkError) -> None:
        with self._state_lock:
            slots = list(self._pending.values())
        for slot in slots:
            slot.error = error
            slot.event.set()

    def _read_loop(self) -> None:
        while not self._closing.is_set():
            port = self._port
            if port is None:
                self._reconnect()
                continue
            try:
                data = port.read(max(1, port.in_waiting))
            except Exception as exc:  # unplug shows as several kinds
                if not self._closing.is_set():
                    self._lost(port, f"read failed: {exc}")
                continue
            if data:
                self._on_bytes(data)

    def _reconnect(self) -> None:
        if self._closing.wait(self.config.reconnect_interval):
            return
        try:
            port = self._open_port()
        except LinkClosed:
            return
        self._need_hello = self.config.handshake
        self._attach(port)
        self.stats.reconnects += 1
        self._event("reconnected", self.url)

    def _on_bytes(self, data: bytes) -> None:
        now = self.clock()
        self.stats.rx_bytes += len(data)
        for frame in self.decoder.feed(data):
            self.stats.rx_frames += 1
            self._last_rx = now
            msg = frame.message
            if isinstance(msg, REPLY_TYPES):
                with self._state_lock:
                    slot = self._pending.get(msg.ack_seq)
                if slot is None or slot.reply is not None:
                    self.stats.stray_replies += 1
                else:
                    slot.reply = msg
                    slot.event.set()
            else:
                self._latest[type(msg)] = (msg, now)
            for callback in self._subscribers.get(type(msg), ()):
                try:
                    callback(frame, now)
                except Exception:  # a subscriber must not kill the reader
                    log.exception("serial_link_subscriber_failed", link=self.name,
                                  type=MsgType(msg.TYPE).name)

    def _beat_loop(self) -> None:
        interval = self.config.heartbeat_interval
        while not self._closing.wait(interval):
            if not self._connected.is_set():
                continue
            if self._need_hello:
                try:
                    self.hello()
                except LinkError:
                    continue
            try:
                self.send(Heartbeat(self.clock()))
            except LinkError:
                continue
