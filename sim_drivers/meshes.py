"""Triangle meshes of the scene's objects for the ray-casting camera (pure numpy).

Every builder returns ``(vertices (N, 3) float, triangles (M, 3) int)`` in metres, in the
object's local frame. Berries and flowers use the calyx as origin with their axis along
``-z``; segments run from the origin to their tip.
"""

from __future__ import annotations

import math

import numpy as np

Mesh = tuple[np.ndarray, np.ndarray]


def merge(meshes: list[Mesh]) -> Mesh:
    """One mesh from several (vertex indices offset)."""
    vs, fs, off = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    if not vs:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    return np.concatenate(vs), np.concatenate(fs)


def _frame(axis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors perpendicular to ``axis`` and to each other."""
    a = axis / np.linalg.norm(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    u = np.cross(a, helper)
    u /= np.linalg.norm(u)
    return u, np.cross(a, u)


def revolve(profile_z: np.ndarray, profile_r: np.ndarray, sides: int) -> Mesh:
    """Surface of revolution about ``z``; profile ends with ``r = 0`` are closed by poles."""
    th = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    rings = []
    for z, r in zip(profile_z, profile_r, strict=True):
        rings.append(np.column_stack([r * np.cos(th), r * np.sin(th), np.full(sides, z)]))
    v = np.concatenate(rings)
    f = []
    n = len(profile_z)
    for i in range(n - 1):
        for j in range(sides):
            a, b = i * sides + j, i * sides + (j + 1) % sides
            c, d = a + sides, b + sides
            f.append((a, c, b))
            f.append((b, c, d))
    return v, np.array(f, dtype=np.int64)


def berry(diameter: float, length: float, sides: int = 18, rings: int = 12) -> Mesh:
    """A strawberry: rounded shoulders a third of the way down, tapering to a blunt tip."""
    radius = diameter / 2
    u = np.linspace(0.0, 1.0, rings)
    shoulder = 0.32
    r = np.where(
        u <= shoulder,
        radius * np.sqrt(np.sin(0.5 * math.pi * np.clip(u / shoulder, 0, 1))),
        radius * np.clip(1 - np.clip((u - shoulder) / (1 - shoulder), 0, 1) ** 2.4, 0, 1) ** 0.55,
    )
    r[0] = radius * 0.25  # flat top under the calyx
    r[-1] = radius * 0.05
    return revolve(-u * length, r, sides)


def calyx(diameter: float, length: float, sepals: int = 8) -> Mesh:
    """Star of green sepals over the berry's shoulders."""
    radius = diameter / 2
    v, f = [np.array([0.0, 0.0, 0.001])], []
    for k in range(sepals):
        a = 2 * math.pi * k / sepals
        half = math.pi / sepals * 0.55
        for da in (-half, half):
            v.append([0.3 * radius * math.cos(a + da), 0.3 * radius * math.sin(a + da),
                      -0.03 * length])
        v.append([0.95 * radius * math.cos(a), 0.95 * radius * math.sin(a), -0.17 * length])
        i = 1 + 3 * k
        f.append((0, i, i + 1))
        f.append((i, i + 2, i + 1))
    return np.array(v), np.array(f, dtype=np.int64)


def disc(radius: float, z: float, sides: int = 12, wobble: float = 0.0, lobes: int = 0) -> Mesh:
    """A flat fan in the plane ``z`` (petal outlines with ``lobes`` and ``wobble``)."""
    th = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    r = radius * (1 - wobble + wobble * np.abs(np.cos(lobes * th / 2))) if lobes else radius
    ring = np.column_stack([r * np.cos(th), r * np.sin(th), np.full(sides, z)])
    v = np.vstack([[0.0, 0.0, z], ring])
    f = [(0, 1 + j, 1 + (j + 1) % sides) for j in range(sides)]
    return v, np.array(f, dtype=np.int64)


def flower(diameter: float) -> tuple[Mesh, Mesh]:
    """(petals, centre) of an open flower facing ``-z``."""
    petals = disc(diameter / 2, -0.004, sides=30, wobble=0.35, lobes=5)
    centre = revolve(np.array([-0.002, -0.005, -0.0062]),
                     np.array([diameter * 0.16, diameter * 0.16, 0.0]), 10)
    return petals, centre


def tube(a: np.ndarray, b: np.ndarray, radius: float, sides: int = 6) -> Mesh:
    """An open cylinder from ``a`` to ``b``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    u, w = _frame(b - a)
    th = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    ring = radius * (np.outer(np.cos(th), u) + np.outer(np.sin(th), w))
    v = np.vstack([a + ring, b + ring])
    f = []
    for j in range(sides):
        k = (j + 1) % sides
        f.append((j, k, sides + j))
        f.append((k, sides + k, sides + j))
    return v, np.array(f, dtype=np.int64)


def polyline_tube(points: np.ndarray, radius: float, sides: int = 6) -> Mesh:
    return merge([tube(points[i], points[i + 1], radius, sides) for i in range(len(points) - 1)])


def cylinder(radius: float, z0: float, z1: float, sides: int = 20) -> Mesh:
    """A closed cylinder about ``z`` from ``z0`` to ``z1``."""
    side = tube(np.array([0.0, 0.0, z0]), np.array([0.0, 0.0, z1]), radius, sides)
    return merge([side, disc(radius, z0, sides), disc(radius, z1, sides)])


def box(lo: np.ndarray, hi: np.ndarray) -> Mesh:
    """An axis-aligned box."""
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    c = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                  for z in (lo[2], hi[2])])
    f = np.array([
        (0, 1, 3), (0, 3, 2), (4, 6, 7), (4, 7, 5), (0, 4, 5), (0, 5, 1),
        (2, 3, 7), (2, 7, 6), (0, 2, 6), (0, 6, 4), (1, 5, 7), (1, 7, 3),
    ], dtype=np.int64)
    return c, f


def leaflet(centre: np.ndarray, along: np.ndarray, across: np.ndarray, length: float,
            width: float, sides: int = 16) -> Mesh:
    """A serrated elliptic leaflet whose base is at ``centre``, pointing along ``along``."""
    th = np.linspace(0.0, 2 * math.pi, sides, endpoint=False)
    serr = 1.0 + 0.06 * np.cos(th * 8)
    ring = (centre + np.outer(0.5 * length * (1 + np.cos(th)) * serr, along)
            + np.outer(0.5 * width * np.sin(th) * serr, across))
    mid = centre + 0.5 * length * along
    v = np.vstack([mid, ring])
    f = [(0, 1 + j, 1 + (j + 1) % sides) for j in range(sides)]
    return v, np.array(f, dtype=np.int64)


def leaf(blade_centre: np.ndarray, normal: np.ndarray, size: float) -> tuple[Mesh, Mesh]:
    """(blade of three leaflets, petiole) of a trifoliate leaf whose petiole starts at the
    local origin."""
    n = normal / np.linalg.norm(normal)
    d = blade_centre - np.dot(blade_centre, n) * n
    main = d / np.linalg.norm(d) if np.linalg.norm(d) > 1e-9 else _frame(n)[0]
    side = np.cross(n, main)
    blades = []
    for ang in (-1.0, 0.0, 1.0):
        along = math.cos(ang) * main + math.sin(ang) * side
        across = np.cross(n, along)
        blades.append(leaflet(blade_centre, along, across, size, size * 0.62))
    return merge(blades), tube(np.zeros(3), blade_centre, 0.0015, 5)


def grid_xz(x0: float, x1: float, z0: float, z1: float, y: float, nx: int, nz: int) -> Mesh:
    """A vertical rectangle in the plane ``y`` split into ``nx`` by ``nz`` quads (fine
    enough for a per-triangle highlight to vary across it)."""
    xs, zs = np.linspace(x0, x1, nx + 1), np.linspace(z0, z1, nz + 1)
    gx, gz = np.meshgrid(xs, zs)
    v = np.column_stack([gx.ravel(), np.full(gx.size, y), gz.ravel()])
    f = []
    for i in range(nz):
        for j in range(nx):
            a = i * (nx + 1) + j
            f.append((a, a + 1, a + nx + 1))
            f.append((a + 1, a + nx + 2, a + nx + 1))
    return v, np.array(f, dtype=np.int64)
