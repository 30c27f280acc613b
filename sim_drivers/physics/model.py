"""The MuJoCo model of a scene, generated in code from a :class:`~sim_drivers.scene.Scene`
(see :mod:`sim_drivers.physics` for what it contains): MJCF text for the table, the
gripper's mocap bodies, the truss and peduncle chains with their berries, the parked free
bodies a cut berry is handed over to, and the leaves; the collision bits; the chain
:class:`Segment` records the cutter and the renderer use."""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from sim_drivers.params import SimParams
from sim_drivers.scene import Berry, Scene

BIT_BERRY = 1
BIT_GRIPPER = 2
BIT_LEAF = 4
BIT_SEGMENT = 8
BIT_STATIC = 16


def _fmt(v: np.ndarray | tuple[float, ...] | list[float]) -> str:
    return " ".join(f"{float(x):.6g}" for x in v)


def quat_from_z_to(direction: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) rotating ``-z`` onto ``direction``."""
    d = np.asarray(direction, dtype=float)
    d = d / np.linalg.norm(d)
    a = np.array([0.0, 0.0, -1.0])
    c = float(np.dot(a, d))
    if c < -0.999999:  # opposite: rotate pi about x
        return np.array([0.0, 1.0, 0.0, 0.0])
    axis = np.cross(a, d)
    q = np.array([1.0 + c, axis[0], axis[1], axis[2]])
    return q / np.linalg.norm(q)


def quat_yaw_pitch(yaw: float, pitch: float) -> np.ndarray:
    """Quaternion of a rotation ``yaw`` about ``z`` after ``pitch`` about ``y``."""
    qz = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])
    qy = np.array([math.cos(pitch / 2), 0.0, math.sin(pitch / 2), 0.0])
    out = np.zeros(4)
    mujoco.mju_mulQuat(out, qz, qy)
    return out


@dataclass(frozen=True)
class Segment:
    """A chain segment of a truss stem or a peduncle, for the cutter and the renderer.

    ``body`` is the MuJoCo body; the segment runs from the body origin to ``tip`` (local,
    metres). ``cuts`` are the berry ids that drop when this segment is cut.
    """

    body: int
    tip: np.ndarray
    radius: float
    object_id: int
    cuts: tuple[int, ...]


def berry_semi_axes(b: Berry) -> tuple[float, float]:
    """Collision shape half-sizes (equatorial radius, axial half-length) [m]: a capsule
    (fast analytic contacts) of the berry's diameter and length; flowers are a small
    ball (their petals yield)."""
    if b.is_flower:
        return b.diameter * 0.3, b.diameter * 0.3
    return b.diameter / 2, b.length / 2


def peduncle_links(points: list[np.ndarray], link_max: float) -> list[np.ndarray]:
    """The joints of a peduncle's chain: the scene's ``points`` (node, bend, calyx), each
    piece between two of them split into the fewest equal links of at most ``link_max``
    [m] (a piece already short enough stays one link, so short peduncles keep their
    two). A hinged chain bends only at its joints: a 75 mm link cannot wrap around a
    finger, and it is softer than the rod it stands for (simulator version 5)."""
    out = [points[0]]
    for a, b in itertools.pairwise(points):
        n = max(1, math.ceil(float(np.linalg.norm(b - a)) / link_max - 1e-9))
        out.extend(a + (b - a) * (k / n) for k in range(1, n + 1))
    return out


class ModelBuilder:
    """Builds the MJCF text of one scene (:meth:`build_xml`); while it does, it collects
    in :attr:`pending` the chain segments ``(body name, tip, radius, object id, cuts)`` that
    :class:`~sim_drivers.physics.World` turns into :class:`Segment` records once MuJoCo
    has numbered the bodies."""

    def __init__(self, scene: Scene, params: SimParams) -> None:
        self.scene = scene
        self.params = params
        self.pending: list[tuple[str, np.ndarray, float, int, tuple[int, ...]]] = []

    def build_xml(self) -> str:
        p = self.params.physics
        s = self.scene
        world: list[str] = []
        world.extend(self._static_xml())
        world.extend(self._gripper_xml())
        berries_by_point: dict[tuple[int, int], list[Berry]] = {}
        for b in s.berries:
            berries_by_point.setdefault((b.truss, b.truss_point), []).append(b)
        for t in s.trusses:
            world.append(self._truss_xml(t, berries_by_point))
        for k in range(self.params.physics.loose_pool):
            world.append(self._loose_xml(k))
        for lf in s.leaves:
            world.append(self._leaf_xml(lf))
        return (
            "<mujoco>"
            f'<option timestep="{p.timestep}" gravity="0 0 {-p.gravity}" '
            'integrator="implicitfast" cone="pyramidal"/>'
            '<size memory="16M"/>'
            "<worldbody>" + "".join(world) + "</worldbody>"
            "</mujoco>"
        )

    def _static_xml(self) -> list[str]:
        b = self.scene.bench
        ca = BIT_BERRY | BIT_LEAF
        face_half_h = (b.table_top_z - b.table_bottom_z) / 2
        out = [
            f'<geom name="table_face" type="box" size="{b.table_half_width} 0.01 {face_half_h}" '
            f'pos="0 {b.table_face_y + 0.01} {b.table_bottom_z + face_half_h}" '
            f'contype="{BIT_STATIC}" conaffinity="{ca}"/>',
            f'<geom name="table_top" type="box" '
            f'size="{b.table_half_width} {b.table_depth / 2} 0.01" '
            f'pos="0 {b.table_face_y + b.table_depth / 2} {b.table_top_z - 0.01}" '
            f'contype="{BIT_STATIC}" conaffinity="{ca}"/>',
        ]
        for i, (y, z) in enumerate(b.tube_positions):
            out.append(
                f'<geom name="tube{i}" type="capsule" size="{b.tube_radius}" '
                f'fromto="{-b.table_half_width} {y} {z} {b.table_half_width} {y} {z}" '
                f'contype="{BIT_STATIC}" conaffinity="{ca}"/>'
            )
        return out

    def _gripper_xml(self) -> list[str]:
        g = self.params.gripper
        mu = self.params.physics.friction_gripper
        # stiff contacts (time constant two steps): a berry cannot sink into a finger. The
        # priority makes these the contact's parameters (else MuJoCo mixes solref with
        # the other geom's and takes the larger friction, which gave a 12 ms time
        # constant and the berry's friction instead)
        common = (f'contype="{BIT_GRIPPER}" conaffinity="0" friction="{mu} 0.005 0.0001" '
                  f'solref="{2 * self.params.physics.timestep} 1" priority="1"')
        out = [
            '<body name="gripper" mocap="true">'
            f'<geom name="palm" type="cylinder" size="{g.pivot_radius + g.finger_radius} '
            f'{g.palm_thickness / 2}" pos="0 0 {-g.palm_thickness / 2}" {common}/>'
            f'<geom name="housing" type="cylinder" '
            f'size="{g.housing_radius} {g.housing_length / 2}" '
            f'pos="0 0 {-g.palm_thickness - g.housing_length / 2}" {common}/>'
            "</body>"
        ]
        for k in range(g.finger_count):
            plates = "".join(
                f'<geom name="finger{k}_{j}" type="box" size="{_fmt(half)}" pos="{_fmt(c)}" '
                f'quat="{_fmt(quat_yaw_pitch(0.0, pitch))}" {common}/>'
                for j, (c, pitch, half) in enumerate(g.finger_plates())
            )
            out.append(f'<body name="finger{k}" mocap="true">{plates}</body>')
        return out

    def _hinges(self, stiffness: float, damping: float) -> str:
        arm = self.params.physics.armature
        return "".join(
            f'<joint type="hinge" axis="{ax}" stiffness="{stiffness:.6g}" '
            f'damping="{damping:.6g}" armature="{arm:.3g}"/>'
            for ax in ("1 0 0", "0 1 0")
        )

    def _segment_geom(self, d: np.ndarray, radius: float, density: float) -> str:
        mass = density * math.pi * radius**2 * float(np.linalg.norm(d))
        return (
            f'<geom type="capsule" size="{radius:.5g}" fromto="0 0 0 {_fmt(d)}" '
            f'mass="{mass:.6g}" contype="{BIT_SEGMENT}" conaffinity="{BIT_GRIPPER}"/>'
        )

    def _truss_xml(self, t, berries_by_point: dict[tuple[int, int], list[Berry]]) -> str:
        p = self.params.physics
        pts = [np.array(x) for x in t.points]
        r = p.stem_diameter / 2

        def berries_beyond(i: int) -> tuple[int, ...]:
            return tuple(b.id for (tid, j), bs in berries_by_point.items()
                         if tid == t.id and j > i for b in bs)

        def segment(i: int) -> str:
            d = pts[i + 1] - pts[i]
            k = p.segment_stiffness(p.stem_diameter, p.stem_modulus, float(np.linalg.norm(d)))
            rel = pts[i] - pts[i - 1] if i > 0 else pts[0]
            name = f"stem{t.id}_{i}"
            self.pending.append((name, d, r, t.id, berries_beyond(i)))
            here = berries_by_point.get((t.id, i + 1), [])
            inner = "".join(self._peduncle_xml(b, d) for b in here)
            child = segment(i + 1) if i + 2 < len(pts) else ""
            return (
                f'<body name="{name}" pos="{_fmt(rel)}">'
                + self._hinges(k, p.stem_damping)
                + self._segment_geom(d, r, p.peduncle_density)
                + inner + child + "</body>"
            )

        return segment(0)

    def _peduncle_xml(self, b: Berry, parent_tip: np.ndarray) -> str:
        p = self.params.physics
        pts = peduncle_links([np.array(x) for x in b.peduncle], p.peduncle_link_max)
        r = p.peduncle_diameter / 2

        def segment(i: int, rel: np.ndarray) -> str:
            d = pts[i + 1] - pts[i]
            k = p.segment_stiffness(p.peduncle_diameter, p.peduncle_modulus,
                                    float(np.linalg.norm(d)))
            name = f"ped{b.id}_{i}"
            self.pending.append((name, d, r, b.truss, (b.id,)))
            child = segment(i + 1, d) if i + 2 < len(pts) else self._berry_xml(b, d)
            return (
                f'<body name="{name}" pos="{_fmt(rel)}">'
                + self._hinges(k, p.peduncle_damping)
                + self._segment_geom(d, r, p.peduncle_density)
                + child + "</body>"
            )

        return segment(0, parent_tip)

    def _berry_geom(self, b: Berry, name: str) -> str:
        p = self.params.physics
        a, c = berry_semi_axes(b)
        return (
            f'<geom name="{name}" type="capsule" size="{a:.5g} {max(c - a, 1e-4):.5g}" '
            f'pos="0 0 {-b.length / 2:.5g}" mass="{b.mass:.6g}" contype="{BIT_BERRY}" '
            f'conaffinity="{BIT_BERRY | BIT_GRIPPER | BIT_LEAF | BIT_STATIC}" '
            f'friction="{p.friction_berry} 0.005 0.0001" condim="3"/>'
        )

    def _berry_xml(self, b: Berry, rel: np.ndarray) -> str:
        """The berry, rigid on the end of its peduncle: the calyx is its body origin and
        its local ``-z`` is its axis."""
        q = quat_from_z_to(b.axis)
        return (f'<body name="berry{b.id}" pos="{_fmt(rel)}" quat="{_fmt(q)}">'
                + self._berry_geom(b, f"berry{b.id}") + "</body>")

    def _loose_xml(self, k: int) -> str:
        """A parked free body that takes over a berry when its peduncle is cut."""
        return (
            f'<body name="loose{k}" pos="{k * 0.2} 0 -5" gravcomp="1"><freejoint/>'
            f'<geom name="loose{k}" type="capsule" size="0.01 0.001" pos="0 0 -0.01" '
            f'mass="0.01" contype="0" conaffinity="0" '
            f'friction="{self.params.physics.friction_berry} 0.005 0.0001" condim="3"/>'
            "</body>"
        )

    def _leaf_xml(self, lf) -> str:
        p = self.params.physics
        base, centre, normal = (np.array(v) for v in (lf.base, lf.centre, lf.normal))
        d = centre - base
        # blade frame: local z along the normal
        q = quat_from_z_to(-normal)
        half = lf.size * 0.85
        return (
            f'<body name="leaf{lf.id}" pos="{_fmt(base)}">'
            + "".join(
                f'<joint type="hinge" axis="{ax}" stiffness="{p.petiole_stiffness}" '
                f'damping="{p.petiole_damping}" armature="{p.armature * 10:.3g}"/>'
                for ax in ("1 0 0", "0 1 0")
            )
            + f'<geom type="capsule" size="0.0015" fromto="0 0 0 {_fmt(d)}" mass="0.0005" '
            f'contype="{BIT_SEGMENT}" conaffinity="{BIT_GRIPPER}"/>'
            f'<geom type="box" size="{half:.4g} {half:.4g} 0.0008" pos="{_fmt(d)}" '
            f'quat="{_fmt(q)}" '
            f'mass="{p.leaf_mass}" contype="{BIT_LEAF}" conaffinity="{BIT_BERRY | BIT_GRIPPER}" '
            f'friction="{p.friction_leaf} 0.005 0.0001"/>'
            "</body>"
        )
