"""Geometric loop proposals from the dead-reckoned trajectory alone (no learned model), and their union with
the place model's.

Classical SLAM proposes a loop where the odometry says the camera is back near
an earlier pose, within what the odometry may have drifted since. For every
``stride``-th query frame j, the candidates are the frames i at least
``min_gap`` frames earlier whose dead-reckoned position is within

    r(i, j) = min(max_radius, radius + drift * L(i, j))

of frame j's, ``L(i, j)`` the dead-reckoned path length from i to j (the
odometry's error grows with the distance travelled), and whose viewing
directions (camera z axes) are within ``angle_deg``. The candidate with the
smallest ``d / r(i, j) + angle / angle_deg`` is proposed (``per_query``: that
many, best first). Verification (`jlaw_gtsam.slam.loop_closure`) decides;
the proposals use frames <= j only, so batch and online smoothing see the same
ones.

**Short hops** (``skip``, default 15 frames): every query frame j is also
proposed with frame j - skip. This is not a revisit but the same measurement:
the two depth images overlap, and their alignment is far closer to the truth
than the frame-to-frame odometry composed over the hop. Measured on a
640 x 480 generated download (jlaw0_1, every 20th frame): over 10 frames the
odometry was 16.8 mm off (median) and the alignment 2.3 mm; over 20 frames
33.3 against 3.4 mm; over 40 frames 61.3 against 34.9 mm (the overlap runs
out). The odometry's errors are correlated from frame to frame (its path was
4.8 % too long on that camera path), which loops between laps cannot observe;
the hops measure the motion over 15 frames directly (there the pose graph's
ATE went from 0.108 to 0.093 m with them). Verification (drift,
forward-backward, consistency) applies to them as to every proposal.

`union` merges them with the place model's proposals (i, j, probability):
sorted by j then i, a pair proposed by both kept once with the place model's
probability, the source of each recorded ("place", "geometric", "both").
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from jlaw_gtsam.core.errors import JlawError

#: what `jlaw smooth --loop-proposals` accepts
SOURCES = ("both", "place", "geometric")


@dataclass(frozen=True)
class GeometricProposals:
    min_gap: int = 90
    stride: int = 5
    radius: float = 0.3  # [m] at zero path length
    drift: float = 0.05  # [m] of radius per metre of dead-reckoned path since frame i
    max_radius: float = 1.5  # [m]
    angle_deg: float = 30.0
    per_query: int = 1
    #: also propose (j - skip, j) for every query frame (0: off): a short hop whose depth images overlap, measured
    #: by alignment instead of the frame-to-frame odometry (which drifts over it; see the module docstring)
    skip: int = 15

    def __post_init__(self):
        if int(self.min_gap) < 1 or int(self.stride) < 1 or int(self.per_query) < 1:
            raise JlawError(f"min_gap, stride and per_query must be >= 1, got {self.min_gap}, {self.stride}, "
                            f"{self.per_query}")  # fmt: skip
        if not (self.radius > 0 and self.drift >= 0 and self.max_radius >= self.radius):
            raise JlawError(f"need radius > 0, drift >= 0, max_radius >= radius, got {self.radius}, {self.drift}, "
                            f"{self.max_radius}")  # fmt: skip
        if int(self.skip) < 0 or (int(self.skip) and int(self.skip) >= int(self.min_gap)):
            raise JlawError(f"need 0 <= skip < min_gap, got {self.skip}")
        if not 0 < self.angle_deg <= 180:
            raise JlawError(f"need 0 < angle_deg <= 180, got {self.angle_deg}")

    def as_dict(self) -> dict:
        return asdict(self)

    def radius_at(self, path_length) -> np.ndarray:
        """The search radius [m] for a dead-reckoned path length [m] since the earlier frame."""
        return np.minimum(self.max_radius, self.radius + self.drift * np.asarray(path_length, float))

    def propose_at(self, poses: np.ndarray, j: int, path: np.ndarray | None = None) -> list[tuple[int, int, float]]:
        """(i, j, nan) proposed for query frame j (revisits best first, then the short hop), from ``poses[: j + 1]``."""
        if j % int(self.stride):
            return []
        hop = [(j - int(self.skip), int(j), math.nan)] if int(self.skip) and j >= int(self.skip) else []
        last = j - int(self.min_gap) + 1
        if last <= 0:
            return hop
        P = np.asarray(poses, float)
        if path is None:
            path = path_lengths(P[: j + 1])
        d = np.linalg.norm(P[:last, :3, 3] - P[j, :3, 3], axis=1)
        cos = np.clip(P[:last, :3, 2] @ P[j, :3, 2], -1.0, 1.0)
        ang = np.degrees(np.arccos(cos))
        r = self.radius_at(path[j] - path[:last])
        ok = np.nonzero((d <= r) & (ang <= self.angle_deg))[0]
        if not len(ok):
            return hop
        score = d[ok] / r[ok] + ang[ok] / self.angle_deg
        best = ok[np.argsort(score, kind="stable")[: int(self.per_query)]]
        return sorted([(int(i), int(j), math.nan) for i in best]) + hop

    def propose(self, poses: np.ndarray) -> list[tuple[int, int, float]]:
        """(i, j, nan) for every query frame, sorted by j (and by score within one j)."""
        P = np.asarray(poses, float)
        if P.ndim != 3 or P.shape[1:] != (4, 4):
            raise JlawError(f"poses must be (N, 4, 4), got {P.shape}")
        path = path_lengths(P)
        out = []
        for j in range(len(P)):
            out += self.propose_at(P, j, path)
        return out


def path_lengths(poses: np.ndarray) -> np.ndarray:
    """(N,) dead-reckoned path length [m] from frame 0 to each frame (sum of the step translations)."""
    P = np.asarray(poses, float)
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    return np.concatenate([[0.0], np.cumsum(steps)])


def union(place: list, geometric: list) -> tuple[list[tuple[int, int, float]], list[str]]:
    """(proposals sorted by (j, i), the source of each): see the module docstring."""
    merged: dict[tuple[int, int], list] = {}
    for i, j, p in place:
        merged[(int(i), int(j))] = [float(p), "place"]
    for i, j, _ in geometric:
        k = (int(i), int(j))
        if k in merged:
            merged[k][1] = "both"
        else:
            merged[k] = [math.nan, "geometric"]
    keys = sorted(merged, key=lambda k: (k[1], k[0]))
    return [(i, j, merged[(i, j)][0]) for i, j in keys], [merged[k][1] for k in keys]


__all__ = ["GeometricProposals", "path_lengths", "union", "SOURCES"]
