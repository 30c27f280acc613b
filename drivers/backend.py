"""The ``serial`` and ``hil`` backends: the controller over the real serial drivers.

Both are entry points of the group ``harvester.backends`` (``create(config, **options) ->
Devices``); both drive the arm and the gripper through :class:`~drivers.arm.SerialArm` and
:class:`~drivers.gripper.SerialGripper` on :class:`~drivers.link.SerialLink` (wire protocol
in ``docs/protocol.md``).

``serial`` (:func:`create`), the robot: opens the ports named in ``[serial]``
(``arm_port``, else ``backend.port``; ``gripper_port``, else the arm's port: one link when
both controllers share it), or the ``port`` / ``gripper_port`` options (``harvester run
--port``), and the RealSense camera (``pyrealsense2`` is imported only here). Time is the
wall clock: ``clock`` is ``time.monotonic``, ``sleep`` is ``time.sleep``. The camera-to-arm
transform is the nominal mount of ``[serial]`` (``camera_position``, ``camera_pitch``)
until a calibration replaces it.

``hil`` (:func:`create_hil`), hardware in the loop: builds the simulated robot of scene
``seed`` of ``cultivar`` (as the ``sim`` backend does), starts the firmware emulator
(:class:`sim_drivers.firmware.FirmwareEmulator`) for its arm and gripper on a
pseudo-terminal, optionally with wire faults (option ``faults``: the fields of
:class:`~sim_drivers.firmware.WireFaults` as a mapping), and points the serial drivers at
it. The camera is that robot's simulated camera (there is no serial camera).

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
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from drivers.arm import SerialArm
from drivers.gripper import SerialGripper
from drivers.link import LinkConfig, LinkTimeout, SerialLink
from drivers.protocol import SIM_ADVANCE, SIM_SAMPLE_ARM, SIM_SAMPLE_GRIPPER, SimStep, SimTime
from harvester.config import Config, ConfigError
from harvester.geometry import Transform
from harvester.hardware import (
    Camera,
    CameraIntrinsics,
    Devices,
    GripperReading,
    HardwareError,
    JointState,
    RGBDFrame,
)
from harvester.logs import get_logger

log = get_logger(__name__)

#: The reader threads must run promptly under the GIL (the default interval is 5 ms).
SWITCH_INTERVAL_S = 0.0005

SOURCE = "serial backend"


def link_config(config: Config) -> LinkConfig:
    """The link timing of ``[serial]``."""
    s = config.serial
    return LinkConfig(
        baudrate=s.baudrate,
        heartbeat_timeout=s.heartbeat_timeout,
        command_timeout=s.command_timeout,
    )


def camera_mount(position: tuple[float, float, float], pitch: float) -> Transform:
    """Camera-to-arm transform of a camera at ``position`` [m, arm frame] looking along
    ``+y`` (towards the plant bed), pitched up by ``pitch`` [rad]; image ``x`` along the
    arm's ``+x``."""
    c, s = math.cos(pitch), math.sin(pitch)
    z_axis = np.array([0.0, c, s])
    x_axis = np.array([1.0, 0.0, 0.0])
    rot = np.column_stack([x_axis, np.cross(z_axis, x_axis), z_axis])
    return Transform.from_rotation_translation(rot, np.array(position, dtype=float))


# --------------------------------------------------------------------------------------
# Opening the serial devices
# --------------------------------------------------------------------------------------


class SerialDevices:
    """The arm and gripper drivers and the links under them (one per distinct port)."""

    def __init__(self, arm: SerialArm, gripper: SerialGripper, links: list[SerialLink]):
        self.arm = arm
        self.gripper = gripper
        self.links = links

    def close(self) -> None:
        for link in self.links:
            link.close()


def open_serial(
    config: Config, arm_port: str, gripper_port: str, name: str = "serial"
) -> SerialDevices:
    """Open the links (HELLO handshake included) and the drivers on them.

    Raises :class:`ConfigError` naming the key of a port that cannot be opened or does not
    answer HELLO (a user can fix both: wrong path, controller off)."""
    cfg = link_config(config)
    links: dict[str, SerialLink] = {}
    ports = (("serial.arm_port", arm_port, "arm"), ("serial.gripper_port", gripper_port, "gripper"))
    try:
        for key, port, device in ports:
            if port in links:
                continue
            link = SerialLink(port, cfg, name=f"{name}-{device}")
            try:
                links[port] = link.open()
            except HardwareError as exc:
                raise ConfigError(SOURCE, key, f"cannot talk to {port!r}: {exc}") from exc
        s = config.serial
        arm = SerialArm(links[arm_port], config.arm, config.motion,
                        command_timeout=s.command_timeout)
        gripper = SerialGripper(links[gripper_port], config.gripper,
                                command_timeout=s.command_timeout)
        return SerialDevices(arm, gripper, list(links.values()))
    except BaseException:
        for link in links.values():
            link.close()
        raise


def _wait_telemetry(devices: SerialDevices, config: Config, ports: tuple[str, str]) -> None:
    timeout = config.serial.connect_timeout
    for key, port, wait in (("serial.arm_port", ports[0], devices.arm.wait_state),
                            ("serial.gripper_port", ports[1], devices.gripper.wait_reading)):
        try:
            wait(timeout)
        except HardwareError as exc:
            devices.close()
            raise ConfigError(
                SOURCE, key, f"no telemetry from {port!r} within {timeout} s ({exc})"
            ) from exc


def create(
    config: Config,
    *,
    port: str | None = None,
    gripper_port: str | None = None,
    **_: object,
) -> Devices:
    """The robot: arm and gripper controllers on serial ports, the RealSense camera."""
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    s = config.serial
    arm_port = port or s.arm_port or config.backend.port
    if not arm_port:
        raise ConfigError(
            SOURCE, "serial.arm_port",
            "no serial port for the arm: set [serial] arm_port or pass --port",
        )
    grip_port = gripper_port or s.gripper_port or arm_port
    from drivers.realsense import RealSenseCamera  # pyrealsense2 is imported in there

    try:
        camera = RealSenseCamera(config.camera, serial_number=s.camera_serial or None)
    except HardwareError as exc:
        raise ConfigError(SOURCE, "camera", str(exc)) from exc
    try:
        devices = open_serial(config, arm_port, grip_port)
        _wait_telemetry(devices, config, (arm_port, grip_port))
    except BaseException:
        _close_camera(camera)
        raise

    def close() -> None:
        devices.close()
        _close_camera(camera)

    return Devices(
        arm=devices.arm,
        gripper=devices.gripper,
        camera=camera,
        camera_to_arm=camera_mount(s.camera_position, s.camera_pitch),
        clock=time.monotonic,
        sleep=time.sleep,
        name=f"serial:{arm_port}" + (f"+{grip_port}" if grip_port != arm_port else ""),
        close=_once(close),
        extra={"links": devices.links},
    )


def _close_camera(camera: object) -> None:
    stop = getattr(camera, "close", None)
    if stop is not None:
        try:
            stop()
        except Exception:  # releasing a broken camera must not fail
            log.warning("camera_close_failed")


def _once(fn: Callable[[], None]) -> Callable[[], None]:
    done = threading.Event()

    def wrapper() -> None:
        if not done.is_set():
            done.set()
            fn()

    return wrapper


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
    from sim_drivers.firmware import WireFaults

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
    module docstring). ``extra`` holds ``robot`` (the :class:`SimRobot`, ground truth
    included), ``emulator``, ``link``, ``sim_clock`` and the bare ``serial_arm`` /
    ``serial_gripper`` drivers; ``close`` adds ``closed_at`` (emulator time [s] when the
    host left: later firmware faults are its watchdog noticing that)."""
    from sim_drivers.firmware import FirmwareEmulator, Limits
    from sim_drivers.robot import SimRobot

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
        "robot": robot,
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
        extra=extra,
    )
