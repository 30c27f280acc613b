"""Cartesian straight-line trajectories: straightness, waypoints, limits, ruckig usage."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest
import ruckig
from fakes.devices import pick_path
from hypothesis import assume, given, settings
from hypothesis import strategies as st

import harvester.motion
from harvester.config import ArmConfig, MotionConfig
from harvester.motion.scara import ScaraKinematics, UnreachableError
from harvester.motion.trajectory import (
    JointTrajectory,
    MotionLimits,
    TrajectoryPlanner,
    plan_trajectory,
    point_segment_distance,
)

KIN = ScaraKinematics.from_config(ArmConfig())
#: Stopping at every corner: the plain planner most of these tests check (the default
#: blends corners within 1 mm: test_blending_rounds_corners_within_tolerance_and_saves_time).
MOTION = MotionConfig(blend_tolerance=0.0)
LIMITS = MotionLimits.from_config(MOTION)
PLANNER = TrajectoryPlanner.from_config(MOTION, KIN)
TOL = 1.01  # sampled limits may exceed by at most 1 %


def assert_within_limits_at_1khz(traj: JointTrajectory, limits: MotionLimits = LIMITS) -> None:
    """Independent check: sample at 1 kHz, jerk by finite differences of the acceleration."""
    dt = 1e-3
    t = np.arange(0.0, traj.duration, dt)
    smp = traj.sample(t)
    assert np.all(np.abs(smp.velocity) <= TOL * limits.joint_velocity)
    assert np.all(np.abs(smp.acceleration) <= TOL * limits.joint_acceleration)
    jerk = np.diff(smp.acceleration, axis=0) / dt
    assert np.all(np.abs(jerk) <= TOL * limits.joint_jerk)
    cart_v = np.linalg.norm(smp.cartesian_velocity, axis=1)
    cart_a = np.linalg.norm(smp.cartesian_acceleration, axis=1)
    cart_j = np.linalg.norm(np.diff(smp.cartesian_acceleration, axis=0) / dt, axis=1)
    assert np.all(cart_v <= TOL * limits.cartesian_velocity)
    assert np.all(cart_a <= TOL * limits.cartesian_acceleration)
    assert np.all(cart_j <= TOL * limits.cartesian_jerk)
    assert np.all(KIN.within_limits_many(smp.position))
    # the samples are consistent: velocity integrates to position, acceleration to velocity
    mid_v = 0.5 * (smp.velocity[1:] + smp.velocity[:-1])
    np.testing.assert_allclose(np.diff(smp.position, axis=0) / dt, mid_v, atol=2e-4)
    mid_a = 0.5 * (smp.acceleration[1:] + smp.acceleration[:-1])
    np.testing.assert_allclose(np.diff(smp.velocity, axis=0) / dt, mid_a, atol=3e-2)


def segment_deviation(traj: JointTrajectory, waypoints: np.ndarray, rate: float = 1000.0) -> float:
    """Worst distance from the segment each sample belongs to (by waypoint passing times)."""
    smp = traj.sample_at_rate(rate)
    seg = np.clip(np.searchsorted(traj.waypoint_times, smp.time, side="right") - 1, 0,
                  len(waypoints) - 2)
    return float(np.max(point_segment_distance(smp.point, waypoints[seg], waypoints[seg + 1])))


# --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def pick() -> tuple[np.ndarray, JointTrajectory]:
    w = pick_path()
    return w, PLANNER.plan(w)


def test_pick_path_is_straight_and_passes_every_waypoint(pick) -> None:
    w, traj = pick
    assert len(w) >= 25
    chk = traj.check(1000.0)
    assert chk.max_path_deviation <= 1e-4
    assert segment_deviation(traj, w) <= 1e-4
    assert chk.max_waypoint_error <= 5e-5
    np.testing.assert_allclose(traj.sample(traj.waypoint_times).point, w, atol=5e-5)
    assert np.all(np.diff(traj.waypoint_times) >= 0)
    assert chk.ok()


def test_pick_path_within_limits_at_1khz(pick) -> None:
    _, traj = pick
    assert_within_limits_at_1khz(traj)
    chk = traj.check(1000.0)
    assert chk.max_usage <= TOL
    assert chk.within_joint_limits


def test_starts_and_ends_at_rest(pick) -> None:
    w, traj = pick
    smp = traj.sample(np.array([0.0, traj.duration]))
    np.testing.assert_allclose(smp.point, w[[0, -1]], atol=1e-12)
    np.testing.assert_allclose(smp.velocity, 0.0, atol=1e-12)
    np.testing.assert_allclose(smp.acceleration, 0.0, atol=1e-12)
    np.testing.assert_allclose(traj.start_position, KIN.ik(w[0]), atol=1e-12)
    np.testing.assert_allclose(traj.end_position, KIN.ik(w[-1]), atol=1e-9)
    # sampling outside [0, duration] clamps
    np.testing.assert_allclose(traj.sample(np.array([-1.0])).point[0], w[0])


def test_stops_at_every_corner_without_a_blend_tolerance(pick) -> None:
    _, traj = pick
    corner_times = traj.waypoint_times[4:-1]  # after the collinear approach
    speed = np.linalg.norm(traj.sample(corner_times).cartesian_velocity, axis=1)
    assert np.all(speed < 1e-9)


def test_collinear_waypoints_are_passed_without_stopping(pick) -> None:
    w, traj = pick
    # waypoints 1 and 2 lie on the straight approach: passed exactly, but moving
    smp = traj.sample(traj.waypoint_times[1:3])
    np.testing.assert_allclose(smp.point, w[1:3], atol=1e-9)
    assert np.all(np.linalg.norm(smp.cartesian_velocity, axis=1) > 0.01)
    assert traj.n_segments == len(w) - 1 - 2


def test_sampling_at_the_control_rate(pick) -> None:
    _, traj = pick
    smp = traj.sample_at_rate(250.0)
    assert smp.time[0] == 0.0 and smp.time[-1] == pytest.approx(traj.duration)
    np.testing.assert_allclose(np.diff(smp.time)[:-1], 1 / 250.0)
    assert smp.position.shape == smp.velocity.shape == smp.acceleration.shape == smp.point.shape
    np.testing.assert_allclose(KIN.fk_many(smp.position), smp.point, atol=1e-12)
    with pytest.raises(ValueError, match="rate_hz"):
        traj.sample_at_rate(0.0)


@st.composite
def short_paths(draw: st.DrawFn) -> np.ndarray:
    n = draw(st.integers(2, 6))
    pts = []
    for _ in range(n):
        pts.append(
            [
                draw(st.floats(-0.10, 0.20)),
                draw(st.floats(0.25, 0.45)),
                draw(st.floats(0.05, 0.40)),
            ]
        )
    return np.array(pts)


@settings(max_examples=25, deadline=None)
@given(short_paths(), st.sampled_from(["left", "right"]))
def test_random_paths_are_straight_and_within_limits(w: np.ndarray, elbow: str) -> None:
    try:
        traj = PLANNER.plan(w, elbow)  # type: ignore[arg-type]
    except UnreachableError:
        assume(False)
        return
    chk = traj.check(1000.0)
    assert chk.max_path_deviation <= 1e-4
    assert chk.max_waypoint_error <= 5e-5
    assert segment_deviation(traj, w) <= 1e-4
    assert_within_limits_at_1khz(traj)


def test_blending_rounds_corners_within_tolerance_and_saves_time(pick) -> None:
    w, stop = pick
    tol = 0.001
    planner = TrajectoryPlanner.from_config(MotionConfig(blend_tolerance=tol), KIN)
    traj = planner.plan(w)
    chk = traj.check(1000.0)
    assert chk.max_waypoint_error <= tol + 1e-6
    assert chk.max_path_deviation <= tol + 1e-6
    assert traj.duration < 0.95 * stop.duration
    assert_within_limits_at_1khz(traj)
    smp = traj.sample(np.array([0.0, traj.duration]))
    np.testing.assert_allclose(smp.velocity, 0.0, atol=1e-12)


def test_cartesian_limits_are_respected() -> None:
    motion = MotionConfig(
        max_cartesian_velocity=0.05, max_cartesian_acceleration=0.3, max_cartesian_jerk=3.0
    )
    limits = MotionLimits.from_config(motion)
    traj = plan_trajectory(np.array([[0.0, 0.35, 0.1], [0.1, 0.42, 0.2]]), KIN, motion)
    chk = traj.check(1000.0)
    assert chk.cartesian_velocity_usage == pytest.approx(motion.limit_margin, rel=1e-6)
    assert_within_limits_at_1khz(traj, limits)


def test_near_the_singularity_slows_down_but_stays_within_limits() -> None:
    # along the outer edge of the workspace the joints must move fast for a slow tool
    w = np.array([[0.535, -0.05, 0.2], [0.535, 0.08, 0.2]])
    traj = PLANNER.plan(w)
    chk = traj.check(1000.0)
    assert chk.max_path_deviation <= 1e-4
    assert_within_limits_at_1khz(traj)
    # the joints, not the tool speed, limit this motion
    assert chk.cartesian_velocity_usage < 0.9
    assert max(chk.joint_velocity_usage.max(), chk.joint_acceleration_usage.max(),
               chk.joint_jerk_usage.max()) > 0.95


def test_degenerate_paths() -> None:
    p = np.array([0.05, 0.4, 0.3])
    one = PLANNER.plan(p[None, :])
    assert one.duration == 0.0
    np.testing.assert_allclose(one.sample(np.array([0.0, 1.0])).point, [p, p])
    assert one.check().max_waypoint_error == 0.0
    q = p + np.array([0.01, 0.0, 0.0])
    dup = PLANNER.plan(np.array([p, p, q, q]))
    assert dup.n_segments == 1
    assert dup.check().max_waypoint_error < 1e-12


def test_bad_input_is_named() -> None:
    with pytest.raises(ValueError, match=r"shape \(K, 3\)"):
        PLANNER.plan(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="waypoint 1 is not finite"):
        PLANNER.plan(np.array([[0.05, 0.4, 0.3], [np.nan, 0.4, 0.3]]))
    with pytest.raises(UnreachableError, match="waypoint 1: point") as e:
        PLANNER.plan(np.array([[0.05, 0.4, 0.3], [0.05, 0.4, 0.6]]))
    assert e.value.reason == "stroke"
    # both ends reachable, but the line passes through the hole around joint 1
    with pytest.raises(UnreachableError, match="segment 0") as e:
        PLANNER.plan(np.array([[0.25, 0.05, 0.2], [-0.25, 0.05, 0.2]]))
    assert e.value.reason in ("joint_limit", "annulus", "singularity")
    with pytest.raises(ValueError, match="blend_tolerance"):
        TrajectoryPlanner(KIN, LIMITS, blend_tolerance=0.5)


# --------------------------------------------------------------------------------------
# ruckig is never asked for intermediate positions (the community version would call its
# web service for them)
# --------------------------------------------------------------------------------------


def test_motion_code_never_sets_intermediate_positions() -> None:
    root = Path(harvester.motion.__file__).parent
    for path in root.glob("*.py"):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr == "intermediate_positions":
                pytest.fail(f"{path.name}:{node.lineno} touches intermediate_positions")


def test_ruckig_calls_use_no_waypoints_and_print_nothing(monkeypatch, capfd) -> None:
    calls = {"calculate": 0}

    class SpyRuckig(ruckig.Ruckig):
        def calculate(self, inp, traj):  # type: ignore[no-untyped-def]
            calls["calculate"] += 1
            assert len(inp.intermediate_positions) == 0
            return super().calculate(inp, traj)

    monkeypatch.setattr(ruckig, "Ruckig", SpyRuckig)
    capfd.readouterr()
    traj = TrajectoryPlanner.from_config(MotionConfig(blend_tolerance=0.001), KIN).plan(
        pick_path()
    )
    assert traj.duration > 0
    # at most one call per segment (identical segments share one profile), at least one
    assert 1 <= calls["calculate"] <= traj.n_segments
    out, err = capfd.readouterr()
    assert out == "" and err == ""


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40))
def test_limit_usage_is_the_worst_fraction_of_every_limit(seed: int, n: int) -> None:
    """``usage_rows`` (written without axis reductions, for the blend search's speed) is
    the plain formula: per sample the worst joint or tool fraction of each limit, and
    ``worst_usage`` the worst of the three, bit for bit."""
    from harvester.motion.limits import MotionLimits, usage_rows, worst_usage

    lim = MotionLimits.from_config(MotionConfig())
    rng = np.random.default_rng(seed)
    arrays = [rng.normal(scale=10.0 ** rng.uniform(-3, 3), size=(n, 3)) for _ in range(6)]
    qd, qdd, qddd, pd, pdd, pddd = arrays
    want = np.stack([
        np.maximum(np.max(np.abs(qd) / lim.joint_velocity, axis=-1),
                   np.linalg.norm(pd, axis=-1) / lim.cartesian_velocity),
        np.maximum(np.max(np.abs(qdd) / lim.joint_acceleration, axis=-1),
                   np.linalg.norm(pdd, axis=-1) / lim.cartesian_acceleration),
        np.maximum(np.max(np.abs(qddd) / lim.joint_jerk, axis=-1),
                   np.linalg.norm(pddd, axis=-1) / lim.cartesian_jerk),
    ], axis=-1)
    got = usage_rows(lim, *arrays)
    np.testing.assert_allclose(got, want, rtol=1e-15, atol=0)
    np.testing.assert_array_equal(worst_usage(lim, *arrays), got.max(axis=-1))


def test_a_blended_path_comes_to_rest_only_at_the_stops_it_is_given(pick) -> None:
    """Blending passes corners at speed; a waypoint named in ``stops`` is a corner where the
    tool is at rest (the drag's turn before the push-back); the other corners still blend,
    and the ends and a waypoint on a straight stretch are no corners."""
    w, _ = pick
    planner = TrajectoryPlanner.from_config(MotionConfig(blend_tolerance=0.001), KIN)
    free = planner.plan(w)

    def speeds(traj):
        return np.linalg.norm(traj.sample(traj.waypoint_times).cartesian_velocity, axis=1)

    from harvester.motion.path import clean_path

    corners, seg_of, along = clean_path(w)
    corner = (along == 0) & (seg_of >= 1) & (seg_of < len(corners) - 1)
    passing = np.flatnonzero(corner & (speeds(free) > 1e-4))
    assert len(passing) >= 2
    i, j = int(passing[0]), int(passing[-1])
    held = planner.plan(w, stops=[i])
    v = speeds(held)
    assert v[i] < 1e-9 and v[j] > 1e-4
    np.testing.assert_allclose(KIN.fk(held.sample(held.waypoint_times[i:i + 1]).position[0]),
                               w[i], atol=1e-9)
    assert held.duration > free.duration
    # the ends and a point inside a segment are no corners: nothing changes
    mid = np.vstack([w[:1], (w[0] + w[1]) / 2, w[1:]])
    same = planner.plan(mid, stops=[0, 1, len(mid) - 1])
    assert same.duration == pytest.approx(planner.plan(mid).duration, abs=1e-12)
    with pytest.raises(ValueError, match="outside"):
        planner.plan(w, stops=[len(w)])


# --------------------------------------------------------------------------------------
# The fast routines of the planner and the blend search are the plain formulas, bit for bit
# (so the plans are the same as the plain formulas make them)
# --------------------------------------------------------------------------------------

BLENDED = TrajectoryPlanner.from_config(MotionConfig(blend_tolerance=0.001), KIN)


def same_bits(got: np.ndarray, want: np.ndarray) -> bool:
    """Equal values and sign bits (NaN equal to NaN)."""
    got, want = np.asarray(got), np.asarray(want)
    nan = np.isnan(want)
    return bool(
        np.array_equal(got, want, equal_nan=True)
        and np.array_equal(np.signbit(got) | nan, np.signbit(want) | nan)
    )


@pytest.fixture(scope="module")
def blended_pick() -> JointTrajectory:
    return BLENDED.plan(pick_path())


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_flat_profiles_evaluate_as_profiles_do(seed: int) -> None:
    """``FlatProfiles.position`` and ``state`` are ``Profiles.evaluate``: at random times,
    before the start, after the end and exactly at (and beside) every phase switch."""
    from harvester.motion.profiles import FlatProfiles

    prof = PLANNER.plan(pick_path()).profiles
    n = len(prof.duration)
    rng = np.random.default_rng(seed)
    m = 400
    rows = rng.integers(0, n, m)
    tau = rng.uniform(-0.1, 1.1, m) * prof.duration[rows]
    exact = prof.bounds[rows, rng.integers(0, 8, m)]  # switch times, 0 and the duration
    tau[: m // 2] = exact[: m // 2] + rng.choice([-1e-9, 0.0, 1e-9], m // 2)
    flat = FlatProfiles.of(prof)
    s, sd, sdd, sddd = prof.evaluate(rows, tau)
    assert same_bits(flat.position(rows, tau), s)
    got_s, rates = flat.state(rows, tau)
    assert same_bits(got_s, s)
    for got, want in zip(rates, (sd, sdd, sddd), strict=True):
        assert same_bits(got, want)


def test_batched_ruckig_profiles_are_the_single_ones() -> None:
    """``ruckig_profiles`` (one conversion, one call per distinct row) is
    ``ruckig_profile`` row by row, repeated rows included."""
    from harvester.motion.profiles import OneDof, ruckig_profile, ruckig_profiles

    rng = np.random.default_rng(3)
    lengths = rng.uniform(0.001, 0.2, 40)
    vaj = np.stack((rng.uniform(0.05, 0.5, 40), rng.uniform(0.5, 5, 40),
                    rng.uniform(5, 50, 40)), axis=1)
    lengths[20:30], vaj[20:30] = lengths[:10], vaj[:10]
    one = OneDof()
    batch = ruckig_profiles(one, lengths, vaj)
    for i in range(len(lengths)):
        for got, want in zip(batch, ruckig_profile(one, lengths[i], *vaj[i]), strict=True):
            assert same_bits(got[i], want)


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 30))
def test_time_at_length_in_python_floats_is_the_array_iteration(seed: int, n: int) -> None:
    """The Newton iteration of ``time_at_length`` in Python floats (few targets) gives the
    array iteration's times bit for bit, phase boundaries and segment ends included."""
    from harvester.motion import profiles as pf

    prof = PLANNER.plan(pick_path()).profiles
    rng = np.random.default_rng(seed)
    k = rng.integers(0, len(prof.duration), n)
    target = rng.uniform(0.0, 1.0, n) * prof.length[k]
    at_switch = rng.random(n) < 0.3
    target[at_switch] = prof.p0[k[at_switch], rng.integers(1, 7, int(at_switch.sum()))]
    starts = prof.p0[k]
    ph = np.clip(np.sum(target[:, None] >= starts[:, 1:], axis=1), 0, 6)
    width = prof.bounds[k, ph + 1] - prof.bounds[k, ph]
    args = (starts[np.arange(n), ph], prof.v0[k, ph], prof.a0[k, ph], prof.jerk[k, ph],
            target, width)
    assert same_bits(pf._newton_scalar(*args), pf._newton_arrays(*args))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 40), st.integers(1, 3))
def test_order_usage_is_usage_rows(seed: int, n: int, orders: int) -> None:
    """``order_usage`` (rows per joint and order) is ``usage_rows`` transposed, bit for bit."""
    from harvester.motion.limits import order_usage, usage_rows

    lim = MotionLimits.from_config(MotionConfig())
    rng = np.random.default_rng(seed)
    arrays = [rng.normal(scale=10.0 ** rng.uniform(-3, 3), size=(n, 3)) for _ in range(6)]
    want = usage_rows(lim, *arrays)  # (n, 3): velocity, acceleration, jerk
    joint = np.stack(arrays[:3], axis=1).transpose(2, 1, 0)  # (3 joints, 3 orders, n)
    tool = np.linalg.norm(np.stack(arrays[3:]), axis=-1)  # (3 orders, n)
    got = order_usage(lim, np.ascontiguousarray(joint[:, :orders]), tool[:orders])
    assert same_bits(got, want[:, :orders].T)


def plain_clean_path(w: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``clean_path`` as first written (np.linalg.norm and np.cross)."""
    from harvester.motion.path import _COLLINEAR_EPS, DUP_EPS

    step = np.linalg.norm(np.diff(w, axis=0), axis=1)
    keep = np.concatenate(([True], step > DUP_EPS))
    pts = w[np.flatnonzero(keep)]
    if len(pts) == 1:
        return pts, np.zeros(len(w), dtype=int), np.zeros(len(w))
    d = np.diff(pts, axis=0)
    u = d / np.linalg.norm(d, axis=1, keepdims=True)
    cross = np.linalg.norm(np.cross(u[:-1], u[1:]), axis=1)
    straight = (cross < _COLLINEAR_EPS) & (np.sum(u[:-1] * u[1:], axis=1) > 0)
    corners = np.flatnonzero(np.concatenate(([True], ~straight, [True])))
    j = np.cumsum(keep) - 1
    seg_of = np.clip(np.searchsorted(corners, j, side="right") - 1, 0, len(corners) - 2)
    return pts[corners], seg_of, np.linalg.norm(pts[j] - pts[corners][seg_of], axis=1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 30))
def test_clean_path_is_the_plain_formula(seed: int, n: int) -> None:
    from harvester.motion.path import clean_path

    rng = np.random.default_rng(seed)
    w = rng.uniform(-0.2, 0.2, (n, 3))
    # duplicates and collinear runs
    if n > 3:
        w[1] = w[0]
        w[3] = w[2] + 0.5 * (w[2] - w[1])
    if n > 6:
        w[6] = w[5]
    for got, want in zip(clean_path(w), plain_clean_path(w), strict=True):
        assert same_bits(got, want)
    for got, want in zip(clean_path(pick_path()), plain_clean_path(pick_path()), strict=True):
        assert same_bits(got, want)


def plain_within_limits(traj: JointTrajectory, lim: MotionLimits, k: np.ndarray,
                        overlap: np.ndarray) -> np.ndarray:
    """The blend limit check as first written: ``Profiles.evaluate``,
    ``_ik_many_unchecked``, ``joint_derivatives`` and ``worst_usage`` on ``(N, 3)``
    columns, one sample set per blend."""
    from harvester.motion.limits import worst_usage

    prof, c = traj.profiles, traj.corners
    u = np.diff(c, axis=0) / np.linalg.norm(np.diff(c, axis=0), axis=1, keepdims=True)
    out = np.zeros(len(k), dtype=bool)
    for i, (kk, ov) in enumerate(zip(k.tolist(), overlap.tolist(), strict=True)):
        offset = prof.duration[kk] - ov
        switches = np.concatenate((prof.bounds[kk] - offset, prof.bounds[kk + 1]))
        extra = np.concatenate((switches - 1e-9, switches + 1e-9))
        sig = np.concatenate((ov * np.linspace(0.0, 1.0, 16), extra[(extra > 0) & (extra < ov)]))
        sa = prof.evaluate(np.full(len(sig), kk), offset + sig)
        sb = prof.evaluate(np.full(len(sig), kk + 1), sig)
        p = c[kk + 1] + u[kk] * (sa[0] - prof.length[kk])[:, None] + u[kk + 1] * sb[0][:, None]
        rates = [u[kk] * a[:, None] + u[kk + 1] * b[:, None]
                 for a, b in zip(sa[1:], sb[1:], strict=True)]
        q, bad = KIN._ik_many_unchecked(p, 1.0 if traj.elbow == "right" else -1.0)
        worst = worst_usage(lim, *KIN.joint_derivatives(q, *rates), *rates)
        out[i] = not np.any(bad) and bool(np.max(worst) <= 1.0)
    return out


@settings(max_examples=15, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_blend_limit_check_is_the_plain_formula(blended_pick, seed: int) -> None:
    """The blend search's limit check (flattened profiles, merged kinematics, rows) says
    what the plain formulas say for every corner of the pick path and any overlap, from
    tiny to half the shorter segment (where it passes and where it does not)."""
    from harvester.motion import blending

    traj = blended_pick
    prof, c = traj.profiles, traj.corners
    u = np.diff(c, axis=0) / np.linalg.norm(np.diff(c, axis=0), axis=1, keepdims=True)
    rng = np.random.default_rng(seed)
    k = np.arange(len(prof.duration) - 1).repeat(2)
    hi = 0.5 * np.minimum(prof.duration[k], prof.duration[k + 1])
    overlap = hi * 10.0 ** rng.uniform(-2.5, 0.0, len(k))
    lim = BLENDED._margin_limits
    tab = blending._table(prof, c, u)
    got = blending._within_limits(KIN, tab, traj.elbow, lim, k, overlap)
    want = plain_within_limits(traj, lim, k, overlap)
    np.testing.assert_array_equal(got, want)
    assert want.any() and not want.all()


def test_blend_geometry_is_the_plain_formula(blended_pick) -> None:
    """The geometric check and the closest approach of the blend search: distances from
    the flattened profiles, as ``Profiles.evaluate``'s positions give them."""
    from harvester.motion import blending

    traj = blended_pick
    prof, c = traj.profiles, traj.corners
    u = np.diff(c, axis=0) / np.linalg.norm(np.diff(c, axis=0), axis=1, keepdims=True)
    tab = blending._table(prof, c, u)
    k = np.arange(len(prof.duration) - 1)
    overlap = 0.3 * np.minimum(prof.duration[k], prof.duration[k + 1])
    ok, to_corner = blending._geometry(tab, 0.001, k, overlap, 16)
    sig = overlap[:, None] * np.linspace(0.0, 1.0, 16)[None, :]
    kk = np.repeat(k, 16)
    ra = prof.length[kk] - prof.evaluate(kk, np.repeat(prof.duration[k] - overlap, 16)
                                         + sig.ravel())[0]
    rb = prof.evaluate(kk + 1, sig.ravel())[0]
    cos = np.repeat(tab.cos, 16)
    want = np.sqrt(np.maximum(ra * ra + rb * rb - 2.0 * ra * rb * cos, 0.0)).reshape(-1, 16)
    assert same_bits(to_corner, want)
    sin = np.repeat(tab.sin, 16)
    d_a = np.where(ra - rb * cos >= 0.0, rb * sin, want.ravel())
    d_b = np.where(rb - ra * cos >= 0.0, ra * sin, want.ravel())
    dev = np.minimum(d_a, d_b).reshape(-1, 16)
    np.testing.assert_array_equal(ok, (want.min(axis=1) <= 0.001) & (dev.max(axis=1) <= 0.001))
