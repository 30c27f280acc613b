"""The learned detector's commands.

    harvester train-detector (--sim N | --data DIR) [--epochs E] [--out FILE] [--seed S]
    harvester sim dataset --frames N --out DIR [--first-seed S]
    harvester sim detectors [--frames N] [--weights FILE]

``train-detector`` renders ``N`` simulated frames (seeds from
:data:`~sim_drivers.dataset.TRAIN_SEED0`, the cultivars in turn) or reads a
dataset folder (``docs/dataset.md``), trains with a progress bar on stderr, scores the
held-out frames (the comparison seeds for ``--sim``, a seeded tenth of the folder for
``--data``) and writes the weights. ``sim detectors`` prints the colour and the learned
detector side by side on the held-out simulated frames.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from harvester.app.cli.options import (
    add_int,
    add_seed,
    add_workers,
    check_int,
    default_workers,
    output_dir,
    output_file,
)
from harvester.app.progress import Progress
from harvester.config import Config
from harvester.errors import DataError


def _workers(n: int | None) -> int:
    return n or default_workers()


def _rendered(jobs: list[tuple[int, str]], workers: int, desc: str) -> Iterator[Any]:
    """The simulated samples of ``jobs``, with a progress bar over the frames."""
    from sim_drivers import dataset as simds

    with Progress(len(jobs), desc, "frames") as bar:
        yield from bar.track(simds.sim_samples(jobs, workers))


def _command(args: argparse.Namespace) -> str:
    """The command line that repeats this training run."""
    src = f"--sim {args.sim}" if args.sim is not None else f"--data {args.data}"
    parts = [f"harvester train-detector {src} --epochs {args.epochs} --batch {args.batch}",
             f"--seed {args.seed}"]
    if args.max_steps is not None:
        parts.append(f"--max-steps {args.max_steps}")
    return " ".join(parts)


def _train(args: argparse.Namespace, config: Config) -> int:
    import torch

    from harvester.app.evaluation.detector import evaluate_detector, format_comparison
    from harvester.perception import dataset as ds
    from harvester.perception.learned import LearnedDetector, ModelMeta, pick_device, save_weights
    from harvester.perception.training import TrainParams, train
    from sim_drivers import dataset as simds

    out = output_file(args.out)  # before the training, not after
    device = pick_device(args.device)
    if args.threads:
        torch.set_num_threads(args.threads)
    meta = ModelMeta()
    workers = _workers(args.workers)
    if args.sim is not None:
        check_int("--heldout", args.heldout, 0, len(simds.HELDOUT_SEEDS))
        print(f"rendering {args.sim} simulated frames ({workers} processes) ...",
              file=sys.stderr, flush=True)
        train_jobs = simds.sim_jobs(args.sim)
        targets = [ds.make_targets(s, meta.scale)
                   for s in _rendered(train_jobs, workers, "rendering")]
        heldout = list(_rendered(simds.sim_jobs(args.heldout, simds.HELDOUT_SEEDS[0]),
                                 workers, "rendering held-out"))
        source = f"sim: {args.sim} frames, seeds {train_jobs[0][0]}..{train_jobs[-1][0]}"
    else:
        root = Path(args.data)
        names = ds.dataset_names(root)
        rng = np.random.default_rng(args.seed)
        order = rng.permutation(len(names))
        n_held = max(1, len(names) // 10) if len(names) > 1 else 0
        held = {names[i] for i in order[:n_held]}
        with Progress(len(names) - n_held, "reading", "frames") as bar:
            targets = [ds.make_targets(ds.read_sample(root, n), meta.scale)
                       for n in bar.track([n for n in names if n not in held])]
        heldout = [ds.read_sample(root, n) for n in sorted(held)]
        source = f"data: {root} ({len(targets)} training, {len(heldout)} held out)"
    params = TrainParams(epochs=args.epochs, batch=args.batch, seed=args.seed,
                         max_steps=args.max_steps)
    print(f"training on {len(targets)} images ({source}), {params.epochs} epochs, "
          f"seed {params.seed}, {torch.get_num_threads()} threads", file=sys.stderr, flush=True)
    with Progress(None, f"training ({device})", "steps") as bar:

        def step(done: int, steps: int, loss: float) -> None:
            bar.total = steps
            bar.update(done - bar.n, loss=f"{loss:.3f}")

        result = train(targets, params, meta, progress=step, device=device)
    meta = ModelMeta(
        scale=meta.scale, widths=meta.widths,
        trained=(("command", _command(args)), ("source", source), ("seed", str(params.seed)),
                 ("epochs", str(params.epochs)), ("steps", str(result.steps)),
                 ("threads", str(torch.get_num_threads())), ("device", device),
                 ("final_loss", f"{result.losses[-1]:.4f}"),
                 ("torch", str(torch.__version__))),
    )
    try:
        save_weights(out, result.model, meta)
    except OSError as exc:
        raise DataError(f"--out {out}: cannot write the weights: {exc.strerror or exc}") from None
    print(f"trained {result.steps} steps in {result.seconds:.0f} s; final loss "
          f"{result.losses[-1]:.4f}; weights written to {out}", file=sys.stderr)
    if heldout:
        learned = LearnedDetector.from_model(result.model, meta,
                                             min_area_px=config.perception.min_area_px)
        tally = evaluate_detector(learned, heldout)
        print(f"held-out frames: {len(heldout)}")
        print(format_comparison({"learned": tally}))
    return 0


def _sim_dataset(args: argparse.Namespace, config: Config) -> int:
    from harvester.perception import dataset as ds
    from sim_drivers import dataset as simds

    out = output_dir(args.out)
    first = simds.TRAIN_SEED0 if args.first_seed is None else args.first_seed
    jobs = simds.sim_jobs(args.frames, first)
    try:
        n = ds.write_dataset(out, _rendered(jobs, _workers(args.workers), "dataset"),
                             source=f"harvester sim dataset, seeds {jobs[0][0]}..{jobs[-1][0]}")
    except OSError as exc:
        raise DataError(f"--out {out}: cannot write the dataset: {exc.strerror or exc}") from None
    print(f"{n} frames written to {args.out}")
    return 0


def _sim_detectors(args: argparse.Namespace, config: Config) -> int:
    from harvester.app.evaluation.detector import evaluate_detector, format_comparison
    from harvester.perception.learned import LearnedDetector
    from harvester.perception.pipeline import make_detector
    from sim_drivers import dataset as simds

    check_int("--frames", args.frames, 1, len(simds.HELDOUT_SEEDS))
    pc = config.perception
    colour = make_detector(replace(pc, detector="colour"))
    learned = LearnedDetector(args.weights or pc.detector_weights or None,
                              pc.detector_device, min_area_px=pc.min_area_px)
    jobs = simds.sim_jobs(args.frames, simds.HELDOUT_SEEDS[0])
    print(f"rendering {len(jobs)} held-out simulated frames (seeds {jobs[0][0]}..{jobs[-1][0]}) "
          "...", file=sys.stderr, flush=True)
    samples = list(_rendered(jobs, _workers(args.workers), "rendering"))
    tallies = {"colour": evaluate_detector(colour, samples),
               "learned": evaluate_detector(learned, samples)}
    print(f"detectors on {len(samples)} held-out simulated frames "
          f"(seeds {jobs[0][0]}..{jobs[-1][0]}, both cultivars)")
    print(format_comparison(tallies))
    return 0


def add_subcommands(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("train-detector",
                       help="train the learned detector on simulated frames or a dataset folder")
    src = p.add_mutually_exclusive_group(required=True)
    add_int(src, "--sim", lo=1, metavar="N", help="train on N simulated frames")
    src.add_argument("--data", metavar="DIR", help="train on a dataset folder (docs/dataset.md)")
    add_int(p, "--epochs", default=40)
    add_int(p, "--batch", default=8)
    add_seed(p, help="seed of initialisation and augmentation")
    p.add_argument("--out", default="berry_seg.pt", help="weights file to write")
    add_int(p, "--heldout", lo=0, default=20,
            help="--sim: held-out simulated frames to score (default 20)")
    add_int(p, "--max-steps", default=None, help="stop after this many steps")
    add_workers(p, help="processes rendering frames")
    add_int(p, "--threads", default=None, help="torch threads")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default="cpu",
                   help="where to train (default cpu: reproducible; auto: CUDA when available)")
    p.set_defaults(func=_train)


def add_sim_subcommands(sim_sub: argparse._SubParsersAction) -> None:
    p = sim_sub.add_parser("dataset", help="write labelled simulated frames (docs/dataset.md)")
    add_int(p, "--frames", default=100)
    add_seed(p, flag="--first-seed", default=None,
             help="first scene seed (default: the training seeds' first, 100000)")
    p.add_argument("--out", required=True, help="dataset folder")
    add_workers(p)
    p.set_defaults(func=_sim_dataset)
    p = sim_sub.add_parser("detectors",
                           help="colour and learned detector side by side on held-out frames")
    add_int(p, "--frames", default=40, help="held-out frames (max 40)")
    p.add_argument("--weights", help="weights file (default: perception.detector_weights or "
                   "the shipped file)")
    add_workers(p)
    p.set_defaults(func=_sim_detectors)
