"""Benchmark problems: latent chains and coupled pose-latent graphs, built from arrays.

Every problem is built from a seed and a few sizes only, so a worker process
(see `jlaw_gtsam.core.parallel`) can rebuild the same graph from plain data.
Each builder returns a `Problem` that can produce three graphs over the same
variables:

- ``learned``: the J-LAW graph, MLP transitions as `TransitionFactor`s
  (gtsam.CustomFactors with torch Jacobians);
- ``native``: the same sparsity built from native GTSAM factors only
  (``BetweenFactorVector`` in place of the transition factor, ``BetweenFactorPose3``
  in place of the coupling), the floor for what any Python factor can cost.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import torch

from jlaw_gtsam.core.keys import X, Z
from jlaw_gtsam.factors import CouplingFactor, TransitionFactor
from jlaw_gtsam.factors.latent import observation_factor
from jlaw_gtsam.factors.noise import gaussian
from jlaw_gtsam.factors.pose import motion_factor, pose_prior
from jlaw_gtsam.models.networks import mlp, pose_features


class BenchPredictor(torch.nn.Module):
    """P(z, a) = c z + W2 tanh(W1 [z, a] + b1) + b2 (float64, c = 0.95): the benchmark transition network.

    The contraction keeps long rollouts bounded, so a chain of any length is a
    well-posed problem and LM needs a similar number of iterations at every T.
    """

    def __init__(self, dim: int, action_dim: int, hidden: int, seed: int, decay: float = 0.95):
        super().__init__()
        self.decay = decay
        gen = torch.Generator().manual_seed(seed)
        self.net = mlp([dim + action_dim, hidden, dim]).to(torch.float64)
        with torch.no_grad():
            for i, lin in enumerate(m for m in self.net if isinstance(m, torch.nn.Linear)):
                scale = 1.0 if i == 0 else 0.5
                lin.weight.copy_(
                    torch.randn(lin.weight.shape, generator=gen, dtype=torch.float64) * scale / np.sqrt(lin.in_features)
                )
                lin.bias.copy_(0.1 * torch.randn(lin.bias.shape, generator=gen, dtype=torch.float64))
        self.eval()

    def forward(self, z, a) -> torch.Tensor:
        return self.decay * z + self.net(torch.cat([z, a], dim=-1))


class BenchDecoder(torch.nn.Module):
    """h(T) = MLP(translation, rotation entries) (float64): the benchmark pose decoder."""

    def __init__(self, dim: int, hidden: int, seed: int):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.net = mlp([12, hidden, dim]).to(torch.float64)
        with torch.no_grad():
            for lin in (m for m in self.net if isinstance(m, torch.nn.Linear)):
                lin.weight.copy_(
                    torch.randn(lin.weight.shape, generator=gen, dtype=torch.float64) / np.sqrt(lin.in_features)
                )
                lin.bias.copy_(0.1 * torch.randn(lin.bias.shape, generator=gen, dtype=torch.float64))
        self.eval()

    def forward(self, T) -> torch.Tensor:
        return self.net(pose_features(T))


@dataclass(frozen=True)
class ChainSpec:
    """A latent chain (``poses=False``) or a coupled pose-latent chain (``poses=True``)."""

    T: int
    D: int
    action_dim: int = 2
    hidden: int = 128
    seed: int = 0
    poses: bool = False
    obs_sigma: float = 0.3
    trans_sigma: float = 0.1
    cauchy_scale: float | None = None  # default 2 sqrt(D): inliers keep weight ~0.8, outliers ~0.01
    outlier_fraction: float = 0.05
    couple_sigma: float = 0.3

    @property
    def name(self) -> str:
        return f"{'pose+latent' if self.poses else 'latent'} T={self.T} D={self.D}"


@dataclass
class Problem:
    spec: ChainSpec
    predictor: BenchPredictor
    decoder: BenchDecoder | None
    actions: np.ndarray  # (T-1, A)
    targets: np.ndarray  # (T, D) observation targets (with outliers)
    truth_z: np.ndarray  # (T, D)
    truth_poses: list | None
    odometry: list | None
    initial: gtsam.Values

    @property
    def trans_sigma(self) -> float:
        """The transition sigma; the coupled problem's predictor is not the process, so it is loose there."""
        return self.spec.trans_sigma if not self.spec.poses else 1.0

    def learned_graph(self) -> gtsam.NonlinearFactorGraph:
        s = self.spec
        g = self._common()
        noise = gaussian(s.D, self.trans_sigma)
        for t in range(s.T - 1):
            g.add(TransitionFactor(self.predictor, Z(t), Z(t + 1), self.actions[t], noise))
        if s.poses:
            cn = gaussian(s.D, s.couple_sigma)
            for t in range(s.T):
                g.add(CouplingFactor(self.decoder, X(t), Z(t), cn))
        return g

    def native_graph(self) -> gtsam.NonlinearFactorGraph:
        """The same variables and sparsity from native GTSAM factors (the floor)."""
        s = self.spec
        g = self._common()
        noise = gaussian(s.D, self.trans_sigma)
        for t in range(s.T - 1):
            g.add(gtsam.BetweenFactorVector(Z(t), Z(t + 1), self.truth_z[t + 1] - self.truth_z[t], noise))
        if s.poses:
            # a pose-latent pair has no native factor; a D-dim BetweenFactor cannot join a Pose3 and a vector,
            # so the floor couples each latent to a prior (same latent block sparsity) and each pose to a
            # pose prior (same pose block sparsity).
            cn = gaussian(s.D, s.couple_sigma)
            for t in range(s.T):
                g.add(gtsam.PriorFactorVector(Z(t), self.truth_z[t], cn))
                g.add(gtsam.PriorFactorPose3(X(t), self.truth_poses[t], gtsam.noiseModel.Isotropic.Sigma(6, 0.3)))
        return g

    def _common(self) -> gtsam.NonlinearFactorGraph:
        s = self.spec
        g = gtsam.NonlinearFactorGraph()
        scale = 2.0 * np.sqrt(s.D) if s.cauchy_scale is None else s.cauchy_scale
        for t in range(s.T):
            g.add(observation_factor(Z(t), self.targets[t], sigma=s.obs_sigma, cauchy_scale=scale))
        if s.poses:
            g.add(pose_prior(X(0), self.truth_poses[0]))
            for t in range(s.T - 1):
                g.add(motion_factor(X(t), X(t + 1), self.odometry[t], sigmas=np.array([0.02] * 3 + [0.05] * 3)))
        return g


def make_problem(spec: ChainSpec) -> Problem:
    """A deterministic problem: true latents rolled out by the predictor, noisy targets with outliers."""
    rng = np.random.default_rng(spec.seed)
    pred = BenchPredictor(spec.D, spec.action_dim, spec.hidden, spec.seed + 1)
    dec = BenchDecoder(spec.D, 64, spec.seed + 2) if spec.poses else None
    actions = rng.normal(size=(spec.T - 1, spec.action_dim))
    truth_poses = odometry = None
    if spec.poses:
        truth_poses = [gtsam.Pose3()]
        for _ in range(spec.T - 1):
            xi = np.concatenate([rng.normal(scale=0.05, size=3), [0.3, 0, 0] + rng.normal(scale=0.05, size=3)])
            truth_poses.append(truth_poses[-1].compose(gtsam.Pose3.Expmap(xi)))
        odometry = [
            truth_poses[t]
            .between(truth_poses[t + 1])
            .retract(np.concatenate([rng.normal(scale=0.02, size=3), rng.normal(scale=0.05, size=3)]))
            for t in range(spec.T - 1)
        ]
        with torch.no_grad():  # latents seen by the camera: the decoder of the true poses
            truth_z = dec(torch.as_tensor(np.stack([p.matrix() for p in truth_poses]))).numpy().copy()
    else:
        z = np.zeros((spec.T, spec.D))
        z[0] = rng.normal(size=spec.D)
        with torch.no_grad():
            for t in range(spec.T - 1):
                z[t + 1] = pred(torch.as_tensor(z[t : t + 1]), torch.as_tensor(actions[t : t + 1]))[0].numpy()
                z[t + 1] += rng.normal(scale=spec.trans_sigma, size=spec.D)
        truth_z = z
    targets = truth_z + rng.normal(scale=spec.obs_sigma, size=truth_z.shape)
    n_out = int(round(spec.outlier_fraction * spec.T))
    bad = rng.choice(spec.T, size=n_out, replace=False)
    targets[bad] += rng.normal(scale=5.0, size=(n_out, spec.D))
    initial = gtsam.Values()
    for t in range(spec.T):
        initial.insert(Z(t), targets[t] + rng.normal(scale=0.5, size=spec.D))
    if spec.poses:
        pose = truth_poses[0]
        for t in range(spec.T):
            initial.insert(X(t), pose)
            if t + 1 < spec.T:
                pose = pose.compose(odometry[t])
    return Problem(spec, pred, dec, actions, targets, truth_z, truth_poses, odometry, initial)
