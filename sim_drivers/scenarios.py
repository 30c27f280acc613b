"""Hand-built scenes for scenario tests and for trying one situation at a time.

Each scenario is a small plant section in front of the table: a target ripe berry near the
middle of the arm's workspace and, depending on the scenario, obstacles placed where the
paper's separation stages act on them (below, beside or above the target). Every object
hangs on its own truss from a node straight above it, so the layout is exactly what is
written here; physics then lets the plant settle, like any generated scene.

    harvester run --scenario obstacle_above --policy paper

Names: see :data:`SCENARIOS`. Positions are arm-frame metres (DESIGN.md sec. 3).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from sim_drivers.params import BenchLayout, PhysicsParams
from sim_drivers.scene import FIRST_OBJECT_ID, Berry, Scene, Truss, berry_mass

#: Where the target of every scenario hangs: its centre, and its size.
TARGET_CENTRE = (0.0, 0.42, 0.36)
TARGET_DIAMETER = 0.034
TARGET_LENGTH = 0.040


@dataclass(frozen=True)
class Hanging:
    """One berry (or flower) hanging straight down from its own node.

    ``centre`` is where its body's centre hangs at rest (before settling), ``peduncle``
    the node-to-calyx length."""

    kind: str
    centre: tuple[float, float, float]
    diameter: float
    length: float
    peduncle: float = 0.10


def build(objects: list[Hanging], bench: BenchLayout | None = None,
          physics: PhysicsParams | None = None, name: str = "scenario") -> Scene:
    """A scene of independent hanging objects (each on a truss of its own)."""
    bench = bench or BenchLayout()
    physics = physics or PhysicsParams()
    trusses: list[Truss] = []
    berries: list[Berry] = []
    next_id = FIRST_OBJECT_ID
    top = bench.table_top_z + 0.01
    for obj in objects:
        x, y, zc = obj.centre
        calyx_z = zc + obj.length / 2.0
        node = (x, y, calyx_z + obj.peduncle)
        start = (x, bench.lip_y - 0.09, top)
        mid = (x, (start[1] + y) / 2.0, (top + node[2]) / 2.0)
        truss_id, berry_id = next_id, next_id + 1
        next_id += 2
        trusses.append(Truss(
            id=truss_id, plant=0,
            support=((x, bench.crown_y, bench.table_top_z + 0.02),
                     (x, bench.lip_y, bench.table_top_z + 0.008), start),
            points=(start, mid, node),
        ))
        calyx = (x, y, calyx_z)
        half = (x, y, (node[2] + calyx_z) / 2.0)
        mass = physics.flower_mass if obj.kind == "flower" else berry_mass(
            obj.diameter, obj.length, physics)
        berries.append(Berry(
            id=berry_id, kind=obj.kind, truss=truss_id, truss_point=2,
            peduncle=(node, half, calyx), diameter=obj.diameter, length=obj.length, mass=mass,
        ))
    return Scene(seed=0, cultivar=name, bench=bench, trusses=tuple(trusses),
                 berries=tuple(berries), leaves=())


def _target() -> Hanging:
    return Hanging("ripe", TARGET_CENTRE, TARGET_DIAMETER, TARGET_LENGTH)


def _offset(dx: float, dy: float, dz: float) -> tuple[float, float, float]:
    x, y, z = TARGET_CENTRE
    return (x + dx, y + dy, z + dz)


def isolated() -> list[Hanging]:
    """One ripe berry, nothing within reach of the gripper: straight moves only."""
    return [_target()]


def obstacle_below() -> list[Hanging]:
    """A green berry hanging below the target, to its right (layer 4, block ``R_C``): the
    paper's single push sweeps it aside before the gripper rises."""
    return [_target(), Hanging("green", _offset(0.030, 0.0, -0.040), 0.024, 0.028, 0.10)]


def obstacle_above() -> list[Hanging]:
    """A green berry hanging just above the target, slightly to its left (layer 1, central
    block occupied): the paper drags the target away and pushes back."""
    return [_target(), Hanging("green", _offset(-0.008, 0.004, 0.038), 0.024, 0.028, 0.05)]


def two_ripe() -> list[Hanging]:
    """Two ripe berries far enough apart to be picked one after the other."""
    return [_target(), Hanging("ripe", _offset(0.15, 0.0, 0.01), 0.032, 0.038)]


SCENARIOS: dict[str, Callable[[], list[Hanging]]] = {
    "isolated": isolated,
    "obstacle_below": obstacle_below,
    "obstacle_above": obstacle_above,
    "two_ripe": two_ripe,
}


def scenario(name: str, bench: BenchLayout | None = None,
             physics: PhysicsParams | None = None) -> Scene:
    """The scene of the scenario called ``name``; a ``ValueError`` lists the known ones."""
    try:
        objects = SCENARIOS[name]()
    except KeyError:
        known = ", ".join(sorted(SCENARIOS))
        raise ValueError(f"unknown scenario {name!r} (known: {known})") from None
    return build(objects, bench, physics, name=name)
