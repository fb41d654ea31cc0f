"""How sure an answer over an index is: a calibrated confidence in [0, 1] and the ``localized`` verdict.

**Features** of an answer (:data:`FEATURES`, computed by :class:`locate.index.citywide.CityLocalizer`):

* ``score``: the render-and-compare score of the answer (edge F-score and faces IoU, 0-1);
* ``margin``: the answer's score less the best refined score of a distinct place (more than 5 m away);
  where no second place was refined apart, ``verify_margin``;
* ``verify_margin``: at the verification stage, the score of the place the answer was refined from less the
  best score of a place more than 5 m from it (repeated streets give small margins);
* ``agreement``: the share of the first retrieved views (``agree_top``) within 5 m (or one grid step) of it.

**Model.** A logistic regression of "the answer is within 5 m of the truth" on the features (standardized),
fitted by maximum likelihood with a small L2 penalty on the weights (not the intercept): scikit-learn's
``LogisticRegression`` (L-BFGS, ``C = 1 / (2 L2)``: the penalty ``L2 * |w|^2`` on the log-likelihood,
:func:`penalized_nll`). It is fitted on the index's own held-out renders (random off-grid views rendered at
build time, clean and corrupted, located without a prior), so the confidence is a calibrated probability
for views like the index's own.

**Threshold.** ``localized`` is ``confidence >= threshold``, the lowest threshold at which the calibration
answers reach ``target_precision`` (0.97) within 5 m, i.e. the most answers at that precision; where none
does, the highest confidence seen (few answers pass). Both are stored in ``index.json`` (``confidence``).
An uncalibrated index (none stored) uses :data:`DEFAULT_THRESHOLD` on a plain score rule.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

FEATURES = ("score", "margin", "verify_margin", "agreement")
TARGET_PRECISION = 0.97
DEFAULT_THRESHOLD = 0.5
L2 = 1e-2


@dataclass
class Calibration:
    """A fitted confidence model (see the module doc)."""

    weights: list[float] = field(default_factory=lambda: [0.0] * (len(FEATURES) + 1))
    mean: list[float] = field(default_factory=lambda: [0.0] * len(FEATURES))
    scale: list[float] = field(default_factory=lambda: [1.0] * len(FEATURES))
    threshold: float = DEFAULT_THRESHOLD
    fitted: bool = False
    report: dict[str, Any] = field(default_factory=dict)

    def confidence(self, features: dict[str, float]) -> float:
        """P(within 5 m) of one answer's features."""
        x = np.array([[features.get(k, 0.0) for k in FEATURES]], np.float64)
        return float(self.predict(x)[0])

    def predict(self, x: np.ndarray) -> np.ndarray:
        """Confidences of feature rows (n, len(FEATURES))."""
        x = np.atleast_2d(np.asarray(x, np.float64))
        if not self.fitted:  # no calibration: the score alone, squashed around 0.75
            return 1.0 / (1.0 + np.exp(-20.0 * (x[:, 0] - 0.75)))
        z = (x - np.asarray(self.mean)) / np.asarray(self.scale)
        w = np.asarray(self.weights)
        return 1.0 / (1.0 + np.exp(-(z @ w[1:] + w[0])))

    def localized(self, confidence: float | np.ndarray) -> bool | np.ndarray:
        return np.asarray(confidence) >= self.threshold

    def as_dict(self) -> dict[str, Any]:
        return {"model": "logistic", "features": list(FEATURES), "weights": self.weights, "mean": self.mean,
                "scale": self.scale, "threshold": self.threshold, "fitted": self.fitted,
                "target_precision": TARGET_PRECISION, **self.report}

    @staticmethod
    def from_meta(meta: dict[str, Any] | None) -> Calibration:
        if not meta or not meta.get("fitted"):
            return Calibration()
        return Calibration(list(meta["weights"]), list(meta["mean"]), list(meta["scale"]), float(meta["threshold"]),
                           True, {k: v for k, v in meta.items() if k not in ("weights", "mean", "scale", "threshold",
                                                                              "fitted", "model", "features")})


def penalized_nll(w: np.ndarray, z: np.ndarray, y: np.ndarray) -> float:
    """The fit's objective at weights ``w`` (intercept first) on standardized features ``z``: the negative
    log-likelihood plus ``L2 * |w[1:]|^2``."""
    t = w[0] + z @ w[1:]
    return float(np.sum(np.logaddexp(0.0, t) - y * t) + L2 * np.sum(np.asarray(w[1:]) ** 2))


def fit(x: np.ndarray, correct: np.ndarray, target: float = TARGET_PRECISION) -> Calibration:
    """The logistic model and threshold of feature rows ``x`` (n, len(FEATURES)) and outcomes ``correct``."""
    x = np.asarray(x, np.float64)
    y = np.asarray(correct, np.float64)
    mean = x.mean(axis=0)
    scale = np.where(x.std(axis=0) > 1e-9, x.std(axis=0), 1.0)
    z = (x - mean) / scale
    if 0 < y.sum() < len(y):
        from sklearn.linear_model import LogisticRegression

        model = LogisticRegression(C=1.0 / (2.0 * L2), solver="lbfgs", max_iter=1000, tol=1e-8)
        model.fit(z, y.astype(np.int64))
        w = np.r_[model.intercept_[0], model.coef_[0]]
    else:  # one outcome only: a constant model
        w = np.r_[10.0 if y.all() else -10.0, np.zeros(z.shape[1])]
    cal = Calibration([float(v) for v in w], [float(v) for v in mean], [float(v) for v in scale], fitted=True)
    conf = cal.predict(x)
    cal.threshold = choose_threshold(conf, y.astype(bool), target)
    cal.report = report(conf, y.astype(bool), cal.threshold)
    return cal


def choose_threshold(conf: np.ndarray, correct: np.ndarray, target: float = TARGET_PRECISION) -> float:
    """The lowest confidence at which the answers at or above it reach ``target`` precision (see the module
    doc)."""
    order = np.argsort(-conf, kind="stable")
    c, ok = conf[order], correct[order]
    precision = np.cumsum(ok) / np.arange(1, len(ok) + 1)
    good = np.flatnonzero(precision >= target)
    if len(good) == 0:
        return float(c[0]) + 1e-9 if len(c) else 1.0
    return float(c[good[-1]])


def report(conf: np.ndarray, correct: np.ndarray, threshold: float) -> dict[str, Any]:
    """Calibration figures: localized share, precision within 5 m, and how often a wrong answer is confident."""
    loc = conf >= threshold
    wrong = ~correct
    return {"n": int(len(conf)), "correct_share": float(correct.mean()) if len(conf) else None,
            "localized_share": float(loc.mean()) if len(conf) else None,
            "precision_5m": float(correct[loc].mean()) if loc.any() else None,
            "wrong_localized_share": float((loc & wrong).mean()) if len(conf) else None,
            "wrong_high_confidence_share": float((wrong & (conf >= 0.9)).sum() / max(1, wrong.sum())),
            "brier": float(np.mean((conf - correct) ** 2)) if len(conf) else None}
