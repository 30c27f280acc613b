"""The device side of the wire protocol (``drivers.protocol``): the arm's and the
gripper's firmware.

:class:`FirmwareEmulator` plays the two microcontrollers behind a pseudo-terminal (a
:class:`~sim_drivers.wire_faults.FaultyPty`, which also injects the wire faults): it
decodes the host's frames, executes the commands on any objects implementing the ``Arm``
and ``Gripper`` Protocols (a ``SimArm`` and ``SimGripper``, the ideal devices of
:mod:`sim_drivers.ideal`, or test fakes), acknowledges them, and streams telemetry.

Behaviour (what real firmware does, see ``docs/protocol.md``):

* commands are executed once: a true retransmission (same sequence number, same type,
  same payload) gets the cached reply again; any other frame, even one that reuses a
  sequence number, is executed. The reply comes after the command has been executed
  (``HOME``, ``STOP`` block until done);
* setpoints are applied in order; a gap of at most ``max_setpoint_gap`` lost setpoints is
  filled by linear interpolation (so the servos never see a jump), a longer gap latches
  the fault ``setpoint_stream_gap`` and stops the arm;
* with limits given, a setpoint outside the joint, velocity or acceleration limits is
  refused and latches ``setpoint_out_of_limits``; one whose step from the previous setpoint
  is longer than the limits allow in its control periods (``Limits.reach``, plus
  :data:`STEP_TOLERANCE`) is refused and latches ``setpoint_step_too_large``. The first
  setpoint of a stream (after ENABLE, HOME, STOP or HELLO) is compared with the measured
  state. Every refusal is recorded in ``violations``;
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
repeat the latest sample, and the step check of a stream's first setpoint uses that
sample too. ``device_time`` in telemetry is then the simulated time. The wire itself
(faults, heartbeat watchdog, retransmission) still runs on the wall clock.

``device_lock``: held whenever the emulator calls into the devices (or ``advance``), so a
host-side user of the same simulation (a simulated camera) can exclude it.
"""

from __future__ import annotations

import collections
import contextlib
import hashlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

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
    STATE_STORED_MAX,
    STATE_STORED_SHIFT,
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
    DeviceFault,
    EmergencyStop,
    Gripper,
    HardwareError,
)
from harvester.logs import get_logger
from sim_drivers.wire_faults import FaultyPty, WireFaults

log = get_logger(__name__)

_NO_LOCK = contextlib.nullcontext()

FIRMWARE_NAME = "harvester-emulator/1"

STEP_TOLERANCE = 1e-6
"""Slack [rad or m] of the setpoint step check, for float32 rounding: a setpoint and its
reference are float32 on the wire (the host rounds a setpoint towards the inside of the
limits, at most 1.5 ulp off; telemetry to the nearest, 0.5 ulp), so a step is off by at
most 3 ulp, 7.2e-7 for joint values below 4 (one float32 ulp there is 2.4e-7). It is
1/16 of the smallest reach it is added to (``amax * T**2 / 2`` of q3 from rest, 1.6e-5 m
at the default limits and 250 Hz)."""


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
    """Joint limits the firmware enforces on every setpoint (SI), and the control
    ``period`` [s] each setpoint stands for."""

    lo: np.ndarray
    hi: np.ndarray
    vmax: np.ndarray
    amax: np.ndarray
    period: float = 0.004

    @classmethod
    def from_config(cls, arm: ArmConfig, motion: MotionConfig) -> Limits:
        return cls(np.array(arm.joint_min), np.array(arm.joint_max),
                   np.array(motion.max_joint_velocity), np.array(motion.max_joint_acceleration),
                   1.0 / motion.control_rate_hz)

    def reach(self, periods: int = 1, velocity: np.ndarray | None = None) -> np.ndarray:
        """How far each joint can move in ``periods`` control periods ``T``: ``vmax * T``
        (the velocity limit); from a measured state moving at ``velocity``, no more than
        ``|velocity| * T + amax * T**2 / 2`` either (the acceleration limit)."""
        t = periods * self.period
        far = self.vmax * t
        if velocity is not None:
            far = np.minimum(far, np.abs(velocity) * t + 0.5 * self.amax * t * t)
        return far

    def step_violation(self, reference: np.ndarray, p: np.ndarray,
                       reach: np.ndarray) -> str | None:
        """``"step_q<i>=<step>><reach>"`` for the first joint whose step from
        ``reference`` to ``p`` exceeds ``reach`` by more than :data:`STEP_TOLERANCE`
        (a non-finite step counts as too large), else ``None``."""
        step = np.abs(np.asarray(p, dtype=float) - np.asarray(reference, dtype=float))
        bad = ~(step <= reach + STEP_TOLERANCE)
        if not bad.any():
            return None
        i = int(np.argmax(bad))
        return f"step_q{i + 1}={step[i]:.6g}>{reach[i]:.6g}"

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
        self.decoder = FrameDecoder()
        self.wire = FaultyPty(self.faults, self._on_bytes, self.decoder.reset)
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
        # replies by (seq, type, payload digest): only a true retransmission matches
        self._replies: collections.OrderedDict[tuple[int, int, bytes], bytes] = (
            collections.OrderedDict())
        self._seq: dict[int, int] = {}
        self._last_sp_seq: int | None = None
        self._last_sp: Setpoint | None = None
        self._latched: str | None = None  # link / stream fault, cleared by ENABLE
        self._sw_estop = False
        self._arm_fault: str | None = None
        self._gripper_fault: str | None = None
        self._last_host: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._requests: list[tuple[str, float]] = []
        self._t0 = time.monotonic()
        self._sim0 = sim_time() if sim_time else 0.0
        self._last_sync = self._t0
        self._applied_since_sync = False

    # ----- lifecycle ------------------------------------------------------------------

    def start(self) -> FirmwareEmulator:
        """Open the pseudo-terminal and start serving (returns self)."""
        self._t0 = time.monotonic()
        self._last_sync = self._t0
        self._sim0 = self._sim_time() if self._sim_time else 0.0
        self.wire.open()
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
        self.wire.close()

    def __enter__(self) -> FirmwareEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def alive(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def device_path(self) -> str:
        """The path the host opens (set by ``start()``)."""
        return self.wire.device_path

    # what the wire did (see ``FaultyPty``)
    wire_in = property(lambda self: self.wire.wire_in)
    wire_out = property(lambda self: self.wire.wire_out)
    stalls = property(lambda self: self.wire.stalls)
    unplugs = property(lambda self: self.wire.unplugs)
    tx_bytes = property(lambda self: self.wire.tx_bytes)
    tx_dropped = property(lambda self: self.wire.tx_dropped)
    rx_bytes = property(lambda self: self.wire.rx_bytes)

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
                if not self.wire.poll(wait):
                    self._stop.wait(wait)  # unplugged: nothing to read
                now = time.monotonic()
                self._handle_requests(now)
                if not self.wire.tick(now, now - self._t0):
                    self._watchdog(now)  # unplugged: the firmware still watches the host
                    continue
                self._watchdog(now)
                for name, period in periods.items():
                    if now >= due[name]:
                        due[name] = max(due[name] + period, now)
                        self._telemetry(name)
                self.wire.flush()
        except Exception:
            log.exception("firmware_crashed")
            raise

    def _emit(self, message: Message, seq: int | None = None) -> bytes:
        if seq is None:
            seq = self._seq.get(message.TYPE, 0)
            self._seq[message.TYPE] = (seq + 1) & 0xFFFF
        frame = encode_frame(message, seq)
        self.wire.send(frame)
        return frame

    # ----- requests from other threads -----------------------------------------------------------

    def _handle_requests(self, now: float) -> None:
        with self._lock:
            requests, self._requests = self._requests, []
        for kind, duration in requests:
            self._inject(kind, duration, now)

    def _inject(self, kind: str, duration: float, now: float) -> None:
        if kind != "release_estop":
            self.wire.inject(kind, duration, now)
            return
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
        key = (frame.seq, int(msg.TYPE), hashlib.blake2b(msg.pack(), digest_size=8).digest())
        cached = self._replies.get(key)
        if cached is not None and not isinstance(msg, Hello):
            self.wire.send(cached)  # a retransmission: reply again, do not execute again
            return
        reply = self._execute(frame.seq, msg)
        # a fresh state before the reply: when the host sees the reply, its cache is current
        # (a SIM_STEP sends the samples it was asked for itself)
        if not isinstance(msg, SimStep):
            self._telemetry("gripper" if type(msg).__name__.startswith("Gripper") else "joint")
        encoded = self._emit(reply)
        self._replies[key] = encoded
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
            self._restart_stream()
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
            "Stop": self._stop_arm,
            "GripperOpen": g.open if g is not None else no_gripper,
            "GripperClose": g.close if g is not None else no_gripper,
            "GripperCut": g.cut if g is not None else no_gripper,
            "GripperStore": g.store if g is not None else no_gripper,
            "GripperUnload": g.unload if g is not None else no_gripper,
            "EStop": self._estop,
        }

    def _enable(self) -> None:
        self.arm.enable()
        self._enabled_hint = True
        if self._latched is not None:
            self._record(FaultSource.LINK, self._latched, active=False)
            self._latched = None
        self._restart_stream()

    def _disable(self) -> None:
        self.arm.disable()
        self._enabled_hint = False

    def _home(self) -> None:
        if self._latched is not None:
            raise DeviceFault(f"fault '{self._latched}' latched (ENABLE to clear)")
        self.arm.home()
        self._restart_stream()

    def _stop_arm(self) -> None:
        self.arm.stop()
        self._restart_stream()

    def _restart_stream(self) -> None:
        """A new setpoint stream: no expected sequence number, and the next setpoint's
        step is checked against the measured state (ENABLE, HOME, STOP, HELLO)."""
        self._last_sp_seq = None
        self._last_sp = None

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
        last = self._last_sp_seq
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
        reason = self._step_violation(sp, gap + 1)
        if reason is not None:
            self._refuse(sp, reason, "setpoint_step_too_large")
            return
        prev = self._last_sp
        if gap and prev is not None:
            for k in range(1, gap + 1):
                s = k / (gap + 1)
                self._apply(_lerp(prev, sp, s))
                self.setpoints_filled += 1
        self._apply(sp)

    def _step_violation(self, sp: Setpoint, periods: int) -> str | None:
        """Why ``sp``, ``periods`` control periods after the last applied setpoint, steps
        further than the limits allow (``Limits.reach``), or ``None``. The first setpoint
        of a stream is compared with the measured state instead."""
        if self.limits is None:
            return None
        p = np.array(sp.position, dtype=float)
        if self._last_sp is not None:
            return self.limits.step_violation(np.array(self._last_sp.position), p,
                                              self.limits.reach(periods))
        measured = self._measured()
        if measured is None:
            return None
        q, qd = measured
        return self.limits.step_violation(q, p, self.limits.reach(periods, qd))

    def _measured(self) -> tuple[np.ndarray, np.ndarray] | None:
        """The arm's position and velocity: in lockstep the latest sample (what the host
        read), else a fresh read; ``None`` if there is none."""
        if self.lockstep:
            last = self._last_joint
            if last is None:
                return None
            return np.array(last.position, dtype=float), np.array(last.velocity, dtype=float)
        try:
            state = self.arm.read_state()
        except HardwareError:
            return None
        return np.asarray(state.position, dtype=float), np.asarray(state.velocity, dtype=float)

    def _refuse(self, sp: Setpoint, reason: str, fault: str) -> None:
        self.violations.append((self.now(), reason, sp))
        self.setpoints_refused += 1
        log.info("setpoint_refused", reason=reason)
        self._latch(fault)

    def _apply(self, sp: Setpoint) -> None:
        p, v, a = (np.array(x, dtype=float) for x in (sp.position, sp.velocity, sp.acceleration))
        if self.limits is not None:
            reason = self.limits.violation(p, v, a)
            if reason is not None:
                self._refuse(sp, reason, "setpoint_out_of_limits")
                return
        try:
            self.arm.send_setpoint(p, v, a)
        except HardwareError as exc:
            self.setpoints_refused += 1
            log.debug("setpoint_refused", reason=str(exc))
            return
        self.setpoints_applied += 1
        self._applied_since_sync = True
        self._last_sp = sp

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
            float(r.finger_opening),
            (STATE_BERRY if r.berry_present else 0)
            | min(int(r.stored), STATE_STORED_MAX) << STATE_STORED_SHIFT,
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
