"""Scene generator and physics of the simulator."""

from __future__ import annotations

import numpy as np
import pytest

from sim_drivers.physics import World
from sim_drivers.scene import Scene, generate_scene


@pytest.fixture(scope="module")
def world() -> World:
    return World(generate_scene(3, "malling_centenary"))


def _lone_ripe(world: World) -> int:
    """A ripe berry with the most room around it."""
    pos = world.berry_positions()
    best, room = -1, -1.0
    for b in world.scene.ripe_berries:
        d = min(np.linalg.norm(pos[b.id] - p) for i, p in pos.items() if i != b.id)
        if d > room:
            best, room = b.id, d
    return best


@pytest.mark.parametrize("cultivar", ["murano", "malling_centenary"])
def test_same_seed_same_scene_and_json_round_trip(cultivar: str, tmp_path) -> None:
    a = generate_scene(11, cultivar)
    assert a == generate_scene(11, cultivar)
    assert a != generate_scene(12, cultivar)
    assert Scene.load(a.save(tmp_path / "scene.json")) == a


@pytest.mark.parametrize("cultivar", ["murano", "malling_centenary"])
def test_scene_is_plausible(cultivar: str) -> None:
    s = generate_scene(5, cultivar)
    fruit = [b for b in s.berries if not b.is_flower]
    assert len(s.ripe_berries) >= 2
    assert all(0.015 <= b.diameter <= 0.040 for b in fruit)
    assert all(0.001 < b.mass < 0.040 for b in fruit)
    assert {b.kind for b in s.berries} >= {"ripe", "green"}
    centres = np.array([b.centre for b in s.berries])
    assert np.all(centres[:, 1] < s.bench.table_face_y - 0.02)
    assert np.all((centres[:, 2] > 0.2) & (centres[:, 2] < s.bench.table_top_z))


def test_cultivars_differ_as_documented() -> None:
    def stats(c: str) -> tuple[float, float]:
        peds, per_plant = [], []
        for seed in range(4):
            s = generate_scene(seed, c)
            for b in s.berries:
                p = np.array(b.peduncle)
                peds.append(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())
            per_plant.append(len(s.berries) / (1 + max(t.plant for t in s.trusses)))
        return float(np.mean(peds)), float(np.mean(per_plant))

    ped_m, n_m = stats("murano")
    ped_c, n_c = stats("malling_centenary")
    assert ped_m < ped_c  # short peduncles on murano
    assert n_m > n_c  # more berries per plant on murano (in more trusses, simulator v2)


def test_at_rest_a_berry_hangs_below_its_attachment(world: World) -> None:
    for b in world.scene.berries:
        assert world.berry_position(b.id)[2] < world.berry_attachment(b.id)[2]
    before = world.berry_positions()
    world.advance(0.5)
    after = world.berry_positions()
    assert max(np.linalg.norm(after[i] - before[i]) for i in before) < 0.003  # settled


def test_a_push_moves_a_berry_and_it_swings_back() -> None:
    w = World(generate_scene(3, "malling_centenary"))
    bid = _lone_ripe(w)
    rest = w.berry_position(bid)
    # fingers at the berry's height, starting 60 mm to its left, pushing 50 mm right
    tool = rest + np.array([-0.075, 0.0, 0.04])
    peak = 0.0
    for k in range(150):  # 0.3 s at 0.167 m/s
        w.set_gripper(tool + np.array([0.05 * k / 150, 0.0, 0.0]), 0.0, w.finger_angle)
        w.step(1)
        peak = max(peak, w.berry_position(bid)[0] - rest[0])
    assert peak > 0.015
    w.set_gripper(np.array([0.0, 0.0, -0.5]), 0.0, w.finger_angle)  # withdraw
    swing = []
    for _ in range(40):
        w.advance(0.05)
        swing.append(w.berry_position(bid)[0] - rest[0])
    assert min(swing) < 0.0  # it swings back past its rest position
    w.advance(3.0)
    # back near rest: island sleeping freezes the plant once it creeps (4.9 mm off rest
    # with two links per peduncle, 7.1 mm with version 5's 25 mm links)
    assert np.linalg.norm(w.berry_position(bid) - rest) < 0.008
    assert w.contacts.hits[bid].peak_force > 0.0


def test_a_cut_berry_falls() -> None:
    w = World(generate_scene(3, "malling_centenary"))
    bid = _lone_ripe(w)
    before = w.berry_position(bid)
    others = {i: p for i, p in w.berry_positions().items() if i != bid}
    w.detach({bid})
    w.advance(0.2)
    assert before[2] - w.berry_position(bid)[2] > 0.15  # ~ g t^2 / 2 = 0.196 m
    assert w.is_detached(bid)
    moved = [np.linalg.norm(w.berry_position(i) - p) for i, p in others.items()]
    assert np.median(moved) < 0.005


def test_cutting_through_a_disc_finds_the_peduncle(world: World) -> None:
    bid = _lone_ripe(world)
    last = [s for s in world.segments if s.cuts == (bid,)][-1]
    a, b = world.segment_points(last)
    assert np.linalg.norm(b - world.berry_calyx(bid)) < 1e-6
    mid = (a + b) / 2
    segs = world.segments_through_disc(mid, 0.005)
    assert any(s.cuts == (bid,) for s in segs)


def _same_world_state(a: World, b: World) -> None:
    assert a.time == b.time
    assert np.array_equal(a.data.qpos, b.data.qpos)
    assert np.array_equal(a.data.qvel, b.data.qvel)
    assert np.array_equal(a.finger_force, b.finger_force)
    assert a.contacts.hits == b.contacts.hits


def test_batched_advance_equals_stepping_one_by_one() -> None:
    """``World.advance`` runs contact-free stretches as one ``mj_step`` batch; the result
    is the same as ``step`` one at a time, also while the gripper pushes a berry."""
    scene = generate_scene(3, "malling_centenary")
    a, b = World(scene), World(scene)
    a.advance(0.6)
    b.step(300)
    _same_world_state(a, b)
    bid = _lone_ripe(a)
    tool = a.berry_position(bid) + np.array([-0.045, 0.0, 0.04])  # a finger in the berry
    for w in (a, b):
        w.set_gripper(tool, 0.0, w.finger_angle)
    a.advance(0.3)
    b.step(150)
    _same_world_state(a, b)
    assert a.contacts.hits[bid].peak_force > 0.0
    for w in (a, b):
        w.set_gripper(np.array([0.0, 0.0, -0.5]), 0.0, w.finger_angle)
    a.advance(0.5)
    b.step(250)
    _same_world_state(a, b)


def test_gripper_quaternions_are_quat_yaw_pitch() -> None:
    from sim_drivers.physics import quat_yaw_pitch

    w = World(generate_scene(3, "malling_centenary"), settle=False)
    angles = np.array([0.1, -0.3, 0.52, 0.2, 0.0, -0.05])
    w.set_gripper(np.array([0.1, 0.4, 0.3]), 0.7, angles)
    assert np.array_equal(w.data.mocap_quat[w.gripper_mocap], quat_yaw_pitch(0.7, 0.0))
    for k, mid in enumerate(w.finger_mocap):
        az = 0.7 + 2 * np.pi * k / len(w.finger_mocap)
        assert np.array_equal(w.data.mocap_quat[mid], quat_yaw_pitch(az, angles[k]))


def test_peduncle_links_split_long_pieces_only() -> None:
    from sim_drivers.physics.model import peduncle_links

    node, bend, calyx = np.zeros(3), np.array([0.0, 0.0, -0.02]), np.array([0.0, 0.03, -0.06])
    assert len(peduncle_links([node, bend, calyx], 0.05)) == 3  # 20 and 50 mm: whole
    assert len(peduncle_links([node, bend, calyx], 0.025)) == 4  # 50 mm -> 2 x 25 mm
    split = peduncle_links([node, bend, calyx], 0.024)
    assert len(split) == 1 + 1 + 3  # 20 mm stays whole; 50 mm -> 3 links of 16.7 mm
    assert np.allclose(split[0], node) and np.allclose(split[1], bend)
    assert np.allclose(split[-1], calyx)
    assert np.allclose(np.linalg.norm(np.diff(split[1:], axis=0), axis=1), 0.05 / 3)


def test_murano_chains_are_unchanged_and_malling_peduncles_get_short_links() -> None:
    """Simulator version 5 split only peduncles longer than two links of 25 mm: every
    murano scene builds the very model it built before (so murano results are the same),
    while Malling Centenary's 80-150 mm peduncles get 4-6 links of at most 25 mm."""
    from sim_drivers.params import PhysicsParams, SimParams
    from sim_drivers.physics.model import ModelBuilder

    def xml(scene: Scene, link_max: float) -> str:
        params = SimParams(physics=PhysicsParams(peduncle_link_max=link_max))
        return ModelBuilder(scene, params).build_xml()

    for seed in (1, 2, 3):
        s = generate_scene(seed, "murano")
        assert xml(s, 0.025) == xml(s, 1.0)
    s = generate_scene(3, "malling_centenary")
    builder = ModelBuilder(s, SimParams())
    builder.build_xml()
    for b in s.berries:
        links = [tip for name, tip, *_ in builder.pending if name.startswith(f"ped{b.id}_")]
        lengths = np.linalg.norm(np.array(links), axis=1)
        total = np.linalg.norm(np.diff(np.array(b.peduncle), axis=0), axis=1).sum()
        assert np.all(lengths <= 0.025 + 1e-9)
        assert np.isclose(lengths.sum(), total)
        if not b.is_flower:
            assert 4 <= len(links) <= 6
