"""Joint and Cartesian velocity, acceleration and jerk limits, and their usage."""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from harvester.config import MotionConfig


@dataclass(frozen=True, eq=False)
class MotionLimits:
    """Joint (``(3,)`` each) and Cartesian velocity, acceleration and jerk limits, SI."""

    joint_velocity: np.ndarray
    joint_acceleration: np.ndarray
    joint_jerk: np.ndarray
    cartesian_velocity: float
    cartesian_acceleration: float
    cartesian_jerk: float

    def __post_init__(self) -> None:
        for name in ("joint_velocity", "joint_acceleration", "joint_jerk"):
            arr = np.array(getattr(self, name), dtype=float).reshape(-1)
            if arr.shape != (3,) or not np.all(np.isfinite(arr)) or np.any(arr <= 0):
                raise ValueError(f"{name} must be three positive finite numbers, got {arr}")
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        for name in ("cartesian_velocity", "cartesian_acceleration", "cartesian_jerk"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value}")
            object.__setattr__(self, name, value)

    @classmethod
    def from_config(cls, motion: MotionConfig) -> MotionLimits:
        return cls(
            joint_velocity=np.asarray(motion.max_joint_velocity, dtype=float),
            joint_acceleration=np.asarray(motion.max_joint_acceleration, dtype=float),
            joint_jerk=np.asarray(motion.max_joint_jerk, dtype=float),
            cartesian_velocity=motion.max_cartesian_velocity,
            cartesian_acceleration=motion.max_cartesian_acceleration,
            cartesian_jerk=motion.max_cartesian_jerk,
        )

    @cached_property
    def _by_order(self) -> tuple[np.ndarray, np.ndarray]:
        """The joint limits ``(3 joints, 3 orders, 1)`` and the Cartesian ones ``(3, 1)``
        (orders: velocity, acceleration, jerk), for :func:`order_usage`."""
        joint = np.stack((self.joint_velocity, self.joint_acceleration, self.joint_jerk))
        cart = np.array(
            [[self.cartesian_velocity], [self.cartesian_acceleration], [self.cartesian_jerk]]
        )
        return np.ascontiguousarray(joint.T)[:, :, None], cart

    def scaled(self, factor: float) -> MotionLimits:
        """Every limit multiplied by ``factor``."""
        return MotionLimits(
            self.joint_velocity * factor,
            self.joint_acceleration * factor,
            self.joint_jerk * factor,
            self.cartesian_velocity * factor,
            self.cartesian_acceleration * factor,
            self.cartesian_jerk * factor,
        )


def _norm(x: np.ndarray) -> np.ndarray:
    """``np.linalg.norm(x, axis=-1)`` of 3-vectors, bit for bit, without the reduction."""
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return np.sqrt(x0 * x0 + x1 * x1 + x2 * x2)


def _worst(x: np.ndarray, limit: np.ndarray) -> np.ndarray:
    """``np.max(np.abs(x) / limit, axis=-1)`` of 3-vectors, without the reduction."""
    r = np.abs(x) / limit
    return np.maximum(np.maximum(r[..., 0], r[..., 1]), r[..., 2])


def usage_rows(
    limits: MotionLimits,
    qd: np.ndarray,
    qdd: np.ndarray,
    qddd: np.ndarray,
    pd: np.ndarray,
    pdd: np.ndarray,
    pddd: np.ndarray,
) -> np.ndarray:
    """Per sample ``(N, 3)``: the worst fraction of the velocity, acceleration and jerk
    limits used by any joint or by the tool point."""
    return np.stack(_usage(limits, qd, qdd, qddd, pd, pdd, pddd), axis=-1)


def worst_usage(
    limits: MotionLimits,
    qd: np.ndarray,
    qdd: np.ndarray,
    qddd: np.ndarray,
    pd: np.ndarray,
    pdd: np.ndarray,
    pddd: np.ndarray,
) -> np.ndarray:
    """Per sample ``(N,)``: the worst fraction of any limit used (the maximum of
    :func:`usage_rows` over its last axis)."""
    rv, ra, rj = _usage(limits, qd, qdd, qddd, pd, pdd, pddd)
    return np.maximum(np.maximum(rv, ra), rj)


def _usage(
    limits: MotionLimits,
    qd: np.ndarray,
    qdd: np.ndarray,
    qddd: np.ndarray,
    pd: np.ndarray,
    pdd: np.ndarray,
    pddd: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rv = np.maximum(
        _worst(qd, limits.joint_velocity), _norm(pd) / limits.cartesian_velocity
    )
    ra = np.maximum(
        _worst(qdd, limits.joint_acceleration), _norm(pdd) / limits.cartesian_acceleration
    )
    rj = np.maximum(_worst(qddd, limits.joint_jerk), _norm(pddd) / limits.cartesian_jerk)
    return rv, ra, rj


def order_usage(limits: MotionLimits, joint: np.ndarray, tool: np.ndarray) -> np.ndarray:
    """:func:`usage_rows` transposed, on contiguous rows, bit for bit: per order (velocity,
    acceleration, jerk) and sample ``(m, N)``, the worst fraction of the limit used by any
    joint (joint rates ``joint`` ``(3 joints, m, N)``) or by the tool point (the
    magnitudes ``tool`` ``(m, N)`` of its rates)."""
    m = joint.shape[1]
    joint_lim, cart_lim = limits._by_order
    r = np.abs(joint) / joint_lim[:, :m]
    worst = np.maximum(r[0], r[1])
    np.maximum(worst, r[2], out=worst)
    return np.maximum(worst, tool / cart_lim[:m], out=worst)
