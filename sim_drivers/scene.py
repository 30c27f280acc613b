"""Seeded scenes: a plant section at a table edge, saved to and loaded from JSON.

A scene is plain data: the unloaded ("natural") geometry of every truss, peduncle, berry,
flower and leaf in the arm frame (metres). Physics (:mod:`sim_drivers.physics`) builds
its model from it and lets gravity settle the plant; the camera renders the settled poses.

Instance ids (the ground-truth label of every camera pixel) are fixed per scene:
``0`` nothing, ``1`` table, ``2`` irrigation tubes, ``3`` gripper, then every truss
(stem and peduncles), berry, flower and leaf has its own id from 100 up.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sim_drivers.params import BenchLayout, CultivarProfile, PhysicsParams, cultivar

ID_NONE = 0
ID_TABLE = 1
ID_TUBES = 2
ID_GRIPPER = 3
FIRST_OBJECT_ID = 100

BERRY_KINDS = ("ripe", "white", "green", "flower")
SCENE_FORMAT = 1

Vec3 = tuple[float, float, float]


def _vec(v: np.ndarray) -> Vec3:
    return (float(v[0]), float(v[1]), float(v[2]))


@dataclass(frozen=True)
class Berry:
    """A berry (or a flower) on its peduncle.

    ``peduncle`` is the polyline from the attachment point on the truss (``truss_point``
    index into :attr:`Truss.points`) to the calyx. The berry hangs along the direction of
    the last peduncle segment (its ``axis``); ``diameter`` is its equatorial diameter and
    ``length`` calyx to tip, metres; ``mass`` in kilograms.
    """

    id: int
    kind: str
    truss: int
    truss_point: int
    peduncle: tuple[Vec3, ...]
    diameter: float
    length: float
    mass: float

    @property
    def ripe(self) -> bool:
        return self.kind == "ripe"

    @property
    def is_flower(self) -> bool:
        return self.kind == "flower"

    @property
    def calyx(self) -> np.ndarray:
        return np.array(self.peduncle[-1])

    @property
    def axis(self) -> np.ndarray:
        """Unit vector from the calyx towards the tip (natural pose)."""
        d = np.array(self.peduncle[-1]) - np.array(self.peduncle[-2])
        return d / np.linalg.norm(d)

    @property
    def centre(self) -> np.ndarray:
        """Centre of the berry's body in its natural pose [m]."""
        return self.calyx + self.axis * (self.length / 2.0)


@dataclass(frozen=True)
class Truss:
    """A truss stem in its natural pose: ``support`` is its static base (crown, over the
    table lip, out to where it starts to hang, ending at ``points[0]``); ``points`` is the
    hanging, jointed part from ``points[0]`` (fixed) down through its branch nodes.
    """

    id: int
    plant: int
    support: tuple[Vec3, ...]
    points: tuple[Vec3, ...]


@dataclass(frozen=True)
class Leaf:
    """A trifoliate leaf: petiole from ``base`` to ``centre``, blade facing ``normal``;
    ``size`` is the leaflet length [m]."""

    id: int
    plant: int
    base: Vec3
    centre: Vec3
    normal: Vec3
    size: float


@dataclass(frozen=True)
class Scene:
    """A whole plant section at the table edge."""

    seed: int
    cultivar: str
    bench: BenchLayout
    trusses: tuple[Truss, ...]
    berries: tuple[Berry, ...]
    leaves: tuple[Leaf, ...]

    def berry(self, berry_id: int) -> Berry:
        for b in self.berries:
            if b.id == berry_id:
                return b
        raise KeyError(f"no berry with id {berry_id} in the scene")

    @property
    def ripe_berries(self) -> tuple[Berry, ...]:
        return tuple(b for b in self.berries if b.ripe)

    @property
    def object_count(self) -> int:
        """Movable objects (berries, flowers, leaves) in the scene."""
        return len(self.berries) + len(self.leaves)

    # ----- JSON -----------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        data = dataclasses.asdict(self)
        data["format"] = SCENE_FORMAT
        return data

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=1)

    def save(self, path: str | Path) -> Path:
        p = Path(path)
        p.write_text(self.to_json(), encoding="utf-8")
        return p

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Scene:
        if data.get("format") != SCENE_FORMAT:
            raise ValueError(f"unsupported scene format {data.get('format')!r}")
        bench = BenchLayout(
            **{
                k: (tuple(tuple(x) for x in v) if k == "tube_positions" else v)
                for k, v in data["bench"].items()
            }
        )
        trusses = tuple(
            Truss(
                id=t["id"], plant=t["plant"], support=tuple(tuple(p) for p in t["support"]),
                points=tuple(tuple(p) for p in t["points"]),
            )
            for t in data["trusses"]
        )
        berries = tuple(
            Berry(
                id=b["id"], kind=b["kind"], truss=b["truss"], truss_point=b["truss_point"],
                peduncle=tuple(tuple(p) for p in b["peduncle"]), diameter=b["diameter"],
                length=b["length"], mass=b["mass"],
            )
            for b in data["berries"]
        )
        leaves = tuple(
            Leaf(
                id=lf["id"], plant=lf["plant"], base=tuple(lf["base"]),
                centre=tuple(lf["centre"]), normal=tuple(lf["normal"]), size=lf["size"],
            )
            for lf in data["leaves"]
        )
        for b in berries:
            if b.kind not in BERRY_KINDS:
                raise ValueError(f"berry {b.id}: unknown kind {b.kind!r}")
        return cls(
            seed=data["seed"], cultivar=data["cultivar"], bench=bench, trusses=trusses,
            berries=berries, leaves=leaves,
        )

    @classmethod
    def from_json(cls, text: str) -> Scene:
        return cls.from_dict(json.loads(text))

    @classmethod
    def load(cls, path: str | Path) -> Scene:
        return cls.from_json(Path(path).read_text(encoding="utf-8"))


# --------------------------------------------------------------------------------------
# Generator
# --------------------------------------------------------------------------------------


def berry_mass(diameter: float, length: float, physics: PhysicsParams) -> float:
    """Mass of a conical berry [kg] from its size [m]."""
    volume = math.pi / 6.0 * diameter**2 * length * physics.berry_shape_factor
    return physics.berry_density * volume


class _Ids:
    def __init__(self) -> None:
        self.next = FIRST_OBJECT_ID

    def take(self) -> int:
        i = self.next
        self.next += 1
        return i


def _u(rng: np.random.Generator, lo_hi: tuple[float, float]) -> float:
    return float(rng.uniform(lo_hi[0], lo_hi[1]))


def _i(rng: np.random.Generator, lo_hi: tuple[int, int]) -> int:
    return int(rng.integers(lo_hi[0], lo_hi[1] + 1))


def _truss_points(
    rng: np.random.Generator, x: float, bench: BenchLayout, prof: CultivarProfile, nodes: int
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Natural stem: the static support (crown, lip, start of the hanging part) and the
    hanging polyline from there down to the first node, then on to further nodes."""
    crown = np.array([x, bench.crown_y, bench.table_top_z + 0.02])
    lip = np.array([x, bench.lip_y, bench.table_top_z + 0.008])
    start = np.array([x + rng.uniform(-0.02, 0.02), bench.lip_y - _u(rng, prof.overhang),
                      bench.table_top_z + rng.uniform(-0.01, 0.02)])
    node = start + np.array([rng.uniform(-0.04, 0.04), -rng.uniform(0.0, 0.03),
                             -_u(rng, prof.stem_drop)])
    ctrl = np.array([start[0], start[1] - 0.02, (start[2] + node[2]) / 2])
    pts = [start]
    for t in (1 / 3, 2 / 3, 1.0):
        pts.append((1 - t) ** 2 * start + 2 * (1 - t) * t * ctrl + t**2 * node)
    for _ in range(nodes - 1):
        step = np.array([rng.uniform(-0.02, 0.02), rng.uniform(-0.015, 0.015),
                         -rng.uniform(0.03, 0.05)])
        pts.append(pts[-1] + step)
    return [crown, lip, start], pts


def _peduncle(
    rng: np.random.Generator, start: np.ndarray, length: float, spread: float
) -> list[np.ndarray]:
    """Two-segment peduncle: out from the node at ``spread`` from vertical, then bending
    towards the vertical as the berry's weight pulls it (the physics model splits a long
    segment into shorter links: :func:`sim_drivers.physics.model.peduncle_links`)."""
    az = rng.uniform(0.0, 2.0 * math.pi)
    d1 = np.array([math.sin(spread) * math.cos(az), math.sin(spread) * math.sin(az),
                   -math.cos(spread)])
    d2 = d1 + np.array([0.0, 0.0, -0.8])
    d2 /= np.linalg.norm(d2)
    mid = start + d1 * (length * 0.5)
    return [start, mid, mid + d2 * (length * 0.5)]


def _fits(
    centre: np.ndarray, radius: float, placed: list[tuple[np.ndarray, float]],
    bench: BenchLayout, gap: float,
) -> bool:
    if centre[1] + radius > bench.table_face_y - 0.015:
        return False
    if centre[2] - radius < 0.20 or centre[2] + radius > bench.table_top_z - 0.02:
        return False
    return all(np.linalg.norm(centre - c) >= radius + r + gap for c, r in placed)


def _make_berry(
    rng: np.random.Generator, ids: _Ids, prof: CultivarProfile, physics: PhysicsParams,
    truss: int, points: list[np.ndarray], node_indices: list[int], kind: str,
    placed: list[tuple[np.ndarray, float]], bench: BenchLayout,
) -> Berry | None:
    if kind == "flower":
        diameter, length = rng.uniform(0.020, 0.030), 0.010
        mass = physics.flower_mass
    else:
        diameter = _u(rng, prof.ripe_diameter if kind == "ripe" else prof.unripe_diameter)
        length = diameter * _u(rng, prof.elongation)
        mass = berry_mass(diameter, length, physics)
    radius = max(diameter, length) / 2.0
    for _ in range(40):
        node = int(rng.choice(node_indices))
        ped_len = _u(rng, prof.peduncle_length)
        if kind == "flower":
            ped_len *= 0.8
        ped = _peduncle(rng, points[node], ped_len, _u(rng, prof.peduncle_spread))
        axis = (ped[-1] - ped[-2]) / np.linalg.norm(ped[-1] - ped[-2])
        centre = ped[-1] + axis * (length / 2.0)
        if _fits(centre, radius, placed, bench, prof.min_gap):
            placed.append((centre, radius))
            return Berry(
                id=ids.take(), kind=kind, truss=truss, truss_point=node,
                peduncle=tuple(_vec(p) for p in ped), diameter=float(diameter),
                length=float(length), mass=float(mass),
            )
    return None


def _leaf(
    rng: np.random.Generator, ids: _Ids, plant: int, x: float, bench: BenchLayout
) -> Leaf:
    base = np.array([x + rng.uniform(-0.02, 0.02), bench.crown_y, bench.table_top_z + 0.03])
    size = rng.uniform(0.055, 0.085)
    if rng.random() < 0.45:  # drooping over the edge, in front of the table face
        centre = np.array([x + rng.uniform(-0.10, 0.10),
                           bench.table_face_y - rng.uniform(0.03, 0.08),
                           bench.table_top_z - rng.uniform(0.0, 0.08)])
        normal = np.array([rng.uniform(-0.3, 0.3), -1.0, rng.uniform(-0.2, 0.6)])
    else:  # standing up over the table top
        centre = np.array([x + rng.uniform(-0.12, 0.12), bench.crown_y + rng.uniform(-0.06, 0.08),
                           bench.table_top_z + rng.uniform(0.08, 0.18)])
        normal = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.8, 0.2), 1.0])
    normal /= np.linalg.norm(normal)
    return Leaf(id=ids.take(), plant=plant, base=_vec(base), centre=_vec(centre),
                normal=_vec(normal), size=float(size))


def generate_scene(
    seed: int,
    cultivar_name: str = "murano",
    bench: BenchLayout | None = None,
    physics: PhysicsParams | None = None,
    plants: int | None = None,
) -> Scene:
    """A reproducible plant section: the same ``seed`` and cultivar give the same scene.

    ``plants`` defaults to as many as fit on the row (``2 * row_half_width /
    plant_spacing + 1``).
    """
    prof = cultivar(cultivar_name)
    bench = bench or BenchLayout()
    physics = physics or PhysicsParams()
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x57AB]))
    ids = _Ids()
    n_plants = plants or round(2 * bench.row_half_width / bench.plant_spacing) + 1
    xs = np.linspace(-bench.row_half_width, bench.row_half_width, n_plants)
    trusses: list[Truss] = []
    berries: list[Berry] = []
    leaves: list[Leaf] = []
    placed: list[tuple[np.ndarray, float]] = []
    for plant, x0 in enumerate(xs):
        x = float(x0 + rng.uniform(-0.03, 0.03))
        for _ in range(_i(rng, prof.trusses_per_plant)):
            nodes = _i(rng, prof.nodes_per_truss)
            support, pts = _truss_points(rng, x + rng.uniform(-0.05, 0.05), bench, prof, nodes)
            tid = ids.take()
            trusses.append(Truss(id=tid, plant=plant, support=tuple(_vec(p) for p in support),
                                 points=tuple(_vec(p) for p in pts)))
            node_idx = list(range(len(pts) - nodes, len(pts)))
            kinds = []
            for _ in range(_i(rng, prof.berries_per_truss)):
                if rng.random() < prof.ripe_fraction:
                    kinds.append("ripe")
                else:
                    kinds.append("white" if rng.random() < prof.white_fraction else "green")
            kinds += ["flower"] * _i(rng, prof.flowers_per_truss)
            for kind in kinds:
                b = _make_berry(rng, ids, prof, physics, tid, pts, node_idx, kind, placed, bench)
                if b is not None:
                    berries.append(b)
        for _ in range(_i(rng, prof.leaves_per_plant)):
            leaves.append(_leaf(rng, ids, plant, x, bench))
    return Scene(seed=int(seed), cultivar=prof.name, bench=bench, trusses=tuple(trusses),
                 berries=tuple(berries), leaves=tuple(leaves))


def shifted(scene: Scene, dx: float) -> Scene:
    """``scene`` moved by ``dx`` [m] along the row (``x``): every truss, berry and leaf,
    not the bench (whose table is centred on the arm in every arm frame). The scene of a
    row seen from an arm whose base is ``-dx`` along the row from the scene's origin."""

    def move(p: Vec3) -> Vec3:
        return (float(p[0] + dx), float(p[1]), float(p[2]))

    def moves(ps: tuple[Vec3, ...]) -> tuple[Vec3, ...]:
        return tuple(move(p) for p in ps)

    return dataclasses.replace(
        scene,
        trusses=tuple(dataclasses.replace(t, support=moves(t.support), points=moves(t.points))
                      for t in scene.trusses),
        berries=tuple(dataclasses.replace(b, peduncle=moves(b.peduncle))
                      for b in scene.berries),
        leaves=tuple(dataclasses.replace(lf, base=move(lf.base), centre=move(lf.centre))
                     for lf in scene.leaves),
    )
