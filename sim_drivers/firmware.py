"""The device side of the wire protocol (``drivers.protocol``), serving a pseudo-terminal.

:class:`FirmwareEmulator` plays the arm's and the gripper's microcontrollers: it opens a
pseudo-terminal (``os.openpty``), publishes a stable path to it (a symlink that survives a
simulated unplug, like ``/dev/serial/by-id/...``), decodes the host's frames, executes the
commands on any objects implementing the ``Arm`` and ``Gripper`` Protocols (a ``SimArm``
and ``SimGripper``, or test fakes), acknowledges them, and streams telemetry.

Behaviour (what real firmware does, see ``docs/protocol.md``):

* commands are executed once: a retransmission (same sequence number) gets the cached
  reply again; the reply comes after the command has been executed (``HOME``, ``STOP``
  block until done);
* setpoints are applied in order; a gap of at most ``max_setpoint_gap`` lost setpoints is
  filled by linear interpolation (so the servos never see a jump), a longer gap latches
  the fault ``setpoint_stream_gap`` and stops the arm;
* setpoints outside the configured limits (when limits are given) are refused, recorded in
  ``violations`` and latch ``setpoint_out_of_limits``;
* the heartbeat watchdog: while the arm is enabled, no valid host frame for longer than the
  heartbeat timeout (from HELLO) calls ``arm.stop()`` and latches ``host_heartbeat_lost``;
  a latched fault refuses setpoints until ``ENABLE``;
* every fault transition is recorded in ``fault_log`` and reported in a FAULT_REPORT;
* before each reply the device sends a fresh JOINT_STATE (GRIPPER_STATE for gripper
  commands), so a host that got the reply already holds the state the command produced.

Time: the emulator's own clock is ``time.monotonic``. With ``advance`` (and ideally
``sim_time``) it keeps a simulation in step with wall time: before each telemetry sample
it advances the simulation by however far it lags behind (setpoints advance a ``SimArm``
by themselves).

Lockstep (``lockstep=True``, for hardware-in-the-loop runs that must match a run on the
simulated drivers exactly): the simulation never follows the wall clock. It advances only
through what the host sends, processed in wire order: setpoints (one control period each),
HOME / STOP (until done) and the simulation-only command SIM_STEP (``advance`` seconds).
The emulator then reads the devices only when a SIM_STEP asks for a sample, so the
simulation sees exactly the reads the host makes (a simulated gripper's IR noise and a
simulated robot's polling time depend on them); its periodic and per-command telemetry
repeat the latest sample. ``device_time`` in telemetry is then the simulated time. The
wire itself (faults, heartbeat watchdog, retransmission) still runs on the wall clock.

``device_lock``: held whenever the emulator calls into the devices (or ``advance``), so a
host-side user of the same simulation (a simulated camera) can exclude it.

:class:`WireFaults` injects faults on the wire in both directions, seeded: bit errors,
dropped frames, stalls and scripted unplug/replug.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import os
import select
import signal
import sys
import tempfile
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from drivers.protocol import (
    CUTTER_CODES,
    PROTOCOL_VERSION,
    SIM_ADVANCE,
    SIM_SAMPLE_ARM,
    SIM_SAMPLE_GRIPPER,
    STATE_BERRY,
    STATE_ENABLED,
    STATE_ESTOP,
    STATE_FAULT,
    STATE_HOMED,
    Ack,
    DeviceHeartbeat,
    EStop,
    FaultReport,
    FaultSource,
    Frame,
    FrameDecoder,
    GripperClose,
    GripperStateMsg,
    Hello,
    HelloReply,
    JointStateMsg,
    Message,
    Nak,
    NakCode,
    Setpoint,
    SimStep,
    SimTime,
    encode_frame,
)
from harvester.config import ArmConfig, MotionConfig
from harvester.hardware import (
    Arm,
    CutterState,
    DeviceFault,
    EmergencyStop,
    Gripper,
    GripperReading,
    HardwareError,
    JointState,
)
from harvester.logs import configure_logging, get_logger

log = get_logger(__name__)

_NO_LOCK = contextlib.nullcontext()

FIRMWARE_NAME = "harvester-emulator/1"


# --------------------------------------------------------------------------------------
# Wire faults
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class WireFaults:
    """Faults on the wire, applied to the bytes in both directions.

    ``bit_error_rate``: probability that any bit is flipped; ``drop_rate``: probability
    that a whole frame is lost; ``stall_rate``: stalls per second (Poisson), each holding
    every byte in both directions for ``stall_duration`` [s] and then delivering it;
    ``stall_at`` / ``disconnect_at``: scripted stalls / unplugs at these times [s] after
    the emulator starts; an unplug closes the pseudo-terminal for ``disconnect_duration``
    [s], then a new one appears at the same path. ``seed`` makes it reproducible.
    """

    bit_error_rate: float = 0.0
    drop_rate: float = 0.0
    stall_rate: float = 0.0
    stall_duration: float = 0.2
    stall_at: tuple[float, ...] = ()
    disconnect_at: tuple[float, ...] = ()
    disconnect_duration: float = 0.3
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("bit_error_rate", "drop_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"WireFaults.{name} must be in [0, 1], got {value!r}")
        for name in ("stall_rate", "stall_duration", "disconnect_duration"):
            if getattr(self, name) < 0:
                raise ValueError(f"WireFaults.{name} must be >= 0, got {getattr(self, name)!r}")


class FaultyWire:
    """One direction of a faulty wire: drops whole frames and flips bits (stateful, since a
    frame may arrive in several chunks). Counts what it did."""

    def __init__(self, faults: WireFaults, rng: np.random.Generator) -> None:
        self.faults = faults
        self.rng = rng
        self._dropping: bool | None = None  # decision for the frame in progress
        self.frames_dropped = 0
        self.bits_flipped = 0

    def filter(self, data: bytes) -> bytes:
        """The bytes that come out of the wire for ``data`` going in."""
        if self.faults.drop_rate > 0:
            data = self._drop(data)
        if self.faults.bit_error_rate > 0 and data:
            data = self._flip(data)
        return data

    def _drop(self, data: bytes) -> bytes:
        out = bytearray()
        start = 0
        while start < len(data):
            if self._dropping is None:
                self._dropping = bool(self.rng.random() < self.faults.drop_rate)
                if self._dropping:
                    self.frames_dropped += 1
            end = data.find(b"\x00", start)
            stop = len(data) if end < 0 else end + 1
            if not self._dropping:
                out += data[start:stop]
            if end >= 0:
                self._dropping = None
            start = stop
        return bytes(out)

    def _flip(self, data: bytes) -> bytes:
        nbits = len(data) * 8
        count = int(self.rng.binomial(nbits, self.faults.bit_error_rate))
        if count == 0:
            return data
        buf = bytearray(data)
        for bit in self.rng.integers(0, nbits, size=count):
            buf[int(bit) // 8] ^= 1 << (int(bit) % 8)
        self.bits_flipped += count
        return bytes(buf)


# --------------------------------------------------------------------------------------
# Emulator
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class FirmwareConfig:
    """Firmware timing. Rates in Hz, times in seconds."""

    joint_rate_hz: float = 100.0
    gripper_rate_hz: float = 50.0
    heartbeat_rate_hz: float = 10.0
    heartbeat_timeout: float = 0.25  # until a HELLO sets it
    max_setpoint_gap: int = 4
    reply_cache: int = 64

    def __post_init__(self) -> None:
        for name in ("joint_rate_hz", "gripper_rate_hz", "heartbeat_rate_hz",
                     "heartbeat_timeout"):
            if not getattr(self, name) > 0:
                raise ValueError(f"FirmwareConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class FaultRecord:
    """A fault transition seen by the firmware: ``time`` [s since start], source, reason,
    ``active`` (raised or cleared)."""

    time: float
    source: FaultSource
    reason: str
    active: bool = True


@dataclass(frozen=True)
class Limits:
    """Joint limits the firmware enforces on every setpoint (SI)."""

    lo: np.ndarray
    hi: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray

    @classmethod
    def from_config(cls, arm: ArmConfig, motion: MotionConfig) -> Limits:
        return cls(np.array(arm.joint_min), np.array(arm.joint_max),
                   np.array(motion.max_joint_velocity), np.array(motion.max_joint_acceleration))

    def violation(self, p: np.ndarray, v: np.ndarray, a: np.ndarray) -> str | None:
        if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v)) and np.all(np.isfinite(a))):
            return "non_finite"
        for i in range(3):
            if not self.lo[i] <= p[i] <= self.hi[i]:
                return f"position_q{i + 1}={p[i]:.6g}"
            if abs(v[i]) > self.vmax[i]:
                return f"velocity_q{i + 1}={v[i]:.6g}"
            if abs(a[i]) > self.amax[i]:
                return f"acceleration_q{i + 1}={a[i]:.6g}"
        return None


class FirmwareEmulator:
    """The firmware of the arm and gripper controllers behind a pseudo-terminal.

    Use as a context manager, or ``start()`` / ``stop()``; ``device_path`` is what the host
    opens. All calls on ``arm`` / ``gripper`` / ``advance`` happen in the emulator thread.
    """

    def __init__(
        self,
        arm: Arm,
        gripper: Gripper | None = None,
        advance: Callable[[float], None] | None = None,
        sim_time: Callable[[], float] | None = None,
        limits: Limits | None = None,
        config: FirmwareConfig | None = None,
        faults: WireFaults | None = None,
        record_setpoints: bool = False,
        lockstep: bool = False,
        device_lock: threading.RLock | None = None,
    ) -> None:
        if lockstep and (advance is None or sim_time is None):
            raise ValueError("lockstep needs the simulation's advance and sim_time")
        self.arm = arm
        self.gripper = gripper
        self._advance = advance
        self._sim_time = sim_time
        self.limits = limits
        self.config = config or FirmwareConfig()
        self.faults = faults or WireFaults()
        rng = np.random.default_rng(np.random.SeedSequence([self.faults.seed, 0xF1F0]))
        self.wire_in = FaultyWire(self.faults, np.random.default_rng(rng.integers(2**63)))
        self.wire_out = FaultyWire(self.faults, np.random.default_rng(rng.integers(2**63)))
        self._rng = rng
        self.decoder = FrameDecoder()
        self.heartbeat_timeout = self.config.heartbeat_timeout
        self.fault_log: list[FaultRecord] = []
        self.violations: list[tuple[float, str, Setpoint]] = []
        self.setpoint_times: list[float] = []  # arrival times [s, monotonic] if recorded
        self.record_setpoints = record_setpoints
        self.lockstep = lockstep
        self.device_lock = device_lock if device_lock is not None else threading.RLock()
        self.sim_steps = 0
        self._last_joint: JointStateMsg | None = None  # latest sample (lockstep repeats it)
        self._last_gripper: GripperStateMsg | None = None
        self._enabled_hint = False  # lockstep: what the latest sample / command says
        self.received: collections.Counter[str] = collections.Counter()
        self.setpoints_applied = 0
        self.setpoints_refused = 0
        self.setpoints_filled = 0
        self.stalls = 0
        self.unplugs = 0
        self.tx_bytes = 0
        self.tx_dropped = 0
        self.rx_bytes = 0
        self._replies: collections.OrderedDict[int, bytes] = collections.OrderedDict()
        self._seq: dict[int, int] = {}
        self._last_sp_seq: int | None = None
        self._last_sp: Setpoint | None = None
        self._latched: str | None = None  # link / stream fault, cleared by ENABLE
        self._sw_estop = False
        self._arm_fault: str | None = None
        self._gripper_fault: str | None = None
        self._last_host: float | None = None
        self._master: int | None = None
        self._slave: int | None = None
        self._txbuf = bytearray()
        self._held_in = bytearray()
        self._held_out = bytearray()
        self._stall_until = 0.0
        self._replug_at: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._requests: list[tuple[str, float]] = []
        self._dir: Path | None = None
        self.device_path = ""  # set by start()
        self._t0 = time.monotonic()
        self._sim0 = sim_time() if sim_time else 0.0
        self._last_sync = self._t0
        self._applied_since_sync = False
        self._scripted = sorted(
            [(t, "stall") for t in self.faults.stall_at]
            + [(t, "unplug") for t in self.faults.disconnect_at]
        )
        self._next_random_stall = self._draw_stall_gap()

    # ----- lifecycle ------------------------------------------------------------------

    def start(self) -> FirmwareEmulator:
        """Open the pseudo-terminal and start serving (returns self)."""
        self._t0 = time.monotonic()
        self._last_sync = self._t0
        self._sim0 = self._sim_time() if self._sim_time else 0.0
        self._dir = Path(tempfile.mkdtemp(prefix="harvester-fw-"))
        self.device_path = str(self._dir / "tty")
        self._plug()
        self._thread = threading.Thread(target=self._run, name="firmware", daemon=True)
        self._thread.start()
        log.info("firmware_started", path=self.device_path)
        return self

    def stop(self) -> None:
        """Stop serving, close the pseudo-terminal and remove the path (idempotent)."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        self._unplug_now()
        if self._dir is None:
            return
        for name in ("tty", "tty.new"):
            try:
                (self._dir / name).unlink()
            except FileNotFoundError:
                pass
        try:
            self._dir.rmdir()
        except OSError:
            pass
        self._dir = None

    def __enter__(self) -> FirmwareEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def unplug(self, duration: float) -> None:
        """Pull the cable now for ``duration`` seconds (thread-safe)."""
        with self._lock:
            self._requests.append(("unplug", duration))

    def stall(self, duration: float) -> None:
        """Hold every byte in both directions for ``duration`` seconds (thread-safe)."""
        with self._lock:
            self._requests.append(("stall", duration))

    def release_estop(self) -> None:
        """Release the software e-stop (the button on the device, not a wire message)."""
        with self._lock:
            self._requests.append(("release_estop", 0.0))

    @property
    def latched_fault(self) -> str | None:
        return self._latched

    def safe(self) -> bool:
        """Whether the arm is safe with no host: e-stopped, stopped on a latched link fault
        (the watchdog latches one once the host has been silent for the heartbeat
        timeout), or not enabled."""
        if self._latched is not None or self._sw_estop:
            return True
        if self.lockstep:
            return not self._enabled_hint  # reading the devices would disturb the sim
        with self.device_lock:
            try:
                state = self.arm.read_state()
            except HardwareError:
                return False
        return not state.enabled or state.estop or state.fault is not None

    def wait_safe(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds until :meth:`safe` (what a host leaving relies
        on: the firmware keeps running and its watchdog stops the arm); whether it is."""
        deadline = time.monotonic() + timeout
        while not self.safe():
            if time.monotonic() >= deadline or not self.alive:
                return self.safe()
            time.sleep(0.005)
        return True

    def now(self) -> float:
        """Seconds since the emulator started."""
        return time.monotonic() - self._t0

    # ----- pty ------------------------------------------------------------------------

    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        assert self._dir is not None
        tmp = self._dir / "tty.new"
        try:
            tmp.unlink()
        except FileNotFoundError:
            pass
        os.symlink(os.ttyname(slave), tmp)
        os.replace(tmp, self.device_path)
        self._txbuf.clear()
        self.decoder.reset()

    def _unplug_now(self) -> None:
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    # ----- main loop ------------------------------------------------------------------

    def _run(self) -> None:
        cfg = self.config
        periods = {"joint": 1.0 / cfg.joint_rate_hz, "gripper": 1.0 / cfg.gripper_rate_hz,
                   "beat": 1.0 / cfg.heartbeat_rate_hz}
        due = dict.fromkeys(periods, time.monotonic())
        try:
            while not self._stop.is_set():
                now = time.monotonic()
                wait = max(0.0, min(min(due.values()) - now, 0.01))
                self._poll(wait)
                now = time.monotonic()
                self._handle_requests(now)
                self._scripted_faults(now)
                if self._replug_at is not None:
                    if now >= self._replug_at:
                        self._replug_at = None
                        self._plug()
                    else:
                        self._watchdog(now)
                        continue
                if now >= self._stall_until and (self._held_in or self._held_out):
                    held_in, self._held_in = bytes(self._held_in), bytearray()
                    self._txbuf += self._held_out
                    self._held_out.clear()
                    self._on_bytes(held_in)
                self._watchdog(now)
                for name, period in periods.items():
                    if now >= due[name]:
                        due[name] = max(due[name] + period, now)
                        self._telemetry(name)
                self._flush()
        except Exception:
            log.exception("firmware_crashed")
            raise

    def _poll(self, wait: float) -> None:
        fd = self._master
        if fd is None:
            self._stop.wait(wait)
            return
        wfds = [fd] if self._txbuf else []
        try:
            readable, _, _ = select.select([fd], wfds, [], wait)
        except (OSError, ValueError):
            return
        if not readable:
            return
        try:
            data = os.read(fd, 65536)
        except BlockingIOError:
            return
        except OSError:
            return  # the host has no open handle yet (EIO): nothing to read
        self.rx_bytes += len(data)
        data = self.wire_in.filter(data)
        if time.monotonic() < self._stall_until:
            self._held_in += data
        else:
            self._on_bytes(data)

    def _flush(self) -> None:
        fd = self._master
        if fd is None or not self._txbuf:
            return
        try:
            n = os.write(fd, self._txbuf)
        except BlockingIOError:
            n = 0
        except OSError:
            self._txbuf.clear()
            return
        del self._txbuf[:n]
        if len(self._txbuf) > 16384:  # nobody reads: the UART drops what does not fit
            self.tx_dropped += len(self._txbuf)
            self._txbuf.clear()

    def _emit(self, message: Message, seq: int | None = None) -> bytes:
        if seq is None:
            seq = self._seq.get(message.TYPE, 0)
            self._seq[message.TYPE] = (seq + 1) & 0xFFFF
        frame = encode_frame(message, seq)
        self._send_raw(frame)
        return frame

    def _send_raw(self, frame: bytes) -> None:
        if self._master is None:
            return
        self.tx_bytes += len(frame)
        data = self.wire_out.filter(frame)
        if time.monotonic() < self._stall_until:
            self._held_out += data
        else:
            self._txbuf += data
            self._flush()

    # ----- faults on the wire -----------------------------------------------------------

    def _draw_stall_gap(self) -> float:
        rate = self.faults.stall_rate
        return float(self._rng.exponential(1.0 / rate)) if rate > 0 else float("inf")

    def _handle_requests(self, now: float) -> None:
        with self._lock:
            requests, self._requests = self._requests, []
        for kind, duration in requests:
            self._inject(kind, duration, now)

    def _scripted_faults(self, now: float) -> None:
        t = now - self._t0
        while self._scripted and self._scripted[0][0] <= t:
            _, kind = self._scripted.pop(0)
            duration = (self.faults.stall_duration if kind == "stall"
                        else self.faults.disconnect_duration)
            self._inject(kind, duration, now)
        if t >= self._next_random_stall:
            self._next_random_stall = t + self._draw_stall_gap()
            self._inject("stall", self.faults.stall_duration, now)

    def _inject(self, kind: str, duration: float, now: float) -> None:
        log.info("wire_fault", kind=kind, duration=duration)
        if kind == "stall":
            self.stalls += 1
            self._stall_until = max(self._stall_until, now + duration)
        elif kind == "unplug":
            self.unplugs += 1
            self._unplug_now()
            self._replug_at = now + duration
        elif kind == "release_estop":
            self._sw_estop = False
            release = getattr(self.arm, "release_estop", None)
            if release is not None:
                with self.device_lock:
                    release()

    # ----- host frames ----------------------------------------------------------------

    def _on_bytes(self, data: bytes) -> None:
        for frame in self.decoder.feed(data):
            self._last_host = time.monotonic()
            msg = frame.message
            self.received[msg.TYPE.name] += 1
            # only what touches the devices waits for them (heartbeats never do)
            lock = self.device_lock if msg.COMMAND or isinstance(msg, Setpoint) else _NO_LOCK
            with lock:
                try:
                    self._on_frame(frame)
                except Exception:
                    log.exception("firmware_frame_failed", type=msg.TYPE.name)

    def _on_frame(self, frame: Frame) -> None:
        msg = frame.message
        if isinstance(msg, Setpoint):
            self._on_setpoint(frame.seq, msg)
            return
        if not msg.COMMAND:
            return  # heartbeats only feed the watchdog; host never sends telemetry
        cached = self._replies.get(frame.seq)
        if cached is not None and not isinstance(msg, Hello):
            self._send_raw(cached)  # a retransmission: reply again, do not execute again
            return
        reply = self._execute(frame.seq, msg)
        # a fresh state before the reply: when the host sees the reply, its cache is current
        # (a SIM_STEP sends the samples it was asked for itself)
        if not isinstance(msg, SimStep):
            self._telemetry("gripper" if type(msg).__name__.startswith("Gripper") else "joint")
        encoded = self._emit(reply)
        self._replies[frame.seq] = encoded
        while len(self._replies) > self.config.reply_cache:
            self._replies.popitem(last=False)

    def _execute(self, seq: int, msg: Message) -> Message:
        mtype = int(msg.TYPE)
        if isinstance(msg, Hello):
            if msg.version != PROTOCOL_VERSION:
                return Nak(seq, mtype, NakCode.UNSUPPORTED,
                           f"protocol version {msg.version} not supported")
            self.heartbeat_timeout = min(max(msg.heartbeat_timeout, 0.02), 60.0)
            self._replies.clear()
            self._last_sp_seq = None
            return HelloReply(seq, PROTOCOL_VERSION, FIRMWARE_NAME)
        if isinstance(msg, SimStep):
            return self._sim_step(seq, msg)
        action = self._actions().get(type(msg).__name__)
        if action is None:
            return Nak(seq, mtype, NakCode.UNSUPPORTED, f"{msg.TYPE.name} not supported")
        if isinstance(msg, EStop):
            action()
            return Ack(seq, mtype)
        if self._sw_estop:
            return Nak(seq, mtype, NakCode.ESTOP, "emergency stop engaged")
        g_close = self.gripper.close if self.gripper is not None else None
        try:
            if isinstance(msg, GripperClose) and g_close is not None:
                g_close(msg.opening)
            else:
                action()
        except EmergencyStop as exc:
            return Nak(seq, mtype, NakCode.ESTOP, str(exc))
        except DeviceFault as exc:
            return Nak(seq, mtype, NakCode.FAULT, str(exc))
        except HardwareError as exc:
            return Nak(seq, mtype, NakCode.BAD_STATE, str(exc))
        except Exception as exc:
            return Nak(seq, mtype, NakCode.FAILED, f"{type(exc).__name__}: {exc}")
        return Ack(seq, mtype)

    def _actions(self) -> dict[str, Callable[[], None]]:
        g = self.gripper

        def no_gripper() -> None:
            raise HardwareError("no gripper on this controller")

        return {
            "Enable": self._enable,
            "Disable": self._disable,
            "Home": self._home,
            "Stop": self.arm.stop,
            "GripperOpen": g.open if g is not None else no_gripper,
            "GripperClose": g.close if g is not None else no_gripper,
            "GripperCut": g.cut if g is not None else no_gripper,
            "EStop": self._estop,
        }

    def _enable(self) -> None:
        self.arm.enable()
        self._enabled_hint = True
        if self._latched is not None:
            self._record(FaultSource.LINK, self._latched, active=False)
            self._latched = None
        self._last_sp_seq = None

    def _disable(self) -> None:
        self.arm.disable()
        self._enabled_hint = False

    def _home(self) -> None:
        if self._latched is not None:
            raise DeviceFault(f"fault '{self._latched}' latched (ENABLE to clear)")
        self.arm.home()
        self._last_sp_seq = None

    def _estop(self) -> None:
        self._sw_estop = True
        press = getattr(self.arm, "press_estop", None)
        if press is not None:
            press()
        else:
            self._safe_stop()
            self.arm.disable()
        self._enabled_hint = False
        self._record(FaultSource.ESTOP, "estop_command")

    def _sim_step(self, seq: int, msg: SimStep) -> Message:
        """SIM_STEP (lockstep only): advance, sample what was asked, reply SIM_TIME."""
        mtype = int(msg.TYPE)
        if not self.lockstep:
            return Nak(seq, mtype, NakCode.UNSUPPORTED, "SIM_STEP needs lockstep simulation")
        if msg.mode & SIM_ADVANCE:
            if not (msg.advance >= 0.0 and msg.advance <= 3600.0):
                return Nak(seq, mtype, NakCode.BAD_PAYLOAD, f"advance {msg.advance!r} s")
            assert self._advance is not None
            self._advance(msg.advance)
        self.sim_steps += 1
        if msg.mode & SIM_SAMPLE_ARM:
            self._sample_joint()
        if msg.mode & SIM_SAMPLE_GRIPPER and self.gripper is not None:
            self._sample_gripper()
        assert self._sim_time is not None
        return SimTime(seq, self._sim_time())

    def _on_setpoint(self, seq: int, sp: Setpoint) -> None:
        if self.record_setpoints:
            self.setpoint_times.append(time.monotonic())
        last, prev = self._last_sp_seq, self._last_sp
        gap = 0 if last is None else (seq - last - 1) & 0xFFFF
        if gap >= 0x8000:
            return  # old or duplicated: ignore
        self._last_sp_seq = seq
        if self._latched is not None or self._sw_estop:
            self.setpoints_refused += 1
            return
        if gap > self.config.max_setpoint_gap:
            self._latch(f"setpoint_stream_gap_{gap}")
            self.setpoints_refused += 1
            return
        if gap and prev is not None:
            for k in range(1, gap + 1):
                s = k / (gap + 1)
                self._apply(_lerp(prev, sp, s))
                self.setpoints_filled += 1
        self._apply(sp)
        self._last_sp = sp

    def _apply(self, sp: Setpoint) -> None:
        p, v, a = (np.array(x, dtype=float) for x in (sp.position, sp.velocity, sp.acceleration))
        if self.limits is not None:
            reason = self.limits.violation(p, v, a)
            if reason is not None:
                self.violations.append((self.now(), reason, sp))
                self.setpoints_refused += 1
                self._latch("setpoint_out_of_limits")
                return
        try:
            self.arm.send_setpoint(p, v, a)
        except HardwareError as exc:
            self.setpoints_refused += 1
            log.debug("setpoint_refused", reason=str(exc))
            return
        self.setpoints_applied += 1
        self._applied_since_sync = True

    # ----- safety ---------------------------------------------------------------------

    def _watchdog(self, now: float) -> None:
        if self._last_host is None or self._latched is not None:
            return
        if now - self._last_host <= self.heartbeat_timeout:
            return
        with self.device_lock:
            if self.lockstep:
                enabled = self._enabled_hint  # reading the devices would disturb the sim
            else:
                try:
                    enabled = self.arm.read_state().enabled
                except HardwareError:
                    enabled = True
            if enabled:
                self._latch("host_heartbeat_lost")

    def _latch(self, reason: str) -> None:
        self._latched = reason
        self._safe_stop()
        self._record(FaultSource.LINK, reason)

    def _safe_stop(self) -> None:
        try:
            self.arm.stop()
        except HardwareError as exc:
            log.warning("firmware_stop_failed", reason=str(exc))

    def _record(self, source: FaultSource, reason: str, active: bool = True) -> None:
        self.fault_log.append(FaultRecord(self.now(), source, reason, active))
        log.info("firmware_fault", source=source.name, reason=reason, active=active)
        self._emit(FaultReport(source, active, reason))

    # ----- telemetry ------------------------------------------------------------------

    def _sync_clock(self) -> None:
        if self._advance is None or self.lockstep:
            return
        now = time.monotonic()
        if self._sim_time is not None:
            lag = (now - self._t0) - (self._sim_time() - self._sim0)
            self._advance(max(0.0, lag))
        elif not self._applied_since_sync:
            self._advance(now - self._last_sync)
        self._last_sync = now
        self._applied_since_sync = False

    def _device_time(self) -> float:
        if self.lockstep:
            assert self._sim_time is not None
            return self._sim_time() - self._sim0
        return self.now()

    def _telemetry(self, kind: str) -> None:
        if kind in ("joint", "gripper"):
            if kind == "gripper" and self.gripper is None:
                return
            if self.lockstep:  # repeat the latest sample: the devices are read on request
                last = self._last_joint if kind == "joint" else self._last_gripper
                if last is not None:
                    self._emit(last)
                return
            with self.device_lock:
                self._sync_clock()
                if kind == "joint":
                    self._sample_joint()
                else:
                    self._sample_gripper()
        elif kind == "beat":
            self._emit(DeviceHeartbeat(self._device_time(), self.decoder.accepted,
                                       self.decoder.rejected_total, self.setpoints_applied,
                                       self.setpoints_refused))
            if self._latched is not None:
                self._emit(FaultReport(FaultSource.LINK, True, self._latched))

    def _sample_joint(self) -> None:
        """Read the arm once and send JOINT_STATE (recording fault transitions)."""
        try:
            state = self.arm.read_state()
        except HardwareError as exc:
            log.warning("firmware_read_failed", reason=str(exc))
            return
        if state.fault != self._arm_fault:
            if state.fault is not None:
                self._record(FaultSource.ARM, state.fault)
            elif self._arm_fault is not None:
                self._record(FaultSource.ARM, self._arm_fault, active=False)
            self._arm_fault = state.fault
        self._enabled_hint = bool(state.enabled)
        fault = state.fault or self._latched or ""
        estop = state.estop or self._sw_estop
        flags = ((STATE_ENABLED if state.enabled else 0) | (STATE_HOMED if state.homed else 0)
                 | (STATE_ESTOP if estop else 0) | (STATE_FAULT if fault else 0))
        msg = JointStateMsg(self._device_time(), _tuple3(state.position),
                            _tuple3(state.velocity), flags, fault)
        self._last_joint = msg
        self._emit(msg)

    def _sample_gripper(self) -> None:
        """Read the gripper once and send GRIPPER_STATE (recording fault transitions)."""
        assert self.gripper is not None
        try:
            r = self.gripper.read()
        except HardwareError as exc:
            log.warning("firmware_gripper_read_failed", reason=str(exc))
            return
        if r.fault != self._gripper_fault:
            self._record(FaultSource.GRIPPER, r.fault or self._gripper_fault or "",
                         active=r.fault is not None)
            self._gripper_fault = r.fault
        ir = np.zeros(3)
        raw = np.asarray(r.ir, dtype=float).reshape(-1)[:3]
        ir[: raw.size] = raw
        off = np.asarray(r.berry_offset, dtype=float).reshape(2)
        msg = GripperStateMsg(
            self._device_time(), _tuple3(ir), (float(off[0]), float(off[1])),
            float(r.finger_opening), STATE_BERRY if r.berry_present else 0,
            CUTTER_CODES[r.cutter.value], r.fault or "",
        )
        self._last_gripper = msg
        self._emit(msg)


def _tuple3(x: np.ndarray) -> tuple[float, float, float]:
    a = np.asarray(x, dtype=float).reshape(3)
    return (float(a[0]), float(a[1]), float(a[2]))


def _lerp(a: Setpoint, b: Setpoint, s: float) -> Setpoint:
    def mix(u: tuple[float, ...], w: tuple[float, ...]) -> tuple[float, float, float]:
        return _tuple3(np.asarray(u) + s * (np.asarray(w) - np.asarray(u)))

    return Setpoint(mix(a.position, b.position), mix(a.velocity, b.velocity),
                    mix(a.acceleration, b.acceleration))


# --------------------------------------------------------------------------------------
# Ideal devices: exercise the protocol without the physics simulator
# --------------------------------------------------------------------------------------


class IdealArm:
    """An ``Arm`` that follows every setpoint exactly and records it (benchmarks, link
    tests, ``--ideal``). ``setpoints`` holds ``(position, velocity, acceleration)`` as
    received; ``stop_calls`` / ``enable_calls`` count those commands."""

    def __init__(self, home: tuple[float, float, float] = (0.0, 1.2, 0.05),
                 homed: bool = False) -> None:
        self.home_position = np.array(home, dtype=float)
        self.q = self.home_position.copy()
        self.qd = np.zeros(3)
        self.enabled = False
        self.homed = homed
        self.estop = False
        self.fault: str | None = None
        self.setpoints: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self.stop_calls = 0
        self.enable_calls = 0
        self.home_calls = 0

    def enable(self) -> None:
        if self.estop:
            raise EmergencyStop("arm: emergency stop engaged")
        self.enable_calls += 1
        self.fault = None
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False
        self.qd = np.zeros(3)

    def home(self) -> None:
        if not self.enabled:
            raise HardwareError("arm: drives are not enabled")
        self.home_calls += 1
        self.q = self.home_position.copy()
        self.homed = True

    def read_state(self) -> JointState:
        return JointState(self.q.copy(), self.qd.copy(), time.monotonic(), self.enabled,
                          self.homed, self.fault, self.estop)

    def send_setpoint(self, position: np.ndarray, velocity: np.ndarray,
                      acceleration: np.ndarray) -> None:
        if self.estop:
            raise EmergencyStop("arm: emergency stop engaged")
        if not (self.enabled and self.homed):
            raise HardwareError("arm: not enabled and homed")
        p, v, a = (np.array(x, dtype=float) for x in (position, velocity, acceleration))
        self.setpoints.append((p, v, a))
        self.q, self.qd = p, v

    def stop(self) -> None:
        self.stop_calls += 1
        self.qd = np.zeros(3)

    def press_estop(self) -> None:
        self.estop = True
        self.enabled = False
        self.qd = np.zeros(3)

    def release_estop(self) -> None:
        self.estop = False


class IdealGripper:
    """A ``Gripper`` whose fingers move at a fixed rate on the wall clock and whose cut
    always completes; ``berry_present`` is settable."""

    def __init__(self, travel_time: float = 0.4, cut_time: float = 0.3) -> None:
        self.travel_time = travel_time
        self.cut_time = cut_time
        self.berry_present = False
        self.fault: str | None = None
        self._opening = 1.0
        self._target = 1.0
        self._cut_end: float | None = None
        self._last = time.monotonic()
        self.commands: list[str] = []

    def open(self) -> None:
        self.commands.append("open")
        self._target = 1.0

    def close(self, opening: float = 0.0) -> None:
        self.commands.append("close")
        self._target = min(1.0, max(0.0, float(opening)))

    def cut(self) -> None:
        self.commands.append("cut")
        self._cut_end = time.monotonic() + self.cut_time

    def read(self) -> GripperReading:
        now = time.monotonic()
        step = (now - self._last) / self.travel_time
        self._last = now
        if self._target > self._opening:
            self._opening = min(self._target, self._opening + step)
        else:
            self._opening = max(self._target, self._opening - step)
        if self._cut_end is None:
            cutter = CutterState.IDLE
        else:
            cutter = CutterState.CUTTING if now < self._cut_end else CutterState.DONE
        ir = np.full(3, 0.8 if self.berry_present else 0.0)
        offset = np.array([0.001, -0.002]) if self.berry_present else np.zeros(2)
        return GripperReading(ir, self.berry_present, offset, self._opening, cutter, now,
                              self.fault)


# --------------------------------------------------------------------------------------
# Command line: ``python -m sim_drivers.firmware`` (what ``harvester sim firmware`` runs)
# --------------------------------------------------------------------------------------


def serve_sim(seed: int = 0, cultivar: str = "murano", faults: WireFaults | None = None,
              ready: Callable[[str], None] = print) -> None:
    """Serve a simulated robot's arm and gripper until interrupted; ``ready(path)`` is
    called with the device path once the pseudo-terminal is open."""
    from sim_drivers.robot import SimRobot

    robot = SimRobot.from_seed(seed, cultivar)
    cfg = robot.config
    emulator = FirmwareEmulator(
        robot.arm, robot.gripper, advance=robot.advance, sim_time=lambda: robot.time,
        limits=Limits.from_config(cfg.arm, cfg.motion), faults=faults,
    )
    serve(emulator, ready)


def serve(emulator: FirmwareEmulator, ready: Callable[[str], None] = print) -> None:
    """Run ``emulator`` until interrupted, calling ``ready(device_path)`` once it serves."""
    with emulator:
        ready(emulator.device_path)
        try:
            while emulator.alive:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Serve the firmware emulator on a pty.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cultivar", default="murano")
    parser.add_argument("--ideal", action="store_true",
                        help="serve an ideal arm and gripper instead of the simulator")
    args = parser.parse_args(argv)
    configure_logging("auto", "info", sys.stderr)  # stdout carries only the device path
    signal.signal(signal.SIGTERM, _interrupt)  # clean up the pty path on kill too
    ready = lambda p: print(p, flush=True)  # noqa: E731
    if args.ideal:
        serve(FirmwareEmulator(IdealArm(), IdealGripper(),
                               limits=Limits.from_config(ArmConfig(), MotionConfig())), ready)
    else:
        serve_sim(args.seed, args.cultivar, ready=ready)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
