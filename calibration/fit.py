"""The maths of the extrinsic calibration: rigid fits and sphere fits (pure, numpy only).

Everything here is a function of numpy arrays returning frozen dataclasses: no I/O, no
global state. Random sampling (RANSAC) takes a seed, so results are reproducible.

* :func:`kabsch` -- the least-squares rigid transform (rotation + translation, no scale)
  between paired points (Kabsch / Umeyama without scale, reflections excluded).
* :func:`fit_rigid_robust` -- the same inside RANSAC on minimal 3-point samples, then
  refined on the inliers with iterative trimming by residual: outlier pairs (a frame where
  the marker was occluded or mislocated) are rejected and reported.
* :func:`fit_sphere` / :func:`fit_sphere_known_radius` -- an algebraic least-squares sphere
  (``|p|^2 = 2 c.p + k``), and the robust known-radius fit the marker needs: algebraic
  4-point hypotheses inside RANSAC scored with the known radius, then a geometric
  Gauss-Newton refinement of the centre with the radius held fixed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from harvester.geometry import Transform


def _points(p: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(p, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must have shape (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    return a


# --------------------------------------------------------------------------------------
# Rigid transforms
# --------------------------------------------------------------------------------------


def kabsch(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None) -> Transform:
    """The rigid transform ``T`` (proper rotation, no scale) minimising
    ``sum w_i |T(src_i) - dst_i|^2``. Needs at least 3 pairs not all on one line."""
    a, b = _points(src, "src"), _points(dst, "dst")
    if a.shape != b.shape:
        raise ValueError(f"src and dst differ in shape: {a.shape} and {b.shape}")
    if len(a) < 3:
        raise ValueError(f"a rigid fit needs at least 3 point pairs, got {len(a)}")
    w = np.ones(len(a)) if weights is None else np.asarray(weights, dtype=float).reshape(-1)
    if w.shape != (len(a),) or np.any(w < 0) or w.sum() <= 0:
        raise ValueError("weights must be one non-negative number per pair, not all zero")
    w = w / w.sum()
    ca, cb = w @ a, w @ b
    h = (a - ca).T @ ((b - cb) * w[:, None])
    u, s, vt = np.linalg.svd(h)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        raise ValueError("the points are (nearly) collinear: the rotation is not determined")
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return Transform.from_rotation_translation(rot, cb - rot @ ca)


@dataclass(frozen=True, eq=False)
class RigidFit:
    """A robust rigid fit ``dst ~ transform(src)``.

    ``residuals`` [m] are ``|transform(src_i) - dst_i|`` for every pair (outliers included);
    ``inliers`` marks the pairs the final fit used; ``rms`` and ``worst`` (and its index
    ``worst_index``) are over the inliers only."""

    transform: Transform
    residuals: np.ndarray
    inliers: np.ndarray

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))

    @property
    def rms(self) -> float:
        r = self.residuals[self.inliers]
        return float(np.sqrt(np.mean(r * r)))

    @property
    def worst_index(self) -> int:
        r = np.where(self.inliers, self.residuals, -1.0)
        return int(np.argmax(r))

    @property
    def worst(self) -> float:
        return float(self.residuals[self.worst_index])


def residuals(transform: Transform, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``|transform(src_i) - dst_i|`` [same unit as the points]."""
    return np.linalg.norm(transform.apply(_points(src, "src")) - _points(dst, "dst"), axis=1)


def fit_rigid_robust(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    threshold: float = 0.005,
    min_inliers: int = 4,
    iterations: int = 300,
    trim_sigma: float = 3.0,
    seed: int = 0,
) -> RigidFit:
    """Rigid ``dst ~ T(src)`` with outlier rejection.

    RANSAC on 3-pair samples keeps the hypothesis with the most pairs within ``threshold``
    [m] (ties: the smaller sum of inlier residuals); its inliers are refitted with
    :func:`kabsch`, then trimmed iteratively: a pair is kept while its residual is at most
    ``max(trim_sigma * robust sigma, a tenth of threshold)`` and at most ``threshold``,
    where the robust sigma is 1.4826 times the median residual of the current inliers
    (until the inlier set stops changing). Raises ``ValueError`` when fewer than
    ``min_inliers`` pairs agree."""
    a, b = _points(src, "src"), _points(dst, "dst")
    if a.shape != b.shape:
        raise ValueError(f"src and dst differ in shape: {a.shape} and {b.shape}")
    n = len(a)
    if n < max(3, min_inliers):
        raise ValueError(f"a robust rigid fit needs at least {max(3, min_inliers)} pairs, got {n}")
    rng = np.random.default_rng(seed)
    # all 3-pair hypotheses at once: batched Kabsch
    idx = np.stack([rng.choice(n, 3, replace=False) for _ in range(iterations)])
    pa, pb = a[idx], b[idx]  # (I, 3, 3): sample, pair, xyz
    ca, cb = pa.mean(axis=1), pb.mean(axis=1)
    h = np.einsum("ikx,iky->ixy", pa - ca[:, None], pb - cb[:, None])
    u, sv, vt = np.linalg.svd(h)
    good = sv[:, 1] > 1e-12 * np.maximum(sv[:, 0], 1e-300)  # not collinear
    d = np.sign(np.linalg.det(np.einsum("iyx,izy->ixz", vt, u)))
    d[d == 0] = 1.0
    fix = np.ones((iterations, 3))
    fix[:, 2] = d
    rot = np.einsum("iyx,iy,izy->ixz", vt, fix, u)  # V diag(1, 1, d) U^T
    trans = cb - np.einsum("ixy,iy->ix", rot, ca)
    res = np.linalg.norm(np.einsum("ixy,ny->inx", rot, a) + trans[:, None] - b[None], axis=2)
    within = (res <= threshold) & good[:, None]
    counts = within.sum(axis=1)
    spread = np.where(within, res, 0.0).sum(axis=1)
    order = np.lexsort((spread, -counts))  # most inliers, then the smaller residual sum
    best = (int(counts[order[0]]), float(spread[order[0]]))
    best_mask = within[order[0]]
    if best[0] < max(3, min_inliers):
        raise ValueError(
            f"no rigid transform fits {max(3, min_inliers)} of the {n} point pairs within "
            f"{threshold * 1000:.1f} mm (best: {max(best[0], 0)})"
        )
    mask = best_mask
    for _ in range(50):
        t = kabsch(a[mask], b[mask])
        r = residuals(t, a, b)
        sigma = 1.4826 * float(np.median(r[mask]))
        limit = min(threshold, max(trim_sigma * sigma, threshold / 10))
        new = r <= limit
        if new.sum() < max(3, min_inliers):
            break
        if np.array_equal(new, mask):
            break
        mask = new
    t = kabsch(a[mask], b[mask])
    return RigidFit(t, residuals(t, a, b), mask.copy())


def rotation_angle(rotation: np.ndarray) -> float:
    """The angle [rad] of a rotation matrix (0 for the identity)."""
    c = (float(np.trace(np.asarray(rotation, dtype=float))) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def transform_error(a: Transform, b: Transform) -> tuple[float, float]:
    """(translation difference [m], rotation difference [rad]) between two transforms."""
    dt = float(np.linalg.norm(a.translation - b.translation))
    return dt, rotation_angle(a.rotation.T @ b.rotation)


# --------------------------------------------------------------------------------------
# Spheres
# --------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class SphereFit:
    """A fitted sphere: ``centre`` (3,), ``radius``, the inlier mask of the input points,
    and ``rms`` [m] of the inliers' radial residuals ``|p - centre| - radius``."""

    centre: np.ndarray
    radius: float
    inliers: np.ndarray
    rms: float

    @property
    def n_inliers(self) -> int:
        return int(np.count_nonzero(self.inliers))


def fit_sphere(points: np.ndarray) -> tuple[np.ndarray, float]:
    """Algebraic least-squares sphere through ``points`` (at least 4, not coplanar):
    solves ``|p|^2 = 2 c.p + k`` for ``c`` and ``k``; (centre, radius)."""
    p = _points(points, "points")
    if len(p) < 4:
        raise ValueError(f"a sphere fit needs at least 4 points, got {len(p)}")
    mean = p.mean(axis=0)
    q = p - mean  # centred for conditioning
    a = np.column_stack([2.0 * q, np.ones(len(q))])
    sol, *_ = np.linalg.lstsq(a, np.einsum("ij,ij->i", q, q), rcond=None)
    c = sol[:3]
    r2 = sol[3] + c @ c
    if not np.isfinite(r2) or r2 <= 0:
        raise ValueError("the points do not determine a sphere")
    return c + mean, float(np.sqrt(r2))


def _refine_centre(p: np.ndarray, centre: np.ndarray, radius: float, steps: int = 20
                   ) -> np.ndarray:
    """Gauss-Newton on ``sum (|p - c| - radius)^2`` over ``c``, radius fixed."""
    c = centre.astype(float).copy()
    for _ in range(steps):
        d = p - c
        dist = np.linalg.norm(d, axis=1)
        dist = np.maximum(dist, 1e-12)
        res = dist - radius
        jac = -d / dist[:, None]  # d res / d c
        step, *_ = np.linalg.lstsq(jac, -res, rcond=None)
        c += step
        if np.linalg.norm(step) < 1e-9:
            break
    return c


def fit_sphere_known_radius(
    points: np.ndarray,
    radius: float,
    *,
    threshold: float | None = None,
    iterations: int = 200,
    radius_tolerance: float = 0.25,
    seed: int = 0,
) -> SphereFit:
    """Robust fit of a sphere of known ``radius`` [m] to surface ``points`` (a visible cap).

    RANSAC: batches of algebraic 4-point spheres (:func:`fit_sphere`'s model); hypotheses
    whose radius is within ``radius_tolerance`` (fraction) of ``radius`` are scored by the
    points with ``||p - c| - radius| <= threshold`` (default: a tenth of the radius). The
    best centre is refined by Gauss-Newton with the radius fixed, twice, re-selecting the
    inliers in between. Raises ``ValueError`` when no hypothesis is plausible."""
    p = _points(points, "points")
    if not radius > 0:
        raise ValueError(f"radius must be > 0, got {radius}")
    if len(p) < 4:
        raise ValueError(f"a sphere fit needs at least 4 points, got {len(p)}")
    thr = radius / 10 if threshold is None else float(threshold)
    rng = np.random.default_rng(seed)
    mean = p.mean(axis=0)
    q = p - mean
    qq = np.einsum("ij,ij->i", q, q)
    # all hypotheses at once: (iterations, 4, 4) systems [2 q, 1] [c, k] = |q|^2
    idx = np.stack([rng.choice(len(q), 4, replace=False) for _ in range(iterations)])
    a = np.concatenate([2.0 * q[idx], np.ones((iterations, 4, 1))], axis=2)
    rhs = qq[idx]
    ok = np.abs(np.linalg.det(a)) > 1e-18
    best_count, best_c = -1, None
    if np.any(ok):
        sol = np.linalg.solve(a[ok], rhs[ok][..., None])[..., 0]
        c = sol[:, :3]
        r2 = sol[:, 3] + np.einsum("ij,ij->i", c, c)
        with np.errstate(invalid="ignore"):
            r = np.sqrt(np.where(r2 > 0, r2, np.nan))
        plausible = np.abs(r - radius) <= radius_tolerance * radius
        for ci in c[plausible]:
            res = np.abs(np.linalg.norm(q - ci, axis=1) - radius)
            count = int(np.count_nonzero(res <= thr))
            if count > best_count:
                best_count, best_c = count, ci
    if best_c is None or best_count < 4:
        raise ValueError("no sphere of the marker's radius fits the points")
    c = best_c
    mask = np.abs(np.linalg.norm(q - c, axis=1) - radius) <= thr
    for _ in range(2):
        c = _refine_centre(q[mask], c, radius)
        res = np.abs(np.linalg.norm(q - c, axis=1) - radius)
        sigma = 1.4826 * float(np.median(res[mask]))
        mask = res <= min(thr, max(3.0 * sigma, 1e-5))
        if np.count_nonzero(mask) < 4:
            raise ValueError("too few points on the sphere after refinement")
    c = _refine_centre(q[mask], c, radius)
    res = np.linalg.norm(q - c, axis=1) - radius
    return SphereFit(c + mean, float(radius), mask, float(np.sqrt(np.mean(res[mask] ** 2))))
