"""Fault injection for the simulated devices.

A :class:`FaultPlan` is shared by the simulated arm, gripper and camera of one
:class:`~sim_drivers.robot.SimRobot`; tests change it at any time and the devices show the
fault through their Protocols only:

* ``ir_stuck``: IR sensor index -> the value it is stuck at; ``ir_noise``: extra standard
  deviation on every IR reading;
* ``drop_frames``: that many next captures raise ``HardwareError`` (frame timeout);
  ``drop_rate``: probability that any capture is dropped;
* ``camera_delay`` / ``gripper_delay``: extra seconds of simulated time a capture takes /
  before a gripper command starts;
* ``arm_fault``: a drive fault reason injected on the next arm call (``read_state`` shows
  it, ``send_setpoint`` raises ``DeviceFault``); ``arm_fault_at``: the same at a given
  simulated time;
* ``cutter_jam``: the next cut ends ``JAMMED`` without cutting; ``gripper_fault``: a fault
  reason reported in every reading.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvester.hardware import HardwareError


@dataclass
class FaultPlan:
    """Mutable fault settings (all off by default)."""

    ir_stuck: dict[int, float] = field(default_factory=dict)
    ir_noise: float = 0.0
    drop_frames: int = 0
    drop_rate: float = 0.0
    camera_delay: float = 0.0
    gripper_delay: float = 0.0
    arm_fault: str | None = None
    arm_fault_at: float | None = None
    cutter_jam: bool = False
    gripper_fault: str | None = None
    seed: int = 0
    _rng: np.random.Generator = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(np.random.SeedSequence([self.seed, 0xFA17]))

    def before_capture(self, camera: Any) -> None:
        """Called by the camera before it renders; raises on a dropped frame."""
        if self.camera_delay > 0 and camera._on_capture is not None:
            camera._on_capture(self.camera_delay)
        if self.drop_frames > 0:
            self.drop_frames -= 1
            raise HardwareError("camera: frame dropped (timeout waiting for a frame)")
        if self.drop_rate > 0 and self._rng.random() < self.drop_rate:
            raise HardwareError("camera: frame dropped (timeout waiting for a frame)")

    def apply_ir(self, ir: np.ndarray) -> np.ndarray:
        """IR readings with the injected noise and stuck sensors."""
        out = ir.copy()
        if self.ir_noise > 0:
            out = out + self._rng.normal(0.0, self.ir_noise, out.shape)
        for i, v in self.ir_stuck.items():
            out[i] = v
        return np.clip(out, 0.0, 1.0)

    def arm_fault_now(self, t: float) -> str | None:
        """The arm fault due at simulated time ``t`` (consumed), if any."""
        if self.arm_fault is not None:
            reason, self.arm_fault = self.arm_fault, None
            return reason
        if self.arm_fault_at is not None and t >= self.arm_fault_at:
            self.arm_fault_at = None
            return "injected_fault"
        return None
