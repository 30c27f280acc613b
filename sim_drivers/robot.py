"""The simulated robot: one scene's physics with its arm, gripper, camera and ground truth.

Time model (one simulated clock, ``SimRobot.time``, seconds; it starts at 0 after the plant
has settled):

* ``arm.send_setpoint`` advances everything by one control period (``1 / control_rate_hz``);
* ``arm.home`` / ``arm.stop`` advance until done; ``camera.capture`` advances by the frame
  latency (plus an injected delay);
* ``SimRobot.advance(dt)`` advances by ``dt`` for idle waits (e.g. while the gripper
  closes);
* a polling loop of reads (``arm.read_state``, ``gripper.read``) with nothing else in
  between also lets time pass: the second and later consecutive reads each advance one
  control period, as polling a real device over a link takes time. A read right after a
  setpoint costs nothing, so streaming at the control rate is not slowed down.

Each physics step (``PhysicsParams.timestep``) first moves the servos and the fingers, then
places the gripper body at ``fk(q)``, then steps MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass

from harvester.config import Config
from harvester.geometry import Transform
from sim_drivers.arm import Fk, SimArm
from sim_drivers.camera import SimCamera
from sim_drivers.faults import FaultPlan
from sim_drivers.gripper import SimGripper
from sim_drivers.params import SimParams
from sim_drivers.physics import World
from sim_drivers.scene import Scene, generate_scene
from sim_drivers.truth import GroundTruth


@dataclass
class SimRobot:
    """Facade over the simulated devices of one scene."""

    world: World
    arm: SimArm
    gripper: SimGripper
    camera: SimCamera
    truth: GroundTruth
    faults: FaultPlan
    config: Config
    params: SimParams

    @classmethod
    def from_scene(
        cls,
        scene: Scene,
        config: Config | None = None,
        params: SimParams | None = None,
        seed: int = 0,
        fk: Fk | None = None,
    ) -> SimRobot:
        config = config or Config()
        params = params or SimParams()
        world = World(scene, params)
        faults = FaultPlan(seed=seed)
        holder: dict[str, SimRobot] = {}

        def advance(dt: float) -> None:
            holder["robot"].advance(dt)

        def poll() -> None:
            holder["robot"]._poll()

        def clock() -> float:
            return world.time

        arm = SimArm(config.arm, config.motion, params.servo, advance, clock, faults, fk=fk,
                     on_read=poll)
        gripper = SimGripper(world, config.gripper, params.gripper, clock, faults, seed=seed,
                             on_read=poll)
        camera = SimCamera(world, config.camera, params, seed=seed, on_capture=advance)
        camera.faults = faults
        robot = cls(world, arm, gripper, camera, GroundTruth(world, gripper), faults, config,
                    params)
        holder["robot"] = robot
        robot._reads_since_advance = 0
        robot._place_gripper()
        world.contacts.hits.clear()
        return robot

    @classmethod
    def from_seed(cls, seed: int, cultivar: str = "murano", config: Config | None = None,
                  params: SimParams | None = None) -> SimRobot:
        params = params or SimParams()
        scene = generate_scene(seed, cultivar, bench=params.bench, physics=params.physics)
        return cls.from_scene(scene, config, params, seed=seed)

    @property
    def time(self) -> float:
        """Simulated time [s]."""
        return self.world.time

    @property
    def camera_to_arm(self) -> Transform:
        """The true camera-to-arm transform."""
        return self.camera.camera_to_arm

    def ready(self) -> None:
        """Enable and home the arm (what a controller does at start-up)."""
        self.arm.enable()
        self.arm.home()

    def advance(self, dt: float) -> None:
        """Advance the whole simulation by ``dt`` seconds (whole physics steps)."""
        step = self.world.model.opt.timestep
        for _ in range(max(0, round(dt / step))):
            self.arm.update(step)
            self.gripper.update(step)
            self._place_gripper()
            self.world.step(1)
        self._reads_since_advance = 0

    def _place_gripper(self) -> None:
        q = self.arm.q
        self.world.set_gripper(self.arm.fk(q), float(q[0] + q[1]),
                               self.gripper.opening * self.params.gripper.open_angle)

    def _poll(self) -> None:
        self._reads_since_advance += 1
        if self._reads_since_advance > 1:
            self.advance(self.arm.period)
            self._reads_since_advance = 1
