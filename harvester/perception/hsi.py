"""HSI colour thresholding with the semantics of PCL's ``PackedHSIComparison``.

The paper removes the silver table and the black irrigation tubes from the cloud with
``jsk_pcl_ros``' HSI colour filter, which is a conjunction of PCL ``PackedHSIComparison``
conditions ``min <= channel <= max`` on hue, saturation and intensity. PCL computes, from
8-bit ``r, g, b`` (single-precision floats where PCL uses them):

* ``hx = (2r - g - b) / 4`` and ``hy = (g - b) * 111 / 255``;
* hue ``h = int8(atan2(hy, hx) * 128 / pi)`` (truncated towards zero), in ``[-128, 127]``.
  ``atan2 = pi`` (``hy = 0`` and ``hx < 0``, i.e. ``g == b > r``, the cyan side of grey)
  gives 128, which does not fit an int8: on the machines PCL runs on the conversion wraps
  to ``-128``, and ``-pi`` is the same hue, so we define ``h = -128`` there. Greys
  (``hx = hy = 0``) have ``h = 0``;
* intensity ``i = (r + g + b) // 3`` in ``[0, 255]``;
* saturation ``s = 0 if i == 0 else 255 - (min(r, g, b) * 255) // i`` (integer division).

All of it is vectorised over whole frames.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class HSILimits:
    """Inclusive ``[min, max]`` limits per channel. A pair given the wrong way round is
    swapped (as jsk_pcl_ros does), so ``HSILimits(h_min=10, h_max=-10)`` keeps
    ``-10 <= h <= 10``.

    The defaults drop the silver table (low saturation) and the black irrigation tubes (low
    intensity) and keep every hue.
    """

    h_min: int = -128
    h_max: int = 127
    s_min: int = 40
    s_max: int = 255
    i_min: int = 30
    i_max: int = 255

    def ordered(self) -> tuple[tuple[int, int], tuple[int, int], tuple[int, int]]:
        """``((h_lo, h_hi), (s_lo, s_hi), (i_lo, i_hi))`` with each pair in order."""

        def pair(a: int, b: int) -> tuple[int, int]:
            return (a, b) if a <= b else (b, a)

        return (
            pair(self.h_min, self.h_max),
            pair(self.s_min, self.s_max),
            pair(self.i_min, self.i_max),
        )


def _hue_table() -> np.ndarray:
    """Hue for every ``(2r - g - b, g - b)``: the hue depends on ``r, g, b`` only through
    these two integers, so one table of 1021 x 511 entries gives it exactly."""
    f32 = np.float32
    a = np.arange(-510, 511, dtype=np.int32)[:, None]  # 2r - g - b
    d = np.arange(-255, 256, dtype=np.int32)[None, :]  # g - b
    hx = a.astype(f32) / f32(4.0)
    hy = d.astype(f32) * f32(111.0) / f32(255.0)
    # atan2f(hy, hx) * 128.0f in single precision, then / M_PI in double (as PCL does).
    angle = (np.arctan2(hy, hx) * f32(128.0)).astype(np.float64) / np.pi
    h = np.trunc(angle).astype(np.int32)
    return np.where(h == 128, -128, h).astype(np.int8)


def _saturation_table() -> np.ndarray:
    """Saturation for every ``(min(r, g, b), i)``: ``255 - (m * 255) // i``, 0 for ``i = 0``."""
    m = np.arange(256, dtype=np.int32)[:, None]
    i = np.arange(256, dtype=np.int32)[None, :]
    s = np.where(i == 0, 0, 255 - (m * 255) // np.maximum(i, 1))
    return np.clip(s, 0, 255).astype(np.uint8)


#: Exact lookup tables (pure functions of their indices, built once at import).
_HUE = _hue_table()
_SATURATION = _saturation_table()
_INTENSITY = (np.arange(766) // 3).astype(np.uint8)  # (r + g + b) // 3
_HUE_FLAT = _HUE.ravel()
_SATURATION_FLAT = _SATURATION.ravel()


def rgb_to_packed_hsi(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Hue (``int8``), saturation and intensity (``uint8``) of ``uint8`` colours ``(..., 3)``.

    Exactly PCL's formulas (module docstring), evaluated through lookup tables.
    """
    c = np.asarray(rgb)
    if c.shape[-1:] != (3,):
        raise ValueError(f"colours must have shape (..., 3), got {c.shape}")
    if c.dtype != np.uint8:
        raise ValueError(f"colours must be uint8, got {c.dtype}")
    shape = c.shape[:-1]
    planes = np.ascontiguousarray(c.reshape(-1, 3).T)  # (3, N): contiguous channel planes
    r, g, b = (planes[k].astype(np.int32) for k in range(3))
    total = r + g
    total += b
    i = _INTENSITY.take(total)
    idx = r * 2  # (2r - g - b + 510) * 511 + (g - b + 255), in place
    idx -= total
    idx += r + 510
    idx *= 511
    idx += g
    idx -= b
    idx += 255
    h = _HUE_FLAT.take(idx)
    m = np.minimum(np.minimum(planes[0], planes[1]), planes[2]).astype(np.int32)
    m *= 256
    m += i
    s = _SATURATION_FLAT.take(m)
    return h.reshape(shape), s.reshape(shape), i.reshape(shape)


def rgb_to_packed_hsi_reference(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The same, computed directly with PCL's arithmetic (a reference for tests)."""
    c = np.asarray(rgb)
    r = c[..., 0].astype(np.int32)
    g = c[..., 1].astype(np.int32)
    b = c[..., 2].astype(np.int32)
    f32 = np.float32
    hx = (f32(2.0) * r.astype(f32) - g.astype(f32) - b.astype(f32)) / f32(4.0)
    hy = (g - b).astype(f32) * f32(111.0) / f32(255.0)
    angle = (np.arctan2(hy, hx) * f32(128.0)).astype(np.float64) / np.pi
    h = np.trunc(angle).astype(np.int32)
    h = np.where(h == 128, -128, h).astype(np.int8)
    i = (r + g + b) // 3
    m = np.minimum(np.minimum(r, g), b)
    s = np.where(i == 0, 0, 255 - (m * 255) // np.where(i == 0, 1, i))
    return h, s.astype(np.uint8), i.astype(np.uint8)


def hsi_mask(rgb: np.ndarray, limits: HSILimits = HSILimits()) -> np.ndarray:
    """Boolean mask (shape ``rgb.shape[:-1]``) of the colours inside all three limits."""
    return in_limits(rgb_to_packed_hsi(rgb), limits)


def in_limits(
    hsi: tuple[np.ndarray, np.ndarray, np.ndarray], limits: HSILimits = HSILimits()
) -> np.ndarray:
    """Boolean mask of packed HSI channels inside all three (inclusive) limits."""
    h, s, i = hsi
    (h0, h1), (s0, s1), (i0, i1) = limits.ordered()
    return (h >= h0) & (h <= h1) & (s >= s0) & (s <= s1) & (i >= i0) & (i <= i1)


def hsi_filter(
    points: np.ndarray,
    colours: np.ndarray,
    limits: HSILimits = HSILimits(),
) -> np.ndarray:
    """Boolean mask of the points to keep: finite coordinates and colour inside the limits.

    ``points`` is ``(N, 3)``, ``colours`` ``(N, 3)`` ``uint8``.
    """
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"points must have shape (N, 3), got {p.shape}")
    if np.shape(colours) != p.shape:
        raise ValueError(f"colours must match points {p.shape}, got {np.shape(colours)}")
    return np.all(np.isfinite(p), axis=1) & hsi_mask(colours, limits)
