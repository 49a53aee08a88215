"""A vectorised ray caster of the analytic primitives with a z-buffer, Lambert shading and procedural textures.

Rays: pixel (u, v) has the world direction d = R_wc ((u - cx) / fx, (v - cy) / fy, 1), so the hit parameter t
of o + t d IS the depth z along the optical axis. Each primitive is intersected in its local frame
(o_l = R^T (C - p), d_l = R^T d), only over the pixel rectangle that bounds its projected bounding sphere.
The static room, the refrigerator body and the table are cast once; per frame only the moving primitives
(door, human, items) are cast and z-tested against that layer. Shading is deferred: a pixel's colour is
computed once, for the primitive that won the z-test.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from . import scene as S

INF = np.float32(np.inf)


class Prim(NamedTuple):
    """A renderable primitive. kind: box (hx, hy, hz) | cyl (r, hz) | sphere (r,) | cup (r, r_in, hz, floor);
    R [3, 3] local-to-world rotation, p [3] centre, material name, mask instance id."""

    kind: str
    dims: tuple
    R: np.ndarray
    p: np.ndarray
    material: str
    inst: int

    @property
    def bound(self) -> float:
        d = self.dims
        if self.kind == "box":
            return float(np.linalg.norm(d))
        if self.kind == "sphere":
            return float(d[0])
        return float(np.hypot(d[0], d[-2] if self.kind == "cup" else d[1]))


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def frame_from_z(axis) -> np.ndarray:
    """A rotation [3, 3] whose third column is the unit vector along axis."""
    z = np.asarray(axis, dtype=float)
    z = z / np.linalg.norm(z)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


def part_prims(parts, x: float, y: float, z: float, yaw: float, inst: int) -> list[Prim]:
    """Primitives of an object's parts at one pose."""
    R = rot_z(yaw)
    out = []
    for p in parts:
        c = np.array([x, y, z]) + R @ np.array([p.dx, p.dy, 0.5 * (p.z0 + p.z1)])
        hz = 0.5 * (p.z1 - p.z0)
        if p.kind == "box":
            out.append(Prim("box", (p.dims[0], p.dims[1], hz), R, c, p.material, inst))
        elif p.kind == "cyl":
            out.append(Prim("cyl", (p.dims[0], hz), R, c, p.material, inst))
        elif p.kind == "ball":
            out.append(Prim("sphere", (p.dims[0],), R, c, p.material, inst))
        else:
            out.append(Prim("cup", (p.dims[0], p.dims[1], hz, p.dims[2]), R, c, p.material, inst))
    return out


def capsule_prims(a, b, r: float, material: str, inst: int) -> list[Prim]:
    """A capsule from a to b [3] with radius r: a cylinder and two end spheres."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    R = frame_from_z(b - a)
    half = 0.5 * float(np.linalg.norm(b - a))
    return [Prim("cyl", (r, half), R, 0.5 * (a + b), material, inst),
            Prim("sphere", (r,), np.eye(3), a, material, inst), Prim("sphere", (r,), np.eye(3), b, material, inst)]


# --- ray / primitive intersection, local frame: o (3 floats), d [N, 3] float32 -> t [N], n [N, 3] --------------
def _slab(o, d, half):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        t1 = (-half - o) * inv
        t2 = (half - o) * inv
    return np.minimum(t1, t2), np.maximum(t1, t2)


def hit_box(o, d, dims):
    """Box |x_i| <= h_i: entry = max of the slab entries, hit when entry <= min of the exits and entry > 0."""
    tn, tf = _slab(np.asarray(o, np.float32), d, np.asarray(dims, np.float32))
    ent, ext = tn.max(axis=1), tf.min(axis=1)
    hit = (ent <= ext) & (ent > 1e-4)
    axis = tn.argmax(axis=1)
    n = np.zeros_like(d)
    rows = np.arange(len(d))
    n[rows, axis] = -np.sign(d[rows, axis])
    return np.where(hit, ent, INF), n


def _cyl_roots(o, d, r):
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = o[0] * d[:, 0] + o[1] * d[:, 1]
    c = o[0] ** 2 + o[1] ** 2 - r * r
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        t0, t1 = (-b - sq) / a, (-b + sq) / a
    return t0, t1, disc >= 0


def hit_cyl(o, d, dims, cup=None):
    """Finite cylinder rho <= r, |z| <= hz (infinite cylinder and z-slab: entry = max entry, exit = min exit).

    cup = (r_in, floor): rays that enter through the top inside r_in continue into the cavity and hit its inner
    wall (far root of rho = r_in) or its floor at z = -hz + floor, whichever comes first."""
    r, hz = dims
    s0, s1, ok = _cyl_roots(o, d, r)
    with np.errstate(divide="ignore", invalid="ignore"):
        z0, z1 = (-hz - o[2]) / d[:, 2], (hz - o[2]) / d[:, 2]
    zn, zf = np.minimum(z0, z1), np.maximum(z0, z1)
    ent, ext = np.maximum(s0, zn), np.minimum(s1, zf)
    hit = ok & (ent <= ext) & (ent > 1e-4)
    side = s0 > zn
    p = o + ent[:, None] * d
    n = np.zeros_like(d)
    n[:, 0] = np.where(side, p[:, 0] / r, 0.0)
    n[:, 1] = np.where(side, p[:, 1] / r, 0.0)
    n[:, 2] = np.where(side, 0.0, -np.sign(d[:, 2]))
    t = np.where(hit, ent, INF)
    if cup is not None:
        r_in, floor = cup
        into = hit & ~side & (d[:, 2] < 0) & (p[:, 0] ** 2 + p[:, 1] ** 2 < r_in * r_in)
        if into.any():
            di = d[into]
            _, w1, _ = _cyl_roots(o, di, r_in)
            tf = (-hz + floor - o[2]) / di[:, 2]
            wall = w1 < tf
            ti = np.minimum(w1, tf)
            q = o + ti[:, None] * di
            ni = np.zeros_like(di)
            ni[:, 0] = np.where(wall, -q[:, 0] / r_in, 0.0)
            ni[:, 1] = np.where(wall, -q[:, 1] / r_in, 0.0)
            ni[:, 2] = np.where(wall, 0.0, 1.0)
            t[into], n[into] = ti, ni
    return t, n


def hit_sphere(o, d, dims):
    """Sphere |x| <= r: nearer root of |o + t d|^2 = r^2."""
    r = dims[0]
    a = (d * d).sum(axis=1)
    b = d @ np.asarray(o, np.float32)
    c = float(np.dot(o, o)) - r * r
    disc = b * b - a * c
    t = (-b - np.sqrt(np.maximum(disc, 0.0))) / a
    hit = (disc >= 0) & (t > 1e-4)
    n = (np.asarray(o, np.float32) + t[:, None] * d) / r
    return np.where(hit, t, INF), n


def intersect(prim: Prim, C: np.ndarray, d_world: np.ndarray):
    """t [N] (inf = miss) and the world normal [N, 3] of rays C + t d_world, d_world [N, 3] float32."""
    o = prim.R.T @ (C - prim.p)
    d = d_world @ prim.R.astype(np.float32)
    o = tuple(float(v) for v in o)
    if prim.kind == "box":
        t, n = hit_box(o, d, prim.dims)
    elif prim.kind == "cyl":
        t, n = hit_cyl(o, d, prim.dims)
    elif prim.kind == "sphere":
        t, n = hit_sphere(o, d, prim.dims)
    else:
        r, r_in, hz, floor = prim.dims
        t, n = hit_cyl(o, d, (r, hz), cup=(r_in, floor))
    return t, n @ prim.R.T.astype(np.float32)


# --- camera rays and screen bounds --------------------------------------------------------------------------
def camera_rays(cam: S.Camera) -> np.ndarray:
    """World ray directions [H, W, 3] float32 with unit camera-z component (t = depth)."""
    u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    dc = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u, dtype=float)], axis=-1)
    return (dc @ cam.R_wc.T).astype(np.float32)


def _local_box(prim: Prim) -> np.ndarray:
    """Half extents [3] of a local box that contains the primitive."""
    d = prim.dims
    if prim.kind == "box":
        return np.asarray(d, dtype=float)
    if prim.kind == "sphere":
        return np.full(3, d[0])
    r, hz = (d[0], d[2]) if prim.kind == "cup" else d
    return np.array([r, r, hz])


_CORNERS = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float)


def screen_rect(prim: Prim, cam: S.Camera) -> tuple[int, int, int, int] | None:
    """Pixel rectangle (v0, v1, u0, u1) containing the projection of the primitive's local bounding box.

    A convex solid inside the box projects inside the convex hull of the 8 projected corners (all in front of
    the camera), hence inside their bounding rectangle; with a corner behind the near plane the whole image."""
    corners = prim.p + (_CORNERS * (_local_box(prim) * 1.01 + 1e-3)) @ prim.R.T
    pc = (corners - cam.C) @ cam.R_wc
    if pc[:, 2].min() < 0.05:
        return 0, cam.height, 0, cam.width
    u = cam.cx + cam.fx * pc[:, 0] / pc[:, 2]
    v = cam.cy + cam.fy * pc[:, 1] / pc[:, 2]
    u0, u1 = max(int(np.floor(u.min())), 0), min(int(np.ceil(u.max())) + 1, cam.width)
    v0, v1 = max(int(np.floor(v.min())), 0), min(int(np.ceil(v.max())) + 1, cam.height)
    if u0 >= u1 or v0 >= v1:
        return None
    return v0, v1, u0, u1


# --- materials ------------------------------------------------------------------------------------------------
BASE_MATERIALS = {
    # name: (rgb 0..1, pattern, second rgb, noise amplitude)
    "floor": ((0.70, 0.70, 0.67), "tiles", (0.55, 0.56, 0.55), 0.04),
    "wall": ((0.86, 0.84, 0.78), "plain", None, 0.02),
    "wall2": ((0.80, 0.82, 0.80), "plain", None, 0.02),
    "counter": ((0.45, 0.30, 0.20), "wood", (0.36, 0.23, 0.15), 0.03),
    "worktop": ((0.30, 0.30, 0.32), "plain", None, 0.05),
    "window": ((0.70, 0.82, 0.92), "window", (0.95, 0.95, 0.95), 0.01),
    "cupboard": ((0.85, 0.82, 0.72), "plain", None, 0.02),
    "picture": ((0.30, 0.45, 0.60), "stripes", (0.85, 0.65, 0.30), 0.03),
    "fridge": ((0.90, 0.91, 0.92), "plain", None, 0.015),
    "fridge_in": ((0.80, 0.86, 0.90), "plain", None, 0.015),
    "shelf": ((0.75, 0.85, 0.90), "plain", None, 0.01),
    "handle": ((0.55, 0.56, 0.58), "plain", None, 0.02),
    "wood": ((0.62, 0.42, 0.24), "wood", (0.50, 0.32, 0.17), 0.03),
    "wood_leg": ((0.50, 0.33, 0.18), "plain", None, 0.03),
    "bottle": ((0.35, 0.60, 0.85), "band", (0.95, 0.95, 0.95), 0.03),
    "bottle_cap": ((0.15, 0.30, 0.75), "plain", None, 0.02),
    "bowl": ((0.92, 0.78, 0.30), "plain", None, 0.03),
    "apple": ((0.80, 0.12, 0.10), "apple", (0.55, 0.70, 0.15), 0.06),
    "stem": ((0.35, 0.22, 0.10), "plain", None, 0.02),
    "cracker": ((0.90, 0.55, 0.12), "band", (0.75, 0.10, 0.10), 0.04),
    "shirt": ((0.20, 0.45, 0.35), "stripes", (0.15, 0.35, 0.28), 0.03),
    "pants": ((0.18, 0.20, 0.30), "plain", None, 0.03),
    "skin": ((0.85, 0.64, 0.50), "plain", None, 0.03),
}
SHIRTS = ((0.20, 0.45, 0.35), (0.55, 0.15, 0.20), (0.25, 0.30, 0.60), (0.80, 0.75, 0.30), (0.45, 0.45, 0.48))
SKINS = ((0.85, 0.64, 0.50), (0.62, 0.44, 0.32), (0.92, 0.75, 0.62), (0.45, 0.30, 0.22))


def video_materials(rng: np.random.Generator) -> dict:
    """Per-video colours: every base colour jittered (+-8 % per channel), a random shirt and skin tone."""
    out = {}
    shirt = np.asarray(SHIRTS[int(rng.integers(len(SHIRTS)))])
    skin = np.asarray(SKINS[int(rng.integers(len(SKINS)))])
    for name, (rgb, pattern, rgb2, amp) in BASE_MATERIALS.items():
        base = {"shirt": shirt, "skin": skin}.get(name, np.asarray(rgb))
        jit = rng.uniform(0.92, 1.08, 3)
        second = None if rgb2 is None else np.clip((shirt * 0.75 if name == "shirt" else np.asarray(rgb2)) * jit, 0, 1)
        out[name] = (np.clip(base * jit, 0, 1).astype(np.float32), pattern, second, amp)
    return out


def _hash(q: np.ndarray) -> np.ndarray:
    """Deterministic pseudo-random values in [0, 1) [N] from integer cells q [N, 3]."""
    h = (q[:, 0] * 73856093) ^ (q[:, 1] * 19349663) ^ (q[:, 2] * 83492791)
    h = (h ^ (h >> 13)) * 1274126177
    return ((h ^ (h >> 16)) & 0xFFFF).astype(np.float32) / 65536.0


def albedo(material: tuple, local: np.ndarray, world: np.ndarray, prim: Prim) -> np.ndarray:
    """Surface colour [N, 3] from the material and the hit points (local [N, 3] in the primitive's frame)."""
    rgb, pattern, rgb2, amp = material
    n = len(local)
    mix = np.zeros(n, dtype=np.float32)
    if pattern == "tiles":
        g = np.mod(world[:, :2], 0.40)
        grout = (g < 0.012).any(axis=1)
        checker = (np.floor(world[:, 0] / 0.4) + np.floor(world[:, 1] / 0.4)) % 2
        mix = np.where(grout, 1.0, 0.35 * checker)
    elif pattern == "wood":
        mix = 0.5 + 0.5 * np.sin(local[:, 0] * 55.0 + 4.0 * np.sin(local[:, 1] * 9.0 + local[:, 2] * 5.0))
    elif pattern == "band":  # a label band around the middle of the part
        hz = prim.dims[-1] if prim.kind == "box" else prim.dims[1]
        zr = local[:, 2] / max(hz, 1e-6)
        mix = ((zr > -0.35) & (zr < 0.30)).astype(np.float32)
    elif pattern == "stripes":
        mix = (np.mod(local[:, 2] * 14.0, 1.0) < 0.5).astype(np.float32)
    elif pattern == "window":
        g = np.mod(local[:, 0] + 0.55, 0.55)
        mix = ((g < 0.03) | (np.abs(local[:, 2]) > 0.32)).astype(np.float32)
    elif pattern == "apple":  # greenish towards the top
        mix = np.clip(local[:, 2] / max(prim.dims[0], 1e-6), 0, 1) ** 2 * 0.6
    col = rgb[None, :] * (1 - mix[:, None]) + (rgb2[None, :] if rgb2 is not None else rgb[None, :]) * mix[:, None]
    cell = np.floor(local * 100.0).astype(np.int64)  # 1 cm cells: blotchy texture that moves with the object
    grain = (_hash(cell) - 0.5) * 2 * amp
    return np.clip(col * (1 + grain[:, None]), 0, 1)


# --- the renderer ---------------------------------------------------------------------------------------------
class Layer(NamedTuple):
    """A z-buffer: depth t [H, W] (inf = nothing), winning primitive index [H, W] (-1), normal [H, W, 3]."""

    t: np.ndarray
    idx: np.ndarray
    n: np.ndarray


def cast(prims: list[Prim], cam: S.Camera, rays: np.ndarray, depth: np.ndarray | None = None,
         normals: np.ndarray | None = None) -> tuple[Layer, list]:
    """Z-buffer the primitives over their screen rectangles, in front of an optional depth [H, W] (copied);
    normals [H, W, 3] is an optional buffer to reuse (only the pixels a primitive wins are written).
    Returns the layer and the rectangles used (None = off screen)."""
    H, W = cam.height, cam.width
    t0 = np.full((H, W), INF, np.float32) if depth is None else depth.copy()
    n0 = np.zeros((H, W, 3), np.float32) if normals is None else normals
    layer = Layer(t0, np.full((H, W), -1, np.int32), n0)
    used = []
    for i, prim in enumerate(prims):
        rect = screen_rect(prim, cam)
        used.append(rect)
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        d = rays[v0:v1, u0:u1].reshape(-1, 3)
        t, n = intersect(prim, cam.C, d)
        tb = layer.t[v0:v1, u0:u1]
        closer = (t < tb.reshape(-1)).reshape(tb.shape)
        if not closer.any():
            continue
        tb[closer] = t.reshape(tb.shape)[closer]
        layer.idx[v0:v1, u0:u1][closer] = i
        layer.n[v0:v1, u0:u1][closer] = n.reshape(*tb.shape, 3)[closer]
    return layer, used


class Lighting(NamedTuple):
    direction: np.ndarray  # unit vector towards the light [3]
    ambient: float
    diffuse: float


def video_lighting(rng: np.random.Generator) -> Lighting:
    L = np.array([-0.35, -0.6, 1.0]) + rng.uniform(-0.15, 0.15, 3)
    return Lighting((L / np.linalg.norm(L)).astype(np.float32), float(rng.uniform(0.38, 0.5)),
                    float(rng.uniform(0.5, 0.65)))


def shade(layer: Layer, prims: list[Prim], rects: list, materials: dict, light: Lighting, cam: S.Camera,
          rays: np.ndarray, rgb: np.ndarray, inst: np.ndarray, cosv: np.ndarray) -> None:
    """Write colour [H, W, 3], instance id [H, W] and |cos| of the viewing angle [H, W] where a primitive won.

    Lambert: colour = albedo (ambient + diffuse max(0, n . L)), plus a soft fill from the camera side."""
    for i, (prim, rect) in enumerate(zip(prims, rects, strict=True)):
        if rect is None:
            continue
        v0, v1, u0, u1 = rect
        win = layer.idx[v0:v1, u0:u1] == i
        if not win.any():
            continue
        d = rays[v0:v1, u0:u1][win]
        t = layer.t[v0:v1, u0:u1][win]
        n = layer.n[v0:v1, u0:u1][win]
        world = cam.C.astype(np.float32) + t[:, None] * d
        local = (world - prim.p.astype(np.float32)) @ prim.R.astype(np.float32)
        col = albedo(materials[prim.material], local, world, prim)
        dn = d / np.linalg.norm(d, axis=1, keepdims=True)
        c_view = np.abs((n * dn).sum(axis=1))
        lam = light.ambient + light.diffuse * np.maximum(n @ light.direction, 0.0) + 0.12 * c_view
        rgb[v0:v1, u0:u1][win] = np.clip(col * lam[:, None], 0, 1)
        inst[v0:v1, u0:u1][win] = prim.inst
        cosv[v0:v1, u0:u1][win] = c_view


# --- the sensor ---------------------------------------------------------------------------------------------
def depth_sigma(z) -> np.ndarray:
    """Kinect-like depth noise (m) [...]: sigma(z) = 1 mm + 1.5 mm z^2 (1.4 mm at 0.5 m, 1.45 cm at 3 m)."""
    return 0.001 + 0.0015 * np.asarray(z) ** 2


def sensor_depth(t: np.ndarray, cosv: np.ndarray, rng: np.random.Generator, scale: float = 1000.0,
                 noise: float = 1.0) -> np.ndarray:
    """Noisy uint16 depth [H, W] from exact depth t [H, W] (m): Gaussian noise (noise x depth_sigma; the same
    draws at every noise factor, so factors differ only in amplitude), dropped readings (0) out of
    range (0.4-5 m), at grazing angles (|cos| < 0.12), on the far side of depth edges (jump > 3 cm + 2 % z,
    p = 0.7: the Kinect's shadow band) and at random (0.2 %)."""
    z = t + rng.standard_normal(t.shape, dtype=np.float32) * (noise * depth_sigma(t)).astype(np.float32)
    bad = ~np.isfinite(t) | (t < 0.4) | (t > 5.0) | (cosv < 0.12)
    tt = np.where(np.isfinite(t), t, 10.0)
    thr = 0.03 + 0.02 * tt
    edge = np.zeros_like(bad)
    for axis in (0, 1):
        diff = np.diff(tt, axis=axis)
        sl_a = (slice(None, -1), slice(None)) if axis == 0 else (slice(None), slice(None, -1))
        sl_b = (slice(1, None), slice(None)) if axis == 0 else (slice(None), slice(1, None))
        edge[sl_b] |= diff > thr[sl_b]  # this pixel is farther than the previous one
        edge[sl_a] |= -diff > thr[sl_a]
    bad |= edge & (rng.random(t.shape, dtype=np.float32) < 0.7)
    bad |= rng.random(t.shape, dtype=np.float32) < 0.002
    out = np.clip(np.round(z * scale), 0, 65535).astype(np.uint16)
    out[bad] = 0
    return out
