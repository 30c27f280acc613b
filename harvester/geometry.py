"""Rigid transforms and axis-aligned boxes (pure, numpy only)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def _as_points(points: np.ndarray) -> np.ndarray:
    p = np.asarray(points, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    return p


@dataclass(frozen=True, eq=False)
class Transform:
    """A rigid transform ``x' = R x + t`` held as a 4x4 homogeneous matrix.

    ``a_to_b.apply(points_in_a)`` gives the points in frame ``b``; ``b_to_c @ a_to_b`` is
    ``a_to_c``.
    """

    matrix: np.ndarray

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=float)
        if m.shape != (4, 4):
            raise ValueError(f"a transform is a 4x4 matrix, got shape {m.shape}")
        if not np.all(np.isfinite(m)):
            raise ValueError("a transform must be finite")
        if not np.allclose(m[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"the last row of a transform must be [0, 0, 0, 1], got {m[3]}")
        r = m[:3, :3]
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ValueError("the rotation part is not a proper rotation (orthonormal, det +1)")
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)

    @classmethod
    def identity(cls) -> Transform:
        return cls(np.eye(4))

    @classmethod
    def from_rotation_translation(cls, rotation: np.ndarray, translation: np.ndarray) -> Transform:
        m = np.eye(4)
        m[:3, :3] = np.asarray(rotation, dtype=float)
        m[:3, 3] = np.asarray(translation, dtype=float).reshape(3)
        return cls(m)

    @classmethod
    def from_translation(cls, translation: np.ndarray) -> Transform:
        return cls.from_rotation_translation(np.eye(3), translation)

    @classmethod
    def about_z(cls, angle: float, translation: np.ndarray = (0.0, 0.0, 0.0)) -> Transform:
        """A rotation of ``angle`` radians about ``z``, then a translation."""
        c, s = np.cos(angle), np.sin(angle)
        return cls.from_rotation_translation(
            np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), np.asarray(translation)
        )

    @property
    def rotation(self) -> np.ndarray:
        return self.matrix[:3, :3]

    @property
    def translation(self) -> np.ndarray:
        return self.matrix[:3, 3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Transform ``(N, 3)`` points (a ``(3,)`` point is accepted and returned as such)."""
        p = np.asarray(points, dtype=float)
        if p.shape == (3,):
            return self.rotation @ p + self.translation
        p = _as_points(p)
        return p @ self.rotation.T + self.translation

    def apply_vectors(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate ``(N, 3)`` direction vectors (no translation)."""
        v = np.asarray(vectors, dtype=float)
        return v @ self.rotation.T

    def inverse(self) -> Transform:
        r_t = self.rotation.T
        return Transform.from_rotation_translation(r_t, -r_t @ self.translation)

    def compose(self, other: Transform) -> Transform:
        """``self @ other``: first ``other``, then ``self``."""
        return Transform(self.matrix @ other.matrix)

    def __matmul__(self, other: Transform) -> Transform:
        return self.compose(other)

    def allclose(self, other: Transform, atol: float = 1e-9) -> bool:
        return bool(np.allclose(self.matrix, other.matrix, atol=atol))

    def __repr__(self) -> str:
        return f"Transform(R={self.rotation.round(6).tolist()}, t={self.translation.tolist()})"


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box ``[lo, hi]`` in metres; ``lo <= hi`` on every axis."""

    lo: np.ndarray
    hi: np.ndarray

    def __post_init__(self) -> None:
        lo = np.array(self.lo, dtype=float).reshape(-1)
        hi = np.array(self.hi, dtype=float).reshape(-1)
        if lo.shape != (3,) or hi.shape != (3,):
            raise ValueError(f"box corners must be 3-vectors, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise ValueError("box corners must be finite")
        if np.any(hi < lo):
            raise ValueError(f"box corner hi {hi} is below lo {lo}")
        lo.setflags(write=False)
        hi.setflags(write=False)
        object.__setattr__(self, "lo", lo)
        object.__setattr__(self, "hi", hi)

    @classmethod
    def from_points(cls, points: np.ndarray) -> Box:
        p = _as_points(points)
        p = p[np.all(np.isfinite(p), axis=1)]
        if len(p) == 0:
            raise ValueError("cannot make a box from no finite points")
        return cls(p.min(axis=0), p.max(axis=0))

    @classmethod
    def from_centre_size(cls, centre: np.ndarray, size: np.ndarray) -> Box:
        c = np.asarray(centre, dtype=float)
        half = np.asarray(size, dtype=float) / 2.0
        return cls(c - half, c + half)

    @property
    def size(self) -> np.ndarray:
        return self.hi - self.lo

    @property
    def centre(self) -> np.ndarray:
        return (self.lo + self.hi) / 2.0

    def contains(self, points: np.ndarray) -> np.ndarray:
        """Boolean mask of the ``(N, 3)`` points inside the closed box."""
        p = _as_points(points)
        return np.all((p >= self.lo) & (p <= self.hi), axis=1)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Box):
            return NotImplemented
        return bool(np.array_equal(self.lo, other.lo) and np.array_equal(self.hi, other.hi))

    def __hash__(self) -> int:
        return hash((tuple(self.lo), tuple(self.hi)))

    def __repr__(self) -> str:
        return f"Box(lo={self.lo.tolist()}, hi={self.hi.tolist()})"
