"""A learned loop-proposal model: is latent pair (z_i, z_j) a revisit?

Logistic regression on the elementwise squared difference of the two latents
(a learned diagonal metric plus a bias):

    p(loop | z_i, z_j) = sigmoid(b + sum_d w_d (z_i,d - z_j,d)^2 + w_0 ||z_i - z_j||)

trained on pairs labelled from the recorded state (`jlaw_gtsam.data.revisits.find_state_revisits`
on the train split only): positives are state-derived revisits, negatives random pairs
at least ``min_gap`` apart that are not. The decision threshold is chosen on
validation pairs (best F1). The parameters are plain lists (``to_dict`` /
``from_dict``), so a model travels to worker processes as data.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.core.errors import JlawError


def pair_features(zi, zj) -> np.ndarray:
    zi, zj = np.atleast_2d(np.asarray(zi, float)), np.atleast_2d(np.asarray(zj, float))
    d = zi - zj
    return np.concatenate([d**2, np.linalg.norm(d, axis=1, keepdims=True)], axis=1)


def _sigmoid(x):
    return 1.0 / (1.0 + np.exp(-np.clip(x, -50, 50)))


@dataclass
class LoopModel:
    weights: np.ndarray  # (D + 1,)
    bias: float
    mean: np.ndarray  # feature standardisation
    std: np.ndarray
    threshold: float = 0.5

    @property
    def latent_dim(self) -> int:
        return len(self.weights) - 1

    def prob(self, zi, zj) -> np.ndarray:
        f = (pair_features(zi, zj) - self.mean) / self.std
        return _sigmoid(f @ self.weights + self.bias)

    def to_dict(self) -> dict:
        return {
            "weights": self.weights.tolist(),
            "bias": float(self.bias),
            "mean": self.mean.tolist(),
            "std": self.std.tolist(),
            "threshold": float(self.threshold),
        }

    @classmethod
    def from_dict(cls, d: dict) -> LoopModel:
        return cls(
            np.asarray(d["weights"], float),
            float(d["bias"]),
            np.asarray(d["mean"], float),
            np.asarray(d["std"], float),
            float(d.get("threshold", 0.5)),
        )


def fit_loop_model(
    zi, zj, labels, *, l2: float = 1e-3, steps: int = 500, lr: float = 0.5, balance: bool = True
) -> LoopModel:
    """Fit by full-batch gradient descent on the (class-balanced) logistic loss."""
    y = np.asarray(labels, float).reshape(-1)
    X = pair_features(zi, zj)
    if len(X) != len(y):
        raise JlawError(f"{len(X)} pairs but {len(y)} labels")
    if y.min() == y.max():
        raise JlawError("the loop model needs both positive and negative pairs to train on")
    mean, std = X.mean(0), X.std(0)
    std = np.where(std < 1e-9, 1.0, std)
    Xs = (X - mean) / std
    sw = np.ones_like(y)
    if balance:
        sw = np.where(y > 0.5, 0.5 / y.mean(), 0.5 / (1 - y.mean()))
    sw = sw / sw.sum()
    w, b = np.zeros(X.shape[1]), 0.0
    # Adam
    m = np.zeros(X.shape[1] + 1)
    v = np.zeros_like(m)
    for t in range(1, steps + 1):
        p = _sigmoid(Xs @ w + b)
        g = sw * (p - y)
        grad = np.r_[Xs.T @ g + l2 * w, g.sum()]
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        step = lr * 0.1 * (m / (1 - 0.9**t)) / (np.sqrt(v / (1 - 0.999**t)) + 1e-8)
        w, b = w - step[:-1], b - step[-1]
    return LoopModel(w, float(b), mean, std)


def choose_threshold(model: LoopModel, zi, zj, labels, grid=None) -> float:
    """The threshold of best F1 on validation pairs (ties: the higher threshold)."""
    y = np.asarray(labels, bool)
    p = model.prob(zi, zj)
    best, best_f1 = 0.5, -1.0
    for thr in np.linspace(0.05, 0.99, 48) if grid is None else grid:
        pred = p >= thr
        tp = np.sum(pred & y)
        f1 = 2 * tp / max(1, pred.sum() + y.sum())
        if f1 >= best_f1:
            best, best_f1 = float(thr), f1
    return best


def propose_loops(model: LoopModel, latents, usable=None, min_gap: int = 4) -> list[tuple[int, int]]:
    """For each step j, the most likely earlier step i (j - i >= min_gap, both usable) if p >= threshold."""
    z = np.asarray(latents, float)
    H = len(z)
    ok = np.ones(H, bool) if usable is None else np.asarray(usable, bool)
    out = []
    for j in range(min_gap, H):
        if not ok[j]:
            continue
        cand = np.array([i for i in range(0, j - min_gap + 1) if ok[i]])
        if not len(cand):
            continue
        p = model.prob(z[cand], np.repeat(z[j][None], len(cand), 0))
        k = int(np.argmax(p))
        if p[k] >= model.threshold:
            out.append((int(cand[k]), j))
    return out


def precision_recall(predicted, truth) -> dict:
    """Precision and recall of predicted pairs against true pairs (unordered pairs, duplicates ignored)."""
    norm = lambda pairs: {(min(int(a), int(b)), max(int(a), int(b))) for a, b in pairs}
    P, T = norm(predicted), norm(truth)
    tp = len(P & T)
    return {
        "tp": tp,
        "fp": len(P - T),
        "fn": len(T - P),
        "precision": tp / len(P) if P else float("nan"),
        "recall": tp / len(T) if T else float("nan"),
    }


__all__ = ["LoopModel", "fit_loop_model", "choose_threshold", "propose_loops", "precision_recall", "pair_features"]
