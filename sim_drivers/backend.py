"""The ``sim`` backend: a seeded simulated plant section behind the hardware Protocols.

Registered as the entry point ``sim`` of the group ``harvester.backends`` (:data:`BACKEND`).
"""

from __future__ import annotations

from harvester.config import Config
from harvester.hardware import Backend, Devices
from sim_drivers import scenarios
from sim_drivers.platform import SimulatedPlatform
from sim_drivers.robot import SimRobot


def create(
    config: Config,
    *,
    seed: int = 0,
    cultivar: str = "murano",
    scenario: str | None = None,
    **_: object,
) -> Devices:
    """The simulated robot of scene ``seed`` of ``cultivar`` (or of the hand-built
    ``scenario``, see :mod:`sim_drivers.scenarios`) as :class:`Devices`; its
    :class:`SimRobot` (ground truth included) is its ``simulator``."""
    if scenario:
        robot = SimRobot.from_scene(scenarios.scenario(scenario), config, seed=seed)
        name = f"sim:scenario:{scenario}"
    else:
        robot = SimRobot.from_seed(seed, cultivar, config)
        name = f"sim:{cultivar}:{seed}"
    return Devices(
        arm=robot.arm,
        gripper=robot.gripper,
        camera=robot.camera,
        camera_to_arm=robot.camera_to_arm,
        clock=lambda: robot.time,
        sleep=robot.advance,
        name=name,
        simulator=robot,
    )


#: The ``sim`` entry point: simulated devices; each section is the next seeded scene.
BACKEND = Backend("sim", create, simulated=True, platform=SimulatedPlatform)
