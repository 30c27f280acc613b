"""Test doubles: a fake clock and a recording fake arm (no real sleeping, no hardware)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from harvester.hardware import EmergencyStop, HardwareError, JointState


class FakeClock:
    """A monotonic clock that only moves when told to (``sleep`` advances it)."""

    def __init__(self, start: float = 100.0) -> None:
        self.now = start
        self.sleeps: list[float] = []

    def __call__(self) -> float:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps.append(seconds)
        self.now += max(0.0, seconds)

    def advance(self, seconds: float) -> None:
        self.now += seconds


@dataclass
class Setpoint:
    time: float
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray


@dataclass
class RecordingArm:
    """An ``Arm`` that follows every setpoint perfectly and records it.

    ``fault_after`` / ``estop_after``: once that many setpoints were sent, ``read_state``
    reports the fault / e-stop. ``send_cost``: clock time each ``send_setpoint`` takes
    (``slow_cycles`` maps setpoint indices to a different cost). ``fail_after``: that
    setpoint raises ``HardwareError``.
    """

    position: np.ndarray
    clock: FakeClock
    fault_after: int | None = None
    fault: str = "overcurrent_joint2"
    estop_after: int | None = None
    send_cost: float = 0.0
    slow_cycles: dict[int, float] = field(default_factory=dict)
    fail_after: int | None = None
    enabled: bool = True
    setpoints: list[Setpoint] = field(default_factory=list)
    stop_calls: int = 0
    reads: int = 0

    def __post_init__(self) -> None:
        self.position = np.array(self.position, dtype=float)
        self.velocity = np.zeros(3)

    # Arm protocol -------------------------------------------------------------
    def enable(self) -> None:
        self.enabled = True

    def disable(self) -> None:
        self.enabled = False

    def home(self) -> None:
        pass

    def read_state(self) -> JointState:
        self.reads += 1
        n = len(self.setpoints)
        fault = self.fault if self.fault_after is not None and n >= self.fault_after else None
        estop = self.estop_after is not None and n >= self.estop_after
        return JointState(
            position=self.position.copy(),
            velocity=self.velocity.copy(),
            timestamp=self.clock(),
            enabled=self.enabled and not estop,
            homed=True,
            fault=fault,
            estop=estop,
        )

    def send_setpoint(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> None:
        n = len(self.setpoints)
        if self.estop_after is not None and n >= self.estop_after:
            raise EmergencyStop("drives are powered off")
        if self.fail_after is not None and n >= self.fail_after:
            raise HardwareError("serial link lost")
        self.clock.advance(self.slow_cycles.get(n, self.send_cost))
        p = np.array(position, dtype=float)
        v = np.array(velocity, dtype=float)
        a = np.array(acceleration, dtype=float)
        self.setpoints.append(Setpoint(self.clock(), p, v, a))
        self.position = p
        self.velocity = v

    def stop(self) -> None:
        self.stop_calls += 1

    # helpers --------------------------------------------------------------------
    def positions(self) -> np.ndarray:
        return np.array([s.position for s in self.setpoints])

    def velocities(self) -> np.ndarray:
        return np.array([s.velocity for s in self.setpoints])

    def accelerations(self) -> np.ndarray:
        return np.array([s.acceleration for s in self.setpoints])


def pick_path(target: tuple[float, float, float] = (0.05, 0.40, 0.30)) -> np.ndarray:
    """A realistic separation path (arm frame, m) around ``target``: approach from below
    (densified, collinear), 7-point zig-zag bottom push, upward zig-zag through two layers,
    drag and push-back, retreat down 150 mm."""
    c = np.asarray(target, dtype=float)
    z4 = c[2] - 0.05
    d = np.array([0.05, -0.02])
    d = 0.05 * d / np.linalg.norm(d)
    perp = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    entry = c[:2] - d
    pts = [np.array([*entry, z4 - dz]) for dz in (0.15, 0.10, 0.05, 0.0)]
    for i in range(1, 8):
        sign = 1.0 if i % 2 else -1.0
        pts.append(np.array([*(entry + d * i / 8 + sign * 0.030 * perp), z4]))
    pts.append(np.array([c[0], c[1], z4]))
    z = z4 + 0.02
    pts.append(np.array([c[0], c[1], z]))
    for _layer in range(2):
        for i in range(1, 6):
            sign = 1.0 if i % 2 else -1.0
            pts.append(np.array([c[0] + sign * 0.005, c[1], z + 0.015 * i / 6]))
        z += 0.015
        pts.append(np.array([c[0], c[1], z]))
    drag = 0.05 * np.array([1.0, -1.0]) / np.sqrt(2.0)
    pts.append(np.array([c[0] + drag[0], c[1] + drag[1], z + 0.010]))
    pts.append(np.array([c[0], c[1], z + 0.020]))
    pts.append(np.array([c[0], c[1], z + 0.020 - 0.150]))
    return np.array(pts)
