"""Helpers shared by the serial-link and serial-driver tests."""

from __future__ import annotations

import time
from collections.abc import Callable

from harvester.hardware import HardwareError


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
