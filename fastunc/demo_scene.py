"""The embedded demo scene: a procedural room rendered by exact ray casting into posed RGB-D frames.

The room is ``ROOM_SIZE`` metres (x, y on the floor, z up), with a checkered wooden floor, four
differently coloured walls carrying low-frequency patterns, a wainscot band and "posters", and a
pale ceiling.  A seeded layout places boxes (some yawed), spheres and vertical cylinders, each with
its own colours and pattern (smooth checker, stripes, bands), in the middle of the room and in its
corners.  Every texture is smooth at the scale of a pixel (edges are ``smoothstep`` ramps of a few
centimetres) and the shading is Lambertian under two fixed lights with no shadows, so appearance
is view-independent and a small hash-grid NeRF can fit it closely.

Rendering is exact analytic ray casting (vectorised numpy, float64): each pixel's colour averages
a regular grid of ``supersample x supersample`` sub-pixel rays (anti-aliasing), and its depth is the
exact z-depth of the ray through the pixel centre (:func:`fastunc.geometry.pixel_rays`
convention), stored as uint16 millimetres.

The cameras circle the room's centre on an ellipse (height and radius gently modulated), looking
inwards with a slowly swinging yaw and pitch.  The *train* trajectory is one loop of ``n_train``
poses; the *test* trajectory sits at the midpoints between training poses, 8 cm further out and 6 cm
lower, so held-out views are near (but never on) training views.

Output (the ``frames`` layout of :mod:`fastunc.scene`)::

    OUT/frames/frame-000000.color.png   uint8 RGB
    OUT/frames/frame-000000.depth.png   uint16 millimetres (0 = invalid; never occurs here)
    OUT/frames/frame-000000.pose.txt    4x4 camera-to-world, OpenCV axes, metres
    OUT/camera-intrinsics.txt           3x3 K (pixel centres at u + 0.5)
    OUT/split_train.txt, split_test.txt frame names (train frames first, then test)
    OUT/scene.json                      generator parameters (written last: marks completion)

The same seed and parameters give byte-identical files.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from .geometry import look_at, pixel_rays
from .progress import progress_bar

__all__ = [
    "DEMO_VERSION",
    "ROOM_SIZE",
    "DemoSceneConfig",
    "Primitive",
    "make_demo_room",
    "demo_trajectories",
    "demo_intrinsics",
    "render_view",
    "make_demo_scene",
    "default_demo_scene",
    "register_cli",
]

log = logging.getLogger(__name__)

DEMO_VERSION = 1  # bump when the generated images change; the cache folder name carries it
ROOM_SIZE = (5.0, 4.0, 2.6)  # metres: x, y (floor), z (height)
EPS = 1e-9
LIGHTS = (  # (position or direction, weight): a ceiling point light and a directional fill
    ("point", np.array([2.3, 1.8, 2.45]), 0.55),
    ("dir", np.array([0.45, -0.6, 0.66]) / np.linalg.norm([0.45, -0.6, 0.66]), 0.2),
)
AMBIENT = 0.3


@dataclass(frozen=True)
class DemoSceneConfig:
    """Parameters of :func:`make_demo_scene` (also written to ``scene.json``)."""

    seed: int = 0  # layout, colours and trajectory jitter
    width: int = 160  # image width in pixels
    height: int = 120  # image height in pixels
    n_train: int = 120  # poses on the training loop
    n_test: int = 40  # poses on the test loop
    supersample: int = 2  # colour rays per pixel along each axis (a regular sub-pixel grid)


@dataclass(frozen=True)
class Primitive:
    """One object of the room.

    ``kind``: ``"box"`` (``center`` = box centre, ``size`` = half-extents, ``yaw`` about z),
    ``"sphere"`` (``size[0]`` = radius) or ``"cylinder"`` (vertical; ``center`` = base centre,
    ``size`` = (radius, height); the bottom is open, objects stand on something).
    ``pattern`` in ``"checker"``, ``"stripes"``, ``"bands"``; ``freq`` in cycles per metre.
    """

    kind: str
    center: tuple[float, float, float]
    size: tuple[float, ...]
    color: tuple[float, float, float]
    color2: tuple[float, float, float]
    pattern: str
    freq: float
    yaw: float = 0.0


# ----------------------------------------------------------------------------------------------
# the room


def _hsv(h: float, s: float, v: float) -> tuple[float, float, float]:
    """HSV in [0, 1] -> linear RGB tuple."""
    i, f = int(h * 6) % 6, h * 6 - int(h * 6)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    return [(v, t, p), (q, v, p), (p, v, t), (p, q, v), (t, p, v), (v, p, q)][i]


def make_demo_room(seed: int = 0) -> dict:
    """The room's seeded content: ``{"objects": [Primitive], "walls": [...], "posters": [...]}``.

    Walls: per wall (x=0, x=Lx, y=0, y=Ly) a base colour and three low-frequency sine terms.
    Posters: (wall index, centre along the wall, centre height, half-width, half-height, colours,
    frequency).  Objects are kept 0.35 m clear of the camera ellipse.
    """
    rng = np.random.default_rng(seed)
    Lx, Ly, _ = ROOM_SIZE
    cx, cy = Lx / 2, Ly / 2
    hues = rng.permutation(12) / 12.0

    def colours(k):
        h = hues[k % 12] + rng.uniform(-0.03, 0.03)
        return _hsv(h % 1.0, rng.uniform(0.45, 0.8), rng.uniform(0.65, 0.9)), \
            _hsv((h + 0.5) % 1.0, rng.uniform(0.2, 0.5), rng.uniform(0.3, 0.55))

    objects = []
    j = lambda s: rng.uniform(-s, s)  # noqa: E731  (jitter)
    # centre: a table-like block with things on it, and a few objects around it
    tw, td, th = 0.55 + j(0.05), 0.38 + j(0.04), 0.36 + j(0.03)
    c1, c2 = colours(0)
    objects.append(Primitive("box", (cx + j(0.1), cy + j(0.1), th), (tw, td, th), c1, c2, "checker",
                             2.0, yaw=j(0.3)))
    top = 2 * th
    c1, c2 = colours(1)
    objects.append(Primitive("sphere", (cx - 0.2 + j(0.05), cy + j(0.05), top + 0.2), (0.2,), c1, c2,
                             "stripes", 3.0))
    c1, c2 = colours(2)
    objects.append(Primitive("cylinder", (cx + 0.3 + j(0.05), cy + 0.05 + j(0.05), top), (0.1, 0.45),
                             c1, c2, "bands", 5.0))
    c1, c2 = colours(3)
    objects.append(Primitive("box", (cx + 0.15, cy - 0.2, top + 0.09), (0.12, 0.1, 0.09), c1, c2,
                             "stripes", 6.0, yaw=j(0.8)))
    # corners: tall and bulky things that give the background structure
    corners = [(0.45, 0.45), (Lx - 0.45, 0.45), (Lx - 0.45, Ly - 0.45), (0.45, Ly - 0.45)]
    kinds = ["cylinder", "box", "sphere", "box"]
    for k, ((x, y), kind) in enumerate(zip(corners, kinds)):
        c1, c2 = colours(4 + k)
        x, y = x + j(0.08), y + j(0.08)
        if kind == "cylinder":
            objects.append(Primitive("cylinder", (x, y, 0.0), (0.3, 1.3 + j(0.2)), c1, c2, "bands", 2.5))
        elif kind == "sphere":
            r = 0.38 + j(0.05)
            objects.append(Primitive("sphere", (x, y, r), (r,), c1, c2, "stripes", 2.0))
        else:
            h = 0.5 + rng.uniform(0.0, 0.5)
            objects.append(Primitive("box", (x, y, h), (0.3, 0.25 + j(0.05), h), c1, c2,
                                     "checker", 2.5, yaw=j(0.4)))
    # mid-wall items on the long walls
    for k, y in enumerate((0.35, Ly - 0.35)):
        c1, c2 = colours(8 + k)
        objects.append(Primitive("box", (cx + j(0.5), y, 0.25), (0.4, 0.2, 0.25), c1, c2, "stripes", 3.0))

    walls = []
    for k in range(4):
        base = _hsv((hues[k] + 0.08) % 1.0, rng.uniform(0.15, 0.35), rng.uniform(0.6, 0.8))
        waves = [(rng.uniform(0.3, 1.2), rng.uniform(0.3, 1.2), rng.uniform(0, 2 * np.pi),
                  rng.uniform(-0.12, 0.12, 3)) for _ in range(3)]
        walls.append((base, waves))
    posters = []
    for k in range(4):
        length = Lx if k >= 2 else Ly
        for s in (0.3, 0.7):
            c1, c2 = colours(rng.integers(12))
            posters.append((k, s * length + j(0.2), 1.55 + j(0.15), rng.uniform(0.25, 0.4),
                            rng.uniform(0.2, 0.3), c1, c2, rng.uniform(3.0, 6.0)))
    return {"objects": objects, "walls": walls, "posters": posters}


def _smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _window(x: np.ndarray, half: float, edge: float = 0.015) -> np.ndarray:
    """1 on ``|x| < half``, 0 outside, with ``smoothstep`` ramps ``2 * edge`` wide."""
    return _smoothstep(-half - edge, -half + edge, x) * (1 - _smoothstep(half - edge, half + edge, x))


def _mix(c1, c2, w: np.ndarray) -> np.ndarray:
    """Blend colours per point: ``c1 (1 - w) + c2 w`` -> [N, 3]."""
    return np.asarray(c1)[None] * (1 - w[:, None]) + np.asarray(c2)[None] * w[:, None]


def _checker(a: np.ndarray, b: np.ndarray, period: float) -> np.ndarray:
    """Smooth checker weight in [0, 1] over two surface coordinates (metres)."""
    return _smoothstep(-0.2, 0.2, np.sin(np.pi * a / period) * np.sin(np.pi * b / period))


# ----------------------------------------------------------------------------------------------
# ray casting


def _to_local(v: np.ndarray, yaw: float) -> np.ndarray:
    """World vectors [N, 3] into a frame yawed by ``yaw`` about z (``R_z(yaw)^T v``), without BLAS."""
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1], v[:, 2]], 1)


def _bounding_sphere(p: Primitive) -> tuple[np.ndarray, float]:
    c = np.asarray(p.center, dtype=np.float64)
    if p.kind == "box":
        return c, float(np.linalg.norm(p.size))
    if p.kind == "sphere":
        return c, float(p.size[0])
    r, h = p.size
    return c + [0.0, 0.0, h / 2], float(np.hypot(r, h / 2))


def _safe_div(a, b):
    b = np.where(np.abs(b) < EPS, np.where(b < 0, -EPS, EPS), b)
    return a / b


def _hit_box(o, d, p: Primitive):
    """t [N] (inf on a miss) and local coordinates helper for a yawed box seen from outside."""
    ol, dl = _to_local(o - np.asarray(p.center), p.yaw), _to_local(d, p.yaw)
    h = np.asarray(p.size)
    t1, t2 = _safe_div(-h - ol, dl), _safe_div(h - ol, dl)
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    return np.where((tmax >= tmin) & (tmin > 1e-6), tmin, np.inf)


def _hit_sphere(o, d, p: Primitive):
    oc = o - np.asarray(p.center)
    b = np.einsum("ij,ij->i", d, oc)
    disc = b * b - (np.einsum("ij,ij->i", oc, oc) - p.size[0] ** 2)
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return np.where((disc >= 0) & (t > 1e-6), t, np.inf)


def _hit_cylinder(o, d, p: Primitive):
    r, h = p.size
    oc = o - np.asarray(p.center)
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = d[:, 0] * oc[:, 0] + d[:, 1] * oc[:, 1]
    c = oc[:, 0] ** 2 + oc[:, 1] ** 2 - r * r
    disc = b * b - a * c
    t_side = _safe_div(-b - np.sqrt(np.maximum(disc, 0.0)), a)
    z = oc[:, 2] + t_side * d[:, 2]
    t_side = np.where((disc >= 0) & (a > EPS) & (t_side > 1e-6) & (z >= 0) & (z <= h), t_side, np.inf)
    t_cap = _safe_div(h - oc[:, 2], d[:, 2])
    xy = oc[:, :2] + t_cap[:, None] * d[:, :2]
    t_cap = np.where((t_cap > 1e-6) & ((xy ** 2).sum(1) <= r * r), t_cap, np.inf)
    return np.minimum(t_side, t_cap)


_HITS = {"box": _hit_box, "sphere": _hit_sphere, "cylinder": _hit_cylinder}


def _hit_room(o, d):
    """Exit distance from inside the room box, and the face id (0..5: -x,+x,-y,+y,floor,ceiling)."""
    hi = np.asarray(ROOM_SIZE)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_axis = np.where(d > 0, (hi - o) / d, np.where(d < 0, -o / d, np.inf))
    axis = np.argmin(t_axis, axis=1)
    t = t_axis[np.arange(len(d)), axis]
    face = 2 * axis + (d[np.arange(len(d)), axis] > 0)
    # face ids: 0 x=0, 1 x=Lx, 2 y=0, 3 y=Ly, 4 floor z=0, 5 ceiling z=Lz
    return t, face


def _shade_object(p: Primitive, x: np.ndarray, d: np.ndarray):
    """Albedo [n, 3] and unit normal [n, 3] of object ``p`` at world points ``x``."""
    c = np.asarray(p.center)
    if p.kind == "box":
        xl = _to_local(x - c, p.yaw)
        h = np.asarray(p.size)
        axis = np.argmax(np.abs(xl) / h, axis=1)
        nl = np.zeros_like(xl)
        nl[np.arange(len(x)), axis] = np.sign(xl[np.arange(len(x)), axis])
        n = _to_local(nl, -p.yaw)
        # two in-face coordinates: the other two axes, in order
        a = np.where(axis == 0, xl[:, 1], xl[:, 0])
        b = np.where(axis == 2, xl[:, 1], xl[:, 2])
        period = 1.0 / p.freq
        w = _checker(a + 0.013, b + 0.017, period) if p.pattern == "checker" else \
            _smoothstep(-0.3, 0.3, np.sin(2 * np.pi * p.freq * (a + 0.5 * b)))
    elif p.kind == "sphere":
        v = x - c
        n = v / p.size[0]
        lon, lat = np.arctan2(n[:, 1], n[:, 0]), np.arcsin(np.clip(n[:, 2], -1, 1))
        w = _smoothstep(-0.35, 0.35, np.sin(4 * lon + 2 * lat) * np.cos(3 * lat))
    else:
        r, hgt = p.size
        v = x - c
        on_cap = v[:, 2] > hgt - 1e-6
        n = np.where(on_cap[:, None], np.array([0.0, 0.0, 1.0]),
                     np.stack([v[:, 0] / r, v[:, 1] / r, np.zeros(len(v))], 1))
        ang = np.arctan2(v[:, 1], v[:, 0])
        w = _smoothstep(-0.3, 0.3, np.sin(2 * np.pi * p.freq * v[:, 2]) + 0.6 * np.sin(3 * ang))
        w = np.where(on_cap, _smoothstep(-0.3, 0.3, np.sin(2 * np.pi * 4 * np.hypot(v[:, 0], v[:, 1]))), w)
    return _mix(p.color, p.color2, w), n


def _shade_room(room: dict, x: np.ndarray, face: np.ndarray):
    """Albedo [n, 3] and inward normal [n, 3] of the room's faces at points ``x``."""
    Lx, Ly, Lz = ROOM_SIZE
    normals = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1]], float)
    n = normals[face]
    alb = np.zeros((len(x), 3))
    # floor: wooden checker with grain
    m = face == 4
    if m.any():
        xf, yf = x[m, 0], x[m, 1]
        w = _checker(xf, yf, 0.5)
        grain = 0.06 * np.sin(2 * np.pi * (3.0 * yf + 0.4 * np.sin(2.0 * xf)))
        alb[m] = _mix((0.55, 0.38, 0.22), (0.78, 0.62, 0.42), w) * (1 + grain[:, None])
    # ceiling: pale with a soft radial gradient
    m = face == 5
    if m.any():
        rr = np.hypot(x[m, 0] - Lx / 2, x[m, 1] - Ly / 2)
        alb[m] = (np.array([0.88, 0.88, 0.85]) * (1.0 - 0.12 * _smoothstep(0.0, 3.0, rr))[:, None])
    # walls: base colour, low-frequency waves, a wainscot band, posters
    for k, (base, waves) in enumerate(room["walls"]):
        m = face == k
        if not m.any():
            continue
        s = x[m, 1] if k < 2 else x[m, 0]  # coordinate along the wall
        z = x[m, 2]
        col = np.tile(np.asarray(base), (len(s), 1))
        for fs, fz, ph, amp in waves:
            col += np.sin(2 * np.pi * (fs * s + fz * z) + ph)[:, None] * amp[None]
        band = _smoothstep(0.85, 0.88, z) * (1 - _smoothstep(1.0, 1.03, z))
        col = col * (1 - 0.45 * band[:, None])
        wains = (1 - _smoothstep(0.85, 0.88, z))[:, None]  # darker panelling below 0.85 m
        lower = np.asarray(base)[None] * 0.7 + 0.05 * np.sin(2 * np.pi * 4 * s)[:, None]
        col = col * (1 - wains) + lower * wains
        for wk, ps, pz, hw, hh, c1, c2, fr in room["posters"]:
            if wk != k:
                continue
            inside = _window(s - ps, hw) * _window(z - pz, hh)
            rad = np.hypot(s - ps, z - pz)
            pw = _smoothstep(-0.4, 0.4, np.sin(2 * np.pi * fr * rad) + np.sin(2 * np.pi * fr * 0.5 * (s - ps)))
            pc = _mix(c1, c2, pw)
            col = col * (1 - inside[:, None]) + pc * inside[:, None]
        alb[m] = col
    return np.clip(alb, 0.0, 1.0), n


def _lambert(x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """View-independent Lambertian shading factor [n] at points ``x`` with normals ``n``."""
    s = np.full(len(x), AMBIENT)
    for kind, v, wgt in LIGHTS:
        if kind == "point":
            L = v[None] - x
            dist = np.linalg.norm(L, axis=1)
            s += wgt * np.clip(np.einsum("ij,ij->i", n, L) / dist, 0, 1) * (4.0 / (3.0 + dist ** 2))
        else:
            s += wgt * np.clip(n @ v, 0, 1)
    return s


def cast_rays(room: dict, o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Colour (linear, [N, 3] in [0, 1]) and distance ``t`` [N] along unit rays ``o + t d``."""
    t, face = _hit_room(o, d)
    who = np.full(len(d), -1)
    for i, p in enumerate(room["objects"]):
        # cull with the bounding sphere first: most rays miss most objects
        c, r = _bounding_sphere(p)
        oc = o - c
        b = np.einsum("ij,ij->i", d, oc)
        disc = b * b - (np.einsum("ij,ij->i", oc, oc) - r * r)
        cand = np.flatnonzero((disc >= 0) & (-b + np.sqrt(np.maximum(disc, 0.0)) > 0))
        if len(cand) == 0:
            continue
        ti = _HITS[p.kind](o[cand], d[cand], p)
        closer = ti < t[cand]
        t[cand[closer]] = ti[closer]
        who[cand[closer]] = i
    x = o + t[:, None] * d
    rgb = np.zeros((len(d), 3))
    n = np.zeros((len(d), 3))
    m = who < 0
    rgb[m], n[m] = _shade_room(room, x[m], face[m])
    for i, p in enumerate(room["objects"]):
        m = who == i
        if m.any():
            rgb[m], n[m] = _shade_object(p, x[m], d[m])
    return np.clip(rgb * _lambert(x, n)[:, None], 0.0, 1.0), t


def render_view(room: dict, K, c2w, H: int, W: int, supersample: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Render one view of the room.

    Returns:
        rgb: [H, W, 3] uint8 (sRGB-encoded mean of ``supersample**2`` sub-pixel rays).
        depth: [H, W] float32 exact z-depth (metres) of the ray through each pixel centre.
    """
    if int(supersample) != supersample or supersample < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    o, d, dz = pixel_rays(K, c2w, H, W)
    col, t = cast_rays(room, o.astype(np.float64), d.astype(np.float64))
    depth = (t * dz).reshape(H, W).astype(np.float32)
    S = int(supersample)
    if S > 1:
        Ks = np.array(K, dtype=np.float64)
        Ks[:2] *= S  # an S-times finer grid whose pixel centres are the sub-pixel sample points
        os_, ds, _ = pixel_rays(Ks, c2w, H * S, W * S)
        col, _ = cast_rays(room, os_.astype(np.float64), ds.astype(np.float64))
    col = col.reshape(H, S, W, S, 3).mean(axis=(1, 3))
    rgb = np.round(255.0 * col ** (1 / 2.2)).astype(np.uint8)
    return rgb, depth


# ----------------------------------------------------------------------------------------------
# trajectories and the scene on disk


def demo_intrinsics(width: int, height: int) -> np.ndarray:
    """Pinhole K of the demo camera: square pixels, ~58 deg horizontal field of view, centred."""
    f = 0.9 * width
    return np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])


def _loop_pose(theta: float, out: float, down: float, rng) -> np.ndarray:
    Lx, Ly, _ = ROOM_SIZE
    cx, cy = Lx / 2, Ly / 2
    rad = 1.0 + 0.08 * np.sin(2 * theta + 0.5) + out / 1.5
    eye = np.array([cx + 1.5 * rad * np.cos(theta), cy + 1.1 * rad * np.sin(theta),
                    1.4 + 0.18 * np.sin(3 * theta) - down])
    swing = 0.55 * np.sin(2 * theta + 1.0) + rng.uniform(-0.03, 0.03)
    ang = theta + np.pi + swing
    target = np.array([cx + 0.9 * np.cos(ang), cy + 0.7 * np.sin(ang), 0.75 + 0.25 * np.sin(5 * theta)])
    return look_at(eye, target, up=(0.0, 0.0, 1.0))


def demo_trajectories(n_train: int, n_test: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(train c2w [n_train, 4, 4], test c2w [n_test, 4, 4])`` — OpenCV axes, metres.

    Train: one loop around the room centre.  Test: poses at loop angles half-way between training
    poses (for ``n_test <= n_train``: evenly spread over the loop), 8 cm further out, 6 cm lower.
    """
    rng = np.random.default_rng([seed, 1])
    train = np.stack([_loop_pose(2 * np.pi * k / n_train, 0.0, 0.0, rng) for k in range(n_train)])
    step = n_train / max(n_test, 1)
    test = np.stack([_loop_pose(2 * np.pi * (np.floor(k * step) + 0.5) / n_train, 0.08, 0.06, rng)
                     for k in range(n_test)]) if n_test else np.zeros((0, 4, 4))
    return train, test


def _matrix_text(M: np.ndarray) -> str:
    """A matrix as text, one row a line, exact (shortest round-trip) floats."""
    return "\n".join(" ".join(repr(float(v)) for v in row) for row in M) + "\n"


def _write_demo(out: Path, cfg: DemoSceneConfig) -> None:
    """Render and write all frames of the demo scene into ``out`` (an empty folder)."""
    room = make_demo_room(cfg.seed)
    K = demo_intrinsics(cfg.width, cfg.height)
    train, test = demo_trajectories(cfg.n_train, cfg.n_test, cfg.seed)
    fdir = out / "frames"
    fdir.mkdir(parents=True, exist_ok=True)
    names = [f"frame-{i:06d}" for i in range(len(train) + len(test))]
    poses = np.concatenate([train, test])

    def write_frame(i: int) -> None:
        name, c2w = names[i], poses[i]
        rgb, depth = render_view(room, K, c2w, cfg.height, cfg.width, cfg.supersample)
        mm = np.round(depth * 1000.0)
        if mm.min() < 1 or mm.max() > 65534:
            raise RuntimeError(f"demo scene depth out of uint16 range in {name}: {mm.min()}..{mm.max()} mm")
        for suffix, img in ((".color.png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)), (".depth.png", mm.astype(np.uint16))):
            if not cv2.imwrite(str(fdir / f"{name}{suffix}"), img):
                raise OSError(f"could not write {fdir / f'{name}{suffix}'}")
        (fdir / f"{name}.pose.txt").write_text(_matrix_text(c2w))

    with ThreadPoolExecutor(max(1, min(2, os.cpu_count() or 1))) as pool:  # numpy releases the GIL
        list(progress_bar(pool.map(write_frame, range(len(names))), total=len(names), desc="demo scene",
                          unit="frame", leave=False, disable=None))
    (out / "camera-intrinsics.txt").write_text(_matrix_text(K))
    (out / "split_train.txt").write_text("\n".join(names[: len(train)]) + "\n")
    (out / "split_test.txt").write_text("\n".join(names[len(train):]) + "\n")


def make_demo_scene(out_dir, *, seed: int = 0, width: int = 160, height: int = 120, n_train: int = 120,
                    n_test: int = 40, supersample: int = 2) -> Path:
    """Render the demo scene into ``out_dir`` (frames layout, see the module docstring).

    The folder is created; it must be empty, absent, or an earlier demo scene (which is replaced).
    Files are rendered into a temporary sibling folder and moved into place at the end, so an
    interrupted run leaves no half-written scene.

    Returns:
        ``Path(out_dir)``.
    """
    cfg = DemoSceneConfig(seed, width, height, n_train, n_test, supersample)
    if width < 8 or height < 8 or n_train < 1 or n_test < 0:
        raise ValueError(f"make_demo_scene: bad size or frame counts: {cfg}")
    out = Path(out_dir)
    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "scene.json").is_file())):
        raise ValueError(f"make_demo_scene: {out} exists and is not empty or an earlier demo scene")
    out.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_demo(tmp, cfg)
        meta = {"generator": "fastunc.demo_scene", "version": DEMO_VERSION, **asdict(cfg)}
        (tmp / "scene.json").write_text(json.dumps(meta, indent=1) + "\n")
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    log.info("demo scene: %d frames %dx%d written to %s in %.1f s", n_train + n_test, width, height, out,
             time.perf_counter() - t0)
    return out


def cache_dir() -> Path:
    """``$FASTUNC_CACHE`` or ``~/.cache/fastunc``."""
    return Path(os.environ.get("FASTUNC_CACHE") or Path.home() / ".cache" / "fastunc")


def default_demo_scene() -> Path:
    """The default demo scene (seed 0, default size), generated once into the cache and reused.

    Safe against concurrent first calls: each renders into its own temporary folder and the first
    to finish is kept.
    """
    out = cache_dir() / f"demo-scene-v{DEMO_VERSION}"
    if (out / "scene.json").is_file():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".demo-build.", dir=out.parent)) / "scene"
    try:
        make_demo_scene(tmp)
        try:
            os.replace(tmp, out)
        except OSError:  # someone else finished first (their folder is non-empty)
            if not (out / "scene.json").is_file():
                raise
    finally:
        shutil.rmtree(tmp.parent, ignore_errors=True)
    return out


def run_demo_scene(out_dir, cfg: DemoSceneConfig) -> Path:
    """CLI body of ``fastunc demo-scene``: :func:`make_demo_scene` with a config."""
    return make_demo_scene(out_dir, **asdict(cfg))


def register_cli(subparsers) -> None:
    """Register ``fastunc demo-scene OUT``."""
    d = DemoSceneConfig()
    p = subparsers.add_parser("demo-scene", help="write the procedural demo RGB-D scene (frames layout)",
                              description="Render the procedural demo room into OUT (frames layout with "
                              "train/test splits). Deterministic for a given seed.")
    p.add_argument("out", type=Path, help="output folder (absent, empty, or an earlier demo scene)")
    p.add_argument("--seed", type=int, default=d.seed, help="layout/colour seed (default %(default)s)")
    p.add_argument("--width", type=int, default=d.width, help="image width (default %(default)s)")
    p.add_argument("--height", type=int, default=d.height, help="image height (default %(default)s)")
    p.add_argument("--n-train", type=int, default=d.n_train, help="training poses (default %(default)s)")
    p.add_argument("--n-test", type=int, default=d.n_test, help="test poses (default %(default)s)")
    p.add_argument("--supersample", type=int, default=d.supersample,
                   help="colour rays per pixel per axis (default %(default)s)")
    p.set_defaults(func=_cli_demo_scene)


def _cli_demo_scene(args) -> int:
    cfg = DemoSceneConfig(args.seed, args.width, args.height, args.n_train, args.n_test, args.supersample)
    out = run_demo_scene(args.out, cfg)
    print(out)  # the command's result, for scripts
    return 0
