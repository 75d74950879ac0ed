"""E-SCRNet's checkpoints and predictions: ``fastunc scr predict``.

A checkpoint (``RUN/checkpoint.pt``, written by :mod:`fastunc.scr_train`) is self-describing: net
weights and config, the train config, the scene centre, the optimiser and RNG state. The net predicts
scene coordinates (and, with the evidential head, their uncertainties) on the output grid of stride
:data:`fastunc.scr_data.STRIDE`. Used by the trainer, the localizer (:mod:`fastunc.localize`) and the
view selection (:mod:`fastunc.select`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from .io import atomic_save_npz, atomic_torch_save, atomic_write_png, read_torch
from .progress import progress_bar
from .scr_data import STRIDE, crop_hw, load_frames
from .scr_net import NetConfig, SCRNet
from .threads import torch_threads

__all__ = ["CKPT_FORMAT", "CKPT_VERSION", "PredictConfig", "save_checkpoint", "checkpoint_path", "load_checkpoint",
           "predict_frame", "uncertainty_preview", "run_predict"]

log = logging.getLogger(__name__)

CKPT_FORMAT = "fastunc.scr"
CKPT_VERSION = 1


@dataclass
class PredictConfig:
    """``fastunc scr predict``."""

    run: str  # run folder or checkpoint file
    scene: str  # scene folder
    out: str = ""  # output folder ("" = RUN/predict-SPLIT)
    split: str = "test"  # split to predict
    every: int = 1  # every K-th frame
    downscale: int = 0  # 0 = the checkpoint's training downscale
    previews: bool = True  # write inferno PNG previews of the uncertainties
    threads: int = 0  # torch CPU threads (0 = FASTUNC_THREADS or the available cores)


def save_checkpoint(path: str | Path, payload: dict) -> None:
    """Atomic ``torch.save`` (:func:`fastunc.io.atomic_torch_save`)."""
    atomic_torch_save(path, payload)


def checkpoint_path(run: str | Path) -> Path:
    """``RUN/checkpoint.pt`` of a run folder, or ``run`` itself when it is a checkpoint file."""
    p = Path(run)
    return p / "checkpoint.pt" if p.is_dir() else p


def load_checkpoint(run: str | Path) -> tuple[SCRNet, dict]:
    """Rebuild the net of a run folder or checkpoint file from its own contents.

    Returns:
        ``(net, ckpt)`` with the net in eval mode; ``ckpt`` holds ``center`` [3], ``train_config``,
        ``net_config``, ``step`` and the optimiser state.

    Raises:
        FileNotFoundError / ValueError naming the file when it is missing, unreadable or not a
        fastunc SCR checkpoint.
    """
    path = checkpoint_path(run)
    if not path.exists():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    ckpt = read_torch(path)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CKPT_FORMAT:
        raise ValueError(f"{path}: not a fastunc SCR checkpoint (format tag missing)")
    if ckpt.get("version") != CKPT_VERSION:
        raise ValueError(f"{path}: checkpoint version {ckpt.get('version')}, this fastunc reads {CKPT_VERSION}")
    try:
        net = SCRNet(NetConfig(**ckpt["net_config"]))
        net.load_state_dict(ckpt["state_dict"])
    except (KeyError, TypeError, RuntimeError) as e:
        raise ValueError(f"{path}: checkpoint does not match the SCRNet architecture ({e})") from None
    net.eval()
    return net, ckpt


def predict_frame(net: SCRNet, rgb: np.ndarray, center) -> dict[str, np.ndarray]:
    """Predict one image: world coordinates and (evidential head) uncertainties on the output grid.

    Args:
        net: an :class:`SCRNet` in eval mode.
        rgb: [H, W, 3] uint8 (cropped to a multiple of 8 here, from the top-left so K is unchanged).
        center: [3] scene centre of the checkpoint.

    Returns:
        ``coords`` [h, w, 3] float32 world coordinates (m), ``pixels`` [h, w, 2] float64 cell centres
        (x, y) in input pixels, and for the evidential head ``epistemic`` / ``aleatoric`` [h, w, 3].
    """
    H, W = crop_hw(*rgb.shape[:2])
    x = torch.from_numpy(np.ascontiguousarray(rgb[:H, :W].transpose(2, 0, 1)))[None].float()
    out = net.predict(x.contiguous(memory_format=torch.channels_last))
    res = {k: v[0].permute(1, 2, 0).numpy().astype(np.float32) for k, v in out.items()}
    res["coords"] = res["coords"] + np.asarray(center, np.float32)
    res["pixels"] = SCRNet.cell_centers(H // STRIDE, W // STRIDE)
    return res


def uncertainty_preview(unc_hw3: np.ndarray, lo: float, hi: float, scale: int = STRIDE) -> np.ndarray:
    """Inferno RGB preview of the mean-over-xyz uncertainty on a log scale between ``lo`` and ``hi``."""
    u = np.log10(np.maximum(unc_hw3.mean(-1), 1e-12))
    u8 = np.clip((u - lo) / max(hi - lo, 1e-6) * 255.0, 0, 255).astype(np.uint8)
    img = cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO)[..., ::-1]
    return cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)


def run_predict(cfg: PredictConfig) -> Path:
    """Write ``<name>.scr.npz`` per frame (coords, epistemic, aleatoric, pixels) and inferno previews."""
    torch_threads(cfg.threads)
    net, ckpt = load_checkpoint(cfg.run)
    tc = ckpt["train_config"]
    frames = load_frames(cfg.scene, cfg.split, cfg.every, cfg.downscale or int(tc["downscale"]))
    out = Path(cfg.out) if cfg.out else checkpoint_path(cfg.run).parent / f"predict-{cfg.split}"
    out.mkdir(parents=True, exist_ok=True)
    preds = []
    for fr in progress_bar(frames, desc="scr predict", unit="frame"):
        res = predict_frame(net, fr.rgb, ckpt["center"])
        atomic_save_npz(out / f"{fr.name}.scr.npz", **res)
        preds.append((fr.name, res))
    if cfg.previews and net.evidential:
        for key in ("epistemic", "aleatoric"):
            logs = np.log10(np.maximum(np.concatenate([r[key].mean(-1).ravel() for _, r in preds]), 1e-12))
            lo, hi = np.percentile(logs, [1, 99])
            for name, r in preds:
                atomic_write_png(out / f"{name}.{key}.png", uncertainty_preview(r[key], lo, hi))
    log.info("predict: %d frames → %s", len(preds), out)
    return out
