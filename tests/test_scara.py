"""SCARA kinematics: round trips, unreachable points, Jacobian and exact joint derivatives."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from harvester.config import ArmConfig, ConfigError, config_from_mapping
from harvester.motion.scara import ScaraKinematics, UnreachableError

KIN = ScaraKinematics.from_config(ArmConfig())


def test_from_config_uses_the_configuration() -> None:
    arm = ArmConfig(l1=0.4, l2=0.2, tool_z_offset=-0.1, elbow="left")
    kin = ScaraKinematics.from_config(arm)
    assert (kin.l1, kin.l2, kin.tool_z_offset, kin.elbow) == (0.4, 0.2, -0.1, "left")
    assert kin.joint_max[2] == pytest.approx(0.45)
    assert kin.z_range == pytest.approx((-0.1, 0.35))
    assert kin.r_min == pytest.approx(0.2) and kin.r_max == pytest.approx(0.6)


def test_defaults_tool_height_equals_q3() -> None:
    q = np.array([0.3, 1.0, 0.21])
    assert KIN.fk(q)[2] == pytest.approx(0.21)


def test_fk_known_pose() -> None:
    np.testing.assert_allclose(KIN.fk(np.array([0.0, 0.0, 0.1])), [0.55, 0.0, 0.1], atol=1e-15)
    np.testing.assert_allclose(
        KIN.fk(np.array([math.pi / 2, math.pi / 2, 0.0])), [-0.25, 0.30, 0.0], atol=1e-15
    )


def test_elbow_sides() -> None:
    p = np.array([0.05, 0.40, 0.30])
    right = KIN.ik(p, "right")
    left = KIN.ik(p, "left")
    assert right[1] > 0 > left[1]
    # right elbow: seen from above, the elbow is right of the line from joint 1 to the tool
    elbow = KIN.l1 * np.array([math.cos(right[0]), math.sin(right[0])])
    assert p[0] * elbow[1] - p[1] * elbow[0] < 0
    with pytest.raises(ValueError, match="elbow must be"):
        KIN.ik(p, "up")  # type: ignore[arg-type]


@st.composite
def reachable_points(draw: st.DrawFn) -> np.ndarray:
    r = draw(st.floats(0.06, 0.545))
    phi = draw(st.floats(-math.pi, math.pi))
    z = draw(st.floats(0.0, 0.45))
    return np.array([r * math.cos(phi), r * math.sin(phi), z])


@settings(max_examples=300, deadline=None)
@given(reachable_points(), st.sampled_from(["left", "right"]))
def test_fk_ik_round_trip(p: np.ndarray, elbow: str) -> None:
    try:
        q = KIN.ik(p, elbow)  # type: ignore[arg-type]
    except UnreachableError as exc:
        # only joint limits or the singularity margin may refuse a point inside the annulus
        assert exc.reason in ("joint_limit", "singularity")
        return
    assert KIN.within_limits(q)
    np.testing.assert_allclose(KIN.fk(q), p, rtol=0, atol=1e-9)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-2.7, 2.7), st.floats(0.03, 2.6), st.floats(0.0, 0.45), st.booleans()
)
def test_ik_fk_round_trip_from_joint_space(q1: float, q2a: float, q3: float, left: bool) -> None:
    q = np.array([q1, -q2a if left else q2a, q3])
    p = KIN.fk(q)
    back = KIN.ik(p, "left" if left else "right")
    np.testing.assert_allclose(back, q, rtol=0, atol=1e-8)
    np.testing.assert_allclose(KIN.fk(back), p, rtol=0, atol=1e-9)


def test_round_trip_both_elbows_on_a_grid() -> None:
    r = np.linspace(0.16, 0.54, 12)
    phi = np.linspace(-1.0, 1.2, 12)
    z = np.linspace(0.0, 0.45, 4)
    rr, pp, zz = np.meshgrid(r, phi, z, indexing="ij")
    pts = np.stack((rr * np.cos(pp), rr * np.sin(pp), zz), axis=-1).reshape(-1, 3)
    for elbow in ("left", "right"):
        q = KIN.ik_many(pts, elbow)
        assert np.max(np.abs(KIN.fk_many(q) - pts)) < 1e-9
        for p, qi in zip(pts[::37], q[::37], strict=True):
            np.testing.assert_allclose(KIN.ik(p, elbow), qi, atol=1e-12)


@pytest.mark.parametrize(
    ("point", "reason", "text"),
    [
        ((0.60, 0.0, 0.2), "annulus", "outside the reachable annulus"),
        ((0.0, 0.56, 0.2), "annulus", "> l1 + l2"),
        ((0.02, 0.03, 0.2), "annulus", "< |l1 - l2|"),
        ((0.05, 0.40, 0.46), "stroke", "outside the vertical stroke"),
        ((0.05, 0.40, -0.01), "stroke", "z = -0.0100 m"),
        ((0.54999, 0.0, 0.2), "singularity", "too close to a singularity"),
        ((-0.45, -0.10, 0.2), "joint_limit", "beyond its limit"),
        ((float("nan"), 0.4, 0.2), "invalid", "not a finite"),
    ],
)
def test_unreachable_points_say_why(point: tuple[float, ...], reason: str, text: str) -> None:
    with pytest.raises(UnreachableError, match=text.replace("|", r"\|").replace("+", r"\+")) as e:
        KIN.ik(np.array(point), "right")
    assert e.value.reason == reason
    assert isinstance(e.value, ValueError)


def test_inner_annulus_is_limited_by_joint_2() -> None:
    # r = 0.08 m needs |q2| ~ 2.88 rad, beyond the 2.60 rad limit
    with pytest.raises(UnreachableError, match="q2") as e:
        KIN.ik(np.array([0.0, 0.08, 0.1]), "right")
    assert e.value.reason == "joint_limit"


def test_ik_many_names_the_point() -> None:
    pts = np.array([[0.05, 0.4, 0.3], [0.7, 0.0, 0.3]])
    with pytest.raises(UnreachableError, match="point 1") as e:
        KIN.ik_many(pts)
    assert e.value.reason == "annulus"


def test_joint_limit_checks() -> None:
    assert KIN.within_limits(np.array([0.0, 1.0, 0.1]))
    assert "q1 = 2.8000 rad is beyond" in KIN.joint_limit_violation(np.array([2.8, 1.0, 0.1]))
    assert "q3" in KIN.joint_limit_violation(np.array([0.0, 1.0, 0.5]))
    with pytest.raises(UnreachableError) as e:
        KIN.check_joint_limits(np.array([0.0, 0.001, 0.1]))
    assert e.value.reason == "singularity"
    with pytest.raises(UnreachableError) as e:
        KIN.check_joint_limits(np.array([0.0, -2.7, 0.1]))
    assert e.value.reason == "joint_limit"
    mask = KIN.within_limits_many(np.array([[0.0, 1.0, 0.1], [0.0, 0.0, 0.1], [3.0, 1.0, 0.1]]))
    assert mask.tolist() == [True, False, False]


def test_jacobian_matches_finite_differences_and_determinant() -> None:
    rng = np.random.default_rng(1)
    for _ in range(20):
        q = np.array([rng.uniform(-2.5, 2.5), rng.uniform(-2.5, 2.5), rng.uniform(0, 0.45)])
        jac = KIN.jacobian(q)
        h = 1e-6
        num = np.stack(
            [(KIN.fk(q + h * e) - KIN.fk(q - h * e)) / (2 * h) for e in np.eye(3)], axis=1
        )
        np.testing.assert_allclose(jac, num, atol=1e-8)
        assert np.linalg.det(jac) == pytest.approx(KIN.l1 * KIN.l2 * math.sin(q[1]), abs=1e-12)


def test_joint_derivatives_match_finite_differences() -> None:
    t = np.linspace(0.0, 0.5, 50001)
    dt = t[1] - t[0]
    p = np.stack(
        (
            0.05 + 0.08 * np.sin(3 * t),
            0.38 + 0.04 * np.cos(4 * t) + 0.02 * t,
            0.2 + 0.1 * t**2,
        ),
        axis=1,
    )
    v = np.stack((0.24 * np.cos(3 * t), -0.16 * np.sin(4 * t) + 0.02, 0.2 * t), axis=1)
    a = np.stack((-0.72 * np.sin(3 * t), -0.64 * np.cos(4 * t), 0.2 + 0 * t), axis=1)
    j = np.stack((-2.16 * np.cos(3 * t), 2.56 * np.sin(4 * t), 0 * t), axis=1)
    q = KIN.ik_many(p)
    qd, qdd, qddd = KIN.joint_derivatives(q, v, a, j)
    inner = slice(10, -10)
    np.testing.assert_allclose(np.gradient(q, dt, axis=0)[inner], qd[inner], atol=1e-6)
    np.testing.assert_allclose(np.gradient(qd, dt, axis=0)[inner], qdd[inner], atol=1e-5)
    np.testing.assert_allclose(np.gradient(qdd, dt, axis=0)[inner], qddd[inner], atol=1e-4)


def test_config_rejects_bad_joint_ranges() -> None:
    with pytest.raises(ConfigError, match="joint 1"):
        config_from_mapping(
            {"arm": {"joint_min": [-4.0, -2.6, 0.0], "joint_max": [4.0, 2.6, 0.45]}}
        )
    with pytest.raises(ConfigError, match="joint 2"):
        config_from_mapping({"arm": {"joint_min": [-2.7, -3.5, 0.0]}})
    with pytest.raises(ValueError, match="link lengths"):
        ScaraKinematics(0.0, 0.2, np.zeros(3) - 1, np.ones(3))


def assert_same_bits(got: np.ndarray, want: np.ndarray) -> None:
    """Equal arrays, signed zeros included (NaN equal to NaN, whatever its sign bit)."""
    np.testing.assert_array_equal(got, want)
    nan = np.isnan(want)
    np.testing.assert_array_equal(np.signbit(got) | nan, np.signbit(want) | nan)


@settings(max_examples=80, deadline=None)
@given(
    st.integers(0, 2**31 - 1),
    st.integers(1, 60),
    st.sampled_from([1.0, -1.0]),
    st.booleans(),
    st.integers(1, 3),
)
def test_ik_rates_is_the_plain_formula_bit_for_bit(
    seed: int, n: int, side: float, check_limits: bool, orders: int
) -> None:
    """``_ik_rates`` (the planner's merged inverse kinematics and joint rates, on rows)
    gives exactly what ``_ik_many_unchecked`` and ``joint_derivatives`` give: the same
    joint positions, unreachable mask and joint velocity, acceleration and jerk, bit for
    bit, anywhere (inside and outside the workspace, at the singularity, beyond the joint
    limits) and for any rates (from tiny to huge)."""
    rng = np.random.default_rng(seed)
    p = np.stack(
        (rng.uniform(-0.6, 0.6, n), rng.uniform(-0.6, 0.6, n), rng.uniform(-0.1, 0.55, n)),
        axis=1,
    )
    # exactly on the annulus edges, at the origin, on the axes
    special = np.array([[KIN.r_max, 0.0, 0.2], [0.0, KIN.r_min, 0.2], [0.0, 0.0, 0.2],
                        [-0.3, 0.0, 0.1], [0.0, -0.3, 0.1]])
    p[: min(n, len(special))] = special[: min(n, len(special))]
    rates = rng.normal(size=(3, n, 3)) * 10.0 ** rng.uniform(-3, 3, size=(3, n, 1))
    with np.errstate(all="ignore"):
        q_want, bad_want = KIN._ik_many_unchecked(p, side, check_limits)
        want = KIN.joint_derivatives(q_want, *rates)
        # rows: points (3, N), rates (3 coordinates, orders, N) -> joints (3, orders, N)
        q, bad, got = KIN._ik_rates(
            np.ascontiguousarray(p.T), np.ascontiguousarray(rates[:orders].transpose(2, 0, 1)),
            side, check_limits,
        )
    assert_same_bits(q, q_want.T)
    np.testing.assert_array_equal(bad, bad_want)
    assert got is not None and got.shape == (3, orders, n)
    for o in range(orders):
        assert_same_bits(got[:, o], want[o].T)
    # without rates: the positions and the mask alone
    q_only, bad_only, none = KIN._ik_rates(np.ascontiguousarray(p.T), None, side, check_limits)
    assert none is None
    assert_same_bits(q_only, q_want.T)
    np.testing.assert_array_equal(bad_only, bad_want)


def test_ik_rates_marks_what_ik_many_refuses() -> None:
    """Not-finite points and the empty set go through ``_ik_rates`` as through
    ``_ik_many_unchecked``."""
    p = np.array([[np.nan, 0.3, 0.2], [np.inf, 0.1, 0.1], [0.05, 0.4, 0.3], [0.05, 0.4, 0.9]])
    with np.errstate(all="ignore"):
        q_want, bad_want = KIN._ik_many_unchecked(p, 1.0)
        q, bad, _ = KIN._ik_rates(np.ascontiguousarray(p.T), None, 1.0)
    np.testing.assert_array_equal(bad, bad_want)
    assert bad.tolist() == [True, True, False, True]
    np.testing.assert_array_equal(q, q_want.T)
    q, bad, rates = KIN._ik_rates(np.zeros((3, 0)), np.zeros((3, 3, 0)), 1.0)
    assert q.shape == (3, 0) and bad.shape == (0,) and rates is not None
