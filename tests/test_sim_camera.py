"""The simulated RGB-D camera."""

from __future__ import annotations

import numpy as np
import pytest

from harvester.hardware import Camera
from sim_drivers.robot import SimRobot
from sim_drivers.scene import ID_TABLE


@pytest.fixture(scope="module")
def robot() -> SimRobot:
    return SimRobot.from_seed(3, "malling_centenary")


@pytest.fixture(scope="module")
def frame(robot: SimRobot):
    return robot.camera.capture()


def _deproject(frame, mask: np.ndarray) -> np.ndarray:
    k = frame.intrinsics
    v, u = np.nonzero(mask)
    z = frame.depth[v, u].astype(float)
    return np.column_stack([(u - k.cx) / k.fx * z, (v - k.cy) / k.fy * z, z])


def _visible_berries(robot: SimRobot, frame, min_pixels: int = 300) -> list[int]:
    """Ripe berries seen whole (not cut off by the image border or much occluded)."""
    out = []
    inst = frame.extra["instance"]
    for b in robot.world.scene.ripe_berries:
        m = inst == b.id
        n = int(m.sum())
        if n < min_pixels:
            continue
        v, u = np.nonzero(m)
        h, w = inst.shape
        if u.min() == 0 or v.min() == 0 or u.max() == w - 1 or v.max() == h - 1:
            continue
        c = robot.camera_to_arm.inverse().apply(robot.world.berry_position(b.id))
        expected = np.pi * (b.diameter / 2) * (b.length / 2) * (frame.intrinsics.fx / c[2]) ** 2
        if n > 0.85 * expected:
            out.append(b.id)
    return out


def test_frame_format(robot: SimRobot, frame) -> None:
    assert isinstance(robot.camera, Camera)
    assert frame.rgb.shape == (720, 1280, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth.shape == (720, 1280) and frame.depth.dtype == np.float32
    assert frame.extra["instance"].shape == (720, 1280)
    assert frame.intrinsics == robot.camera.intrinsics
    ids = set(np.unique(frame.extra["instance"]).tolist())
    assert ID_TABLE in ids
    assert len(ids & {b.id for b in robot.world.scene.ripe_berries}) >= 2


def test_colours_are_materials(robot: SimRobot, frame) -> None:
    inst = frame.extra["instance"]
    ripe = np.isin(inst, [b.id for b in robot.world.scene.ripe_berries])
    r, g, b = (frame.rgb[ripe][:, i].astype(float).mean() for i in range(3))
    assert r > 2 * g and r > 2 * b  # red berries
    table = frame.rgb[inst == ID_TABLE].astype(float).mean(axis=0)
    assert np.ptp(table) < 30 and table.mean() > 100  # grey/silver


def test_same_seed_same_frames() -> None:
    a = SimRobot.from_seed(4, "murano").camera.capture()
    b = SimRobot.from_seed(4, "murano").camera.capture()
    assert np.array_equal(a.rgb, b.rgb)
    assert np.array_equal(a.depth, b.depth)
    assert np.array_equal(a.extra["instance"], b.extra["instance"])


def test_depth_noise_grows_with_distance_and_edges_lose_depth(robot: SimRobot, frame) -> None:
    true = frame.extra["true_depth"]
    inst = frame.extra["instance"]
    ok = (frame.depth > 0) & (true > 0)
    err = frame.depth[ok] - true[ok]
    sigma = robot.params.depth_noise
    near = ok & np.isin(inst, [b.id for b in robot.world.scene.berries])
    far = ok & (inst == ID_TABLE)
    def robust_std(x: np.ndarray) -> float:  # flying pixels at edges are outliers
        return float(1.4826 * np.median(np.abs(x - np.median(x))))

    s_near = robust_std((frame.depth - true)[near])
    s_far = robust_std((frame.depth - true)[far])
    assert s_near < s_far
    z_far = np.median(true[far])
    assert s_far == pytest.approx(sigma.sigma0 + sigma.k * z_far**2, rel=0.3)
    assert abs(np.median(err)) < 0.0005
    # some pixels on silhouettes have no depth, interior pixels always have
    missing = (frame.depth == 0) & (true > 0)
    assert missing.sum() > 100
    assert missing.mean() < 0.05


def test_depth_of_a_berry_at_a_known_distance(robot: SimRobot, frame) -> None:
    ids = _visible_berries(robot, frame)
    assert ids
    to_cam = robot.camera_to_arm.inverse()
    for bid in ids:
        b = robot.world.scene.berry(bid)
        c = to_cam.apply(robot.world.berry_position(bid))
        m = (frame.extra["instance"] == bid) & (frame.depth > 0)
        nearest = np.percentile(frame.depth[m], 1)
        sigma = robot.params.depth_noise.sigma0 + robot.params.depth_noise.k * c[2] ** 2
        # the nearest surface of the berry is about one radius in front of its centre
        assert nearest == pytest.approx(c[2] - b.diameter / 2, abs=0.004 + 3 * sigma)


def test_deprojected_berry_pixels_recover_the_centre(robot: SimRobot, frame) -> None:
    ids = _visible_berries(robot, frame)
    assert ids
    errors = []
    for bid in ids:
        m = (frame.extra["instance"] == bid) & (frame.depth > 0)
        pts = _deproject(frame, m)
        r_est = (np.percentile(pts[:, 0], 99) - np.percentile(pts[:, 0], 1)) / 2
        mean = pts.mean(axis=0)
        # a visible hemisphere's image-uniform samples lie on average 2/3 r in front
        centre_cam = mean + mean / np.linalg.norm(mean) * (2.0 / 3.0) * r_est
        centre = robot.camera_to_arm.apply(centre_cam)
        errors.append(np.linalg.norm(centre - robot.world.berry_position(bid)))
    assert max(errors) < 0.005


def test_dropped_frames_and_delay_are_seen_through_the_protocol() -> None:
    from harvester.hardware import HardwareError

    r = SimRobot.from_seed(3, "malling_centenary")
    r.faults.drop_frames = 1
    with pytest.raises(HardwareError):
        r.camera.capture()
    t0 = r.time
    r.faults.camera_delay = 0.2
    f = r.camera.capture()
    assert f.timestamp >= t0 + 0.2 - 1e-9


def test_show_writes_pictures(tmp_path) -> None:
    from sim_drivers.show import show

    paths = show(1, "murano", tmp_path)
    assert [p.name for p in paths] == ["rgb.png", "depth.png", "overview.png", "overlay.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)


def _frames_equal(a: dict, b: dict) -> None:
    assert set(a) == set(b) == {"rgb", "depth", "true_depth", "instance"}
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert np.array_equal(a[key], b[key]), key


@pytest.mark.parametrize("size", [None, (321, 181)])
def test_fast_render_equals_the_reference_algorithm(size) -> None:
    """The static-bench shortcut (only blocks near moving objects are cast again) gives the
    frames of the straightforward algorithm (every block cast against the whole scene),
    noise included, also with odd image sizes (pixels outside the 2x2 blocks)."""
    import dataclasses

    from test_sim_helpers import go_below, ik, move_joints

    from sim_drivers.camera import SimCamera

    r = SimRobot.from_seed(3, "malling_centenary")
    config = r.camera.config
    if size is not None:
        w, h = size
        config = dataclasses.replace(config, width=w, height=h, fx=config.fx * w / 1280,
                                     fy=config.fy * h / 720, cx=w / 2 - 0.3, cy=h / 2 + 0.2)
    fast = SimCamera(r.world, config, r.params, seed=7)
    ref = SimCamera(r.world, config, r.params, seed=7)
    _frames_equal(fast.render(), ref._render_reference())
    _frames_equal(fast.render(), ref._render_reference())  # unchanged poses: cached hits
    r.ready()
    bid = max(r.world.scene.ripe_berries, key=lambda b: b.diameter).id
    c = r.world.berry_position(bid)
    go_below(r, c + np.array([0.0, 0.0, 0.03]), 0.05)  # the gripper in view, near berries
    _frames_equal(fast.render(), ref._render_reference())
    r.world.detach({bid})
    r.advance(0.1)  # a falling berry
    _frames_equal(fast.render(), ref._render_reference())
    move_joints(r, ik(r, np.array([0.0, 0.3, 0.05])), 1.5)
    _frames_equal(fast.render(), ref._render_reference())
