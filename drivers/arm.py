"""The real arm driver: a :class:`harvester.hardware.Arm` over a :class:`SerialLink`.

Commands (enable, disable, home, stop, e-stop) are acknowledged requests; setpoints are
streamed without acknowledgement. The driver refuses (:class:`SetpointRefused`, a
``HardwareError``) any setpoint that is not finite or lies outside the configured joint,
velocity or acceleration limits *before* it is encoded, and rounds what it sends to float32
towards the inside of the limits, so nothing outside the limits ever reaches the firmware.
``read_state`` returns the latest JOINT_STATE telemetry; it raises
:class:`~drivers.link.LinkTimeout` when that is older than ``telemetry_timeout`` and
:class:`~harvester.hardware.DeviceFault` when it is not finite (no working device sends
NaN or infinity: the controller goes to its fault state, as for any ``HardwareError``).
"""

from __future__ import annotations

import time

import numpy as np

from drivers.link import LinkClosed, LinkTimeout, SerialLink
from drivers.protocol import (
    Disable,
    Enable,
    EStop,
    Home,
    JointStateMsg,
    Setpoint,
    Stop,
    non_finite,
)
from harvester.config import ArmConfig, MotionConfig
from harvester.hardware import DeviceFault, EmergencyStop, HardwareError, JointState
from harvester.logs import get_logger

log = get_logger(__name__)

JOINT_NAMES = ("q1", "q2", "q3")
JOINT_UNITS = ("rad", "rad", "m")


class SetpointRefused(HardwareError):
    """The driver refused a setpoint (wrong shape, not finite, outside the limits) and sent
    nothing; the message names the joint, the value and the limit. A ``HardwareError``, so
    the executor's stop path handles it like any other broken stream."""


def _inward_f32(x: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """``x`` rounded to float32, stepped one ulp inwards where rounding left ``[lo, hi]``."""
    f = x.astype(np.float32)
    f = np.where(f.astype(np.float64) > hi, np.nextafter(f, np.float32(-np.inf)), f)
    f = np.where(f.astype(np.float64) < lo, np.nextafter(f, np.float32(np.inf)), f)
    return f.astype(np.float64)


class SerialArm:
    """The arm's motor controller over the serial link (an ``Arm``)."""

    def __init__(
        self,
        link: SerialLink,
        arm: ArmConfig | None = None,
        motion: MotionConfig | None = None,
        telemetry_timeout: float = 0.1,
        command_timeout: float = 1.0,
        home_timeout: float = 60.0,
        stop_timeout: float = 10.0,
    ) -> None:
        self.link = link
        self.config = arm or ArmConfig()
        self.motion = motion or MotionConfig()
        self.lo = np.array(self.config.joint_min, dtype=float)
        self.hi = np.array(self.config.joint_max, dtype=float)
        self.vmax = np.array(self.motion.max_joint_velocity, dtype=float)
        self.amax = np.array(self.motion.max_joint_acceleration, dtype=float)
        self.telemetry_timeout = telemetry_timeout
        self.command_timeout = command_timeout
        self.home_timeout = home_timeout
        self.stop_timeout = stop_timeout
        self.setpoints_sent = 0

    # ----- Arm protocol ---------------------------------------------------------------

    def enable(self) -> None:
        """Power the drives and hold; also clears a latched drive or link fault."""
        self.link.request(Enable(), timeout=self.command_timeout)

    def disable(self) -> None:
        self.link.request(Disable(), timeout=self.command_timeout)

    def home(self) -> None:
        """Home; blocks until the device reports it done (at most ``home_timeout`` s)."""
        self.link.request(Home(), timeout=self.home_timeout)

    def stop(self) -> None:
        """Decelerate to rest within the limits; blocks until the device is at rest."""
        self.link.request(Stop(), timeout=self.stop_timeout)

    def estop(self) -> None:
        """Engage the device's software emergency stop."""
        self.link.request(EStop(), timeout=self.command_timeout)

    def read_state(self) -> JointState:
        """The latest joint state; ``timestamp`` is the host receive time (monotonic).

        Raises ``LinkClosed`` while disconnected, ``LinkTimeout`` when no telemetry
        arrived for ``telemetry_timeout`` seconds, and ``DeviceFault`` naming the joint
        when the position or velocity telemetry is not finite.
        """
        if not self.link.connected:
            raise LinkClosed(f"arm: serial link to {self.link.url!r} is disconnected")
        item = self.link.latest(JointStateMsg)
        if item is None:
            raise LinkTimeout("arm: no joint state received yet")
        msg, received = item
        age = self.link.clock() - received
        if age > self.telemetry_timeout:
            raise LinkTimeout(
                f"arm: joint state is {age:.3f} s old (limit {self.telemetry_timeout} s)"
            )
        position = np.array(msg.position, dtype=float)
        velocity = np.array(msg.velocity, dtype=float)
        bad = non_finite([("position", position, JOINT_NAMES),
                          ("velocity", velocity, JOINT_NAMES)])
        if bad is not None:
            raise DeviceFault(f"arm: non-finite joint telemetry: {bad}")
        return JointState(
            position=position,
            velocity=velocity,
            timestamp=received, enabled=msg.enabled, homed=msg.homed,
            fault=msg.fault or None, estop=msg.estop,
        )

    def send_setpoint(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> None:
        """Check one setpoint against the limits and stream it.

        Raises :class:`SetpointRefused` naming the joint, value and limit for a setpoint
        that is not finite or outside the limits (nothing is sent), ``EmergencyStop`` /
        ``DeviceFault`` when the latest telemetry shows them, ``LinkClosed`` when
        disconnected.
        """
        p, v, a = self.check_setpoint(position, velocity, acceleration)
        item = self.link.latest(JointStateMsg)
        if item is not None:
            msg = item[0]
            if msg.estop:
                raise EmergencyStop("arm: emergency stop engaged")
            if msg.fault:
                raise DeviceFault(f"arm: device fault '{msg.fault}' (enable() to reset)")
        self.link.send(Setpoint.of(p, v, a))
        self.setpoints_sent += 1

    # ----- limits ---------------------------------------------------------------------

    def check_setpoint(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The setpoint as float32-exact arrays inside the limits, or
        :class:`SetpointRefused`."""
        arrays = []
        for name, value in (("position", position), ("velocity", velocity),
                            ("acceleration", acceleration)):
            arr = np.asarray(value, dtype=float)
            if arr.shape != (3,):
                raise SetpointRefused(f"setpoint {name} must have shape (3,), got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise SetpointRefused(f"setpoint {name} is not finite: {arr.tolist()}")
            arrays.append(arr)
        p, v, a = arrays
        for i in range(3):
            n, u = JOINT_NAMES[i], JOINT_UNITS[i]
            if not self.lo[i] <= p[i] <= self.hi[i]:
                raise SetpointRefused(
                    f"setpoint position {n} = {p[i]:.6g} {u} is outside the joint limits "
                    f"[{self.lo[i]:g}, {self.hi[i]:g}] {u}"
                )
            if abs(v[i]) > self.vmax[i]:
                raise SetpointRefused(
                    f"setpoint velocity {n} = {v[i]:.6g} {u}/s exceeds the limit "
                    f"{self.vmax[i]:g} {u}/s"
                )
            if abs(a[i]) > self.amax[i]:
                raise SetpointRefused(
                    f"setpoint acceleration {n} = {a[i]:.6g} {u}/s^2 exceeds the limit "
                    f"{self.amax[i]:g} {u}/s^2"
                )
        return (_inward_f32(p, self.lo, self.hi), _inward_f32(v, -self.vmax, self.vmax),
                _inward_f32(a, -self.amax, self.amax))

    def wait_state(self, timeout: float = 1.0) -> JointState:
        """Block until a fresh joint state is available (after connecting or a reconnect)."""
        deadline = self.link.clock() + timeout
        while True:
            try:
                return self.read_state()
            except (LinkTimeout, LinkClosed):
                if self.link.clock() >= deadline:
                    raise
                time.sleep(0.005)
