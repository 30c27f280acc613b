"""Scenario tests: whole harvest cycles on the simulated robot, asserting the states taken,
the outcome, the ground truth and the attempt records.

The hand-built scenes are in :mod:`sim_drivers.scenarios`; the seeded ones come from the
scene generator. Every run goes through :func:`harvester.app.run_harvest`, the same path as
``harvester run``.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import pytest

from harvester.app.compose import run_harvest
from harvester.app.evaluation.validation import field_controller
from harvester.app.report import phase_times
from harvester.config import Config
from harvester.planning.separation import plan_separation
from harvester.records import AttemptRecord, AttemptStore, Outcome
from harvester.stages import PHASES
from sim_drivers.robot import SimRobot

pytestmark = pytest.mark.slow

ATTEMPT_STATES = ["align", "separate.bottom_push", "separate.upward_zigzag"]


@dataclass
class Run:
    summary: dict[str, Any]
    states: list[str]
    records: list[AttemptRecord]
    robot: SimRobot
    seen: dict[str, Any] = field(default_factory=dict)

    def attempt_states(self, k: int = 0) -> list[str]:
        """The states of the ``k``-th attempt, from ``align`` to its end (exclusive of the
        next ``detect``)."""
        starts = [i for i, s in enumerate(self.states) if s == "align"]
        end = starts[k + 1] if k + 1 < len(starts) else len(self.states)
        tail = self.states[starts[k] : end]
        return tail[: tail.index("detect")] if "detect" in tail else tail


def harvest(
    tmp_path: Path,
    policy: str = "paper",
    config: Config | None = None,
    hook: Callable[[str, Any, SimRobot, dict[str, Any]], None] | None = None,
    **options: Any,
) -> Run:
    states: list[str] = []
    holder: dict[str, Any] = {}

    def on_enter(state: str, ctx: Any) -> None:
        states.append(state)
        robot = ctx.devices.simulator
        holder["robot"] = robot
        if hook is not None:
            hook(state, ctx, robot, holder)

    db = tmp_path / f"{policy}.db"
    warnings: list[str] = []
    mujoco.set_mju_user_warning(warnings.append)
    try:
        summary = run_harvest(
            config or Config(), backend="sim", policy=policy, db=db, options=options,
            on_enter=on_enter,
        )
    finally:
        mujoco.set_mju_user_warning(None)
    # MuJoCo warns, then resets the whole simulation, when it diverges: never in a harvest
    assert warnings == []
    with AttemptStore(db) as store:
        records = store.attempts()
    return Run(summary, states, records, holder["robot"], holder)


def assert_recorded(run: Run) -> None:
    """Every attempt is in the database, finished, with its stage outcomes."""
    assert len(run.records) == run.summary["attempts"]
    for rec in run.records:
        assert rec.outcome in (Outcome.SUCCESS, Outcome.FAILURE)
        assert rec.ended_at is not None and rec.manipulation_time_s is not None
        assert rec.stages["whole"].outcome is rec.outcome
        assert rec.occupancy is not None and np.asarray(rec.occupancy).shape == (4, 3, 3)
        # where the time went: every phase known and not negative, and the phases after
        # detection add up to the manipulation time (the clock is the simulator's)
        phases = phase_times(rec)
        assert phases is not None and set(phases) <= set(PHASES)
        assert all(v >= 0 for v in phases.values())
        assert phases.get("align", 0.0) > 0
        after = sum(v for k, v in phases.items() if k != "detect")
        assert after == pytest.approx(rec.manipulation_time_s, abs=1e-9)
        if rec.outcome is Outcome.SUCCESS:
            assert rec.failure_reason is None
            assert all(rec.stages[s].outcome is Outcome.SUCCESS for s in ("bottom", "central",
                                                                          "top"))
        else:
            assert rec.failure_reason is not None


def target_id(robot: SimRobot) -> int:
    """The scenario's target: the ripe berry nearest the scenario's target position."""
    from sim_drivers.scenarios import TARGET_CENTRE

    pos = robot.truth.berry_positions()
    ripe = [b.id for b in robot.world.scene.berries if b.ripe]
    return min(ripe, key=lambda i: float(np.linalg.norm(pos[i] - np.array(TARGET_CENTRE))))


# ----- hand-built scenes ------------------------------------------------------------------


def test_an_isolated_berry_is_picked_with_straight_moves(tmp_path: Path) -> None:
    run = harvest(tmp_path, scenario="isolated")
    assert run.summary["successes"] == 1 and run.summary["attempts"] == 1
    assert run.attempt_states() == [*ATTEMPT_STATES, "cut", "retreat"]
    assert run.summary["final_state"] == "done"
    plan = run.records[0].plan
    assert plan["bottom"]["kind"] == "none" and plan["top"] is None
    assert [c["kind"] for c in plan["central"]] == ["none", "none"]
    xy = np.asarray(plan["waypoints"])[:, :2]
    np.testing.assert_allclose(xy, np.broadcast_to(xy[0], xy.shape), atol=1e-9)  # vertical
    assert run.robot.truth.cut() == [target_id(run.robot)]
    assert_recorded(run)
    phases = phase_times(run.records[0])
    assert phases is not None and "top" not in phases  # no drag planned, none timed
    assert phases["bottom"] > 0 and phases["central"] > 0


def test_an_obstacle_below_triggers_the_push_the_planner_chose(tmp_path: Path) -> None:
    # the controller of the calibration: fingers closing 20 mm above the target
    run = harvest(tmp_path, scenario="obstacle_below", config=field_controller(Config()))
    rec = run.records[0]
    occupancy = np.asarray(rec.occupancy, dtype=bool)
    assert occupancy[3].any() and not occupancy[:3].any()
    assert run.attempt_states() == [*ATTEMPT_STATES, "cut", "retreat"]
    # the executed plan is the planner's own for the recorded target and occupancy
    lo, hi = (np.asarray(v) for v in rec.target["box"])
    expected = plan_separation(occupancy, lo, hi, field_controller(Config()).separation,
                               np.asarray(rec.plan["waypoints"])[0])
    assert rec.plan["bottom"]["kind"] == expected.bottom.kind == "single"
    np.testing.assert_allclose(rec.plan["bottom"]["direction"], expected.bottom.direction)
    assert rec.stages["bottom"].detail["kind"] == "single"
    assert run.summary["successes"] == 1
    assert run.robot.truth.cut() == [target_id(run.robot)]
    assert_recorded(run)
    # The default cutting height (8 mm) is the known cost of closing low: the obstacle's
    # peduncle runs up beside the target's, still inside the cutter slot 2 mm above the
    # calyx, and is cut with it (the grading's obstacle_cut, docs/effectiveness.md).
    (tmp_path / "low").mkdir()
    low = harvest(tmp_path / "low", scenario="obstacle_below")
    assert low.attempt_states() == [*ATTEMPT_STATES, "cut", "retreat"]
    assert low.records[0].plan["bottom"]["kind"] == "single"
    cut = low.robot.truth.cut()
    assert target_id(low.robot) in cut and len(cut) == 2


def test_an_obstacle_above_triggers_drag_and_push_back(tmp_path: Path) -> None:
    """Layer 1's central block occupied: the paper policy drags the target away and pushes
    it back (planned and executed as such). With the fingers closing at the drag's climb
    above the target (10 mm, the default) the cut berry is picked; the green berry resting
    4 mm above its calyx stays above the fingers. With the calibration's controller
    (closing 20 mm above) the drag does not save this attempt: the green berry is back
    over the cup after the push-back, all six fingertips close on it (the most open finger
    reads 0.19) and the attempt is aborted with nothing cut; without the drag the same
    happens. (Simulator version 1's three fingers, averaged, let the fingers "close"
    around it.)"""
    drag_points: list[np.ndarray] = []

    def watch_drag(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        ctx.on_cycle = ((lambda c, info: drag_points.append(info.point))
                        if state == "separate.drag" else None)

    picked = harvest(tmp_path, scenario="obstacle_above")
    assert picked.attempt_states() == [*ATTEMPT_STATES, "separate.drag", "cut", "retreat"]
    assert picked.summary["successes"] == 1
    assert picked.robot.truth.cut() == [target_id(picked.robot)]
    (tmp_path / "high").mkdir()
    run = harvest(tmp_path / "high", scenario="obstacle_above", hook=watch_drag,
                  config=field_controller(Config()))
    rec = run.records[0]
    occupancy = np.asarray(rec.occupancy, dtype=bool)
    assert occupancy[0, 1, 1]  # layer 1, C_C
    assert run.attempt_states() == [*ATTEMPT_STATES, "separate.drag", "cut", "abort"]
    assert rec.plan["stages"][-2:] == ["top", "top"]
    drag, back = np.asarray(rec.plan["waypoints"])[-2:]
    axis = np.asarray(rec.plan["waypoints"])[-3]
    assert np.linalg.norm(drag[:2] - axis[:2]) == pytest.approx(Config().separation.l)
    np.testing.assert_allclose(back[:2], axis[:2])  # pushed back onto the axis
    assert drag[2] > axis[2] and back[2] > drag[2]  # both steps rise
    # corners are blended by default, but the drag comes to rest at its turn
    pts = np.asarray(drag_points)
    k = int(np.argmin(np.linalg.norm(pts - drag, axis=1)))
    assert np.linalg.norm(pts[k] - drag) < 1e-6
    assert np.linalg.norm(pts[k + 1] - pts[k]) < 1e-6
    assert run.summary["successes"] == 0
    assert run.summary["failure_reasons"] == {"fingers_not_closed": 1}
    assert run.robot.truth.cut() == []  # the cutter does not cut with a finger held open
    assert_recorded(run)
    phases = phase_times(rec)
    assert phases is not None and phases["top"] > 0  # the drag and the push-back, timed
    # the fingers stalled on the green berry: known when they stopped, not at the timeout
    timeout = Config().harvest.sensor_timeout_s
    assert phases["sensor_wait"] < timeout - 0.5
    (tmp_path / "waited").mkdir()
    high = field_controller(Config())
    waited = harvest(tmp_path / "waited", scenario="obstacle_above",
                     config=dataclasses.replace(high, gripper=dataclasses.replace(
                         high.gripper, stall_window_s=0.0)))
    assert waited.summary["failure_reasons"] == {"fingers_not_closed": 1}
    assert waited.robot.truth.cut() == []
    assert phase_times(waited.records[0])["sensor_wait"] >= timeout
    straight = harvest(tmp_path, policy="none", scenario="obstacle_above", config=high)
    assert straight.summary["failure_reasons"] == {"fingers_not_closed": 1}
    assert "separate.drag" not in straight.states


def test_a_swinging_berry_is_realigned(tmp_path: Path) -> None:
    """The berry swings (as after an earlier pick shook the plant) while the arm travels
    below it: alignment re-localises it until it has settled."""

    def shake(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        if state == "align" and "shaken" not in seen:
            seen["shaken"] = True
            body = robot.world.berry_frame_body(target_id(robot))
            robot.world.data.xfrc_applied[body, :3] = (0.0, 0.25, 0.0)  # N, towards the table
            robot.advance(0.05)
            robot.world.data.xfrc_applied[body, :3] = 0.0

    run = harvest(tmp_path, hook=shake, scenario="isolated")
    rec = run.records[0]
    corrections = rec.stages["align"].detail["corrections_mm"]
    tol_mm = Config().harvest.align_tolerance * 1000
    assert len(corrections) >= 2 and corrections[0] > tol_mm >= corrections[-1]
    assert run.summary["successes"] == 1
    assert run.robot.truth.cut() == [target_id(run.robot)]
    assert_recorded(run)


def test_an_attempt_stores_its_aligned_picture_without_an_extra_capture(
    tmp_path: Path,
) -> None:
    """The ``aligned`` picture is the last alignment frame with the settled target box and
    the occupancy its plan was made from drawn over it; no frame is captured for it."""
    import cv2

    from harvester.perception.overlay import attempt_picture

    def after_align(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        if state == "separate.bottom_push" and "picture" not in seen:
            frame, target = ctx.frame, ctx.attempt.target
            seen["frame_id"], seen["captures"] = frame.frame_id, robot.camera.frame_count
            seen["picture"] = attempt_picture(
                frame.rgb, frame.intrinsics, ctx.devices.camera_to_arm,
                (target.box.lo, target.box.hi), target.occupancy,
            )
            seen["plain"] = attempt_picture(
                frame.rgb, frame.intrinsics, ctx.devices.camera_to_arm, None, None
            )

    run = harvest(tmp_path, hook=after_align, scenario="obstacle_below")
    rec = run.records[0]
    corrections = rec.stages["align"].detail["corrections_mm"]
    # One detection frame, one per alignment step, and the picture is on the last of them.
    assert run.seen["captures"] == 1 + len(corrections) == run.seen["frame_id"]
    with AttemptStore(tmp_path / "paper.db", readonly=True) as store:
        image = store.image(rec.id)
        assert [i.kind for i in store.images(rec.id)] == ["aligned"]
    assert image is not None and (image.width, image.height) == (960, 540)
    full = cv2.cvtColor(cv2.imdecode(np.frombuffer(image.jpeg, np.uint8), 1), cv2.COLOR_BGR2RGB)
    thumb = cv2.imdecode(np.frombuffer(image.thumb, np.uint8), 1)
    assert full.shape == (540, 960, 3) and thumb.shape == (135, 240, 3)
    expected = run.seen["picture"].astype(float)
    assert np.abs(full - expected).mean() < 3.0  # that picture, up to the JPEG's loss
    drawn = np.any(run.seen["picture"] != run.seen["plain"], axis=2)  # the overlay's pixels
    assert drawn.sum() > 500
    off_overlay = np.abs(full - run.seen["plain"].astype(float))[drawn].mean()
    assert np.abs(full - expected)[drawn].mean() < off_overlay / 3  # the overlay is there
    assert np.asarray(rec.occupancy, dtype=bool)[3].any()  # blocks of layer 4 drawn


def test_an_injected_sensor_fault_aborts_safely_and_the_next_target_is_tried(
    tmp_path: Path,
) -> None:
    def fault(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        if state == "separate.upward_zigzag" and "stuck" not in seen:
            seen["stuck"] = True
            robot.faults.ir_stuck = {0: 0.0, 1: 0.0, 2: 0.0}  # every IR sensor blind
        if state == "abort":
            robot.faults.ir_stuck = {}
        if state == "detect" and "stuck" in seen and "after" not in seen:
            seen["after"] = {
                "tool": ctx.tool_point(),
                "opening": ctx.devices.gripper.read().finger_opening,
                "arm": ctx.devices.arm.read_state(),
                "travel": ctx.travel_height(),
                "lowest": min(p[2] for p in robot.truth.berry_positions().values()),
            }

    run = harvest(tmp_path, hook=fault, scenario="two_ripe")
    first, second = run.records
    assert first.failure_reason == "berry_not_entered" and first.failure_stage == "central"
    assert run.attempt_states(0) == [*ATTEMPT_STATES, "abort"]
    after = run.seen["after"]
    # retreated below the plants: to the travel height, below every berry
    assert after["tool"][2] <= after["travel"] + 1e-3
    assert Config().harvest.safe_z <= after["travel"] < after["lowest"] - 0.02
    assert after["opening"] > 0.9 and not after["arm"].fault and not after["arm"].estop
    assert np.all(np.abs(after["arm"].velocity) < 5e-3)  # at rest (servo lag settling)
    assert second.outcome is Outcome.SUCCESS  # the next target is attempted (and picked)
    assert run.summary["attempts"] == 2 and run.summary["final_state"] == "done"
    assert_recorded(run)


def test_a_frame_one_row_short_during_align_aborts_and_retreats(tmp_path: Path) -> None:
    """A camera frame one row short (a ``FrameError``) while re-localising the target: the
    attempt is aborted with a named reason, the arm retreats, nothing escapes the machine."""

    def shorten(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        if state == "align" and "short" not in seen:
            seen["short"] = True
            camera = ctx.devices.camera
            capture = camera.capture

            def once() -> Any:
                camera.capture = capture
                frame = capture()
                return dataclasses.replace(frame, rgb=frame.rgb[:-1], depth=frame.depth[:-1])

            camera.capture = once
        if state == "detect" and "short" in seen and "after" not in seen:
            seen["after"] = {"tool": ctx.tool_point(), "arm": ctx.devices.arm.read_state(),
                             "travel": ctx.travel_height(),
                             "lowest": min(p[2] for p in robot.truth.berry_positions().values())}

    run = harvest(tmp_path, hook=shorten, scenario="isolated")
    (rec,) = run.records
    assert rec.failure_reason == "bad_frame" and rec.failure_stage == "before"
    assert run.attempt_states(0) == ["align", "abort"]
    after = run.seen["after"]
    # retreated below the plants: to the travel height, below every berry
    assert after["tool"][2] <= after["travel"] + 1e-3
    assert Config().harvest.safe_z <= after["travel"] < after["lowest"] - 0.02
    assert not after["arm"].fault and not after["arm"].estop
    assert run.summary["final_state"] == "done" and run.robot.truth.cut() == []
    assert_recorded(run)


def test_an_emergency_stop_ends_in_fault(tmp_path: Path) -> None:
    def press(state: str, ctx: Any, robot: SimRobot, seen: dict[str, Any]) -> None:
        if state == "separate.upward_zigzag":
            robot.arm.press_estop()

    run = harvest(tmp_path, hook=press, scenario="isolated")
    assert run.states[-1] == "fault" and run.summary["final_state"] == "fault"
    assert "emergency" in run.summary["fault"]
    (rec,) = run.records
    assert rec.outcome is Outcome.FAILURE and rec.failure_reason == "emergency_stop"
    assert run.robot.arm.at_rest and run.robot.truth.cut() == []
    assert_recorded(run)


# ----- a seeded plant ----------------------------------------------------------------------


def test_a_seeded_plant_section_every_attempt_recorded(tmp_path: Path) -> None:
    config = Config()
    config = dataclasses.replace(
        config, harvest=dataclasses.replace(config.harvest, max_attempts=3)
    )
    run = harvest(tmp_path, config=config, seed=2, cultivar="malling_centenary")
    assert run.summary["attempts"] == 3 and run.summary["final_state"] == "done"
    assert_recorded(run)
    cut = set(run.robot.truth.cut())
    ripe = {b.id for b in run.robot.world.scene.berries if b.ripe}
    assert run.summary["successes"] == len(cut & ripe)  # what it reports is what it picked
