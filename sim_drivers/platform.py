"""The simulated platform: each section of the row is a new seeded scene.

Section ``i`` is scene ``first_seed + i`` of the cultivar; moving between sections takes
``travel_s`` seconds of wall-clock time (0: at once). ``sections`` bounds the row
(``None``: endless).
"""

from __future__ import annotations

import threading

from harvester.hardware import Section


class SimulatedPlatform:
    def __init__(
        self,
        first_seed: int = 1,
        cultivar: str = "murano",
        sections: int | None = None,
        travel_s: float = 0.0,
    ) -> None:
        self.first_seed = first_seed
        self.cultivar = cultivar
        self.sections = sections
        self.travel_s = travel_s
        self._index = 0

    def next_section(self, stop: threading.Event) -> Section | None:
        if self.sections is not None and self._index >= self.sections:
            return None
        if self._index > 0 and self.travel_s > 0 and stop.wait(self.travel_s):
            return None
        if stop.is_set():
            return None
        seed = self.first_seed + self._index
        section = Section(
            self._index,
            f"{self.cultivar} scene {seed}",
            {"seed": seed, "cultivar": self.cultivar},
        )
        self._index += 1
        return section

    def close(self) -> None:
        pass
