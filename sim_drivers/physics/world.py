"""The running simulation of one scene: MuJoCo model and data, the gripper placed from the
arm's tool pose every step, stepping (with quiet batches while the gripper can touch
nothing), settling, the scene's state, and the gripper's contact log."""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from sim_drivers.params import SimParams
from sim_drivers.physics.contacts import ContactLog
from sim_drivers.physics.grasp import Grasping
from sim_drivers.physics.model import BIT_GRIPPER, ModelBuilder, Segment
from sim_drivers.scene import Scene

_NONE: frozenset[int] = frozenset()


class World(Grasping):
    """The physics of one scene (MuJoCo model + data) with the gripper in it."""

    def __init__(self, scene: Scene, params: SimParams | None = None, settle: bool = True):
        self.scene = scene
        self.params = params or SimParams()
        self.segments: list[Segment] = []
        builder = ModelBuilder(scene, self.params)
        xml = builder.build_xml()
        self._pending = builder.pending
        self.model = mujoco.MjModel.from_xml_string(xml)
        self.data = mujoco.MjData(self.model)
        self._index()
        self.contacts = ContactLog(load=self.params.damage.force)
        self.finger_force = np.zeros(self.params.gripper.finger_count)  # N, last step
        # m, last step: the deepest a finger sank into a berry or flower
        self.finger_penetration = np.zeros(self.params.gripper.finger_count)
        self.tool_yaw = 0.0
        g = self.params.gripper
        self.cut_ids: set[int] = set()
        # cut berries out of the simulation: delivered, dropped, or their free body reused
        self.retired: set[int] = set()
        # called with the ids newly cut by this world's gripper (a row of several arms
        # mirrors them into the other arms' worlds, see sim_drivers.row)
        self.detach_listeners: list[Callable[[frozenset[int]], None]] = []
        self._geometry = g
        self._pivot_below_tool = g.pivot_below_tool
        # the mocap poses _place last wrote into mjData (see _written_mocap)
        self._mocap_pos = self.data.mocap_pos.copy()
        self._mocap_quat = self.data.mocap_quat.copy()
        self._unsaved_mocap: tuple[list[float], list[float]] | None = None
        # _place writes the gripper's then each finger's mocap pose, flat, at these element
        # indices (of mjData's arrays, through these views, and of the copies above)
        rows = [self.gripper_mocap, *self.finger_mocap]
        self._pos_slots = np.array([3 * r + i for r in rows for i in range(3)])
        self._quat_slots = np.array([4 * r + i for r in rows for i in range(4)])
        self._data_mocap_pos = self.data.mocap_pos
        self._data_mocap_quat = self.data.mocap_quat
        self._data_pos_flat = self._data_mocap_pos.reshape(-1)
        self._data_quat_flat = self._data_mocap_quat.reshape(-1)
        n = g.finger_count
        self._finger_turn = [2 * math.pi * k / n for k in range(n)]  # az - yaw per finger
        self._turn_cache: tuple | None = None  # _turned()'s last (yaw, angles) and result
        self._placed: tuple | None = None
        self._tool_array: np.ndarray | None = None  # tool_pos, made when first asked for
        self._angle_array: np.ndarray | None = None  # finger_angle, likewise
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
        self.set_gripper(np.array([0.0, 0.0, -0.5]), 0.0, np.full(g.finger_count, g.open_angle))
        mujoco.mj_forward(self.model, self.data)
        if settle:
            self.settle()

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
        # per berry, in scene order: id and half length (the centre is that far down the
        # body's local -z from the calyx), for the vectorised berry_centres()
        self._berry_ids = [b.id for b in self.scene.berries]
        self._berry_half = np.array([b.length / 2 for b in self.scene.berries])
        self.leaf_body = {lf.id: name(B, f"leaf{lf.id}") for lf in self.scene.leaves}
        self.loose_body = [name(B, f"loose{k}") for k in range(self.params.physics.loose_pool)]
        self.loose_of: dict[int, int] = {}  # berry id -> pool slot
        self._frames = None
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
        return dict(zip(self._berry_ids, self.berry_centres(), strict=True))

    def berry_centres(self) -> np.ndarray:
        """Centres [m] of every berry and flower, in scene order, shape ``(n, 3)``: the
        same numbers as :meth:`berry_position`, for all at once (``rot @ (0, 0, -h)`` is
        the rotation's third column times ``-h`` exactly: the other two products are
        zeros)."""
        bodies = self._frames
        if bodies is None:
            bodies = self._frames = np.array([self.berry_frame_body(i)
                                              for i in self._berry_ids], dtype=np.intp)
        d = self.data
        return d.xpos[bodies] + d.xmat[bodies][:, 2::3] * -self._berry_half[:, None]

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

    @property
    def tool_pos(self) -> np.ndarray:
        """The tool point [m] last placed: a new array after every placement elsewhere
        (made on first use; do not change it in place)."""
        if self._tool_array is None:
            self._tool_array = np.array(self._placed[:3])  # type: ignore[index]
        return self._tool_array

    @property
    def finger_angle(self) -> np.ndarray:
        """The finger angles [rad] last placed, like :attr:`tool_pos`."""
        if self._angle_array is None:
            self._angle_array = np.array(self._placed[4])  # type: ignore[index]
        return self._angle_array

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
        mocap bodies back at their model poses). New poses go straight into mjData's
        gripper and finger elements (the only mocap bodies; copies are kept for the next
        unchanged call and for :meth:`quiet_steps`).

        The quaternions are ``quat_yaw_pitch`` written out: with ``qz = (cz, 0, 0, sz)``
        and ``qy = (cp, 0, sp, 0)``, ``qz * qy = (cz cp, -sz sp, cz sp, sz cp)``; every
        other term of ``mju_mulQuat`` is a product with an exact zero, so the numbers are
        the same to the last bit."""
        key = (x, y, z, yaw, angles)
        if key == self._placed:
            pos_now, quat_now = self._written_mocap()
            self._data_mocap_pos[:] = pos_now
            self._data_mocap_quat[:] = quat_now
            return
        self._placed = key
        self._tool_array = self._angle_array = None  # new arrays when asked for
        self.tool_yaw = yaw
        pivot_z = z - self._pivot_below_tool
        offsets, quat = self._turned(yaw, angles)
        pos = [x, y, pivot_z]
        for dx, dy in offsets:
            pos += (x + dx, y + dy, pivot_z)
        self._data_pos_flat[self._pos_slots] = pos
        self._data_quat_flat[self._quat_slots] = quat
        self._unsaved_mocap = (pos, quat)

    def _written_mocap(self) -> tuple[np.ndarray, np.ndarray]:
        """The whole mocap position and quaternion arrays as :meth:`_place` last wrote
        them into mjData (its copies are brought up to date only when asked for)."""
        unsaved = self._unsaved_mocap
        if unsaved is not None:
            self._mocap_pos.reshape(-1)[self._pos_slots] = unsaved[0]
            self._mocap_quat.reshape(-1)[self._quat_slots] = unsaved[1]
            self._unsaved_mocap = None
        return self._mocap_pos, self._mocap_quat

    def _turned(self, yaw: float, angles: tuple[float, ...]
                ) -> tuple[list[tuple[float, float]], list[float]]:
        """The parts of the mocap poses that depend on the yaw and finger angles only:
        each finger pivot's offset ``(r cos az, r sin az)`` from the tool axis (``az = yaw
        + 2 pi k / n``) and the gripper's then each finger's quaternion, flat. Kept while
        ``yaw`` and ``angles`` are the same numbers (recomputed whenever one of them is
        zero, whose sign ``==`` ignores)."""
        key = (yaw, angles)
        cached = self._turn_cache
        if cached is not None and cached[0] == key and yaw != 0.0 and 0.0 not in angles:
            return cached[1], cached[2]
        r = self._geometry.pivot_radius
        cos, sin = math.cos, math.sin
        cz, sz = cos(yaw / 2), sin(yaw / 2)
        quat = [cz * 1.0, -(sz * 0.0), cz * 0.0, sz * 1.0]
        offsets = []
        for turn, a in zip(self._finger_turn, angles, strict=True):
            az = yaw + turn  # yaw + 2 pi k / n
            offsets.append((r * cos(az), r * sin(az)))
            cz, sz = cos(az / 2), sin(az / 2)
            cp, sp = cos(a / 2), sin(a / 2)
            quat += (cz * cp, -(sz * sp), cz * sp, sz * cp)
        self._turn_cache = (key, offsets, quat)
        return offsets, quat

    # ----- sleeping -------------------------------------------------------------------

    def _enable_sleep(self) -> None:
        """Let plant trees at rest sleep (MuJoCo island sleeping; see
        ``PhysicsParams.sleep_tolerance``): a sleeping tree costs (almost) nothing per
        step and wakes when a gripper or awake geom touches it. The parked free bodies
        never sleep: they are moved by hand (a cut, a hold)."""
        m = self.model
        tol = self.params.physics.sleep_tolerance
        if tol <= 0:
            return
        m.opt.sleep_tolerance = tol
        never = int(mujoco.mjtSleepPolicy.mjSLEEP_NEVER)
        for body in self.loose_body:
            m.tree_sleep_policy[m.body_treeid[body]] = never
        m.opt.enableflags |= int(mujoco.mjtEnableBit.mjENBL_SLEEP)

    def wake(self, body: int) -> None:
        """Wake the tree of ``body`` if it sleeps (after its mass or collisions were
        changed by hand). MuJoCo has no call for it but wakes a sleeping tree whose
        velocity is not zero; a velocity of 1e-300 moves nothing."""
        m, d = self.model, self.data
        tree = int(m.body_treeid[body])
        if tree < 0 or d.tree_awake[tree]:
            return
        dof = int(m.tree_dofadr[tree])
        if d.qvel[dof] == 0.0:
            d.qvel[dof] = 1e-300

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

    def _log_contacts(self) -> None:
        """Gripper contacts of the step just taken: per-finger force and penetration, and
        per-berry :class:`ContactLog` records (only contacts with a gripper geom are looked
        at one by one). The per-finger sums and maxima run on plain floats, in contact
        order as before, and are written back once: the same IEEE operations as on the
        numpy elements."""
        d = self.data
        idx: list[int] = []
        if d.ncon:
            con = d.contact
            pairs = con.geom.tolist()
            grip = self._grip_lut
            idx = [i for i, (g1, g2) in enumerate(pairs) if grip[g1] or grip[g2]]
        ff, fp = self.finger_force, self.finger_penetration
        dirty = self._finger_dirty
        if not idx:
            if dirty:
                ff[:] = 0.0
                fp[:] = 0.0
                self._finger_dirty = False
            self.contacts.end_step(_NONE)
            return
        m = self.model
        force6 = self._force6
        contact_force = mujoco.mj_contactForce
        finger, berry = self._finger_lut, self._berry_lut
        dist = con.dist.tolist()
        if dirty:  # last step's values, reset to zero (below, or by the write-back)
            forces, depths = [0.0] * len(ff), [0.0] * len(fp)
        else:
            forces, depths = ff.tolist(), fp.tolist()
        fingers_hit = False
        touched: dict[int, float] = {}  # berry id -> the gripper's total force on it
        for i in idx:
            g1, g2 = pairs[i]
            contact_force(m, d, i, force6)
            f = abs(float(force6[0]))
            if grip[g1]:
                mine, other = g1, g2
            else:
                mine, other = g2, g1
            k = finger[mine]
            bid = berry[other]
            if k >= 0:
                fingers_hit = True
                forces[k] += f
                if bid >= 0:  # fruit resists a rigid finger; a thin stem is pushed aside
                    depths[k] = max(depths[k], -dist[i])
            if bid >= 0:
                touched[bid] = touched.get(bid, 0.0) + f
        if fingers_hit:
            self._finger_dirty = True
            ff[:] = forces
            fp[:] = depths
        elif dirty:
            ff[:] = 0.0
            fp[:] = 0.0
            self._finger_dirty = False
        t = float(d.time)
        dt = self._dt
        record = self.contacts.record
        for bid, total in touched.items():
            record(bid, total, t, dt)
        self.contacts.end_step(touched.keys())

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
        placed_pos, placed_quat = self._written_mocap()
        if not (np.array_equal(d.mocap_pos, placed_pos)
                and np.array_equal(d.mocap_quat, placed_quat)):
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
        self._enable_sleep()
        self.data.time = 0.0
        mujoco.mj_forward(self.model, self.data)
        self.contacts = ContactLog(load=self.params.damage.force)
