"""Text rendering of RoI occupancy and separation plans (``harvester plan``, debug mode)."""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from harvester.perception.roi import COLUMNS, ROWS, block_name
from harvester.planning.separation import BottomPush, Drag, SeparationPlan, UpwardPush

LAYER_TITLES = {
    1: "layer 1 (top)",
    2: "layer 2 (upper central)",
    3: "layer 3 (lower central)",
    4: "layer 4 (bottom)",
}


def _mm(value: float) -> float:
    return round(float(value) * 1000.0, 1) + 0.0  # + 0.0 turns -0.0 into 0.0


def _fmt_xy(v: np.ndarray) -> str:
    return f"({_mm(v[0]):+.1f}, {_mm(v[1]):+.1f}) mm"


def render_grid(occupied: Iterable[str], counts: np.ndarray | None = None) -> list[str]:
    """A top view of one layer: rear (``+y``, the table) at the top, ``x`` to the right.
    Occupied blocks are ``#``; with ``counts`` (a ``(3, 3)`` array) each cell shows its
    point count instead."""
    names = frozenset(occupied)
    lines = ["        " + "      ".join(COLUMNS)]
    for row in reversed(range(3)):
        cells = []
        for col in range(3):
            name = block_name(row, col)
            mark = "#" if name in names else "."
            if counts is not None:
                cells.append(f"{mark}{int(counts[row, col]):>5d}")
            else:
                cells.append(f"  [{mark}] ")
        lines.append((f"  {ROWS[row]}  " + " ".join(cells)).rstrip())
    return lines


def _describe_bottom(p: BottomPush) -> list[str]:
    out = [f"  bottom push: {p.kind}  (n_h = {p.n_free}; {p.reason})"]
    if p.kind != "none":
        out.append(f"  direction D = {_fmt_xy(p.direction)}")
        out.append("  path (offsets from the target axis):")
        out += [f"    {i}: {_fmt_xy(xy)}" for i, xy in enumerate(p.path)]
    return out


def _describe_upward(p: UpwardPush) -> list[str]:
    out = [f"  upward zig-zag: {p.kind}  (n_u = {p.n_free}; {p.reason})"]
    if p.kind != "none":
        out.append(f"  direction D_u = {_fmt_xy(p.direction)}")
        out.append("  offsets: " + ", ".join(_fmt_xy(o) for o in p.offsets))
    return out


def _describe_drag(d: Drag | None) -> list[str]:
    if d is None:
        return ["  drag: none (C_C of layer 1 is free)"]
    return [f"  drag: towards {_fmt_xy(d.direction)}  ({d.reason}), then push back"]


def render_plan(
    plan: SeparationPlan,
    layers: list[frozenset[str]],
    counts: np.ndarray | None = None,
    title: str | None = None,
) -> str:
    """Per layer (1 to 4): the block grid, the chosen kind and direction, and the path;
    then the arm-frame waypoints by stage. ``layers`` are the occupied names of layers 1-4;
    ``counts`` the optional ``(4, 3, 3)`` point counts."""
    out: list[str] = []
    if title:
        out += [title, "=" * len(title)]
    describe = {
        1: _describe_drag(plan.top),
        2: _describe_upward(plan.central[1]),
        3: _describe_upward(plan.central[0]),
        4: _describe_bottom(plan.bottom),
    }
    for layer in (1, 2, 3, 4):
        out.append(LAYER_TITLES[layer])
        out += render_grid(layers[layer - 1], None if counts is None else counts[layer - 1])
        out += describe[layer]
        out.append("")
    out.append("waypoints (arm frame, mm):")
    for i, (p, stage, label) in enumerate(
        zip(plan.waypoints, plan.stages, plan.labels, strict=True)
    ):
        out.append(
            f"  {i:2d} {stage:<8s} {label:<22s} "
            f"x={_mm(p[0]):8.1f} y={_mm(p[1]):8.1f} z={_mm(p[2]):8.1f}"
        )
    return "\n".join(out)
