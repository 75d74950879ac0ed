"""Scene layouts: where each frame's files and pose live, and the splits, without reading any image.

:func:`index_scene` recognises four layouts (checked in this order) and lists their frames as
:class:`Source` records; :mod:`fastunc.scene` loads them into :class:`fastunc.scene.Frame` in fastunc's
conventions (camera-to-world 4x4 poses with OpenCV camera axes, metres; z-depth in metres, 0 invalid).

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
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .geometry import check_intrinsics, check_pose, opengl_to_opencv
from .poses import read_matrix, read_pose_matrix, read_poses

__all__ = ["Source", "Index", "LAYOUTS", "detect_layout", "index_scene", "sources_named", "split_of", "pose_of",
           "SEVEN_SCENES_DEPTH_K", "TUM_MAX_DT", "MM"]

log = logging.getLogger(__name__)

# 7-Scenes (Kinect v1) depth camera intrinsics, as in the dataset's camera-intrinsics.txt.
SEVEN_SCENES_DEPTH_K = np.array([[585.0, 0.0, 320.0], [0.0, 585.0, 240.0], [0.0, 0.0, 1.0]])
# TUM RGB-D: depth units per metre, default (ROS) intrinsics, association tolerance in seconds.
TUM_DEPTH_PER_M = 5000.0
TUM_DEFAULT_K = np.array([[525.0, 0.0, 320.0], [0.0, 525.0, 240.0], [0.0, 0.0, 1.0]])
TUM_MAX_DT = 0.02
MM = 1e-3  # metres per millimetre: the depth unit of the frames, 7scenes and (by default) nerfstudio layouts


@dataclass
class Source:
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
class Index:
    """A scene's listing: its layout, one :class:`Source` per frame (file order), and split name -> frame names
    (with ``"all"`` and the ``"train"`` / ``"test"`` aliases)."""

    layout: str
    sources: list[Source]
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


def _index_frames(root: Path) -> Index:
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
        sources.append(Source(name, c, fdir / f"{name}.depth.png", fdir / f"{name}.pose.txt", K, MM, seven))
    names = [s.name for s in sources]
    return Index("frames", sources, _finish_splits(_read_split_files(root, names), names, root))


def _index_7scenes(root: Path) -> Index:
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
            sources.append(Source(f"{seq.name}/{stem}", c, seq / f"{stem}.depth.png",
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
    return Index("7scenes", sources, _finish_splits(splits, all_names, root))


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


def _index_tum(root: Path) -> Index:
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
    sources = [Source(s_rgb[i], root / f_rgb[i], root / f_d[jd[i]], gt_c2w[jg[i]], K, 1.0 / TUM_DEPTH_PER_M)
               for i in range(len(t_rgb)) if jd[i] >= 0 and jg[i] >= 0]
    if not sources:
        raise ValueError(f"{root}: no rgb image has both a depth image and a pose within {TUM_MAX_DT} s")
    if len(sources) < len(t_rgb):
        log.info("%s: %d of %d rgb images associated with depth and pose", root, len(sources), len(t_rgb))
    names = [s.name for s in sources]
    if len(set(names)) != len(names):
        raise ValueError(f"{root / 'rgb.txt'}: duplicate timestamps")
    return Index("tum", sources, _finish_splits(_read_split_files(root, names), names, root))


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


def _index_nerfstudio(json_path: Path) -> Index:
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
        sources.append(Source(name, root / rel, root / fr["depth_file_path"], c2w, K, scale, hw=hw))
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
    return Index("nerfstudio", sources, _finish_splits(splits, names, root))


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


LAYOUTS = ("nerfstudio", "tum", "7scenes", "frames")  # detect_layout checks them in this order
_INDEXERS = {"frames": _index_frames, "7scenes": _index_7scenes, "tum": _index_tum,
             "nerfstudio": _index_nerfstudio}



def pose_of(src: Source) -> np.ndarray:
    """[4, 4] camera-to-world of a frame (its pose file read now if the index deferred it)."""
    return read_pose_matrix(src.pose) if isinstance(src.pose, Path) else src.pose



def index_scene(path) -> tuple[str, Path, Index]:
    """``(layout, root folder, index)`` of a scene (nothing but the listing and pose metadata is read)."""
    layout, where = detect_layout(path)
    return layout, (where.parent if layout == "nerfstudio" else where), _INDEXERS[layout](where)



def sources_named(index: Index, root: Path, names: list[str]) -> list[Source]:
    """The sources of the frames ``names``, in that order; ValueError naming the scene for an unknown name."""
    by_name = {s.name: s for s in index.sources}
    unknown = [n for n in names if n not in by_name]
    if unknown:
        raise ValueError(f"{root}: unknown frame names {unknown[:5]}")
    return [by_name[n] for n in names]



def split_of(index, root: Path, split: str) -> list[str]:
    """The names of ``split`` in a layout index; ValueError naming the scene and the splits it has."""
    if split not in index.splits:
        raise ValueError(f"{root}: no split {split!r}; available: {sorted(index.splits)}")
    return list(index.splits[split])
