"""``fastunc view RUN [--port P]``: a run folder in 3-D, in the browser (viser).

Why viser (and not Rerun): it is what nerfstudio's viewer is built on, so NeRF users know it; it is
a pure-Python wheel (about 1 MB of its own) whose web client is bundled prebuilt in the wheel (no
CDN, no download at run time: the page works with no network); scene objects take Python click
callbacks, which is how a clicked camera shows its image and uncertainty maps in the side panel;
GUI controls (colour mode, layers, net) are a few lines.  Rerun's viewer is a native/wasm app
(a ~50 MB wheel) meant for logging time series; it has no Python-side click callbacks.

What is shown (:func:`fastunc.scene_view.load_run_contents`; world frame of the run, metres, the
training cameras' mean up drawn up):

* ``/cloud``: the fitted scene as points from the rendered depth of the training views, coloured by
  rendered RGB, or by colour σ / depth σ (inferno, 1–99 % range of the points; GUI "colour by");
  points higher than the GUI's "cut above" height (metres along up, :func:`cut_height`: by default
  just above the highest training camera) are hidden, so the initial view from above looks into a
  room instead of onto its ceiling (a dollhouse cut-away; slide it to the top to see everything);
* ``/train/*``: the training cameras (grey frustums);
* ``/candidates/*``: the candidate views by selection status (:data:`STATUS_COLORS`; pruned views
  one colour per reason, :data:`REASON_COLORS`);
* ``/queries/*`` (pipeline runs): the test queries' ground truth (dark frustums; red: not
  localized by the chosen net) and the chosen net's estimates, coloured by error (green under
  5 cm and 5°, orange under 10 cm and 10°, red beyond) or, by the "colour estimates by" choice, by
  their confidence (:func:`confidence_color`: red 0, amber 0.5, green 1), each joined to its ground
  truth by a line and wrapped in a wireframe sphere of its predicted 95 % translation bound
  (``t95_m``), coloured by its confidence.

Clicking a camera (hovering outlines it) shows its name, status, score or errors and its images in
the panel: training view real | render | colour σ | depth σ; candidate RGB | colour σ | depth σ |
opacity (σ maps on one fixed 0–0.3 range, as ``fastunc select``'s figure); query image.

It serves on ``--host`` (default 127.0.0.1) and prints the URL; on a headless server forward the
port (``ssh -L P:localhost:P HOST``) and open the URL locally.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from .scene_view import CloudConfig, RunContents, TrainingViews, add_cloud_args, cloud_config, load_run_contents

__all__ = ["STATUS_COLORS", "REASON_COLORS", "COLOR_MODES", "point_colors", "point_heights", "cut_height",
           "camera_panel", "error_color", "confidence_color", "build_scene", "start_viewer", "register_cli"]

log = logging.getLogger(__name__)

#: Candidate frustum colours (RGB) by status.
STATUS_COLORS = {"selected": (0, 158, 115), "scored": (0, 114, 178), "rendered": (120, 120, 120),
                 "pruned": (213, 94, 0)}
#: Pruned candidates by reason (``fastunc.select.PRUNE_REASONS``); unknown reasons take ``pruned``'s.
REASON_COLORS = {"no_opaque_pixels": (60, 60, 60), "out_of_bounds": (204, 121, 167), "too_close": (213, 94, 0),
                 "depth_var": (230, 159, 0), "color_var": (240, 200, 40), "few_reliable_pixels": (140, 70, 20)}
TRAIN_COLOR = (150, 150, 150)
GT_COLOR = (40, 40, 40)
FAIL_COLOR = (220, 30, 30)
#: Error classes of a query estimate: (max cm, max degrees, colour); beyond the last: red.
ERROR_CLASSES = ((5.0, 5.0, (0, 170, 60)), (10.0, 10.0, (240, 150, 0)))
COLOR_MODES = ("RGB", "colour σ", "depth σ")
SIGMA_RANGE = (0.0, 0.3)  # colour σ ([0, 1] units) and depth σ (m) of the panel maps
PANEL_WIDTH = 200  # px of one map in the side panel


def confidence_color(confidence: float) -> tuple[int, int, int]:
    """Red (0) through amber (0.5) to green (1): how much a pose estimate is trusted."""
    c = float(np.clip(np.nan_to_num(confidence), 0.0, 1.0))
    lo, mid, hi = np.array(FAIL_COLOR), np.array(ERROR_CLASSES[1][2]), np.array(ERROR_CLASSES[0][2])
    col = lo + (mid - lo) * 2 * c if c < 0.5 else mid + (hi - mid) * (2 * c - 1)
    return tuple(int(round(x)) for x in col)


def error_color(t_err_m: float, r_err_deg: float) -> tuple[int, int, int]:
    """The colour of a query estimate with these errors (:data:`ERROR_CLASSES`)."""
    for cm, deg, col in ERROR_CLASSES:
        if 100.0 * t_err_m < cm and r_err_deg < deg:
            return col
    return FAIL_COLOR


def point_colors(train: TrainingViews, mode: str) -> tuple[np.ndarray, str]:
    """[N, 3] uint8 colours of the cloud in ``mode`` (:data:`COLOR_MODES`) and a one-line legend."""
    from .viz import colorize

    if mode == "RGB":
        return train.point_rgb, "rendered RGB"
    if mode not in COLOR_MODES:
        raise ValueError(f"colour mode must be one of {COLOR_MODES}, got {mode!r}")
    sigma = train.color_sigma if mode == "colour σ" else train.depth_sigma
    if sigma.size == 0:
        return np.zeros((0, 3), np.uint8), mode
    lo, hi = (float(x) for x in np.percentile(sigma, [1, 99]))
    unit = "" if mode == "colour σ" else " m"
    return colorize(sigma[:, None], "inferno", lo, hi)[:, 0], f"{mode}: {lo:.3g} (black) to {hi:.3g}{unit} (yellow)"


def _wxyz(c2w: np.ndarray) -> np.ndarray:
    from .geometry import rotmat_to_quat

    q = rotmat_to_quat(np.asarray(c2w, np.float64)[:3, :3])  # qx qy qz qw
    return np.array([q[3], q[0], q[1], q[2]])


def _fov_aspect(K: np.ndarray, hw: tuple[int, int]) -> tuple[float, float]:
    """Vertical field of view (radians) and aspect W / H of a pinhole camera."""
    H, W = hw
    return float(2.0 * np.arctan(H / (2.0 * K[1, 1]))), float(W / H)


def _panel(images: list[tuple[str, np.ndarray]], cols: int = 2) -> np.ndarray:
    """Labelled maps, each resized to :data:`PANEL_WIDTH` px wide, ``cols`` per row."""
    import cv2

    from .viz import hstack_panels

    out = []
    for name, img in images:
        h, w = img.shape[:2]
        H = max(1, round(h * PANEL_WIDTH / w))
        out.append((name, cv2.resize(img, (PANEL_WIDTH, H), interpolation=cv2.INTER_NEAREST)))
    return hstack_panels(out, cols=cols)


def _sigma_map(var: np.ndarray) -> np.ndarray:
    from .viz import colorize

    return colorize(np.sqrt(np.maximum(var, 0.0)), "inferno", *SIGMA_RANGE)


def camera_panel(contents: RunContents, kind: str, i: int, net: str | None = None) -> tuple[str, np.ndarray]:
    """The side panel of camera ``i`` of ``kind`` (``train`` | ``candidate`` | ``query``): Markdown and an
    RGB uint8 image.  ``net``: the localized net whose estimate a query's text reports (default all)."""
    from .scene import read_rgb

    if kind == "train":
        t = contents.train
        text = f"**training view** `{t.names[i]}`"
        return text, _panel([("real", t.gt_rgb[i]), ("render", t.rgb[i]), ("colour sigma", _sigma_map(t.color_var[i])),
                             ("depth sigma", _sigma_map(t.depth_var[i]))])
    if kind == "candidate":
        c = contents.candidates
        rgb_path, unc_path = c.view_files(i)
        with np.load(unc_path) as z:
            unc = {k: z[k] for k in ("color_var", "depth_var", "opacity")}
        from .viz import colorize

        lines = [f"**candidate** `{c.names[i]}` ({c.pose_ids[i]}): **{c.status[i]}**"]
        if c.reason[i]:
            lines.append(f"pruned: {c.reason[i]}")
        if np.isfinite(c.score[i]):
            lines.append(f"score {c.score[i]:.4g} (mean epistemic uncertainty), rank {c.rank[i]}")
        return "  \n".join(lines), _panel([
            ("rgb", read_rgb(rgb_path)), ("colour sigma", _sigma_map(unc["color_var"])),
            ("depth sigma", _sigma_map(unc["depth_var"])), ("opacity", colorize(unc["opacity"], "inferno", 0.0, 1.0))])
    if kind == "query":
        q = contents.queries
        lines = [f"**query** `{q.names[i]}`"]
        for name, est in q.nets.items():
            if net is not None and name != net:
                continue
            bound = f", within {100 * est.t95_m[i]:.1f} cm at 95 %" if np.isfinite(est.t95_m[i]) else ""
            lines.append(f"{est.label}: " + (f"{100 * est.t_err_m[i]:.1f} cm, {est.r_err_deg[i]:.2f}° (confidence "
                                            f"{est.confidence[i]:.2f}{bound})" if est.ok[i] else "not localized"))
        return "  \n".join(lines), _panel([("query", q.rgb[i])], cols=1)
    raise ValueError(f"camera kind must be train, candidate or query, got {kind!r}")


def point_heights(points: np.ndarray, up: np.ndarray) -> np.ndarray:
    """Heights ``[N]`` (m) of ``points`` [N, 3] along the unit world ``up`` [3]."""
    return np.asarray(points, np.float64) @ (np.asarray(up, np.float64) / np.linalg.norm(up))


def cut_height(contents: RunContents) -> tuple[float, float, float]:
    """The "cut above" slider's ``(low, high, default)`` in metres along ``contents.up``.

    ``low``/``high`` span the cloud's heights; the default is the highest training camera plus 10 %
    of that span (a ceiling sits above every hand-held or robot camera), clamped to ``high``.
    """
    h = point_heights(contents.train.points, contents.up) if len(contents.train.points) else np.zeros(1)
    lo, hi = float(h.min()), float(h.max())
    if len(contents.train.c2w):
        cams = point_heights(np.asarray(contents.train.c2w)[:, :3, 3], contents.up)
        default = min(hi, float(cams.max()) + 0.1 * (hi - lo))
    else:
        default = hi
    return lo, hi, max(lo, default)


def _initial_camera(contents: RunContents) -> tuple[np.ndarray, np.ndarray]:
    """A view from above and behind the training cameras: ``(position, look_at)``."""
    lo, hi = contents.train.aabb[:3], contents.train.aabb[3:]
    centre, diag = (lo + hi) / 2, float(np.linalg.norm(hi - lo))
    up = contents.up
    fwd = contents.train.c2w[:, :3, 2].mean(0) if len(contents.train.c2w) else np.array([1.0, 0.0, 0.0])
    fwd = fwd - up * float(fwd @ up)
    fwd = fwd / np.linalg.norm(fwd) if np.linalg.norm(fwd) > 1e-6 else np.cross(up, [1.0, 0.0, 0.0])
    return centre - 0.55 * diag * fwd + 0.6 * diag * up, centre


def build_scene(server, contents: RunContents) -> dict:
    """Fill a ``viser.ViserServer`` with ``contents``; returns the handles by name (for tests)."""
    lo, hi = contents.train.aabb[:3], contents.train.aabb[3:]
    diag = float(np.linalg.norm(hi - lo))
    scale = 0.035 * diag  # frustum size
    sc, gui = server.scene, server.gui
    gui.configure_theme(show_share_button=False)  # sharing would connect to viser's relay: stay offline
    sc.set_up_direction(tuple(float(x) for x in contents.up))
    pos, look = _initial_camera(contents)
    server.initial_camera.position = tuple(pos)
    server.initial_camera.look_at = tuple(look)
    server.initial_camera.up = tuple(float(x) for x in contents.up)
    h: dict = {"train": [], "candidates": [], "queries_gt": [], "queries_est": {}, "lines": {}, "spheres": {}}

    gui.add_markdown(f"**fastunc** · {contents.kind} run `{contents.root.name}`")
    with gui.add_folder("Point cloud"):
        mode = gui.add_dropdown("colour by", COLOR_MODES, initial_value="RGB")
        step = float(f"{0.0005 * diag:.1g}")
        size = gui.add_slider("point size", step, 40 * step, step, 8 * step)
        c_lo, c_hi, c_default = cut_height(contents)
        c_step = float(f"{max(c_hi - c_lo, 1e-3) / 100:.1g}")
        cut = gui.add_slider("cut above (m)", c_lo, c_hi + c_step, c_step, c_default)
        legend = gui.add_markdown("")
    heights = point_heights(contents.train.points, contents.up)
    h["cut"] = cut

    colour_cache: dict[str, tuple[np.ndarray, str]] = {}  # per mode: sliding the cut must not recolour

    def cloud_data() -> tuple[np.ndarray, np.ndarray]:
        keep = heights <= cut.value
        if mode.value not in colour_cache:
            colour_cache[mode.value] = point_colors(contents.train, mode.value)
        cols, txt = colour_cache[mode.value]
        legend.content = f"{int(keep.sum())} of {len(keep)} points shown (cut above {cut.value:.2f} m) · {txt}"
        return contents.train.points[keep], cols[keep]

    pts, colors = cloud_data()
    h["cloud"] = sc.add_point_cloud("/cloud", pts, colors, point_size=size.value, point_shape="rounded")

    def recolour(_event) -> None:
        pts, cols = cloud_data()
        h["cloud"].points, h["cloud"].colors = pts, cols

    mode.on_update(recolour)
    cut.on_update(recolour)

    @size.on_update
    def _(_event) -> None:
        h["cloud"].point_size = size.value

    with gui.add_folder("Clicked camera"):
        info = gui.add_markdown("click a camera")
        image = gui.add_image(np.full((8, PANEL_WIDTH, 3), 255, np.uint8), label=None)
    state = {"net": None}

    def show(kind: str, i: int) -> None:
        text, img = camera_panel(contents, kind, i, state["net"])
        info.content, image.image = text, img

    h["show"] = show  # what a click on a camera calls (scripts/viewer_screenshot.py calls it too)

    def frustum(name, c2w, K, hw, color, kind, i, s=scale):
        fov, aspect = _fov_aspect(K, hw)
        f = sc.add_camera_frustum(name, fov=fov, aspect=aspect, scale=s, color=color, wxyz=_wxyz(c2w),
                                  position=tuple(np.asarray(c2w, np.float64)[:3, 3]), thickness=2.0,
                                  thickness_units="screen")
        f.on_click(lambda _e, kind=kind, i=i: show(kind, i))
        return f

    t = contents.train
    for i, name in enumerate(t.names):
        h["train"].append(frustum(f"/train/{i:04d}", t.c2w[i], t.K, t.hw, TRAIN_COLOR, "train", i))
    def show_all(handles):
        return lambda on: [setattr(f, "visible", on) for f in handles]

    layers = {"point cloud": show_all([h["cloud"]]), "training cameras": show_all(h["train"])}

    if contents.candidates is not None:
        c = contents.candidates
        for i, name in enumerate(c.names):
            col = REASON_COLORS.get(c.reason[i], STATUS_COLORS["pruned"]) if c.status[i] == "pruned" \
                else STATUS_COLORS.get(c.status[i], STATUS_COLORS["rendered"])
            h["candidates"].append(frustum(f"/candidates/{c.status[i]}/{i:04d}", c.c2w[i], c.K, c.hw, col,
                                           "candidate", i))
        layers["candidates"] = show_all(h["candidates"])
        gui.add_html(_candidate_legend(c), order=None)

    if contents.queries is not None and contents.queries.nets:
        q = contents.queries
        qhw = q.rgb[0].shape[:2]
        nets = list(q.nets)
        default = "finetuned" if "finetuned" in nets else nets[-1]
        state["net"] = default
        for i in range(len(q.names)):
            h["queries_gt"].append(frustum(f"/queries/gt/{i:04d}", q.c2w_gt[i], q.K, qhw, GT_COLOR, "query", i))
        for net, est in q.nets.items():
            hs, segs, seg_cols, spheres = [], [], [], []
            for i in np.flatnonzero(est.ok):
                col = error_color(est.t_err_m[i], est.r_err_deg[i])
                hs.append(frustum(f"/queries/{net}/{i:04d}", est.c2w[i], q.K, qhw, col, "query", i))
                segs.append([q.c2w_gt[i][:3, 3], est.c2w[i][:3, 3]])
                seg_cols.append([col, col])
                if np.isfinite(est.t95_m[i]):  # the predicted 95 % translation bound around the estimate
                    spheres.append(sc.add_icosphere(f"/queries/{net}/t95/{i:04d}", radius=float(est.t95_m[i]),
                                                    color=confidence_color(est.confidence[i]), subdivisions=2,
                                                    wireframe=True, position=tuple(est.c2w[i][:3, 3])))
            h["queries_est"][net] = hs
            h["spheres"][net] = spheres
            if segs:
                h["lines"][net] = sc.add_line_segments(f"/queries/{net}/errors", np.asarray(segs, np.float32),
                                                       np.asarray(seg_cols, np.uint8), thickness=2.0,
                                                       thickness_units="screen")
        with gui.add_folder("Queries"):
            pick = gui.add_dropdown("estimates of", nets, initial_value=default)
            by = gui.add_dropdown("colour estimates by", ("error", "confidence"), initial_value="error")
            summary = gui.add_markdown("")

        def show_net(net: str, on: bool | None = None) -> None:
            on = state.setdefault("queries_on", True) if on is None else on
            state["net"], state["queries_on"] = net, on
            for other in nets:
                for f in h["queries_est"][other] + h["spheres"][other]:
                    f.visible = on and other == net
                if other in h["lines"]:
                    h["lines"][other].visible = on and other == net
            for f in h["queries_gt"]:
                f.visible = on
            est = q.nets[net]
            for i, f in enumerate(h["queries_gt"]):
                f.color = GT_COLOR if est.ok[i] else FAIL_COLOR
            summary.content = _query_summary(est)

        def recolour(mode: str) -> None:
            """Estimates by their error (green < 5 cm & 5°, orange < 10, red) or by their confidence."""
            for net, est in q.nets.items():
                for f, i in zip(h["queries_est"][net], np.flatnonzero(est.ok)):
                    f.color = (confidence_color(est.confidence[i]) if mode == "confidence"
                               else error_color(est.t_err_m[i], est.r_err_deg[i]))

        h["recolour"] = recolour
        pick.on_update(lambda _e: show_net(pick.value))
        by.on_update(lambda _e: recolour(by.value))
        show_net(default)
        layers["queries"] = lambda on: show_net(state["net"], on)  # the chosen net's estimates only

    with gui.add_folder("Layers"):
        for label, set_visible in layers.items():
            box = gui.add_checkbox(label, True)
            box.on_update(lambda _e, set_visible=set_visible, box=box: set_visible(box.value))
    h["layers"] = layers
    return h


def _candidate_legend(c) -> str:
    counts: dict[tuple[str, str], int] = {}
    for st, why in zip(c.status, c.reason):
        counts[(st, why)] = counts.get((st, why), 0) + 1
    rows = []
    for (st, why), n in sorted(counts.items(), key=lambda kv: ("selected", "scored", "rendered", "pruned").index(kv[0][0])
                               if kv[0][0] in STATUS_COLORS else 9):
        col = REASON_COLORS.get(why, STATUS_COLORS["pruned"]) if st == "pruned" else STATUS_COLORS.get(st, (0, 0, 0))
        label = f"pruned: {why}" if st == "pruned" else st
        rows.append(f'<div><span style="display:inline-block;width:0.9em;height:0.9em;background:rgb{col};'
                    f'margin-right:0.4em"></span>{label} ({n})</div>')
    title = f"candidates ({len(c.names)}{', policy ' + c.policy if c.policy else ''})"
    return f'<div style="font-size:0.8em;padding:0 0.5em"><b>{title}</b>{"".join(rows)}</div>'


def _query_summary(est) -> str:
    s = est.summary
    return (f"{est.label}: {int(est.ok.sum())}/{len(est.ok)} localized, median {s['median_t_cm']:.1f} cm, "
            f"{s['median_r_deg']:.2f}°; {s['acc_5cm_5deg']:.0f} % under 5 cm, 5°  \n"
            "green < 5 cm & 5°, orange < 10 cm & 10°, red beyond; red ground truth: not localized")


def start_viewer(run, *, host: str = "127.0.0.1", port: int = 8080, cloud: CloudConfig | None = None,
                 progress: bool = True):
    """Load ``run`` and serve it: returns ``(server, url, handles)``; the server runs in its own threads."""
    try:
        import viser
    except ImportError:
        raise RuntimeError("fastunc view needs the viewer extra: pip install 'fastunc[viewer]'") from None
    contents = load_run_contents(run, cloud, progress=progress)
    server = viser.ViserServer(host=host, port=port, label="fastunc", verbose=False)
    handles = build_scene(server, contents)
    shown = "localhost" if host in ("0.0.0.0", "::", "") else host
    return server, f"http://{shown}:{server.get_port()}", handles


def _cli(args) -> int:
    try:
        server, url, _ = start_viewer(args.run, host=args.host, port=args.port, cloud=cloud_config(args))
    except RuntimeError as e:  # no viewer extra: a user error like the others (fastunc: error: ..., exit 2)
        raise ValueError(str(e)) from None
    print(f"fastunc view: {Path(args.run)} at {url}  (on a remote machine: ssh -L {server.get_port()}:localhost:"
          f"{server.get_port()} HOST, then open it here; Ctrl-C stops)", flush=True)
    try:
        while True:
            time.sleep(3600)
    finally:
        server.stop()


def register_cli(sub) -> None:
    p = sub.add_parser("view", help="the run in 3-D in a browser: point cloud with uncertainty, cameras, "
                                    "candidates by selection status, localized queries (needs fastunc[viewer])")
    p.add_argument("run", help="a fit, render, select or pipeline folder")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; taken: the next free one)")
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0: all)")
    add_cloud_args(p)
    p.set_defaults(func=_cli)
