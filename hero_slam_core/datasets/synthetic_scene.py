"""A procedural indoor room with exact geometry: ray casting, textures and the ground-truth mesh.

The scene is analytic (axis-aligned room and boxes plus one sphere) so depth, normals and the
mesh are exact rather than approximated, which lets tests hold the SLAM pipeline to
millimetre-level ground truth. World frame: metres, z up, floor at z = 0. Textures are solid
(functions of the 3D surface point in metres), so they are continuous across pixels and
frames and identical from every viewpoint, which photometric tracking relies on.

Surface ids: room faces 0 (x min wall), 1 (x max wall), 2 (y min wall), 3 (y max wall),
4 (floor), 5 (ceiling); then one id per box in ``Scene.boxes`` order; the sphere last.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..geometry import PinholeCamera

ROOM_SIZE = (4.0, 3.5, 2.6)  # x, y, z extent in metres
ROOM_FACES = 6
# Furniture stays in the far part of the room (y >= FURNITURE_Y_MIN); the camera path lives
# in the near part, which is what keeps the camera clear of every surface.
FURNITURE_Y_MIN = 0.3
FURNITURE_X_LIMIT = 1.6
LIGHT_POSITION = np.array([0.6, -0.4, 2.45])
AMBIENT = 0.35
MESH_CELL = 0.1  # largest triangle leg in the ground-truth mesh's planar faces, metres

_EPS = 1e-9


@dataclass(frozen=True)
class Box:
    """An axis-aligned solid box seen from outside."""

    name: str
    lo: np.ndarray  # (3,) min corner
    hi: np.ndarray  # (3,) max corner


@dataclass(frozen=True)
class Sphere:
    center: np.ndarray  # (3,)
    radius: float


@dataclass(frozen=True)
class SurfaceLook:
    """Per-surface texture parameters (three colours, patch size, stripe direction/period)."""

    colors: np.ndarray  # (3, 3) base, patch, blob colours in [0, 1]
    patch_size: float
    stripe_dir: np.ndarray  # (3,) unit
    stripe_period: float
    salt: int


@dataclass(frozen=True)
class Scene:
    room_lo: np.ndarray
    room_hi: np.ndarray
    boxes: tuple[Box, ...]
    sphere: Sphere
    looks: tuple[SurfaceLook, ...]  # one per surface id
    seed: int

    @property
    def bounds(self) -> np.ndarray:
        """(3, 2) array [[xmin, xmax], [ymin, ymax], [zmin, zmax]] of the room."""
        return np.stack([self.room_lo, self.room_hi], axis=1)

    @property
    def sphere_id(self) -> int:
        return ROOM_FACES + len(self.boxes)

    @property
    def furniture_center(self) -> np.ndarray:
        """Mean centre of the boxes and sphere: what the camera looks at."""
        centers = [(b.lo + b.hi) / 2 for b in self.boxes] + [self.sphere.center]
        return np.mean(centers, axis=0)


@dataclass
class View:
    """Per-pixel render output; ``depth`` is z-depth in metres (camera optical axis)."""

    depth: np.ndarray  # (H, W) float64
    normal: np.ndarray  # (H, W, 3) world-frame unit normals facing the camera
    incidence_cos: np.ndarray  # (H, W) |cos| of the angle between the viewing ray and the normal
    color: np.ndarray  # (H, W, 3) float32 shaded RGB in [0, 1]
    surface_id: np.ndarray  # (H, W) int


# ----------------------------------------------------------------------------- layout


def make_scene(seed: int) -> Scene:
    """Seeded room layout: a table, a cabinet, a sphere and 1-3 crates, never overlapping."""
    rng = np.random.default_rng([seed, 0x5CE7E])
    size = np.array(ROOM_SIZE)
    room_lo = np.array([-size[0] / 2, -size[1] / 2, 0.0])
    room_hi = np.array([size[0] / 2, size[1] / 2, size[2]])
    footprints: list[tuple[np.ndarray, np.ndarray]] = []  # xy rectangles already on the floor

    def free(lo: np.ndarray, hi: np.ndarray, taken: list, margin: float = 0.05) -> bool:
        return all(np.any(lo > t_hi + margin) or np.any(hi < t_lo - margin) for t_lo, t_hi in taken)

    def place(extent_xy: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray, taken: list):
        """Random free xy rectangle of ``extent_xy`` inside a region (rejection sampling)."""
        for _ in range(200):
            lo = rng.uniform(region_lo, region_hi - extent_xy)
            hi = lo + extent_xy
            if free(lo, hi, taken):
                taken.append((lo, hi))
                return lo, hi
        return None

    def place_required(extent_xy: np.ndarray, region_lo: np.ndarray, region_hi: np.ndarray, what: str):
        spot = place(extent_xy, region_lo, region_hi, footprints)
        if spot is None:  # the furniture region is far larger than what goes in it
            raise RuntimeError(f"no room for the {what} in the layout of seed {seed}")
        return spot

    region_lo = np.array([-FURNITURE_X_LIMIT, FURNITURE_Y_MIN])
    region_hi = np.array([FURNITURE_X_LIMIT, room_hi[1] - 0.05])
    table = place_required(np.array([rng.uniform(1.0, 1.4), rng.uniform(0.6, 0.8)]), region_lo, region_hi, "table")
    depth = rng.uniform(0.35, 0.45)
    cab_lo_y = room_hi[1] - rng.uniform(0.03, 0.08) - depth  # the cabinet stands by the back wall
    cabinet = place_required(np.array([rng.uniform(0.5, 0.8), depth]), np.array([region_lo[0], cab_lo_y]),
                             np.array([region_hi[0], cab_lo_y + depth]), "cabinet")
    table_h = rng.uniform(0.70, 0.78)
    boxes = [
        Box("table", np.r_[table[0], 0.0], np.r_[table[1], table_h]),
        Box("cabinet", np.r_[cabinet[0], 0.0], np.r_[cabinet[1], rng.uniform(1.2, 1.8)]),
    ]

    on_table: list = []
    table_lo, table_hi = table[0] + 0.03, table[1] - 0.03

    def on_table_or_floor(extent_xy: np.ndarray, prefer_table: bool):
        """(spot, base height): the table top if wanted and free, else the floor, else None."""
        spot = place(extent_xy, table_lo, table_hi, on_table) if prefer_table else None
        if spot is not None:
            return spot, table_h
        return place(extent_xy, region_lo, region_hi, footprints), 0.0

    # The sphere goes first, so the still empty table or floor always has space for it.
    radius = rng.uniform(0.12, 0.22)
    spot, base = on_table_or_floor(np.full(2, 2 * radius), rng.random() < 0.7)
    if spot is None:
        raise RuntimeError(f"no room for the sphere in the layout of seed {seed}")
    sphere = Sphere(np.r_[(spot[0] + spot[1]) / 2, base + radius], float(radius))

    for k in range(int(rng.integers(1, 4))):
        edge = rng.uniform(0.25, 0.45)
        extent = np.array([edge, edge * rng.uniform(0.8, 1.2)])
        height = edge * rng.uniform(0.7, 1.1)
        spot, base = on_table_or_floor(extent, rng.random() < 0.5)
        if spot is not None:  # a crate with no free spot is left out (rare)
            boxes.append(Box(f"crate{k}", np.r_[spot[0], base], np.r_[spot[1], base + height]))

    n_surfaces = ROOM_FACES + len(boxes) + 1
    looks = tuple(_random_look(rng, i) for i in range(n_surfaces))
    return Scene(room_lo, room_hi, tuple(boxes), sphere, looks, seed)


def _random_look(rng: np.random.Generator, index: int) -> SurfaceLook:
    """Three well-separated colours and pattern scales for one surface."""
    hues = (rng.random() + np.array([0.0, 0.33, 0.66]) + rng.uniform(-0.08, 0.08, 3)) % 1.0
    colors = np.stack([_hsv_to_rgb(h, rng.uniform(0.4, 0.85), rng.uniform(0.45, 0.95)) for h in hues])
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    return SurfaceLook(
        colors=colors,
        patch_size=float(rng.uniform(0.15, 0.35)),
        stripe_dir=direction,
        stripe_period=float(rng.uniform(0.04, 0.10)),
        salt=int(rng.integers(0, 2**31 - 1)) ^ (index * 7919),
    )


def _hsv_to_rgb(h: float, s: float, v: float) -> np.ndarray:
    k = (np.array([5.0, 3.0, 1.0]) + h * 6.0) % 6.0
    return v - v * s * np.clip(np.minimum(k, 4.0 - k), 0.0, 1.0)


# ----------------------------------------------------------------------------- ray casting


def cast_rays(scene: Scene, origin: np.ndarray, directions: np.ndarray):
    """Nearest hit of rays ``origin + t * d`` (origin inside the room).

    Returns ``t`` (N,), world normals (N, 3) facing the ray, and surface ids (N,). With
    directions of unit camera-z, ``t`` is exactly the z-depth. Works per axis on contiguous
    columns, which is several times faster in numpy than reducing (N, 3) arrays.
    """
    d = [np.ascontiguousarray(directions[:, k]) for k in range(3)]
    with np.errstate(divide="ignore"):
        inv = [1.0 / dk for dk in d]
    # Inside of the room: the ray leaves through the face with the smallest exit distance.
    with np.errstate(invalid="ignore"):
        exits = [np.maximum((scene.room_lo[k] - origin[k]) * inv[k], (scene.room_hi[k] - origin[k]) * inv[k])
                 for k in range(3)]
    t = np.minimum(np.minimum(exits[0], exits[1]), exits[2])
    axis = np.where(t == exits[0], 0, np.where(t == exits[1], 1, 2))
    positive = np.choose(axis, d) > 0
    surface = 2 * axis + positive  # x walls 0/1, y walls 2/3, floor/ceiling 4/5
    normal_axis, normal_sign = axis, np.where(positive, -1.0, 1.0)

    for index, box in enumerate(scene.boxes):
        with np.errstate(invalid="ignore"):
            slabs = [((box.lo[k] - origin[k]) * inv[k], (box.hi[k] - origin[k]) * inv[k]) for k in range(3)]
        near = [np.minimum(a, b) for a, b in slabs]
        t_near = np.maximum(np.maximum(near[0], near[1]), near[2])
        t_exit = np.minimum(np.minimum(*[np.maximum(a, b) for a, b in slabs[:2]]), np.maximum(*slabs[2]))
        hit = (t_near <= t_exit) & (t_near > _EPS) & (t_near < t)
        if not hit.any():
            continue
        box_axis = np.where(t_near == near[0], 0, np.where(t_near == near[1], 1, 2))
        t = np.where(hit, t_near, t)
        surface = np.where(hit, ROOM_FACES + index, surface)
        normal_axis = np.where(hit, box_axis, normal_axis)
        normal_sign = np.where(hit, -np.sign(np.choose(box_axis, d)), normal_sign)

    rows = np.arange(len(t))
    normal = np.zeros((len(t), 3))
    normal[rows, normal_axis] = normal_sign
    oc = origin - scene.sphere.center
    a = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    b = d[0] * oc[0] + d[1] * oc[1] + d[2] * oc[2]
    disc = b * b - a * (oc @ oc - scene.sphere.radius**2)
    with np.errstate(invalid="ignore"):
        t_sphere = (-b - np.sqrt(disc)) / a
    hit = (disc > 0) & (t_sphere > _EPS) & (t_sphere < t)
    t[hit] = t_sphere[hit]
    surface[hit] = scene.sphere_id
    normal[hit] = (origin + t_sphere[hit, None] * directions[hit] - scene.sphere.center) / scene.sphere.radius
    return t, normal, surface


def camera_rays(camera: PinholeCamera, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World origin and per-pixel world directions with unit camera z (row-major pixels)."""
    u, v = np.meshgrid(np.arange(camera.width), np.arange(camera.height))
    d_cam = np.stack(
        [(u.ravel() - camera.cx) / camera.fx, (v.ravel() - camera.cy) / camera.fy, np.ones(u.size)], axis=1
    )
    return pose[:3, 3].astype(np.float64), d_cam @ pose[:3, :3].T


def render_view(scene: Scene, camera: PinholeCamera, pose: np.ndarray) -> View:
    """Ideal (noise-free) depth, normals, shaded colour and ids seen from camera-to-world ``pose``."""
    origin, d = camera_rays(camera, pose)
    t, normal, surface = cast_rays(scene, origin, d)
    points = origin + t[:, None] * d
    ray_len = np.linalg.norm(d, axis=1)
    cos_view = np.abs(np.einsum("ij,ij->i", normal, d)) / ray_len
    # Size of one pixel on the surface: the texture is band-limited to it (like mip-mapping).
    footprint = t * ray_len / (camera.fx * np.maximum(cos_view, 0.15))
    albedo = surface_albedo(scene, points, surface, footprint)
    to_light = LIGHT_POSITION - points
    to_light /= np.linalg.norm(to_light, axis=1, keepdims=True)
    diffuse = np.clip(np.einsum("ij,ij->i", normal, to_light), 0.0, 1.0)
    color = np.clip(albedo * (AMBIENT + (1.0 - AMBIENT) * diffuse)[:, None], 0.0, 1.0)
    h, w = camera.height, camera.width
    return View(
        depth=t.reshape(h, w),
        normal=normal.reshape(h, w, 3),
        incidence_cos=cos_view.reshape(h, w),
        color=color.reshape(h, w, 3).astype(np.float32),
        surface_id=surface.reshape(h, w),
    )


# ----------------------------------------------------------------------------- textures


_HASH_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _lattice(values: np.ndarray) -> np.ndarray:
    """Integer lattice coordinates as wrapping uint32 (negative cells wrap, which hashing allows)."""
    return values.astype(np.int32).view(np.uint32)


def _hash01(key: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per uint32 key (integer avalanche mixing)."""
    h = key ^ (key >> np.uint32(16))
    h *= np.uint32(0x7FEB352D)
    h ^= h >> np.uint32(15)
    h *= np.uint32(0x846CA68B)
    h ^= h >> np.uint32(16)
    return h * np.float32(1.0 / 4294967296.0)


def _cell_key(cells: list[np.ndarray], salt: np.ndarray) -> np.ndarray:
    """Combine three uint32 lattice coordinates and a salt into one key."""
    return cells[0] * _HASH_PRIMES[0] + cells[1] * _HASH_PRIMES[1] + cells[2] * _HASH_PRIMES[2] + salt


def _value_noise(points: np.ndarray, cell: float, salt: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] with lattice spacing ``cell`` metres."""
    q = points / cell
    base = np.floor(q)
    f = (q - base).astype(np.float32)
    f = f * f * (3.0 - 2.0 * f)
    # Per-axis key terms for the lower and upper lattice neighbour.
    terms = []
    for k in range(3):
        low = _lattice(base[:, k]) * _HASH_PRIMES[k]
        terms.append((low, low + _HASH_PRIMES[k]))
    corner = {}
    for dx in (0, 1):
        for dy in (0, 1):
            xy = terms[0][dx] + terms[1][dy] + salt
            for dz in (0, 1):
                corner[dx, dy, dz] = _hash01(xy + terms[2][dz])
    fx, fy, fz = f[:, 0], f[:, 1], f[:, 2]

    def lerp(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> np.ndarray:
        return a + (b - a) * w

    along_x = {(dy, dz): lerp(corner[0, dy, dz], corner[1, dy, dz], fx) for dy in (0, 1) for dz in (0, 1)}
    along_y = [lerp(along_x[0, dz], along_x[1, dz], fy) for dz in (0, 1)]
    return lerp(along_y[0], along_y[1], fz)


def _band_weight(scale: float | np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """1 for features >= 4 pixels wide, fading to 0 at 2 pixels (prefilter against aliasing)."""
    return np.clip(scale / footprint / 2.0 - 1.0, 0.0, 1.0)


def _smoothstep(lo: float, hi: float, x: np.ndarray) -> np.ndarray:
    s = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def surface_albedo(scene: Scene, points: np.ndarray, surface: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Solid procedural texture: colour patches, blobs, stripes and fine value noise.

    Scales span 1.5 cm (noise) to ~30 cm (patches) so every surface has gradients at the
    scales photometric tracking uses.
    """
    colors = np.stack([look.colors for look in scene.looks])[surface]  # (N, 3, 3)
    patch = np.array([look.patch_size for look in scene.looks])[surface]
    period = np.array([look.stripe_period for look in scene.looks])[surface]
    stripe_dir = np.stack([look.stripe_dir for look in scene.looks])[surface]
    salt = np.array([look.salt for look in scene.looks], dtype=np.uint32)[surface]

    # Patches: constant per 3D cell (hard edges), blending base and patch colours.
    key = _cell_key([_lattice(np.floor(points[:, k] / patch)) for k in range(3)], salt)
    mix = _hash01(key)
    shade = 0.65 + 0.7 * _hash01(key + np.uint32(1))
    albedo = (colors[:, 0] * (1 - mix[:, None]) + colors[:, 1] * mix[:, None]) * shade[:, None]

    blob = _smoothstep(0.6, 0.72, _value_noise(points, 0.07, salt + np.uint32(2)))
    albedo = albedo * (1 - 0.8 * blob[:, None]) + colors[:, 2] * (0.8 * blob[:, None])

    phase = np.einsum("ij,ij->i", points, stripe_dir) / period
    stripe = _smoothstep(-0.4, 0.4, np.sin(2 * np.pi * phase)) - 0.5
    brightness = 1.0 + 0.45 * stripe * _band_weight(period, footprint)

    for cell, amplitude in ((0.035, 0.35), (0.015, 0.25)):
        noise = _value_noise(points, cell, salt + np.uint32(3 + int(cell * 1000))) - 0.5
        brightness += amplitude * noise * _band_weight(cell, footprint)
    return np.clip(albedo * brightness[:, None], 0.0, 1.0)


# ----------------------------------------------------------------------------- distances and mesh


def distance_to_surfaces(scene: Scene, points: np.ndarray) -> np.ndarray:
    """Euclidean distance from points inside the room (outside furniture) to the nearest surface."""
    dist = np.minimum(points - scene.room_lo, scene.room_hi - points).min(axis=1)
    for box in scene.boxes:
        outside = np.maximum(np.maximum(box.lo - points, points - box.hi), 0.0)
        dist = np.minimum(dist, np.linalg.norm(outside, axis=1))
    sphere = np.linalg.norm(points - scene.sphere.center, axis=1) - scene.sphere.radius
    return np.minimum(dist, sphere)


def _grid_rect(origin: np.ndarray, edge_u: np.ndarray, edge_v: np.ndarray, flip: bool):
    """Rectangle ``origin + a*edge_u + b*edge_v`` split into <= MESH_CELL triangles.

    Face winding gives the normal ``edge_u x edge_v`` (reversed when ``flip``).
    """
    nu = max(1, int(np.ceil(np.linalg.norm(edge_u) / MESH_CELL)))
    nv = max(1, int(np.ceil(np.linalg.norm(edge_v) / MESH_CELL)))
    a, b = np.meshgrid(np.linspace(0, 1, nu + 1), np.linspace(0, 1, nv + 1), indexing="ij")
    vertices = origin + a.reshape(-1, 1) * edge_u + b.reshape(-1, 1) * edge_v
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    v00, v10, v01, v11 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel()
    faces = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    return vertices, (faces[:, ::-1] if flip else faces)


def _box_faces(lo: np.ndarray, hi: np.ndarray, inward: bool, skip_bottom: bool):
    """The faces of an axis-aligned box, outward (furniture) or inward (the room)."""
    parts = []
    size = hi - lo
    for axis in range(3):
        u_axis, v_axis = (axis + 1) % 3, (axis + 2) % 3
        edge_u = np.zeros(3)
        edge_u[u_axis] = size[u_axis]
        edge_v = np.zeros(3)
        edge_v[v_axis] = size[v_axis]
        for side in (0, 1):
            if skip_bottom and axis == 2 and side == 0:
                continue
            origin = lo.copy()
            origin[axis] = (lo, hi)[side][axis]
            outward_is_positive = side == 1  # edge_u x edge_v points along +axis
            parts.append(_grid_rect(origin, edge_u, edge_v, flip=outward_is_positive == inward))
    return parts


def scene_mesh(scene: Scene) -> trimesh.Trimesh:
    """Ground-truth triangle mesh of every surface, normals facing into the free space.

    Planar faces are gridded to <= MESH_CELL so vertex-based culling and sampling are even;
    box bottoms are left out because they rest on the floor or the table.
    """
    parts = _box_faces(scene.room_lo, scene.room_hi, inward=True, skip_bottom=False)
    for box in scene.boxes:
        parts += _box_faces(box.lo, box.hi, inward=False, skip_bottom=True)
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=scene.sphere.radius)
    parts.append((sphere.vertices + scene.sphere.center, sphere.faces))
    vertices, faces, offset = [], [], 0
    for v, f in parts:
        vertices.append(v)
        faces.append(f + offset)
        offset += len(v)
    return trimesh.Trimesh(np.concatenate(vertices), np.concatenate(faces), process=False)
