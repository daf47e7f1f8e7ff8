"""A synthetic coupled world for the demo and for tests: SE(3) trajectories with revisits.

The world has a hidden smooth map from place to latent state, ``z = f(x)``
(a fixed random network of the pose). A trajectory flies a closed 3-D circuit
several times, so it comes back to earlier places. What a user would record:

- ``targets``: noisy "encoder" latents f(x_t) + noise, with a few outliers and a
  visual outage (steps where no observation exists);
- ``actions``: the commanded relative motion as a twist [omega, v];
- ``odometry``: the measured relative pose, with noise and a slow drift;
- ``revisits``: pairs (i, j) of steps at the same place on different laps.

Pure numpy / torch: nothing here knows of GTSAM.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.data.revisits import find_pose_revisits
from jlaw_gtsam.models.networks import mlp, pose_features


class WorldLatentMap(torch.nn.Module):
    """The hidden place -> latent map of the synthetic world (fixed random weights)."""

    def __init__(self, latent_dim: int = 8, seed: int = 0, hidden: int = 32):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.net = mlp([12, hidden, latent_dim]).double()
        with torch.no_grad():
            first, last = self.net[0], self.net[-1]
            first.weight.copy_(torch.randn(first.weight.shape, generator=gen, dtype=torch.float64) * 0.5)
            first.bias.copy_(torch.randn(first.bias.shape, generator=gen, dtype=torch.float64) * 0.3)
            last.weight.copy_(torch.randn(last.weight.shape, generator=gen, dtype=torch.float64) / hidden**0.5)
            last.bias.zero_()
        self.eval()

    def forward(self, T: torch.Tensor) -> torch.Tensor:
        return self.net(pose_features(T.to(torch.float64)))


@dataclass
class CoupledRecording:
    """One recorded trajectory of the synthetic world (arrays, one row per step)."""

    poses: np.ndarray  # (T, 4, 4) true camera-to-world poses
    latents: np.ndarray  # (T, D) true latents f(x_t)
    targets: np.ndarray  # (T, D) encoder observations (rows outside `observed` are meaningless)
    observed: np.ndarray  # (T,) bool
    actions: np.ndarray  # (T-1, 6) commanded twists
    odometry: np.ndarray  # (T-1, 4, 4) measured relative poses
    revisits: list[tuple[int, int]] = field(default_factory=list)

    @property
    def length(self) -> int:
        return self.poses.shape[0]

    @property
    def latent_dim(self) -> int:
        return self.latents.shape[1]


def circuit(steps: int, laps: float = 2.0, radius: float = 3.0, seed: int = 0) -> np.ndarray:
    """Poses flying a wavy closed circuit ``laps`` times (camera looking along the path)."""
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, size=3)
    theta = np.linspace(0.0, 2 * np.pi * laps, steps, endpoint=False)
    poses = np.empty((steps, 4, 4))
    for i, th in enumerate(theta):
        pos = np.array([radius * np.cos(th), radius * np.sin(th), 0.4 * np.sin(2 * th + phase[0])])
        yaw = th + np.pi / 2
        pitch = 0.15 * np.sin(3 * th + phase[1])
        roll = 0.1 * np.sin(2 * th + phase[2])
        poses[i] = (
            se3_exp(np.r_[0, 0, yaw, 0, 0, 0])
            @ se3_exp(np.r_[0, pitch, 0, 0, 0, 0])
            @ se3_exp(np.r_[roll, 0, 0, 0, 0, 0])
        )
        poses[i, :3, 3] = pos
    return poses


def random_walk(steps: int, seed: int, speed: float = 0.25) -> np.ndarray:
    """A smooth random SE(3) walk near the origin, for fitting networks on varied places."""
    rng = np.random.default_rng(seed)
    poses = np.empty((steps, 4, 4))
    T = se3_exp(np.r_[rng.normal(0, 0.3, 3), rng.uniform(-3, 3, 2), rng.normal(0, 0.3)])
    twist = np.zeros(6)
    for i in range(steps):
        poses[i] = T
        twist = 0.8 * twist + 0.2 * np.r_[rng.normal(0, 0.15, 3), speed, rng.normal(0, 0.1, 2)]
        T = T @ se3_exp(twist)
        if np.linalg.norm(T[:3, 3]) > 4.0:  # turn back towards the middle
            T[:3, 3] *= 4.0 / np.linalg.norm(T[:3, 3])
            twist[2] += 0.5
    return poses


def decode_world(world: WorldLatentMap, poses: np.ndarray) -> np.ndarray:
    with torch.no_grad():
        return world(torch.as_tensor(poses)).numpy()


def record(
    world: WorldLatentMap,
    poses: np.ndarray,
    seed: int = 0,
    obs_sigma: float = 0.05,
    outlier_rate: float = 0.05,
    outage: tuple[float, float] | None = (0.55, 0.75),
    odo_sigma: tuple[float, float] = (0.004, 0.01),
    odo_drift: float = 0.004,
    revisit_radius: float = 0.35,
    revisit_min_gap: int = 10,
) -> CoupledRecording:
    """Record a trajectory of the world: noisy observations, actions, drifting odometry, revisits."""
    rng = np.random.default_rng(seed)
    T = poses.shape[0]
    latents = decode_world(world, poses)
    D = latents.shape[1]
    targets = latents + rng.normal(0, obs_sigma, size=latents.shape)
    outliers = rng.random(T) < outlier_rate
    targets[outliers] += rng.normal(0, 1.0, size=(int(outliers.sum()), D))
    observed = np.ones(T, bool)
    if outage is not None:
        observed[int(outage[0] * T) : int(outage[1] * T)] = False
    observed[0] = True
    actions = np.stack([se3_log(relative(poses[t], poses[t + 1])) for t in range(T - 1)])
    odometry = np.empty((T - 1, 4, 4))
    for t in range(T - 1):
        noise = np.r_[rng.normal(0, odo_sigma[0], 3), rng.normal(0, odo_sigma[1], 3)]
        noise[2] += odo_drift  # a constant yaw bias: dead reckoning drifts
        odometry[t] = se3_exp(actions[t]) @ se3_exp(noise)
    return CoupledRecording(
        poses=poses,
        latents=latents,
        targets=targets,
        observed=observed,
        actions=actions,
        odometry=odometry,
        revisits=find_pose_revisits(
            poses, max_distance=revisit_radius, max_angle_deg=None, min_gap=revisit_min_gap + 1
        ).pairs(),
    )


def transitions(world: WorldLatentMap, walks: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(z_t, a_t, z_{t+1}) from a set of trajectories, for fitting a predictor."""
    zs, acts, nxt = [], [], []
    for poses in walks:
        z = decode_world(world, poses)
        a = np.stack([se3_log(relative(poses[t], poses[t + 1])) for t in range(len(poses) - 1)])
        zs.append(z[:-1]), acts.append(a), nxt.append(z[1:])
    return np.concatenate(zs), np.concatenate(acts), np.concatenate(nxt)
