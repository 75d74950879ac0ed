"""How far to trust a localized pose: a calibrated confidence and error bounds per query (beyond the paper).

Every localized query carries raw measures (:data:`MEASURES`, written by :mod:`fastunc.localize`):
its inlier count and share, the mean epistemic uncertainty of its inliers, the radii of its
Gauss–Newton pose covariance (:func:`fastunc.pose_solvers.pnp_covariance`, weighted by the evidential
head's aleatoric variance) and, optionally, how far RANSAC re-runs with other seeds land from it.
None of them is a probability, and the covariance is too small in absolute terms (correlated
correspondence errors). A :class:`PoseCalibration` turns them into

* ``confidence`` in [0, 1]: the probability that the pose is within 5 cm and 5° of the truth — a
  logistic map of one *lever* (:data:`LEVERS`), fitted on posed images that were never queried;
* ``t68_m``, ``t95_m`` / ``r68_deg``, ``r95_deg``: radii that hold 68 % / 95 % of the translation /
  rotation errors — the covariance's radii times a scale per radius, the 68th / 95th percentile of
  ``error / raw radius`` over the calibration queries (split-conformal calibration: the shares hold on
  new queries drawn like the calibration ones);
* ``sigma_t_m``, ``sigma_r_deg``: the RMS errors of the covariance scaled by the 68 % scales, and the
  scaled 6×6 covariance itself (order δx, δy, δz [rad], Cx, Cy, Cz [m]).

The calibration queries must be posed images the net did not train on and that are not the test
queries: the training split's frames that the few-view setting left out, and rendered candidate
views that selection did not pick (:mod:`fastunc.localize` gathers them). A query is a *failure*
when it was not localized or its error is over 5 cm or 5°.
"""

from __future__ import annotations

import logging
import math
from dataclasses import asdict, dataclass, field

import numpy as np

from .pose_solvers import error_radii

__all__ = ["SUCCESS_CM", "SUCCESS_DEG", "LEVERS", "BOUNDS", "MEASURES", "PoseCalibration", "fit_calibration",
           "raw_measures", "lever_score", "successes", "uncalibrated", "bound_coverage", "expected_calibration_error",
           "uncertainty_report"]

log = logging.getLogger(__name__)

#: A pose is a success within these (the paper's 5 cm / 5°).
SUCCESS_CM, SUCCESS_DEG = 5.0, 5.0
#: What a confidence can be built from (higher score = more confident):
#: ``inliers`` (RANSAC inlier count: the DSAC*/ACE baseline), ``inlier_ratio`` (inliers / correspondences),
#: ``epistemic`` (minus the log mean epistemic uncertainty of the inliers), ``covariance`` (minus the log of
#: the calibrated 68 % radii in units of the success thresholds), ``spread`` (minus the log distance of
#: RANSAC re-runs with other seeds), ``novelty`` (minus the log distance of the estimate from the nearest camera the
#: net trained on: centre distance + axis angle / 100), ``combined`` (a logistic model of all of them).
LEVERS = ("inliers", "inlier_ratio", "epistemic", "covariance", "spread", "novelty", "combined")
#: The raw per-query measures a record holds (NaN where not computed).
MEASURES = ("n_inliers", "n_corr", "epistemic", "t68_raw_m", "t95_raw_m", "r68_raw_deg", "r95_raw_deg",
            "spread_t_m", "spread_r_deg", "novelty_m")
_RADII = ("t68", "t95", "r68", "r95")
#: How the radii scales are fitted (:func:`fit_calibration`).
BOUNDS = ("constant", "regression", "weighted")
#: "weighted" bounds: the kernel's width over the calibration queries' standardised measures (:func:`_weighted_features`).
_WEIGHTED_BANDWIDTH = 0.5


def raw_measures(cov_66: np.ndarray) -> dict:
    """``t68_raw_m``, ``t95_raw_m``, ``r68_raw_deg``, ``r95_raw_deg``: radii of a raw pose covariance."""
    t = error_radii(cov_66[3:, 3:], (0.68, 0.95))
    r = np.degrees(error_radii(cov_66[:3, :3], (0.68, 0.95)))
    return {"t68_raw_m": float(t[0]), "t95_raw_m": float(t[1]), "r68_raw_deg": float(r[0]), "r95_raw_deg": float(r[1])}


def successes(records: list[dict]) -> np.ndarray:
    """[N] bool: localized and within 5 cm and 5° (records hold ``ok``, ``t_err_m``, ``r_err_deg``)."""
    return np.array([bool(r["ok"]) and 100.0 * r["t_err_m"] < SUCCESS_CM and r["r_err_deg"] < SUCCESS_DEG
                     for r in records], bool)


def _log(x) -> float:
    x = float(x)
    return math.log(x) if x > 0 else (-math.inf if x == 0 else math.nan)


def lever_score(rec: dict, lever: str, scales: dict | None = None) -> float:
    """One query's score under ``lever`` (higher = more confident; ``-inf`` where it says "do not trust";
    NaN if the measure was not computed). ``covariance`` uses the radii ``scales`` (1 if ``None``)."""
    s = scales or {k: 1.0 for k in _RADII}
    if lever == "inliers":
        return float(rec["n_inliers"])
    if lever == "inlier_ratio":
        return float(rec["n_inliers"]) / max(float(rec["n_corr"]), 1.0)
    if lever == "epistemic":
        return -_log(rec["epistemic"])
    if lever == "covariance":
        return -_log(s["t68"] * rec["t68_raw_m"] / (SUCCESS_CM / 100.0) + s["r68"] * rec["r68_raw_deg"] / SUCCESS_DEG)
    if lever == "spread":
        return -_log(rec["spread_t_m"] / (SUCCESS_CM / 100.0) + rec["spread_r_deg"] / SUCCESS_DEG + 1e-6)
    if lever == "novelty":
        return -_log(rec.get("novelty_m", math.nan) + 1e-3)
    raise ValueError(f"lever: expected one of {LEVERS}, got {lever!r}")


def _features(rec: dict, lever: str, scales: dict, use_spread: bool, use_novelty: bool = False) -> np.ndarray:
    if lever != "combined":
        return np.array([lever_score(rec, lever, scales)])
    names = ["inliers", "inlier_ratio", "epistemic", "covariance"] + (["spread"] if use_spread else []) + \
        (["novelty"] if use_novelty else [])
    x = [lever_score(rec, n, scales) for n in names]
    x[0] = _log(max(x[0], 1.0))
    return np.array(x)


#: Measures the "regression" bounds scale on (logs; a column is left out if a calibration query lacks it).
_BOUND_FEATURES = ("epistemic", "inlier_ratio", "inliers", "novelty")


def _bound_features(rec: dict, cols: list[str]) -> np.ndarray:
    """[1 + F]: a constant and the logs of the query's measures ``cols``."""
    v = {"epistemic": _log(rec["epistemic"]),
         "inlier_ratio": _log(max(rec["n_inliers"], 1) / max(rec["n_corr"], 1)),
         "inliers": _log(max(rec["n_inliers"], 1)),
         "novelty": _log(rec.get("novelty_m", math.nan) + 1e-3)}
    return np.array([1.0] + [v[c] for c in cols])


def _weighted_features(rec: dict) -> np.ndarray:
    """[2] the measures "weighted" bounds compare queries by: log inlier ratio, log raw 68 % translation radius."""
    return np.array([_log(max(rec["n_inliers"], 1) / max(rec["n_corr"], 1)), _log(rec["t68_raw_m"])])


def _fit_weighted_model(loc: list[dict]) -> dict:
    """The calibration queries' standardised measures and their error / raw-68 %-radius ratios (translation,
    rotation), for :func:`_query_weights` (weighted split-conformal under covariate shift, Tibshirani et al. 2019)."""
    F = np.stack([_weighted_features(r) for r in loc])
    mu, sd = F.mean(0), F.std(0) + 1e-9
    return {"features": ((F - mu) / sd).tolist(), "mean": mu.tolist(), "std": sd.tolist(),
            "bandwidth": _WEIGHTED_BANDWIDTH,
            "ratio_t": [r["t_err_m"] / max(r["t68_raw_m"], 1e-300) for r in loc],
            "ratio_r": [r["r_err_deg"] / max(r["r68_raw_deg"], 1e-300) for r in loc]}


def _query_weights(model: dict, rec: dict) -> np.ndarray | None:
    """[N + 1] Gaussian-kernel weights of the calibration queries by their measures' distance to this query's, the
    last for the query itself (its unknown ratio counts as +inf: a query unlike every calibration query gets a
    wide bound); None if a measure is missing."""
    f = _weighted_features(rec)
    if not np.all(np.isfinite(f)):
        return None
    z = (f - np.asarray(model["mean"])) / np.asarray(model["std"])
    d2 = np.sum((np.asarray(model["features"]) - z) ** 2, axis=1)
    w = np.exp(-0.5 * d2 / model["bandwidth"] ** 2)
    return np.append(w, 1.0) / (w.sum() + 1.0)


def _weighted_quantile(ratios_N: np.ndarray, w: np.ndarray, q: float) -> float:
    """The ``q`` quantile of ``ratios_N`` with weights ``w[:N]`` and the mass ``w[N]`` at +inf."""
    order = np.argsort(ratios_N)
    k = int(np.searchsorted(np.cumsum(w[:-1][order]), q))
    return float(ratios_N[order][k]) if k < len(order) else math.inf


def _fit_bounds_model(loc: list[dict]) -> dict:
    """Per axis: least squares of ``log(error / raw 68 % radius)`` on :data:`_BOUND_FEATURES`, and the 68th / 95th
    percentiles of its residuals (normalised split-conformal: the radius is ``raw · exp(fit + quantile)``)."""
    cols = [c for c in _BOUND_FEATURES if all(np.isfinite(_bound_features(r, [c])).all() for r in loc)]
    A = np.stack([_bound_features(r, cols) for r in loc])
    model = {}
    for axis, err, unit in (("t", "t_err_m", "m"), ("r", "r_err_deg", "deg")):
        y = np.log(np.maximum(np.array([r[err] / max(r[f"{axis}68_raw_{unit}"], 1e-300) for r in loc]), 1e-6))
        coef = np.linalg.lstsq(A, y, rcond=None)[0]
        res = y - A @ coef
        model[axis] = {"cols": cols, "coef": coef.tolist(), "q68": float(np.quantile(res, 0.68)),
                       "q95": float(np.quantile(res, 0.95))}
    return model


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-np.clip(z, -60.0, 60.0)))


def _fit_logistic(X: np.ndarray, y: np.ndarray, l2: float = 1e-2, iters: int = 100):
    """L2-regularised logistic regression by Newton's method on standardised features:
    ``(weights [F + 1] (bias last), mean [F], std [F])``. Finite even for separable data."""
    mu, sd = X.mean(0), X.std(0) + 1e-9
    Z = np.concatenate([(X - mu) / sd, np.ones((len(X), 1))], 1)
    w = np.zeros(Z.shape[1])
    reg = np.full(Z.shape[1], l2)
    reg[-1] = 0.0
    for _ in range(iters):
        p = _sigmoid(Z @ w)
        g = Z.T @ (p - y) + reg * w
        H = (Z * (p * (1 - p))[:, None]).T @ Z + np.diag(reg) + 1e-9 * np.eye(len(w))
        step = np.linalg.solve(H, g)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return w, mu, sd


@dataclass
class PoseCalibration:
    """A fitted map from a query's raw measures to its confidence and error bounds (module docstring)."""

    lever: str = "covariance"  # one of LEVERS
    scales: dict = field(default_factory=lambda: {k: 1.0 for k in _RADII})  # raw radius -> calibrated, per radius
    weights: list = field(default_factory=list)  # logistic weights on the standardised features, bias last
    mean: list = field(default_factory=list)  # feature standardisation
    std: list = field(default_factory=list)
    use_spread: bool = False  # the combined lever includes the RANSAC re-run spread
    use_novelty: bool = False  # the combined lever includes the novelty
    bounds: str = "constant"  # radii scales: "constant" (one per radius), "regression" (on the query's measures) or
    # "weighted" (quantiles of the calibration queries weighted by the likeness of their measures)
    bounds_model: dict = field(default_factory=dict)  # "regression": per axis (t, r) its coefficients and quantiles
    calibrated: bool = False  # False: no calibration queries (scales 1, confidence from the raw covariance)
    n_queries: int = 0  # calibration queries (localized or not)
    n_failures: int = 0  # of them, failures (> 5 cm or 5°, or not localized)
    sources: dict = field(default_factory=dict)  # where the calibration queries came from (names per source)

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict, where: str = "calibration") -> "PoseCalibration":
        try:
            cal = cls(**d)
        except TypeError as e:
            raise ValueError(f"{where}: not a pose calibration ({e})") from None
        if cal.lever not in LEVERS or set(cal.scales) != set(_RADII):
            raise ValueError(f"{where}: not a pose calibration (lever {cal.lever!r}, scales {sorted(cal.scales)})")
        return cal

    def confidence(self, rec: dict) -> float:
        """P(within 5 cm / 5°) of one localized query's record; 0 if not localized or the pose is not fixed."""
        if not rec["ok"] or not math.isfinite(rec["t68_raw_m"]) or not math.isfinite(rec["r68_raw_deg"]):
            return 0.0
        if not self.weights:  # uncalibrated: both raw 68 % radii inside the thresholds, as a soft step
            return float(_sigmoid(4.0 * lever_score(rec, "covariance")))
        if not any(self.weights[:-1]):  # a constant: the calibration queries' success rate
            return float(_sigmoid(self.weights[-1]))
        x = _features(rec, self.lever, self.scales, self.use_spread, self.use_novelty)
        if not np.all(np.isfinite(x)):
            return 0.0 if np.any(x == -np.inf) else float("nan")
        z = ((x - np.asarray(self.mean)) / np.asarray(self.std)) @ np.asarray(self.weights[:-1]) + self.weights[-1]
        return float(_sigmoid(z))

    def apply(self, rec: dict, cov_66: np.ndarray | None) -> dict:
        """The outputs for one query: ``confidence``, ``sigma_t_m``, ``sigma_r_deg``, ``t68_m``, ``t95_m``,
        ``r68_deg``, ``r95_deg`` (None where not localized) and ``cov`` (the scaled 6×6, nested lists)."""
        out = {"confidence": self.confidence(rec)}
        if not rec["ok"] or cov_66 is None:
            return {**out, **{k: None for k in ("sigma_t_m", "sigma_r_deg", "t68_m", "t95_m", "r68_deg", "r95_deg",
                                                 "cov")}}
        radii = self.radii(rec)
        s = {k: radii[f"{k}_{'m' if k[0] == 't' else 'deg'}"] / max(rec[f"{k}_raw_{'m' if k[0] == 't' else 'deg'}"], 1e-300)
             for k in ("t68", "r68")}
        d = np.array([s["r68"]] * 3 + [s["t68"]] * 3)
        cov = cov_66 * d[:, None] * d[None, :]
        out.update({
            "sigma_t_m": float(math.sqrt(max(np.trace(cov[3:, 3:]), 0.0))),
            "sigma_r_deg": float(math.degrees(math.sqrt(max(np.trace(cov[:3, :3]), 0.0)))),
            **radii, "cov": cov.tolist() if np.all(np.isfinite(cov)) else None,
        })
        return out

    def radii(self, rec: dict) -> dict:
        """``t68_m``, ``t95_m``, ``r68_deg``, ``r95_deg`` of one localized query: its raw radii times the
        calibrated scales (``bounds = "regression"``: scales that depend on its measures, falling back to the
        constant ones where a measure is missing)."""
        out = {}
        if self.bounds == "weighted" and self.bounds_model:
            w = _query_weights(self.bounds_model, rec)
            if w is not None:
                for axis, unit in (("t", "m"), ("r", "deg")):
                    for q in ("68", "95"):
                        scale = _weighted_quantile(np.asarray(self.bounds_model[f"ratio_{axis}"]), w, int(q) / 100.0)
                        out[f"{axis}{q}_{unit}"] = float(scale * rec[f"{axis}68_raw_{unit}"])
                return out
        for axis, unit in (("t", "m"), ("r", "deg")):
            m = self.bounds_model.get(axis) if self.bounds == "regression" else None
            z = _bound_features(rec, m["cols"]) if m else None
            for q in ("68", "95"):
                if z is not None and np.all(np.isfinite(z)):
                    scale = math.exp(float(np.dot(m["coef"], z)) + m[f"q{q}"])
                    raw = rec[f"{axis}68_raw_{unit}"]
                else:
                    scale, raw = self.scales[f"{axis}{q}"], rec[f"{axis}{q}_raw_{unit}"]
                out[f"{axis}{q}_{unit}"] = float(scale * raw)
        return out


def uncalibrated() -> PoseCalibration:
    """The map used without calibration queries: raw radii, confidence from the raw covariance."""
    return PoseCalibration(lever="covariance", calibrated=False)


def fit_calibration(records: list[dict], lever: str = "covariance", sources: dict | None = None, *,
                    bounds: str = "constant", quiet: bool = False) -> PoseCalibration:
    """Fit the radii scales and the confidence map on calibration queries with ground truth.

    Args:
        records: per query ``ok``, ``t_err_m``, ``r_err_deg`` and the :data:`MEASURES`.
        lever: the confidence's lever (:data:`LEVERS`).
        sources: recorded as is (where the queries came from).
        bounds: ``"constant"`` radii scales, ``"regression"`` on the query's measures, or ``"weighted"``: quantiles of
            the calibration queries weighted by how alike their measures are (:meth:`PoseCalibration.radii`).
        quiet: no warning about few failures (refits for reports).

    Returns:
        a :class:`PoseCalibration`; :func:`uncalibrated` if no query was localized.
    """
    if lever not in LEVERS:
        raise ValueError(f"lever: expected one of {LEVERS}, got {lever!r}")
    if bounds not in BOUNDS:
        raise ValueError(f"bounds: expected one of {BOUNDS}, got {bounds!r}")
    loc = [r for r in records if r["ok"] and math.isfinite(r["t68_raw_m"]) and math.isfinite(r["r68_raw_deg"])]
    fails = int((~successes(records)).sum())
    if len(loc) < 2:
        # the bounds cannot be scaled; the confidence is the smoothed success rate of the calibration queries
        # (for a map that localizes none of them: about 0, not the raw covariance's say)
        log.warning("pose calibration: %d localized calibration queries; bounds left uncalibrated", len(loc))
        n_f = 4 if lever == "combined" else 1
        w = [0.0] * n_f + [math.log((len(records) - fails + 1) / (fails + 1))] if records else []
        return PoseCalibration(lever=lever, weights=w, mean=[0.0] * n_f, std=[1.0] * n_f,
                               n_queries=len(records), n_failures=fails, sources=sources or {})
    t = np.array([r["t_err_m"] for r in loc])
    rr = np.array([r["r_err_deg"] for r in loc])
    scales = {}
    for key, err, q in (("t68", t, 0.68), ("t95", t, 0.95), ("r68", rr, 0.68), ("r95", rr, 0.95)):
        raw = np.array([r[f"{key}_raw_{'m' if key[0] == 't' else 'deg'}"] for r in loc])
        scales[key] = float(np.quantile(err / np.maximum(raw, 1e-12), q))
    use_spread = lever == "combined" and all(math.isfinite(r.get("spread_t_m", math.nan)) for r in loc)
    use_novelty = lever == "combined" and all(math.isfinite(r.get("novelty_m", math.nan)) for r in loc)
    if lever == "novelty" and not all(math.isfinite(r.get("novelty_m", math.nan)) for r in loc):
        raise ValueError("lever 'novelty' needs the map's training cameras")
    if lever == "spread" and not all(math.isfinite(r.get("spread_t_m", math.nan)) for r in loc):
        raise ValueError("lever 'spread' needs the RANSAC re-runs (spread_runs > 0)")
    X = np.stack([_features(r, lever, scales, use_spread, use_novelty) for r in loc])
    X = np.where(np.isfinite(X), X, np.nan)
    col_lo = np.nanmin(X, 0)
    X = np.where(np.isnan(X), col_lo - 1.0, X)  # "-inf" scores (e.g. a zero spread's log) sit below the rest
    y = successes(loc).astype(np.float64)
    w, mu, sd = _fit_logistic(X, y)
    if not quiet and (fails < 5 or fails > len(records) - 5):
        log.warning("pose calibration: %d failures among %d calibration queries: the confidence map is poorly "
                    "determined", fails, len(records))
    return PoseCalibration(lever=lever, scales=scales, weights=w.tolist(), mean=mu.tolist(), std=sd.tolist(),
                           use_spread=use_spread, use_novelty=use_novelty, bounds=bounds,
                           bounds_model=(_fit_bounds_model(loc) if bounds == "regression" else
                                         _fit_weighted_model(loc) if bounds == "weighted" else {}),
                           calibrated=True, n_queries=len(records), n_failures=fails,
                           sources=sources or {})


def bound_coverage(records: list[dict], calibration: PoseCalibration | None = None) -> dict:
    """Share (%) of the localized queries whose error lies inside each predicted radius: ``t68``, ``t95``
    (translation), ``r68``, ``r95`` (rotation); ``n`` queries counted. The radii are the records' own
    (``t68_m``, ...), or those ``calibration`` gives them."""
    if calibration is not None:
        records = [{**r, **calibration.radii(r)} for r in records if r["ok"] and math.isfinite(r["t68_raw_m"])]
    loc = [r for r in records if r["ok"] and r.get("t68_m") is not None]
    out = {"n": len(loc)}
    for key, err, unit in (("t68", "t_err_m", "m"), ("t95", "t_err_m", "m"), ("r68", "r_err_deg", "deg"),
                           ("r95", "r_err_deg", "deg")):
        out[key] = float(100.0 * np.mean([r[err] <= r[f"{key}_{unit}"] for r in loc])) if loc else math.nan
    return out


def expected_calibration_error(confidence: np.ndarray, success: np.ndarray, bins: int = 10) -> float:
    """Mean |confidence − success rate| over equal-width confidence bins, weighted by their counts (points)."""
    c = np.asarray(confidence, np.float64)
    y = np.asarray(success, np.float64)
    if not len(c) or not np.all(np.isfinite(c)):
        return math.nan
    idx = np.minimum((c * bins).astype(int), bins - 1)
    return float(100.0 * sum(abs(c[idx == b].mean() - y[idx == b].mean()) * (idx == b).sum()
                             for b in range(bins) if (idx == b).any()) / max(len(c), 1))


def uncertainty_report(records: list[dict], calibration: PoseCalibration, cal_records: list[dict]) -> dict:
    """How well the queries' confidence and bounds tell their own errors (records with ground truth and the
    outputs of :meth:`PoseCalibration.apply`): failure-detection AUROC, precision against coverage, ECE,
    bound coverage — for the confidence given, and for every lever refitted on the same ``cal_records``
    (``auroc_raw``: the lever's raw score, unfitted; the inlier count's is the DSAC*/ACE baseline)."""
    from .metrics import auroc, precision_coverage

    fail = ~successes(records)

    def scores(conf):
        pc = precision_coverage(conf, ~fail)
        return {"auroc": auroc(1.0 - np.asarray(conf), fail), "precision_at": pc["precision_at"], "auc": pc["auc"],
                "ece": expected_calibration_error(conf, ~fail),
                "mean_confidence_failures": float(np.mean(np.asarray(conf)[fail])) if fail.any() else math.nan}

    conf = np.array([r["confidence"] for r in records], np.float64)
    out = {"lever": calibration.lever, "n_queries": len(records), "n_failures": int(fail.sum()), **scores(conf),
           "bounds": bound_coverage(records), "bounds_model": calibration.bounds, "levers": {}, "bounds_by_model": {}}
    if calibration.calibrated and cal_records:
        for b in BOUNDS:
            cl = calibration if b == calibration.bounds else fit_calibration(cal_records, calibration.lever, bounds=b,
                                                                              quiet=True)
            out["bounds_by_model"][b] = bound_coverage(records, cl)
    for lever in LEVERS:
        row = {}
        if lever != "combined":
            raw = np.array([lever_score(r, lever, calibration.scales) if r["ok"] else -np.inf for r in records])
            if np.isnan(raw).any():  # e.g. spread without re-runs, epistemic of an L1 net
                continue
            row["auroc_raw"] = auroc(-np.nan_to_num(raw, neginf=-1e300, posinf=1e300), fail)
        if lever == calibration.lever:
            row.update(scores(conf))
        elif calibration.calibrated and cal_records:
            try:
                cl = fit_calibration(cal_records, lever, quiet=True)
            except ValueError:
                continue
            row.update(scores(np.array([cl.confidence(r) for r in records])))
        else:
            row.update(scores(np.zeros(len(records)) + np.nan))
        out["levers"][lever] = row
    return out
