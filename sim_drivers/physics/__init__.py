"""MuJoCo physics of a scene: hanging trusses, berries, leaves and the gripper.

The model is generated in code from a :class:`~sim_drivers.scene.Scene`:

* every truss stem and peduncle is a chain of capsule segments, each on two hinges (about
  ``x`` and ``y``) with bending stiffness ``E I / L`` and damping
  (:class:`~sim_drivers.params.PhysicsParams`); the spring rest pose is the scene's natural
  geometry, so gravity makes the plant sag to its rest pose while :class:`World` settles it;
* a berry (or flower) is a capsule with the berry's mass, rigid on the end of its
  peduncle (the last peduncle hinges are its calyx joint). A cut hands the berry over to
  one of a few parked free bodies (same shape, mass, pose and velocity) and removes the
  attached one from collisions and from the chain's load, so the berry falls and the
  stump springs back (welds for every berry would cost most of the solver time);
* a leaf is a thin box on a springy petiole hinged at the plant crown;
* the table and the irrigation tubes are static;
* the gripper is kinematically driven (mocap bodies): a palm with its housing and three
  fingers of two plates (boxes) each, placed every step from the arm's tool pose and the finger
  angle; a berry cut inside the closed cup is carried with it until the fingers open.

Collision groups keep the model small and robust: berries touch berries, leaves, the
table and the gripper; chain segments and leaves touch only the gripper (so a finger can
push a peduncle, but tangled chains never jam).

Modules: :mod:`~sim_drivers.physics.model` builds the MJCF model of a scene,
:mod:`~sim_drivers.physics.world` runs it (:class:`World`),
:mod:`~sim_drivers.physics.grasp` cuts, carries and releases berries, and
:mod:`~sim_drivers.physics.contacts` keeps the gripper's contact history.

Every step, the contact force between the gripper and each berry is logged
(:class:`ContactLog`), and the per-finger contact force is kept for the finger stall model.
"""
from sim_drivers.physics.contacts import ContactLog, HitRecord
from sim_drivers.physics.model import (
    BIT_BERRY,
    BIT_GRIPPER,
    BIT_LEAF,
    BIT_SEGMENT,
    BIT_STATIC,
    Segment,
    quat_from_z_to,
    quat_yaw_pitch,
)
from sim_drivers.physics.world import World

__all__ = [
    "BIT_BERRY", "BIT_GRIPPER", "BIT_LEAF", "BIT_SEGMENT", "BIT_STATIC", "ContactLog",
    "HitRecord", "Segment", "World", "quat_from_z_to", "quat_yaw_pitch",
]
