"""Geometric verification of proposed loop closures on depth images: which proposals become pose loops.

A proposal (i, j) (from a learned place model) becomes a metric loop
``X_i^-1 X_j = T`` when all three checks pass, in this order:

1. **ICP** (`jlaw_gtsam.slam.icp.icp`) of depth image j onto depth image i,
   started at the dead-reckoned relative pose, converges;
2. **forward-backward**: ICP of i onto j started at the inverse of that
   result comes back within ``fb_translation`` metres of it (a slide along
   a wall or onto a moving object rarely does);
3. **consistency** with an earlier verified proposal (i', j') at most
   ``window`` frames before it (``j - j' <= window``, ``|i - i'| <= window``):
   ``(odometry i->i') T' (odometry j'->j)`` agrees with T within
   ``consistency_translation`` metres and ``consistency_angle_deg`` (the
   odometry over a few frames is accurate, so two true loops of one revisit
   agree; wrong alignments seldom agree with each other). This is a causal
   version of pairwise consistency maximisation: the first loop of a revisit
   is not kept, and a proposal is judged only against earlier ones, so batch
   and online smoothing keep the same loops.

Pure numpy; the caller hands in depth images (or a function reading them).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative, se3_log
from jlaw_gtsam.slam.icp import IcpResult, icp


@dataclass
class VerifyOptions:
    icp_iterations: int = 40
    max_distance: float = 0.3
    min_distance: float = 0.03
    fb_translation: float = 0.005
    window: int = 40
    consistency_translation: float = 0.01
    consistency_angle_deg: float = 1.0
    stride: int = 1

    def as_dict(self) -> dict:
        return asdict(self)

    def for_width(self, width: int) -> VerifyOptions:
        """These options for depth images ``width`` pixels wide: ICP on every (width // 160)-th pixel at least
        (a 640 x 480 download is verified at 160 x 120, as the 64-128 px stand-in scenes are at full size)."""
        return replace(self, stride=max(int(self.stride), int(width) // 160))


@dataclass
class Candidate:
    i: int
    j: int
    relative: np.ndarray | None  # ICP result (None when ICP could not run: no depth)
    stage: str  # "no-depth", "icp", "forward-backward", "consistency", "accepted"
    icp: IcpResult | None = None


@dataclass
class LoopVerifier:
    """Feeds proposals in order of j; `check` returns each one's verdict (see the module docstring)."""

    camera_K: np.ndarray
    depth_of: Callable[[int], np.ndarray | None]
    odometry_poses: np.ndarray  # (N, 4, 4) dead-reckoned poses
    options: VerifyOptions = field(default_factory=VerifyOptions)
    verified: list = field(default_factory=list)  # (i, j, T) that passed ICP and forward-backward

    def check(self, i: int, j: int) -> Candidate:
        if self.verified and j < self.verified[-1][1]:
            raise JlawError(f"proposals must come in order of j: ({i}, {j}) after j = {self.verified[-1][1]}")
        o = self.options
        di, dj = self.depth_of(i), self.depth_of(j)
        if di is None or dj is None:
            return Candidate(i, j, None, "no-depth")
        D = self.odometry_poses
        T0 = relative(D[i], D[j])
        fwd = icp(
            di,
            dj,
            self.camera_K,
            T0,
            iterations=o.icp_iterations,
            max_distance=o.max_distance,
            min_distance=o.min_distance,
            stride=o.stride,
        )
        if not fwd.converged:
            return Candidate(i, j, fwd.relative, "icp", fwd)
        back = icp(
            dj,
            di,
            self.camera_K,
            np.linalg.inv(fwd.relative),
            iterations=max(1, o.icp_iterations // 2),
            max_distance=o.min_distance,
            min_distance=o.min_distance,
            stride=o.stride,
        )
        if np.linalg.norm(se3_log(fwd.relative @ back.relative)[3:]) > o.fb_translation:
            return Candidate(i, j, fwd.relative, "forward-backward", fwd)
        agree = False
        for i2, j2, T2 in reversed(self.verified):
            if j - j2 > o.window:
                break
            if abs(i - i2) > o.window:
                continue
            pred = relative(D[i], D[i2]) @ T2 @ relative(D[j2], D[j])
            d = se3_log(relative(pred, fwd.relative))
            if (
                np.linalg.norm(d[3:]) <= o.consistency_translation
                and np.degrees(np.linalg.norm(d[:3])) <= o.consistency_angle_deg
            ):
                agree = True
                break
        self.verified.append((i, j, fwd.relative))
        return Candidate(i, j, fwd.relative, "accepted" if agree else "consistency", fwd)


__all__ = ["VerifyOptions", "Candidate", "LoopVerifier"]
