"""PSNR, sparsification/AUSE and Spearman on hand-made arrays."""

import numpy as np
import pytest

from fastunc.metrics import ause, psnr, sparsification_curve, spearman


def test_psnr():
    a = np.zeros((4, 4, 3))
    assert psnr(a + 0.1, a) == pytest.approx(20.0)
    assert psnr(a, a) == float("inf")


def test_ause_zero_for_perfect_uncertainty():
    rng = np.random.default_rng(0)
    err = rng.random(1000) ** 3
    assert ause(err, err)["ause"] == pytest.approx(0.0, abs=1e-12)
    assert ause(err, 2 * np.sqrt(err) + 1)["ause"] == pytest.approx(0.0, abs=1e-12)  # any monotone map


def test_sparsification_by_hand():
    # squared errors 4, 1, 0, 9; uncertainty orders them 1st, 3rd, 4th, 2nd (descending)
    se = np.array([4.0, 1.0, 0.0, 9.0])
    unc = np.array([0.9, 0.2, 0.1, 0.5])
    fr, curve = sparsification_curve(se, unc, steps=4)
    full = np.sqrt(14 / 4)
    # remove none: all; remove 1 (err 4): {1,0,9}; remove 2 (+9): {1,0}; remove 3 (+1): {0}
    want = np.array([np.sqrt(14 / 4), np.sqrt(10 / 3), np.sqrt(1 / 2), 0.0]) / full
    assert np.allclose(fr, [0, 0.25, 0.5, 0.75]) and np.allclose(curve, want)
    _, oracle = sparsification_curve(se, se, steps=4)
    want_o = np.array([np.sqrt(14 / 4), np.sqrt(5 / 3), np.sqrt(1 / 2), 0.0]) / full
    assert np.allclose(oracle, want_o)
    # trapezoid over f in [0, 0.75], normalised by its length
    gap = want - want_o
    area = (0.25 * (gap[0] + gap[1]) / 2 + 0.25 * (gap[1] + gap[2]) / 2 + 0.25 * (gap[2] + gap[3]) / 2) / 0.75
    assert ause(se, unc, steps=4)["ause"] == pytest.approx(area)


def test_random_ordering_is_much_worse_than_informative_uncertainty():
    rng = np.random.default_rng(1)
    sigma = rng.random(20000) + 0.05
    se = (rng.normal(size=sigma.size) * sigma) ** 2  # errors drawn with the predicted spread
    good = ause(se, sigma**2)["ause"]
    rand = ause(se, rng.random(sigma.size))["ause"]
    assert good < 0.5 * rand


def test_spearman():
    x = np.arange(10.0)
    assert spearman(x, x**3) == pytest.approx(1.0)
    assert spearman(x, -x) == pytest.approx(-1.0)
    assert spearman(np.array([1.0, 1, 2, 3]), np.array([1.0, 2, 3, 4])) == pytest.approx(0.9486832980505138)
    with pytest.raises(ValueError):
        sparsification_curve(np.zeros(3), np.zeros(4))
