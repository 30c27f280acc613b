"""What the stages of the harvest cycle hand each other."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from harvester.config import Config
from harvester.hardware import Devices, RGBDFrame
from harvester.motion.executor import CycleInfo, TrajectoryExecutor
from harvester.motion.scara import ScaraKinematics
from harvester.motion.trajectory import TrajectoryPlanner
from harvester.perception.detector import Detector
from harvester.perception.pipeline import Target, make_detector
from harvester.planning.separation import SeparationPlan
from harvester.records import AttemptStore, FailureReason, Outcome
from states.phases import PhaseClock
from states.policies import Policy

#: What a :attr:`Context.chooser` returns to have ``detect`` capture and choose again.
AGAIN = "again"


@dataclass
class Attempt:
    """One target being picked."""

    target: Target
    record_id: int
    started: float
    plan: SeparationPlan | None = None
    stages: dict[str, Outcome] = field(default_factory=dict)
    #: The correction of each closed-loop alignment step [m] (the last one within tolerance).
    align_errors: list[float] = field(default_factory=list)
    #: What the gripper reported at the moments that explain a failure
    #: (:func:`states.actions.gripper_evidence`): ``"central_end"`` when the central stage
    #: ended, ``"abort"`` when the attempt was aborted (the arm braked, the fingers not yet
    #: opened); kept with a failed attempt's record (``harvester report --failures``).
    evidence: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass
class AttemptSummary:
    """How an attempt ended (for the run summary)."""

    record_id: int
    target_centre: np.ndarray
    success: bool
    failure_reason: FailureReason | None
    failure_stage: str | None
    manipulation_time_s: float
    stages: dict[str, Outcome]
    obstacles: dict[str, int]


@dataclass
class Context:
    """Shared state of one harvest run."""

    config: Config
    devices: Devices
    policy: Policy
    store: AttemptStore
    run_id: int
    kinematics: ScaraKinematics
    planner: TrajectoryPlanner
    executor: TrajectoryExecutor
    detector: Detector
    log: Any
    attempted: list[np.ndarray] = field(default_factory=list)
    attempt: Attempt | None = None
    failure: tuple[FailureReason, str, str] | None = None  # reason, stage, message
    fault: str | None = None
    #: The recorded reason of the fault when the machine knows it better than ``fault``'s
    #: text tells (``controller_error`` for an unexpected exception).
    fault_reason: FailureReason | None = None
    history: list[str] = field(default_factory=list)
    results: list[AttemptSummary] = field(default_factory=list)
    candidates: list[Target] = field(default_factory=list)
    #: The last camera frame the perception ran on (``detect``, each ``align`` step): the
    #: attempt's picture is drawn on it, so no frame is captured for the picture alone.
    frame: RGBDFrame | None = None
    #: Set (from any thread: a signal, the control socket, the debug mode) to stop the run:
    #: the current motion brakes smoothly, the arm retreats, the attempt is recorded as
    #: interrupted (state ``interrupted``), and the run ends.
    stop_requested: threading.Event = field(default_factory=threading.Event)
    #: True while that stop is carried out: its own retreat is not stopped again.
    stopping: bool = False
    #: Called before every motion with the context and the planned Cartesian path
    #: ``(K, 3)`` (the tool's start point first): the debug mode shows it and waits for a
    #: go, the daemon holds there while paused. It may raise ``StageAbort`` or
    #: ``StopRequested`` (``states.actions``); the motion then does not start.
    before_motion: Callable[[Context, np.ndarray], None] | None = None
    #: Called every control cycle of every motion, before the stop check, with the
    #: context and the executor's :class:`~harvester.motion.executor.CycleInfo` (the
    #: measured joint state, the setpoint): the ROS bridge and the recorder sample the
    #: joints here. It must be quick and must not raise (an exception brakes the motion
    #: as a broken monitor does).
    on_cycle: Callable[[Context, CycleInfo], None] | None = None
    #: Chooses the next target from ``detect``'s candidates instead of the lowest one (a
    #: coordinator of several arms on one row, ``harvester.app.coordinator``): returns the
    #: target, ``None`` (nothing left for this arm: the run finishes) or :data:`AGAIN`
    #: (it has waited; ``detect`` looks again). ``None`` here: the lowest candidate.
    chooser: Callable[[Context, list[Target]], Target | str | None] | None = None
    #: Where the current attempt's time goes (``states.phases``), taken with its record.
    phases: PhaseClock = field(default_factory=PhaseClock)
    #: The height the tool travels at between targets, set by ``detect`` from the targets
    #: it found (:func:`states.detect.travel_height`); ``None``: ``harvest.safe_z``.
    travel_z: float | None = None
    #: The lowest entry height (each plan's first waypoint) of the targets ``detect`` found
    #: last; ``None`` before any or when it found none.
    lowest_entry: float | None = None

    def travel_height(self) -> float:
        """:attr:`travel_z`, or ``harvest.safe_z`` before any detection."""
        return self.config.harvest.safe_z if self.travel_z is None else self.travel_z

    @classmethod
    def create(
        cls,
        config: Config,
        devices: Devices,
        policy: Policy,
        store: AttemptStore,
        run_id: int,
        log: Any,
        detector: Detector | None = None,
    ) -> Context:
        kin = ScaraKinematics.from_config(config.arm)
        return cls(
            config=config,
            devices=devices,
            policy=policy,
            store=store,
            run_id=run_id,
            kinematics=kin,
            planner=TrajectoryPlanner.from_config(config.motion, kin),
            executor=TrajectoryExecutor(
                devices.arm, config.motion, clock=devices.clock, sleep=devices.sleep
            ),
            detector=detector or make_detector(config.perception),
            log=log,
        )

    def plan(self, target: Target, gripper_xyz: np.ndarray | None = None) -> SeparationPlan:
        """The policy's separation plan for ``target`` from ``gripper_xyz`` (default: the
        tool point now)."""
        tool = self.tool_point() if gripper_xyz is None else gripper_xyz
        return self.policy.plan(target, self.config.separation, tool)

    def tool_point(self) -> np.ndarray:
        """The gripper's tool point now (from the measured joints)."""
        return self.kinematics.fk(np.asarray(self.devices.arm.read_state().position))
