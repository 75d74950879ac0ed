"""fastunc.plots: every figure as PNG + PDF in the house colours; CDFs stay under 100 % with failures;
bad curves are refused with the curve's name."""

import imageio.v3 as iio
import numpy as np
import pytest

from fastunc.geometry import look_at
from fastunc.plots import (COLORS, _ecdf, _up_frame, plot_cdf, plot_learning_curve, plot_sparsification,
                           plot_trajectory)


def _rgb(hex_color: str) -> np.ndarray:
    return np.array([int(hex_color[i : i + 2], 16) for i in (1, 3, 5)])


def _pixels_of(png, hex_color: str, tol: int = 12) -> int:
    img = iio.imread(png)[..., :3].astype(int)
    return int((np.abs(img - _rgb(hex_color)).max(-1) <= tol).sum())


def _check_pair(png):
    assert png.suffix == ".png" and png.is_file()
    pdf = png.with_suffix(".pdf")
    assert pdf.read_bytes()[:5] == b"%PDF-"
    img = iio.imread(png)
    assert img.ndim == 3 and img.shape[0] > 200 and img.shape[1] > 200
    return img


def test_ecdf_counts_failures_but_never_reaches_them():
    xs, ys = _ecdf(np.array([np.inf, 2.0, 1.0, np.nan]), 4)
    assert xs.tolist() == [0.0, 1.0, 2.0]
    assert ys.tolist() == [0.0, 25.0, 50.0]  # two of four queries failed: the curve ends at 50 %


def test_cdf_png_and_pdf_in_house_colours(tmp_path):
    rng = np.random.default_rng(3)
    t, r = rng.exponential(0.05, 30), rng.exponential(2.0, 30)
    t[0] = r[0] = np.inf
    png = plot_cdf(tmp_path / "cdf.png", {"a": (t, r), "b": (t * 2, r * 2)})
    _check_pair(png)
    # one line per label, in the first two cycle colours, in both panels
    assert _pixels_of(png, COLORS[0]) > 200 and _pixels_of(png, COLORS[1]) > 200
    assert _pixels_of(png, COLORS[2]) == 0
    with pytest.raises(ValueError, match="'bad'"):
        plot_cdf(tmp_path / "x.png", {"bad": (t, r[:3])})


def test_learning_curve_and_sparsification(tmp_path):
    steps = np.arange(0, 500, 10)
    png = plot_learning_curve(tmp_path / "lc", {"train": (steps, 1.0 / (1 + steps)), "val": (steps, 2.0 / (1 + steps))},
                              ylabel="loss", title="E-SCRNet", logy=True)
    assert png == tmp_path / "lc.png"
    _check_pair(png)
    assert _pixels_of(png, COLORS[0]) > 100 and _pixels_of(png, COLORS[1]) > 100
    with pytest.raises(ValueError, match="no curves"):
        plot_learning_curve(tmp_path / "e.png", {}, ylabel="loss", title="empty")
    with pytest.raises(ValueError, match="'short'"):
        plot_learning_curve(tmp_path / "e.png", {"short": ([1, 2, 3], [1.0])}, ylabel="loss", title="t")
    # styles: both lines in one given colour, none in the palette's; a style for a missing label is refused
    both = {"a": {"color": COLORS[3]}, "b": {"color": COLORS[3], "linestyle": "--"}}
    png = plot_learning_curve(tmp_path / "st", {"a": (steps, 1.0 / (1 + steps)), "b": (steps, 2.0 / (1 + steps))},
                              ylabel="loss", title="styled", styles=both)
    assert _pixels_of(png, COLORS[3]) > 150 and _pixels_of(png, COLORS[0]) == 0
    with pytest.raises(ValueError, match="'c'"):
        plot_learning_curve(tmp_path / "e.png", {"a": (steps, steps)}, ylabel="l", title="t", styles={"c": {}})

    fr = np.arange(100) / 100
    png = plot_sparsification(tmp_path / "sp.png", fr, {
        "colour": {"by predicted variance": 1 - fr ** 0.5, "oracle": 1 - fr, "random": np.ones_like(fr)},
        "depth": {"by predicted variance": 1 - fr ** 2, "oracle": 1 - fr, "random": np.ones_like(fr)}})
    img = _check_pair(png)
    assert img.shape[1] > 1.6 * img.shape[0]  # two panels side by side
    with pytest.raises(ValueError, match="no panels"):
        plot_sparsification(tmp_path / "e.png", fr, {})


def test_trajectory_3d(tmp_path):
    rng = np.random.default_rng(0)
    # cameras on a circle, looking at the centre, world z up (OpenCV camera y = down)
    gt = np.stack([look_at([np.cos(a), np.sin(a), 0.0], [0, 0, 0.5]) for a in np.linspace(0, 3, 30)])
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=0.02, size=(30, 3))
    ok = np.ones(30, bool)
    ok[5] = False
    png = plot_trajectory(tmp_path / "traj.png", gt, est, ok)
    _check_pair(png)
    assert _pixels_of(png, COLORS[0]) > 50  # the estimates
    png = plot_trajectory(tmp_path / "none.png", gt, est, np.zeros(30, bool))  # nothing localized
    assert _pixels_of(png, COLORS[0]) == 0
    with pytest.raises(ValueError, match="29 flags"):
        plot_trajectory(tmp_path / "x.png", gt, est, ok[:29])


def test_up_frame_puts_up_on_the_vertical_axis():
    for up in ([0, 0, 1], [0, -1, 0], [1, 2, 3]):
        R = _up_frame(up)
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)
        assert np.allclose(R @ (np.asarray(up) / np.linalg.norm(up)), [0, 0, 1])


def test_saving_a_pdf_under_info_logging_keeps_fonttools_quiet(tmp_path, caplog):
    """matplotlib's PDF font subsetting (fontTools) logs INFO per figure; a run logging at INFO (``-v``, the
    scripts) must see none of it, while fastunc's own INFO lines still pass."""
    import logging

    caplog.set_level(logging.INFO)  # the root logger at INFO, as ``-v`` sets it
    plot_cdf(tmp_path / "cdf.png", {"a": (np.array([0.01, 0.02]), np.array([1.0, 2.0]))})
    assert (tmp_path / "cdf.pdf").is_file()
    assert not [r for r in caplog.records if r.name.startswith("fontTools")]
    logging.getLogger("fastunc.test").info("still heard")
    assert [r.getMessage() for r in caplog.records if r.name == "fastunc.test"] == ["still heard"]
