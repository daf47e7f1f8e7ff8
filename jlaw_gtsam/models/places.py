"""Place recognition for SE(3) sequences: which earlier frame does frame j revisit? (learned, latents only)

A `PlaceModel` is the loop-proposal model of `jlaw_gtsam.models.loops` (a
logistic regression on the squared differences of two frozen-encoder
latents) plus the rules that turn its probabilities into proposals along a
sequence:

- every ``stride``-th frame j is a query; its candidates are the frames i at
  least ``min_gap`` frames earlier whose **dead-reckoned** poses (integrated
  odometry, available online too) are within ``gate_distance`` metres and
  ``gate_angle_deg`` of viewing direction of frame j's (odometry gating, as
  classical SLAM gates loop candidates by the odometry's uncertainty);
- the candidate of highest probability is proposed if it reaches the
  model's ``threshold``.

A proposal at frame j looks only at frames up to j, so batch and online
smoothing see the same proposals. The model is trained by the caller on
pairs of training frames labelled from their ground-truth poses (`fit_place_model`);
at smoothing time it sees latents and odometry only. Its parameters are
plain lists (``to_dict`` / ``from_dict``), kept in a checkpoint's meta.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models.loops import LoopModel, choose_threshold, fit_loop_model


@dataclass
class PlaceModel:
    loop: LoopModel
    min_gap: int = 90
    stride: int = 5
    gate_distance: float = 0.6
    gate_angle_deg: float = 35.0
    #: the revisit definition the labels were made with (ground-truth distance [m] and angle [deg])
    label_distance: float = 0.3
    label_angle_deg: float = 20.0

    def __post_init__(self):
        if int(self.min_gap) < 1 or int(self.stride) < 1:
            raise JlawError(f"min_gap and stride must be >= 1, got {self.min_gap}, {self.stride}")
        if not (self.gate_distance > 0 and 0 < self.gate_angle_deg <= 180):
            raise JlawError(
                f"need gate_distance > 0 and 0 < gate_angle_deg <= 180, got {self.gate_distance}, {self.gate_angle_deg}"
            )

    @property
    def latent_dim(self) -> int:
        return self.loop.latent_dim

    def candidates(self, poses: np.ndarray, j: int) -> np.ndarray:
        """Frames i <= j - min_gap whose (dead-reckoned) pose is within the gate of frame j's."""
        last = j - int(self.min_gap) + 1
        if last <= 0:
            return np.zeros(0, np.int64)
        P = np.asarray(poses, float)
        d = np.linalg.norm(P[:last, :3, 3] - P[j, :3, 3], axis=1)
        c = P[:last, :3, 2] @ P[j, :3, 2]
        ok = (d <= self.gate_distance) & (c >= math.cos(math.radians(self.gate_angle_deg)))
        return np.nonzero(ok)[0]

    def propose_at(self, latents: np.ndarray, poses: np.ndarray, j: int) -> tuple[int, float] | None:
        """(i, probability) proposed for query frame j, or None (no candidate, or none reaches the threshold)."""
        if j % int(self.stride):
            return None
        cand = self.candidates(poses, j)
        if not len(cand):
            return None
        z = np.asarray(latents, float)
        p = self.loop.prob(z[cand], np.repeat(z[j][None], len(cand), 0))
        k = int(np.argmax(p))
        return (int(cand[k]), float(p[k])) if p[k] >= self.loop.threshold else None

    def propose(self, latents: np.ndarray, poses: np.ndarray) -> list[tuple[int, int, float]]:
        """(i, j, probability) for every query frame of the sequence, sorted by j."""
        z = np.asarray(latents, float)
        if z.ndim != 2 or z.shape[1] != self.latent_dim:
            raise JlawError(f"latents must be (N, {self.latent_dim}), got {z.shape}")
        if len(poses) != len(z):
            raise JlawError(f"{len(z)} latents but {len(poses)} poses")
        out = []
        for j in range(len(z)):
            r = self.propose_at(z, poses, j)
            if r is not None:
                out.append((r[0], j, r[1]))
        return out

    def to_dict(self) -> dict:
        return {
            "loop": self.loop.to_dict(),
            "min_gap": int(self.min_gap),
            "stride": int(self.stride),
            "gate_distance": float(self.gate_distance),
            "gate_angle_deg": float(self.gate_angle_deg),
            "label_distance": float(self.label_distance),
            "label_angle_deg": float(self.label_angle_deg),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PlaceModel:
        try:
            return cls(LoopModel.from_dict(d["loop"]), **{k: v for k, v in d.items() if k != "loop"})
        except (KeyError, TypeError) as exc:
            raise JlawError(f"malformed place model ({exc})") from None


def fit_place_model(
    train: tuple[np.ndarray, np.ndarray, np.ndarray],
    val: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    **rules,
) -> PlaceModel:
    """Fit the pair classifier on ``train`` = (zi, zj, labels); pick its threshold on ``val`` (best F1)
    or, without validation pairs, on the training pairs. ``rules``: `PlaceModel` fields."""
    lm = fit_loop_model(*train)
    lm.threshold = choose_threshold(lm, *(val if val is not None and len(val[2]) else train))
    return PlaceModel(lm, **rules)


__all__ = ["PlaceModel", "fit_place_model"]
