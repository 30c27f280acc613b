"""The simulated RGB-D camera: Open3D CPU ray casting over the current object poses.

Each :meth:`SimCamera.capture` rebuilds a ``RaycastingScene`` from the static bench mesh
(table, tubes, truss bases; built once) and the movable meshes (stems, peduncles, berries,
flowers, leaves, gripper) placed at their current MuJoCo poses, casts one ray per pixel of
the D435-like pinhole model (``CameraConfig``) from the camera's fixed pose
(:class:`~sim_drivers.params.CameraMount`), and shades the hits:

* colour: the object's material colour (per-triangle jitter for texture) lit by a
  headlight (the robot's LED panels next to the camera) with ambient, Lambert and a
  Blinn-Phong highlight on the shiny table and fruit;
* depth: distance along the optical axis with noise growing with distance, dropped or
  "flying" pixels at depth edges, nothing beyond ``min_depth``/``max_depth`` (0 = missing);
* ``frame.extra["instance"]``: the ground-truth instance id of every pixel (scene ids,
  :data:`~sim_drivers.scene.ID_TABLE` etc., 0 where nothing was hit).

Noise is drawn from a seeded ``numpy`` Generator: the same seed and the same sequence of
captures over the same states give the same frames.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import open3d as o3d

from harvester.config import CameraConfig
from harvester.geometry import Transform
from harvester.hardware import CameraIntrinsics, RGBDFrame
from sim_drivers import meshes
from sim_drivers.params import SimParams
from sim_drivers.physics import World
from sim_drivers.scene import ID_GRIPPER, ID_TABLE, ID_TUBES

# material colours (linear-ish RGB in [0, 1]) and shininess
COLOURS: dict[str, tuple[float, float, float]] = {
    "ripe": (0.78, 0.06, 0.07),
    "white": (0.93, 0.90, 0.74),
    "green": (0.55, 0.72, 0.30),
    "calyx": (0.22, 0.50, 0.16),
    "stem": (0.40, 0.58, 0.26),
    "leaf": (0.14, 0.42, 0.12),
    "petal": (0.97, 0.97, 0.94),
    "flower_centre": (0.95, 0.78, 0.12),
    "table": (0.74, 0.76, 0.79),
    "tube": (0.05, 0.05, 0.055),
    "gripper": (0.88, 0.88, 0.86),
}
SPECULAR = {"ripe": 0.35, "white": 0.2, "green": 0.2, "table": 0.3, "tube": 0.25,
            "gripper": 0.2}
BACKGROUND = np.array([32, 32, 36], dtype=np.uint8)  # the robot's dark enclosure


@dataclass
class _Part:
    verts: np.ndarray  # local (N, 3)
    tris: np.ndarray  # (M, 3)
    material: str
    instance: int
    body: Callable[[], int] | None  # None: static, already in arm coordinates


def _colour_table(parts: list[_Part], rng: np.random.Generator) -> np.ndarray:
    cols = []
    for p in parts:
        base = np.array(COLOURS[p.material])
        jitter = 1.0 + 0.07 * rng.standard_normal((len(p.tris), 1))
        cols.append(np.clip(base * jitter, 0, 1))
    return np.concatenate(cols).astype(np.float32) if cols else np.zeros((0, 3), np.float32)


class SimCamera:
    """A :class:`harvester.hardware.Camera` over a :class:`World`."""

    def __init__(
        self,
        world: World,
        config: CameraConfig | None = None,
        params: SimParams | None = None,
        seed: int = 0,
        on_capture: Callable[[float], None] | None = None,
        draw_gripper: bool = True,
    ) -> None:
        self.world = world
        self.config = config or CameraConfig()
        self.params = params or world.params
        self._rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA3]))
        self._on_capture = on_capture
        self.frame_count = 0
        self.faults = None  # a sim_drivers.faults.FaultPlan, set by the robot
        c = self.config
        self._intrinsics = CameraIntrinsics(c.width, c.height, c.fx, c.fy, c.cx, c.cy)
        self.camera_to_arm: Transform = self.params.camera.camera_to_arm()
        self._rays_np = self._make_rays()
        self._coarse_rays = np.ascontiguousarray(self._rays_np[0:c.height // 2 * 2:2,
                                                               0:c.width // 2 * 2:2])
        self._sub_dirs = [
            np.ascontiguousarray(self._rays_np[sy:c.height // 2 * 2:2, sx:c.width // 2 * 2:2, 3:])
            for sy, sx in ((0, 0), (0, 1), (1, 0), (1, 1))
        ]
        self._sub_norm = [np.linalg.norm(d, axis=-1) for d in self._sub_dirs]
        self._prepare_face()
        n = c.width * c.height
        self._noise_bank = self._rng.standard_normal(n + 65536, dtype=np.float32)
        static, dynamic = self._build_parts(draw_gripper)
        self._static = meshes.merge([(p.verts, p.tris) for p in static])
        self._dyn_parts = dynamic
        self._dyn_local = np.concatenate([p.verts for p in dynamic]).astype(np.float32)
        self._dyn_part_of_vert = np.concatenate(
            [np.full(len(p.verts), i) for i, p in enumerate(dynamic)]
        )
        vert_off = np.cumsum([0] + [len(p.verts) for p in dynamic])
        self._dyn_vert_off = vert_off
        trs = [p.tris + vert_off[i] for i, p in enumerate(dynamic)]
        self._dyn_tris = np.concatenate(trs).astype(np.uint32)
        self._static_tris = self._static[1].astype(np.uint32)
        self._static_verts = self._static[0].astype(np.float32)
        all_parts = static + dynamic
        self._tri_colour = _colour_table(all_parts, self._rng)
        self._tri_instance = np.concatenate(
            [np.full(len(p.tris), p.instance, np.int32) for p in all_parts]
        )
        self._tri_spec = np.concatenate(
            [np.full(len(p.tris), SPECULAR.get(p.material, 0.05), np.float32) for p in all_parts]
        )
        self._n_static_tris = len(self._static_tris)

    # ----- Camera protocol ------------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intrinsics

    def capture(self) -> RGBDFrame:
        """Render the current state; raises ``HardwareError`` on an injected dropped frame."""
        if self.faults is not None:
            self.faults.before_capture(self)
        t = self.world.time
        frame = self.render()
        if self._on_capture is not None:
            self._on_capture(self.params.camera_latency)
        self.frame_count += 1
        return RGBDFrame(
            rgb=frame["rgb"], depth=frame["depth"], intrinsics=self._intrinsics, timestamp=t,
            frame_id=self.frame_count, extra={"instance": frame["instance"],
                                              "true_depth": frame["true_depth"]},
        )

    def object_mesh(self, instance: int, material: str | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
        """Vertices (arm frame, current pose) and triangles of object ``instance`` (only its
        parts of ``material`` if given); empty arrays when there is none."""
        dyn = self._dynamic_vertices().astype(np.float32)
        parts = [
            (dyn[self._dyn_vert_off[i] : self._dyn_vert_off[i + 1]], p.tris)
            for i, p in enumerate(self._dyn_parts)
            if p.instance == instance and (material is None or p.material == material)
        ]
        return meshes.merge(parts)

    def unoccluded_pixels(self, instance: int, material: str | None = None) -> int:
        """How many pixels object ``instance`` (only its parts of ``material``, if given)
        would cover at its current pose with nothing in front of it: the denominator of
        its visible fraction in a frame (ground truth for perception tests)."""
        v, f = self.object_mesh(instance, material)
        if len(v) == 0:
            return 0
        cam = self.camera_to_arm.inverse().apply(v.astype(float))
        if np.any(cam[:, 2] <= 1e-3):
            return 0
        k = self._intrinsics
        u = cam[:, 0] * k.fx / cam[:, 2] + k.cx
        w = cam[:, 1] * k.fy / cam[:, 2] + k.cy
        u0, u1 = max(0, int(np.floor(u.min()))), min(k.width, int(np.ceil(u.max())) + 1)
        v0, v1 = max(0, int(np.floor(w.min()))), min(k.height, int(np.ceil(w.max())) + 1)
        if u0 >= u1 or v0 >= v1:
            return 0
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(v.astype(np.float32)),
                            o3d.core.Tensor(f.astype(np.uint32)))
        rays = np.ascontiguousarray(self._rays_np[v0:v1, u0:u1])
        t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        return int(np.count_nonzero(np.isfinite(t)))

    # ----- rays -----------------------------------------------------------------------

    def _make_rays(self) -> np.ndarray:
        """(H, W, 6) rays in the arm frame; the direction has camera ``z = 1`` so a hit's
        ray parameter is its depth."""
        c = self.config
        u, v = np.meshgrid(np.arange(c.width) + 0.0, np.arange(c.height) + 0.0)
        d_cam = np.stack([(u - c.cx) / c.fx, (v - c.cy) / c.fy, np.ones_like(u)], axis=-1)
        d_arm = d_cam @ self.camera_to_arm.rotation.T
        origin = np.broadcast_to(self.camera_to_arm.translation, d_arm.shape)
        return np.concatenate([origin, d_arm], axis=-1).astype(np.float32)

    # ----- meshes ---------------------------------------------------------------------

    def _build_parts(self, draw_gripper: bool) -> tuple[list[_Part], list[_Part]]:
        w, s = self.world, self.world.scene
        b = s.bench
        static: list[_Part] = []
        dyn: list[_Part] = []
        hw = b.table_half_width
        # the front face is rendered analytically (_prepare_face); its top edge is a mesh
        lip = meshes.box([-hw, b.table_face_y - 0.004, b.table_top_z - 0.006],
                         [hw, b.table_face_y + 0.01, b.table_top_z + 0.004])
        static.append(_Part(*lip, "table", ID_TABLE, None))
        for y, z in b.tube_positions:
            v, f = meshes.tube(np.array([-hw, y, z]), np.array([hw, y, z]), b.tube_radius, 12)
            static.append(_Part(v, f, "tube", ID_TUBES, None))
        for t in s.trusses:
            v, f = meshes.polyline_tube(np.array(t.support), w.params.physics.stem_diameter / 2)
            static.append(_Part(v, f, "stem", t.id, None))
        for seg in w.segments:
            v, f = meshes.tube(np.zeros(3), seg.tip, max(seg.radius, 0.0012), 5)
            dyn.append(_Part(v, f, "stem", seg.object_id, _const(seg.body)))
        for berry in s.berries:
            body = _berry_body(w, berry.id)
            if berry.is_flower:
                petals, centre = meshes.flower(berry.diameter)
                dyn.append(_Part(*petals, "petal", berry.id, body))
                dyn.append(_Part(*centre, "flower_centre", berry.id, body))
            else:
                v, f = meshes.berry(berry.diameter, berry.length)
                dyn.append(_Part(v, f, berry.kind, berry.id, body))
                v, f = meshes.calyx(berry.diameter, berry.length)
                dyn.append(_Part(v, f, "calyx", berry.id, body))
        for lf in s.leaves:
            base = np.array(lf.base)
            blade, petiole = meshes.leaf(np.array(lf.centre) - base, np.array(lf.normal), lf.size)
            body = _const(w.leaf_body[lf.id])
            dyn.append(_Part(*blade, "leaf", lf.id, body))
            dyn.append(_Part(*petiole, "stem", lf.id, body))
        if draw_gripper:
            dyn.extend(self._gripper_parts())
        return static, dyn

    def _gripper_parts(self) -> list[_Part]:
        g = self.params.gripper
        w = self.world
        palm = meshes.cylinder(g.pivot_radius + g.finger_radius, -g.palm_thickness, 0.0)
        housing = meshes.cylinder(g.housing_radius, -g.palm_thickness - g.housing_length,
                                  -g.palm_thickness)
        parts = [_Part(*meshes.merge([palm, housing]), "gripper", ID_GRIPPER,
                       _const(w.gripper_body))]
        plates = []
        for c, pitch, half in g.finger_plates():
            v, f = meshes.box(-half, half)
            cp, sp = math.cos(pitch), math.sin(pitch)
            rot = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
            plates.append((v @ rot.T + c, f))
        finger = meshes.merge(plates)
        for body in w.finger_body:
            parts.append(_Part(*finger, "gripper", ID_GRIPPER, _const(body)))
        return parts

    # ----- rendering ------------------------------------------------------------------

    def _dynamic_vertices(self) -> np.ndarray:
        d = self.world.data
        bodies = np.array([p.body() for p in self._dyn_parts])  # type: ignore[misc]
        pos = d.xpos[bodies].astype(np.float32)
        rot = d.xmat[bodies].reshape(-1, 3, 3).astype(np.float32)
        hidden = np.array([b in self.world.retired for b in
                           (p.instance for p in self._dyn_parts)])
        pos[hidden] = (0.0, 0.0, -100.0)
        idx = self._dyn_part_of_vert
        return np.einsum("nij,nj->ni", rot[idx], self._dyn_local) + pos[idx]

    def render(self) -> dict[str, np.ndarray]:
        """Cast the rays at the current state: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W)
        float32 metres with noise, ``true_depth`` without noise, ``instance`` (H, W) int32.

        Two things keep this fast on a CPU. The table's front face is a plane seen from a
        fixed camera, so its depth and shaded colour per pixel are computed once; rays
        only need Embree for the other objects and fall back to the face when they miss.
        And sampling is adaptive: one ray per 2x2 pixel block first; blocks whose four
        neighbours see another object (silhouettes) or a grazing surface are
        cast again at full resolution, and the other pixels of a block get the exact depth
        of the block's triangle plane along their own rays.
        """
        dyn = self._dynamic_vertices().astype(np.float32)
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(self._static_verts),
                            o3d.core.Tensor(self._static_tris))
        scene.add_triangles(o3d.core.Tensor(dyn), o3d.core.Tensor(self._dyn_tris))
        t_hit, tri = self._cast_adaptive(scene)
        _h, _w = t_hit.shape
        miss = tri < 0
        n_tris = len(self._tri_instance)
        # misses: the table face where it is in view, else the background
        tri = np.where(miss, self._face_tri + n_tris, tri)
        t_hit = np.where(miss, self._face_depth, t_hit)
        colour = np.concatenate([self._tri_rgb(dyn), self._face_rgb, BACKGROUND[None]])
        rgb = colour[tri]
        inst_table = np.concatenate([self._tri_instance, self._face_instance,
                                     np.zeros(1, np.int32)])
        instance = inst_table[tri]
        valid = instance != 0
        true_depth = np.where(valid, t_hit, 0.0).astype(np.float32)
        depth = self._noisy_depth(true_depth, valid)
        return {"rgb": rgb, "depth": depth, "true_depth": true_depth, "instance": instance}

    def _cast(self, scene: o3d.t.geometry.RaycastingScene, rays: np.ndarray
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(t_hit, global triangle index or -1, normal) for ``(..., 6)`` rays."""
        hit = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(rays)))
        t = hit["t_hit"].numpy()
        gid = hit["geometry_ids"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        ok = np.isfinite(t)
        tri = np.where(ok, prim + np.where(gid == 1, self._n_static_tris, 0), -1)
        return np.where(ok, t, 0.0).astype(np.float32), tri, hit["primitive_normals"].numpy()

    def _cast_adaptive(self, scene: o3d.t.geometry.RaycastingScene
                       ) -> tuple[np.ndarray, np.ndarray]:
        h, w = self.config.height, self.config.width
        hc, wc = h // 2, w // 2
        t0, tri0, n0 = self._cast(scene, self._coarse_rays)
        inst = np.where(tri0 >= 0, self._tri_instance[np.maximum(tri0, 0)], -1)
        pad = np.pad(inst, 1, mode="edge")
        edge = np.zeros((hc, wc), dtype=bool)
        for dy, dx in ((0, 1), (2, 1), (1, 0), (1, 2)):
            edge |= pad[dy:dy + hc, dx:dx + wc] != inst
        hit0 = tri0 >= 0
        nd0 = np.einsum("hwk,hwk->hw", n0, self._sub_dirs[0])
        edge |= (np.abs(nd0) < 0.15 * self._sub_norm[0]) & hit0
        t_full = np.zeros((hc, 2, wc, 2), np.float32)
        tri_full = np.empty((hc, 2, wc, 2), np.int64)
        tri_full[:] = tri0[:, None, :, None]
        t_full[:, 0, :, 0] = t0
        for k, (sy, sx) in enumerate(((0, 1), (1, 0), (1, 1)), start=1):
            nd = np.einsum("hwk,hwk->hw", n0, self._sub_dirs[k])
            nd[nd == 0] = 1.0
            t_full[:, sy, :, sx] = np.where(hit0, t0 * nd0 / nd, 0.0)
        t_full = t_full.reshape(2 * hc, 2 * wc)
        tri_full = tri_full.reshape(2 * hc, 2 * wc)
        if h > 2 * hc or w > 2 * wc:
            t_full = np.pad(t_full, ((0, h - 2 * hc), (0, w - 2 * wc)))
            tri_full = np.pad(tri_full, ((0, h - 2 * hc), (0, w - 2 * wc)), constant_values=-1)
            edge_px = np.zeros((h, w), bool)
            edge_px[2 * hc:, :] = True
            edge_px[:, 2 * wc:] = True
        ey, ex = np.nonzero(edge)
        ys = (2 * ey[:, None] + np.array([0, 1, 1])).ravel()
        xs = (2 * ex[:, None] + np.array([1, 0, 1])).ravel()
        if h > 2 * hc or w > 2 * wc:
            oy, ox = np.nonzero(edge_px)
            ys, xs = np.concatenate([ys, oy]), np.concatenate([xs, ox])
        if len(ys):
            te, trie, _ = self._cast(scene, self._rays_np[ys, xs])
            t_full[ys, xs] = te
            tri_full[ys, xs] = trie
        return t_full, tri_full

    def _prepare_face(self) -> None:
        """Depth, shaded colour and instance id of the table's front face per pixel."""
        b = self.world.scene.bench
        rays = self._rays_np
        o, d = rays[..., :3], rays[..., 3:]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (b.table_face_y - o[..., 1]) / d[..., 1]
        p = o + t[..., None] * d
        ok = ((t > 0) & (p[..., 2] >= b.table_bottom_z) & (p[..., 2] <= b.table_top_z)
              & (np.abs(p[..., 0]) <= b.table_half_width))
        self._face_ok = ok
        self._face_depth = np.where(ok, t, 0.0).astype(np.float32)
        unit = d / np.linalg.norm(d, axis=-1, keepdims=True)
        cosang = np.abs(unit[..., 1])
        # brushed-metal look: faint horizontal streaks from a seeded 1-D texture
        streak = 1.0 + 0.05 * self._rng.standard_normal(self.config.height)[:, None]
        base = np.array(COLOURS["table"])
        col = (base * (0.28 + 0.72 * cosang)[..., None] * streak[..., None]
               + (SPECULAR["table"] * cosang**24)[..., None])
        self._face_rgb = (np.clip(col, 0, 1) * 255 + 0.5).astype(np.uint8).reshape(-1, 3)
        self._face_instance = np.where(ok, ID_TABLE, 0).astype(np.int32).ravel()
        h, w = ok.shape
        flat = np.arange(h * w, dtype=np.int64).reshape(h, w)
        self._face_tri = np.where(ok, flat, h * w)  # offset by the triangle count per frame

    def _tri_rgb(self, dyn_verts: np.ndarray) -> np.ndarray:
        """Per-triangle shaded colour (uint8) for this frame: ambient + Lambert +
        Blinn-Phong highlight under a headlight at the camera, using each triangle's
        normal and the view direction to its centroid."""
        v = np.concatenate([self._static_verts, dyn_verts])
        f = np.concatenate([self._static_tris, self._dyn_tris + len(self._static_verts)])
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        view = (a + b + c) / 3.0 - self.camera_to_arm.translation.astype(np.float32)
        view /= np.maximum(np.linalg.norm(view, axis=1, keepdims=True), 1e-12)
        cosang = np.abs(np.einsum("nk,nk->n", n, view))
        light = 0.28 + 0.72 * cosang
        out = self._tri_colour * light[:, None] + (self._tri_spec * cosang**24)[:, None]
        return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)

    def _noisy_depth(self, depth: np.ndarray, valid: np.ndarray) -> np.ndarray:
        n = self.params.depth_noise
        c = self.config
        h, w = depth.shape
        off = int(self._rng.integers(0, 65536))
        noise = self._noise_bank[off: off + h * w].reshape(h, w)
        out = depth + (n.sigma0 + n.k * depth * depth) * noise
        # depth edges: compare each pixel with its right and lower neighbours
        jump_x = np.abs(np.diff(depth, axis=1)) > n.edge_jump
        jump_y = np.abs(np.diff(depth, axis=0)) > n.edge_jump
        edge = np.zeros_like(valid)
        edge[:, :-1] |= jump_x
        edge[:, 1:] |= jump_x
        edge[:-1, :] |= jump_y
        edge[1:, :] |= jump_y
        ys, xs = np.nonzero(edge)
        if len(ys):
            r = self._rng.random(len(ys))
            drop = r < n.edge_drop
            fly = (r >= n.edge_drop) & (r < n.edge_drop + n.edge_flying)
            out[ys[drop], xs[drop]] = 0.0
            yf, xf = ys[fly], xs[fly]
            nb = depth[np.minimum(yf + 1, h - 1), np.minimum(xf + 1, w - 1)]
            mix = self._rng.random(len(yf)).astype(np.float32)
            out[yf, xf] = out[yf, xf] * (1 - mix) + nb * mix
        out[~valid | (out < c.min_depth) | (out > c.max_depth)] = 0.0
        return out.astype(np.float32)


def _const(body: int) -> Callable[[], int]:
    return lambda: body


def _berry_body(world: World, berry_id: int) -> Callable[[], int]:
    return lambda: world.berry_frame_body(berry_id)
