"""The real gripper driver: a :class:`harvester.hardware.Gripper` over a
:class:`SerialLink`. ``open`` / ``close`` / ``cut`` / ``store`` / ``unload`` are
acknowledged commands (they return once the controller has started the motion); ``read``
returns the latest GRIPPER_STATE (its ``stored`` from the flags' bits 4-7), and raises
:class:`~harvester.hardware.DeviceFault` when any of its numbers (IR readings, berry
offset, finger opening) is not finite, as the arm driver does for joint telemetry."""

from __future__ import annotations

import time

import numpy as np

from drivers.link import LinkClosed, LinkTimeout, SerialLink
from drivers.protocol import (
    CUTTER_NAMES,
    STATE_BERRY,
    GripperClose,
    GripperCut,
    GripperOpen,
    GripperStateMsg,
    GripperStore,
    GripperUnload,
    non_finite,
)
from harvester.config import GripperConfig
from harvester.hardware import CutterState, DeviceFault, GripperReading


class SerialGripper:
    """The gripper's controller over the serial link (a ``Gripper``)."""

    def __init__(
        self,
        link: SerialLink,
        config: GripperConfig | None = None,
        telemetry_timeout: float = 0.2,
        command_timeout: float = 1.0,
    ) -> None:
        self.link = link
        self.config = config or GripperConfig()
        self.telemetry_timeout = telemetry_timeout
        self.command_timeout = command_timeout

    def open(self) -> None:
        self.link.request(GripperOpen(), timeout=self.command_timeout)

    def close(self, opening: float = 0.0) -> None:
        self.link.request(GripperClose(min(1.0, max(0.0, opening))), timeout=self.command_timeout)

    def cut(self) -> None:
        self.link.request(GripperCut(), timeout=self.command_timeout)

    def store(self) -> None:
        self.link.request(GripperStore(), timeout=self.command_timeout)

    def unload(self) -> None:
        self.link.request(GripperUnload(), timeout=self.command_timeout)

    def read(self) -> GripperReading:
        """The latest reading; ``timestamp`` is the host receive time (monotonic).

        Raises ``LinkClosed`` while disconnected, ``LinkTimeout`` when the latest reading
        is older than ``telemetry_timeout`` seconds, ``DeviceFault`` naming the field when
        a number in it is not finite (checked whether or not a berry is present).
        """
        if not self.link.connected:
            raise LinkClosed(f"gripper: serial link to {self.link.url!r} is disconnected")
        item = self.link.latest(GripperStateMsg)
        if item is None:
            raise LinkTimeout("gripper: no sensor reading received yet")
        msg, received = item
        age = self.link.clock() - received
        if age > self.telemetry_timeout:
            raise LinkTimeout(
                f"gripper: sensor reading is {age:.3f} s old (limit {self.telemetry_timeout} s)"
            )
        ir = np.array(msg.ir, dtype=float)
        offset = np.array(msg.berry_offset, dtype=float)
        opening = float(msg.finger_opening)
        bad = non_finite([("ir", ir, ("1", "2", "3")), ("berry_offset", offset, ("x", "y")),
                          ("finger_opening", opening, ())])
        if bad is not None:
            raise DeviceFault(f"gripper: non-finite telemetry: {bad}")
        present = bool(msg.flags & STATE_BERRY)
        return GripperReading(
            ir=ir,
            berry_present=present,
            berry_offset=offset if present else np.zeros(2),
            finger_opening=opening,
            cutter=CutterState(CUTTER_NAMES[msg.cutter]),
            timestamp=received,
            fault=msg.fault or None,
            stored=msg.stored,
        )

    def wait_reading(self, timeout: float = 1.0) -> GripperReading:
        """Block until a fresh reading is available (after connecting or a reconnect)."""
        deadline = self.link.clock() + timeout
        while True:
            try:
                return self.read()
            except (LinkTimeout, LinkClosed):
                if self.link.clock() >= deadline:
                    raise
                time.sleep(0.005)

