"""The per-training-frame corrections a fit learns, and how novel cameras use them.

With ``appearance = "affine"`` a fit learns a colour transform per training frame (:class:`FrameColorAffine`), and
with ``pose_refine`` a camera correction per frame (:class:`FramePoseCorrection`); the losses, regularisers and
reasons are in :mod:`fastunc.fit`'s docstring. Both are stored in the run's checkpoint (``ck["appearance"]``,
``ck["poses"]``, in the order of ``ck["train_frames"]``). What a novel camera takes from them: the refined training
cameras (:func:`run_train_poses`, :func:`train_cameras`), a camera moved between the scene's world and the field's
(:func:`transfer_to_world`), and the colour transform of its nearest training cameras (:func:`nearest_appearance`).
Functions that take ``fcfg`` need only its ``scene`` (a :class:`fastunc.fit.FitConfig`).

Poses are camera-to-world 4x4, OpenCV axes, metres; colours linear [0, 1] RGB as rendered.
"""

from __future__ import annotations

import logging

import numpy as np
import torch

__all__ = ["FrameColorAffine", "FramePoseCorrection", "so3_exp", "run_train_poses", "train_cameras",
           "transfer_to_world", "nearest_appearance", "APPEARANCE_NEIGHBOURS"]

log = logging.getLogger(__name__)


class FrameColorAffine(torch.nn.Module):
    """Per-training-frame affine colour transform ``C' = A_i C + b_i`` (exposure, white balance).

    Parameters ``A`` [N, 3, 3] and ``b`` [N, 3] (``N`` training frames in :class:`fastunc.fit_data.RayData` order),
    initialised to the identity.  The transforms applied are *centred*: ``A_i = I + A[i] - mean(A)``,
    ``b_i = b[i] - mean(b)``, so they average to the identity over the frames.  Without that the
    field and the transforms can trade a common colour shift freely and the field's own (neutral)
    colour drifts: on RedKitchen the uncentred form lost 1.4 dB of raw test PSNR while gaining 0.6 dB
    after an affine fit (docs/BENCHMARKS.md).  Colours are linear [0, 1] RGB as rendered.

    ``centred=False`` applies ``A[i]``, ``b[i]`` as they are: frames fitted independently against a
    frozen field (``fastunc eval --align-steps``), where there is no common shift to trade."""

    def __init__(self, n_frames: int, centred: bool = True):
        super().__init__()
        self.centred = centred
        self.A = torch.nn.Parameter(torch.eye(3).repeat(n_frames, 1, 1))
        self.b = torch.nn.Parameter(torch.zeros(n_frames, 3))

    def transforms(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The applied transforms: ``A`` [N, 3, 3] and ``b`` [N, 3] (centred: mean I and 0)."""
        if not self.centred:
            return self.A, self.b
        eye = torch.eye(3, dtype=self.A.dtype)
        return eye + self.A - self.A.mean(0, keepdim=True), self.b - self.b.mean(0, keepdim=True)

    def forward(self, color_R3: torch.Tensor, img_R: torch.Tensor) -> torch.Tensor:
        """[R, 3] colours of rays from frames ``img_R`` [R] -> [R, 3] in those frames' appearance."""
        A, b = self.transforms()
        return torch.einsum("rij,rj->ri", A[img_R], color_R3) + b[img_R]

    def penalty(self) -> torch.Tensor:
        """Mean over frames of |A_i - I|_F^2 + |b_i|^2 of the centred transforms (0 at the identity)."""
        A, b = self.transforms()
        eye = torch.eye(3, dtype=A.dtype)
        return ((A - eye) ** 2).sum((1, 2)).mean() + (b ** 2).sum(1).mean()


def so3_exp(omega_N3: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [N, 3, 3] of axis-angle vectors [N, 3] (Rodrigues; exact gradient at 0)."""
    th2 = (omega_N3 ** 2).sum(-1, keepdim=True)[..., None]  # [N, 1, 1]
    small = th2 < 1e-8
    th2s = torch.where(small, torch.ones_like(th2), th2)
    th = th2s.sqrt()
    a = torch.where(small, 1.0 - th2 / 6.0, torch.sin(th) / th)
    b = torch.where(small, 0.5 - th2 / 24.0, (1.0 - torch.cos(th)) / th2s)
    wx, wy, wz = omega_N3.unbind(-1)
    z = torch.zeros_like(wx)
    W = torch.stack([z, -wz, wy, wz, z, -wx, -wy, wx, z], -1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=omega_N3.dtype, device=omega_N3.device)
    return eye + a * W + b * (W @ W)


class FramePoseCorrection(torch.nn.Module):
    """Per-training-frame camera refinement: a rotation ``R(ω_i)`` about the camera centre and a
    translation ``τ_i`` (world axes, metres), ``c2w'_i = [R(ω_i) R_i | t_i + τ_i]``.

    Parameters ``omega`` and ``tau`` [N, 3] (``N`` training frames in :class:`fastunc.fit_data.RayData` order), zero
    at the start.  Like :class:`FrameColorAffine` the applied corrections are *centred* (the mean
    ω and τ over the frames are subtracted), so the frames cannot drift together and the world frame
    stays the one of the input poses (renders at the scene's poses still line up).

    ``centred=False`` applies ``omega[i]``, ``tau[i]`` as they are: held-out cameras aligned one by one to a
    frozen field (``fastunc eval --align-steps``), which has its world already."""

    def __init__(self, n_frames: int, centred: bool = True):
        super().__init__()
        self.centred = centred
        self.omega = torch.nn.Parameter(torch.zeros(n_frames, 3))
        self.tau = torch.nn.Parameter(torch.zeros(n_frames, 3))

    def corrections(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The applied corrections: ``omega`` [N, 3] (radians) and ``tau`` [N, 3] (metres); centred: mean 0."""
        if not self.centred:
            return self.omega, self.tau
        return self.omega - self.omega.mean(0, keepdim=True), self.tau - self.tau.mean(0, keepdim=True)

    def forward(self, origins_R3: torch.Tensor, dirs_R3: torch.Tensor, img_R: torch.Tensor):
        """Rays [R, 3] of frames ``img_R`` [R] -> the corrected cameras' rays (origins, unit dirs)."""
        w, t = self.corrections()
        R = so3_exp(w)[img_R]
        return origins_R3 + t[img_R], torch.einsum("rij,rj->ri", R, dirs_R3)

    def penalty(self) -> torch.Tensor:
        """Mean over frames of |ω_i|^2 + |τ_i|^2 of the centred corrections."""
        w, t = self.corrections()
        return (w ** 2).sum(1).mean() + (t ** 2).sum(1).mean()

    @torch.no_grad()
    def refined(self, c2w_M44: torch.Tensor, frames_M: torch.Tensor | None = None) -> torch.Tensor:
        """The corrected camera-to-world poses [M, 4, 4] of input poses of training frames
        ``frames_M`` (indices; default all N frames in order)."""
        w, t = self.corrections()
        if frames_M is not None:
            w, t = w[frames_M], t[frames_M]
        out = c2w_M44.clone()
        out[:, :3, :3] = so3_exp(w.to(c2w_M44.dtype)) @ c2w_M44[:, :3, :3]
        out[:, :3, 3] = c2w_M44[:, :3, 3] + t.to(c2w_M44.dtype)
        return out

    @torch.no_grad()
    def moved(self) -> dict:
        """How far the corrections moved the cameras: mean/max translation (cm) and rotation (°)."""
        w, t = self.corrections()
        tn, wn = 100.0 * t.norm(dim=1), torch.rad2deg(w.norm(dim=1))
        return {"mean_cm": float(tn.mean()), "max_cm": float(tn.max()),
                "mean_deg": float(wn.mean()), "max_deg": float(wn.max())}


def run_train_poses(ck: dict, names: list[str], c2w_N44: np.ndarray) -> np.ndarray:
    """The cameras a fit run trained with, for frames ``names`` whose scene poses are ``c2w_N44``
    [N, 4, 4]: the refined poses where the run refined them (``pose_refine``), else the scene's."""
    if "poses" not in ck:
        return np.asarray(c2w_N44)
    index = {n: i for i, n in enumerate(ck["train_frames"])}
    missing = [n for n in names if n not in index]
    if missing:
        raise ValueError(f"run_train_poses: {missing[:3]} are not training frames of this run")
    pc = FramePoseCorrection(len(index))
    pc.load_state_dict(ck["poses"])
    sel = torch.tensor([index[n] for n in names], dtype=torch.long)
    return pc.refined(torch.from_numpy(np.array(c2w_N44, dtype=np.float64)), sel).numpy()


def train_cameras(fcfg, ck: dict) -> tuple[list[str], np.ndarray, np.ndarray]:
    """A fit run's training frames: ``(names, scene poses [N, 4, 4], the cameras it trained with
    [N, 4, 4])`` — the two pose sets are the same unless the run refined its cameras."""
    from .scene import scene_poses

    names = list(ck["train_frames"])
    own = scene_poses(fcfg.scene, names)  # the poses alone: no image is read
    return names, own, run_train_poses(ck, names, own)


def transfer_to_world(fcfg, ck: dict, c2w_M44: np.ndarray, to: str) -> np.ndarray | None:
    """Cameras moved between the scene's world and the field's own, for a fit that refined its cameras.

    ``pose_refine`` moves the training cameras by a few cm that vary along the capture, so the field
    lives in a world a few cm off the scene's, differently in each region.  ``to="scene"`` takes
    cameras of the field's world (candidates, rendered views) to the scene's; ``to="field"`` takes
    the scene's (held-out frames) to where the field has them; both by the correction of the
    nearest training camera (:func:`fastunc.poses.transfer_poses`).

    Args:
        c2w_M44: [M, 4, 4] camera-to-world poses.

    Returns:
        [M, 4, 4] float64, or ``None`` when the fit did not refine its cameras (one world).
    """
    from .poses import transfer_poses

    if to not in ("scene", "field"):
        raise ValueError(f"transfer_to_world: to must be 'scene' or 'field', got {to!r}")
    if "poses" not in ck:
        return None
    _, own, refined = train_cameras(fcfg, ck)
    src, dst = (refined, own) if to == "scene" else (own, refined)
    out = transfer_poses(c2w_M44, src, dst)
    shift = np.linalg.norm(out[:, :3, 3] - np.asarray(c2w_M44)[:, :3, 3], axis=1)
    log.info("the fit refined its cameras: %d poses moved into the %s's world by %.1f cm (mean; max %.1f)",
             len(out), to, 100 * shift.mean(), 100 * shift.max())
    return out


APPEARANCE_NEIGHBOURS = 3  # training cameras averaged by nearest_appearance (1 and 8: level, RESULTS.md)


def nearest_appearance(fcfg, ck: dict, c2w_M44: np.ndarray, world: str,
                       n: int | None = None) -> tuple[np.ndarray, np.ndarray] | None:
    """Colour transforms for novel cameras: the mean of their ``n`` nearest training frames' transforms
    (``n`` default :data:`APPEARANCE_NEIGHBOURS`).

    A camera's colour, ``A C + b`` of the rendered ``C`` (linear [0, 1] RGB, as
    :class:`FrameColorAffine`), then looks as the training frames that saw the same part of the scene
    did.  Nearness is :func:`fastunc.poses.nearest_poses` (centre distance + axis angle) to the
    training cameras of ``world``: ``"scene"`` (the scene's poses; held-out frames) or ``"field"``
    (the refined ones; candidates).  No information beyond the camera's pose is used.

    Args:
        c2w_M44: [M, 4, 4] camera-to-world poses.

    Returns:
        ``(A [M, 3, 3], b [M, 3])`` float32, or ``None`` when the fit learned no per-frame appearance.
    """
    from .poses import nearest_poses

    n = APPEARANCE_NEIGHBOURS if n is None else n
    if world not in ("scene", "field"):
        raise ValueError(f"nearest_appearance: world must be 'scene' or 'field', got {world!r}")
    if n < 1:
        raise ValueError(f"nearest_appearance: n must be >= 1, got {n}")
    if "appearance" not in ck:
        return None
    app = FrameColorAffine(len(ck["train_frames"]))
    app.load_state_dict(ck["appearance"])
    A, b = (t.detach().numpy() for t in app.transforms())
    _, own, refined = train_cameras(fcfg, ck)
    cams = own if world == "scene" else refined
    idx = np.stack([nearest_poses(cams, c, n) for c in np.asarray(c2w_M44)])  # [M, n]
    return A[idx].mean(1).astype(np.float32), b[idx].mean(1).astype(np.float32)
