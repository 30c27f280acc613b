"""Device interfaces: the only way the controller talks to hardware (DESIGN.md sec. 7).

Real drivers (``drivers/``) and simulated ones (``sim_drivers/``) implement these
Protocols; the controller cannot tell them apart except through behaviour. Everything is in
SI units: joint positions in radians (joints 1 and 2) and metres (joint 3), times in seconds
on the driver's monotonic clock, depth in metres.

No implementation lives here.
"""

from __future__ import annotations

import enum
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

# The device errors live with every other error type, in ``harvester.errors``; they are
# re-exported here because every driver meets them through this module.
from harvester.errors import DeviceFault, EmergencyStop, HardwareError

if TYPE_CHECKING:
    from harvester.geometry import Transform

__all__ = [
    "Arm", "Backend", "Camera", "CameraIntrinsics", "CutterState", "DeviceFault", "Devices",
    "EmergencyStop", "Gripper", "GripperReading", "GroundTruth", "HardwareError",
    "JointState", "Platform", "RGBDFrame", "Section", "Simulator",
]


# --------------------------------------------------------------------------------------
# Arm
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class JointState:
    """A snapshot of the arm.

    ``position`` and ``velocity`` are ``(3,)`` arrays: ``(q1 [rad], q2 [rad], q3 [m])`` and
    their rates. ``timestamp`` is seconds on the driver's monotonic clock. ``fault`` is
    ``None`` or a short machine-readable reason; ``estop`` is true while the emergency stop
    is engaged.
    """

    position: np.ndarray
    velocity: np.ndarray
    timestamp: float
    enabled: bool = False
    homed: bool = False
    fault: str | None = None
    estop: bool = False


@runtime_checkable
class Arm(Protocol):
    """The SCARA-like arm's motor controller."""

    def enable(self) -> None:
        """Power the drives and hold the current position."""

    def disable(self) -> None:
        """Remove drive power (only call at rest)."""

    def home(self) -> None:
        """Find the joint references and move to the home position; blocks until done."""

    def read_state(self) -> JointState:
        """The latest joint state (non-blocking)."""

    def send_setpoint(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> None:
        """Stream one joint setpoint (``(3,)`` each, SI). Called at the control rate."""

    def stop(self) -> None:
        """Decelerate to rest within the limits (never an instantaneous halt)."""


# --------------------------------------------------------------------------------------
# Gripper
# --------------------------------------------------------------------------------------


class CutterState(enum.Enum):
    """State of the peduncle cutter."""

    IDLE = "idle"
    CUTTING = "cutting"
    DONE = "done"
    JAMMED = "jammed"


@dataclass(frozen=True)
class GripperReading:
    """The gripper's sensors.

    ``ir`` are the raw internal infrared readings, normalised to ``[0, 1]`` (1 = beam fully
    blocked). ``berry_present`` says whether a berry is inside the cup, ``berry_offset`` its
    lateral ``(x, y)`` offset from the gripper axis in metres (arm-frame axes; zeros when no
    berry). ``finger_opening`` is the opening fraction, 1 = fully open, 0 = fully closed.
    ``stored`` is how many berries the gripper's internal store holds (0 for a gripper
    without one).
    """

    ir: np.ndarray
    berry_present: bool
    berry_offset: np.ndarray
    finger_opening: float
    cutter: CutterState
    timestamp: float
    fault: str | None = None
    stored: int = 0


@runtime_checkable
class Gripper(Protocol):
    """The picking gripper: fingers that form a cup, internal IR sensors, a cutter."""

    def open(self) -> None:
        """Start opening the fingers (non-blocking; watch ``read``)."""

    def close(self, opening: float = 0.0) -> None:
        """Start closing the fingers down to ``opening`` (fraction: 0 fully closed, the
        default; a larger value is a partial close that holds there), non-blocking; watch
        ``read``. Fingers that meet an obstacle stop short."""

    def cut(self) -> None:
        """Start a cut of whatever peduncle is in the cutter slot (non-blocking)."""

    def store(self) -> None:
        """Start moving the cut berry held in the closed cup into the gripper's internal
        store (non-blocking): once done the cup is empty (the IR sensors no longer see it)
        and ``read().stored`` counts one more. A full store, an empty cup or a gripper
        without a store leave everything as it is."""

    def unload(self) -> None:
        """Start emptying the internal store (over the punnet; non-blocking): ``read().
        stored`` reads 0 once done."""

    def read(self) -> GripperReading:
        """The latest sensor reading (non-blocking)."""


# --------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of the depth-aligned colour image, in pixels."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def matrix(self) -> np.ndarray:
        """The 3x3 camera matrix ``K``."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class RGBDFrame:
    """An aligned RGB-D frame.

    ``rgb`` is ``(H, W, 3)`` ``uint8``; ``depth`` is ``(H, W)`` ``float32`` metres along the
    optical axis, 0 (or non-finite) where there is no measurement. ``timestamp`` is seconds
    on the driver's monotonic clock. ``extra`` carries backend-specific data (the simulator
    puts its ground-truth instance ids there); the controller must not depend on it.
    """

    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: CameraIntrinsics
    timestamp: float
    frame_id: int = 0
    extra: dict[str, np.ndarray] = field(default_factory=dict)


@runtime_checkable
class Camera(Protocol):
    """An RGB-D camera."""

    @property
    def intrinsics(self) -> CameraIntrinsics:
        """Intrinsics of the frames this camera captures."""

    def capture(self) -> RGBDFrame:
        """Capture one aligned frame (blocks until it arrives, raises ``HardwareError``)."""


# --------------------------------------------------------------------------------------
# The robot as a whole
# --------------------------------------------------------------------------------------


@runtime_checkable
class GroundTruth(Protocol):
    """What a simulator knows about its plants that no sensor tells (for scoring)."""

    def berry_positions(self) -> dict[int, np.ndarray]:
        """Berry id -> true centre in the arm frame."""

    def damaged(self, target: int | None = None) -> list[int]:
        """Non-target berries hit hard enough to bruise since the last :meth:`reset_hits`."""

    def reset_hits(self) -> None:
        """Forget the hits recorded so far."""


@runtime_checkable
class Simulator(Protocol):
    """What a simulated backend offers the application beyond the device Protocols:
    ground truth, the true camera mount, and a calibration marker on the gripper. The
    controller (``states``) never uses it; evaluation and calibration do."""

    @property
    def truth(self) -> GroundTruth:
        """The ground truth of the simulated plants."""

    @property
    def camera_to_arm(self) -> Transform:
        """The true camera-to-arm transform (what a calibration should find)."""

    def mount_marker(self, diameter: float, offset: Any) -> None:
        """Put a calibration sphere of ``diameter`` m at ``offset`` from the tool point."""


@dataclass
class Devices:
    """The robot as the controller sees it: the three devices, the camera's extrinsics, and
    the clock. ``sleep(dt)`` waits ``dt`` seconds: real time on hardware, simulated time in
    the simulator (it advances the physics). ``close`` releases the devices.

    ``simulator`` is what a simulated backend offers beyond the Protocols (ground truth, the
    true mount, a marker; ``None`` on real hardware) and ``simulated`` says whether the
    physics is simulated; callers ask these, never the backend's name. ``extra`` holds
    backend internals for tests and benchmarks (the HIL emulator and link); no application
    or controller code reads it."""

    arm: Arm
    gripper: Gripper
    camera: Camera
    camera_to_arm: Transform
    clock: Callable[[], float]
    sleep: Callable[[float], None]
    name: str = "unknown"
    close: Callable[[], None] = lambda: None
    simulator: Simulator | None = None
    extra: dict[str, object] = field(default_factory=dict)

    @property
    def simulated(self) -> bool:
        """Whether these devices move in a simulation (``sim``, ``hil``)."""
        return self.simulator is not None


# --------------------------------------------------------------------------------------
# The platform and the backend
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Section:
    """One plant section in front of the robot. ``options`` are the backend options to
    build the devices for it with (the simulator's scene seed and cultivar)."""

    index: int
    name: str
    options: Mapping[str, Any] = field(default_factory=dict)


@runtime_checkable
class Platform(Protocol):
    """The mobile platform that carries the robot along the table."""

    def next_section(self, stop: threading.Event) -> Section | None:
        """Move to the next section (the first call: the one the robot stands at) and
        block until the platform has arrived; ``None`` at the end of the row or once
        ``stop`` is set."""

    def close(self) -> None:
        """Release the platform."""


@dataclass(frozen=True)
class Backend:
    """A backend as registered under the entry-point group ``harvester.backends``: how to
    build its devices, and what it offers. ``platform(first_seed=, cultivar=, sections=,
    travel_s=)`` builds the platform that carries it, or is ``None`` when the backend has
    none of its own (the operator then moves the robot and says so). Calling the backend
    is calling ``create(config, **options)``."""

    name: str
    create: Callable[..., Devices]
    simulated: bool
    platform: Callable[..., Platform] | None = None

    def __call__(self, config: Any, **options: Any) -> Devices:
        return self.create(config, **options)
