"""``fastunc candidates RUN``: candidate camera poses for rendering synthetic views (paper Sec. III-C).

The paper augments the SCR training set with views rendered by U-NeRF from poses the real camera
never took.  A candidate pose is proposed in one of two ways (the share is ``free_fraction``):

``jitter``
    a random training pose, its camera centre moved by a vector uniform in a ball of radius
    ``jitter_translation`` (m) and its rotation composed, in the camera frame, with a rotation of
    uniform random axis and angle uniform in ``[0, jitter_rotation_deg]``:
    ``R' = R_train @ Exp(angle * axis)``, ``t' = t_train + offset``.
``free``
    a position uniform in a ball of radius ``free_radius`` around a random training camera centre
    (so in the observed free space, not behind walls), looking at the centre of a random occupied
    cell of the occupancy grid between ``view_min`` and ``view_max`` metres away, with the image's
    up direction the scene's up (estimated as the mean of the training cameras' ``-y`` axes;
    OpenCV cameras have y pointing down in the image).

A proposal is rejected (the reason is counted) when

* its camera centre lies outside the run's AABB shrunk by ``bounds_margin`` (``out_of_bounds``);
* its centre is within ``clearance`` metres of an occupied cell, i.e. inside geometry
  (``inside_geometry``; the grid is dilated by ``ceil(clearance / cell)`` cells);
* fewer than ``min_hit_fraction`` of a ``probe_w x probe_h`` grid of probe rays spanning the image
  (the training intrinsics) hit an occupied cell within ``max_depth`` (``looks_at_nothing``);
* the median z-depth of the probe rays' first hits is under ``min_depth`` (``too_close``: the
  camera faces a surface from centimetres away).

Probe rays are marched through the run's own occupancy grid (:func:`fastunc.kernels.march_rays`,
one sample per ray at the first occupied cell), so "looking at something" means exactly what the
renderer will see.  All randomness comes from one ``numpy.random.default_rng(seed)``: the same run,
config and seed give the same poses.  Poses are camera-to-world 4x4, OpenCV camera axes
(x right, y down, z forward), metres; they are written in the ``poses.txt`` format of
:mod:`fastunc.poses` with names ``cand-000000``, ... and a ``<out>.json`` sidecar saying where each
pose came from and how many proposals were rejected, and why.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from .geometry import check_intrinsics, check_pose, look_at, pixel_rays, quat_to_rotmat, scale_intrinsics, scene_up
from .io import atomic_write_json
from .kernels import OccupancyGrid, march_rays
from .poses import write_poses

log = logging.getLogger(__name__)

__all__ = ["CandidateConfig", "CandidateSet", "make_candidates", "run_candidates", "reject_reasons", "in_bounds",
           "REJECT_REASONS"]

REJECT_REASONS = ("out_of_bounds", "inside_geometry", "looks_at_nothing", "too_close")


@dataclass
class CandidateConfig:
    """How candidate poses are proposed and filtered (module docstring)."""

    n: int = 100  # poses to return
    seed: int = 0  # seeds the one random generator
    free_fraction: float = 0.3  # share of proposals placed in free space (0 = jitter only, 1 = free only)
    jitter_translation: float = 0.25  # radius (m) of the ball the jittered camera centre is moved within
    jitter_rotation_deg: float = 15.0  # largest angle (deg) of the jitter rotation
    free_radius: float = 1.0  # free-space positions lie within this distance (m) of a training camera
    view_min: float = 0.5  # free-space cameras look at an occupied cell at least this far (m) ...
    view_max: float = 3.0  # ... and at most this far (m)
    bounds_margin: float = 0.1  # the camera centre must lie this far (m) inside the run's AABB
    clearance: float = 0.1  # ... and at least this far (m) from occupied cells
    probe_w: int = 8  # probe rays per image row ...
    probe_h: int = 6  # ... and per column (spanning the image, training intrinsics)
    min_hit_fraction: float = 0.7  # share of probe rays that must hit geometry
    min_depth: float = 0.3  # median first-hit z-depth (m) must be at least this
    max_depth: float = 8.0  # probe rays look this far (m)
    max_proposals_factor: int = 50  # give up after n * this many proposals

    def validate(self) -> "CandidateConfig":
        if self.n < 1:
            raise ValueError(f"n must be >= 1, got {self.n}")
        if not 0.0 <= self.free_fraction <= 1.0:
            raise ValueError(f"free_fraction must be in [0, 1], got {self.free_fraction}")
        if not 0.0 <= self.min_hit_fraction <= 1.0:
            raise ValueError(f"min_hit_fraction must be in [0, 1], got {self.min_hit_fraction}")
        for name in ("jitter_translation", "jitter_rotation_deg", "free_radius", "bounds_margin", "clearance",
                     "min_depth"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not 0 < self.view_min < self.view_max:
            raise ValueError(f"need 0 < view_min < view_max, got {self.view_min}, {self.view_max}")
        if self.max_depth <= self.min_depth:
            raise ValueError(f"max_depth must exceed min_depth, got {self.max_depth} <= {self.min_depth}")
        for name in ("probe_w", "probe_h", "max_proposals_factor"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        return self


@dataclass
class CandidateSet:
    """Accepted candidate poses and the bookkeeping of how they were found."""

    c2w: np.ndarray  # [N, 4, 4] float64 camera-to-world, OpenCV axes, metres
    names: list[str]  # N names, "cand-000000", ...
    sources: list[str]  # N origins: "jitter:<training frame>" or "free"
    proposals: int  # proposals drawn
    rejected: dict[str, int]  # reason -> count (REJECT_REASONS)

    def summary(self) -> dict:
        return {"n": len(self.names), "proposals": self.proposals, "rejected": dict(self.rejected),
                "poses": [{"name": n, "source": s} for n, s in zip(self.names, self.sources)]}


def in_bounds(centres: np.ndarray, aabb, margin: float = 0.0) -> np.ndarray:
    """[N] bool: camera centres [N, 3] (world, m) inside ``aabb`` [6] (min xyz, max xyz) shrunk by ``margin``."""
    aabb = np.asarray(aabb, dtype=np.float64).reshape(6)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    return np.all((c >= aabb[:3] + margin) & (c <= aabb[3:] - margin), axis=1)


def _random_unit(rng: np.random.Generator, n: int) -> np.ndarray:
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _random_in_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    return _random_unit(rng, n) * (radius * rng.random(n) ** (1.0 / 3.0))[:, None]


def _axis_angle_rotmat(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """[N, 3, 3] rotations by ``angle`` [N] (rad) about unit ``axis`` [N, 3] (via TUM-order quaternions)."""
    q = np.concatenate([axis * np.sin(angle / 2)[:, None], np.cos(angle / 2)[:, None]], axis=1)
    return quat_to_rotmat(q)


class _Checker:
    """Rejection tests of proposals against an occupancy grid (module docstring)."""

    def __init__(self, grid: OccupancyGrid, K: np.ndarray, hw: tuple[int, int], cfg: CandidateConfig,
                 backend: str):
        self.grid, self.cfg, self.backend = grid, cfg, backend
        self.aabb = grid.aabb.double().numpy()
        cell = float(grid.cell_size.min())
        self.cell = cell
        k = int(math.ceil(cfg.clearance / cell)) if cfg.clearance > 0 else 0
        self.blocked = grid.dilate(grid.occupied.bool(), k)
        H, W = hw
        self.K_probe = scale_intrinsics(K, cfg.probe_w / W)
        self.K_probe[1, :] = scale_intrinsics(K, cfg.probe_h / H)[1, :]
        self.probe_hw = (cfg.probe_h, cfg.probe_w)

    def reasons(self, c2w: np.ndarray) -> list[str | None]:
        """Per pose [N, 4, 4]: None if accepted, else the first failing reason."""
        cfg = self.cfg
        centres = c2w[:, :3, 3]
        out: list[str | None] = [None] * len(c2w)
        ok_bounds = in_bounds(centres, self.aabb, cfg.bounds_margin)
        cells = self.grid.cell_index(torch.from_numpy(centres.astype(np.float32)))
        inside = self.blocked[cells].numpy()
        ph, pw = self.probe_hw
        todo = [i for i in range(len(c2w)) if ok_bounds[i] and not inside[i]]
        for i in range(len(c2w)):
            if not ok_bounds[i]:
                out[i] = "out_of_bounds"
            elif inside[i]:
                out[i] = "inside_geometry"
        if not todo:
            return out
        rays = [pixel_rays(self.K_probe, c2w[i], ph, pw) for i in todo]
        o = torch.from_numpy(np.concatenate([r[0] for r in rays]))
        d = torch.from_numpy(np.concatenate([r[1] for r in rays]))
        dz = np.concatenate([r[2] for r in rays]).reshape(len(todo), -1)
        s = march_rays(o.contiguous(), d.contiguous(), self.grid, near=0.0, far=cfg.max_depth / float(dz.min()),
                       step=self.cell, max_samples=1, backend=self.backend)
        count = s.packed_info[:, 1].numpy().reshape(len(todo), -1)
        t_first = np.zeros(count.size, dtype=np.float64)
        hit = count.reshape(-1) > 0
        t_first[hit] = s.t.numpy()
        z = (t_first * dz.reshape(-1)).reshape(len(todo), -1)
        hits = (count > 0) & (z <= cfg.max_depth)
        for j, i in enumerate(todo):
            if hits[j].mean() < cfg.min_hit_fraction:
                out[i] = "looks_at_nothing"
            elif float(np.median(z[j][hits[j]])) < cfg.min_depth:
                out[i] = "too_close"
        return out


def reject_reasons(grid: OccupancyGrid, c2w: np.ndarray, K: np.ndarray, hw: tuple[int, int], cfg: CandidateConfig,
                   *, backend: str = "taichi") -> list[str | None]:
    """Why each pose [N, 4, 4] (camera-to-world) would be rejected: None (accepted) or one of
    :data:`REJECT_REASONS` (the first failing test, in that order); ``K`` [3, 3] and ``hw`` are the
    camera the probe rays span."""
    c2w = np.asarray(c2w, dtype=np.float64).reshape(-1, 4, 4)
    return _Checker(grid, check_intrinsics(K), hw, cfg.validate(), backend).reasons(c2w)


def make_candidates(
    grid: OccupancyGrid,
    train_c2w: np.ndarray,  # [M, 4, 4]
    K: np.ndarray,  # [3, 3]
    hw: tuple[int, int],
    cfg: CandidateConfig,
    *,
    train_names: list[str] | None = None,
    backend: str = "taichi",
) -> CandidateSet:
    """Propose, test and keep candidate poses (module docstring) until ``cfg.n`` are accepted.

    Args:
        grid: the run's occupancy grid (its AABB is the scene bound, its occupied cells the geometry).
        train_c2w: [M, 4, 4] training camera-to-world poses (OpenCV axes, metres).
        K: [3, 3] intrinsics of the images that will be rendered (probe rays span them).
        hw: ``(H, W)`` of those images.
        cfg: proposal and rejection settings.
        train_names: M names of the training frames (recorded as the source of jittered poses).
        backend: marcher backend for the probe rays, ``"taichi"`` or ``"torch"``.

    Returns:
        A :class:`CandidateSet` of exactly ``cfg.n`` poses.

    Raises:
        ValueError: bad inputs, or fewer than ``cfg.n`` poses accepted after
            ``cfg.n * cfg.max_proposals_factor`` proposals (the message gives the rejection counts).
    """
    cfg.validate()
    train_c2w = np.asarray(train_c2w, dtype=np.float64)
    if train_c2w.ndim != 3 or train_c2w.shape[1:] != (4, 4) or len(train_c2w) == 0:
        raise ValueError(f"train_c2w must be [M, 4, 4] with M >= 1, got shape {train_c2w.shape}")
    K = check_intrinsics(K, what="make_candidates K")
    names = list(train_names) if train_names is not None else [f"train-{i}" for i in range(len(train_c2w))]
    if len(names) != len(train_c2w):
        raise ValueError(f"{len(names)} train_names for {len(train_c2w)} training poses")
    occupied = grid.occupied.nonzero().view(-1)
    if occupied.numel() == 0:
        raise ValueError("the occupancy grid has no occupied cells: nothing to look at")
    checker = _Checker(grid, K, hw, cfg, backend)
    occ_centres = grid.cell_centers()[occupied].double().numpy()
    up = scene_up(train_c2w)
    rng = np.random.default_rng(cfg.seed)
    budget = cfg.n * cfg.max_proposals_factor
    accepted: list[np.ndarray] = []
    sources: list[str] = []
    rejected = {r: 0 for r in REJECT_REASONS}
    proposals = 0
    batch = max(32, 2 * cfg.n)
    while len(accepted) < cfg.n and proposals < budget:
        m = min(batch, budget - proposals)
        poses, srcs = _propose(rng, m, train_c2w, names, occ_centres, up, cfg)
        proposals += m
        for T, src, why in zip(poses, srcs, checker.reasons(poses)):
            if why is not None:
                rejected[why] += 1
            elif len(accepted) < cfg.n:
                accepted.append(check_pose(T, what="candidate"))
                sources.append(src)
    if len(accepted) < cfg.n:
        raise ValueError(f"only {len(accepted)} of {cfg.n} candidate poses accepted after {proposals} proposals "
                         f"(rejected: {rejected}); loosen the ranges or the rejection thresholds")
    log.info("candidates: %d accepted of %d proposals; rejected %s", len(accepted), proposals, rejected)
    return CandidateSet(np.stack(accepted), [f"cand-{i:06d}" for i in range(cfg.n)], sources, proposals, rejected)


def _propose(rng: np.random.Generator, m: int, train_c2w: np.ndarray, names: list[str], occ_centres: np.ndarray,
             up: np.ndarray, cfg: CandidateConfig) -> tuple[np.ndarray, list[str]]:
    """``m`` raw proposals [m, 4, 4] and their sources (jittered training pose or free space)."""
    free = rng.random(m) < cfg.free_fraction
    base = rng.integers(0, len(train_c2w), size=m)
    out = train_c2w[base].copy()
    srcs = [f"jitter:{names[b]}" for b in base]
    jit = np.flatnonzero(~free)
    if jit.size:
        angle = np.radians(cfg.jitter_rotation_deg) * rng.random(jit.size)
        dR = _axis_angle_rotmat(_random_unit(rng, jit.size), angle)
        out[jit, :3, :3] = out[jit, :3, :3] @ dR
        out[jit, :3, 3] += _random_in_ball(rng, jit.size, cfg.jitter_translation)
    for i in np.flatnonzero(free):
        eye = train_c2w[base[i], :3, 3] + _random_in_ball(rng, 1, cfg.free_radius)[0]
        pick = rng.integers(0, len(occ_centres), size=64)
        dist = np.linalg.norm(occ_centres[pick] - eye, axis=1)
        ok = np.flatnonzero((dist >= cfg.view_min) & (dist <= cfg.view_max))
        target = occ_centres[pick[ok[0]]] if ok.size else occ_centres[pick[np.argmin(np.abs(dist - cfg.view_min))]]
        srcs[i] = "free"
        try:
            out[i] = look_at(eye, target, up)
        except ValueError:  # looking straight up or down: tilt the target off the up axis
            out[i] = look_at(eye, target + 1e-3 * _random_unit(rng, 1)[0], up)
    return out, srcs


def run_candidates(run_dir, cfg: CandidateConfig, out=None) -> tuple[CandidateSet, Path]:
    """Make candidates for a fit run and write them (``poses.txt`` + ``.json`` sidecar).

    Args:
        run_dir: a ``fastunc fit`` run folder (its grid, training intrinsics and training frames).
        cfg: candidate settings.
        out: poses file to write (default ``RUN/candidates.txt``).

    Returns:
        ``(candidate set, path written)``.
    """
    from .fit import load_run
    from .frame_corrections import train_cameras

    cfg.validate()
    model, grid, fcfg, ck = load_run(run_dir)
    for key in ("image_hw", "K", "train_frames"):
        if key not in ck:
            raise ValueError(f"{run_dir}: checkpoint lacks {key!r} (made by an older fastunc fit); refit the run")
    train_names, _, train_c2w = train_cameras(fcfg, ck)  # the refined cameras if the run refined them
    cands = make_candidates(grid, train_c2w, np.asarray(ck["K"]), tuple(ck["image_hw"]), cfg,
                            train_names=train_names, backend=fcfg.backend)
    out = Path(out) if out is not None else Path(run_dir) / "candidates.txt"
    write_poses(out, cands.c2w, cands.names)
    atomic_write_json(out.with_suffix(".json"), {"run": str(run_dir), "config": asdict(cfg), **cands.summary()})
    return cands, out


def _cli(args) -> int:
    cfg = CandidateConfig()
    for f in dataclasses.fields(CandidateConfig):
        v = getattr(args, f.name, None)
        if v is not None:
            setattr(cfg, f.name, v)
    cands, out = run_candidates(args.run, cfg, args.out)
    n_free = sum(s == "free" for s in cands.sources)
    print(f"candidates: {len(cands.names)} poses ({n_free} free-space, {len(cands.names) - n_free} jittered) "
          f"from {cands.proposals} proposals; rejected {cands.rejected} -> {out}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("candidates", help="candidate camera poses for synthetic views of a fit run")
    p.add_argument("run", help="fit run folder")
    p.add_argument("-n", dest="n", type=int, help="number of poses (default 100)")
    p.add_argument("--seed", type=int, help="random seed (default 0)")
    p.add_argument("--out", help="poses file to write (default RUN/candidates.txt)")
    p.add_argument("--free-fraction", type=float, help="share of free-space proposals (default 0.3)")
    p.add_argument("--jitter-translation", type=float, help="jitter ball radius in metres (default 0.25)")
    p.add_argument("--jitter-rotation-deg", type=float, help="largest jitter rotation in degrees (default 15)")
    p.add_argument("--free-radius", type=float, help="free-space distance from a training camera, m (default 1)")
    p.add_argument("--clearance", type=float, help="distance from occupied cells, m (default 0.1)")
    p.add_argument("--min-hit-fraction", type=float, help="share of probe rays that must hit geometry (0.7)")
    p.add_argument("--min-depth", type=float, help="smallest median probe depth, m (default 0.3)")
    p.set_defaults(func=_cli)
