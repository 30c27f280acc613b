"""Simulator parameters: physical constants, cultivar profiles, gripper and camera geometry.

Every number here is chosen from physical plausibility (the sources are noted next to the
value), never tuned for any separation policy. All values are SI: metres, kilograms,
seconds, radians, newtons.

Layout of the simulated bench (arm frame, DESIGN.md sec. 3: origin on joint 1, ``z`` up,
``x`` to the robot's right, ``+y`` towards the plants):

* the silver table (a gutter-top table) has its front face in the plane ``y = 0.56`` from
  ``z = 0.20`` up to its top at ``z = 0.62``; two black irrigation tubes run along its edge;
* plant crowns sit on the table top just behind the edge; each truss arches over the edge,
  its stiff base held out by the crown and the canopy by 70-130 mm (static in the model),
  then hangs down as a jointed chain in front of the face, so the berries hang at
  ``y ~ 0.38 .. 0.50`` and ``z ~ 0.25 .. 0.45``, up to ~150 mm in front of the table face
  (paper sec. 3.1);
* the RGB-D camera is fixed on the robot base, below and in front of the plants, looking
  along ``+y`` and pitched up (see :class:`CameraMount`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from harvester.geometry import Transform

# --------------------------------------------------------------------------------------
# Bench layout
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class BenchLayout:
    """Where the table, its tubes and the plant row are (metres, arm frame)."""

    table_face_y: float = 0.56  # front face of the table / gutter
    table_top_z: float = 0.62  # top surface
    table_bottom_z: float = 0.20  # lower edge of the front face (side panel of the table)
    table_depth: float = 0.40  # extent of the top towards +y
    table_half_width: float = 0.90  # extent along x, both sides of the arm
    tube_radius: float = 0.008  # 16 mm drip-irrigation pipe
    tube_positions: tuple[tuple[float, float], ...] = ((0.548, 0.600), (0.548, 0.510))  # (y, z)
    crown_y: float = 0.60  # plant crowns, just behind the edge, on the top
    lip_y: float = 0.545  # where trusses leave the table edge
    plant_spacing: float = 0.20  # along x
    row_half_width: float = 0.28  # plants are placed on x in [-w, w]


# --------------------------------------------------------------------------------------
# Physics constants
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PhysicsParams:
    """MuJoCo settings and material constants.

    Bending stiffness of a segment is ``k = E I / L`` with ``I = pi d^4 / 64``: green
    herbaceous peduncles have ``E ~ 20-100 MPa`` (we take 60 MPa) at ``d ~ 2.5 mm``;
    lignified truss stems ``E ~ 150-300 MPa`` (200 MPa) at ``d ~ 4.5 mm``. Damping gives a
    lightly damped swing (damping ratio ~0.1-0.3 for a 60-150 mm pendulum), as berries
    visibly swing a few times after a push. Armature is a small numerical regularisation of
    the very light chain segments (it adds rotor-like inertia so a 2 ms step stays stable);
    it is two orders below the inertia of a berry about its attachment.
    """

    timestep: float = 0.002  # s
    gravity: float = 9.81  # m/s^2
    berry_density: float = 950.0  # kg/m^3, strawberry flesh (slightly below water)
    berry_shape_factor: float = 0.85  # volume of a conical berry / its bounding ellipsoid
    flower_mass: float = 0.0012  # kg, open strawberry flower
    leaf_mass: float = 0.004  # kg, one trifoliate leaf
    peduncle_diameter: float = 0.0025  # m
    peduncle_modulus: float = 60e6  # Pa
    peduncle_density: float = 1000.0  # kg/m^3
    stem_diameter: float = 0.0045  # m
    stem_modulus: float = 200e6  # Pa
    petiole_stiffness: float = 0.02  # N m/rad, a leaf petiole at its base
    peduncle_damping: float = 3e-4  # N m s/rad per hinge
    # m: the longest link of a peduncle's hinged chain (version 5; before, every peduncle
    # was two links, whatever its length). Murano's 25-45 mm peduncles keep their two
    # links of 12-23 mm; Malling Centenary's 80-150 mm ones get 4-6 links of 20-25 mm
    # instead of two of 40-75 mm, which could not bend around a finger. A chain of n
    # links with k = E I / l each is (n + 1)(2n + 1) / (2 n^2) times as compliant at its
    # tip as the rod (audit finding 7): 1.9 with two links, 1.26-1.41 with 4-6.
    peduncle_link_max: float = 0.025
    stem_damping: float = 0.02  # N m s/rad per hinge (leaves and the crown damp a truss)
    petiole_damping: float = 1e-3  # N m s/rad
    armature: float = 2e-7  # kg m^2, numerical regularisation of light segments
    friction_berry: float = 0.6  # berry skin on berry / plastic (wet fruit ~0.4-0.8)
    friction_leaf: float = 0.5
    friction_gripper: float = 0.5  # berry on the gripper's plastic fingers
    settle_time: float = 2.0  # s simulated after building so the plant hangs at rest
    loose_pool: int = 4  # free bodies available for cut berries at any one time
    # MuJoCo island sleeping (after settling): a plant tree whose every joint moves slower
    # than this [rad/s or m/s] for 10 steps is frozen until something touches it or its
    # velocity is set (0 turns sleeping off). 1e-3 rad/s on a 50 mm peduncle is a berry
    # creeping at 0.05 mm/s, far below anything the camera or the gripper can tell.
    sleep_tolerance: float = 1e-3
    # kg: what stays on a cut peduncle's last hinge (its stump). A near-zero mass there makes
    # the joint-space inertia matrix singular and MuJoCo diverges; a gram-scale stump is
    # both physical (a few cm of peduncle) and stable at the 2 ms step.
    stump_mass: float = 0.0005

    def segment_stiffness(self, diameter: float, modulus: float, length: float) -> float:
        """Bending stiffness ``E I / L`` of a rod segment [N m/rad]."""
        inertia = math.pi * diameter**4 / 64.0
        return modulus * inertia / max(length, 1e-3)


# --------------------------------------------------------------------------------------
# Cultivars
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CultivarProfile:
    """Distributions the scene generator samples for one cultivar (uniform in ``[lo, hi]``
    unless said otherwise).

    ``murano`` (day-neutral, dense): trusses carry many berries on short peduncles
    branching from one or two nodes of a shared stem, so berries touch. ``malling_centenary``
    (June-bearer, sparse): fewer berries per truss, each on a long independent peduncle,
    spread apart (paper sec. 3.3: it "contains fewer clusters", "peduncles are longer").
    """

    name: str
    trusses_per_plant: tuple[int, int]  # inclusive
    berries_per_truss: tuple[int, int]  # inclusive
    flowers_per_truss: tuple[int, int]  # inclusive
    nodes_per_truss: tuple[int, int]  # branch nodes berries hang from
    peduncle_length: tuple[float, float]  # m, node to calyx
    peduncle_spread: tuple[float, float]  # rad, peduncle angle from straight down
    stem_drop: tuple[float, float]  # m, vertical drop from the table lip to the first node
    overhang: tuple[float, float]  # m, how far in front of the lip the stem starts to hang
    ripe_fraction: float  # probability a berry is ripe (red)
    white_fraction: float  # probability an unripe berry is white (else green)
    ripe_diameter: tuple[float, float]  # m, equatorial diameter
    unripe_diameter: tuple[float, float]  # m
    elongation: tuple[float, float]  # length / diameter
    leaves_per_plant: tuple[int, int]  # inclusive
    min_gap: float = 0.001  # m, smallest initial gap between two bodies


#: ``trusses_per_plant`` and ``peduncle_spread`` are calibrated (simulator version 2,
#: ``benchmarks/calibrate_sim.py``, candidate "spread-narrow_trusses2-3", on training seeds
#: 1-30 against the field's no-separation test; docs/simulator.md): neither has a
#: published value, both lie inside their plausible ranges (1-4 trusses in fruit at once;
#: 0-0.8 rad, heavy berries on short peduncles hang close to vertical). ``peduncle_length``
#: is calibrated too (version 3, candidate "peduncle25-45", the same seeds and target, with
#: attempts graded from the ground truth): 25-45 mm, inside its plausible 20-60 mm
#: (the paper: "short peduncles"; no published numbers).
MURANO = CultivarProfile(
    name="murano",
    trusses_per_plant=(2, 3),
    berries_per_truss=(4, 7),
    flowers_per_truss=(0, 2),
    nodes_per_truss=(1, 2),
    peduncle_length=(0.025, 0.045),
    peduncle_spread=(0.05, 0.40),
    stem_drop=(0.14, 0.26),
    overhang=(0.08, 0.13),
    ripe_fraction=0.35,
    white_fraction=0.4,
    ripe_diameter=(0.024, 0.036),
    unripe_diameter=(0.016, 0.026),
    elongation=(1.05, 1.30),
    leaves_per_plant=(2, 4),
)

MALLING_CENTENARY = CultivarProfile(
    name="malling_centenary",
    trusses_per_plant=(1, 2),
    berries_per_truss=(1, 3),
    flowers_per_truss=(0, 1),
    nodes_per_truss=(1, 1),
    peduncle_length=(0.080, 0.150),
    peduncle_spread=(0.10, 0.55),
    stem_drop=(0.10, 0.20),
    overhang=(0.07, 0.12),
    ripe_fraction=0.45,
    white_fraction=0.4,
    ripe_diameter=(0.028, 0.040),
    unripe_diameter=(0.018, 0.028),
    elongation=(1.10, 1.35),
    leaves_per_plant=(2, 4),
)

CULTIVARS: dict[str, CultivarProfile] = {p.name: p for p in (MURANO, MALLING_CENTENARY)}


def cultivar(name: str) -> CultivarProfile:
    """The profile called ``name``; a ``ValueError`` lists the known ones."""
    try:
        return CULTIVARS[name]
    except KeyError:
        known = ", ".join(sorted(CULTIVARS))
        raise ValueError(f"unknown cultivar {name!r} (known: {known})") from None


# --------------------------------------------------------------------------------------
# Gripper
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class GripperGeometry:
    """The gripper's shape (after Xiong, From, Isler, ICRA 2018, and Xiong et al. 2019):
    six fingers on a round palm, driven closed by one cable motor, three IR sensors.

    Each finger is a straight proximal plate (pivot to knuckle) and a narrower distal plate
    bent inwards by ``distal_bend``. Closed (``angle = 0``) the proximal plates stand vertical
    on a circle of radius ``pivot_radius`` and the distal plates converge above the palm,
    leaving a small central slot where the peduncle passes and the cutter works; open,
    every finger is tilted outwards by ``open_angle`` so the fingertips form a wide cup.
    The tool point (the arm's ``q3`` height, on the arm's tool axis) is the height of the
    fingertips when fully open.

    The cup interior is a cylinder of radius ``pivot_radius - finger_radius`` above the
    palm. Three reflective IR distance sensors sit on the cup wall at 120 degrees, at
    ``ir_height`` below the tool point, looking at the axis; each sees a cone of
    ``ir_fov`` (full angle), sampled by ``ir_rays`` rays in the horizontal plane.

    A cut berry held in the closed cup can be moved into the internal store in the housing
    (``store_capacity`` berries, ``store_time`` each, emptied in ``unload_time``): it
    leaves the cup and the IR sensors' view, and its mass stays with the gripper.

    Contact rules (docs/simulator.md): a closing finger stops (stalls) when its contact
    force reaches ``stall_force`` or when it would sink more than ``stall_penetration``
    into a berry or flower (a rigid finger cannot crush fruit, but pushes a thin peduncle
    aside); the cutter's blade works between the closed fingertips, so it cuts only when
    every finger is within ``cut_max_opening`` of closed.
    """

    pivot_radius: float = 0.030
    proximal_length: float = 0.050
    distal_length: float = 0.030
    distal_bend: float = math.radians(50.0)
    open_angle: float = math.radians(30.0)
    finger_radius: float = 0.003  # half thickness of a finger plate (6 mm thick)
    finger_width: float = 0.030  # proximal plate width (six close the cup when closed)
    distal_width: float = 0.011  # the distal plates taper towards the tip
    finger_count: int = 6
    palm_thickness: float = 0.008
    housing_radius: float = 0.036
    housing_length: float = 0.080
    ir_height: float = 0.040  # below the tool point
    ir_range: float = 0.030  # m; reading 1 at contact, 0 at this distance or more
    ir_noise: float = 0.01  # standard deviation of a reading
    ir_present_level: float = 0.15  # reading above which a sensor "sees" something
    ir_fov: float = math.radians(25.0)  # full cone angle of a reflective IR sensor
    ir_rays: int = 7  # rays sampling the cone, in the horizontal plane
    slot_radius: float = 0.010  # cutter slot around the axis
    cutter_below_tip: float = 0.004  # cutter plane below the closed fingertips
    stall_force: float = 3.0  # N, finger motor stalls on this much contact force
    stall_penetration: float = 0.002  # m, a rigid finger cannot sink deeper into a berry
    cut_max_opening: float = 0.10  # opening fraction: the fingertips ring the 10 mm slot
    # the internal berry store in the housing under the palm (docs/simulator.md, "Berry
    # store"): how many berries it takes, how long a cut berry takes to drop from the
    # closed cup into it, and how long the store takes to empty over the punnet
    store_capacity: int = 5
    store_time: float = 0.25  # s
    unload_time: float = 0.5  # s

    def tip_offset(self, angle: float) -> tuple[float, float]:
        """Fingertip (radius, height above the pivot) at finger ``angle`` [rad, + outwards]."""
        r_knuckle = self.pivot_radius + self.proximal_length * math.sin(angle)
        z_knuckle = self.proximal_length * math.cos(angle)
        a = angle - self.distal_bend
        return (
            r_knuckle + self.distal_length * math.sin(a),
            z_knuckle + self.distal_length * math.cos(a),
        )

    @property
    def pivot_below_tool(self) -> float:
        """Height of the finger pivots below the tool point [m]."""
        return self.tip_offset(self.open_angle)[1]

    def finger_plates(self) -> list[tuple[np.ndarray, float, np.ndarray]]:
        """(centre, pitch about the finger's local y, half sizes) of the proximal and distal
        plates in the finger frame (pivot at the origin, local x radial outwards, z up)."""
        knuckle = np.array([0.0, 0.0, self.proximal_length])
        a = -self.distal_bend
        d = np.array([math.sin(a), 0.0, math.cos(a)])
        return [
            (knuckle / 2, 0.0,
             np.array([self.finger_radius, self.finger_width / 2, self.proximal_length / 2])),
            (knuckle + d * self.distal_length / 2, a,
             np.array([self.finger_radius, self.distal_width / 2, self.distal_length / 2])),
        ]


# --------------------------------------------------------------------------------------
# Camera
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class CameraMount:
    """The camera's fixed pose on the robot base, in the arm frame.

    The camera sits in front of and below the berries, at ``position``, looking along
    ``+y`` pitched up by ``pitch`` so one frame covers the hanging berries (about 0.45 m
    away) and the table edge behind them. Optical frame: ``x`` right in the image (= arm
    ``+x``), ``y`` down in the image, ``z`` forward.
    """

    position: tuple[float, float, float] = (0.0, -0.05, 0.15)
    pitch: float = math.radians(20.0)

    def camera_to_arm(self) -> Transform:
        """The true camera-to-arm transform (``apply`` maps camera points to arm points)."""
        c, s = math.cos(self.pitch), math.sin(self.pitch)
        z_axis = np.array([0.0, c, s])
        x_axis = np.array([1.0, 0.0, 0.0])
        y_axis = np.cross(z_axis, x_axis)
        rot = np.column_stack([x_axis, y_axis, z_axis])
        return Transform.from_rotation_translation(rot, np.array(self.position))


@dataclass(frozen=True)
class DepthNoise:
    """A D435-like depth error model.

    The stereo depth error grows with the square of the distance,
    ``sigma(z) = sigma0 + k z^2`` (RMS ~1 mm at 0.45 m for a 50 mm baseline and 0.08 px
    sub-pixel disparity). Pixels within one pixel of a depth discontinuity larger than
    ``edge_jump`` are dropped (no depth) with probability ``edge_drop`` and turned into
    "flying pixels" between the two surfaces with probability ``edge_flying``.
    """

    sigma0: float = 0.0005
    k: float = 0.0025
    edge_jump: float = 0.02
    edge_drop: float = 0.6
    edge_flying: float = 0.2


# --------------------------------------------------------------------------------------
# Servo and timing
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ServoParams:
    """The arm's joint servos: a first-order lag behind the streamed setpoints.

    ``time_constant`` ~15 ms is typical for a position-controlled stepper/servo drive
    with a stiff inner loop; at 0.25 m/s it trails the setpoint by ~4 mm. Setpoints beyond
    the joint limits, or whose velocity or acceleration (given, or implied by successive
    positions) exceed the configured limits by more than ``limit_tolerance``, fault the
    drive, as real drives do.
    """

    time_constant: float = 0.015
    limit_tolerance: float = 0.10  # fraction above the configured limit still accepted
    position_tolerance: float = 1e-6  # m or rad beyond a joint limit still accepted
    stop_deceleration_fraction: float = 0.8  # of the acceleration limit, for stop()


@dataclass(frozen=True)
class DamageModel:
    """What counts as a damaged berry (docs/simulator.md, "Damage").

    A non-target berry (ripe or unripe; flowers are not counted) is damaged when the sum
    of the gripper's normal contact forces on it stays at or above ``force`` for at least
    ``duration`` without a break. 2 N is below the puncture force of ripe strawberry
    flesh (about 1-3 N with a small probe, firm cultivars above 2.7 N) and well below the
    static load documented to bruise whole ripe berries (9.8 N for 2 s, Ferreira, Sargent,
    Brecht, Chandler 1995, HortScience 30(4):791), so it errs on the side of counting a
    bruise; ``duration`` (10 physics steps) only filters out single-step solver spikes of
    a brisk touch, which carries far less energy than a bruising impact (about 25 mJ,
    Ferreira et al. 2008, Sci. Agric. 65(5):490).
    """

    force: float = 2.0  # N
    duration: float = 0.020  # s


@dataclass(frozen=True)
class SimParams:
    """Everything the simulator needs besides the scene and the controller's Config."""

    bench: BenchLayout = field(default_factory=BenchLayout)
    physics: PhysicsParams = field(default_factory=PhysicsParams)
    damage: DamageModel = field(default_factory=DamageModel)
    gripper: GripperGeometry = field(default_factory=GripperGeometry)
    camera: CameraMount = field(default_factory=CameraMount)
    depth_noise: DepthNoise = field(default_factory=DepthNoise)
    servo: ServoParams = field(default_factory=ServoParams)
    camera_latency: float = 0.033  # s of sim time a capture takes (one 30 Hz frame)
