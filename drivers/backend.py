"""The ``serial`` backend: the controller over the real serial drivers.

An entry point of the group ``harvester.backends`` (``create(config, **options) ->
Devices``, as :data:`BACKEND`); it drives the arm and the gripper through
:class:`~drivers.arm.SerialArm` and :class:`~drivers.gripper.SerialGripper` on
:class:`~drivers.link.SerialLink` (wire protocol in ``docs/protocol.md``).

``serial`` (:func:`create`), the robot: opens the ports named in ``[serial]``
(``arm_port``, else ``backend.port``; ``gripper_port``, else the arm's port: one link when
both controllers share it), or the ``port`` / ``gripper_port`` options (``harvester run
--port``), and the RealSense camera (``pyrealsense2`` is imported only here). Time is the
wall clock: ``clock`` is ``time.monotonic``, ``sleep`` is ``time.sleep``. The camera-to-arm
transform is the nominal mount of ``[serial]`` (``camera_position``, ``camera_pitch``)
until a calibration replaces it.

"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable

import numpy as np

from drivers.arm import SerialArm
from drivers.gripper import SerialGripper
from drivers.link import LinkConfig, SerialLink
from harvester.config import Config, ConfigError
from harvester.geometry import Transform
from harvester.hardware import Backend, Devices, HardwareError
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


#: The ``serial`` entry point: real hardware; the operator moves the platform.
BACKEND = Backend("serial", create, simulated=False)
