"""1-D rest-to-rest path-parameter profiles from ruckig, stacked one row per segment.

ruckig's offline ``Ruckig(1).calculate`` gives each straight segment's seven-phase
constant-jerk profile ``s(t)``; the ``intermediate_positions`` input is never used (the
community version sends it to a web service). See :mod:`harvester.motion.trajectory`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import ruckig

_VERIFY_SAMPLES = 32  # uniform time samples per segment when verifying limits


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
    uniform = dur * np.linspace(0.0, 1.0, _VERIFY_SAMPLES)[None, :]
    inner = bounds[:, 1:-1]
    return np.concatenate((uniform, inner - eps, inner + eps), axis=1)


def time_at_length(profiles: Profiles, k: np.ndarray, s_target: np.ndarray) -> np.ndarray:
    """Local times at which segments ``k`` reach ``s_target``: find the phase from the
    phase-start positions (s is non-decreasing), then solve its cubic by safeguarded
    Newton iteration."""
    starts = profiles.p0[k]  # (c, 7)
    ph = np.clip(np.sum(s_target[:, None] >= starts[:, 1:], axis=1), 0, 6)
    t0 = profiles.bounds[k, ph]
    width = profiles.bounds[k, ph + 1] - t0
    p, v = starts[np.arange(len(k)), ph], profiles.v0[k, ph]
    a, j = profiles.a0[k, ph], profiles.jerk[k, ph]
    lo, hi = np.zeros(len(k)), width.copy()
    x = 0.5 * width
    for _ in range(40):
        f = p + x * (v + x * (a / 2.0 + x * j / 6.0)) - s_target
        if np.all(np.abs(f) <= 1e-12):
            break
        lo = np.where(f < 0, x, lo)
        hi = np.where(f < 0, hi, x)
        df = v + x * (a + x * j / 2.0)
        with np.errstate(divide="ignore", invalid="ignore"):
            nx = x - f / df
        bad = ~np.isfinite(nx) | (nx < lo) | (nx > hi)
        x = np.where(bad, 0.5 * (lo + hi), nx)
    return t0 + x
