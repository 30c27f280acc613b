"""Cutting, holding and releasing berries in the simulated world.

A cut hands the berry over to one of a few parked free bodies (same shape, mass, pose and
velocity) and removes the attached one from collisions and from the chain's load, so the
berry falls and the stump springs back; a berry cut inside the closed cup is carried with
the gripper until the fingers open; a cut berry that falls out of reach, is delivered or
is dropped leaves the simulation and its free body is parked for the next cut.

:class:`Grasping` holds these operations for :class:`~sim_drivers.physics.World`, whose
model, data and indices they act on.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import mujoco
import numpy as np

from sim_drivers.params import SimParams
from sim_drivers.physics.model import Segment, berry_semi_axes
from sim_drivers.scene import Scene


class Grasping:
    """Cutting (:meth:`detach`), carrying (:meth:`hold`) and letting go (:meth:`release`)
    of berries; mixed into :class:`~sim_drivers.physics.World`, which provides the
    attributes declared here and :meth:`body_pose`."""

    scene: Scene
    params: SimParams
    model: mujoco.MjModel
    data: mujoco.MjData
    segments: list[Segment]
    cut_ids: set[int]
    retired: set[int]
    held: dict[int, tuple[np.ndarray, np.ndarray]]
    loose_of: dict[int, int]
    loose_body: list[int]
    berry_body: dict[int, int]
    gripper_mocap: int
    geom_berry: np.ndarray
    _berry_lut: list[int]
    _slot_berry: list[int | None]
    _slot_age: list[float]
    wake: Callable[[int], None]
    _frames: np.ndarray | None  # World.berry_centres' bodies, None when loose_of changed
    detach_listeners: list[Callable[[frozenset[int]], None]]

    #: m: a cut berry falling below this has dropped out of reach of the arm (whose tool
    #: works at z >= 0) to the ground; it leaves the simulation (there is no floor).
    FALLEN_Z = -0.2

    def _retire_fallen(self) -> None:
        d = self.data
        for bid, slot in list(self.loose_of.items()):
            if bid not in self.held and d.xpos[self.loose_body[slot], 2] < self.FALLEN_Z:
                self._park(bid, slot)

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
        """Cut ``berry_ids`` free of their peduncles; returns the ones newly detached
        (and tells the ``detach_listeners`` about them)."""
        new = set()
        for bid in sorted(berry_ids):
            if bid not in self.cut_ids:
                self._release(bid)
                self.cut_ids.add(bid)
                new.add(bid)
        if new:
            for listener in self.detach_listeners:
                listener(frozenset(new))
        return new

    def remove(self, berry_ids: set[int] | frozenset[int] | tuple[int, ...]) -> set[int]:
        """Take ``berry_ids`` out of this world at once, as cut and gone: what another
        arm cut in its own world of the same row (:mod:`sim_drivers.row`). The attached
        berry leaves the collisions and (all but a stump) the chain's load, so its stump
        springs back as after a cut here; the camera and the IR sensors no longer see it
        (it is retired). No free body is used and no listener is told. Returns the ids
        newly removed."""
        m = self.model
        new = set()
        for bid in sorted(berry_ids):
            if bid in self.cut_ids or bid not in self.berry_body:
                continue
            body = self.berry_body[bid]
            bgeom = int(m.body_geomadr[body])
            m.geom_contype[bgeom] = 0
            m.geom_conaffinity[bgeom] = 0
            scale = self.params.physics.stump_mass / max(float(m.body_mass[body]), 1e-9)
            m.body_mass[body] = self.params.physics.stump_mass
            m.body_inertia[body] = m.body_inertia[body] * min(scale, 1.0)
            self.wake(body)
            self.geom_berry[bgeom] = -1
            self.cut_ids.add(bid)
            self.retired.add(bid)
            new.add(bid)
        if new:
            self._berry_lut = self.geom_berry.tolist()
            self._frames = None
            mujoco.mj_forward(m, self.data)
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
        self._frames = None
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
            self._frames = None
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
        a, c = berry_semi_axes(b)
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
        self.wake(body)  # the stump springs back
        self.geom_berry[lgeom] = bid
        self.geom_berry[bgeom] = -1
        self._berry_lut = self.geom_berry.tolist()
        self._slot_berry[k] = bid
        self._slot_age[k] = self.time
        self.loose_of[bid] = k
        self._frames = None
        mujoco.mj_forward(m, d)
