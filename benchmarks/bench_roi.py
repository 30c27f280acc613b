"""Benchmark: RoI block counting on a full 1280x720 cloud against 36 Open3D box crops.

    python benchmarks/bench_roi.py [--repeat N]

The cloud is one point per pixel of a synthetic D435-like frame (a berry cluster in front
of the table, de-projected with the default intrinsics). Both methods run pinned to one
core in the same process, on the same cloud and target box. Goal (issue "Foundation"):
``count_blocks`` under 5 ms and at least 20 times faster than the crops. ``rows()`` gives
the same figures to ``run_all.py`` (``make bench``).
"""

from __future__ import annotations

import argparse
import os

import numpy as np
from table import Row
from timing import median_ms

from harvester.config import CameraConfig
from harvester.perception.roi import count_blocks, occupancy, occupied_blocks

try:
    import open3d as o3d
except ImportError:  # pragma: no cover - open3d is a project dependency
    o3d = None


def synthetic_frame_cloud(seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (921600, 3) arm-frame cloud: table plane behind, spheres (berries) in front; and the
    target berry's box."""
    cam = CameraConfig()
    rng = np.random.default_rng(seed)
    cam_pos = np.array([0.0, 0.0, 0.30])  # camera at the arm base, looking along +y
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    rays = np.stack([(u - cam.cx) / cam.fx, np.ones_like(u, float), -(v - cam.cy) / cam.fy], -1)
    rays = rays.reshape(-1, 3)
    depth = np.full(len(rays), 0.55)  # the table, 150 mm behind the berries
    target = np.array([0.0, 0.40, 0.30])
    centres = [target] + [
        target + rng.uniform([-0.08, -0.05, -0.10], [0.08, 0.05, 0.06]) for _ in range(25)
    ]
    for c in centres:  # ray-sphere intersections, nearest hit wins
        oc = cam_pos - c
        b = rays @ oc
        cc = oc @ oc - 0.015**2
        a = np.einsum("ij,ij->i", rays, rays)
        disc = b * b - a * cc
        hit = disc > 0
        t = np.where(hit, (-b - np.sqrt(np.where(hit, disc, 0))) / a, np.inf)
        depth = np.minimum(depth, t)
    depth += rng.normal(0, 0.001, len(depth)) * depth
    pts = cam_pos + rays * depth[:, None]
    return pts, target - 0.015, target + 0.015


def crops_36(cloud, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """The baseline: one Open3D axis-aligned crop per block."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    w, d, h = hi - lo
    xs = [(x0 - w, x0), (x0, x1), (x1, x1 + w)]
    ys = [(y0 - d, y0), (y0, y1), (y1, y1 + d)]
    zs = [(z1, z1 + h), (z0 + h / 2, z1), (z0, z0 + h / 2), (z0 - 2 * h, z0)]
    counts = np.zeros((4, 3, 3), dtype=np.int64)
    for layer in range(4):
        for row in range(3):
            for col in range(3):
                zlo = z1 + 0.2 * h if (layer, row, col) == (0, 1, 1) else zs[layer][0]
                box = o3d.geometry.AxisAlignedBoundingBox(
                    [xs[col][0], ys[row][0], zlo], [xs[col][1], ys[row][1], zs[layer][1]]
                )
                counts[layer, row, col] = len(cloud.crop(box).points)
    return counts


def measure(repeat: int = 50) -> dict:
    """Median times (ms) of ``count_blocks`` on float64 and float32 clouds and, when Open3D is
    installed, of the 36 crops; pinned to one core (this sets the process's CPU affinity)."""
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    pts64, lo, hi = synthetic_frame_cloud()
    pts32 = pts64.astype(np.float32)
    counts = count_blocks(pts64, lo, hi)
    out = {
        "cpu": cpu,
        "points": len(pts64),
        "in_roi": int(counts.sum()),
        "occupied": sorted(occupied_blocks(occupancy(counts)[3])),
        "t64": median_ms(lambda: count_blocks(pts64, lo, hi), repeat),
        "t32": median_ms(lambda: count_blocks(pts32, lo, hi), repeat),
        "t_crop": None,
        "disagree": None,
    }
    if o3d is not None:
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts64))
        crop_counts = crops_36(cloud, lo, hi)
        # Open3D's crop is closed on both sides; away from the edges the counts agree.
        out["disagree"] = int(np.abs(crop_counts - counts).sum())
        out["t_crop"] = median_ms(lambda: crops_36(cloud, lo, hi), max(5, repeat // 10))
    return out


def rows(quick: bool = False) -> list[Row]:
    m = measure(10 if quick else 50)
    label = "36 Open3D box crops" if m["t_crop"] is not None else "open3d missing"
    return [
        Row("RoI counting", f"count_blocks, {name} cloud ({m['points']} points)", m[key], "ms",
            m["t_crop"], label, "< 5 ms, >= 20x faster than the crops")
        for name, key in (("float64", "t64"), ("float32", "t32"))
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=50)
    args = parser.parse_args()
    m = measure(args.repeat)
    t64, t32, t_crop = m["t64"], m["t32"], m["t_crop"]

    print(f"cloud: {m['points']} points, {m['in_roi']} in the RoI; pinned to CPU {m['cpu']}")
    print(f"occupied blocks (layer 4): {m['occupied']}")
    print()
    print("| method | median time (ms) | speed-up vs crops |")
    print("|---|---|---|")
    if t_crop is not None:
        print(f"| 36 Open3D box crops (baseline) | {t_crop:.2f} | 1.0x |")
        print(f"| count_blocks, float64 cloud | {t64:.2f} | {t_crop / t64:.0f}x |")
        print(f"| count_blocks, float32 cloud | {t32:.2f} | {t_crop / t32:.0f}x |")
        print()
        print(f"points counted differently by the crops (closed bins at block faces): "
              f"{m['disagree']}")
    else:
        print(f"| count_blocks, float64 cloud | {t64:.2f} | open3d missing |")
        print(f"| count_blocks, float32 cloud | {t32:.2f} | open3d missing |")
    print("goal: count_blocks under 5 ms, at least 20x faster than the crops")


if __name__ == "__main__":
    main()
