"""``fastunc scr train|predict``: the command line of E-SCRNet's training (:mod:`fastunc.scr_train`) and
prediction (:mod:`fastunc.scr_predict`). The training's learning curve (``RUN/curve.jsonl``) is scored
by localizing the ``--eval-split`` frames (:func:`fastunc.localizer.learning_curve_point`), as in the
pipeline's ``scr`` stage.
"""

from __future__ import annotations

import argparse

from .localizer import learning_curve_point
from .scr_predict import PredictConfig, run_predict
from .scr_schedule import RULES
from .scr_train import SPARSE_FRAMES, SPARSE_RESTARTS, TrainConfig, run_train

__all__ = ["register_cli"]


def _train_cmd(args: argparse.Namespace) -> int:
    d = TrainConfig(scene="")
    cfg = TrainConfig(
        scene=args.scene, out=args.out, split=args.split, every=args.every, downscale=args.downscale,
        extra=args.extra or [], loss=args.loss, lam=args.lam, steps=args.steps,
        restart=(0.0 if args.init else d.restart) if args.restart is None else args.restart, restarts=args.restarts,
        minutes=args.minutes, batch_size=args.batch_size, batch_images=args.batch_images, lr=args.lr, width=args.width, init=args.init or "",
        resume=args.resume, seed=args.seed, threads=args.threads,
        max_color_var=args.max_color_var, max_depth_var=args.max_depth_var, min_opacity=args.min_opacity,
        view_geometry=args.view_geometry, real_fraction=args.real_fraction, l1_warmup=args.l1_warmup,
        view_color_tol=args.view_color_tol, view_color_frames=args.view_color_frames,
        eval_split=args.eval_split, eval_every=args.eval_every, compile=args.compile, precision=args.precision,
        aug_rotation_deg=args.aug_rotation_deg, aug_scale=args.aug_scale, aug_shift=args.aug_shift,
        crop=args.crop, stop=args.stop, val_frames=args.val_frames, freeze=args.freeze,
    )
    run_train(cfg, curve_point=learning_curve_point)
    return 0


def _predict_cmd(args: argparse.Namespace) -> int:
    run_predict(PredictConfig(run=args.run, scene=args.scene, out=args.out or "", split=args.split,
                              every=args.every, threads=args.threads))
    return 0


def register_cli(subparsers) -> None:
    """``fastunc scr train|predict``."""
    d = TrainConfig(scene="")
    scr = subparsers.add_parser("scr", help="scene coordinate regression (E-SCRNet): train, predict")
    sub = scr.add_subparsers(dest="scr_command", metavar="SUBCOMMAND", required=True)

    t = sub.add_parser("train", help="train E-SCRNet (or the L1 SCRNet baseline) on a scene")
    t.add_argument("scene", help="scene folder")
    t.add_argument("--out", default=d.out, help="run folder (default %(default)s)")
    t.add_argument("--split", default=d.split)
    t.add_argument("--every", type=int, default=d.every, help="every K-th frame (default %(default)s)")
    t.add_argument("--downscale", type=int, default=d.downscale,
                   help="image downscale (default: auto, images about 320 px wide: 2 for 640x480, 1 for 160x120)")
    t.add_argument("--extra", action="append", metavar="RENDER_DIR|SELECTION.json",
                   help="add rendered views: a render-stage folder (all views) or a `fastunc select` "
                   "selection file (its selected views); repeatable")
    t.add_argument("--loss", choices=("evidential", "l1"), default=d.loss)
    t.add_argument("--lam", type=float, default=d.lam, help="NIG evidence regulariser λ")
    t.add_argument("--steps", type=int, default=d.steps, help="steps of the first LR cycle")
    t.add_argument("--restart", type=float, default=None,
                   help=f"a second LR cycle of RESTART × steps steps (fresh Adam, no L1 phase) after the first; "
                        f"0 = one cycle (default {d.restart}, or 0 with --init: a finetuning is one cycle)")
    t.add_argument("--restarts", type=int, default=d.restarts,
                   help=f"how many warm-restart cycles of RESTART × steps follow the first (default: auto, 1, or "
                        f"{SPARSE_RESTARTS} with fewer than {SPARSE_FRAMES} real frames)")
    t.add_argument("--stop", choices=RULES, default=d.stop,
                   help="cap (default): the whole schedule that --steps, --restart and --restarts set, cosine cycles; "
                        "plateau: each LR cycle holds its peak LR until the error on the validation frames stops "
                        "improving, then decays and ends, and restarts end when one gains nothing, within that cap")
    t.add_argument("--val-frames", type=int, default=d.val_frames,
                   help="validation frames (the plateau rule's signal; logged under either rule): training-split "
                        "frames that --every leaves out (default %(default)s; 0: none, the cap runs)")
    t.add_argument("--minutes", type=float, default=d.minutes, help="wall-clock budget (0: none)")
    t.add_argument("--batch-size", type=int, default=d.batch_size,
                   help="images (or crops) a step (default 0: auto, --batch-images whole images' pixels: 32 with --crop 0.5)")
    t.add_argument("--batch-images", type=float, default=d.batch_images,
                   help="the auto batch: whole images' worth of pixels a step (default %(default)s)")
    t.add_argument("--lr", type=float, default=d.lr)
    t.add_argument("--width", type=int, default=d.width)
    t.add_argument("--init", metavar="CKPT", help="finetune from this run/checkpoint")
    t.add_argument("--resume", action="store_true", help="continue RUN/checkpoint.pt")
    t.add_argument("--seed", type=int, default=d.seed)
    t.add_argument("--threads", type=int, default=d.threads, help="torch CPU threads (default 0: FASTUNC_THREADS or the cores)")
    t.add_argument("--aug-rotation", type=float, default=d.aug_rotation_deg, dest="aug_rotation_deg",
                   help="max in-plane rotation, degrees (default %(default)s)")
    t.add_argument("--aug-scale", type=float, default=d.aug_scale,
                   help="scale drawn log-uniformly in [1/s, s] (default %(default)s)")
    t.add_argument("--aug-shift", type=float, default=d.aug_shift,
                   help="max translation, fraction of the image size (default %(default)s)")
    t.add_argument("--freeze", type=int, default=d.freeze, metavar="N",
                   help="keep the first N convolutions' weights fixed (a finetuning lever; default 0: all train)")
    t.add_argument("--crop", type=float, default=d.crop,
                   help="train on random crops of this fraction of the image side (1: whole images; default 0: auto, "
                   "windows about 160 px wide)")
    t.add_argument("--max-color-var", type=float, default=d.max_color_var)
    t.add_argument("--max-depth-var", type=float, default=d.max_depth_var)
    t.add_argument("--min-opacity", type=float, default=d.min_opacity)
    t.add_argument("--view-geometry", choices=("tsdf", "render"), default=d.view_geometry,
                   help="scene coordinates of rendered views: real depth fused into a TSDF and ray-cast (default), "
                   "or the render's own depth")
    t.add_argument("--view-color-tol", type=float, default=d.view_color_tol,
                   help="with --extra: ignore rendered pixels whose colour differs by more than this (mean |Δ| "
                   "of 0..1 RGB) from each of the view's nearest real frames that sees them (default 0 = off)")
    t.add_argument("--view-color-frames", type=int, default=d.view_color_frames,
                   help="with --view-color-tol: real frames checked per view (default %(default)s)")
    t.add_argument("--real-fraction", type=float, default=d.real_fraction,
                   help="with --extra: share of each batch from the real frames (default %(default)s; 0 = uniform)")
    t.add_argument("--l1-warmup", type=float, default=d.l1_warmup,
                   help="fraction of the steps trained with L1 on the coordinates before the NIG loss")
    t.add_argument("--eval-split", default=d.eval_split,
                   help="split localized for the learning curve RUN/curve.jsonl (default %(default)s; '' = off)")
    t.add_argument("--eval-every", type=int, default=d.eval_every, help="steps between curve points (0: steps/10)")
    t.add_argument("--compile", action="store_true", help="torch.compile the net (no gain measured on 2 AVX2 cores)")
    t.add_argument("--precision", choices=("auto", "fp32", "bf16"), default=d.precision,
                   help="auto: bf16 autocast where the CPU has AVX512-BF16/AMX, else fp32")
    t.set_defaults(func=_train_cmd)

    p = sub.add_parser("predict", help="per-frame coordinate and uncertainty maps (.npz + previews)")
    p.add_argument("run", help="run folder or checkpoint")
    p.add_argument("scene", help="scene folder")
    p.add_argument("--split", default="test")
    p.add_argument("--every", type=int, default=1)
    p.add_argument("--out", help="output folder (default RUN/predict-SPLIT)")
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0 = FASTUNC_THREADS or the cores)")
    p.set_defaults(func=_predict_cmd)
