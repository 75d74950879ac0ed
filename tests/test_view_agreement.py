"""scripts/view_agreement.py: exact views agree with the real frames, a view whose pose is off does not."""

import importlib.util
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from fastunc.demo_scene import demo_intrinsics, demo_trajectories, make_demo_room, render_view
from fastunc.poses import nearest_poses
from fastunc.tsdf import fuse_tsdf

_SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"
_SPEC = importlib.util.spec_from_file_location("view_agreement", _SCRIPTS / "view_agreement.py")
va = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(va)

H, W = 48, 64


def _frame(room, K, c2w, name):
    rgb, depth = render_view(room, K, c2w, H, W, supersample=1)
    return SimpleNamespace(name=name, rgb=rgb, depth=depth, valid=depth > 0, K=K, c2w=c2w)


def test_exact_views_agree_and_a_view_posed_off_does_not():
    room, K = make_demo_room(0), demo_intrinsics(W, H)
    train, test = demo_trajectories(24, 3)
    real = [_frame(room, K, c, f"frame-{200 * i:06d}") for i, c in enumerate(train)]  # regions 0, 2, 4, ...
    tsdf = fuse_tsdf(real, voxel=0.05)
    exact = _frame(room, K, test[0], "frame-000001")
    off = _frame(room, K, test[0], "frame-000002")
    off.c2w = test[0].copy()
    off.c2w[:3, 3] += off.c2w[:3, :3] @ np.array([0.08, 0.0, 0.0])  # its colour rendered 8 cm to the side
    rows = va.view_rows([exact, off], real, tsdf, (0.05, 0.2), n_frames=4, region=100)
    good, bad = rows
    assert good["seen"] > 0.5 and good["agree"]["0.05"] > 0.8
    assert bad["agree"]["0.05"] < good["agree"]["0.05"] - 0.15
    assert good["agree"]["0.2"] >= good["agree"]["0.05"]  # a looser tolerance agrees at least as often
    nearest = int(np.argmin([np.linalg.norm(f.c2w[:3, 3] - test[0][:3, 3]) for f in real]))
    assert good["nearest_m"] == pytest.approx(np.linalg.norm(real[nearest].c2w[:3, 3] - test[0][:3, 3]), abs=0.05)
    assert good["region"] == va.frame_index(real[nearest_poses(np.stack([f.c2w for f in real]), test[0], 1)[0]].name) // 100
    md = va.table({"demo": rows}, (0.05, 0.2), 100)
    assert len(md.splitlines()) == 3 + len({r["region"] for r in rows})  # header, rule, "all", one per region
    assert "| demo | all | 2 |" in md


def test_frame_index_and_cli_errors(capsys):
    assert va.frame_index("frame-000812") == 812 and va.frame_index("cand7") == 7
    with pytest.raises(ValueError, match="no index"):
        va.frame_index("frame-x")
    with pytest.raises(SystemExit):
        va.main(["--scene", "s", "--views", "nopath"])
    assert "expected NAME=PATH" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        va.main(["--scene", "s", "--views", "a=x", "--views", "a=y"])
    assert "given twice" in capsys.readouterr().err
