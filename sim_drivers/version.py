"""The simulator's version and a digest of every parameter that shapes what it does.

A simulated result is only comparable with another made by the same simulator: every
evaluation carries :data:`SIM_VERSION` and :func:`parameter_digest` (``results.json``, the
printed comparison). Bump :data:`SIM_VERSION` with any change that can move an outcome
(a parameter, a contact rule, a sensor model), and report both policies before and after
it (the developers' guide); the digest changes by itself whenever a parameter does, so a
forgotten bump still shows.

The digest covers :class:`~sim_drivers.params.SimParams` (bench, physics, gripper, camera
mount, depth noise, servos), every cultivar profile, and the module constants that decide
outcomes or what the camera sees: the cup's holding opening, the
material colours and shininess, the background; and the physics engine's version (MuJoCo).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping
from typing import Any

import mujoco

from sim_drivers import camera, gripper
from sim_drivers.params import CULTIVARS, CultivarProfile, SimParams

#: The simulator's version: bump it with any change that can move a simulated outcome.
SIM_VERSION = 5


def parameters(
    params: SimParams | None = None,
    cultivars: Mapping[str, CultivarProfile] | None = None,
) -> dict[str, Any]:
    """Every simulator parameter as plain data (the defaults unless given)."""
    return {
        "params": dataclasses.asdict(params if params is not None else SimParams()),
        "cultivars": {
            name: dataclasses.asdict(profile)
            for name, profile in sorted((cultivars if cultivars is not None else CULTIVARS)
                                        .items())
        },
        "engine": {"mujoco": mujoco.__version__},
        "constants": {
            "hold_opening": gripper.HOLD_OPENING,
            "colours": camera.COLOURS,
            "specular": camera.SPECULAR,
            "marker_colour": camera.MARKER_COLOUR,
            "background": camera.BACKGROUND.tolist(),
        },
    }


def parameter_digest(
    params: SimParams | None = None,
    cultivars: Mapping[str, CultivarProfile] | None = None,
) -> str:
    """A short digest (16 hex digits of SHA-256) of :func:`parameters`."""
    text = json.dumps(parameters(params, cultivars), sort_keys=True, default=_plain)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def describe() -> dict[str, Any]:
    """``{"version": SIM_VERSION, "digest": ...}`` for results and reports."""
    return {"version": SIM_VERSION, "digest": parameter_digest()}


def _plain(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    raise TypeError(f"not a simulator parameter value: {value!r}")
