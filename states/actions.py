"""What the stages do with the hardware: straight moves with monitors, sensor waits.

A stage that cannot go on raises :class:`StageAbort` with a named reason (an
:class:`~harvester.errors.AttemptError`, like the perception's
:class:`~harvester.errors.FrameError`); a device fault or an e-stop surfaces as
:class:`~harvester.hardware.DeviceFault` / :class:`~harvester.hardware.EmergencyStop`. The
machine turns the first into ``abort`` (:func:`abort_reason` names it) and the others into
``fault``.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from harvester.errors import AttemptError, FrameError
from harvester.hardware import DeviceFault, EmergencyStop, GripperReading
from harvester.motion.executor import CycleInfo, ExecutionResult, Monitor, StopSource
from harvester.motion.scara import UnreachableError
from harvester.records import FailureReason
from states.context import Context


class StageAbort(AttemptError):
    """The attempt cannot go on; the arm is at rest (the executor braked)."""

    def __init__(self, reason: FailureReason, message: str) -> None:
        super().__init__(message)
        self.reason = reason
        self.message = message


def abort_reason(exc: AttemptError) -> FailureReason:
    """The recorded reason of an attempt ``exc`` ends: a :class:`StageAbort`'s own, a bad
    frame's ``bad_frame``; an attempt error that names none is a ``controller_error``."""
    if isinstance(exc, StageAbort):
        return exc.reason
    if isinstance(exc, FrameError):
        return FailureReason.BAD_FRAME
    return FailureReason.CONTROLLER_ERROR


#: The executor's stop sources that mean the arm (or its driver) failed.
_DEVICE_FAULTS = (StopSource.FAULT, StopSource.HARDWARE_ERROR, StopSource.SETPOINT_REFUSED)


#: The monitor reason with which a requested stop (``Context.stop_requested``) brakes.
STOP_REASON = "stop_requested"


class StopRequested(Exception):
    """A stop was requested (``Context.stop_requested``): the motion braked to rest, or
    never started. The machine retreats, records the attempt as interrupted, and ends."""


def stoppable(ctx: Context, monitor: Monitor | None) -> Monitor:
    """``monitor`` with a stop-request check first: a requested stop brakes the motion
    (unless the stop itself is being carried out). ``ctx.on_cycle`` sees every cycle."""

    def check(info: CycleInfo) -> str | None:
        if ctx.on_cycle is not None:
            ctx.on_cycle(ctx, info)
        if ctx.stop_requested.is_set() and not ctx.stopping:
            return STOP_REASON
        return None if monitor is None else monitor(info)

    return check


def move_through(
    ctx: Context,
    waypoints: np.ndarray,
    monitor: Monitor | None = None,
    reasons: dict[str, FailureReason] | None = None,
    stops: Sequence[int] = (),
) -> ExecutionResult:
    """Move from where the tool is now through ``waypoints`` ``(K, 3)`` in straight lines,
    passing corners at speed within ``motion.blend_tolerance`` except at the waypoints
    whose indices are in ``stops``, where the tool comes to rest.

    A monitor's stop reason (a ``FailureReason`` value) becomes a :class:`StageAbort`;
    faults and e-stops raise the hardware errors. ``ctx.before_motion`` sees the path first;
    a requested stop brakes the motion smoothly and raises :class:`StopRequested`.
    """
    start = ctx.tool_point()
    path = np.vstack([start, np.asarray(waypoints, dtype=float).reshape(-1, 3)])
    try:
        trajectory = ctx.planner.plan(path, stops=[i + 1 for i in stops])
    except UnreachableError as exc:
        raise StageAbort(FailureReason.UNREACHABLE, str(exc)) from None
    return _execute(ctx, trajectory, path, monitor)


def move_joint(ctx: Context, goal: np.ndarray, monitor: Monitor | None = None) -> ExecutionResult:
    """Move the tool to ``goal`` ``(3,)`` by a joint-interpolated move
    (:meth:`~harvester.motion.trajectory.TrajectoryPlanner.plan_joint`): the fastest way,
    for travel below the plants only, since the tool's ``(x, y)`` sweeps an arc (its height
    stays between the two ends). Stops, faults and monitors as :func:`move_through`."""
    goal = np.asarray(goal, dtype=float).reshape(3)
    start = ctx.tool_point()
    try:
        trajectory = ctx.planner.plan_joint(
            np.asarray(ctx.devices.arm.read_state().position, dtype=float), goal)
    except UnreachableError as exc:
        raise StageAbort(FailureReason.UNREACHABLE, str(exc)) from None
    return _execute(ctx, trajectory, np.vstack([start, goal]), monitor)


def _execute(ctx: Context, trajectory: object, path: np.ndarray,
             monitor: Monitor | None) -> ExecutionResult:
    """Run a planned move (``path``: the tool's start and waypoints, for
    ``ctx.before_motion``) and turn how it ended into the errors of :func:`move_through`."""
    if ctx.before_motion is not None:
        ctx.before_motion(ctx, path)
    if ctx.stop_requested.is_set() and not ctx.stopping:
        raise StopRequested("stop requested before the motion")
    result = ctx.executor.execute(trajectory, stoppable(ctx, monitor))  # type: ignore[arg-type]
    if result.completed:
        return result
    if result.source is StopSource.MONITOR and result.reason == STOP_REASON:
        raise StopRequested("stop requested: braked during the motion")
    if result.source is StopSource.ESTOP:
        raise EmergencyStop(result.reason or "emergency stop")
    if result.source in _DEVICE_FAULTS:
        raise DeviceFault(result.reason or result.source.value)
    reason_text = result.reason or "monitor"
    try:
        reason = FailureReason(reason_text)
    except ValueError:
        reason = FailureReason.SENSOR_FAULT
    raise StageAbort(reason, f"stopped during motion: {reason_text}")


def check_gripper(reading: GripperReading) -> None:
    """A gripper that reports a fault stops everything."""
    if reading.fault:
        raise DeviceFault(f"gripper: {reading.fault}")


def gripper_evidence(ctx: Context) -> dict[str, Any]:
    """One gripper reading and the tool point, as plain rounded numbers for a record:
    ``tool_mm``, ``opening`` (the most open finger), ``berry_present``, ``offset_mm``,
    ``ir`` (each sensor's reading), ``cutter``, ``stored``."""
    r = ctx.devices.gripper.read()
    return {
        "tool_mm": [round(float(v) * 1000, 1) for v in ctx.tool_point()],
        "opening": round(float(r.finger_opening), 3),
        "berry_present": bool(r.berry_present),
        "offset_mm": [round(float(v) * 1000, 1) for v in r.berry_offset],
        "ir": [round(float(v), 3) for v in r.ir],
        "cutter": r.cutter.value,
        "stored": int(r.stored),
    }


def wait_for(
    ctx: Context, done: Callable[[GripperReading], bool], timeout: float, period: float = 0.01
) -> GripperReading:
    """Poll the gripper until ``done(reading)`` or ``timeout`` seconds pass; the last
    reading either way."""
    dev = ctx.devices
    was = ctx.phases.enter("sensor_wait", dev.clock())
    try:
        deadline = dev.clock() + timeout
        reading = dev.gripper.read()
        while not done(reading) and dev.clock() < deadline:
            dev.sleep(period)
            reading = dev.gripper.read()
            check_gripper(reading)
    finally:
        ctx.phases.enter(was, dev.clock())
    return reading


#: How far [opening fraction] the fingers must have closed to have started: above float32
#: rounding (1e-7), below one control period's sweep (0.025 at close_time_s 0.4 s).
STARTED = 1e-4


def finger_stalled(
    times: Sequence[float], openings: Sequence[float], window: float, delta: float
) -> bool:
    """Whether closing fingers have stopped short: read ``openings`` at ``times`` (in time
    order, since the close command), they have started to move (fallen below the first
    reading, by more than :data:`STARTED` so that a wire's rounding is no move) and have
    covered less than ``delta`` in the last ``window`` seconds (from the latest reading at
    least ``window`` old to the newest). Fingers that have not started (a command delay, a
    finger held from the start) are not stalled: those wait out the timeout."""
    if window <= 0 or len(times) < 2:
        return False
    now, last = times[-1], openings[-1]
    if openings[0] - last <= STARTED:
        return False
    ref = None
    for t, o in zip(times, openings, strict=True):
        if t > now - window:
            break
        ref = o
    return ref is not None and ref - last < delta


def closed_or_stalled(ctx: Context, closed_at: float) -> Callable[[GripperReading], bool]:
    """A :func:`wait_for` condition for a close: the fingers at ``closed_at`` or below, or
    stalled on something (:func:`finger_stalled` with ``gripper.stall_window_s`` and
    ``stall_delta``), which the caller tells apart by the opening."""
    g = ctx.config.gripper
    clock = ctx.devices.clock
    times: list[float] = []
    openings: list[float] = []

    def done(r: GripperReading) -> bool:
        if r.finger_opening <= closed_at:
            return True
        times.append(clock())
        openings.append(r.finger_opening)
        return finger_stalled(times, openings, g.stall_window_s, g.stall_delta)

    return done


def gripper_monitor(
    ctx: Context,
    check: Callable[[GripperReading], FailureReason | None],
    hold_s: float = 0.0,
) -> Monitor:
    """A per-cycle monitor from a gripper check: the check's reason stops the motion once it
    has held for ``hold_s`` seconds without a break (0: at once). A gripper fault always
    stops at once."""
    since: list[float | None] = [None]

    def monitor(_: CycleInfo) -> str | None:
        reading = ctx.devices.gripper.read()
        if reading.fault:
            return FailureReason.SENSOR_FAULT.value
        reason = check(reading)
        if reason is None:
            since[0] = None
            return None
        now = ctx.devices.clock()
        if since[0] is None:
            since[0] = now
        return reason.value if now - since[0] >= hold_s else None

    return monitor


def off_centre(ctx: Context) -> Callable[[GripperReading], FailureReason | None]:
    """While swallowing: a berry far off the gripper axis means an obstacle came in with it
    (or instead of it)."""
    limit = ctx.config.gripper.max_berry_offset

    def check(r: GripperReading) -> FailureReason | None:
        if r.berry_present and float(np.hypot(*r.berry_offset)) > limit:
            return FailureReason.OBSTACLE_CAPTURED
        return None

    return check


def berry_kept(r: GripperReading) -> FailureReason | None:
    """While dragging or retreating with the berry: it must stay inside."""
    return None if r.berry_present else FailureReason.BERRY_LOST
