"""Ideal devices: an ``Arm`` and a ``Gripper`` that exercise the wire protocol without the
physics simulator (the serial and link tests, the serial benchmark, ``harvester sim
firmware --ideal``)."""

from __future__ import annotations

import time

import numpy as np

from harvester.hardware import (
    CutterState,
    EmergencyStop,
    GripperReading,
    HardwareError,
    JointState,
)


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
        self.stored = 0

    def open(self) -> None:
        self.commands.append("open")
        self._target = 1.0

    def close(self, opening: float = 0.0) -> None:
        self.commands.append("close")
        self._target = min(1.0, max(0.0, float(opening)))

    def cut(self) -> None:
        self.commands.append("cut")
        self._cut_end = time.monotonic() + self.cut_time

    def store(self) -> None:
        """The berry in the cup (``berry_present``) goes into the store at once."""
        self.commands.append("store")
        if self.berry_present:
            self.berry_present = False
            self.stored += 1

    def unload(self) -> None:
        self.commands.append("unload")
        self.stored = 0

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
                              self.fault, self.stored)
