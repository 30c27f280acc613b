"""The simulated gripper (a :class:`harvester.hardware.Gripper`).

* Fingers: ``open``/``close`` start a sweep of every finger at ``1 / open_time_s`` (or
  ``close_time_s``) of the full range per second of simulated time; ``close(opening)``
  stops the sweep at that opening fraction (a partial close). A closing finger
  whose contact force reaches the motor's stall force
  (:attr:`~sim_drivers.params.GripperGeometry.stall_force`) stops there: an obstacle in
  its way (e.g. a second berry captured with the target) leaves the fingers not fully
  closed. ``finger_opening`` reports the most open finger: the fingers are closed by one
  cable motor, whose position read-back cannot reach "closed" while any finger is held
  open. A finger also stops when it would sink more than ``stall_penetration`` into a
  berry or flower (the kinematic finger stands in for a rigid one); a thin peduncle or
  stem does not stop it that way but is pushed aside (or, pinched, stalls it by force).
* Cutter: ``cut`` runs for ``cut_time_s``; then, if every finger is within
  ``cut_max_opening`` of closed (the blade works between the closed fingertips), every
  chain segment that crosses the cutter slot (a disc of ``slot_radius`` around the
  gripper axis just under the closed fingertips) is cut: its berry (or, for a truss
  stem, every berry below) is detached. With a finger held open the blade cuts nothing.
* Store: ``store`` takes ``store_time`` and then moves every cut berry the closed cup
  holds into the internal store in the housing (when they fit in ``store_capacity``;
  otherwise nothing moves): they leave the simulation and the IR sensors' view, and their
  mass stays with the gripper (:attr:`SimGripper.stored_mass`; the gripper is placed
  kinematically, so the payload changes no motion). ``unload`` empties the store after
  ``unload_time``; :attr:`SimGripper.unloaded` keeps what it delivered.
* IR: three reflective distance sensors on the cup wall at 120 degrees look at the axis,
  each over a cone of ``ir_fov``; a reading is ``1 - gap / ir_range`` (clipped to
  ``[0, 1]``, plus noise) where ``gap`` is the distance to the nearest berry or flower
  surface in the cone at the sensor's height, from the objects' true poses.
  ``berry_present`` needs two sensors above ``ir_present_level``; ``berry_offset`` is the
  centre of the circle through the three surface points (what the firmware would
  compute), zeros when no berry.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from harvester.config import GripperConfig
from harvester.hardware import CutterState, GripperReading
from sim_drivers.faults import FaultPlan
from sim_drivers.params import GripperGeometry
from sim_drivers.physics import World

#: Fingers closed at least this far (opening fraction) hold what the cutter cut.
HOLD_OPENING = 0.5


class SimGripper:
    """A simulated gripper driving the fingers of the gripper body in a :class:`World`."""

    def __init__(
        self,
        world: World,
        config: GripperConfig,
        geometry: GripperGeometry,
        clock: Callable[[], float],
        faults: FaultPlan,
        seed: int = 0,
        on_read: Callable[[], None] | None = None,
    ) -> None:
        self.world = world
        self.config = config
        self.geometry = geometry
        self._clock = clock
        self._on_read = on_read
        self.faults = faults
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x6219]))
        self.opening = np.ones(geometry.finger_count)  # 1 open, 0 closed
        self.target = 1.0  # the opening the fingers move to
        self._closing = False
        self._delay = 0.0
        self.cutter = CutterState.IDLE
        self._cut_left = 0.0
        self.cut_log: list[tuple[float, tuple[int, ...]]] = []  # (time, berry ids) per cut
        self.stored: list[int] = []  # berry ids in the internal store
        self.unloaded: list[int] = []  # berry ids the store delivered, in order
        self._store_left: float | None = None  # time until a store (or unload) is done
        self._unload_left: float | None = None
        self.blocked = np.zeros(geometry.finger_count, dtype=bool)
        self._still: np.ndarray | None = None  # ``opening`` once later steps leave it as is
        # a stall threshold that zero force/penetration already reaches: never skip a step
        self._stall_at_zero = geometry.stall_force <= 0 or geometry.stall_penetration < 0
        self._poses: tuple | None = None  # sensor_poses() of the last tool pose
        self._view: tuple | None = None  # (yaw, _sensor_view(yaw), its rays or None)
        self._sensor_turn = 2 * math.pi * np.arange(3) / 3  # sensor azimuths after the first
        self._below_tool = np.array([0.0, 0.0, -geometry.ir_height])  # sensors from tool
        self._unretired: tuple | None = None  # (retired ids, mask of the others)
        self._any_near = False  # whether _gap_distances found an object at the sensors' height
        n = max(1, geometry.ir_rays)
        spread = np.linspace(-geometry.ir_fov / 2, geometry.ir_fov / 2, n) if n > 1 \
            else np.zeros(1)
        self._ray_cos, self._ray_sin = np.cos(spread), np.sin(spread)
        # the IR sensors' view of every berry and flower, in scene order (see _gaps)
        berries = world.scene.berries
        self._ir_ids = np.array([b.id for b in berries], dtype=np.int64)
        self._ir_half = np.array([b.length / 2 for b in berries])
        self._ir_radius = np.array([b.diameter / 2 if not b.is_flower else b.diameter * 0.3
                                    for b in berries])
        self._ir_half_list, self._ir_radius_list = self._ir_half.tolist(), self._ir_radius.tolist()

    # ----- Gripper protocol -----------------------------------------------------------

    def open(self) -> None:
        self.world.release()  # what the closed cup held falls out as the fingers open
        self.target = 1.0
        self._closing = False
        self._delay = self.faults.gripper_delay
        self.blocked[:] = False
        self._still = None

    def close(self, opening: float = 0.0) -> None:
        self.target = min(1.0, max(0.0, float(opening)))
        self._closing = True
        self._delay = self.faults.gripper_delay
        self.blocked[:] = False
        self._still = None

    def cut(self) -> None:
        if self.cutter is CutterState.CUTTING:
            return
        self.cutter = CutterState.CUTTING
        self._cut_left = self.config.cut_time_s + self.faults.gripper_delay

    def store(self) -> None:
        if self._store_left is None:
            self._store_left = self.geometry.store_time + self.faults.gripper_delay

    def unload(self) -> None:
        if self._unload_left is None:
            self._unload_left = self.geometry.unload_time + self.faults.gripper_delay

    @property
    def stored_mass(self) -> float:
        """Mass of the berries in the store [kg]."""
        return sum(self.world.scene.berry(bid).mass for bid in self.stored)

    def read(self) -> GripperReading:
        if self._on_read is not None:
            self._on_read()
        ir = self.ir_readings()
        f = self.faults
        if f.ir_noise > 0 or f.ir_stuck:
            ir = f.apply_ir(ir)
        # (else apply_ir would return a copy of ``ir`` clipped to [0, 1], where it is)
        present, offset = self._estimate(ir)
        # max of plain floats: np.max's value (openings are in [0, 1], never nan or -0.0)
        return GripperReading(
            ir=ir, berry_present=present, berry_offset=offset,
            finger_opening=max(self.opening.tolist()), cutter=self.cutter,
            timestamp=self._clock(), fault=self.faults.gripper_fault,
            stored=len(self.stored),
        )

    # ----- simulation -----------------------------------------------------------------

    def update(self, dt: float) -> None:
        """Advance fingers and cutter by ``dt`` seconds (called every physics step)."""
        if self._delay > 0:
            self._delay -= dt
        elif self.opening is not self._still or self._feels_force():
            self._move_fingers(dt)
        if self.cutter is CutterState.CUTTING:
            self._cut_left -= dt
            if self._cut_left <= 0:
                self._finish_cut()
        if self._store_left is not None:
            self._store_left -= dt
            if self._store_left <= 0:
                self._store_left = None
                self._finish_store()
        if self._unload_left is not None:
            self._unload_left -= dt
            if self._unload_left <= 0:
                self._unload_left = None
                self.unloaded.extend(self.stored)
                self.stored = []
        # the robot places the gripper body (tool pose and these finger angles) next

    @property
    def fingers_still(self) -> bool:
        """Whether further steps leave the fingers where they are until a new command or a
        finger contact (all open, or every finger closed or stalled), with no command delay,
        cut, store or unload pending."""
        return (self.opening is self._still and self._delay <= 0
                and self.cutter is not CutterState.CUTTING and not self._feels_force()
                and self._store_left is None and self._unload_left is None)

    def _feels_force(self) -> bool:
        """Closing with a finger contact in the last step (which may stall a finger)."""
        return self._closing and (self.world._finger_dirty or self._stall_at_zero)

    def _move_fingers(self, dt: float) -> None:
        """One step of the finger sweep. When the fingers are fully open (opening) or every
        finger is closed or stalled with no contact force on it (closing), later steps
        would not change them: ``self._still`` then marks ``opening`` as settled so those
        steps are skipped; a contact force (closing) or a new command clears it."""
        if not self._closing:
            new = np.minimum(1.0, self.opening + dt / self.config.open_time_s)
            self.opening = new
            if new.min() >= 1.0:
                self._still = new
            return
        force = self.world.finger_force
        depth = self.world.finger_penetration
        g = self.geometry
        moving = False
        for k in range(len(self.opening)):
            if force[k] >= g.stall_force or depth[k] > g.stall_penetration:
                self.blocked[k] = True
            if not self.blocked[k] and self.opening[k] > self.target:
                step = dt / self.config.close_time_s
                self.opening[k] = max(self.target, self.opening[k] - step)
                if self.opening[k] > self.target:
                    moving = True
        if not moving:
            self._still = self.opening

    def _finish_store(self) -> None:
        """The held berries drop into the store, if they all fit."""
        held = self.world.held
        if held and len(self.stored) + len(held) <= self.geometry.store_capacity:
            self.stored.extend(self.world.release())

    def cutter_centre(self) -> np.ndarray:
        """Centre of the cutter slot [m] (arm frame)."""
        g = self.geometry
        pivot_z = self.world.tool_pos[2] - g.pivot_below_tool
        z = pivot_z + g.tip_offset(0.0)[1] - g.cutter_below_tip
        return np.array([self.world.tool_pos[0], self.world.tool_pos[1], z])

    def inside_cup(self) -> list[int]:
        """Ids of the berries/flowers whose centre is inside the cup (above the palm,
        within the finger circle, below the closed fingertips)."""
        g = self.geometry
        w = self.world
        pivot_z = w.tool_pos[2] - g.pivot_below_tool
        top = pivot_z + g.tip_offset(0.0)[1]
        out = []
        for bid, c in w.berry_positions().items():
            if bid in w.retired:
                continue
            r = np.hypot(*(c[:2] - w.tool_pos[:2]))
            if r < g.pivot_radius and pivot_z < c[2] < top:
                out.append(bid)
        return out

    def _finish_cut(self) -> None:
        if self.faults.cutter_jam:
            self.faults.cutter_jam = False
            self.cutter = CutterState.JAMMED
            return
        if float(np.max(self.opening)) <= self.geometry.cut_max_opening:
            segs = self.world.segments_through_disc(self.cutter_centre(),
                                                    self.geometry.slot_radius)
        else:  # a finger held open: the blade closes on nothing
            segs = []
        ids = sorted({bid for s in segs for bid in s.cuts})
        new = self.world.detach(set(ids))
        self.cut_log.append((self._clock(), tuple(sorted(new))))
        self.cutter = CutterState.DONE
        if float(np.max(self.opening)) <= HOLD_OPENING:  # a closed cup holds what it cut
            for bid in sorted(new & set(self.inside_cup())):
                self.world.hold(bid)

    # ----- IR -------------------------------------------------------------------------

    def sensor_poses(self) -> tuple[np.ndarray, np.ndarray]:
        """(positions (3, 3), unit look directions (3, 3)) of the IR sensors [m] (a
        function of the tool pose only: kept until the gripper is placed elsewhere, which
        gives ``world.tool_pos`` a new array)."""
        tool, yaw = self.world.tool_pos, self.world.tool_yaw
        cached = self._poses
        if cached is not None and cached[0] is tool and cached[1] == yaw:
            return cached[2], cached[3]
        pos, look = self._sensor_poses(tool, yaw)
        self._poses = (tool, yaw, pos, look)
        return pos, look

    def _sensor_poses(self, tool: np.ndarray, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """``tool + wall * radial + (0, 0, -ir_height)`` and ``-radial``, the radial
        directions kept per yaw (see :meth:`_sensor_view`)."""
        wall_radial, look = self._sensor_view(yaw)
        pos = tool + wall_radial + self._below_tool
        return pos, look

    def _sensor_view(self, yaw: float) -> tuple[np.ndarray, np.ndarray]:
        """``wall * radial`` (3, 3) and the look directions ``-radial`` (3, 3) of the
        sensors at tool yaw ``yaw``: a function of ``yaw`` only, kept until it changes.
        (``yaw`` enters as ``yaw + pi / n``, which is the same number for ``0.0`` and
        ``-0.0``, so ``==`` is an exact test.)"""
        view = self._view
        if view is not None and view[0] == yaw:
            return view[1], view[2]
        g = self.geometry
        az = yaw + math.pi / g.finger_count + self._sensor_turn
        radial = np.zeros((3, 3))  # columns cos(az), sin(az), 0
        radial[:, 0] = np.cos(az)
        radial[:, 1] = np.sin(az)
        wall = g.pivot_radius - g.finger_radius
        look = -radial
        self._view = (yaw, wall * radial, look, None)
        return self._view[1], look

    def _view_rays(self, look: np.ndarray) -> np.ndarray:
        """``_ray_directions(look)``, kept with the :meth:`_sensor_view` that gave ``look``."""
        view = self._view
        if view is None or view[2] is not look:
            return self._ray_directions(look)
        if view[3] is None:
            self._view = (*view[:3], self._ray_directions(look))
        return self._view[3]

    def ir_readings(self) -> np.ndarray:
        """True readings (no noise or faults) from the objects' poses: ``clip(1 - gap /
        ir_range, 0, 1)``, plus the sensor noise, clipped again (on the three plain floats:
        the same IEEE operations and the same clip as numpy's on the arrays)."""
        g = self.geometry
        ir_range = g.ir_range
        ir = [_clip01(1.0 - gap / ir_range) for gap in self._gap_distances().tolist()]
        if g.ir_noise > 0:
            noise = self._rng.normal(0.0, g.ir_noise, (len(ir),)).tolist()
            ir = [_clip01(v + e) for v, e in zip(ir, noise, strict=True)]
        return np.array(ir)

    def _gaps(self) -> tuple[np.ndarray, np.ndarray]:
        """Distance [m] from each sensor to the nearest object surface in its cone, and
        the hit points on its axis (inf / nan where nothing within twice the cup radius).

        A sensor's cone (``ir_fov``) is sampled by ``ir_rays`` rays in the horizontal
        plane; its gap is the nearest hit of any of them. Each berry is a body of
        revolution about its axis, taken as vertical at the sensors' height: its
        cross-section there is a circle of radius ``a sqrt(1 - (dz / half)^2)`` (``a`` the
        equatorial radius, ``dz`` the height above the centre); a ray meets the nearest
        such circle in front of it. All berries and rays at once (numpy)."""
        gaps = self._gap_distances()
        if not self._any_near:
            return gaps, np.full((3, 3), np.nan)
        pos, look = self.sensor_poses()
        points = pos + look * np.where(np.isfinite(gaps), gaps, np.nan)[:, None]
        return gaps, points

    def _gap_distances(self) -> np.ndarray:
        """The gaps of :meth:`_gaps` without the hit points (what a reading needs); sets
        ``_any_near`` to whether any object is at the sensors' height."""
        pos, look = self.sensor_poses()
        w = self.world
        limit = 2 * self.geometry.pivot_radius
        z = pos[0, 2]
        centres = w.berry_centres()
        dz = z - centres[:, 2]
        near = np.abs(dz) < self._ir_half
        if w.retired:
            near &= self._not_retired(w.retired)
        idx = near.nonzero()[0]  # the same elements, in the same order, as ``[near]``
        self._any_near = len(idx) > 0
        if not self._any_near:
            return np.full(3, np.inf)
        # each near berry's cross-section radius a * sqrt(1 - (dz / half)^2), on plain
        # floats (a few berries): Python's ``**`` calls C pow(), as numpy's power with a
        # full exponent array does (not its ``x * x`` shortcut), and sqrt is IEEE's
        il = idx.tolist()
        dzl, halves, radii = dz.tolist(), self._ir_half_list, self._ir_radius_list
        rs = [radii[i] * math.sqrt(1.0 - (dzl[i] / halves[i]) ** 2.0) for i in il]
        rays = self._view_rays(look)  # (3, R, 2)
        rel = centres[idx, None, :2] - pos[None, :, :2]  # (B, 3, 2)
        along = np.einsum("bsj,srj->bsr", rel, rays)  # (B, 3, R)
        perp2 = np.einsum("bsj,bsj->bs", rel, rel)[:, :, None] - along**2
        rs2 = np.array([r * r for r in rs])[:, None, None]
        ok = (perp2 < rs2) & (along > 0)
        hit = along - np.sqrt(np.maximum(rs2 - perp2, 0.0))
        hit = np.where(ok & (hit >= 0) & (hit < limit), hit, np.inf)
        return hit.min(axis=(0, 2))

    def _not_retired(self, retired: set[int]) -> np.ndarray:
        """Mask of the berries (scene order) not in ``retired``, kept while it holds the
        same ids (``~np.isin(ids, retired)``, the same booleans)."""
        cached = self._unretired
        if cached is None or cached[0] != retired:
            cached = self._unretired = (frozenset(retired),
                                        ~np.isin(self._ir_ids, list(retired)))
        return cached[1]

    def _ray_directions(self, look: np.ndarray) -> np.ndarray:
        """Unit horizontal directions ``(3, R, 2)`` of the rays sampling each sensor's
        cone about its axis ``look``."""
        c, s = self._ray_cos, self._ray_sin  # (R,)
        lx, ly = look[:, 0:1], look[:, 1:2]  # (3, 1)
        rays = np.empty((3, len(c), 2))
        rays[:, :, 0] = lx * c - ly * s
        rays[:, :, 1] = lx * s + ly * c
        return rays

    def _estimate(self, ir: np.ndarray) -> tuple[bool, np.ndarray]:
        """Firmware-like estimate of presence and lateral offset from the readings."""
        g = self.geometry
        level = g.ir_present_level
        irl = ir.tolist()
        n_seen = sum(v > level for v in irl)  # np.count_nonzero(ir > level)
        if n_seen < 2:
            return False, np.zeros(2)
        pos, look = self.sensor_poses()
        axis = self.world.tool_pos[:2]
        if n_seen == len(irl):  # every sensor: the circle through the three surface points
            # pos + look * ((1 - ir) * ir_range) per sensor, on plain floats (the same
            # IEEE operations as on the arrays)
            r = g.ir_range
            pts = [(px + lx * ((1.0 - v) * r), py + ly * ((1.0 - v) * r)) for (px, py), (lx, ly), v
                   in zip(pos[:, :2].tolist(), look[:, :2].tolist(), irl, strict=True)]
            centre = _circumcentre(pts)
            if centre is not None and np.linalg.norm(centre - axis) < g.pivot_radius:
                return True, centre - axis
        seen = ir > level
        # two sensors: the berry is on their side, weighted by how strongly they see it
        wts = np.where(seen, ir, 0.0)
        direction = -(look[:, :2] * wts[:, None]).sum(axis=0)
        shift = g.pivot_radius * 0.3 * (wts.sum() / 3.0)
        n = np.linalg.norm(direction)
        return True, (direction / n * shift) if n > 1e-9 else np.zeros(2)


def _clip01(x: float) -> float:
    """``np.clip(x, 0.0, 1.0)`` of one float, to the bit (nan and -0.0 pass through)."""
    if x < 0.0:
        return 0.0
    return 1.0 if x > 1.0 else x


def _circumcentre(p: np.ndarray | list[tuple[float, float]]) -> np.ndarray | None:
    """Centre of the circle through three 2-D points (``None`` if collinear); on plain
    floats (the same IEEE operations as on numpy's float64 scalars, faster)."""
    (ax, ay), (bx, by), (cx, cy) = p.tolist() if isinstance(p, np.ndarray) else p
    d = 2 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    if abs(d) < 1e-12:
        return None
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / d
    uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / d
    return np.array([ux, uy])
