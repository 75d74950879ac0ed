"""Atomic file writing (temporary file in the same folder, then ``os.replace``) and image output.

Every output fastunc writes goes through here, so an interrupted job never leaves a
half-written file under its final name.

A write that the OS refuses (disk full, no permission, read-only file system, a file where a folder
belongs, the folder removed meanwhile) raises :class:`OutputError` naming the file meant and the cause,
after removing its temporary file; ``fastunc``'s entry (:func:`fastunc.cli.main`) prints it as one line
(:func:`describe_os_error`) and exits with status 1.  The file under its final name is the previous
complete one (or none), so the stage resumes from its last good checkpoint once the cause is removed.
"""

from __future__ import annotations

import errno
import glob
import io
import json
import logging
import os
import tempfile
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

__all__ = ["OutputError", "describe_os_error", "make_dirs", "remove_stale_temps", "atomic_write_bytes", "atomic_write_text", "atomic_write_json", "atomic_torch_save",
           "atomic_save_npz", "atomic_write_png", "read_json", "read_torch", "checkpoint_tensors"]


def _file_mode() -> int:
    """The mode a plain ``open(path, "w")`` would give (0666 minus the umask); mkstemp uses 0600."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


class OutputError(OSError):
    """An output could not be written: ``path`` is the file (or folder) meant, ``cause`` the OS's error.

    ``str()`` is the one-line message the CLI prints: ``cannot write PATH: CAUSE; what to do``."""

    def __init__(self, path, cause: OSError):
        super().__init__(cause.errno, cause.strerror, str(path))
        self.path, self.cause = Path(path), cause

    def __reduce__(self):  # through multiprocessing (the sweep's local engine) with its own arguments
        return OutputError, (self.path, self.cause)

    def __str__(self) -> str:
        return describe_os_error(self.cause, self.path)


_ADVICE = {
    errno.ENOSPC: "free some space or choose another output folder",
    errno.EDQUOT: "free some space or choose another output folder",
    errno.EACCES: "make the folder writable or choose another output folder",
    errno.EPERM: "make the folder writable or choose another output folder",
    errno.EROFS: "choose an output folder on a writable file system",
    errno.ENOTDIR: "move that file away or choose another output folder",
    errno.EEXIST: "move that file away or choose another output folder",
    errno.EISDIR: "move that folder away or choose another output path",
    errno.ENOENT: "keep the output folder in place while the command runs",
}


def _in_the_way(path: Path) -> Path | None:
    """The nearest existing ancestor of ``path`` (or ``path`` itself) that is not a folder."""
    for p in (path, *path.parents):
        if p.exists() or p.is_symlink():
            return None if p.is_dir() or p == path else p
    return None


def describe_os_error(e: OSError, path=None) -> str:
    """One line for an OS error while writing ``path`` (default ``e.filename``): what, why, what to do.

    E.g. ``cannot write runs/a/checkpoint.pt: no space left on device; free some space or choose another
    output folder, then run the command again (with --resume where it has one: it continues from the last
    checkpoint)``."""
    advice_tail = "then run the command again (with --resume where it has one: it continues from the last checkpoint)"
    if path is None and not e.filename:  # an OS error that names no file: its own words
        return f"{str(e) or type(e).__name__}; {_ADVICE.get(e.errno, 'fix the cause')}, {advice_tail}"
    path = Path(path if path is not None else e.filename)
    cause = (e.strerror or str(e)).rstrip(".").lower() if e.errno else str(e)
    if e.errno in (errno.ENOTDIR, errno.EEXIST):
        block = _in_the_way(path)
        if block is not None:
            cause = f"{block} is a file, not a folder"
        elif path.exists() and not path.is_dir() and e.errno == errno.EEXIST:
            cause = f"{path} is a file, not a folder"
    elif e.errno == errno.ENOENT:  # a vanished folder, or one that exists but takes no new files (procfs, a mount)
        cause = f"its folder {path.parent} is gone" if not path.parent.is_dir() else \
            f"its folder {path.parent} takes no new files ({cause})"
    elif e.errno in (errno.EACCES, errno.EPERM):
        cause = f"permission denied ({cause})" if "permission" not in cause else cause
    return f"cannot write {path}: {cause}; {_ADVICE.get(e.errno, 'fix the cause')}, {advice_tail}"


def make_dirs(path) -> Path:
    """``mkdir -p path`` for an output folder; an OS refusal is an :class:`OutputError` naming it."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputError(path, e) from e
    return path


def remove_stale_temps(folder, names=None) -> list[Path]:
    """Remove the temporary files an interrupted :func:`atomic_write_bytes` left in ``folder`` (a SIGKILL
    mid-write cannot clean up): ``.NAME.XXXXXXXX.tmp`` beside each ``NAME``; with ``names``, only those of these
    file names (a command that writes into a folder it shares, e.g. ``fastunc select`` into the render folder).
    Call it when a stage resumes into its own folder, before it writes; logs and returns what was removed."""
    removed = []
    patterns = [".*.tmp"] if names is None else [f".{glob.escape(n)}.*.tmp" for n in names]
    for p in (q for pat in patterns for q in Path(folder).glob(pat)):
        if p.is_file():
            p.unlink(missing_ok=True)
            removed.append(p)
            log.info("removed %s, left by an interrupted write", p)
    return removed


def atomic_write_bytes(path, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically; parent folders are created.

    Raises:
        OutputError: the OS refused (module docstring); no temporary file is left behind.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.fchmod(fd, _file_mode())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as e:
        if tmp is not None:
            try:
                Path(tmp).unlink(missing_ok=True)
            except OSError:  # its folder went away or became unwritable: nothing left to remove there
                pass
        if isinstance(e, OSError) and not isinstance(e, OutputError):
            raise OutputError(path, e) from e
        raise
    return path


def atomic_write_text(path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def _jsonable(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    if isinstance(o, tuple):
        return list(o)
    raise TypeError(f"not JSON-serialisable: {type(o).__name__}")


def atomic_write_json(path, obj) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, default=_jsonable) + "\n")


def read_json(path) -> dict:
    """Read a JSON file; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}: invalid JSON ({e.msg})") from None


def atomic_torch_save(path, obj) -> Path:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return atomic_write_bytes(path, buf.getvalue())


def read_torch(path):
    """``torch.load`` of one of our own checkpoints onto the CPU; a corrupt or foreign file gives a
    ``ValueError`` naming it (torch raises many exception types for those)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such file")
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unpickling failure is a bad file
        raise ValueError(f"{path}: unreadable checkpoint ({type(e).__name__}: {e})") from None


def checkpoint_tensors(obj, prefix: str = "") -> dict:
    """Every tensor in a (nested dict / list) checkpoint as ``{path: tensor}``, paths like
    ``prefix.state_dict.conv1.weight`` or ``prefix.optimizer.state.0.exp_avg`` (what a bit-for-bit
    comparison of two runs walks)."""
    import torch

    if isinstance(obj, torch.Tensor):
        return {prefix: obj}
    items = obj.items() if isinstance(obj, dict) else enumerate(obj) if isinstance(obj, (list, tuple)) else ()
    return {k: v for name, sub in items for k, v in checkpoint_tensors(sub, f"{prefix}.{name}" if prefix else
                                                                        str(name)).items()}


def atomic_save_npz(path, **arrays) -> Path:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    return atomic_write_bytes(path, buf.getvalue())


def atomic_write_png(path, image: np.ndarray) -> Path:
    """Write an RGB uint8 [H, W, 3], grey uint8 [H, W] or uint16 [H, W] image as PNG."""
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = img[..., ::-1]  # RGB -> BGR for OpenCV
    ok, enc = cv2.imencode(".png", np.ascontiguousarray(img))
    if not ok:
        raise ValueError(f"{path}: could not encode PNG from array of shape {img.shape} dtype {img.dtype}")
    return atomic_write_bytes(path, enc.tobytes())
