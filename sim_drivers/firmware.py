"""The firmware emulator: the device side of the wire protocol (``docs/protocol.md``),
serving a pseudo-terminal, and its command line (``harvester sim firmware``, ``python -m
sim_drivers.firmware``).

By concern:

* :mod:`sim_drivers.emulator`: :class:`FirmwareEmulator`, the arm's and the gripper's
  firmware (commands, reply cache, setpoint checks, watchdog, telemetry, lockstep), with
  :class:`Limits`, :class:`FirmwareConfig` and :class:`FaultRecord`;
* :mod:`sim_drivers.wire_faults`: :class:`WireFaults` and the pseudo-terminal that injects
  them (:class:`FaultyPty`, :class:`FaultyWire`);
* :mod:`sim_drivers.ideal`: :class:`IdealArm` and :class:`IdealGripper`, devices that
  exercise the protocol without the physics simulator.

This module re-exports those names, so ``from sim_drivers.firmware import ...`` keeps
working, and serves a simulated (or ideal) robot until interrupted.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from collections.abc import Callable

from harvester.config import ArmConfig, MotionConfig
from harvester.logs import configure_logging
from sim_drivers.emulator import (
    FIRMWARE_NAME,
    STEP_TOLERANCE,
    FaultRecord,
    FirmwareConfig,
    FirmwareEmulator,
    Limits,
)
from sim_drivers.ideal import IdealArm, IdealGripper
from sim_drivers.wire_faults import FaultyPty, FaultyWire, WireFaults

__all__ = [
    "FIRMWARE_NAME", "STEP_TOLERANCE", "FaultRecord", "FaultyPty", "FaultyWire",
    "FirmwareConfig", "FirmwareEmulator", "IdealArm", "IdealGripper", "Limits", "WireFaults",
    "main", "serve", "serve_sim",
]


def serve_sim(seed: int = 0, cultivar: str = "murano", faults: WireFaults | None = None,
              ready: Callable[[str], None] = print) -> None:
    """Serve a simulated robot's arm and gripper until interrupted; ``ready(path)`` is
    called with the device path once the pseudo-terminal is open."""
    from sim_drivers.robot import SimRobot

    robot = SimRobot.from_seed(seed, cultivar)
    cfg = robot.config
    emulator = FirmwareEmulator(
        robot.arm, robot.gripper, advance=robot.advance, sim_time=lambda: robot.time,
        limits=Limits.from_config(cfg.arm, cfg.motion), faults=faults,
    )
    serve(emulator, ready)


def serve(emulator: FirmwareEmulator, ready: Callable[[str], None] = print) -> None:
    """Run ``emulator`` until interrupted, calling ``ready(device_path)`` once it serves."""
    with emulator:
        ready(emulator.device_path)
        try:
            while emulator.alive:
                time.sleep(0.2)
        except KeyboardInterrupt:
            pass


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Serve the firmware emulator on a pty.")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--cultivar", default="murano")
    parser.add_argument("--ideal", action="store_true",
                        help="serve an ideal arm and gripper instead of the simulator")
    args = parser.parse_args(argv)
    configure_logging("auto", "info", sys.stderr)  # stdout carries only the device path
    signal.signal(signal.SIGTERM, _interrupt)  # clean up the pty path on kill too
    ready = lambda p: print(p, flush=True)  # noqa: E731
    if args.ideal:
        serve(FirmwareEmulator(IdealArm(), IdealGripper(),
                               limits=Limits.from_config(ArmConfig(), MotionConfig())), ready)
    else:
        serve_sim(args.seed, args.cultivar, ready=ready)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
