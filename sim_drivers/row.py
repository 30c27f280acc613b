"""Several arms on one bench: a longer plant row, one simulated robot per arm.

The row is one seeded scene (:func:`row_scene`): the usual bench made longer by the arms'
spacing, with the plants that fit on it (the generator's usual rule: 7 plants for two arms
0.60 m apart, where one arm's section has 4). Arm ``k``'s base sits ``k * arm_spacing``
along the row (``+x``) from arm 0's; the row frame is arm 0's arm frame.

What is simulated, and what is not (the single-arm simulator has one gripper per MuJoCo
world; putting two in one world is a larger change than this part of issue #20):

* every arm has its **own MuJoCo world of the whole row** in its own arm frame (the scene
  shifted by its base), with its own gripper, camera (each sees the row from its base),
  servos, IR sensors and faults;
* **cuts are shared**: whatever an arm's cutter detaches in its world is removed at once
  from every other arm's world (:meth:`World.remove`: gone for the camera, the IR
  sensors and the collisions, its stump springs back);
* **pushes are not shared**: a plant pushed or swung by one arm's gripper stays as it was
  in the other arms' worlds, and no camera sees the other arm's gripper. The coordinator
  keeps the arms' working points at least the clearance apart along the row (0.25 m by
  default), which makes a push that reaches the other arm's berries unlikely; how much this
  approximation changes has not been measured;
* time is one clock: :class:`Lockstep` runs each arm's controller in its own thread, one
  thread at a time, always the arm that is furthest behind in simulated time, so both
  arms move concurrently in simulated time and every run is deterministic;
* every time an arm's simulation advances (each control cycle while it moves), its tool
  point and elbow are sampled in the row frame (:class:`Track`), so the clearance between
  the arms can be checked per control cycle afterwards (:func:`clearance_report`).

The default single-arm simulator is untouched: none of this runs unless a row is built.
"""

from __future__ import annotations

import dataclasses
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvester.config import Config
from harvester.hardware import Devices
from sim_drivers.params import BenchLayout, SimParams
from sim_drivers.robot import SimRobot
from sim_drivers.scene import Scene, generate_scene, shifted

#: m between consecutive arm bases along the row: the arms' reaches overlap by about
#: 0.2 m (a SCARA of 0.30 + 0.25 m reaches about +-0.3 m along the row at the berries'
#: depth), so a berry there can be handed over from one arm to the other.
ARM_SPACING = 0.60


@dataclass(frozen=True)
class RowLayout:
    """``arms`` arms, their bases ``arm_spacing`` [m] apart along the row."""

    arms: int = 2
    arm_spacing: float = ARM_SPACING

    def __post_init__(self) -> None:
        if self.arms < 1:
            raise ValueError(f"a row needs at least one arm, got {self.arms}")
        if not self.arm_spacing > 0:
            raise ValueError(f"arm_spacing must be positive, got {self.arm_spacing}")

    def base_x(self, arm: int) -> float:
        """Where arm ``arm``'s base is along the row (row frame = arm 0's frame) [m]."""
        return arm * self.arm_spacing

    def bench(self, base: BenchLayout) -> BenchLayout:
        """``base`` with the row and the table longer by the arms' spread (the table stays
        centred on the arm in every arm frame, so it is longer by the spread each way)."""
        spread = (self.arms - 1) * self.arm_spacing
        return dataclasses.replace(base, row_half_width=base.row_half_width + spread / 2,
                                   table_half_width=base.table_half_width + spread)

    def params(self, base: SimParams | None = None) -> SimParams:
        """The simulator parameters of the row (``base``'s, with :meth:`bench`)."""
        base = base if base is not None else SimParams()
        return dataclasses.replace(base, bench=self.bench(base.bench))


def row_scene(seed: int, cultivar: str, layout: RowLayout,
              params: SimParams | None = None) -> Scene:
    """The seeded scene of the whole row, in arm 0's frame."""
    p = layout.params(params)
    scene = generate_scene(seed, cultivar, bench=p.bench, physics=p.physics)
    return shifted(scene, (layout.arms - 1) * layout.arm_spacing / 2)


@dataclass
class Track:
    """One arm's samples in the row frame: simulated time [s], tool point and elbow
    (joint 2's axis) [m], one sample every time its simulation advanced."""

    times: list[float] = field(default_factory=list)
    tool: list[tuple[float, float, float]] = field(default_factory=list)
    elbow: list[tuple[float, float]] = field(default_factory=list)


class SimRow:
    """The robots of one row (arm ``k`` built from the row scene shifted by its base and
    ``configs[k]``), their cuts mirrored into each other's worlds, their tracks sampled."""

    def __init__(self, seed: int, cultivar: str, layout: RowLayout,
                 configs: Sequence[Config], params: SimParams | None = None) -> None:
        if len(configs) != layout.arms:
            raise ValueError(f"{layout.arms} arms need {layout.arms} configurations, "
                             f"got {len(configs)}")
        self.seed, self.cultivar, self.layout = int(seed), cultivar, layout
        self.params = layout.params(params)
        self.scene = row_scene(seed, cultivar, layout, params)
        self.robots: list[SimRobot] = []
        self.tracks: list[Track] = [Track() for _ in range(layout.arms)]
        for k, cfg in enumerate(configs):
            scene = shifted(self.scene, -layout.base_x(k))
            robot = SimRobot.from_scene(scene, cfg, self.params, seed=self.seed + 100_003 * k)
            self.robots.append(robot)
        for k, robot in enumerate(self.robots):
            robot.world.detach_listeners.append(self._mirror(k))
            self._sampled(k, robot)
            self.sample(k)

    def _mirror(self, k: int) -> Callable[[frozenset[int]], None]:
        def mirror(ids: frozenset[int]) -> None:
            for j, other in enumerate(self.robots):
                if j != k:
                    other.world.remove(ids)
        return mirror

    def _sampled(self, k: int, robot: SimRobot) -> None:
        """Sample arm ``k`` after every advance of its simulation (the robot's own
        ``advance`` is wrapped on the instance: its arm, camera and polls call it there)."""
        inner = robot.advance

        def advance(dt: float) -> None:
            inner(dt)
            self.sample(k)
            if self.lockstep is not None:
                self.lockstep.step_done(k)

        robot.advance = advance  # type: ignore[method-assign]

    lockstep: Lockstep | None = None

    def sample(self, k: int) -> None:
        robot, track = self.robots[k], self.tracks[k]
        x0 = self.layout.base_x(k)
        tool = robot.world.tool_pos
        q1 = float(robot.arm.q[0])
        l1 = robot.config.arm.l1
        track.times.append(robot.time)
        track.tool.append((float(tool[0]) + x0, float(tool[1]), float(tool[2])))
        track.elbow.append((l1 * float(np.cos(q1)) + x0, l1 * float(np.sin(q1))))

    def devices(self, k: int) -> Devices:
        """Arm ``k``'s devices (as the ``sim`` backend builds them)."""
        robot = self.robots[k]
        return Devices(
            arm=robot.arm, gripper=robot.gripper, camera=robot.camera,
            camera_to_arm=robot.camera_to_arm, clock=lambda: robot.time,
            sleep=lambda dt: robot.advance(dt),
            name=f"sim:row:{self.cultivar}:{self.seed}:arm{k}", simulator=robot,
        )

    def run_together(self, jobs: Sequence[Callable[[], Any]]) -> list[Any]:
        """Run ``jobs[k]`` (arm ``k``'s controller) for every arm at once in simulated time
        (:class:`Lockstep`); their results in arm order."""
        self.lockstep = Lockstep([lambda r=r: r.time for r in self.robots])
        try:
            return self.lockstep.run(jobs)
        finally:
            self.lockstep = None


class Lockstep:
    """Runs one job per arm, each in its own thread, exactly one thread at a time: the
    arm whose simulated time is earliest (ties: the lower index) runs until its
    simulation next advances (:meth:`step_done`), then hands over. Every interaction
    between the arms (a mirrored cut, a message to the coordinator) therefore happens in
    one fixed order, and a run is deterministic."""

    def __init__(self, clocks: Sequence[Callable[[], float]]) -> None:
        self._clocks = list(clocks)
        self._cond = threading.Condition()
        self._done = [False] * len(self._clocks)
        self._turn: int | None = None

    def _next(self) -> int | None:
        live = [k for k, done in enumerate(self._done) if not done]
        return min(live, key=lambda k: (self._clocks[k](), k)) if live else None

    def step_done(self, k: int) -> None:
        """Arm ``k``'s simulation advanced: let the arm furthest behind run (it may be
        ``k`` again)."""
        with self._cond:
            self._turn = self._next()
            self._cond.notify_all()
            self._cond.wait_for(lambda: self._turn == k)

    def run(self, jobs: Sequence[Callable[[], Any]]) -> list[Any]:
        if len(jobs) != len(self._clocks):
            raise ValueError("one job per arm")
        results: list[Any] = [None] * len(jobs)
        errors: list[BaseException | None] = [None] * len(jobs)

        def work(k: int) -> None:
            with self._cond:
                self._cond.wait_for(lambda: self._turn == k)
            try:
                results[k] = jobs[k]()
            except BaseException as exc:  # handed to the caller below
                errors[k] = exc
            finally:
                with self._cond:
                    self._done[k] = True
                    self._turn = self._next()
                    self._cond.notify_all()

        threads = [threading.Thread(target=work, args=(k,), name=f"arm{k}", daemon=True)
                   for k in range(len(jobs))]
        with self._cond:
            self._turn = self._next()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for exc in errors:
            if exc is not None:
                raise exc
        return results


@dataclass(frozen=True)
class ClearanceReport:
    """The arms' tool points along the row, checked once per control cycle: how many
    cycles had two tool points closer than ``clearance`` along the row, how many separate
    spells those made, the closest they came along the row and in space, and the closest
    two elbows came (the links are not checked against the clearance: information)."""

    clearance: float
    cycles: int
    violations: int
    spells: int
    min_row_distance: float | None
    min_distance: float | None
    min_elbow_distance: float | None


def _held(track: Track, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A track's tool and elbow at each ``grid`` time (the last sample at or before it;
    the first sample before the track starts)."""
    times = np.asarray(track.times)
    i = np.clip(np.searchsorted(times, grid, side="right") - 1, 0, len(times) - 1)
    return np.asarray(track.tool)[i], np.asarray(track.elbow)[i]


def clearance_report(tracks: Sequence[Track], clearance: float, period: float,
                     until: float | None = None) -> ClearanceReport:
    """:class:`ClearanceReport` of ``tracks`` on a grid of ``period`` [s] (a control
    cycle) from 0 to ``until`` (default: the last sample of any track); an arm that has
    finished stays where its last sample put it."""
    ends = [t.times[-1] for t in tracks if t.times]
    end = until if until is not None else (max(ends) if ends else 0.0)
    grid = np.arange(0.0, end + period / 2, period)
    if len(tracks) < 2 or len(grid) == 0:
        return ClearanceReport(clearance, len(grid), 0, 0, None, None, None)
    held = [_held(t, grid) for t in tracks]
    bad = np.zeros(len(grid), dtype=bool)
    row_min = dist_min = elbow_min = np.inf
    for a in range(len(held)):
        for b in range(a + 1, len(held)):
            dx = np.abs(held[a][0][:, 0] - held[b][0][:, 0])
            bad |= dx < clearance
            row_min = min(row_min, float(dx.min()))
            dist_min = min(dist_min, float(np.linalg.norm(held[a][0] - held[b][0], axis=1).min()))
            elbow_min = min(elbow_min,
                            float(np.linalg.norm(held[a][1] - held[b][1], axis=1).min()))
    spells = int(np.count_nonzero(bad[1:] & ~bad[:-1]) + int(bad[0]))
    return ClearanceReport(clearance, len(grid), int(bad.sum()), spells, row_min, dist_min,
                           elbow_min)
