"""A calibrated pose confidence: L2-regularised logistic regression on ``confidence_features``."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from pydantic import BaseModel, ConfigDict, model_validator
from scipy.special import expit, log_expit

from .evidence import FEATURE_NAMES, FEATURE_SIGNS, GEOMETRIC_FEATURE_NAMES

__all__ = ["ConfidenceModel", "roc_auc"]


class ConfidenceModel(BaseModel):
    """``sigmoid(weights . features + bias)``, the probability that a pose is correct.

    ``fit`` learns on standardised features and folds the standardisation back into ``weights``
    and ``bias``, so the stored model applies to raw feature vectors.
    """

    model_config = ConfigDict(extra="forbid", frozen=True)

    feature_names: tuple[str, ...] = FEATURE_NAMES
    weights: tuple[float, ...]
    bias: float

    @model_validator(mode="after")
    def _lengths_match(self) -> ConfidenceModel:
        if len(self.weights) != len(self.feature_names):
            raise ValueError(f"{len(self.weights)} weights for {len(self.feature_names)} features {self.feature_names}")
        unknown = [n for n in self.feature_names if n not in FEATURE_NAMES]
        if unknown:
            raise ValueError(f"unknown confidence features {unknown}; known: {FEATURE_NAMES}")
        return self

    def _columns(self, x: np.ndarray) -> np.ndarray:
        """This model's columns of feature rows x (n, len(FEATURE_NAMES)) in FEATURE_NAMES order,
        or x itself when it already has exactly this model's columns (n, len(weights))."""
        if x.ndim == 2 and x.shape[1] == len(FEATURE_NAMES):
            return x[:, [FEATURE_NAMES.index(n) for n in self.feature_names]]
        if x.ndim == 2 and x.shape[1] == len(self.weights):
            return x
        raise ValueError(f"features must be (n, {len(FEATURE_NAMES)}) or (n, {len(self.weights)}), got {x.shape}")

    @classmethod
    def default(cls) -> ConfidenceModel:
        """Hand-set weights for uncalibrated checkpoints: a prior, not a calibrated probability.

        Set so that a clean pose (~30 inliers, ratio 0.2, RMSE 0.4 x the inlier distance, 80 %
        surface agreement, 2 % free-space violation, ~400 visible points) scores ~0.9. A pose with 7 inliers, 20 %
        agreement and 30 % violation scores < 0.01. Surface agreement and free-space violation
        weigh most: RANSAC inliers alone cannot tell a pose on clutter from the object.
        """
        weights = {
            "log_inlier_count": 1.0,
            "inlier_ratio": 2.0,
            "rmse_rel": -2.0,
            "surface_agreement": 6.0,
            "free_space_violation": -8.0,
            "log_visible_points": 0.5,
        }
        return cls(feature_names=GEOMETRIC_FEATURE_NAMES, weights=tuple(weights[n] for n in GEOMETRIC_FEATURE_NAMES), bias=-8.5)

    def predict(self, features: np.ndarray) -> np.ndarray:
        """Probabilities (n,) for feature rows (n, len(FEATURE_NAMES)) (or (n, d) in this model's
        own `feature_names` order)."""
        x = self._columns(np.asarray(features, dtype=np.float64))
        return expit(x @ np.asarray(self.weights) + self.bias)

    def __call__(self, features: np.ndarray | Sequence[float]) -> float:
        """Probability in [0, 1] for one feature vector (len(FEATURE_NAMES),) (or (d,))."""
        x = np.asarray(features, dtype=np.float64)
        if x.ndim != 1:
            raise ValueError(f"features must be one vector, got {x.shape}")
        return float(self.predict(x[None])[0])

    @classmethod
    def fit(
        cls,
        features: np.ndarray,
        labels: np.ndarray,
        l2: float = 1e-2,
        feature_names: Sequence[str] = FEATURE_NAMES,
        max_iter: int = 100,
        monotone: bool = False,
    ) -> ConfidenceModel:
        """Newton's method on the mean log-loss + ``l2 / 2 * |w|^2`` (bias not penalised).

        Args:
            features: (n, d) feature rows in `feature_names` order, or (n, len(FEATURE_NAMES)) full rows.
            labels: (n,) 0/1 (pose correct or not); both classes must occur.
            l2: regularisation strength on standardised features (> 0 keeps separable data finite).
            feature_names: d names, stored with the model.
            max_iter: Newton steps at most.
            monotone: every weight must have its feature's sign (`FEATURE_SIGNS`): while one has
                the other sign, the feature with the largest such standardised weight is left out
                and the rest refitted. The model then names only the features it kept.
        """
        names = list(feature_names)
        x = np.asarray(features, dtype=np.float64)
        if x.ndim == 2 and x.shape[1] == len(FEATURE_NAMES) != len(names):
            x = x[:, [FEATURE_NAMES.index(n) for n in names]]
        while True:
            model = cls._fit_once(x, labels, l2, names, max_iter)
            scale = x.std(0)
            wrong = [i for i, (n, w) in enumerate(zip(names, model.weights)) if monotone and w * FEATURE_SIGNS.get(n, 0) < 0]
            if not wrong:
                return model
            drop = max(wrong, key=lambda i: abs(model.weights[i] * scale[i]))
            x = np.delete(x, drop, axis=1)
            del names[drop]
            if not names:
                raise ValueError("no feature keeps its expected sign: the labels do not follow the evidence")

    @classmethod
    def _fit_once(cls, features: np.ndarray, labels: np.ndarray, l2: float, feature_names: Sequence[str], max_iter: int) -> ConfidenceModel:
        """One unconstrained fit (see `fit`) of rows (n, d) in `feature_names` order."""
        x = np.asarray(features, dtype=np.float64)
        y = np.asarray(labels, dtype=np.float64).reshape(-1)
        if x.ndim != 2 or x.shape[0] != y.shape[0]:
            raise ValueError(f"features must be (n, d) with n = len(labels) = {y.shape[0]}, got {x.shape}")
        if len(feature_names) != x.shape[1]:
            raise ValueError(f"{len(feature_names)} feature names for {x.shape[1]} features")
        if not np.isin(y, (0.0, 1.0)).all() or y.min() == y.max():
            raise ValueError("labels must be 0/1 with both classes present")
        if l2 <= 0:
            raise ValueError(f"l2 must be positive, got {l2}")
        mean, scale = x.mean(0), x.std(0)
        scale = np.where(scale > 0, scale, 1.0)
        xs = np.hstack([(x - mean) / scale, np.ones((len(x), 1))])
        n, d = xs.shape
        penalty = np.full(d, l2)
        penalty[-1] = 0.0

        def objective(w: np.ndarray) -> float:
            z = xs @ w
            return float(-(y * log_expit(z) + (1 - y) * log_expit(-z)).mean() + 0.5 * (penalty * w * w).sum())

        w = np.zeros(d)
        loss = objective(w)
        for _ in range(max_iter):
            p = expit(xs @ w)
            grad = xs.T @ (p - y) / n + penalty * w
            if np.abs(grad).max() < 1e-10:
                break
            hess = (xs * (p * (1 - p))[:, None]).T @ xs / n + np.diag(penalty)
            step = np.linalg.solve(hess + 1e-12 * np.eye(d), grad)
            # Backtracking keeps the first steps on (nearly) separable data from overshooting.
            alpha = 1.0
            while alpha > 1e-8 and objective(w - alpha * step) > loss:
                alpha *= 0.5
            if alpha <= 1e-8:
                break  # no descent left at machine precision
            w = w - alpha * step
            loss = objective(w)
        weights = w[:-1] / scale
        bias = float(w[-1] - (w[:-1] * mean / scale).sum())
        return cls(feature_names=tuple(feature_names), weights=tuple(float(v) for v in weights), bias=bias)


def roc_auc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: P(score of a positive > score of a negative), ties count 1/2.

    Args:
        scores: (n,) higher = more likely positive.
        labels: (n,) 0/1; both classes must occur.
    """
    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1).astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ in length")
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        raise ValueError("roc_auc needs both positive and negative labels")
    # Mann-Whitney U with average ranks for ties.
    _, inverse, counts = np.unique(s, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)
    average_rank = upper - (counts - 1) / 2.0  # 1-based average rank of each distinct score
    ranks = average_rank[inverse]
    u = ranks[y].sum() - n_pos * (n_pos + 1) / 2.0
    return float(u / (n_pos * n_neg))
