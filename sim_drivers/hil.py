"""The ``hil`` backend (:func:`create_hil`, entry point ``hil``), hardware in the loop.

It builds the simulated robot of scene ``seed`` of ``cultivar`` (as the ``sim`` backend
does), starts the firmware emulator (:class:`sim_drivers.firmware.FirmwareEmulator`) for
its arm and gripper on a pseudo-terminal, optionally with wire faults (option ``faults``:
the fields of :class:`~sim_drivers.firmware.WireFaults` as a mapping), and points the
serial drivers at it. The camera is that robot's simulated camera (there is no serial camera).

Time model of ``hil`` (lockstep): the controller's clock is the simulation's, so a harvest
over the serial drivers does what the same harvest on the ``sim`` backend does, at the
same simulated times, whatever the wall clock does. The emulator runs in lockstep: the
simulation advances only through what the host sends, in wire order (each setpoint one
control period, HOME and STOP until done), and through the simulation-only command
SIM_STEP, which the host side here (:class:`SimulatedClock`) sends for

* ``clock()``: no advance; the reply carries the simulated time once every frame sent
  before it has been applied;
* ``sleep(dt)``: advance ``dt`` seconds (what ``SimRobot.advance`` does for ``sim``);
* every ``arm.read_state()`` / ``gripper.read()`` (:class:`LockstepArm`,
  :class:`LockstepGripper`): read that device once in the simulation and send its
  telemetry before the reply, so the serial driver then returns exactly that reading.
  The simulation sees one read per controller read, as on ``sim`` (its polling time and
  the IR noise depend on them);
* every ``camera.capture()`` (:class:`LockstepCamera`): no advance, so the frame shows the
  scene after every setpoint sent so far; the capture itself holds the emulator's device
  lock.

What still differs from ``sim`` is what the wire does to the numbers: setpoints and
telemetry are float32 (the driver rounds setpoints towards the inside of the limits).
The link's own timing (heartbeats, retransmission, telemetry age, the firmware's
watchdog, injected stalls and unplugs) stays on the wall clock.

The serial drivers are the real ones (``drivers``); only this module joins them to the
simulator, so ``drivers`` never imports ``sim_drivers``.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Mapping
from typing import Any

import numpy as np

from drivers.arm import SerialArm
from drivers.backend import SOURCE, SWITCH_INTERVAL_S, _once, open_serial
from drivers.gripper import SerialGripper
from drivers.link import LinkTimeout, SerialLink
from drivers.protocol import SIM_ADVANCE, SIM_SAMPLE_ARM, SIM_SAMPLE_GRIPPER, SimStep, SimTime
from harvester.config import Config, ConfigError
from harvester.hardware import (
    Backend,
    Camera,
    CameraIntrinsics,
    Devices,
    GripperReading,
    HardwareError,
    JointState,
    RGBDFrame,
)
from harvester.logs import get_logger
from sim_drivers.firmware import FirmwareEmulator, Limits, WireFaults
from sim_drivers.platform import SimulatedPlatform
from sim_drivers.robot import SimRobot

log = get_logger(__name__)


# --------------------------------------------------------------------------------------
# Hardware in the loop: the emulated firmware of a simulated robot, in lockstep
# --------------------------------------------------------------------------------------


class SimulatedClock:
    """The simulated time behind a lockstep firmware emulator, over the wire (SIM_STEP).

    ``now`` is the latest simulated time the device reported. Each step waits for the
    reply, which the device sends after every frame sent before it (wire order). Whoever
    sends something that may advance the simulation (a setpoint, an arm command) or
    advances it directly (a camera capture) calls :meth:`invalidate` first; until then
    ``clock()`` answers from ``now`` without asking the device (in lockstep nothing else
    advances it, short of the firmware's watchdog stopping the arm on a link fault)."""

    def __init__(self, link: SerialLink, timeout: float = 10.0) -> None:
        self.link = link
        self.timeout = timeout
        self.now = 0.0
        self.steps = 0
        self._fresh = False

    def invalidate(self) -> None:
        """The simulated time may have changed since ``now`` was reported."""
        self._fresh = False

    def step(self, mode: int = 0, advance: float = 0.0) -> float:
        """Send one SIM_STEP; the simulated time after it [s]."""
        self._fresh = False
        reply = self.link.request(SimStep(advance, mode), timeout=self.timeout + 20.0 * advance)
        if not isinstance(reply, SimTime):
            raise HardwareError(f"SIM_STEP answered with {reply.TYPE.name}")
        self.steps += 1
        self.now = reply.sim_time
        self._fresh = True
        return self.now

    def clock(self) -> float:
        """The simulated time now; while the link is down, the latest one known (time cannot
        be learnt then, and callers recording how an attempt ended must not fail)."""
        if self._fresh:
            return self.now
        try:
            return self.step()
        except HardwareError as exc:
            log.warning("sim_clock_unavailable", error=str(exc), now=self.now)
            return self.now

    def sleep(self, dt: float) -> None:
        """Let ``dt`` simulated seconds pass (raises ``HardwareError`` when it cannot)."""
        self.step(SIM_ADVANCE, max(0.0, float(dt)))


class LockstepArm:
    """A :class:`SerialArm` whose every read first has the simulation sample the arm (an
    ``Arm``); everything else goes straight to the driver.

    The device is silent while it computes a long step of the simulation (a real one never
    is), so when the sample's own frame is lost on the wire the latest telemetry can be
    older than the driver accepts; the read then waits for the device's periodic repeat of
    the sample, as a real host would get the next frame."""

    def __init__(self, arm: SerialArm, clock: SimulatedClock) -> None:
        self.driver = arm
        self.sim_clock = clock

    def enable(self) -> None:
        self.sim_clock.invalidate()
        self.driver.enable()

    def disable(self) -> None:
        self.sim_clock.invalidate()
        self.driver.disable()

    def home(self) -> None:
        self.sim_clock.invalidate()
        self.driver.home()

    def stop(self) -> None:
        self.sim_clock.invalidate()
        self.driver.stop()

    def read_state(self) -> JointState:
        self.sim_clock.step(SIM_SAMPLE_ARM)
        try:
            return self.driver.read_state()
        except LinkTimeout:  # the sample was lost on the wire: the device repeats it
            return self.driver.wait_state(self.driver.telemetry_timeout)

    def send_setpoint(
        self, position: np.ndarray, velocity: np.ndarray, acceleration: np.ndarray
    ) -> None:
        self.sim_clock.invalidate()
        self.driver.send_setpoint(position, velocity, acceleration)


class LockstepGripper:
    """A :class:`SerialGripper` whose every read first has the simulation sample the
    gripper (a ``Gripper``)."""

    def __init__(self, gripper: SerialGripper, clock: SimulatedClock) -> None:
        self.driver = gripper
        self.sim_clock = clock

    def open(self) -> None:
        self.driver.open()

    def close(self, opening: float = 0.0) -> None:
        self.driver.close(opening)

    def cut(self) -> None:
        self.driver.cut()

    def store(self) -> None:
        self.driver.store()

    def unload(self) -> None:
        self.driver.unload()

    def read(self) -> GripperReading:
        self.sim_clock.step(SIM_SAMPLE_GRIPPER)
        try:
            return self.driver.read()
        except LinkTimeout:  # the sample was lost on the wire: the device repeats it
            return self.driver.wait_reading(self.driver.telemetry_timeout)


class LockstepCamera:
    """The simulated camera of the robot behind the emulator (a ``Camera``): each capture
    first waits until the firmware has applied every setpoint sent (so the frame shows the
    scene the controller has moved to), then renders holding the emulator's device lock."""

    def __init__(self, camera: Camera, clock: SimulatedClock, lock: threading.RLock) -> None:
        self.camera = camera
        self.sim_clock = clock
        self.lock = lock

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self.camera.intrinsics

    def capture(self) -> RGBDFrame:
        self.sim_clock.clock()  # a barrier (and no error: the camera needs no serial link)
        self.sim_clock.invalidate()
        with self.lock:
            return self.camera.capture()


def wire_faults(faults: Any) -> Any:
    """``WireFaults`` from a mapping of its fields (lists for the tuple fields), or as
    given."""
    if faults is None or isinstance(faults, WireFaults):
        return faults
    if not isinstance(faults, Mapping):
        raise ConfigError(SOURCE, "faults", f"expected a mapping, got {faults!r}")
    values = {k: tuple(v) if isinstance(v, list | tuple) else v for k, v in faults.items()}
    try:
        return WireFaults(**values)
    except (TypeError, ValueError) as exc:
        raise ConfigError(SOURCE, "faults", str(exc)) from None


def create_hil(
    config: Config,
    *,
    seed: int = 0,
    cultivar: str = "murano",
    faults: Mapping[str, Any] | None = None,
    **_: object,
) -> Devices:
    """Hardware in the loop: the serial drivers against the emulated firmware of the
    simulated robot of scene ``seed`` of ``cultivar``, in lockstep simulated time (see the
    module docstring). ``simulator`` is the :class:`SimRobot` (ground truth included);
    ``extra`` holds, for tests and benchmarks, ``emulator``, ``link``, ``sim_clock`` and
    the bare ``serial_arm`` / ``serial_gripper`` drivers; ``close`` adds ``closed_at``
    (emulator time [s] when the host left: later firmware faults are its watchdog noticing that)."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    wf = wire_faults(faults)
    robot = SimRobot.from_seed(seed, cultivar, config)
    lock = threading.RLock()
    emulator = FirmwareEmulator(
        robot.arm,
        robot.gripper,
        advance=robot.advance,
        sim_time=lambda: robot.time,
        limits=Limits.from_config(config.arm, config.motion),
        faults=wf,
        lockstep=True,
        device_lock=lock,
    ).start()
    try:
        devices = open_serial(config, emulator.device_path, emulator.device_path, name="hil")
    except BaseException:
        emulator.stop()
        raise
    link = devices.links[0]
    sim_clock = SimulatedClock(link)

    def close() -> None:
        # the host leaves; the firmware runs on until its watchdog has made the arm safe
        # (as on the robot), then the rig is taken down
        devices.close()
        extra["closed_at"] = emulator.now()
        if not emulator.wait_safe(emulator.heartbeat_timeout + 1.0):
            log.warning("hil_arm_not_safe_at_close")
        emulator.stop()

    extra: dict[str, object] = {
        "emulator": emulator,
        "link": link,
        "sim_clock": sim_clock,
        "serial_arm": devices.arm,
        "serial_gripper": devices.gripper,
    }
    try:
        sim_clock.step()  # the emulator answers SIM_STEP: it is in lockstep
    except BaseException:
        close()
        raise
    return Devices(
        arm=LockstepArm(devices.arm, sim_clock),
        gripper=LockstepGripper(devices.gripper, sim_clock),
        camera=LockstepCamera(robot.camera, sim_clock, lock),
        camera_to_arm=robot.camera_to_arm,
        clock=sim_clock.clock,
        sleep=sim_clock.sleep,
        name=f"hil:{cultivar}:{seed}",
        close=_once(close),
        simulator=robot,
        extra=extra,
    )


#: The ``hil`` entry point: simulated physics behind the real serial drivers.
BACKEND = Backend("hil", create_hil, simulated=True, platform=SimulatedPlatform)
