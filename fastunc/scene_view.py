"""What a run folder holds in space, for ``fastunc view`` (:mod:`fastunc.viewer`) and ``fastunc export``.

A run folder is any of (detected by :func:`locate_run`):

* a **fit** run (``fastunc fit --out RUN``: ``checkpoint.pt``),
* a **render** folder (``fastunc render``: ``render.json``; its newest ``selection-*.json``, if any),
* a **select** output (a ``selection*.json`` file, or a folder holding one: ``RUN/select/``),
* a **pipeline** run (``fastunc pipeline --out RUN``: ``pipeline.json``).

From it :func:`load_run_contents` gathers, reusing each stage's own files:

* the **fitted scene as a point cloud**: the fit's U-NeRF renders (:func:`fastunc.unerf.render_image`)
  up to ``max_views`` of its training views at a reduced size (longer side ``max_side`` px); every
  pixel with opacity ``>= min_opacity`` is back-projected from its rendered z-depth
  (:func:`fastunc.geometry.backproject`) and carries its rendered RGB, colour σ (square root of the
  rendered colour variance, [0, 1] RGB units) and depth σ (of the z-depth, m).  The renders are
  cached in ``FIT/cloud.npz`` (recomputed when the checkpoint file or a setting changes);
* the **training cameras** (the checkpoint's ``train_frames`` of the fit's scene);
* the **candidate views** of the render folder with, when a selection exists, their status
  (``selected`` / ``scored`` / ``pruned``), pruning reason, score and rank (``fastunc select``'s
  JSON); without one every candidate is ``rendered``;
* for a pipeline run, the **test queries**: ground-truth poses from the scene, and per localized
  net (``RUN/localize/<net>/``: ``report.json``, ``poses.txt``) the estimated pose and its errors.

``fastunc export RUN --ply OUT.ply`` writes the point cloud as a binary PLY (:func:`write_ply`):
``x y z`` (float32, world, m), ``red green blue`` (uchar), ``color_sigma`` and ``depth_sigma``
(float32) and ``view`` (int32, the training view a point came from) — Open3D, MeshLab and
CloudCompare read the positions and colours and show the other properties as scalar fields.

Conventions: poses are camera-to-world 4x4, OpenCV camera axes (x right, y down, z forward),
metres; depth is z-depth.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .io import atomic_save_npz, atomic_write_bytes, read_json

__all__ = ["CloudConfig", "TrainingViews", "Candidates", "QueryEstimates", "Queries", "RunContents",
           "RUN_KINDS", "locate_run", "training_views", "load_candidates", "load_queries",
           "load_run_contents", "view_hint", "write_ply", "read_ply_header", "register_cli"]

log = logging.getLogger(__name__)

RUN_KINDS = ("fit", "render", "select", "pipeline")
CLOUD_CACHE = "cloud.npz"  # in the fit run folder


@dataclass
class CloudConfig:
    """How the point cloud is rendered from the fit (module docstring)."""

    max_views: int = 60  # training views rendered (evenly spaced over the checkpoint's train_frames)
    max_side: int = 96  # longer image side of those renders, px (the training K is scaled to it)
    min_opacity: float = 0.5  # pixels with less rendered opacity give no point
    max_points: int = 300_000  # random subset beyond this (seeded)
    seed: int = 0

    def validate(self) -> "CloudConfig":
        for name in ("max_views", "max_side", "max_points"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.min_opacity <= 1.0:
            raise ValueError(f"min_opacity must be in [0, 1], got {self.min_opacity}")
        return self


@dataclass
class TrainingViews:
    """The rendered training views and the point cloud made from them.

    Per view (``V`` views, renders of ``h x w`` px): ``names`` [V], ``c2w`` [V, 4, 4], ``K`` [3, 3] of
    the renders, ``rgb`` [V, h, w, 3] uint8 rendered, ``gt_rgb`` [V, h, w, 3] uint8 the real image
    resized, ``color_var`` [V, h, w] and ``depth_var`` [V, h, w] (m², of the z-depth), ``depth``
    [V, h, w] (rendered z-depth, m), ``opacity`` [V, h, w].  Per point (``N``): ``points`` [N, 3]
    float32 (world, m), ``point_rgb`` [N, 3] uint8, ``color_sigma`` [N], ``depth_sigma`` [N] (m),
    ``point_view`` [N] int32 (index into the views).  Of the fit: ``aabb`` [6] float64 its scene box
    (min xyz, max xyz) and ``downscale`` the image downscale it was fitted at.
    """

    names: list[str]
    c2w: np.ndarray
    K: np.ndarray
    rgb: np.ndarray
    gt_rgb: np.ndarray
    color_var: np.ndarray
    depth_var: np.ndarray
    depth: np.ndarray
    opacity: np.ndarray
    points: np.ndarray
    point_rgb: np.ndarray
    color_sigma: np.ndarray
    depth_sigma: np.ndarray
    point_view: np.ndarray
    aabb: np.ndarray
    downscale: int

    @property
    def hw(self) -> tuple[int, int]:
        return int(self.rgb.shape[1]), int(self.rgb.shape[2])


@dataclass
class Candidates:
    """Candidate views of a render folder, with their selection status.

    ``names`` [N] (render frame names), ``pose_ids`` [N], ``c2w`` [N, 4, 4], ``K`` [3, 3] and ``hw``
    of the renders, ``status`` [N] (``selected`` | ``scored`` | ``pruned`` | ``rendered``: no
    selection), ``reason`` [N] (first pruning reason or ""), ``score`` [N] float (NaN if unscored),
    ``rank`` [N] (1 = highest score, None if unscored).
    """

    render_dir: Path
    names: list[str]
    pose_ids: list[str]
    c2w: np.ndarray
    K: np.ndarray
    hw: tuple[int, int]
    status: list[str]
    reason: list[str]
    score: np.ndarray
    rank: list
    selection: Path | None = None
    policy: str = ""

    def view_files(self, i: int) -> tuple[Path, Path]:
        """``(color.png, unc.npz)`` of view ``i``."""
        stem = f"{self.render_dir / 'frames' / self.names[i]}"
        return Path(f"{stem}.color.png"), Path(f"{stem}.unc.npz")


@dataclass
class QueryEstimates:
    """One localized net's output for the queries: ``ok`` [Q] bool, ``c2w`` [Q, 4, 4] (NaN where not
    localized), ``t_err_m`` [Q], ``r_err_deg`` [Q] (``inf`` where not localized), ``confidence`` [Q]
    (0 where not localized), ``t95_m`` [Q], the radius that should hold 95 % of translation errors (NaN
    where not localized or for reports written before fastunc had pose uncertainty), and ``summary``, the
    localize report's (:func:`fastunc.localizer.summarize_errors` of those errors, with its timings)."""

    label: str
    ok: np.ndarray
    c2w: np.ndarray
    t_err_m: np.ndarray
    r_err_deg: np.ndarray
    confidence: np.ndarray
    t95_m: np.ndarray
    summary: dict = field(default_factory=dict)


@dataclass
class Queries:
    """Test queries: ``names`` [Q], ground-truth ``c2w_gt`` [Q, 4, 4], ``K`` [3, 3] and ``rgb`` [Q] images
    (at the pipeline's downscale), and ``nets``: net name -> :class:`QueryEstimates`."""

    names: list[str]
    c2w_gt: np.ndarray
    K: np.ndarray
    rgb: list[np.ndarray]
    nets: dict[str, QueryEstimates] = field(default_factory=dict)


@dataclass
class RunContents:
    """Everything :mod:`fastunc.viewer` shows; ``up`` [3] is the world up (training cameras' mean up;
    the fit's scene box is ``train.aabb``)."""

    kind: str
    root: Path
    fit_run: Path
    train: TrainingViews
    up: np.ndarray
    candidates: Candidates | None = None
    queries: Queries | None = None


# ----------------------------------------------------------------------------------------------
# which folder is which


def locate_run(path) -> dict:
    """Classify a run folder: ``{"kind", "root", "fit", "render", "selection", "pipeline"}`` (paths or None).

    Raises:
        FileNotFoundError: no such path, or nothing fastunc can show in it (names what it looked for).
    """
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such run folder")
    out = {"kind": None, "root": p, "fit": None, "render": None, "selection": None, "pipeline": None}
    if p.is_dir() and (p / "pipeline.json").is_file():
        out.update(kind="pipeline", pipeline=p, fit=p / "fit")
        if (p / "render" / "render.json").is_file():
            out["render"] = p / "render"
        if (p / "select" / "selection.json").is_file():
            out["selection"] = p / "select" / "selection.json"
        return out
    sel = _selection_in(p)
    if p.is_dir() and (p / "render.json").is_file():
        out.update(kind="render", render=p, selection=sel)
    elif sel is not None:
        render = (sel.parent / str(read_json(sel).get("render_dir", ""))).resolve()
        if not (render / "render.json").is_file():
            raise FileNotFoundError(f"{sel}: its render_dir {render} is not a render folder (no render.json)")
        out.update(kind="select", render=render, selection=sel)
    elif p.is_dir() and (p / "checkpoint.pt").is_file():
        out.update(kind="fit", fit=p)
        return out
    else:
        raise FileNotFoundError(f"{p}: not a fit, render, select or pipeline folder (no checkpoint.pt, render.json, "
                                "selection*.json or pipeline.json)")
    out["fit"] = Path(read_json(out["render"] / "render.json")["run"])
    return out


def _selection_in(p: Path) -> Path | None:
    """The selection JSON ``p`` is, or the newest one in folder ``p`` (None if none)."""
    if p.is_file():
        if p.suffix != ".json":
            raise FileNotFoundError(f"{p}: not a run folder or selection JSON")
        return p
    found = sorted(list(p.glob("selection.json")) + list(p.glob("selection-*.json")), key=lambda q: q.stat().st_mtime)
    if len(found) > 1:
        log.info("%s: %d selection files; showing the newest, %s", p, len(found), found[-1].name)
    return found[-1] if found else None


# ----------------------------------------------------------------------------------------------
# the fit: training views and the point cloud


def training_views(fit_run, cfg: CloudConfig | None = None, *, progress: bool = True,
                   cache: bool = True) -> TrainingViews:
    """Render the fit's training views small and make the point cloud (module docstring).

    Reads ``FIT/cloud.npz`` when it was made from this checkpoint file (same size and modification
    time: a refit or resumed fit rewrites it) with the same settings, without loading the fit (no
    torch, no Taichi: what lets ``fastunc view`` start in seconds); renders and writes it otherwise
    (``cache=False``: neither).
    """
    cfg = (cfg or CloudConfig()).validate()
    fit_run = Path(fit_run)
    ck_path = fit_run / "checkpoint.pt"
    meta = None
    if ck_path.is_file():
        st = ck_path.stat()
        meta = {"checkpoint": {"bytes": st.st_size, "mtime_ns": st.st_mtime_ns}, **asdict(cfg)}
    cache_path = fit_run / CLOUD_CACHE
    if cache and meta is not None and cache_path.is_file():
        tv = _read_cache(cache_path, meta)
        if tv is not None:
            return tv
    from .fit import load_run

    model, grid, fcfg, ck = load_run(fit_run)
    for key in ("train_frames", "K", "image_hw"):
        if key not in ck:
            raise ValueError(f"{fit_run}: checkpoint lacks {key!r} (made by an older fastunc fit); refit the run")
    tv = _render_training(model, grid, fcfg, ck, cfg, progress)
    if cache:
        atomic_save_npz(cache_path, meta=np.array(json.dumps(meta, sort_keys=True)), names=np.array(tv.names),
                        downscale=np.array(tv.downscale), **{k: getattr(tv, k) for k in _ARRAYS})
    return tv


_ARRAYS = ("c2w", "K", "rgb", "gt_rgb", "color_var", "depth_var", "depth", "opacity", "points", "point_rgb",
           "color_sigma", "depth_sigma", "point_view", "aabb")


def _read_cache(path: Path, meta: dict) -> TrainingViews | None:
    try:
        with np.load(path) as z:
            if json.loads(str(z["meta"])) != json.loads(json.dumps(meta, sort_keys=True)):
                return None
            return TrainingViews(names=[str(n) for n in z["names"]], downscale=int(z["downscale"]),
                                 **{k: z[k] for k in _ARRAYS})
    except (OSError, KeyError, ValueError) as e:  # an unreadable or older cache is rebuilt
        log.info("%s: rebuilding the point-cloud cache (%s)", path, e)
        return None


def _render_training(model, grid, fcfg, ck: dict, cfg: CloudConfig, progress: bool) -> TrainingViews:
    import cv2

    from .geometry import backproject, scale_intrinsics
    from .progress import progress_bar
    from .frame_corrections import run_train_poses
    from .scene import evenly_spaced, load_scene
    from .unerf import render_image

    all_names = list(ck["train_frames"])
    names = [all_names[i] for i in evenly_spaced(len(all_names), cfg.max_views)]
    frames = load_scene(fcfg.scene, downscale=fcfg.downscale, names=names).frames
    c2w = run_train_poses(ck, [fr.name for fr in frames], np.stack([fr.c2w for fr in frames]))  # refined if it was
    H0, W0 = (int(x) for x in ck["image_hw"])
    f = min(1.0, cfg.max_side / max(H0, W0))
    h, w = max(1, round(H0 * f)), max(1, round(W0 * f))
    K = scale_intrinsics(ck["K"], w / W0)
    K[1] *= (h / H0) / (w / W0)  # exact per-axis scale when rounding changed the aspect
    keys = ("rgb", "color_var", "depth_var", "depth", "opacity")
    maps = {k: [] for k in (*keys, "gt_rgb")}
    pts, prgb, csig, dsig, pview = [], [], [], [], []
    for v, fr in enumerate(progress_bar(frames, desc="render training views", unit="view", disable=not progress)):
        r = render_image(model, grid, fcfg.march, K, c2w[v], h, w, backend=fcfg.backend)
        r["rgb"] = np.rint(np.clip(r["rgb"], 0.0, 1.0) * 255.0).astype(np.uint8)
        for k in keys:
            maps[k].append(r[k])
        maps["gt_rgb"].append(cv2.resize(fr.rgb, (w, h), interpolation=cv2.INTER_AREA))
        keep = (r["opacity"] >= cfg.min_opacity) & (r["depth"] > 0)
        pts.append(backproject(np.where(keep, r["depth"], 0.0), K, c2w[v])[keep])
        prgb.append(r["rgb"][keep])
        csig.append(np.sqrt(np.maximum(r["color_var"][keep], 0.0)))
        dsig.append(np.sqrt(np.maximum(r["depth_var"][keep], 0.0)))
        pview.append(np.full(int(keep.sum()), v, np.int32))
    cat = lambda xs, shape, dt: np.concatenate(xs).astype(dt) if xs else np.zeros(shape, dt)  # noqa: E731
    points, point_rgb = cat(pts, (0, 3), np.float32), cat(prgb, (0, 3), np.uint8)
    color_sigma, depth_sigma = cat(csig, (0,), np.float32), cat(dsig, (0,), np.float32)
    point_view = cat(pview, (0,), np.int32)
    if len(points) > cfg.max_points:
        sub = np.sort(np.random.default_rng(cfg.seed).choice(len(points), cfg.max_points, replace=False))
        points, point_rgb, color_sigma, depth_sigma, point_view = (
            a[sub] for a in (points, point_rgb, color_sigma, depth_sigma, point_view))
    stack = {k: np.stack(v) if v else np.zeros((0, h, w) + ((3,) if k in ("rgb", "gt_rgb") else ()))
             for k, v in maps.items()}
    return TrainingViews(names=[fr.name for fr in frames], c2w=c2w, K=K,
                         **stack, points=points, point_rgb=point_rgb, color_sigma=color_sigma,
                         depth_sigma=depth_sigma, point_view=point_view,
                         aabb=np.asarray(grid.aabb, np.float64).reshape(6), downscale=int(fcfg.downscale))


# ----------------------------------------------------------------------------------------------
# candidates and queries


def load_candidates(render_dir, selection=None) -> Candidates:
    """The views of a ``fastunc render`` folder (poses from ``frames/*.pose.txt``), with the status,
    reason, score and rank of ``selection`` (a ``fastunc select`` JSON) when given."""
    from .poses import read_pose_matrix

    render_dir = Path(render_dir)
    manifest = read_json(render_dir / "render.json")
    rows = read_json(render_dir / "summary.json").get("views") or []
    names = [r["frame"] for r in rows]
    c2w = np.stack([read_pose_matrix(render_dir / "frames" / f"{n}.pose.txt") for n in names]) if names \
        else np.zeros((0, 4, 4))
    n = len(names)
    status, reason, score, rank = ["rendered"] * n, [""] * n, np.full(n, np.nan), [None] * n
    policy = ""
    if selection is not None:
        sel = read_json(selection)
        policy = str(sel.get("policy", ""))
        by_name = {v["frame"]: v for v in sel.get("views", [])}
        for i, name in enumerate(names):
            v = by_name.get(name)
            if v is None:
                continue
            status[i], reason[i], rank[i] = v["status"], v.get("reason", ""), v.get("rank")
            s = v.get("score")
            score[i] = float(s) if s is not None else math.nan
    return Candidates(render_dir=render_dir, names=names, pose_ids=[r.get("pose_id", r["frame"]) for r in rows],
                      c2w=c2w, K=np.asarray(manifest["K"], np.float64), hw=tuple(int(x) for x in manifest["hw"]),
                      status=status, reason=reason, score=score, rank=rank,
                      selection=Path(selection) if selection is not None else None, policy=policy)


def load_queries(pipeline_run, downscale: int = 1) -> Queries | None:
    """The test queries of a pipeline run and every localized net's estimates (None if none localized).

    Ground truth and images come from the scene named in the localize reports (its frames at
    ``downscale``); estimates from each ``RUN/localize/<net>/poses.txt``.
    """
    from .stages import NETS
    from .poses import read_poses
    from .scene import load_scene

    root = Path(pipeline_run) / "localize"
    reports = {net: read_json(root / net / "report.json") for net in NETS if (root / net / "report.json").is_file()}
    if not reports:
        return None
    first = next(iter(reports.values()))
    names = [f["name"] for f in first["frames"]]
    frames = load_scene(first["config"]["scene"], downscale=downscale, names=names).frames
    q = Queries(names=names, c2w_gt=np.stack([f.c2w for f in frames]), K=frames[0].K, rgb=[f.rgb for f in frames])
    for net, rep in reports.items():
        est = np.full((len(names), 4, 4), np.nan)
        poses = root / net / "poses.txt"
        if poses.is_file():
            idx = {n: i for i, n in enumerate(names)}
            for n, T in zip(*read_poses(poses)):
                if n in idx:
                    est[idx[n]] = T
        by_name = {f["name"]: f for f in rep["frames"]}
        rows = [by_name.get(n, {}) for n in names]
        q.nets[net] = QueryEstimates(
            label=NETS[net][1], ok=np.array([bool(r.get("ok")) for r in rows]) & np.isfinite(est[:, 0, 0]), c2w=est,
            t_err_m=np.array([float(r.get("t_err_m", math.inf)) for r in rows]),
            r_err_deg=np.array([float(r.get("r_err_deg", math.inf)) for r in rows]),
            confidence=np.array([float(r.get("confidence") or 0.0) for r in rows]),
            t95_m=np.array([math.nan if r.get("t95_m") is None else float(r["t95_m"]) for r in rows]),
            summary=dict(rep["summary"]))
    return q


def load_run_contents(path, cfg: CloudConfig | None = None, *, progress: bool = True) -> RunContents:
    """Everything of a fit, render, select or pipeline folder that the viewer shows (module docstring)."""
    from .geometry import scene_up

    where = locate_run(path)
    fit_run = Path(where["fit"])
    train = training_views(fit_run, cfg, progress=progress)
    try:
        up = scene_up(train.c2w)
    except ValueError:
        up = np.array([0.0, 0.0, 1.0])
    contents = RunContents(kind=where["kind"], root=Path(where["root"]), fit_run=fit_run, train=train, up=up)
    if where["render"] is not None:
        contents.candidates = load_candidates(where["render"], where["selection"])
    if where["pipeline"] is not None:
        contents.queries = load_queries(where["pipeline"], downscale=train.downscale)
    return contents


def view_hint(run) -> str:
    """The line a finished run prints: the command that shows it in 3-D (and the install it needs)."""
    import importlib.util
    import shlex

    need = "" if importlib.util.find_spec("viser") else "  (first: pip install \"fastunc[viewer]\")"
    return f"in 3-D: fastunc view {shlex.quote(str(run))}{need}"


# ----------------------------------------------------------------------------------------------
# PLY


_PLY_FIELDS = (("x", "<f4", "float"), ("y", "<f4", "float"), ("z", "<f4", "float"), ("red", "u1", "uchar"),
               ("green", "u1", "uchar"), ("blue", "u1", "uchar"), ("color_sigma", "<f4", "float"),
               ("depth_sigma", "<f4", "float"), ("view", "<i4", "int"))


def write_ply(path, train: TrainingViews, *, comment: str = "") -> Path:
    """The point cloud of ``train`` as a binary little-endian PLY (properties in the module docstring)."""
    n = len(train.points)
    rec = np.empty(n, dtype=[(name, dt) for name, dt, _ in _PLY_FIELDS])
    for i, axis in enumerate("xyz"):
        rec[axis] = train.points[:, i]
    for i, ch in enumerate(("red", "green", "blue")):
        rec[ch] = train.point_rgb[:, i]
    rec["color_sigma"], rec["depth_sigma"], rec["view"] = train.color_sigma, train.depth_sigma, train.point_view
    lines = ["ply", "format binary_little_endian 1.0",
             "comment fastunc: rendered U-NeRF depth of training views; world frame, metres",
             "comment color_sigma: colour std ([0, 1] RGB units); depth_sigma: z-depth std (m); view: training view",
             *(f"comment {c}" for c in comment.splitlines() if c),
             f"element vertex {n}", *(f"property {t} {name}" for name, _, t in _PLY_FIELDS), "end_header"]
    return atomic_write_bytes(path, ("\n".join(lines) + "\n").encode("ascii") + rec.tobytes())


def read_ply_header(path) -> list[str]:
    """The header lines of a PLY file (up to ``end_header``), for checks and error messages."""
    with open(path, "rb") as f:
        lines = []
        while True:
            line = f.readline()
            if not line:
                raise ValueError(f"{path}: not a PLY file (no end_header)")
            lines.append(line.decode("ascii", "replace").rstrip("\n"))
            if lines[-1] == "end_header":
                return lines


# ----------------------------------------------------------------------------------------------
# CLI


def add_cloud_args(p) -> None:
    """The :class:`CloudConfig` options of ``fastunc view`` and ``fastunc export``."""
    d = CloudConfig()
    p.add_argument("--max-views", type=int, default=d.max_views, help=f"training views rendered (default {d.max_views})")
    p.add_argument("--max-side", type=int, default=d.max_side, help=f"longer side of those renders, px (default {d.max_side})")
    p.add_argument("--min-opacity", type=float, default=d.min_opacity,
                   help=f"rendered opacity a pixel needs to give a point (default {d.min_opacity})")
    p.add_argument("--max-points", type=int, default=d.max_points, help=f"at most this many points (default {d.max_points})")


def cloud_config(args) -> CloudConfig:
    return CloudConfig(max_views=args.max_views, max_side=args.max_side, min_opacity=args.min_opacity,
                       max_points=args.max_points).validate()


def _export_cli(args) -> int:
    where = locate_run(args.run)
    train = training_views(where["fit"], cloud_config(args))
    out = write_ply(args.ply, train, comment=f"run: {Path(args.run).resolve()}")
    print(f"export: {len(train.points)} points from {len(train.names)} rendered training views -> {out}")
    return 0


def register_cli(sub) -> None:
    p = sub.add_parser("export", help="the fitted scene as a PLY point cloud with colour and per-point sigma")
    p.add_argument("run", help="a fit, render, select or pipeline folder")
    p.add_argument("--ply", required=True, help="output .ply file")
    add_cloud_args(p)
    p.set_defaults(func=_export_cli)
