"""Pose covariance (fastunc.pose_solvers), its calibration (fastunc.pose_calibration) and the
failure-detection metrics (fastunc.metrics), each against an independent reference: finite
differences, Monte Carlo scatter of refined poses, the Maxwell distribution, brute-force pair counts."""

import math

import cv2
import numpy as np
import pytest

from fastunc.geometry import invert_pose, look_at, rigid_fit
from fastunc.metrics import auroc, precision_coverage
from fastunc.pose_calibration import (PoseCalibration, bound_coverage, expected_calibration_error, fit_calibration,
                                      raw_measures, uncalibrated, uncertainty_report)
from fastunc.pose_solvers import error_radii, kabsch_covariance, pnp_covariance, prob_within

K = np.array([[262.5, 0, 160.0], [0, 262.5, 120.0], [0, 0, 1]])


def _scene(rng, n=150):
    c2w = look_at([0.3, -0.2, -0.5], [0.1, 0.2, 3.0], up=(0, -1, 0))
    uv = rng.uniform([0, 0], [320, 240], size=(n, 2))
    z = rng.uniform(1.0, 4.0, size=n)
    cam = np.stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * z, (uv[:, 1] - K[1, 2]) / K[1, 1] * z, z], -1)
    return c2w, uv, cam, cam @ c2w[:3, :3].T + c2w[:3, 3]


def _rotvec(R):
    return cv2.Rodrigues(np.ascontiguousarray(R))[0].ravel()


def _project(X, c2w):
    w2c = invert_pose(c2w)
    Xc = X @ w2c[:3, :3].T + w2c[:3, 3]
    p = Xc @ K.T
    return p[:, :2] / p[:, 2:]


def _perturbed_c2w(c2w, theta):
    """The module's PnP perturbation: X_cam = exp([δ]×) R_w2c (X − (C + dC))."""
    w2c = invert_pose(c2w)
    R = cv2.Rodrigues(theta[:3])[0] @ w2c[:3, :3]
    C = c2w[:3, 3] + theta[3:]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = C
    return out


def test_pnp_covariance_jacobian_matches_finite_differences():
    """H = Σ JᵀJ/σ² from the analytic Jacobian equals the one from float64 central differences."""
    rng = np.random.default_rng(1)
    c2w, uv, _, X = _scene(rng, 40)
    sigma = rng.uniform(0.5, 3.0, len(X))
    eps = 1e-6
    J = np.zeros((len(X), 2, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        J[:, :, k] = (_project(X, _perturbed_c2w(c2w, d)) - _project(X, _perturbed_c2w(c2w, -d))) / (2 * eps)
    r = _project(X, c2w) - uv  # zero: exact correspondences
    H_fd = np.einsum("n,nri,nrj->ij", 1 / sigma ** 2, J, J)
    # residuals zero -> s² = 0; add known residuals so the variance factor is 1 and compare H⁻¹
    noisy = uv + rng.normal(size=uv.shape) * sigma[:, None]
    cov, s2 = pnp_covariance(noisy, X, K, c2w, sigma)
    chi2 = float(np.sum(((_project(X, c2w) - noisy) / sigma[:, None]) ** 2))
    assert s2 == pytest.approx(chi2 / (2 * len(X) - 6), rel=1e-9)
    np.testing.assert_allclose(cov, s2 * np.linalg.inv(H_fd), rtol=1e-4, atol=1e-12)
    assert np.abs(r).max() < 1e-9


def test_pnp_covariance_matches_the_scatter_of_refined_poses():
    """Monte Carlo: pixels with known noise (uniform: OpenCV's LM is unweighted; the weights are checked
    against finite differences above), LM-refined from the truth; the empirical covariance of (δ, C) over
    300 draws matches the predicted one (trace within 15 %, each std within 20 %)."""
    rng = np.random.default_rng(2)
    c2w, uv, _, X = _scene(rng, 120)
    sigma = np.full(len(X), 1.5)
    w2c = invert_pose(c2w)
    rvec0, tvec0 = _rotvec(w2c[:3, :3]).reshape(3, 1), w2c[:3, 3].reshape(3, 1).copy()
    thetas, covs = [], []
    for _ in range(300):
        noisy = _project(X, c2w) + rng.normal(size=uv.shape) * sigma[:, None]
        rvec, tvec = cv2.solvePnPRefineLM(X, noisy, K, None, rvec0.copy(), tvec0.copy(),
                                          criteria=(cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-12))
        R = cv2.Rodrigues(rvec)[0]
        est = np.eye(4)
        est[:3, :3], est[:3, 3] = R.T, -R.T @ tvec.ravel()
        delta = _rotvec(R @ w2c[:3, :3].T)  # exp([δ]×) R_true = R_est
        thetas.append(np.concatenate([delta, est[:3, 3] - c2w[:3, 3]]))
        covs.append(pnp_covariance(noisy, X, K, est, sigma)[0])
    emp = np.cov(np.array(thetas).T)
    pred = np.mean(covs, 0)
    for blk in (slice(0, 3), slice(3, 6)):
        assert np.trace(pred[blk, blk]) == pytest.approx(np.trace(emp[blk, blk]), rel=0.15)
    np.testing.assert_allclose(np.sqrt(np.diag(pred)), np.sqrt(np.diag(emp)), rtol=0.2)


def test_kabsch_covariance_matches_the_scatter_of_rigid_fits():
    rng = np.random.default_rng(3)
    c2w, _, cam, X = _scene(rng, 80)
    sigma = rng.uniform(0.005, 0.03, len(X))
    thetas, covs = [], []
    for _ in range(300):
        noisy = X + rng.normal(size=X.shape) * sigma[:, None]
        est = rigid_fit(cam, noisy, 1.0 / sigma ** 2)  # weighted least squares = the Gauss–Newton optimum
        thetas.append(np.concatenate([_rotvec(est[:3, :3] @ c2w[:3, :3].T), est[:3, 3] - c2w[:3, 3]]))
        covs.append(kabsch_covariance(cam, noisy, est, sigma)[0])
    emp, pred = np.cov(np.array(thetas).T), np.mean(covs, 0)
    np.testing.assert_allclose(np.sqrt(np.diag(pred)), np.sqrt(np.diag(emp)), rtol=0.2)


def test_covariance_of_degenerate_geometry_is_infinite():
    rng = np.random.default_rng(4)
    c2w, uv, _, X = _scene(rng, 3)  # 6 residuals for 6 unknowns: nothing left to estimate the noise
    cov, _ = pnp_covariance(uv, X, K, c2w, np.ones(3))
    assert np.isinf(cov).all() and np.isinf(error_radii(cov[3:, 3:], [0.68])).all()
    cam = np.tile([[0.1, 0.2, 1.0]], (20, 1))  # one point repeated: rotation about it is free
    cov, _ = kabsch_covariance(cam, cam + 0.001 * rng.normal(size=cam.shape), np.eye(4), np.full(20, 0.01))
    assert np.isinf(cov).all()


def _maxwell_cdf(x, s):
    return math.erf(x / (math.sqrt(2) * s)) - math.sqrt(2 / math.pi) * (x / s) * math.exp(-x * x / (2 * s * s))


def test_error_radii_match_the_maxwell_distribution_and_scale():
    s = 0.03
    r = error_radii(np.eye(3) * s ** 2, [0.68, 0.95])
    for q, x in zip((0.68, 0.95), r):
        assert _maxwell_cdf(x, s) == pytest.approx(q, abs=0.01)
    assert prob_within(np.eye(3) * s ** 2, r[1]) == pytest.approx(0.95, abs=0.002)
    # a flat covariance: the radii are those of the 1-D normal along its one direction
    flat = np.diag([1e-12, 1e-12, s ** 2])
    np.testing.assert_allclose(error_radii(flat, [0.68, 0.95]), [0.994 * s, 1.96 * s], rtol=0.02)
    np.testing.assert_allclose(error_radii(4 * flat, [0.5]), 2 * error_radii(flat, [0.5]), rtol=1e-9)


def test_auroc_against_pair_counts_and_edge_cases():
    rng = np.random.default_rng(5)
    s = rng.integers(0, 6, 60).astype(float)  # ties
    y = rng.random(60) < 0.4
    pos, neg = s[y], s[~y]
    brute = np.mean([(p > q) + 0.5 * (p == q) for p in pos for q in neg])
    assert auroc(s, y) == pytest.approx(brute, abs=1e-12)
    assert auroc([1, 2, 3], [False, False, True]) == 1.0 and auroc([3, 2, 1], [False, False, True]) == 0.0
    assert math.isnan(auroc([1, 2], [True, True]))


def test_precision_coverage_hand_values():
    conf = [0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2]
    ok = [1, 1, 0, 1, 1, 0, 0, 0]
    pc = precision_coverage(conf, np.array(ok, bool))
    assert pc["precision_at"] == pytest.approx({"25": 100.0, "50": 75.0, "75": 400 / 6, "100": 50.0}, rel=1e-12)
    expected = np.mean([100 * np.mean(ok[:k]) for k in range(1, 9)])
    assert pc["auc"] == pytest.approx(expected)


def _records(rng, n, scale, fail_frac=0.2):
    """Synthetic localized queries: raw radii vary per query; errors are `scale` x a draw from the raw
    covariance (isotropic), plus gross failures with few inliers."""
    recs = []
    for i in range(n):
        sig_t = rng.uniform(0.001, 0.01)
        sig_r = rng.uniform(0.1, 1.0)  # degrees
        cov = np.diag([math.radians(sig_r) ** 2] * 3 + [sig_t ** 2] * 3)
        fail = rng.random() < fail_frac
        t_err = scale * sig_t * np.linalg.norm(rng.normal(size=3))
        r_err = scale * sig_r * np.linalg.norm(rng.normal(size=3))
        if fail:
            t_err, r_err = rng.uniform(0.3, 2.0), rng.uniform(10, 90)
        rec = {"name": f"q{i}", "ok": True, "t_err_m": t_err, "r_err_deg": r_err,
               "n_inliers": int(rng.integers(10, 40) if fail else rng.integers(60, 400)), "n_corr": 480,
               "epistemic": float(rng.uniform(0.5, 2) if fail else rng.uniform(0.01, 0.6)),
               "spread_t_m": math.nan, "spread_r_deg": math.nan, **raw_measures(cov)}
        recs.append((rec, cov))
    return recs


def test_calibration_recovers_the_scale_and_holds_on_fresh_queries():
    """Errors 3x the raw covariance's: fitted on queries without failures the 68 % scales come out near 3;
    fitted on queries drawn like the test ones (20 % gross failures), the bounds hold their shares on
    fresh queries (split-conformal) and the confidence separates the failures."""
    rng = np.random.default_rng(6)
    clean = fit_calibration([r for r, _ in _records(rng, 400, 3.0, fail_frac=0.0)])
    assert clean.scales["t68"] == pytest.approx(3.0, rel=0.1) and clean.scales["r68"] == pytest.approx(3.0, rel=0.1)
    cal_data = _records(rng, 1500, 3.0, fail_frac=0.2)
    cal = fit_calibration([r for r, _ in cal_data], "combined")
    assert cal.calibrated and 0.1 * cal.n_queries < cal.n_failures < 0.4 * cal.n_queries
    test = []
    for rec, cov in _records(rng, 2000, 3.0, fail_frac=0.2):
        rec.update(cal.apply(rec, cov))
        test.append(rec)
    b = bound_coverage(test)
    assert abs(b["t68"] - 68) < 5 and abs(b["t95"] - 95) < 3 and abs(b["r68"] - 68) < 5 and abs(b["r95"] - 95) < 3, b
    rep = uncertainty_report(test, cal, [r for r, _ in cal_data])
    # gross failures show in the inliers and epistemic, the small ones (errors just over 5 cm) only in the
    # covariance: the combined lever beats every single one, and its confidence is a probability
    singles = {k: v["auroc_raw"] for k, v in rep["levers"].items() if k != "combined"}
    assert rep["lever"] == "combined" and rep["auroc"] > max(singles.values()) + 0.05, (rep["auroc"], singles)
    assert rep["ece"] < 6 and rep["precision_at"]["25"] > rep["precision_at"]["100"] + 25
    json_round = PoseCalibration.from_dict(cal.to_dict())
    assert json_round.confidence(test[0]) == cal.confidence(test[0])


def test_not_localized_and_degenerate_queries_get_zero_confidence():
    rng = np.random.default_rng(7)
    cal = fit_calibration([r for r, _ in _records(rng, 200, 2.0)])
    rec, cov = _records(rng, 1, 2.0, fail_frac=0.0)[0]
    out = cal.apply({**rec, "ok": False}, None)
    assert out["confidence"] == 0.0 and out["t68_m"] is None and out["cov"] is None
    inf = np.full((6, 6), np.inf)
    assert cal.apply({**rec, **raw_measures(inf)}, inf)["confidence"] == 0.0
    assert uncalibrated().apply(rec, cov)["t68_m"] == rec["t68_raw_m"]


def test_expected_calibration_error():
    assert expected_calibration_error(np.array([0.05, 0.95]), np.array([False, True])) == pytest.approx(5.0)
    assert math.isnan(expected_calibration_error(np.array([np.nan]), np.array([True])))
    with pytest.raises(ValueError, match="not a pose calibration"):
        PoseCalibration.from_dict({"lever": "psychic"})


def test_regression_bounds_follow_a_shift_the_constant_scale_misses():
    """Errors whose scale grows with the epistemic uncertainty (x e^(2 log epi)); calibration queries with low
    epistemic values, test queries with higher ones: the constant scale undercovers the test queries, the
    regression bounds extrapolate and keep their shares."""
    rng = np.random.default_rng(8)

    def draw(n, epi_lo, epi_hi):
        recs = []
        for rec, cov in _records(rng, n, 1.0, fail_frac=0.0):
            epi = float(np.exp(rng.uniform(np.log(epi_lo), np.log(epi_hi))))
            grow = (epi / 0.1) ** 1.0
            rec.update(epistemic=epi, t_err_m=rec["t_err_m"] * grow, r_err_deg=rec["r_err_deg"] * grow)
            recs.append(rec)
        return recs

    cal_recs, test = draw(1500, 0.05, 0.2), draw(1500, 0.2, 0.4)
    const = fit_calibration(cal_recs, bounds="constant")
    reg = fit_calibration(cal_recs, bounds="regression")
    assert bound_coverage(cal_recs, const)["t68"] == pytest.approx(68, abs=1.5)
    b_const, b_reg = bound_coverage(test, const), bound_coverage(test, reg)
    assert b_const["t95"] < 80 and b_const["r95"] < 80, b_const
    assert abs(b_reg["t68"] - 68) < 6 and abs(b_reg["t95"] - 95) < 4 and abs(b_reg["r95"] - 95) < 4, b_reg
    assert PoseCalibration.from_dict(reg.to_dict()).radii(test[0]) == reg.radii(test[0])
    with pytest.raises(ValueError, match="bounds"):
        fit_calibration(cal_recs, bounds="magic")


def test_weighted_bounds_follow_a_shift_within_the_calibration_queries():
    """Errors grow as the inlier ratio falls; the calibration queries span all ratios, the test queries only the
    low ones: the constant scale undercovers them, quantiles weighted by measure likeness come close to 68 / 95."""
    rng = np.random.default_rng(9)

    def draw(n, lo, hi):
        recs = []
        for rec, _ in _records(rng, n, 1.0, fail_frac=0.0):
            n_inl = int(rng.integers(lo, hi))
            grow = (480 / n_inl) ** 1.5
            rec.update(n_inliers=n_inl, t_err_m=rec["t_err_m"] * grow, r_err_deg=rec["r_err_deg"] * grow)
            recs.append(rec)
        return recs

    cal_recs, test = draw(2000, 40, 480), draw(1000, 40, 80)
    const, weighted = fit_calibration(cal_recs, bounds="constant"), fit_calibration(cal_recs, bounds="weighted")
    b_const, b_w = bound_coverage(test, const), bound_coverage(test, weighted)
    assert b_const["t68"] < 50 and b_const["r95"] < 85, b_const
    # the kernel's width mixes in neighbours with smaller errors (a bias, not a guarantee): much closer, not exact
    assert abs(b_w["t68"] - 68) < 10 and abs(b_w["t68"] - 68) + 15 < abs(b_const["t68"] - 68), (b_w, b_const)
    assert abs(b_w["t95"] - 95) < 4 and abs(b_w["r95"] - 95) < 4, b_w
    # a query unlike every calibration query (its own weight dominates): an infinite bound, not a confident one
    odd = {**test[0], "n_inliers": 479, "t68_raw_m": 1e3}
    assert weighted.radii(odd)["t95_m"] == float("inf")
