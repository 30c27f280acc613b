"""Ground truth for scoring an attempt: what is in the gripper, what was cut, what was hit
and how hard, where every berry is (arm frame, SI)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim_drivers.gripper import SimGripper
from sim_drivers.physics import HitRecord, World

DAMAGE_FORCE = 2.0
"""N: peak gripper contact force above which a berry counts as damaged (quasi-static
bruising of ripe strawberries starts at a few newtons)."""


@dataclass(frozen=True)
class Hit:
    """Gripper contact with one berry: peak normal force [N], impulse [N s], episodes."""

    berry_id: int
    peak_force: float
    impulse: float
    episodes: int


class GroundTruth:
    """Read-only views on the simulation for tests and scoring."""

    def __init__(self, world: World, gripper: SimGripper) -> None:
        self.world = world
        self.gripper = gripper

    def berry_positions(self) -> dict[int, np.ndarray]:
        """Centre of every berry and flower [m], by id."""
        return self.world.berry_positions()

    def inside_gripper(self) -> list[int]:
        """Ids of the berries/flowers whose centre is inside the cup (above the palm,
        within the finger circle, below the closed fingertips)."""
        return self.gripper.inside_cup()

    def cut(self) -> list[int]:
        """Ids of everything cut off so far (in the order cut)."""
        return [bid for _, ids in self.gripper.cut_log for bid in ids]

    def hits(self) -> dict[int, Hit]:
        """Gripper contacts per berry since the start."""
        return {bid: _hit(bid, rec) for bid, rec in self.world.contacts.hits.items()}

    def damaged(self, target: int | None = None, threshold: float = DAMAGE_FORCE) -> list[int]:
        """Non-target berries hit harder than ``threshold`` newtons."""
        return sorted(bid for bid, h in self.hits().items()
                      if bid != target and h.peak_force > threshold)

    def reset_hits(self) -> None:
        """Start a fresh contact log (e.g. per attempt)."""
        self.world.contacts.hits.clear()


def _hit(bid: int, rec: HitRecord) -> Hit:
    return Hit(bid, rec.peak_force, rec.impulse, rec.episodes)
