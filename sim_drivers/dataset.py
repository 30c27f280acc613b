"""Labelled simulated frames for the learned detector (the simulator's side of
:mod:`harvester.perception.dataset`): each ripe berry's visible pixels from the camera's
instance ids, and its visible fraction from :meth:`SimCamera.unoccluded_pixels`."""

from __future__ import annotations

from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor

import numpy as np

from harvester.config import Config
from harvester.perception.dataset import Sample
from sim_drivers.robot import SimRobot

#: The seeds ``train-detector --sim N`` trains on start here (the perception accuracy seeds
#: 7000-7049 and the detector comparison seeds stay out of training).
TRAIN_SEED0 = 100_000
#: Held-out seeds of the detector comparison: 60 frames, enough for 30 or more partly
#: occluded berries (simulator version 3's murano clusters have fewer than version 2's,
#: whose 40 frames 9000-9039 sufficed).
HELDOUT_SEEDS: tuple[int, ...] = tuple(range(9000, 9060))

CULTIVARS = ("murano", "malling_centenary")


def sim_sample(seed: int, cultivar: str) -> Sample:
    """The simulated camera's frame of scene ``seed`` at the start pose, labelled with the
    ripe berries' instance ids (renumbered 1..K) and their visible fractions."""
    robot = SimRobot.from_seed(seed, cultivar, Config())
    frame = robot.camera.capture()
    inst = frame.extra["instance"]
    out = np.zeros(inst.shape, np.uint16)
    visible: dict[int, float] = {}
    k = 0
    for berry in robot.world.scene.ripe_berries:
        px = inst == berry.id
        n = int(np.count_nonzero(px))
        if n == 0:
            continue
        k += 1
        out[px] = k
        full = robot.camera.unoccluded_pixels(berry.id)
        visible[k] = min(1.0, n / full) if full > 0 else 1.0
    return Sample(f"{cultivar}-{seed}", np.asarray(frame.rgb), out, visible,
                  np.asarray(frame.depth, np.float32))


def _sim_job(job: tuple[int, str]) -> Sample:
    return sim_sample(*job)


def sim_jobs(n: int, first_seed: int = TRAIN_SEED0,
             cultivars: tuple[str, ...] = CULTIVARS) -> list[tuple[int, str]]:
    """``n`` (seed, cultivar) pairs: consecutive seeds, cultivars taken in turn."""
    return [(first_seed + i, cultivars[i % len(cultivars)]) for i in range(n)]


def sim_samples(jobs: list[tuple[int, str]], workers: int = 1) -> Iterator[Sample]:
    """Simulated samples for ``jobs``, in order, rendered in ``workers`` processes."""
    if workers <= 1:
        for job in jobs:
            yield _sim_job(job)
        return
    with ProcessPoolExecutor(max_workers=workers) as pool:
        yield from pool.map(_sim_job, jobs, chunksize=4)
