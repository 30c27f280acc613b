"""Training :class:`~harvester.perception.learned.BerryNet` on labelled frames.

Deterministic for a seed on a given machine and thread count (``torch`` deterministic
algorithms, one seeded ``numpy`` generator for crops and augmentation, no data-loader
workers). The losses (Panoptic-DeepLab's split, with CenterNet's focal loss for the heat
map): binary cross-entropy on the foreground, the penalty-reduced focal loss on the centre
heat map, and a smooth L1 on the offsets of foreground pixels.

Augmentation stands in for what the simulator does not vary: lighting (brightness,
white balance, gamma), sensor noise, and mirror images.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F

from harvester.perception.dataset import Targets
from harvester.perception.learned import OFFSET_UNIT, BerryNet, ModelMeta, to_input


@dataclass(frozen=True)
class TrainParams:
    epochs: int = 30
    batch: int = 8
    lr: float = 3e-3
    weight_decay: float = 1e-4
    #: Training crops of the network-size images (multiples of 16).
    crop: tuple[int, int] = (128, 192)
    seed: int = 1
    #: Crops centred on a random berry, the rest anywhere.
    berry_crops: float = 0.7
    #: Stop after this many optimiser steps (None: the epochs decide).
    max_steps: int | None = None


@dataclass(frozen=True)
class TrainResult:
    model: BerryNet
    meta: ModelMeta
    #: Mean loss per epoch (or per logged chunk of steps for a ``max_steps`` run).
    losses: tuple[float, ...]
    steps: int
    seconds: float


def _crop_origin(t: Targets, crop: tuple[int, int], rng: np.random.Generator,
                 berry_crops: float) -> tuple[int, int]:
    h, w = t.fg.shape
    ch, cw = crop
    if len(t.centres) and rng.random() < berry_crops:
        cv, cu = t.centres[rng.integers(len(t.centres))]
        v0 = int(cv) - ch // 2 + int(rng.integers(-ch // 4, ch // 4 + 1))
        u0 = int(cu) - cw // 2 + int(rng.integers(-cw // 4, cw // 4 + 1))
    else:
        v0 = int(rng.integers(0, max(1, h - ch + 1)))
        u0 = int(rng.integers(0, max(1, w - cw + 1)))
    return min(max(0, v0), max(0, h - ch)), min(max(0, u0), max(0, w - cw))


def _pad_to(a: np.ndarray, h: int, w: int) -> np.ndarray:
    """Zero-pad the last two axes of ``a`` up to ``(h, w)``."""
    ph, pw = h - a.shape[-2], w - a.shape[-1]
    if ph <= 0 and pw <= 0:
        return a
    pad = [(0, 0)] * (a.ndim - 2) + [(0, max(0, ph)), (0, max(0, pw))]
    return np.pad(a, pad)


def make_batch(
    items: Sequence[Targets], crop: tuple[int, int], rng: np.random.Generator,
    berry_crops: float = 0.7, augment: bool = True,
) -> dict[str, torch.Tensor]:
    """A training batch: crops of ``items`` (padded where an image is smaller), mirrored
    and relit at random when ``augment``."""
    ch, cw = crop
    rgbs, fgs, heats, offs = [], [], [], []
    for t in items:
        v0, u0 = _crop_origin(t, crop, rng, berry_crops)
        rgb = _pad_to(np.moveaxis(t.rgb[v0 : v0 + ch, u0 : u0 + cw], 2, 0), ch, cw)
        fg = _pad_to(t.fg[v0 : v0 + ch, u0 : u0 + cw], ch, cw)
        heat = _pad_to(t.heat[v0 : v0 + ch, u0 : u0 + cw], ch, cw)
        off = _pad_to(t.offset[:, v0 : v0 + ch, u0 : u0 + cw], ch, cw).copy()
        img = rgb.astype(np.float32)
        if augment:
            if rng.random() < 0.5:
                img, fg, heat, off = img[:, :, ::-1], fg[:, ::-1], heat[:, ::-1], off[:, :, ::-1]
                off[1] = -off[1]  # a view of this batch's own copy
            gain = rng.uniform(0.55, 1.45) * rng.uniform(0.85, 1.15, size=3)
            gamma = rng.uniform(0.75, 1.35)
            img = 255.0 * (np.clip(img * gain[:, None, None], 0, 255) / 255.0) ** gamma
            img = img + rng.normal(0.0, rng.uniform(0.0, 4.0), size=img.shape)
        rgbs.append(np.clip(img, 0, 255).astype(np.uint8).transpose(1, 2, 0))
        fgs.append(np.ascontiguousarray(fg))
        heats.append(np.ascontiguousarray(heat))
        offs.append(np.ascontiguousarray(off))
    return {
        "x": to_input(np.stack(rgbs)),
        "fg": torch.from_numpy(np.stack(fgs)),
        "heat": torch.from_numpy(np.stack(heats)),
        "offset": torch.from_numpy(np.stack(offs)) / OFFSET_UNIT,
    }


def losses(out: torch.Tensor, batch: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The three losses of a batch (``out``: the network's ``(N, 4, H, W)``)."""
    h, w = batch["fg"].shape[-2:]
    out = out[:, :, :h, :w]
    fg_loss = F.binary_cross_entropy_with_logits(out[:, 0], batch["fg"])
    heat = batch["heat"]
    p = torch.sigmoid(out[:, 1]).clamp(1e-4, 1 - 1e-4)
    pos = heat >= 1.0
    n_pos = pos.sum().clamp(min=1)
    pos_term = -(torch.log(p) * (1 - p) ** 2)[pos].sum()
    neg_term = -(torch.log(1 - p) * p**2 * (1 - heat) ** 4)[~pos].sum()
    centre_loss = (pos_term + neg_term) / n_pos
    fg = batch["fg"] > 0.5
    if fg.any():
        off_err = F.smooth_l1_loss(out[:, 2:4], batch["offset"], reduction="none").sum(dim=1)
        offset_loss = off_err[fg].mean()
    else:
        offset_loss = out.sum() * 0.0
    return {"fg": fg_loss, "centre": centre_loss, "offset": offset_loss,
            "total": fg_loss + centre_loss + offset_loss}


def lr_factor(step: int, steps: int, warmup: float = 0.05) -> float:
    """Learning-rate factor: a linear warm-up over the first ``warmup`` of the steps, then a
    cosine decay to zero. Pure."""
    n_warm = max(1, round(warmup * steps))
    if step < n_warm:
        return (step + 1) / n_warm
    return 0.5 * (1.0 + math.cos(math.pi * (step - n_warm) / max(1, steps - n_warm)))


def train(
    data: Sequence[Targets],
    params: TrainParams,
    meta: ModelMeta,
    progress: Callable[[int, int, float], None] | None = None,
    device: str = "cpu",
) -> TrainResult:
    """Train a fresh model on ``data`` (targets at ``meta.scale``). ``progress(step, steps,
    loss)`` is called after each step."""
    if not data:
        raise ValueError("no training images")
    torch.manual_seed(params.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    rng = np.random.default_rng(params.seed)
    model = BerryNet(meta.widths).to(device)
    per_epoch = max(1, math.ceil(len(data) / params.batch))
    steps = params.epochs * per_epoch
    if params.max_steps is not None:
        steps = min(steps, params.max_steps)
    opt = torch.optim.AdamW(model.parameters(), lr=params.lr, weight_decay=params.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda k: lr_factor(k, steps))
    model.train()
    t0 = time.perf_counter()
    history: list[float] = []
    chunk: list[float] = []
    step = 0
    while step < steps:
        order = rng.permutation(len(data))
        for start in range(0, len(order), params.batch):
            if step >= steps:
                break
            items = [data[i] for i in order[start : start + params.batch]]
            batch = {k: v.to(device) for k, v in
                     make_batch(items, params.crop, rng, params.berry_crops).items()}
            loss = losses(model(batch["x"]), batch)["total"]
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            chunk.append(float(loss.detach()))
            if progress is not None:
                progress(step, steps, chunk[-1])
        history.append(float(np.mean(chunk)))
        chunk = []
    model.eval()
    return TrainResult(model, meta, tuple(history), step, time.perf_counter() - t0)
