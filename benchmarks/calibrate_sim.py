"""Calibrate the simulator's unpublished murano cluster parameters against the field.

Run: ``.venv/bin/python benchmarks/calibrate_sim.py [--seeds N] [--first-seed S]
[--workers W] [--only NAME ...]`` (about a minute per candidate for 30 seeds on 2 cores).

What it does (docs/simulator.md, "Calibration"):

* the target is the field's no-separation test (murano, Norway; Xiong, Ge, From 2020,
  Fig. 12 and Table 1): :data:`harvester.app.evaluation.field.CALIBRATION_TOLERANCES`;
* only the ``none`` policy is run (it does not depend on our separation code); the paper
  policy's figures are never looked at here, they are the validation's prediction;
* only training seeds (default 1-30; every seed below
  :data:`harvester.app.evaluation.validation.CALIBRATION_SEEDS_BELOW` is a training seed,
  the validation uses fresh seeds from 10001);
* the candidates are murano cluster structures (berries and trusses per plant, peduncle
  spread) and finger closing forces inside their plausible ranges (docs/simulator.md
  gives the ranges). None has a published value: the paper describes murano only as
  dense, with short peduncles on shared stems, and the gripper papers give no force;
* each candidate is scored by the sum over the targets of ``(|sim - field| /
  tolerance)^2`` (a candidate within every tolerance scores below 5); the table of all
  candidates is printed, best first.

The chosen candidate is then written into ``sim_drivers/params.py`` by hand (with the
simulator version bumped): this script never changes the simulator.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from harvester.app.evaluation.field import CALIBRATION_SETTING, CALIBRATION_TOLERANCES
from harvester.app.evaluation.field import field_figures as _field_figures
from harvester.app.evaluation.harvest import AttemptResult, SceneJob
from harvester.app.evaluation.validation import CALIBRATION_SEEDS_BELOW, sim_figures
from harvester.config import Config
from sim_drivers.params import MURANO, CultivarProfile, SimParams

#: Candidates: name -> changes to the murano profile ("cultivar"), the gripper ("gripper")
#: and the physics ("physics"), each inside its plausible range (docs/simulator.md).
CANDIDATES: dict[str, dict[str, dict[str, object]]] = {
    "current": {},
    "berries3-5": {"cultivar": {"berries_per_truss": (3, 5)}},
    "spread-wide": {"cultivar": {"peduncle_spread": (0.30, 0.90)}},
    "berries3-5_spread-wide": {"cultivar": {"berries_per_truss": (3, 5),
                                            "peduncle_spread": (0.30, 0.90)}},
    "one-truss": {"cultivar": {"trusses_per_plant": (1, 1)}},
    "stall5": {"gripper": {"stall_force": 5.0}},
    "stall5_berries3-5": {"cultivar": {"berries_per_truss": (3, 5)},
                          "gripper": {"stall_force": 5.0}},
    "stall2": {"gripper": {"stall_force": 2.0}},
    # round 2 (after round 1 showed cluster counts and finger force hardly move the top
    # stage): how wide the open fingers are, and narrower peduncle spreads
    "spread-narrow": {"cultivar": {"peduncle_spread": (0.05, 0.40)}},
    "open25": {"gripper": {"open_angle": math.radians(25.0)}},
    "open20": {"gripper": {"open_angle": math.radians(20.0)}},
    "open25_berries3-5": {"cultivar": {"berries_per_truss": (3, 5)},
                          "gripper": {"open_angle": math.radians(25.0)}},
    "open20_spread-narrow": {"cultivar": {"peduncle_spread": (0.05, 0.40)},
                             "gripper": {"open_angle": math.radians(20.0)}},
    # round 3 (round 2: a narrower spread moves every figure towards the field but leaves
    # too few obstacles): narrower spreads with more berries or trusses
    "spread0.1-0.5": {"cultivar": {"peduncle_spread": (0.10, 0.50)}},
    "spread-narrow_berries5-8": {"cultivar": {"peduncle_spread": (0.05, 0.40),
                                              "berries_per_truss": (5, 8)}},
    "spread-narrow_trusses2-3": {"cultivar": {"peduncle_spread": (0.05, 0.40),
                                              "trusses_per_plant": (2, 3)}},
    "spread0.1-0.5_berries5-8": {"cultivar": {"peduncle_spread": (0.10, 0.50),
                                              "berries_per_truss": (5, 8)}},
    # round 4: the best of round 3 with more trusses (more obstacles)
    "spread-narrow_berries5-8_trusses2-3": {"cultivar": {"peduncle_spread": (0.05, 0.40),
                                                         "berries_per_truss": (5, 8),
                                                         "trusses_per_plant": (2, 3)}},
    "spread0.1-0.5_trusses2-3": {"cultivar": {"peduncle_spread": (0.10, 0.50),
                                              "trusses_per_plant": (2, 3)}},
    # round 5 (version 2, from "current" = spread-narrow_trusses2-3; stage rates now count
    # only the attempts that reached the stage, obstacle means every layer of every
    # attempt): the small obstacles the paper names for murano's central failures ("many
    # small flowers or berries growing on the same stem with the target", sec. 3.3.3),
    # more leaves, more branch nodes, longer peduncles
    "flowers1-3": {"cultivar": {"flowers_per_truss": (1, 3)}},
    "flowers2-4": {"cultivar": {"flowers_per_truss": (2, 4)}},
    "unripe12-26": {"cultivar": {"unripe_diameter": (0.012, 0.026)}},
    "leaves4-8": {"cultivar": {"leaves_per_plant": (4, 8)}},
    "nodes2-3": {"cultivar": {"nodes_per_truss": (2, 3)}},
    "peduncle30-60": {"cultivar": {"peduncle_length": (0.030, 0.060)}},
    # round 6 (round 5: a second branch node stacks berries above the target and halves
    # the top stage): every berry of a truss from one node, and siblings of more equal
    # peduncle length (side by side rather than stacked)
    "nodes1": {"cultivar": {"nodes_per_truss": (1, 1)}},
    "peduncle25-40": {"cultivar": {"peduncle_length": (0.025, 0.040)}},
    "nodes1_peduncle25-40": {"cultivar": {"nodes_per_truss": (1, 1),
                                          "peduncle_length": (0.025, 0.040)}},
    "nodes1_trusses1-2": {"cultivar": {"nodes_per_truss": (1, 1),
                                       "trusses_per_plant": (1, 2)}},
    # round 7 (round 6: siblings of more equal length bring the top stage into its
    # tolerance, but the central stage stays too easy): more siblings side by side
    "peduncle25-40_berries5-8": {"cultivar": {"peduncle_length": (0.025, 0.040),
                                              "berries_per_truss": (5, 8)}},
    "peduncle25-40_spread0.1-0.5": {"cultivar": {"peduncle_length": (0.025, 0.040),
                                                 "peduncle_spread": (0.10, 0.50)}},
    "peduncle25-40_trusses3-4": {"cultivar": {"peduncle_length": (0.025, 0.040),
                                              "trusses_per_plant": (3, 4)}},
    # round 8: the two-link chains' compliance corrected to the continuous rod's (audit
    # finding 7: a tip load bends two hinges of E I / (L / 2) 15/8 times as far as the
    # rod, three stem links 14/9 times): the same as moduli 15/8 and 14/9 times as high,
    # both inside their ranges (20-200 and 50-500 MPa)
    "rod-stiffness": {"physics": {"peduncle_modulus": 60e6 * 15 / 8,
                                  "stem_modulus": 200e6 * 14 / 9}},
    "rod-stiffness_peduncle25-40": {"cultivar": {"peduncle_length": (0.025, 0.040)},
                                    "physics": {"peduncle_modulus": 60e6 * 15 / 8,
                                                "stem_modulus": 200e6 * 14 / 9}},
    # round 9: friction, never tried before. The field's central failures (Table 2:
    # berries held together by "static contact force", obstacles pushed up with the
    # target) need berries that do not slide off each other as easily; fruit skin on fruit
    # is 0.3-0.8 (docs/simulator.md), plastic on fruit 0.3-0.7
    "berry-friction0.8": {"physics": {"friction_berry": 0.8}},
    "berry-friction0.8_peduncle25-40": {"cultivar": {"peduncle_length": (0.025, 0.040)},
                                        "physics": {"friction_berry": 0.8}},
    "gripper-friction0.7": {"physics": {"friction_gripper": 0.7}},
    "berry-friction0.4": {"physics": {"friction_berry": 0.4}},
    # round 10: a model change tried here first, before it goes into the simulator (audit
    # finding 5: reflective IR sensors see leaves and stems, which reflect strongly in the
    # near infrared; the simulated ones see only berries and flowers). "patch" names a
    # function of this script applied in the worker processes only
    "ir-sees-plants": {"patch": {"ir_sees_plants": True}},
    "ir-sees-plants_peduncle25-40": {"cultivar": {"peduncle_length": (0.025, 0.040)},
                                     "patch": {"ir_sees_plants": True}},
    # round 11: how far a finger sinks into a berry before it stalls. A berry of contact
    # stiffness k_b (0.5-3 N/mm, docs/simulator.md) lets a finger driven at 3 N in 1-6 mm;
    # 2 mm is k_b = 1.5 N/mm
    "penetration4": {"gripper": {"stall_penetration": 0.004}},
    "penetration1": {"gripper": {"stall_penetration": 0.001}},
    # round 12, with the evaluation grading each attempt from the ground truth the way
    # the field's observers did (harvester/app/evaluation/grading.py: a neighbour cut with
    # the target is a failure; a failure belongs to the layer its caught obstacle started
    # in): peduncle lengths between version 2's 20-50 mm and round 6's 25-40 mm, and round
    # 6's with more of the small flowers the paper names for murano
    "peduncle25-45": {"cultivar": {"peduncle_length": (0.025, 0.045)}},
    "peduncle22-42": {"cultivar": {"peduncle_length": (0.022, 0.042)}},
    "peduncle20-40": {"cultivar": {"peduncle_length": (0.020, 0.040)}},
    "peduncle25-40_flowers1-3": {"cultivar": {"peduncle_length": (0.025, 0.040),
                                              "flowers_per_truss": (1, 3)}},
}


def _ir_sees_plants() -> None:
    """The IR sensors also see peduncles, truss stems and leaves (MuJoCo's ray cast
    against those geoms, each sensor's rays as for the berries): the nearer of that hit
    and the berries' is the sensor's gap. Ray casting only: the physics is unchanged."""
    import mujoco

    from sim_drivers import gripper as gripper_module
    from sim_drivers.physics.model import BIT_LEAF, BIT_SEGMENT

    berries_only = gripper_module.SimGripper._gap_distances
    group = 3
    mask = np.zeros(6, dtype=np.uint8)
    mask[group] = 1

    def gap_distances(self):  # type: ignore[no-untyped-def]
        gaps = berries_only(self)
        w = self.world
        m, d = w.model, w.data
        if getattr(w, "_ir_plants_grouped", False) is False:
            plant = (m.geom_contype & (BIT_LEAF | BIT_SEGMENT)) != 0
            m.geom_group[plant] = group
            w._ir_plants_grouped = True
        pos, look = self.sensor_poses()
        rays = self._view_rays(look)
        limit = 2 * self.geometry.pivot_radius
        geomid = np.zeros(1, dtype=np.int32)
        out = gaps.copy()
        for k in range(3):
            for r in rays[k]:
                vec = np.array([r[0], r[1], 0.0])
                dist = mujoco.mj_ray(m, d, pos[k], vec, mask, 1, -1, geomid)
                if 0 <= dist < limit and dist < out[k]:
                    out[k] = dist
        if np.isfinite(out).any():
            self._any_near = True
        return out

    gripper_module.SimGripper._gap_distances = gap_distances  # type: ignore[method-assign]


PATCHES = {"ir_sees_plants": _ir_sees_plants}


def profile(name: str) -> CultivarProfile:
    """The murano profile of candidate ``name``."""
    return dataclasses.replace(MURANO, **CANDIDATES[name].get("cultivar", {}))


def sim_params(name: str) -> SimParams:
    """The simulator parameters of candidate ``name``."""
    base = SimParams()
    return dataclasses.replace(
        base, gripper=dataclasses.replace(base.gripper, **CANDIDATES[name].get("gripper", {})),
        physics=dataclasses.replace(base.physics, **CANDIDATES[name].get("physics", {})))


def _use(name: str) -> None:
    """Worker initialiser: the candidate's profile stands in for murano and its parameters
    for the defaults (of this process only; the simulator's code is not changed)."""
    from sim_drivers import params, robot

    params.CULTIVARS["murano"] = profile(name)
    chosen = sim_params(name)
    robot.SimParams = lambda: chosen  # type: ignore[assignment]
    for patch, on in CANDIDATES[name].get("patch", {}).items():
        if on:
            PATCHES[patch]()


def _run(job: SceneJob) -> list[AttemptResult]:
    from harvester.app.evaluation.harvest import _run_scene
    from harvester.logs import configure_logging

    configure_logging("json", "error", sys.stderr)
    return [dataclasses.replace(a, record=None, image=None) for a in _run_scene(job)]


def score(figures: dict, field: dict[str, float]) -> tuple[float, dict[str, float | None]]:
    """The candidate's score and its value per target."""
    total, values = 0.0, {}
    for fig, tol in CALIBRATION_TOLERANCES.items():
        value = figures[fig].value  # (rates in percent)
        values[fig] = value
        total += 25.0 if value is None else ((value - field[fig]) / tol) ** 2
    return total, values


def evaluate(name: str, seeds: list[int], workers: int) -> list[AttemptResult]:
    cultivar, policy = CALIBRATION_SETTING
    jobs = [SceneJob(cultivar, s, policy, Config()) for s in seeds]
    with ProcessPoolExecutor(max_workers=workers, initializer=_use, initargs=(name,)) as pool:
        return [a for scene in pool.map(_run, jobs) for a in scene]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=30)
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--only", action="append", choices=sorted(CANDIDATES))
    args = ap.parse_args(argv)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    if seeds[-1] >= CALIBRATION_SEEDS_BELOW:
        ap.error(f"calibration uses training seeds only (below {CALIBRATION_SEEDS_BELOW})")
    field = _field_figures(*CALIBRATION_SETTING)
    rows = []
    for name in args.only or list(CANDIDATES):
        attempts = evaluate(name, seeds, args.workers)
        total, values = score(sim_figures(attempts), field)
        rows.append((total, name, values, len(attempts)))
        print(f"{name}: score {total:.2f} " + " ".join(
            f"{k}={'-' if v is None else f'{v:.1f}'}" for k, v in values.items()),
            file=sys.stderr, flush=True)
    print(f"Calibration of murano/none on seeds {seeds[0]}-{seeds[-1]} (training seeds)\n")
    print("| candidate | score | attempts | " + " | ".join(
        f"{k} (field {field[k]:g} +- {t:g})" for k, t in CALIBRATION_TOLERANCES.items()) + " |")
    print("|" + "---|" * (3 + len(CALIBRATION_TOLERANCES)))
    for total, name, values, n in sorted(rows):
        cells = ["-" if v is None else f"{v:.1f}" for v in values.values()]
        print(f"| {name} | {total:.2f} | {n} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
