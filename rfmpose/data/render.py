"""Scene assembly and depth / instance-mask rendering by Open3D ray casting.

World frame: +y up, the table top is the plane y = 0 centred at the origin. Cameras use the
OpenCV convention (x right, y down, z forward); a camera pose is ``(R_cw, t_cw)`` mapping world
points into the camera frame, ``p_c = R_cw p_w + t_cw``. A ray is cast through every integer
pixel ``(u, v)`` with direction ``R_cwᵀ [(u − cx)/fx, (v − cy)/fy, 1]``, so the hit distance is
the depth ``z`` itself and the reader's back-projection inverts it exactly.

Sensor model (applied when ``noise=True``): depth-dependent Gaussian noise
σ(z) = 1.2 mm + 1.9 mm·(z − 0.4 m)² (the axial noise model of Nguyen et al. for structured-light
sensors), quantisation to whole millimetres, pixels dropped with probability ``edge_drop`` at
depth discontinuities (> 2 cm to a 4-neighbour) and at grazing incidence, and a small fraction
of random drop-outs. Instance masks stay exact, as annotated masks are.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from rfmpose.data.meshes import Mesh
from rfmpose.data.primitives import box, cylinder, merge
from rfmpose.data.camera import REAL_INTRINSICS, Intrinsics

BACKGROUND = 255

#: Colours (RGB 0–1) per category, for the shaded colour image.
CATEGORY_COLORS = {
    "bottle": (0.20, 0.55, 0.35), "bowl": (0.85, 0.80, 0.70), "camera": (0.24, 0.24, 0.27),
    "can": (0.80, 0.15, 0.15), "laptop": (0.60, 0.62, 0.66), "mug": (0.25, 0.40, 0.80),
}


def rot_y(angle: float) -> np.ndarray:
    """Rotation by ``angle`` radians about +y."""
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


@dataclass
class SceneObject:
    """A mesh placed in the world.

    Attributes:
        mesh: The canonical mesh (object frame).
        R: ``(3, 3)`` object → world rotation.
        t: ``(3,)`` object origin in the world (metres).
        inst_id: Instance id in the mask (1..254), or 0 for a distractor / support surface.
        color: RGB in [0, 1].
    """

    mesh: Mesh
    R: np.ndarray
    t: np.ndarray
    inst_id: int = 0
    color: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def world_vertices(self) -> np.ndarray:
        """The mesh's vertices in the world frame, ``(V, 3)``."""
        return self.mesh.vertices @ self.R.T + self.t


@dataclass
class Scene:
    """Objects (with instance ids) and the static background geometry (table, distractors)."""

    objects: list[SceneObject]
    background: list[SceneObject] = field(default_factory=list)
    _raycaster: object = field(default=None, repr=False)
    _geometry: list[SceneObject] = field(default_factory=list, repr=False)

    def raycaster(self):
        """The Open3D ray-casting scene of every object, built once."""
        if self._raycaster is None:
            import open3d as o3d

            rc = o3d.t.geometry.RaycastingScene()
            self._geometry = []
            for obj in self.objects + self.background:
                gid = rc.add_triangles(
                    o3d.core.Tensor(obj.world_vertices().astype(np.float32)),
                    o3d.core.Tensor(obj.mesh.triangles.astype(np.uint32)),
                )
                assert gid == len(self._geometry)
                self._geometry.append(obj)
            self._raycaster = rc
        return self._raycaster


@dataclass
class Render:
    """One rendered view.

    Attributes:
        depth: ``(H, W)`` uint16 millimetres, 0 = no measurement.
        mask: ``(H, W)`` uint8 instance ids, 255 = background.
        color: ``(H, W, 3)`` uint8 shaded image, or None.
        handle_pixels: Visible handle pixels per instance id (mugs only).
        clean_depth: ``(H, W)`` float32 noise-free depth in metres (inf where nothing is hit).
    """

    depth: np.ndarray
    mask: np.ndarray
    color: np.ndarray | None
    handle_pixels: dict[int, int]
    clean_depth: np.ndarray


def _as_mesh(part, name: str) -> Mesh:
    v, f, pid = merge([part])
    return Mesh(v, f, pid, "", name)


def table_geometry(rng: np.random.Generator) -> list[SceneObject]:
    """The table top (top face at y = 0), a floor 0.75 m below and a back wall."""
    tw, td = rng.uniform(1.2, 1.8), rng.uniform(0.9, 1.3)
    shade = rng.uniform(0.45, 0.75)
    table = SceneObject(_as_mesh(box((tw, 0.04, td), (0, -0.02, 0)), "table"), np.eye(3),
                        np.zeros(3), 0, (shade, shade * 0.85, shade * 0.7))
    floor = SceneObject(_as_mesh(box((10, 0.02, 10), (0, -0.76, 0)), "floor"), np.eye(3),
                        np.zeros(3), 0, (0.35, 0.35, 0.38))
    wall = SceneObject(_as_mesh(box((10, 4, 0.02), (0, 1, -rng.uniform(1.5, 3.0))), "wall"),
                       rot_y(rng.uniform(0, 2 * math.pi)), np.zeros(3), 0, (0.8, 0.8, 0.75))
    return [table, floor, wall]


def distractor_mesh(rng: np.random.Generator) -> Mesh:
    """A box or a cylinder of 4–15 cm, bbox-centred."""
    if rng.uniform() < 0.5:
        part = box(tuple(rng.uniform(0.04, 0.15, 3)))
    else:
        part = cylinder(rng.uniform(0.02, 0.06), rng.uniform(0.04, 0.15), 24)
    return _as_mesh(part, "distractor")


def place_on_table(
    meshes: list[Mesh], rng: np.random.Generator, radius: float = 0.3, tries: int = 300
) -> list[tuple[Mesh, np.ndarray, np.ndarray]]:
    """Upright, non-overlapping placements ``(mesh, R, t)`` on the table within ``radius``.

    A mesh that finds no free spot in ``tries`` draws is left out.
    """
    placed: list[tuple[np.ndarray, float]] = []
    out = []
    for mesh in meshes:
        ext = mesh.extent
        foot = 0.5 * math.hypot(ext[0], ext[2]) + 0.005
        for _ in range(tries):
            r = radius * math.sqrt(rng.uniform())
            a = rng.uniform(0, 2 * math.pi)
            xz = np.array([r * math.cos(a), r * math.sin(a)])
            if all(np.linalg.norm(xz - c) > foot + f for c, f in placed):
                placed.append((xz, foot))
                R = rot_y(rng.uniform(0, 2 * math.pi))
                t = np.array([xz[0], -mesh.vertices[:, 1].min(), xz[1]])  # resting on y = 0
                out.append((mesh, R, t))
                break
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 1.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV camera pose ``(R_cw, t_cw)`` of a camera at ``eye`` looking at ``target``."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, float))  # right = forward × up (y down)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, [1.0, 0, 0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_cw = np.stack([x, y, z])  # rows: camera axes in world coordinates
    return R_cw, -R_cw @ np.asarray(eye, float)


def hemisphere_eye(
    distance: float, elevation_deg: float, azimuth_deg: float, target=(0.0, 0.0, 0.0)
) -> np.ndarray:
    """A camera position on the upper hemisphere around ``target``."""
    e, a = math.radians(elevation_deg), math.radians(azimuth_deg)
    d = np.array([math.cos(e) * math.cos(a), math.sin(e), math.cos(e) * math.sin(a)])
    return np.asarray(target, float) + distance * d


def sample_camera(
    rng: np.random.Generator,
    distance=(0.4, 1.2),
    elevation_deg=(25.0, 75.0),
    target_jitter: float = 0.05,
) -> tuple[np.ndarray, np.ndarray]:
    """A random camera on the upper hemisphere looking at (near) the table centre."""
    target = np.array([rng.normal(0, target_jitter), 0.0, rng.normal(0, target_jitter)])
    eye = hemisphere_eye(rng.uniform(*distance), rng.uniform(*elevation_deg),
                         rng.uniform(0, 360), target)
    return look_at(eye, target)


def _camera_rays(k: Intrinsics, R_cw: np.ndarray, t_cw: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-frame directions ``(H, W, 3)`` of every pixel's ray and the rays ``(H, W, 6)``
    (origin, direction) as float32."""
    u, v = np.meshgrid(np.arange(k.width, dtype=np.float64), np.arange(k.height, dtype=np.float64))
    dirs_c = np.stack([(u - k.cx) / k.fx, (v - k.cy) / k.fy, np.ones_like(u)], -1)
    dirs_w = dirs_c @ R_cw  # (R_cwᵀ d)ᵀ = dᵀ R_cw
    eye = -R_cw.T @ t_cw
    rays = np.concatenate([np.broadcast_to(eye, dirs_w.shape), dirs_w], -1).astype(np.float32)
    return dirs_w, rays


def _handle_pixels(geometry: list[SceneObject], gid: np.ndarray, prim: np.ndarray) -> dict[int, int]:
    """Visible handle pixels (part id > 0) per instance id, for the meshes with parts."""
    out: dict[int, int] = {}
    for g, obj in enumerate(geometry):
        if obj.inst_id > 0 and obj.mesh.part_ids.size and obj.mesh.part_ids.max() > 0:
            sel = (gid == g)
            out[obj.inst_id] = int((obj.mesh.part_ids[prim[sel]] > 0).sum())
    return out


def _sensor_depth(z: np.ndarray, valid: np.ndarray, dirs_w: np.ndarray, normals: np.ndarray,
                  rng: np.random.Generator, edge_drop: float, random_drop: float) -> np.ndarray:
    """Depth in metres with the sensor model's noise and drop-outs (0 = dropped)."""
    depth_m = np.where(valid, z, 0.0)
    sigma = 0.0012 + 0.0019 * (depth_m - 0.4) ** 2
    depth_m = depth_m + rng.normal(size=depth_m.shape) * sigma
    zf = np.where(valid, z, 1e3)
    jump = np.zeros_like(valid)
    for axis, shift in ((0, 1), (0, -1), (1, 1), (1, -1)):
        jump |= np.abs(zf - np.roll(zf, shift, axis)) > 0.02
    ray_len = np.linalg.norm(dirs_w, axis=-1)
    cos_inc = np.abs((normals * dirs_w).sum(-1)) / ray_len
    drop = (jump & (rng.uniform(size=z.shape) < edge_drop))
    drop |= (cos_inc < 0.12) & (rng.uniform(size=z.shape) < 0.7)
    drop |= rng.uniform(size=z.shape) < random_drop
    return np.where(drop, 0.0, depth_m)


def _shade(geometry: list[SceneObject], gid: np.ndarray, normals: np.ndarray,
           dirs_w: np.ndarray) -> np.ndarray:
    """The ``(H, W, 3)`` uint8 colour image: Lambert and head-light shading of the base colours."""
    base = np.array([g.color for g in geometry] + [(0.1, 0.1, 0.1)], np.float64)[gid]
    light = np.array([0.3, 1.0, 0.4])
    light /= np.linalg.norm(light)
    lam = np.abs(normals @ light)
    head = np.abs((normals * dirs_w).sum(-1)) / np.linalg.norm(dirs_w, axis=-1)
    shade = 0.25 + 0.5 * lam + 0.25 * head
    img = base * shade[..., None]
    return (np.clip(img, 0, 1) * 255).astype(np.uint8)


def render(
    scene: Scene,
    R_cw: np.ndarray,
    t_cw: np.ndarray,
    intrinsics: Intrinsics = REAL_INTRINSICS,
    rng: np.random.Generator | None = None,
    noise: bool = True,
    color: bool = False,
    edge_drop: float = 0.6,
    random_drop: float = 0.003,
) -> Render:
    """Ray-cast depth, instance mask and optionally a shaded colour image of one view."""
    import open3d as o3d

    rng = rng if rng is not None else np.random.default_rng(0)
    dirs_w, rays = _camera_rays(intrinsics, R_cw, t_cw)
    hit = scene.raycaster().cast_rays(o3d.core.Tensor(rays))
    z = hit["t_hit"].numpy()
    gid = hit["geometry_ids"].numpy().astype(np.int64)
    prim = hit["primitive_ids"].numpy().astype(np.int64)
    normals = hit["primitive_normals"].numpy()
    valid = np.isfinite(z) & (gid != o3d.t.geometry.RaycastingScene.INVALID_ID)
    geometry = scene._geometry
    inst_of = np.array([g.inst_id for g in geometry] + [0], np.int64)
    gid_safe = np.where(valid, gid, len(geometry))
    inst = inst_of[gid_safe]
    mask = np.where(inst > 0, inst, BACKGROUND).astype(np.uint8)
    handle_pixels = _handle_pixels(geometry, gid_safe, prim)
    clean = np.where(valid, z, np.inf).astype(np.float32)
    if noise:
        depth_m = _sensor_depth(z, valid, dirs_w, normals, rng, edge_drop, random_drop)
    else:
        depth_m = np.where(valid, z, 0.0)
    depth = np.clip(np.round(depth_m * 1000.0), 0, 65535).astype(np.uint16)
    depth[~valid] = 0
    image = _shade(geometry, gid_safe, normals, dirs_w) if color else None
    return Render(depth, mask, image, handle_pixels, clean)
