"""Scenes in: the :class:`Frame` / :class:`Scene` types, loading, registration, downscaling, and scene bounds.

Every stage reads posed RGB-D data through :func:`load_scene`. The four layouts it recognises (nerfstudio,
TUM RGB-D, original 7-Scenes, fastunc's ``frames`` folder: that of ``../shared/data/7scenes-redkitchen`` and the
demo scene) and the split files and aliases are described in :mod:`fastunc.scene_layouts`, which indexes them
without reading an image; this module reads the images and converts them to fastunc's conventions at the edge —
camera-to-world 4x4 poses with OpenCV camera axes (x right, y down, z forward) in metres, z-depth in metres with
0 marking invalid pixels, pixel centres at ``(u + 0.5, v + 0.5)``.  Depth: uint16 images, 0 and 65535 are invalid.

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

import logging
import math
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .geometry import backproject, project, scale_intrinsics, transform_points
from .scene_layouts import Source, index_scene, pose_of, sources_named, split_of
from .progress import progress_bar

__all__ = [
    "Frame",
    "Scene",
    "load_scene",
    "split_names",
    "scene_poses",
    "evenly_spaced",
    "load_spaced",
    "scene_bounds",
    "register_depth_to_color",
    "downscale_frame",
    "read_rgb",
    "read_depth",
    "SEVEN_SCENES_COLOR_K",
    "SEVEN_SCENES_DEPTH_TO_COLOR",
]

log = logging.getLogger(__name__)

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
# loading


def scene_poses(path, names: list[str]) -> np.ndarray:
    """[N, 4, 4] camera-to-world poses of the frames ``names`` of a scene, in that order, without
    decoding any image (poses do not depend on ``downscale``); ValueError for an unknown name."""
    _, root, index = index_scene(path)
    return np.stack([pose_of(s) for s in sources_named(index, root, list(names))])


def _load_frame(src: Source, downscale: int, register: bool | str) -> Frame | None:
    """Read one frame; None (with a warning) when its depth is entirely invalid."""
    rgb = read_rgb(src.rgb)
    depth = read_depth(src.depth, src.depth_scale)
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"RGB/depth size mismatch for frame {src.name!r}: {src.rgb} is "
                         f"{rgb.shape[1]}x{rgb.shape[0]}, {src.depth} is {depth.shape[1]}x{depth.shape[0]}")
    if src.hw is not None and rgb.shape[:2] != src.hw:
        raise ValueError(f"{src.rgb}: image is {rgb.shape[1]}x{rgb.shape[0]} but transforms.json says "
                         f"w={src.hw[1]}, h={src.hw[0]}")
    c2w = pose_of(src)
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


def split_names(path, split: str) -> list[str]:
    """Frame names of ``split`` of the scene at ``path``, in order, without reading any image.

    Raises:
        FileNotFoundError: missing folder or layout.  ValueError: unknown ``split``."""
    _, root, index = index_scene(path)
    return split_of(index, root, split)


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
    layout, root, index = index_scene(path)
    if register_depth is True and layout not in ("frames", "7scenes"):
        raise ValueError(f"{root}: register_depth=True applies to 7-Scenes data only (layout {layout!r})")
    if names is not None:
        if split is not None or every != 1:
            raise ValueError("load_scene: give either names or split/every, not both")
        chosen = list(names)
    elif split is None:
        chosen = [s.name for s in index.sources][::every]
    else:
        chosen = split_of(index, root, split)[::every]
    sources = sources_named(index, root, chosen)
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
