"""MuJoCo physics of a scene: hanging trusses, berries, leaves and the gripper.

The model is generated in code from a :class:`~sim_drivers.scene.Scene`:

* every truss stem and peduncle is a chain of capsule segments, each on two hinges (about
  ``x`` and ``y``) with bending stiffness ``E I / L`` and damping
  (:class:`~sim_drivers.params.PhysicsParams`); the spring rest pose is the scene's natural
  geometry, so gravity makes the plant sag to its rest pose while :class:`World` settles it;
* a berry (or flower) is a capsule with the berry's mass, rigid on the end of its
  peduncle (the last peduncle hinges are its calyx joint). A cut hands the berry over to
  one of a few parked free bodies (same shape, mass, pose and velocity) and removes the
  attached one from collisions and from the chain's load, so the berry falls and the
  stump springs back (welds for every berry would cost most of the solver time);
* a leaf is a thin box on a springy petiole hinged at the plant crown;
* the table and the irrigation tubes are static;
* the gripper is kinematically driven (mocap bodies): a palm with its housing and three
  fingers of two plates (boxes) each, placed every step from the arm's tool pose and the finger
  angle; a berry cut inside the closed cup is carried with it until the fingers open.

Collision groups keep the model small and robust: berries touch berries, leaves, the
table and the gripper; chain segments and leaves touch only the gripper (so a finger can
push a peduncle, but tangled chains never jam).

Every step, the contact force between the gripper and each berry is logged
(:class:`ContactLog`), and the per-finger contact force is kept for the finger stall model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import mujoco
import numpy as np

from sim_drivers.params import SimParams
from sim_drivers.scene import Berry, Scene

BIT_BERRY = 1
BIT_GRIPPER = 2
BIT_LEAF = 4
BIT_SEGMENT = 8
BIT_STATIC = 16

_NONE: frozenset[int] = frozenset()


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


@dataclass
class HitRecord:
    """Gripper contact on one berry: peak normal force [N], impulse [N s], first and last
    contact times [s], and how many separate contact episodes."""

    peak_force: float = 0.0
    impulse: float = 0.0
    first_time: float = math.inf
    last_time: float = -math.inf
    episodes: int = 0
    _in_contact: bool = False


@dataclass
class ContactLog:
    """Per-berry gripper contact history, keyed by berry id."""

    hits: dict[int, HitRecord] = field(default_factory=dict)
    # ids whose record may have ``_in_contact`` set (so ``end_step`` need not visit every
    # record each physics step)
    _active: set[int] = field(default_factory=set, repr=False, compare=False)

    def record(self, berry_id: int, force: float, t: float, dt: float) -> None:
        rec = self.hits.get(berry_id)
        if rec is None:
            rec = self.hits[berry_id] = HitRecord()
        if force > rec.peak_force:
            rec.peak_force = force
        rec.impulse += force * dt
        if t < rec.first_time:
            rec.first_time = t
        if not rec._in_contact:
            rec.episodes += 1
            rec._in_contact = True
            self._active.add(berry_id)
        rec.last_time = t

    def end_step(self, touched: set[int]) -> None:
        """Close the contact episodes of the berries not in ``touched`` this step."""
        active = self._active
        if not active:
            return
        hits = self.hits
        for bid in [b for b in active if b not in touched]:
            rec = hits.get(bid)
            if rec is not None:
                rec._in_contact = False
            active.discard(bid)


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


class World:
    """The physics of one scene (MuJoCo model + data) with the gripper in it."""

    def __init__(self, scene: Scene, params: SimParams | None = None, settle: bool = True):
        self.scene = scene
        self.params = params or SimParams()
        self.segments: list[Segment] = []
        self._pending: list[tuple[str, np.ndarray, float, int, tuple[int, ...]]] = []
        xml = self._build_xml()
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._index()
        self.contacts = ContactLog()
        self.finger_force = np.zeros(self.params.gripper.finger_count)  # N, last step
        self.finger_penetration = np.zeros(self.params.gripper.finger_count)  # m, last step
        self.tool_pos = np.array([0.0, 0.0, -0.5])
        self.tool_yaw = 0.0
        g = self.params.gripper
        self.finger_angle = np.full(g.finger_count, g.open_angle)
        self.cut_ids: set[int] = set()
        # cut berries out of the simulation: delivered, dropped, or their free body reused
        self.retired: set[int] = set()
        self._geometry = g
        self._pivot_below_tool = g.pivot_below_tool
        self._mocap_pos = self.data.mocap_pos.copy()
        self._mocap_quat = self.data.mocap_quat.copy()
        self._placed: tuple | None = None
        self._stepped: tuple | None = None  # the pose placed when MuJoCo last stepped
        self._force6 = np.zeros(6)
        self._dt = float(self.model.opt.timestep)
        self._finger_dirty = True
        self._gripper_geoms = np.flatnonzero(self.geom_gripper)
        # plain-list copies of the geom tables for the per-contact Python loop
        self._grip_lut = self.geom_gripper.tolist()
        self._finger_lut = self.geom_finger.tolist()
        self._berry_lut = self.geom_berry.tolist()
        self._state_sig = int(mujoco.mjtState.mjSTATE_INTEGRATION)
        self._quiet_state = np.zeros(mujoco.mj_stateSize(self.model, self._state_sig))
        self.set_gripper(self.tool_pos, 0.0, self.finger_angle)
        mujoco.mj_forward(self.model, self.data)
        if settle:
            self.settle()

    # ----- model building -------------------------------------------------------------

    def _build_xml(self) -> str:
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
        # stiff contacts (time constant two steps): a berry cannot sink into a finger
        common = (f'contype="{BIT_GRIPPER}" conaffinity="0" friction="{mu} 0.005 0.0001" '
                  f'solref="{2 * self.params.physics.timestep} 1"')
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
            self._pending.append((name, d, r, t.id, berries_beyond(i)))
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
        pts = [np.array(x) for x in b.peduncle]
        r = p.peduncle_diameter / 2

        def segment(i: int, rel: np.ndarray) -> str:
            d = pts[i + 1] - pts[i]
            k = p.segment_stiffness(p.peduncle_diameter, p.peduncle_modulus,
                                    float(np.linalg.norm(d)))
            name = f"ped{b.id}_{i}"
            self._pending.append((name, d, r, b.truss, (b.id,)))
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
        a, c = self._berry_semi_axes(b)
        return (
            f'<geom name="{name}" type="capsule" size="{a:.5g} {max(c - a, 1e-4):.5g}" '
            f'pos="0 0 {-b.length / 2:.5g}" mass="{b.mass:.6g}" contype="{BIT_BERRY}" '
            f'conaffinity="{BIT_BERRY | BIT_GRIPPER | BIT_LEAF | BIT_STATIC}" '
            f'friction="{p.friction_berry} 0.005 0.0001" condim="3"/>'
        )

    @staticmethod
    def _berry_semi_axes(b: Berry) -> tuple[float, float]:
        """Collision shape half-sizes (equatorial radius, axial half-length) [m]: a capsule
        (fast analytic contacts) of the berry's diameter and length; flowers are a small
        ball (their petals yield)."""
        if b.is_flower:
            return b.diameter * 0.3, b.diameter * 0.3
        return b.diameter / 2, b.length / 2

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

    # ----- indices --------------------------------------------------------------------

    def _index(self) -> None:
        m = self.model
        name = lambda kind, n: mujoco.mj_name2id(m, kind, n)  # noqa: E731
        B = mujoco.mjtObj.mjOBJ_BODY
        self.segments = [
            Segment(body=name(B, nm), tip=d, radius=r, object_id=oid, cuts=cuts)
            for nm, d, r, oid, cuts in self._pending
        ]
        self.berry_body = {b.id: name(B, f"berry{b.id}") for b in self.scene.berries}
        self.leaf_body = {lf.id: name(B, f"leaf{lf.id}") for lf in self.scene.leaves}
        self.loose_body = [name(B, f"loose{k}") for k in range(self.params.physics.loose_pool)]
        self.loose_of: dict[int, int] = {}  # berry id -> pool slot
        # cut berries held in the closed cup: berry id -> (position, quaternion) relative to
        # the gripper body; they move with it until the fingers open (see hold())
        self.held: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._slot_berry: list[int | None] = [None] * len(self.loose_body)
        self._slot_age: list[float] = [0.0] * len(self.loose_body)
        self.gripper_body = name(B, "gripper")
        g = self.params.gripper
        self.finger_body = [name(B, f"finger{k}") for k in range(g.finger_count)]
        self.gripper_mocap = int(m.body_mocapid[self.gripper_body])
        self.finger_mocap = [int(m.body_mocapid[b]) for b in self.finger_body]
        # geom -> berry id (or -1); geom -> finger index (or -1); geom is gripper
        self.geom_berry = np.full(m.ngeom, -1, dtype=np.int64)
        for bid, body in self.berry_body.items():
            self.geom_berry[m.body_geomadr[body]] = bid
        self.geom_finger = np.full(m.ngeom, -1, dtype=np.int64)
        self.geom_gripper = np.zeros(m.ngeom, dtype=bool)
        for k, body in enumerate(self.finger_body):
            adr, num = m.body_geomadr[body], m.body_geomnum[body]
            self.geom_finger[adr:adr + num] = k
            self.geom_gripper[adr:adr + num] = True
        adr, num = m.body_geomadr[self.gripper_body], m.body_geomnum[self.gripper_body]
        self.geom_gripper[adr:adr + num] = True

    # ----- state ----------------------------------------------------------------------

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return float(self.data.time)

    def berry_frame_body(self, berry_id: int) -> int:
        """The body that carries the berry now (its attached body, or its free body once
        cut); its origin is the calyx and its local ``-z`` the berry axis."""
        slot = self.loose_of.get(berry_id)
        return self.berry_body[berry_id] if slot is None else self.loose_body[slot]

    def berry_pose(self, berry_id: int) -> tuple[np.ndarray, np.ndarray]:
        """Calyx position [m] and 3x3 rotation of the berry (local ``-z`` = its axis)."""
        return self.body_pose(self.berry_frame_body(berry_id))

    def berry_position(self, berry_id: int) -> np.ndarray:
        """Centre of the berry's body [m]."""
        pos, rot = self.berry_pose(berry_id)
        b = self.scene.berry(berry_id)
        return pos + rot @ np.array([0.0, 0.0, -b.length / 2])

    def berry_positions(self) -> dict[int, np.ndarray]:
        """Centre of every berry and flower [m], by id."""
        return {b.id: self.berry_position(b.id) for b in self.scene.berries}

    def berry_calyx(self, berry_id: int) -> np.ndarray:
        return self.berry_pose(berry_id)[0]

    def berry_attachment(self, berry_id: int) -> np.ndarray:
        """Where the berry's peduncle leaves the truss [m]."""
        seg = next(s for s in self.segments if s.cuts == (berry_id,))
        return self.data.xpos[seg.body].copy()

    def body_pose(self, body: int) -> tuple[np.ndarray, np.ndarray]:
        """Position [m] and 3x3 rotation of a body."""
        return self.data.xpos[body].copy(), self.data.xmat[body].reshape(3, 3).copy()

    def is_detached(self, berry_id: int) -> bool:
        return berry_id in self.cut_ids

    # ----- gripper --------------------------------------------------------------------

    def set_gripper(self, tool: np.ndarray, yaw: float, finger_angle: np.ndarray) -> None:
        """Place the gripper: tool point ``tool`` [m] (open fingertips, on the axis), yaw
        [rad] about ``z``, per-finger angle [rad, + outwards, 0 closed]."""
        tool = np.asarray(tool, dtype=float).reshape(3)
        angles = np.asarray(finger_angle, dtype=float)
        self._placed = None  # always write (the mocap arrays may have been changed directly)
        self._place(float(tool[0]), float(tool[1]), float(tool[2]), float(yaw),
                    tuple(float(a) for a in angles.reshape(-1)))

    def _place(self, x: float, y: float, z: float, yaw: float,
               angles: tuple[float, ...]) -> None:
        """:meth:`set_gripper` on plain floats. The mocap poses are a function of these
        numbers only, so they are recomputed only when the numbers change; they are written
        into ``mjData`` every call (MuJoCo's automatic reset after a divergence puts the
        mocap bodies back at their model poses).

        The quaternions are ``quat_yaw_pitch`` written out: with ``qz = (cz, 0, 0, sz)``
        and ``qy = (cp, 0, sp, 0)``, ``qz * qy = (cz cp, -sz sp, cz sp, sz cp)``; every
        other term of ``mju_mulQuat`` is a product with an exact zero, so the numbers are
        the same to the last bit."""
        key = (x, y, z, yaw, angles)
        d = self.data
        if key == self._placed:
            d.mocap_pos[:] = self._mocap_pos
            d.mocap_quat[:] = self._mocap_quat
            return
        self._placed = key
        self.tool_pos = np.array((x, y, z))
        self.tool_yaw = yaw
        self.finger_angle = np.array(angles)
        g = self._geometry
        pivot_z = z - self._pivot_below_tool
        n = g.finger_count
        pos = self._mocap_pos
        quat = self._mocap_quat
        cz, sz = math.cos(yaw / 2), math.sin(yaw / 2)
        pos[self.gripper_mocap] = (x, y, pivot_z)
        quat[self.gripper_mocap] = (cz * 1.0, -(sz * 0.0), cz * 0.0, sz * 1.0)
        r = g.pivot_radius
        for k, mid in enumerate(self.finger_mocap):
            az = yaw + 2 * math.pi * k / n
            pos[mid] = (x + r * math.cos(az), y + r * math.sin(az), pivot_z)
            cz, sz = math.cos(az / 2), math.sin(az / 2)
            a = angles[k]
            cp, sp = math.cos(a / 2), math.sin(a / 2)
            quat[mid] = (cz * cp, -(sz * sp), cz * sp, sz * cp)
        d.mocap_pos[:] = pos
        d.mocap_quat[:] = quat

    # ----- stepping -------------------------------------------------------------------

    def step(self, n: int = 1) -> None:
        """Advance ``n`` physics steps, logging gripper contacts after each."""
        m, d = self.model, self.data
        for _ in range(n):
            if self.held:
                self._carry_held()
            mujoco.mj_step(m, d)
            self._stepped = self._placed
            self._log_contacts()
            if len(self.loose_of) > len(self.held):
                self._retire_fallen()

    #: m: a cut berry falling below this has dropped out of reach of the arm (whose tool
    #: works at z >= 0) to the ground; it leaves the simulation (there is no floor).
    FALLEN_Z = -0.2

    def _retire_fallen(self) -> None:
        d = self.data
        for bid, slot in list(self.loose_of.items()):
            if bid not in self.held and d.xpos[self.loose_body[slot], 2] < self.FALLEN_Z:
                self._park(bid, slot)

    def _log_contacts(self) -> None:
        """Gripper contacts of the step just taken: per-finger force and penetration, and
        per-berry :class:`ContactLog` records (only contacts with a gripper geom are looked
        at one by one; the test for them is vectorised)."""
        d = self.data
        ff, fp = self.finger_force, self.finger_penetration
        if self._finger_dirty:
            ff[:] = 0.0
            fp[:] = 0.0
            self._finger_dirty = False
        ncon = d.ncon
        if ncon == 0:
            self.contacts.end_step(_NONE)
            return
        con = d.contact
        pairs = con.geom.tolist()
        grip = self._grip_lut
        idx = [i for i, (g1, g2) in enumerate(pairs) if grip[g1] or grip[g2]]
        if not idx:
            self.contacts.end_step(_NONE)
            return
        m = self.model
        force6 = self._force6
        dist = con.dist
        t = float(d.time)
        dt = self._dt
        touched: set[int] = set()
        record = self.contacts.record
        for i in idx:
            g1, g2 = pairs[i]
            mujoco.mj_contactForce(m, d, i, force6)
            f = abs(float(force6[0]))
            if grip[g1]:
                mine, other = g1, g2
            else:
                mine, other = g2, g1
            k = self._finger_lut[mine]
            if k >= 0:
                self._finger_dirty = True
                ff[k] += f
                fp[k] = max(fp[k], -float(dist[i]))
            bid = self._berry_lut[other]
            if bid >= 0:
                touched.add(bid)
                record(bid, f, t, dt)
        self.contacts.end_step(touched)

    def advance(self, dt: float) -> None:
        """Advance by ``dt`` seconds (rounded to whole steps); stretches in which the
        (static) gripper cannot touch anything run as batches (:meth:`quiet_steps`)."""
        n = max(0, round(dt / self.model.opt.timestep))
        while n > 0:
            k = self.quiet_steps(n)
            if k == 0:
                self.step(1)
                k = 1
            n -= k

    # How far ahead a quiet batch may look, and the motion bound it assumes for any body
    # the gripper could touch: speed at most twice its current speed plus QUIET_ACCEL times
    # the elapsed time (a free fall is 9.81 m/s^2, a swinging berry a few m/s^2).
    QUIET_MAX_STEPS = 50
    QUIET_ACCEL = 50.0  # m/s^2
    QUIET_SLACK = 0.002  # m of clearance always kept

    def _offset_since_step(self) -> float:
        """Bound [m] on how far a gripper point moved since the last step (``geom_xpos``
        shows the gripper where it was then)."""
        a, b = self._placed, self._stepped
        if a == b:
            return 0.0
        if a is None or b is None:
            return math.inf
        reach = 0.2  # m, further than any gripper point from the tool point
        return (math.dist(a[:3], b[:3]) + reach * abs(a[3] - b[3])
                + reach * max((abs(x - y) for x, y in zip(a[4], b[4], strict=True)),
                              default=0.0))

    def quiet_steps(self, max_steps: int, drift: float = 0.0) -> int:
        """Run up to ``max_steps`` physics steps as one ``mj_step(..., nstep=k)`` batch if
        the gripper (left where it is) cannot come into contact with anything during them;
        returns ``k`` (0: nothing was done, step one by one).

        Why this is the same as ``step(k)``: MuJoCo steps identically either way (the
        mocap poses do not change, and ``nstep`` just repeats ``mj_step``), and with no
        gripper contact each step's log is empty (finger forces 0, no record, every
        episode closed), which is the state before the batch already. The certificate:
        every geom that can collide with a gripper geom (its ``conaffinity`` has the
        gripper bit) keeps a positive distance between the two bounding spheres
        (``geom_rbound`` plus margins) while moving at most ``2 |v| t + a t^2 / 2`` in the
        time ``t`` of the batch plus one step (positions in ``mjData`` are one step old),
        with ``|v|`` its current speed and ``a`` = :attr:`QUIET_ACCEL`; the gripper is
        allowed to be up to ``drift`` [m] (given by the caller, who may move it by that
        much in the meantime) plus how far it moved since the last step away from where
        ``geom_xpos`` shows it. Without contacts the gripper's mocap bodies exert nothing
        on the rest, so the other bodies move the same whatever its pose during the batch
        (the caller places it at its final pose afterwards). As a safety net
        the state is saved first; if afterwards a geom moved further than its bound or
        a gripper contact exists or MuJoCo raised a warning (it may have reset the data),
        the state is restored and 0 is returned."""
        if max_steps < 2 or self._finger_dirty or self.contacts._active:
            return 0
        m, d = self.model, self.data
        # the gripper must be where it was placed (an automatic reset moves it back)
        if not (np.array_equal(d.mocap_pos, self._mocap_pos)
                and np.array_equal(d.mocap_quat, self._mocap_quat)):
            return 0
        dt = self._dt
        cand = np.flatnonzero((m.geom_conaffinity & BIT_GRIPPER) != 0)
        if len(cand) == 0:
            return 0
        grip = self._gripper_geoms
        xg = d.geom_xpos[grip]
        rg = m.geom_rbound[grip] + m.geom_margin[grip]
        xc = d.geom_xpos[cand]
        rc = m.geom_rbound[cand] + m.geom_margin[cand]
        gap = np.sqrt(((xc[:, None, :] - xg[None, :, :]) ** 2).sum(-1)) - rc[:, None] - rg
        clear = gap.min(axis=1) - (self.QUIET_SLACK + self._offset_since_step() + drift)
        if clear.min() <= 0.0:
            return 0
        body = m.geom_bodyid[cand]
        cvel = d.cvel[body]
        com = d.subtree_com[m.body_rootid[body]]
        v = cvel[:, 3:] + np.cross(cvel[:, :3], xc - com)
        speed = 2.0 * np.sqrt((v * v).sum(-1))
        acc = self.QUIET_ACCEL
        # largest t with speed t + acc t^2 / 2 <= clear, per geom
        t_ok = (np.sqrt(speed * speed + 2.0 * acc * clear) - speed) / acc
        k = min(max_steps, self.QUIET_MAX_STEPS, int(float(t_ok.min()) / dt) - 1)
        if k < 2:
            return 0
        state = self._quiet_state
        stepped = self._stepped
        mujoco.mj_getState(m, d, state, self._state_sig)
        warnings = d.warning.number.sum()
        mujoco.mj_step(m, d, k)
        self._stepped = self._placed
        horizon = (k + 1) * dt
        moved = np.sqrt(((d.geom_xpos[cand] - xc) ** 2).sum(-1))
        ok = bool(np.all(moved <= speed * horizon + 0.5 * acc * horizon * horizon))
        ok = ok and d.warning.number.sum() == warnings  # e.g. an automatic reset
        if ok and d.ncon:
            g = self.geom_gripper[d.contact.geom]
            ok = not bool(np.any(g))
        if not ok:  # (the derived quantities are recomputed by the next mj_step)
            mujoco.mj_setState(m, d, state, self._state_sig)
            self._stepped = stepped
            return 0
        return k

    def settle(self) -> None:
        """Let the plant sag under gravity to its rest pose, then clear the contact log
        (time restarts at 0).

        Relaxation with kinetic damping: whenever the kinetic energy passes a peak, the
        velocities are zeroed, which drains the swing energy mode by mode so the plant
        converges to its static equilibrium within the settle time."""
        m, d = self.model, self.data
        n = round(self.params.physics.settle_time / m.opt.timestep)
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        prev = 0.0
        for _ in range(n):
            mujoco.mj_step(m, d)
            ke = float(d.energy[1])
            if ke < prev:
                d.qvel[:] = 0.0
                ke = 0.0
            prev = ke
        m.opt.enableflags &= ~int(mujoco.mjtEnableBit.mjENBL_ENERGY)
        d.qvel[:] = 0.0
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.contacts = ContactLog()

    # ----- cutting --------------------------------------------------------------------

    def segment_points(self, seg: Segment) -> tuple[np.ndarray, np.ndarray]:
        pos, rot = self.body_pose(seg.body)
        return pos, pos + rot @ seg.tip

    def segments_through_disc(self, centre: np.ndarray, radius: float) -> list[Segment]:
        """Chain segments crossing the horizontal disc at ``centre`` of ``radius`` [m]."""
        out = []
        for seg in self.segments:
            a, b = self.segment_points(seg)
            za, zb = a[2] - centre[2], b[2] - centre[2]
            if za * zb > 0 or za == zb:
                continue
            t = za / (za - zb)
            p = a + t * (b - a)
            if math.hypot(p[0] - centre[0], p[1] - centre[1]) <= radius + seg.radius:
                out.append(seg)
        return out

    def detach(self, berry_ids: set[int] | tuple[int, ...]) -> set[int]:
        """Cut ``berry_ids`` free of their peduncles; returns the ones newly detached."""
        new = set()
        for bid in sorted(berry_ids):
            if bid not in self.cut_ids:
                self._release(bid)
                self.cut_ids.add(bid)
                new.add(bid)
        return new

    def hold(self, berry_id: int) -> bool:
        """A cut berry inside the closed cup is carried by it: from now on it moves rigidly
        with the gripper (its pose relative to the gripper body frozen, no contacts) until
        :meth:`release`. A free light body squeezed between kinematically driven finger
        plates makes MuJoCo's contact solver diverge; a closed cup holds its berry anyway.
        Returns whether the berry is now held (it must have been cut)."""
        slot = self.loose_of.get(berry_id)
        if slot is None or berry_id in self.held:
            return False
        m, d = self.model, self.data
        lb = self.loose_body[slot]
        gp = d.mocap_pos[self.gripper_mocap].copy()
        gq = d.mocap_quat[self.gripper_mocap].copy()
        qadr = int(m.jnt_qposadr[m.body_jntadr[lb]])
        inv = np.zeros(4)
        mujoco.mju_negQuat(inv, gq)
        rel_pos = np.zeros(3)
        mujoco.mju_rotVecQuat(rel_pos, d.qpos[qadr : qadr + 3] - gp, inv)
        rel_quat = np.zeros(4)
        mujoco.mju_mulQuat(rel_quat, inv, d.qpos[qadr + 3 : qadr + 7].copy())
        self.held[berry_id] = (rel_pos, rel_quat)
        geom = int(m.body_geomadr[lb])
        self._held_collision = getattr(self, "_held_collision", {})
        self._held_collision[berry_id] = (int(m.geom_contype[geom]), int(m.geom_conaffinity[geom]))
        m.geom_contype[geom] = 0
        m.geom_conaffinity[geom] = 0
        m.body_gravcomp[lb] = 1.0
        return True

    def release(self) -> list[int]:
        """Let every held berry go (the fingers opened): it leaves the simulation, delivered
        to the punnet (or, after an abort, dropped to the ground), and its free body is
        parked for reuse; returns their ids.

        A held berry moved with its contacts off and may overlap the finger plates; giving
        it its contacts back inside the opening fingers made MuJoCo's solver diverge (and
        auto-reset the whole plant), and a dropped berry has no floor to land on."""
        m, d = self.model, self.data
        out = []
        for bid in list(self.held):
            slot = self.loose_of.get(bid)
            del self.held[bid]
            self._held_collision.pop(bid, None)
            out.append(bid)
            if slot is None:
                continue
            self._park(bid, slot, forward=False)
        if out:
            mujoco.mj_forward(m, d)
        return out

    def _park(self, bid: int, slot: int, forward: bool = True) -> None:
        """Take cut berry ``bid`` out of the simulation: its free body goes back to its
        parking place (no contacts, no gravity) for the next cut."""
        m, d = self.model, self.data
        lb = self.loose_body[slot]
        qadr = int(m.jnt_qposadr[m.body_jntadr[lb]])
        vadr = int(m.jnt_dofadr[m.body_jntadr[lb]])
        d.qpos[qadr : qadr + 3] = (slot * 0.2, 0.0, -5.0)
        d.qpos[qadr + 3 : qadr + 7] = (1.0, 0.0, 0.0, 0.0)
        d.qvel[vadr : vadr + 6] = 0.0
        geom = int(m.body_geomadr[lb])
        m.geom_contype[geom] = 0
        m.geom_conaffinity[geom] = 0
        m.body_gravcomp[lb] = 1.0
        self.loose_of.pop(bid, None)
        self._slot_berry[slot] = None
        self.retired.add(bid)
        if forward:
            mujoco.mj_forward(m, d)

    def _carry_held(self) -> None:
        m, d = self.model, self.data
        gp = d.mocap_pos[self.gripper_mocap]
        gq = d.mocap_quat[self.gripper_mocap]
        for bid, (rel_pos, rel_quat) in self.held.items():
            slot = self.loose_of.get(bid)
            if slot is None:
                continue
            lb = self.loose_body[slot]
            qadr = int(m.jnt_qposadr[m.body_jntadr[lb]])
            vadr = int(m.jnt_dofadr[m.body_jntadr[lb]])
            pos = np.zeros(3)
            mujoco.mju_rotVecQuat(pos, rel_pos, gq)
            d.qpos[qadr : qadr + 3] = gp + pos
            quat = np.zeros(4)
            mujoco.mju_mulQuat(quat, gq, rel_quat)
            d.qpos[qadr + 3 : qadr + 7] = quat
            d.qvel[vadr : vadr + 6] = 0.0

    def _free_slot(self) -> int:
        for k, owner in enumerate(self._slot_berry):
            if owner is None:
                return k
        k = int(np.argmin(self._slot_age))  # reuse the one cut longest ago
        old = self._slot_berry[k]
        if old is not None:
            self.loose_of.pop(old, None)
            self.retired.add(old)
        return k

    def _release(self, bid: int) -> None:
        m, d = self.model, self.data
        b = self.scene.berry(bid)
        body = self.berry_body[bid]
        k = self._free_slot()
        lb = self.loose_body[k]
        lgeom = int(m.body_geomadr[lb])
        bgeom = int(m.body_geomadr[body])
        a, c = self._berry_semi_axes(b)
        m.geom_size[lgeom] = [a, max(c - a, 1e-4), 0.0]
        m.geom_pos[lgeom] = [0.0, 0.0, -b.length / 2]
        m.geom_rbound[lgeom] = c + 1e-3
        m.geom_aabb[lgeom] = [0.0, 0.0, 0.0, a, a, c]
        m.geom_contype[lgeom] = m.geom_contype[bgeom]
        m.geom_conaffinity[lgeom] = m.geom_conaffinity[bgeom]
        m.body_contype[lb] = m.geom_contype[bgeom]  # the broadphase filters bodies first
        m.body_conaffinity[lb] = m.geom_conaffinity[bgeom]
        m.body_mass[lb] = b.mass
        m.body_inertia[lb] = m.body_inertia[body]
        m.body_ipos[lb] = m.body_ipos[body]
        m.body_iquat[lb] = m.body_iquat[body]
        m.body_gravcomp[lb] = 0.0
        vel = np.zeros(6)
        mujoco.mj_objectVelocity(m, d, mujoco.mjtObj.mjOBJ_BODY, body, vel, 0)
        qadr = int(m.jnt_qposadr[m.body_jntadr[lb]])
        vadr = int(m.jnt_dofadr[m.body_jntadr[lb]])
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, d.xmat[body])
        d.qpos[qadr:qadr + 3] = d.xpos[body]
        d.qpos[qadr + 3:qadr + 7] = quat
        d.qvel[vadr:vadr + 3] = vel[3:]  # world-frame linear velocity of the calyx
        d.qvel[vadr + 3:vadr + 6] = d.xmat[body].reshape(3, 3).T @ vel[:3]  # local angular
        # the attached copy leaves the physics: no contacts, (almost) no load on the stump
        m.geom_contype[bgeom] = 0
        m.geom_conaffinity[bgeom] = 0
        scale = self.params.physics.stump_mass / max(float(m.body_mass[body]), 1e-9)
        m.body_mass[body] = self.params.physics.stump_mass
        m.body_inertia[body] = m.body_inertia[body] * min(scale, 1.0)
        self.geom_berry[lgeom] = bid
        self.geom_berry[bgeom] = -1
        self._berry_lut = self.geom_berry.tolist()
        self._slot_berry[k] = bid
        self._slot_age[k] = self.time
        self.loose_of[bid] = k
        mujoco.mj_forward(m, d)
