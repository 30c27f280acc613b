"""1-D rest-to-rest path-parameter profiles from ruckig, stacked one row per segment.

ruckig's offline ``Ruckig(1).calculate`` gives each straight segment's seven-phase
constant-jerk profile ``s(t)``; the ``intermediate_positions`` input is never used (the
community version sends it to a web service). See :mod:`harvester.motion.trajectory`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

_VERIFY_SAMPLES = 32  # uniform time samples per segment when verifying limits
_VERIFY_FRACTIONS = np.linspace(0.0, 1.0, _VERIFY_SAMPLES)


@dataclass(frozen=True, eq=False)
class Profiles:
    """Seven-phase constant-jerk profiles, one row per segment: phase start times
    ``bounds`` ``(n, 8)`` (the last is the duration) and the state at each phase start."""

    bounds: np.ndarray
    p0: np.ndarray
    v0: np.ndarray
    a0: np.ndarray
    jerk: np.ndarray
    length: np.ndarray
    duration: np.ndarray

    def evaluate(
        self, rows: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``s, ds, d2s, d3s`` of profile ``rows[i]`` at local time ``tau[i]`` (clamped:
        before the start at rest at 0, after the end at rest at the segment length)."""
        rows = np.asarray(rows, dtype=int)
        tau = np.asarray(tau, dtype=float)
        bounds = self.bounds[rows]
        dur = self.duration[rows]
        tc = np.clip(tau, 0.0, dur)
        idx = np.count_nonzero(tc[..., None] >= bounds[..., 1:7], axis=-1)
        flat = rows * 7 + idx
        dt = tc - self.bounds[:, :7].reshape(-1)[flat]
        j = self.jerk.reshape(-1)[flat]
        a = self.a0.reshape(-1)[flat]
        v = self.v0.reshape(-1)[flat]
        p = self.p0.reshape(-1)[flat]
        s = p + dt * (v + dt * (a / 2.0 + dt * j / 6.0))
        sd = v + dt * (a + dt * j / 2.0)
        sdd = a + dt * j
        sddd = j
        done = tau >= dur
        rest = done | (tau <= 0.0)
        s = np.where(done, self.length[rows], s)
        return s, np.where(rest, 0.0, sd), np.where(rest, 0.0, sdd), np.where(rest, 0.0, sddd)


@dataclass(frozen=True, eq=False)
class FlatProfiles:
    """:class:`Profiles` flattened once for fast evaluation (the planner's limit checks and
    the blend search evaluate thousands of samples many times per plan).

    ``coef`` ``(7 n, 6)`` holds per phase (row ``7 k + i``) its start time, position,
    velocity, acceleration, half the acceleration and jerk; ``inner`` ``(6, n)`` the six
    inner switch times of every segment. :meth:`position` and :meth:`state` are
    :meth:`Profiles.evaluate`'s formulas in the same floating-point order, so the same
    numbers bit for bit, with one gather of whole phase rows per call instead of one per
    coefficient."""

    coef: np.ndarray
    inner: np.ndarray
    duration: np.ndarray
    length: np.ndarray

    @classmethod
    def of(cls, profiles: Profiles) -> FlatProfiles:
        a0 = profiles.a0.reshape(-1)
        coef = np.stack(
            (
                profiles.bounds[:, :7].reshape(-1),
                profiles.p0.reshape(-1),
                profiles.v0.reshape(-1),
                a0,
                a0 / 2.0,
                profiles.jerk.reshape(-1),
            ),
            axis=1,
        )
        return cls(coef, np.ascontiguousarray(profiles.bounds[:, 1:7].T), profiles.duration,
                   profiles.length)

    def _phase(
        self, rows: np.ndarray, tau: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The profiles' durations, ``tau`` clamped to them and the coefficients
        ``(6, len(rows))`` of the phase each falls in."""
        dur = self.duration[rows]
        tc = np.clip(tau, 0.0, dur)
        # the count of inner switches passed, added as int8 rows
        inner = self.inner.take(rows, axis=1)
        count = (tc >= inner[0]).view(np.int8)
        for switch in inner[1:]:
            count += (tc >= switch).view(np.int8)
        idx = 7 * rows
        idx += count
        return dur, tc, self.coef.take(idx, axis=0).T

    def position(self, rows: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``s`` of :meth:`Profiles.evaluate`, bit for bit."""
        dur, tc, (start, p, v, _, a2, j) = self._phase(rows, tau)
        dt = tc - start
        # p + dt (v + dt (a / 2 + dt j / 6)), in place
        s = dt * j
        s /= 6.0
        s += a2
        s *= dt
        s += v
        s *= dt
        s += p
        done = tau >= dur
        if done.any():
            s[done] = self.length[rows[done]]
        return s

    def state(self, rows: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``s`` and the rows ``ds, d2s, d3s`` ``(3, len(rows))`` of
        :meth:`Profiles.evaluate`, bit for bit."""
        dur, tc, (start, p, v, a, a2, j) = self._phase(rows, tau)
        dt = tc - start
        dtj = dt * j
        # s = p + dt (v + dt (a / 2 + dt j / 6)), ds = v + dt (a + dt j / 2), d2s = a + dt j
        s = dtj / 6.0
        s += a2
        s *= dt
        s += v
        s *= dt
        s += p
        rates = np.empty((3, len(rows)))
        ds = np.divide(dtj, 2.0, rates[0])
        ds += a
        ds *= dt
        ds += v
        np.add(a, dtj, rates[1])
        rates[2] = j
        done = tau >= dur
        if done.any():
            s[done] = self.length[rows[done]]
        rest = tau <= 0.0
        rest |= done
        if rest.any():
            rates[:, rest] = 0.0
        return s, rates


class OneDof:
    """Reusable ruckig objects for 1-D rest-to-rest profiles (offline ``calculate``; the
    ``intermediate_positions`` input is left empty)."""

    def __init__(self) -> None:
        self.otg = ruckig.Ruckig(1)
        self.inp = ruckig.InputParameter(1)
        self.traj = ruckig.Trajectory(1)
        self.inp.current_position = [0.0]
        self.inp.current_velocity = [0.0]
        self.inp.current_acceleration = [0.0]
        self.inp.target_velocity = [0.0]
        self.inp.target_acceleration = [0.0]


def ruckig_profile(
    one: OneDof, length: float, v: float, a: float, j: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Rest-to-rest 1-D profile from 0 to ``length``: (bounds, p0, v0, a0, jerk)."""
    inp, traj = one.inp, one.traj
    inp.target_position = [float(length)]
    inp.max_velocity = [float(v)]
    inp.max_acceleration = [float(a)]
    inp.max_jerk = [float(j)]
    result = one.otg.calculate(inp, traj)
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise RuntimeError(
            f"ruckig could not plan a segment of length {length:.6f} m with limits "
            f"v={v:.6g}, a={a:.6g}, j={j:.6g}: {result}"
        )
    prof = traj.profiles[0][0]
    if prof.brake.duration > 0.0:  # pragma: no cover - rest-to-rest never brakes
        raise RuntimeError("unexpected brake phase in a rest-to-rest profile")
    t = np.asarray(prof.t, dtype=float)
    bounds = np.concatenate(([0.0], np.cumsum(t)))
    return (
        bounds,
        np.asarray(prof.p, dtype=float)[:7],
        np.asarray(prof.v, dtype=float)[:7],
        np.asarray(prof.a, dtype=float)[:7],
        np.asarray(prof.j, dtype=float),
    )


def ruckig_profiles(
    one: OneDof, lengths: np.ndarray, vaj: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """:func:`ruckig_profile` of every row, stacked: rest-to-rest profiles from 0 to
    ``lengths[i]`` with the limits ``vaj[i]`` ``(v, a, j)``: bounds ``(m, 8)``, p0, v0, a0
    and jerk ``(m, 7)``; the same numbers, converted to arrays once, and ruckig asked once
    per distinct row (zig-zags repeat their segments)."""
    inp, traj, otg = one.inp, one.traj, one.otg
    ok = (ruckig.Result.Working, ruckig.Result.Finished)
    keys = [(x, *y) for x, y in zip(lengths.tolist(), vaj.tolist(), strict=True)]
    first: dict[tuple[float, ...], int] = {}
    for key in keys:
        first.setdefault(key, len(first))
    values: list[float] = []  # per distinct row: t, p, v, a, j (7 each)
    for length, vmax, amax, jmax in first:
        inp.target_position = [length]
        inp.max_velocity = [vmax]
        inp.max_acceleration = [amax]
        inp.max_jerk = [jmax]
        result = otg.calculate(inp, traj)
        if result not in ok:
            raise RuntimeError(
                f"ruckig could not plan a segment of length {length:.6f} m with limits "
                f"v={vmax:.6g}, a={amax:.6g}, j={jmax:.6g}: {result}"
            )
        prof = traj.profiles[0][0]
        if prof.brake.duration > 0.0:  # pragma: no cover - rest-to-rest never brakes
            raise RuntimeError("unexpected brake phase in a rest-to-rest profile")
        values += prof.t
        values += prof.p[:7]
        values += prof.v[:7]
        values += prof.a[:7]
        values += prof.j
    which = np.array([first[key] for key in keys], dtype=np.intp)
    table = np.array(values, dtype=float).reshape(len(first), 5, 7).take(which, axis=0)
    bounds = np.zeros((len(keys), 8))
    np.cumsum(table[:, 0], axis=1, out=bounds[:, 1:])
    return bounds, table[:, 1].copy(), table[:, 2].copy(), table[:, 3].copy(), table[:, 4].copy()


def time_scaled(
    row: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray], k: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The profile ``s(t / k)``: every velocity divided by ``k``, acceleration by ``k^2``,
    jerk by ``k^3``, at the same normalised times (so sampled usages scale exactly)."""
    k *= 1.0 + 1e-9
    bounds, p0, v0, a0, jerk = row
    return bounds * k, p0, v0 / k, a0 / k**2, jerk / k**3


def verify_times(bounds: np.ndarray) -> np.ndarray:
    """Local sample times ``(n, S)`` of profiles with phase starts ``bounds`` ``(n, 8)``:
    uniform plus both sides of every phase switch."""
    dur = bounds[:, -1:]
    eps = 1e-9 * np.maximum(dur, 1e-12)
    uniform = dur * _VERIFY_FRACTIONS[None, :]
    inner = bounds[:, 1:-1]
    return np.concatenate((uniform, inner - eps, inner + eps), axis=1)


_NEWTON_STEPS = 40  # at most, in time_at_length
_NEWTON_TOL = 1e-12  # m: every residual within this ends the iteration
_SCALAR_NEWTON = 64  # up to this many targets, time_at_length iterates in Python floats


def time_at_length(profiles: Profiles, k: np.ndarray, s_target: np.ndarray) -> np.ndarray:
    """Local times at which segments ``k`` reach ``s_target``: find the phase from the
    phase-start positions (s is non-decreasing), then solve its cubic by safeguarded
    Newton iteration (all targets step together until every residual is within
    ``_NEWTON_TOL``)."""
    starts = profiles.p0[k]  # (c, 7)
    ph = np.clip(np.sum(s_target[:, None] >= starts[:, 1:], axis=1), 0, 6)
    t0 = profiles.bounds[k, ph]
    width = profiles.bounds[k, ph + 1] - t0
    p, v = starts[np.arange(len(k)), ph], profiles.v0[k, ph]
    a, j = profiles.a0[k, ph], profiles.jerk[k, ph]
    solve = _newton_scalar if len(k) <= _SCALAR_NEWTON else _newton_arrays
    return t0 + solve(p, v, a, j, s_target, width)


def _newton_arrays(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, s: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """The roots ``x`` in ``[0, width]`` of ``p + v x + a x^2 / 2 + j x^3 / 6 = s``."""
    lo, hi = np.zeros(len(p)), width.copy()
    x = 0.5 * width
    a2 = a / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        for _ in range(_NEWTON_STEPS):
            xj = x * j
            f = p + x * (v + x * (a2 + xj / 6.0)) - s
            if (np.abs(f) <= _NEWTON_TOL).all():
                break
            below = f < 0
            lo = np.where(below, x, lo)
            hi = np.where(below, hi, x)
            nx = x - f / (v + x * (a + xj / 2.0))
            # a step outside [lo, hi] or not finite (lo and hi always are) bisects
            bad = ~((nx >= lo) & (nx <= hi))
            x = np.where(bad, 0.5 * (lo + hi), nx)
    return x


def _newton_scalar(
    p: np.ndarray, v: np.ndarray, a: np.ndarray, j: np.ndarray, s: np.ndarray, width: np.ndarray
) -> np.ndarray:
    """:func:`_newton_arrays` in Python floats (the same IEEE operations, so the same
    numbers bit for bit): faster for the few targets of a path."""
    items = list(zip(p.tolist(), v.tolist(), a.tolist(), j.tolist(), s.tolist(), strict=True))
    hi = width.tolist()
    lo = [0.0] * len(hi)
    x = [0.5 * w for w in hi]
    f = [0.0] * len(hi)
    for _ in range(_NEWTON_STEPS):
        done = True
        for i, (pi, vi, ai, ji, si) in enumerate(items):
            xi = x[i]
            fi = f[i] = pi + xi * (vi + xi * (ai / 2.0 + xi * ji / 6.0)) - si
            if not abs(fi) <= _NEWTON_TOL:
                done = False
        if done:
            break
        for i, (_, vi, ai, ji, _) in enumerate(items):
            xi, fi = x[i], f[i]
            if fi < 0:
                lo[i] = xi
            else:
                hi[i] = xi
            df = vi + xi * (ai + xi * ji / 2.0)
            nx = xi - fi / df if df != 0.0 else math.nan  # numpy's f / 0 is not finite
            x[i] = nx if lo[i] <= nx <= hi[i] else 0.5 * (lo[i] + hi[i])
    return np.array(x, dtype=float)
