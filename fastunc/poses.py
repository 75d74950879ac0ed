"""Pose files: read and write ``poses.txt``, and read single-matrix ``*.pose.txt`` files.

``poses.txt`` holds one camera-to-world pose (OpenCV camera axes, metres) per line; ``#`` starts a
comment (whole line or trailing), blank lines are ignored.  Each line is one of

* ``m00 m01 ... m33`` — 16 numbers, the 4x4 matrix row-major (the pose gets the name
  ``pose-000000``, ``pose-000001``, ... by its position among the file's poses);
* ``name m00 ... m33`` — a name, then the 16 numbers;
* ``name tx ty tz qx qy qz qw`` — TUM order: camera centre, then the rotation as a unit quaternion
  (Hamilton, ``qw`` last).  ``name`` can be anything without whitespace, e.g. a TUM timestamp.

Formats may be mixed line by line.  Names must be unique.  Rotations are re-orthonormalised when
within :data:`fastunc.geometry.ROTATION_TOL` of a rotation and refused beyond (error naming the file
and line).  :func:`write_poses` writes the shortest float representation that reads back exactly
(``matrix``) and writes atomically (temporary file + rename).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from .geometry import ROTATION_TOL, check_pose, quat_to_rotmat, rotmat_to_quat
from .io import atomic_write_text

__all__ = ["read_poses", "write_poses", "read_pose_matrix", "read_matrix", "unnamed_pose_name"]

log = logging.getLogger(__name__)


def unnamed_pose_name(i: int) -> str:
    """Name given to the ``i``-th pose of a file whose lines carry no names: ``pose-000000``."""
    return f"pose-{i:06d}"


def _parse_floats(tokens: list[str], where: str) -> np.ndarray:
    try:
        vals = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{where}: malformed pose line: expected numbers, got {' '.join(tokens)!r}")
    if not np.all(np.isfinite(vals)):
        raise ValueError(f"{where}: pose line contains NaN or inf")
    return vals


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def read_poses(path, *, tol: float = ROTATION_TOL) -> tuple[list[str], np.ndarray]:
    """Read a ``poses.txt`` file (formats in the module docstring).

    Args:
        path: the file.
        tol: accepted ``||R^T R - I||_F`` before a rotation is refused.

    Returns:
        names: one per pose, in file order.
        c2w: [N, 4, 4] float64 camera-to-world poses, OpenCV axes, with exact rotations.

    Raises:
        FileNotFoundError: the file does not exist.
        ValueError: a malformed line, NaN/inf, a non-rotation, a duplicate name, or no poses at all
            (messages give ``path:line``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"pose file not found: {path}")
    names: list[str] = []
    poses: list[np.ndarray] = []
    seen: dict[str, int] = {}
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        where = f"{path}:{lineno}"
        n = len(tokens)
        if n == 16 and _is_number(tokens[0]):
            name, vals = unnamed_pose_name(len(poses)), _parse_floats(tokens, where)
            T = vals.reshape(4, 4)
        elif n == 17:
            name, T = tokens[0], _parse_floats(tokens[1:], where).reshape(4, 4)
        elif n == 8:
            name, vals = tokens[0], _parse_floats(tokens[1:], where)
            T = np.eye(4)
            try:
                T[:3, :3] = quat_to_rotmat(vals[3:])
            except ValueError as e:
                raise ValueError(f"{where}: {e}") from None
            T[:3, 3] = vals[:3]
        else:
            raise ValueError(f"{where}: malformed pose line: expected 16 numbers, 'name' + 16 numbers "
                             f"or 'name tx ty tz qx qy qz qw', got {n} fields")
        if name in seen:
            raise ValueError(f"{where}: duplicate pose name {name!r} (first on line {seen[name]})")
        seen[name] = lineno
        names.append(name)
        poses.append(check_pose(T, what=where, tol=tol))
    if not poses:
        raise ValueError(f"{path}: no poses in file")
    return names, np.stack(poses)


def _check_name(name: str) -> str:
    name = str(name)
    if not name or any(c.isspace() for c in name) or "#" in name:
        raise ValueError(f"pose name {name!r} cannot be written: empty, whitespace or '#'")
    # a numeric name (a TUM timestamp) stays unambiguous: lines are told apart by their field count
    return name


def write_poses(path, c2w, names=None, fmt: str = "matrix") -> Path:
    """Write camera-to-world poses to a ``poses.txt`` file, atomically.

    Args:
        path: output file (parent folders are created).
        c2w: [N, 4, 4] (or [4, 4]) camera-to-world poses, OpenCV axes; each rotation is checked.
        names: N names, or None.  With ``fmt="matrix"`` and no names, lines are 16 bare numbers
            (read back as ``pose-000000``, ...); with ``fmt="tum"`` and no names, those default
            names are written.
        fmt: ``"matrix"`` (``[name] m00 ... m33``, row-major, exact) or ``"tum"``
            (``name tx ty tz qx qy qz qw``).

    Returns:
        The path written.
    """
    if fmt not in ("matrix", "tum"):
        raise ValueError(f"write_poses: fmt must be 'matrix' or 'tum', got {fmt!r}")
    c2w = np.asarray(c2w, dtype=np.float64)
    if c2w.ndim == 2:
        c2w = c2w[None]
    if c2w.ndim != 3 or c2w.shape[1:] != (4, 4):
        raise ValueError(f"write_poses: c2w must be [N, 4, 4], got shape {c2w.shape}")
    if names is not None:
        names = [_check_name(n) for n in names]
        if len(names) != len(c2w):
            raise ValueError(f"write_poses: {len(names)} names for {len(c2w)} poses")
        if len(set(names)) != len(names):
            raise ValueError("write_poses: pose names must be unique")
    elif fmt == "tum":
        names = [unnamed_pose_name(i) for i in range(len(c2w))]
    lines = [f"# fastunc poses: camera-to-world, OpenCV camera axes (x right, y down, z forward), "
             f"metres; format {fmt}: "
             + ("[name] 16 numbers row-major" if fmt == "matrix" else "name tx ty tz qx qy qz qw")]
    for i, T in enumerate(c2w):
        T = check_pose(T, what=f"write_poses: pose {i}")
        if fmt == "matrix":
            fields = [repr(float(x)) for x in T.reshape(-1)]
        else:
            fields = [repr(float(x)) for x in np.concatenate([T[:3, 3], rotmat_to_quat(T[:3, :3])])]
        if names is not None:
            fields.insert(0, names[i])
        lines.append(" ".join(fields))
    atomic_write_text(path, "\n".join(lines) + "\n")
    log.debug("wrote %d poses to %s (%s)", len(c2w), path, fmt)
    return Path(path)


def read_matrix(path, shape: tuple[int, int], *, what: str = "matrix") -> np.ndarray:
    """Read a whitespace-separated matrix text file (e.g. ``camera-intrinsics.txt``), float64.

    Raises FileNotFoundError if missing; ValueError naming the file and line for non-numbers, NaN/inf,
    or a wrong number of rows/columns.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} file not found: {path}")
    rows = []
    for lineno, raw in enumerate(path.read_text().splitlines(), start=1):
        tokens = raw.split("#", 1)[0].split()
        if not tokens:
            continue
        where = f"{path}:{lineno}"
        try:
            row = [float(t) for t in tokens]
        except ValueError:
            raise ValueError(f"{where}: malformed {what} line: {raw.strip()!r}") from None
        if len(row) != shape[1]:
            raise ValueError(f"{where}: {what} row must have {shape[1]} numbers, got {len(row)}")
        if not np.all(np.isfinite(row)):
            raise ValueError(f"{where}: {what} contains NaN or inf")
        rows.append(row)
    if len(rows) != shape[0]:
        raise ValueError(f"{path}: {what} must have {shape[0]} rows, got {len(rows)}")
    return np.array(rows, dtype=np.float64)


def read_pose_matrix(path, *, tol: float = ROTATION_TOL) -> np.ndarray:
    """Read a single 4x4 camera-to-world matrix file (7-Scenes ``frame-XXXXXX.pose.txt``): float64
    [4, 4] with the rotation re-orthonormalised (ValueError naming the file beyond ``tol``)."""
    T = read_matrix(path, (4, 4), what="pose")
    return check_pose(T, what=str(path), tol=tol)


def pose_distances(poses_N44, c2w) -> tuple[np.ndarray, np.ndarray]:
    """Camera-centre distances (m) [N] and optical-axis angles (degrees) [N] from each camera of ``poses_N44``
    [N, 4, 4] to ``c2w`` [4, 4] (camera-to-world)."""
    T = np.asarray(poses_N44, np.float64)
    c2w = np.asarray(c2w, np.float64)
    dist = np.linalg.norm(T[:, :3, 3] - c2w[:3, 3], axis=1)
    ang = np.degrees(np.arccos(np.clip(T[:, :3, 2] @ c2w[:3, 2], -1.0, 1.0)))
    return dist, ang


def nearest_poses(poses_N44, c2w, n: int, deg_per_m: float = 100.0) -> np.ndarray:
    """Indices of the ``n`` cameras of ``poses_N44`` [N, 4, 4] nearest to ``c2w`` [4, 4] (camera-to-world),
    nearest first: camera-centre distance (m) plus the angle between the optical axes (degrees) divided
    by ``deg_per_m`` (100: 10° weigh as 10 cm; :func:`pose_distances`)."""
    dist, ang = pose_distances(poses_N44, c2w)
    return np.argsort(dist + ang / deg_per_m, kind="stable")[:n]


def transfer_poses(c2w_M44, src_N44, dst_N44) -> np.ndarray:
    """Cameras posed in one world moved into another by the local correction of the nearest camera.

    ``src_N44`` and ``dst_N44`` [N, 4, 4] are the same N cameras in two worlds (e.g. a field's refined
    training cameras and the scene's own poses, which differ by a few cm that vary along the capture).
    A camera ``c`` of the source world [4, 4] becomes ``dst_i · src_i⁻¹ · c`` with ``i`` its nearest
    source camera (:func:`nearest_poses`): what ``c`` sees in the source world is then where the
    destination world has it. A rigid change of world, ``dst_i = G · src_i`` for all i, maps every
    camera exactly to ``G · c``.

    Args:
        c2w_M44: [M, 4, 4] (or [4, 4]) camera-to-world in the source world.

    Returns:
        [M, 4, 4] (or [4, 4]) float64 camera-to-world in the destination world.
    """
    src = np.asarray(src_N44, np.float64)
    dst = np.asarray(dst_N44, np.float64)
    if src.shape != dst.shape or src.ndim != 3 or src.shape[1:] != (4, 4) or not len(src):
        raise ValueError(f"transfer_poses: src and dst must be the same [N, 4, 4] cameras, got {src.shape} and {dst.shape}")
    c = np.asarray(c2w_M44, np.float64)
    one = c.ndim == 2
    c = c[None] if one else c
    out = np.empty_like(c)
    for k, ck in enumerate(c):
        i = nearest_poses(src, ck, 1)[0]
        out[k] = dst[i] @ np.linalg.inv(src[i]) @ ck
    return out[0] if one else out
