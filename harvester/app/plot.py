"""``harvester plot attempt ID``: one attempt's occupied RoI blocks and the gripper's path.

Like the paper's Fig. 11 (a-7): in the arm frame, the target box, the RoI blocks that were
occupied (coloured by layer), and the 3D path of the gripper's tool point through the
stored plan waypoints, with its projection on the xy plane (drawn on the floor of the 3D
view, and again in a top view beside it: rear, towards the table, at the top).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from harvester.errors import DataError
from harvester.perception.roi import block_bounds, block_name
from harvester.records import AttemptRecord, AttemptStore

LAYER_COLOURS = ("#d95f02", "#7570b3", "#1b9e77", "#66a61e")  # layers 1 to 4


class PlotError(DataError):
    """The picture cannot be drawn (no such attempt, no database); one line for the CLI."""


def _cuboid_faces(a: np.ndarray, b: np.ndarray) -> list[list[tuple[float, float, float]]]:
    x0, y0, z0 = a
    x1, y1, z1 = b
    c = [
        (x0, y0, z0),
        (x1, y0, z0),
        (x1, y1, z0),
        (x0, y1, z0),
        (x0, y0, z1),
        (x1, y0, z1),
        (x1, y1, z1),
        (x0, y1, z1),
    ]
    idx = ((0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (2, 3, 7, 6), (1, 2, 6, 5), (0, 3, 7, 4))
    return [[c[i] for i in face] for face in idx]


def draw(
    path: str | Path,
    *,
    box: tuple[np.ndarray, np.ndarray] | None,
    occupancy: np.ndarray | None,
    waypoints: np.ndarray | None,
    title: str,
    start: np.ndarray | None = None,
    extra_path: np.ndarray | None = None,
) -> Path:
    """Draw the picture to a PNG: the target ``box`` ``(lo, hi)``, its occupied blocks,
    the gripper path (``start``, if given, then the ``waypoints``), and optionally a second
    path (the debug mode's pending motion)."""
    from harvester.app.charts import png_figure

    with png_figure(path, (11, 5.2)) as fig:  # selects the headless backend
        import matplotlib.pyplot as plt
        from mpl_toolkits.mplot3d.art3d import Poly3DCollection

        ax = fig.add_subplot(1, 2, 1, projection="3d")
        top = fig.add_subplot(1, 2, 2)
        mm = 1000.0
        pts: list[np.ndarray] = []
        legend_layers: set[int] = set()
        if box is not None:
            lo, hi = (np.asarray(v, dtype=float) for v in box)
            pts += [lo, hi]
            ax.add_collection3d(
                Poly3DCollection(
                    [[tuple(np.array(p) * mm) for p in f] for f in _cuboid_faces(lo, hi)],
                    facecolor="#e31a1c",
                    edgecolor="#99000d",
                    alpha=0.55,
                )
            )
            top.add_patch(
                plt.Rectangle(
                    tuple(lo[:2] * mm),
                    (hi[0] - lo[0]) * mm,
                    (hi[1] - lo[1]) * mm,
                    facecolor="#e31a1c",
                    alpha=0.6,
                    label="target",
                )
            )
            if occupancy is not None:
                bounds = block_bounds(lo, hi)
                occ = np.asarray(occupancy, dtype=bool).reshape(4, 3, 3)
                for layer, row, col in zip(*np.nonzero(occ), strict=True):
                    a, b = bounds[layer, row, col]
                    pts += [a, b]
                    colour = LAYER_COLOURS[layer]
                    ax.add_collection3d(
                        Poly3DCollection(
                            [[tuple(np.array(p) * mm) for p in f] for f in _cuboid_faces(a, b)],
                            facecolor=colour,
                            edgecolor=colour,
                            alpha=0.18,
                        )
                    )
                    label = None if layer in legend_layers else f"layer {layer + 1} occupied"
                    legend_layers.add(layer)
                    top.add_patch(
                        plt.Rectangle(
                            tuple(a[:2] * mm),
                            (b[0] - a[0]) * mm,
                            (b[1] - a[1]) * mm,
                            facecolor=colour,
                            alpha=0.15,
                            edgecolor=colour,
                            label=label,
                        )
                    )
                    cx, cy = (a[:2] + b[:2]) / 2 * mm
                    top.text(
                        cx,
                        cy,
                        block_name(row, col),
                        fontsize=6,
                        ha="center",
                        va="center",
                        color=colour,
                        alpha=0.8,
                    )
        route = None
        if waypoints is not None and len(waypoints):
            route = np.asarray(waypoints, dtype=float).reshape(-1, 3)
            if start is not None:
                route = np.vstack([np.asarray(start, dtype=float).reshape(1, 3), route])
            pts += list(route)
        if extra_path is not None and len(extra_path):
            pts += list(np.asarray(extra_path, dtype=float).reshape(-1, 3))
        if not pts:
            raise PlotError("nothing to draw: no target box and no path")
        allp = np.array(pts) * mm
        span = np.maximum(allp.max(axis=0) - allp.min(axis=0), 1.0)
        lo_lim = allp.min(axis=0) - 0.1 * span
        hi_lim = allp.max(axis=0) + 0.1 * span
        floor = lo_lim[2]
        if route is not None:
            r = route * mm
            ax.plot(
                r[:, 0], r[:, 1], r[:, 2], "-o", color="#1f4e9c", ms=3, lw=1.6, label="gripper path"
            )
            ax.plot(
                r[:, 0],
                r[:, 1],
                np.full(len(r), floor),
                "--",
                color="#555555",
                lw=1.0,
                label="projection on xy",
            )
            ax.scatter(*r[0], color="#1f4e9c", s=30, marker="s")
            top.plot(r[:, 0], r[:, 1], "-o", color="#1f4e9c", ms=3, lw=1.4, label="gripper path")
            top.plot(r[0, 0], r[0, 1], "s", color="#1f4e9c", ms=6)
        if extra_path is not None and len(extra_path):
            e = np.asarray(extra_path, dtype=float).reshape(-1, 3) * mm
            ax.plot(e[:, 0], e[:, 1], e[:, 2], "-", color="#ff7f00", lw=2.2, label="next motion")
            top.plot(e[:, 0], e[:, 1], "-", color="#ff7f00", lw=2.0, label="next motion")
        ax.set_xlim(lo_lim[0], hi_lim[0])
        ax.set_ylim(lo_lim[1], hi_lim[1])
        ax.set_zlim(floor, hi_lim[2])
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
        ax.set_title("3D path (arm frame)")
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="upper left", fontsize=7)
        top.set_xlim(lo_lim[0], hi_lim[0])
        top.set_ylim(lo_lim[1], hi_lim[1])
        top.set_aspect("equal")
        top.set_xlabel("x (mm)")
        top.set_ylabel("y (mm), rear (table) up")
        top.set_title("projection on the xy plane")
        top.grid(True, lw=0.3)
        top.legend(loc="best", fontsize=7)
        fig.suptitle(title)
    return Path(path)


def load_attempt(db: str | Path, attempt_id: int) -> AttemptRecord:
    """One attempt of ``db``, read without writing to it (a missing or unusable database
    is a ``RecordsError`` naming it)."""
    with AttemptStore(db, readonly=True) as store:
        records = {r.id: r for r in store.attempts()}
    if attempt_id not in records:
        known = f"{min(records)}..{max(records)}" if records else "none"
        raise PlotError(f"{db}: no attempt {attempt_id} (attempts: {known})")
    return records[attempt_id]


def plot_attempt(record: AttemptRecord, out: str | Path) -> Path:
    """Draw one attempt record (its target box, occupancy and plan waypoints)."""
    box = record.target.get("box") if isinstance(record.target, dict) else None
    lohi = None if box is None else (np.asarray(box[0]), np.asarray(box[1]))
    plan = record.plan or {}
    waypoints = None if not plan.get("waypoints") else np.asarray(plan["waypoints"], dtype=float)
    kinds = []
    if plan:
        kinds.append(f"bottom {plan.get('bottom', {}).get('kind', '?')}")
        central = [c.get("kind", "?") for c in plan.get("central", [])]
        if central:
            kinds.append("central " + "/".join(central))
        kinds.append("drag" if plan.get("top") else "no drag")
    outcome = record.outcome.value + (
        f" ({record.failure_reason})" if record.failure_reason else ""
    )
    title = f"attempt {record.id} (run {record.run_id}): {outcome}"
    if kinds:
        title += "\n" + ", ".join(kinds)
    elif waypoints is None:
        title += "\nno plan stored (the attempt ended before alignment)"
    occupancy = None if record.occupancy is None else np.asarray(record.occupancy, dtype=bool)
    return draw(out, box=lohi, occupancy=occupancy, waypoints=waypoints, title=title)


# --------------------------------------------------------------------------------------
# Command line
# --------------------------------------------------------------------------------------


def add_subcommands(sub: Any) -> None:
    from harvester.app.cli.options import add_config, add_db

    p = sub.add_parser("plot", help="pictures from the attempt records")
    what = p.add_subparsers(dest="plot_command", required=True, metavar="WHAT")
    a = what.add_parser(
        "attempt", help="one attempt's occupied RoI blocks and 3D gripper path (PNG)"
    )
    a.add_argument("id", type=int, help="attempt id (see harvester report / the database)")
    a.add_argument("--out", required=True, metavar="FILE.png", help="picture to write")
    add_db(a)
    add_config(a)
    a.set_defaults(func=_plot_attempt_command)


def _plot_attempt_command(args: Any, config: Any) -> int:
    from harvester.app.cli.options import output_file

    record = load_attempt(args.db, args.id)
    out = output_file(args.out)
    path = plot_attempt(record, out)
    if not record.plan:
        import sys

        print(f"note: attempt {record.id} has no stored plan: blocks only", file=sys.stderr)
    print(path)
    return 0


def attempt_png(record: AttemptRecord) -> bytes:
    """:func:`plot_attempt`'s picture as PNG bytes (for a page that embeds it); a
    :class:`PlotError` when the record has neither a target box nor a plan."""
    from harvester.app.charts import png_bytes

    return png_bytes(lambda path: plot_attempt(record, path))
