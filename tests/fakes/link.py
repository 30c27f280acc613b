"""Helpers shared by the serial-link, serial-driver, emulator and HIL tests."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

import numpy as np

from drivers.arm import SerialArm
from drivers.link import LinkConfig, SerialLink
from harvester.config import ArmConfig, MotionConfig
from harvester.hardware import HardwareError
from sim_drivers.firmware import FirmwareEmulator, IdealArm, Limits, WireFaults

#: The default arm and motion configuration, and the emulator limits they give.
ARM = ArmConfig()
MOTION = MotionConfig()
LIMITS = Limits.from_config(ARM, MOTION)
ZERO = np.zeros(3)


def wait_for(predicate: Callable[[], bool], timeout: float = 3.0) -> bool:
    """Poll ``predicate`` (a ``HardwareError`` counts as not yet) for up to ``timeout`` s."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            if predicate():
                return True
        except HardwareError:
            pass
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.005)


@contextmanager
def lossy_serial_arm(
    ideal: IdealArm, drop_rate: float, seed: int
) -> Iterator[tuple[FirmwareEmulator, SerialArm]]:
    """The emulator of ``ideal``, whose wire drops ``drop_rate`` of the frames (seeded), and
    a ``SerialArm`` on it, enabled and homed, over a link that retransmits quickly."""
    faults = WireFaults(drop_rate=drop_rate, seed=seed)
    cfg = LinkConfig(retry_interval=0.02, max_retries=10)
    with (
        FirmwareEmulator(ideal, limits=LIMITS, faults=faults) as emu,
        SerialLink(emu.device_path, cfg) as lnk,
    ):
        arm = SerialArm(lnk, ARM, MOTION)
        arm.enable()
        arm.home()
        yield emu, arm
