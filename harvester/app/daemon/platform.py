"""The mobile platform that carries the robot along the table, as the daemon sees it.

The daemon harvests one plant section, parks the arm, asks the platform for the next
section and waits until the platform reports that it has arrived there. A platform is a
small Protocol (``harvester.hardware.Platform``); a backend declares its own (the
simulated one, ``sim_drivers.platform``, gives the next seeded scene).
Until a real platform driver exists, :class:`OperatorPlatform` lets the operator say
"moved" through the daemon's control socket (command ``next``).
"""

from __future__ import annotations

import threading

from harvester.hardware import Platform, Section

__all__ = ["OperatorPlatform", "Platform", "Section"]


class OperatorPlatform:
    """A platform moved by hand: each section after the first starts when
    :meth:`arrived` is called (the control socket's ``next``)."""

    def __init__(self, sections: int | None = None) -> None:
        self.sections = sections
        self._index = 0
        self._arrived = threading.Event()

    def arrived(self) -> None:
        self._arrived.set()

    @property
    def waiting(self) -> bool:
        return self._index > 0 and not self._arrived.is_set()

    def next_section(self, stop: threading.Event) -> Section | None:
        if self.sections is not None and self._index >= self.sections:
            return None
        if self._index > 0:
            while not self._arrived.wait(0.2):
                if stop.is_set():
                    return None
            self._arrived.clear()
        if stop.is_set():
            return None
        section = Section(self._index, f"section {self._index}")
        self._index += 1
        return section

    def close(self) -> None:
        pass
