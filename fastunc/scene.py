"""Scenes in: the :class:`Frame` / :class:`Scene` types, layout auto-detection, and scene bounds.

Every stage reads posed RGB-D data through :func:`load_scene`, which recognises four layouts
(checked in this order) and converts them to fastunc's conventions at the edge — camera-to-world
4x4 poses with OpenCV camera axes (x right, y down, z forward) in metres, z-depth in metres with
0 marking invalid pixels, pixel centres at ``(u + 0.5, v + 0.5)``:

``nerfstudio``
    ``transforms.json`` (or a path to such a JSON file): ``frames[i].file_path``,
    ``frames[i].depth_file_path`` (uint16 millimetres unless ``depth_unit_scale_factor`` is given),
    ``frames[i].transform_matrix`` (camera-to-world, **OpenGL** axes: the camera's y and z columns are
    negated on reading, :func:`fastunc.geometry.opengl_to_opencv`), intrinsics ``fl_x fl_y cx cy w h``
    at the top level or per frame (``camera_angle_x`` is accepted for ``fl_x``).  Splits from
    ``train_filenames`` / ``val_filenames`` / ``test_filenames`` if present.
``tum``
    ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` (TUM RGB-D).  Each rgb timestamp is associated
    with the nearest depth and the nearest ground-truth timestamp, each within ``TUM_MAX_DT`` = 0.02 s
    (unmatched rgb images are dropped).  Depth is uint16 / 5000 m.  Poses ``tx ty tz qx qy qz qw``
    are the (OpenCV-axes) camera-to-world poses.  Intrinsics from ``camera-intrinsics.txt`` if present,
    else the ROS default ``fx = fy = 525, cx = 320, cy = 240`` (with a warning).  Frame names are the
    rgb timestamps as written.
``7scenes``
    original 7-Scenes: ``seq-XX/frame-XXXXXX.{color.png,depth.png,pose.txt}`` with ``TrainSplit.txt``
    / ``TestSplit.txt`` listing ``sequence1``... .  Frame names ``seq-01/frame-000000``; splits
    ``train``, ``test`` and one per sequence (``seq-01``).  Intrinsics from ``camera-intrinsics.txt``
    if present, else the 7-Scenes depth camera (f = 585, c = (320, 240)).
``frames``
    ``frames/frame-XXXXXX.color.{png,jpg}``, ``.depth.png`` (uint16 mm), ``.pose.txt`` (4x4
    camera-to-world) and ``camera-intrinsics.txt`` (3x3) in the root (the frame files may also sit in
    the root itself).  This is ``../shared/data/7scenes-redkitchen`` and the demo scene.

Depth: uint16 images, 0 and 65535 are invalid.

Splits.  Any layout may carry ``split_<name>.txt`` files in its root (one frame name a line, ``#``
comments); ``split_train_blocks.txt`` becomes split ``"train_blocks"``.  The split ``"all"`` holds
every frame.  The aliases ``"train"`` and ``"test"``, unless a split of that exact name exists, point
to ``"<alias>_blocks"`` if present (RedKitchen's localisation split: alternating 100-frame blocks),
else to the only split named ``"<alias>_*"``; with several candidates and no ``_blocks`` one there is
no alias (a warning says so).  A split file that is empty, or names a frame that does not exist, is an
error (naming the file and line).

7-Scenes depth -> colour registration (``register_depth``).  7-Scenes' colour and depth come from
the Kinect's two sensors and are not pixel-registered: ``camera-intrinsics.txt`` (f = 585) is the
*depth* camera, the colour camera is f = 525, c = (320, 240) (as in DSAC*, ACE).  With registration
on, every valid depth pixel is back-projected with the depth intrinsics, moved into the colour
camera by the fixed rigid transform :data:`SEVEN_SCENES_DEPTH_TO_COLOR` (the LIRIS Kinect
calibration used by ACE's and DSAC*'s 7-Scenes setup: ~0.65 deg, t = (-2.56, 0.01, 0.20) cm),
projected with the colour intrinsics and z-buffered into the colour pixel it falls in (nearest
surface wins; colour pixels that receive no depth sample stay invalid).  ``Frame.K`` is then the
colour intrinsics and ``Frame.depth`` the colour camera's z-depth.  Poses are kept as given (the
dataset's camera-to-world poses, as ACE and DSAC* use them), so the ground truth of localisation is
unchanged.  ``"auto"`` registers when the intrinsics are the 7-Scenes depth camera's (f = 585,
c = (320, 240)) and the images are 640x480 (frames and 7scenes layouts), never for other data (the
demo scene, TUM and nerfstudio are already registered); ``True`` forces it for the frames and
7scenes layouts (treating ``camera-intrinsics.txt`` as the depth camera); ``False`` never registers
(colour then uses the file's intrinsics, mis-scaled by ~11 % on 7-Scenes).  Measured on RedKitchen:
see :func:`register_depth_to_color`.

Bad input.  Missing folders/files raise FileNotFoundError; unreadable images, RGB/depth size
mismatches, NaN/inf or non-rotation poses (re-orthonormalised within
:data:`fastunc.geometry.ROTATION_TOL`), bad intrinsics, malformed lines and empty splits raise
ValueError naming the file (and line).  A frame whose depth is entirely invalid is **skipped with a
warning** (it carries no geometry for the NeRF or the SCR net, and real sequences occasionally have
one); it disappears from the splits too, and if that leaves the requested split (or the scene)
empty, ValueError.

Downscaling by ``D``: RGB is area-averaged (``cv2.INTER_AREA``); depth takes, per ``D x D`` block, the
lower median of the *valid* samples (an actual measured value, never an average across a depth edge
or with invalid zeros; 0 if none are valid); ``fx, fy, cx, cy`` are divided by ``D`` (exact with pixel
centres at ``u + 0.5``).  Sizes not divisible by ``D`` are cropped at the right/bottom first.
"""

from __future__ import annotations

import json
import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import (backproject, check_intrinsics, check_pose, opengl_to_opencv, project,
                       scale_intrinsics, transform_points)
from .poses import read_matrix, read_pose_matrix, read_poses
from .progress import progress_bar

__all__ = [
    "Frame",
    "Scene",
    "load_scene",
    "split_names",
    "scene_poses",
    "evenly_spaced",
    "load_spaced",
    "detect_layout",
    "scene_bounds",
    "register_depth_to_color",
    "downscale_frame",
    "read_rgb",
    "read_depth",
    "SEVEN_SCENES_DEPTH_K",
    "SEVEN_SCENES_COLOR_K",
    "SEVEN_SCENES_DEPTH_TO_COLOR",
    "TUM_MAX_DT",
]

log = logging.getLogger(__name__)

# 7-Scenes (Kinect v1) depth camera intrinsics, as in the dataset's camera-intrinsics.txt.
SEVEN_SCENES_DEPTH_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
# 7-Scenes colour camera intrinsics as used by DSAC*, ACE (not shipped with the dataset).
SEVEN_SCENES_COLOR_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
SEVEN_SCENES_HW = (480, 640)
# Rigid transform from the depth to the colour sensor, p_color = T p_depth (metres): the LIRIS
# Kinect calibration (projet.liris.cnrs.fr/voir/activities-dataset/kinect-calibration.html), as used
# in the 7-Scenes setup scripts of DSAC* / ACE / visloc_pseudo_gt_limitations.
SEVEN_SCENES_DEPTH_TO_COLOR = np.array([
    [9.9996518012567637e-01, 2.6765126468950343e-03, -7.9041012313000904e-03, -2.5558943178152542e-02],
    [-2.7409311281316700e-03, 9.9996302803027592e-01, -8.1504520778013286e-03, 1.0109636268061706e-04],
    [7.8819942130445332e-03, 8.1718328771890631e-03, 9.9993554558014031e-01, 2.0318321729487039e-03],
    [0.0, 0.0, 0.0, 1.0],
])
# TUM RGB-D: depth units per metre, default (ROS) intrinsics, association tolerance in seconds.
TUM_DEPTH_PER_M = 5000.0
TUM_DEFAULT_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
TUM_MAX_DT = 0.02
MM = 1e-3
INVALID_U16 = 65535


# ----------------------------------------------------------------------------------------------
# types


@dataclass(repr=False)
class Frame:
    """One posed RGB-D image, in fastunc's conventions.

    Attributes:
        name: unique in the scene, e.g. ``"frame-000123"`` (original 7-Scenes ``"seq-01/frame-000123"``).
        rgb: [H, W, 3] uint8.
        depth: [H, W] float32 z-depth in metres, 0.0 where invalid, registered to ``rgb``.
        K: [3, 3] float64 intrinsics of ``rgb`` (after any downscale), pixel centres at ``u + 0.5``.
        c2w: [4, 4] float64 camera-to-world, OpenCV axes, metres.
    """

    name: str
    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    c2w: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """[H, W] bool, ``depth > 0``."""
        return self.depth > 0

    @property
    def hw(self) -> tuple[int, int]:
        """``(H, W)`` in pixels."""
        return int(self.depth.shape[0]), int(self.depth.shape[1])

    def __repr__(self) -> str:
        H, W = self.hw
        return (f"Frame({self.name!r}, {W}x{H}, f=({self.K[0, 0]:.1f}, {self.K[1, 1]:.1f}), "
                f"valid={self.valid.mean():.0%}, centre={np.round(self.c2w[:3, 3], 3).tolist()})")


@dataclass(repr=False)
class Scene:
    """Frames plus named splits.

    Attributes:
        root: the scene folder.
        frames: the loaded frames (all, or only a requested split's subset).
        splits: split name -> frame names in file order, restricted to the loaded frames; always
            has ``"all"``; ``"train"`` / ``"test"`` are aliases (module docstring).
        layout: the detected layout (``"frames"``, ``"7scenes"``, ``"tum"``, ``"nerfstudio"``).
    """

    root: Path
    frames: list[Frame]
    splits: dict[str, list[str]]
    layout: str = ""
    _by_name: dict[str, Frame] = field(default_factory=dict, init=False, compare=False)

    def __post_init__(self) -> None:
        self.root = Path(self.root)
        self._by_name = {f.name: f for f in self.frames}
        if len(self._by_name) != len(self.frames):
            raise ValueError(f"{self.root}: frame names are not unique")

    @property
    def names(self) -> list[str]:
        """Names of the loaded frames, in order."""
        return [f.name for f in self.frames]

    def frame(self, name: str) -> Frame:
        """The loaded frame called ``name`` (ValueError if it is not loaded)."""
        try:
            return self._by_name[name]
        except KeyError:
            raise ValueError(f"{self.root}: no loaded frame named {name!r}") from None

    def frames_of(self, split: str, every: int = 1) -> list[Frame]:
        """Every ``every``-th frame of ``split`` (file order, starting with the first).

        Raises ValueError naming the available splits if ``split`` is unknown.
        """
        if every < 1:
            raise ValueError(f"every must be >= 1, got {every}")
        if split not in self.splits:
            raise ValueError(f"{self.root}: no split {split!r}; available: {sorted(self.splits)}")
        return [self._by_name[n] for n in self.splits[split][::every]]

    def __len__(self) -> int:
        return len(self.frames)

    def __repr__(self) -> str:
        sp = ", ".join(f"{k}={len(v)}" for k, v in self.splits.items())
        return f"Scene({str(self.root)!r}, layout={self.layout!r}, {len(self.frames)} frames, splits: {sp})"


# ----------------------------------------------------------------------------------------------
# image reading, registration, downscaling


def _imread(path, what: str) -> np.ndarray:
    """``cv2.imread`` as stored (no conversion); FileNotFoundError / ValueError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} image not found: {path}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"unreadable {what} image: {path}")
    return img


def read_rgb(path) -> np.ndarray:
    """Read a colour image as [H, W, 3] uint8 RGB (grey is expanded, alpha dropped).

    FileNotFoundError if missing, ValueError if it cannot be decoded or is not 8-bit.
    """
    img = _imread(path, "colour")
    if img.dtype != np.uint8:
        raise ValueError(f"colour image must be 8-bit, got {img.dtype}: {path}")
    if img.ndim == 2:
        return np.repeat(img[..., None], 3, axis=2)
    if img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2RGB)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def read_depth(path, scale: float) -> np.ndarray:
    """Read a depth image as [H, W] float32 metres (``stored * scale``), 0 where invalid.

    uint16 images: 0 and 65535 are invalid.  Float images: non-finite and ``<= 0`` are invalid.
    FileNotFoundError if missing; ValueError if undecodable, multi-channel or 8-bit.
    """
    raw = _imread(path, "depth")
    if raw.ndim != 2:
        raise ValueError(f"depth image must have one channel, got shape {raw.shape}: {path}")
    if raw.dtype == np.uint16:
        valid = (raw > 0) & (raw != INVALID_U16)
    elif raw.dtype in (np.float32, np.float64):
        valid = np.isfinite(raw) & (raw > 0)
    else:
        raise ValueError(f"depth image must be 16-bit or float, got {raw.dtype}: {path}")
    return np.where(valid, raw.astype(np.float32) * np.float32(scale), np.float32(0.0))


def register_depth_to_color(depth, K_depth, K_color, T_depth_to_color, hw) -> np.ndarray:
    """Map a depth image from the depth camera into the colour camera (z-buffered, nearest).

    Args:
        depth: [H_d, W_d] z-depth (metres) in the depth camera, 0 invalid.
        K_depth: [3, 3] depth-camera intrinsics.
        K_color: [3, 3] colour-camera intrinsics.
        T_depth_to_color: [4, 4] rigid transform, ``p_color = T p_depth``.
        hw: ``(H, W)`` of the colour image.

    Returns:
        [H, W] float32 z-depth in the colour camera; each colour pixel takes the nearest of the depth
        samples that project into it, 0 where none does.

    Measured on RedKitchen (20 pairs: frame i = 0, 50, ..., 950 against i + 5; 640x480): warping
    frame i+5's grey image into frame i through frame i's depth and the given poses, the mean
    absolute grey difference (0..255) is 6.29 registered, 8.10 unregistered (f = 585 for colour,
    ``register_depth=False``), 6.45 with f = 525 but no depth->colour rigid transform, and 6.28 when
    the poses are also moved into the colour sensor frame (``c2w @ inv(T)``) — the intrinsics fix
    matters, the 2.6 cm sensor offset barely, so poses stay as given.  Depth discontinuities that lie
    within 1 px of a colour Canny edge: 31.6 % registered vs 23.4 % unregistered.  About 94 % of the
    colour pixels inside the depth camera's (narrower) field of view and near valid depth receive a
    depth; the colour border outside that field of view (~33 px left/right, ~25 px top/bottom)
    stays invalid.
    """
    H, W = hw
    pts = backproject(depth, K_depth).reshape(-1, 3)
    pts = pts[np.isfinite(pts[:, 2])]
    uv, z = project(transform_points(T_depth_to_color, pts.astype(np.float64)), K_color)
    ok = np.isfinite(uv).all(axis=1) & (z > 0)
    uv, z = uv[ok], z[ok]
    u = np.floor(uv[:, 0]).astype(np.int64)
    v = np.floor(uv[:, 1]).astype(np.int64)
    inside = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    lin, z = v[inside] * W + u[inside], z[inside]
    order = np.lexsort((z, lin))  # by pixel, then nearest first
    lin, z = lin[order], z[order]
    first = np.ones(len(lin), dtype=bool)
    first[1:] = lin[1:] != lin[:-1]
    out = np.zeros(H * W, dtype=np.float32)
    out[lin[first]] = z[first]
    return out.reshape(H, W)


def _downscale_depth(depth: np.ndarray, f: int) -> np.ndarray:
    """Per f x f block, the lower median of the valid (> 0) samples; 0 if none."""
    h, w = depth.shape[0] // f, depth.shape[1] // f
    blocks = depth[: h * f, : w * f].reshape(h, f, w, f).transpose(0, 2, 1, 3).reshape(h, w, f * f)
    blocks = np.sort(np.where(blocks > 0, blocks, np.inf), axis=-1)
    n = np.isfinite(blocks).sum(-1)
    pick = np.take_along_axis(blocks, np.maximum((n - 1) // 2, 0)[..., None], -1)[..., 0]
    return np.where(n > 0, pick, 0.0).astype(np.float32)


def downscale_frame(rgb, depth, K, factor: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Downscale an RGB-D pair by an integer ``factor`` (rules in the module docstring).

    Returns ``(rgb [H/f, W/f, 3] uint8, depth [H/f, W/f] float32, K [3, 3])``.
    """
    factor = int(factor)
    if factor < 1:
        raise ValueError(f"downscale must be a positive integer, got {factor}")
    if factor == 1:
        return rgb, depth, np.asarray(K, dtype=np.float64)
    H, W = depth.shape
    h, w = H // factor, W // factor
    if h < 1 or w < 1:
        raise ValueError(f"downscale {factor} is too large for a {W}x{H} image")
    rgb = cv2.resize(rgb[: h * factor, : w * factor], (w, h), interpolation=cv2.INTER_AREA)
    return rgb, _downscale_depth(depth, factor), scale_intrinsics(K, 1.0 / factor)


# ----------------------------------------------------------------------------------------------
# layout indexing: each returns the frame sources and splits without reading any image


@dataclass
class _Source:
    """Where one frame's data lives, before loading."""

    name: str
    rgb: Path
    depth: Path
    pose: np.ndarray | Path  # a validated c2w, or a 4x4 pose file read at load time
    K: np.ndarray  # intrinsics as given by the dataset (the depth camera's for 7-Scenes)
    depth_scale: float  # metres per stored depth unit
    seven_scenes: bool = False  # frames/7scenes layout: registration may apply
    hw: tuple[int, int] | None = None  # image size the index promises (nerfstudio w, h), checked on load


@dataclass
class _Index:
    layout: str
    sources: list[_Source]
    splits: dict[str, list[str]]


def _read_name_list(path: Path) -> list[tuple[int, str]]:
    """(line number, entry) for each non-blank, non-comment line of a text file."""
    out = []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        entry = raw.split("#", 1)[0].strip()
        if entry:
            out.append((lineno, entry))
    return out


def _read_split_files(root: Path, known: list[str]) -> dict[str, list[str]]:
    """``split_<name>.txt`` files in ``root`` -> {name: frame names}, each name checked."""
    known_set = set(known)
    splits = {}
    for path in sorted(root.glob("split_*.txt")):
        entries = _read_name_list(path)
        if not entries:
            raise ValueError(f"{path}: split file is empty")
        for lineno, name in entries:
            if name not in known_set:
                raise ValueError(f"{path}:{lineno}: split names unknown frame {name!r}")
        splits[path.stem[len("split_"):]] = [n for _, n in entries]
    return splits


def _finish_splits(splits: dict[str, list[str]], names: list[str], root: Path) -> dict[str, list[str]]:
    """Add ``"all"`` and the ``"train"`` / ``"test"`` aliases (rule in the module docstring)."""
    splits = dict(splits)
    splits.setdefault("all", list(names))
    for alias in ("train", "test"):
        if alias in splits:
            continue
        cands = sorted(k for k in splits if k.startswith(alias + "_"))
        pick = f"{alias}_blocks" if f"{alias}_blocks" in cands else (cands[0] if len(cands) == 1 else None)
        if pick is not None:
            splits[alias] = splits[pick]
            log.debug("%s: split %r is an alias of %r", root, alias, pick)
        elif cands:
            log.warning("%s: no %r alias: several candidate splits %s and none is %r", root, alias,
                        cands, f"{alias}_blocks")
    return splits


def _frames_dir(root: Path) -> Path | None:
    if (root / "frames").is_dir():
        return root / "frames"
    if any(root.glob("frame-*.color.*")):
        return root
    return None


def _index_frames(root: Path) -> _Index:
    fdir = _frames_dir(root)
    K = check_intrinsics(read_matrix(root / "camera-intrinsics.txt", (3, 3), what="intrinsics"),
                         what=str(root / "camera-intrinsics.txt"))
    colors = sorted(p for p in fdir.glob("frame-*.color.*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
    if not colors:
        raise FileNotFoundError(f"no frame-XXXXXX.color.png/.jpg files in {fdir}")
    seven = bool(np.allclose(K, SEVEN_SCENES_DEPTH_K))
    sources, seen = [], set()
    for c in colors:
        name = c.name.split(".color.")[0]
        if name in seen:
            raise ValueError(f"{fdir}: frame {name!r} has several colour images")
        seen.add(name)
        sources.append(_Source(name, c, fdir / f"{name}.depth.png", fdir / f"{name}.pose.txt", K, MM, seven))
    names = [s.name for s in sources]
    return _Index("frames", sources, _finish_splits(_read_split_files(root, names), names, root))


def _index_7scenes(root: Path) -> _Index:
    kfile = root / "camera-intrinsics.txt"
    K = (check_intrinsics(read_matrix(kfile, (3, 3), what="intrinsics"), what=str(kfile))
         if kfile.is_file() else SEVEN_SCENES_DEPTH_K.copy())
    seven = bool(np.allclose(K, SEVEN_SCENES_DEPTH_K))
    splits: dict[str, list[str]] = {}
    seq_names: dict[str, list[str]] = {}
    sources = []
    for seq in sorted(p for p in root.glob("seq-*") if p.is_dir()):
        colors = sorted(seq.glob("frame-*.color.png"))
        if not colors:
            raise FileNotFoundError(f"no frame-XXXXXX.color.png files in {seq}")
        for c in colors:
            stem = c.name.split(".color.")[0]
            sources.append(_Source(f"{seq.name}/{stem}", c, seq / f"{stem}.depth.png",
                                   seq / f"{stem}.pose.txt", K, MM, seven))
        seq_names[seq.name] = [f"{seq.name}/{c.name.split('.color.')[0]}" for c in colors]
    if not sources:
        raise FileNotFoundError(f"no seq-XX folders in {root}")
    for split, fname in (("train", "TrainSplit.txt"), ("test", "TestSplit.txt")):
        path = root / fname
        if not path.is_file():
            continue
        entries = _read_name_list(path)
        if not entries:
            raise ValueError(f"{path}: split file is empty")
        names = []
        for lineno, entry in entries:
            digits = entry.lower().removeprefix("sequence")
            if not digits.isdigit():
                raise ValueError(f"{path}:{lineno}: expected 'sequenceN', got {entry!r}")
            seq = f"seq-{int(digits):02d}"
            if seq not in seq_names:
                raise FileNotFoundError(f"{path}:{lineno}: sequence folder {root / seq} not found")
            names += seq_names[seq]
        splits[split] = names
    splits.update(seq_names)
    all_names = [s.name for s in sources]
    splits.update(_read_split_files(root, all_names))
    return _Index("7scenes", sources, _finish_splits(splits, all_names, root))


def _read_tum_list(path: Path) -> tuple[np.ndarray, list[str], list[str]]:
    """TUM ``timestamp filename`` list -> (timestamps float64, timestamp strings, file names)."""
    if not path.is_file():
        raise FileNotFoundError(f"TUM list not found: {path}")
    ts, tss, files = [], [], []
    for lineno, entry in _read_name_list(path):
        parts = entry.split()
        try:
            if len(parts) != 2:
                raise ValueError
            t = float(parts[0])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: expected 'timestamp filename', got {entry!r}") from None
        ts.append(t)
        tss.append(parts[0])
        files.append(parts[1])
    if not ts:
        raise ValueError(f"{path}: no entries")
    return np.array(ts), tss, files


def _nearest(query: np.ndarray, ref: np.ndarray, max_dt: float) -> np.ndarray:
    """Index into ``ref`` of the nearest timestamp for each query, -1 if further than ``max_dt``."""
    order = np.argsort(ref, kind="stable")
    r = ref[order]
    j = np.clip(np.searchsorted(r, query), 1, len(r) - 1) if len(r) > 1 else np.zeros(len(query), int)
    if len(r) > 1:
        j = np.where(np.abs(r[j - 1] - query) <= np.abs(r[j] - query), j - 1, j)
    idx = order[j]
    return np.where(np.abs(ref[idx] - query) <= max_dt, idx, -1)


def _index_tum(root: Path) -> _Index:
    t_rgb, s_rgb, f_rgb = _read_tum_list(root / "rgb.txt")
    t_d, _, f_d = _read_tum_list(root / "depth.txt")
    gt_names, gt_c2w = read_poses(root / "groundtruth.txt")
    t_gt = np.array([float(n) for n in gt_names])
    kfile = root / "camera-intrinsics.txt"
    if kfile.is_file():
        K = check_intrinsics(read_matrix(kfile, (3, 3), what="intrinsics"), what=str(kfile))
    else:
        K = TUM_DEFAULT_K.copy()
        log.warning("%s: no camera-intrinsics.txt; using TUM's default fx=fy=525, cx=320, cy=240", root)
    jd, jg = _nearest(t_rgb, t_d, TUM_MAX_DT), _nearest(t_rgb, t_gt, TUM_MAX_DT)
    sources = [_Source(s_rgb[i], root / f_rgb[i], root / f_d[jd[i]], gt_c2w[jg[i]], K, 1.0 / TUM_DEPTH_PER_M)
               for i in range(len(t_rgb)) if jd[i] >= 0 and jg[i] >= 0]
    if not sources:
        raise ValueError(f"{root}: no rgb image has both a depth image and a pose within {TUM_MAX_DT} s")
    if len(sources) < len(t_rgb):
        log.info("%s: %d of %d rgb images associated with depth and pose", root, len(sources), len(t_rgb))
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"{root / 'rgb.txt'}: duplicate timestamps")
    return _Index("tum", sources, _finish_splits(_read_split_files(root, names), names, root))


def _ns_intrinsics(meta: dict, where: str) -> tuple[np.ndarray, tuple[int, int]]:
    """Intrinsics and (H, W) from a transforms.json dict (top level merged with a frame)."""
    try:
        w, h = int(meta["w"]), int(meta["h"])
        fx = float(meta["fl_x"]) if "fl_x" in meta else 0.5 * w / math.tan(0.5 * float(meta["camera_angle_x"]))
        fy = float(meta.get("fl_y", fx))
        cx, cy = float(meta.get("cx", w / 2)), float(meta.get("cy", h / 2))
    except KeyError as e:
        raise ValueError(f"{where}: missing intrinsics key {e.args[0]!r} (need fl_x or camera_angle_x, w, h)") from None
    except (TypeError, ValueError):
        raise ValueError(f"{where}: intrinsics must be numbers") from None
    if any(float(meta.get(k, 0.0)) != 0.0 for k in ("k1", "k2", "k3", "k4", "p1", "p2")):
        log.warning("%s: lens distortion coefficients are ignored", where)
    K = check_intrinsics([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], what=where)
    return K, (h, w)


def _index_nerfstudio(json_path: Path) -> _Index:
    root = json_path.parent
    try:
        meta = json.loads(json_path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{json_path}:{e.lineno}: invalid JSON: {e.msg}") from None
    frames = meta.get("frames")
    if not isinstance(frames, list) or not frames:
        raise ValueError(f"{json_path}: no 'frames' list")
    scale = float(meta.get("depth_unit_scale_factor", MM))
    top = {k: v for k, v in meta.items() if k != "frames"}
    sources, by_path = [], {}
    stems = [Path(str(fr.get("file_path", ""))).stem for fr in frames]
    use_stem = len(set(stems)) == len(stems)
    for i, fr in enumerate(frames):
        where = f"{json_path} frames[{i}]"
        if "file_path" not in fr:
            raise ValueError(f"{where}: missing 'file_path'")
        if "depth_file_path" not in fr:
            raise ValueError(f"{where}: missing 'depth_file_path' (fastunc needs RGB-D)")
        if "transform_matrix" not in fr:
            raise ValueError(f"{where}: missing 'transform_matrix'")
        K, hw = _ns_intrinsics({**top, **fr}, where)
        try:
            T = np.array(fr["transform_matrix"], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"{where}: transform_matrix must be a 4x4 list of numbers") from None
        c2w = opengl_to_opencv(check_pose(T, what=where))  # OpenGL camera axes -> OpenCV
        rel = Path(fr["file_path"])
        name = rel.stem if use_stem else rel.with_suffix("").as_posix()
        sources.append(_Source(name, root / rel, root / fr["depth_file_path"], c2w, K, scale, hw=hw))
        by_path[os.path.normpath(fr["file_path"])] = name
    names = [s.name for s in sources]
    splits = {}
    for key in ("train", "val", "test"):
        if f"{key}_filenames" in meta:
            lst = meta[f"{key}_filenames"]
            if not lst:
                raise ValueError(f"{json_path}: '{key}_filenames' is empty")
            try:
                splits[key] = [by_path[os.path.normpath(p)] for p in lst]
            except KeyError as e:
                raise ValueError(f"{json_path}: '{key}_filenames' names unknown file {e.args[0]!r}") from None
    splits.update(_read_split_files(root, names))
    return _Index("nerfstudio", sources, _finish_splits(splits, names, root))


def detect_layout(path) -> tuple[str, Path]:
    """Return ``(layout, location)`` for a scene folder (or a ``transforms.json`` file).

    ``layout`` is ``"nerfstudio"``, ``"tum"``, ``"7scenes"`` or ``"frames"``; FileNotFoundError
    if the path does not exist or matches none (the message lists what was looked for).
    """
    path = Path(path)
    if path.is_file() and path.suffix == ".json":
        return "nerfstudio", path
    if not path.exists():
        raise FileNotFoundError(f"scene folder not found: {path}")
    if not path.is_dir():
        raise FileNotFoundError(f"not a scene folder: {path}")
    if (path / "transforms.json").is_file():
        return "nerfstudio", path / "transforms.json"
    if (path / "rgb.txt").is_file() or (path / "groundtruth.txt").is_file():
        return "tum", path
    if (path / "TrainSplit.txt").is_file() or (path / "TestSplit.txt").is_file() or any(
            p.is_dir() for p in path.glob("seq-*")):
        return "7scenes", path
    if _frames_dir(path) is not None:
        return "frames", path
    raise FileNotFoundError(
        f"{path}: unrecognised scene layout: expected transforms.json (nerfstudio), rgb.txt + depth.txt + "
        "groundtruth.txt (TUM), seq-XX/ + TrainSplit.txt (7-Scenes) or frames/frame-XXXXXX.color.* + "
        "camera-intrinsics.txt")


_INDEXERS = {"frames": _index_frames, "7scenes": _index_7scenes, "tum": _index_tum,
             "nerfstudio": _index_nerfstudio}


# ----------------------------------------------------------------------------------------------
# loading


def _pose_of(src: _Source) -> np.ndarray:
    """[4, 4] camera-to-world of a frame (its pose file read now if the index deferred it)."""
    return read_pose_matrix(src.pose) if isinstance(src.pose, Path) else src.pose


def _index_of(path) -> tuple[str, Path, _Index]:
    """``(layout, root folder, index)`` of a scene (nothing but the listing and pose metadata is read)."""
    layout, where = detect_layout(path)
    return layout, (where.parent if layout == "nerfstudio" else where), _INDEXERS[layout](where)


def _named_sources(index: _Index, root: Path, names: list[str]) -> list[_Source]:
    by_name = {s.name: s for s in index.sources}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"{root}: unknown frame names {unknown[:5]}")
    return [by_name[n] for n in names]


def scene_poses(path, names: list[str]) -> np.ndarray:
    """[N, 4, 4] camera-to-world poses of the frames ``names`` of a scene, in that order, without
    decoding any image (poses do not depend on ``downscale``); ValueError for an unknown name."""
    _, root, index = _index_of(path)
    return np.stack([_pose_of(s) for s in _named_sources(index, root, list(names))])


def _load_frame(src: _Source, downscale: int, register: bool | str) -> Frame | None:
    """Read one frame; None (with a warning) when its depth is entirely invalid."""
    rgb = read_rgb(src.rgb)
    depth = read_depth(src.depth, src.depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"RGB/depth size mismatch for frame {src.name!r}: {src.rgb} is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}, {src.depth} is {depth.shape[1]}x{depth.shape[0]}")
    if src.hw is not None and rgb.shape[:2] != src.hw:
        raise ValueError(f"{src.rgb}: image is {rgb.shape[1]}x{rgb.shape[0]} but transforms.json says "
                         f"w={src.hw[1]}, h={src.hw[0]}")
    c2w = _pose_of(src)
    K = src.K
    if register is True or (register == "auto" and src.seven_scenes and depth.shape == SEVEN_SCENES_HW):
        depth = register_depth_to_color(depth, src.K, SEVEN_SCENES_COLOR_K, SEVEN_SCENES_DEPTH_TO_COLOR,
                                        depth.shape)
        K = SEVEN_SCENES_COLOR_K
    rgb, depth, K = downscale_frame(rgb, depth, K, downscale)
    if not (depth > 0).any():
        log.warning("skipping frame %r: no valid depth in %s", src.name, src.depth)
        return None
    return Frame(src.name, np.ascontiguousarray(rgb), depth, np.array(K, dtype=np.float64), c2w)


def _split_of(index, root: Path, split: str) -> list[str]:
    """The names of ``split`` in a layout index; ValueError naming the scene and the splits it has."""
    if split not in index.splits:
        raise ValueError(f"{root}: no split {split!r}; available: {sorted(index.splits)}")
    return list(index.splits[split])


def split_names(path, split: str) -> list[str]:
    """Frame names of ``split`` of the scene at ``path``, in order, without reading any image.

    Raises:
        FileNotFoundError: missing folder or layout.  ValueError: unknown ``split``."""
    _, root, index = _index_of(path)
    return _split_of(index, root, split)


def evenly_spaced(n: int, k: int) -> list[int]:
    """``min(n, k)`` evenly spaced indices of ``range(n)``, the first and the last included
    (``k <= 0``: all of them)."""
    if k <= 0 or n <= k:
        return list(range(n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def load_spaced(path, split: str, k: int, *, downscale: int = 1) -> list[Frame]:
    """``k`` evenly spaced frames of ``split`` (:func:`evenly_spaced`), reading only those images.

    Raises: as :func:`split_names` and :func:`load_scene`."""
    names = split_names(path, split)
    return load_scene(path, downscale=downscale, names=[names[i] for i in evenly_spaced(len(names), k)]).frames


def load_scene(path, *, downscale: int = 1, split: str | None = None, every: int = 1,
               register_depth: bool | str = "auto", names: list[str] | None = None) -> Scene:
    """Load a posed RGB-D scene, auto-detecting its layout (see the module docstring).

    Args:
        path: scene folder (or a nerfstudio ``transforms.json``).
        downscale: integer factor; RGB area-averaged, depth valid-aware lower median, K scaled.
        split: load only this split's frames (e.g. ``"train"``); other images are never read.
        every: keep every k-th frame (of ``split``, or of all frames), starting with the first.
        register_depth: ``"auto"``, ``True`` or ``False`` — 7-Scenes depth->colour registration.
        names: load exactly these frames, in this order (instead of ``split`` / ``every``).

    Returns:
        A :class:`Scene` whose ``splits`` are restricted to the loaded frames (splits left empty
        are dropped).

    Raises:
        FileNotFoundError: missing folder, layout or file.
        ValueError: bad content (module docstring), unknown ``split``, or no frame with valid depth.
    """
    if register_depth not in (True, False, "auto"):
        raise ValueError(f"register_depth must be True, False or 'auto', got {register_depth!r}")
    if int(every) != every or every < 1:
        raise ValueError(f"every must be a positive integer, got {every}")
    if int(downscale) != downscale or downscale < 1:
        raise ValueError(f"downscale must be a positive integer, got {downscale}")
    layout, root, index = _index_of(path)
    if register_depth is True and layout not in ("frames", "7scenes"):
        raise ValueError(f"{root}: register_depth=True applies to 7-Scenes data only (layout {layout!r})")
    if names is not None:
        if split is not None or every != 1:
            raise ValueError("load_scene: give either names or split/every, not both")
        chosen = list(names)
    elif split is None:
        chosen = [s.name for s in index.sources][::every]
    else:
        chosen = _split_of(index, root, split)[::every]
    sources = _named_sources(index, root, chosen)
    workers = max(1, min(4, os.cpu_count() or 1))
    with ThreadPoolExecutor(workers) as pool:  # image decoding releases the GIL
        results = pool.map(lambda s: _load_frame(s, downscale, register_depth), sources)
        frames = [f for f in progress_bar(results, total=len(sources), desc=f"load {root.name}", unit="frame",
                                          leave=False, disable=None if len(sources) >= 50 else True) if f is not None]
    if not frames:
        raise ValueError(f"{root}: no frame with valid depth" + (f" in split {split!r}" if split else ""))
    loaded = {f.name for f in frames}
    splits = {}
    for k, names in index.splits.items():
        kept = [n for n in names if n in loaded]
        if kept:
            splits[k] = kept
    if len(frames) < len(sources):
        log.warning("%s: skipped %d of %d frames without valid depth", root, len(sources) - len(frames),
                    len(sources))
    log.info("loaded %d frames (%s layout, %dx%d) from %s", len(frames), layout, frames[0].hw[1],
             frames[0].hw[0], root)
    return Scene(root, frames, splits, layout)


# ----------------------------------------------------------------------------------------------
# bounds


def scene_bounds(frames: list[Frame], *, percentile: float = 1.0, margin: float = 0.1,
                 max_points_per_frame: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounding box of the frames' back-projected valid depth, in world metres.

    Args:
        frames: frames to use (typically the training split).
        percentile: per axis, ``lo`` is the ``percentile``-th and ``hi`` the ``(100 - percentile)``-th
            percentile of the points (robust to stray depth); 0 gives the exact min/max.
        margin: metres added on every side.
        max_points_per_frame: valid pixels are subsampled (regular stride) to at most this many.

    Returns:
        ``(lo [3], hi [3])`` float64.
    """
    if not frames:
        raise ValueError("scene_bounds: no frames")
    if not 0.0 <= percentile < 50.0:
        raise ValueError(f"scene_bounds: percentile must be in [0, 50), got {percentile}")
    pts = []
    for f in frames:
        p = backproject(f.depth, f.K, f.c2w)[f.valid]
        pts.append(p[:: max(1, math.ceil(len(p) / max_points_per_frame))])
    P = np.concatenate(pts).astype(np.float64)
    if len(P) == 0:
        raise ValueError("scene_bounds: the frames have no valid depth")
    lo = np.percentile(P, percentile, axis=0) - margin
    hi = np.percentile(P, 100.0 - percentile, axis=0) + margin
    return lo, hi
