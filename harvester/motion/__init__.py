"""Motion: SCARA kinematics, straight-line jerk-limited trajectories, streaming executor."""

from harvester.motion.executor import CycleInfo, ExecutionResult, StopSource, TrajectoryExecutor
from harvester.motion.scara import ScaraKinematics, UnreachableError
from harvester.motion.trajectory import (
    JointTrajectory,
    MotionLimits,
    TrajectoryCheck,
    TrajectoryPlanner,
    TrajectorySample,
    plan_trajectory,
)

__all__ = [
    "CycleInfo",
    "ExecutionResult",
    "JointTrajectory",
    "MotionLimits",
    "ScaraKinematics",
    "StopSource",
    "TrajectoryCheck",
    "TrajectoryExecutor",
    "TrajectoryPlanner",
    "TrajectorySample",
    "UnreachableError",
    "plan_trajectory",
]
