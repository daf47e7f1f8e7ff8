"""Small float64 torch networks and graph-building helpers shared by the tests.

Everything here is deterministic given a seed, so a failing test reproduces.
Nothing here uses the library's own Jacobian machinery: the finite-difference
helpers go through ``factor.unwhitenedError`` and GTSAM's ``Pose3.retract``
only, so they are an independent reference for the analytic Jacobians.
"""

from __future__ import annotations

import gtsam
import numpy as np
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import M, X, Z

DT = torch.float64


# ---------------------------------------------------------------------------
# Networks


def _linear(n_in, n_out, gen, scale=1.0):
    lin = torch.nn.Linear(n_in, n_out, dtype=DT)
    with torch.no_grad():
        lin.weight.copy_(torch.randn(n_out, n_in, generator=gen, dtype=DT) * scale / np.sqrt(n_in))
        lin.bias.copy_(torch.randn(n_out, generator=gen, dtype=DT) * 0.3)
    return lin


class MLPPredictor(torch.nn.Module):
    """P(z, a) = z + W2 tanh(W1 [z, a] + b1) + b2, a residual tanh MLP."""

    def __init__(self, dim, action_dim, hidden=16, seed=0, scale=1.0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.l1 = _linear(dim + action_dim, hidden, gen, 1.5)
        self.l2 = _linear(hidden, dim, gen, scale)

    def forward(self, z, a):
        return z + self.l2(torch.tanh(self.l1(torch.cat([z, a], dim=1))))

    def numpy_forward(self, z, a):
        """The same map for one (z, a) pair, evaluated independently of the factor code."""
        with torch.no_grad():
            return self(torch.as_tensor(z, dtype=DT)[None], torch.as_tensor(a, dtype=DT)[None])[0].numpy()


class LinearPredictor(torch.nn.Module):
    """P(z, a) = A z + B a with fixed matrices."""

    def __init__(self, A, B):
        super().__init__()
        self.register_buffer("A", torch.as_tensor(np.asarray(A), dtype=DT))
        self.register_buffer("B", torch.as_tensor(np.asarray(B), dtype=DT))

    def forward(self, z, a):
        return z @ self.A.T + a @ self.B.T


class PoseMLPDecoder(torch.nn.Module):
    """h(T) = MLP of the 12 entries [R | t] of the (B, 4, 4) pose matrix."""

    def __init__(self, dim, hidden=16, seed=0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.l1 = _linear(12, hidden, gen, 1.5)
        self.l2 = _linear(hidden, dim, gen, 1.0)

    def forward(self, T):
        x = T[:, :3, :4].reshape(T.shape[0], 12)
        return self.l2(torch.tanh(self.l1(x)))

    def numpy_forward(self, pose: gtsam.Pose3):
        with torch.no_grad():
            return self(torch.as_tensor(pose.matrix(), dtype=DT)[None])[0].numpy()


class LinearDecoder(torch.nn.Module):
    """h(s) = C s + d (for proprioceptive measurements)."""

    def __init__(self, C, d):
        super().__init__()
        self.register_buffer("C", torch.as_tensor(np.asarray(C), dtype=DT))
        self.register_buffer("d", torch.as_tensor(np.asarray(d), dtype=DT))

    def forward(self, s):
        return s @ self.C.T + self.d


class MLPDecoder(torch.nn.Module):
    """h(s) = tanh MLP of a measurement vector."""

    def __init__(self, s_dim, dim, hidden=8, seed=0):
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.l1 = _linear(s_dim, hidden, gen, 1.5)
        self.l2 = _linear(hidden, dim, gen, 1.0)

    def forward(self, s):
        return self.l2(torch.tanh(self.l1(s)))


class WrongShapePredictor(torch.nn.Module):
    """Returns (B, D + 1): one output too many."""

    def __init__(self, dim, action_dim):
        super().__init__()
        self.lin = torch.nn.Linear(dim + action_dim, dim + 1, dtype=DT)

    def forward(self, z, a):
        return self.lin(torch.cat([z, a], dim=1))


class NaNPredictor(torch.nn.Module):
    """Returns NaN in the residual."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(1, dtype=DT))

    def forward(self, z, a):
        return z * self.w * float("nan")


class NaNJacobianPredictor(torch.nn.Module):
    """Finite value but a 0/0 derivative at z = 0: P(z) = sqrt(|z|)."""

    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(1, dtype=DT))

    def forward(self, z, a):
        return self.w * z.abs().sqrt()


# ---------------------------------------------------------------------------
# Random inputs


def random_pose(rng: np.random.Generator, rot=1.0, trans=2.0) -> gtsam.Pose3:
    xi = np.concatenate([rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)])
    return gtsam.Pose3.Expmap(xi)


def pose_distance(a: gtsam.Pose3, b: gtsam.Pose3) -> float:
    """max |Logmap(a^-1 b)|, zero iff the poses agree."""
    return float(np.abs(gtsam.Pose3.Logmap(a.between(b))).max())


# ---------------------------------------------------------------------------
# Finite differences through the factor's own residual and GTSAM's retract


def replaced(values: gtsam.Values, key: int, new) -> gtsam.Values:
    out = gtsam.Values(values)
    out.update(key, new)
    return out


def numeric_jacobian(factor, values: gtsam.Values, key: int, eps=1e-6) -> np.ndarray:
    """Central differences of ``factor.unwhitenedError`` along the tangent directions of ``key``.

    A Pose3 is perturbed with GTSAM's own ``retract`` (``X * Expmap(eps e_i)``),
    a vector by plain addition.
    """
    is_pose = True
    try:
        base = values.atPose3(key)
    except RuntimeError:
        is_pose = False
        base = values.atVector(key)
    n = 6 if is_pose else base.shape[0]
    cols = []
    for i in range(n):
        e = np.zeros(n)
        e[i] = eps
        if is_pose:
            plus, minus = base.retract(e), base.retract(-e)
        else:
            plus, minus = base + e, base - e
        rp = factor.unwhitenedError(replaced(values, key, plus))
        rm = factor.unwhitenedError(replaced(values, key, minus))
        cols.append((rp - rm) / (2 * eps))
    return np.stack(cols, axis=1)


def unwhitened_jacobians(factor, values: gtsam.Values) -> tuple[list[np.ndarray], np.ndarray]:
    """Per-key analytic Jacobians and residual from ``factor.linearize`` with the diagonal whitening undone.

    Only for a Gaussian (non-robust) diagonal noise model: the linearized
    JacobianFactor holds ``A = J / sigma`` and ``b = -r / sigma``.
    """
    lin = factor.linearize(values)
    A, b = lin.jacobian()
    sig = np.asarray(factor.noiseModel().sigmas())
    A = A * sig[:, None]
    b = b * sig
    out, col = [], 0
    for k in factor.keys():
        d = values.dims()[k]
        out.append(A[:, col : col + d])
        col += d
    assert col == A.shape[1]
    return out, -b


def normal_equations(gfg: gtsam.GaussianFactorGraph, ordering: gtsam.Ordering):
    """(A^T A, A^T b, b^T b) of a Gaussian factor graph: invariant to the order of its rows."""
    A, b = gfg.jacobian(ordering)
    return A.T @ A, A.T @ b, float(b @ b)


# ---------------------------------------------------------------------------
# A small graph mixing every kind of factor


def mixed_graph(seed=0, T=6, D=3, A_DIM=2, S=2, robust_learned=True):
    """Poses, latents and landmarks with every factor kind of the package.

    Returns (graph, values, nets) with values perturbed away from any optimum,
    so robust kernels sit at weights well below one for some factors.
    """
    rng = np.random.default_rng(seed)
    pred = MLPPredictor(D, A_DIM, seed=seed + 1)
    dec = PoseMLPDecoder(D, seed=seed + 2)
    prop = MLPDecoder(S, D, seed=seed + 3)
    g = gtsam.NonlinearFactorGraph()
    v = gtsam.Values()
    poses = [random_pose(rng, 0.8, 1.5) for _ in range(T)]
    for t in range(T):
        v.insert(X(t), poses[t])
        v.insert(Z(t), rng.normal(size=D))
    for k in range(2):
        v.insert(M(k), rng.normal(size=D))

    g.add(jl.pose_prior(X(0), poses[0].retract(rng.normal(scale=0.05, size=6))))
    for t in range(T - 1):
        odo = poses[t].between(poses[t + 1]).retract(rng.normal(scale=0.1, size=6))
        g.add(jl.motion_factor(X(t), X(t + 1), odo, sigmas=np.array([0.05] * 3 + [0.1] * 3)))
    g.add(jl.pose_loop_factor(X(0), X(T - 1), gtsam.Pose3(), sigmas=0.2, cauchy_scale=1.0))
    for t in range(T):
        # robust (Cauchy) observation with a far-off target for half of them
        target = v.atVector(Z(t)) + rng.normal(scale=0.1 if t % 2 else 3.0, size=D)
        g.add(jl.observation_factor(Z(t), target, sigma=0.5, cauchy_scale=1.0))
    learned_noise = jl.cauchy(D, 0.3, 1.0) if robust_learned else jl.gaussian(D, 0.3)
    for t in range(T - 1):
        g.add(jl.TransitionFactor(pred, Z(t), Z(t + 1), rng.normal(size=A_DIM), learned_noise))
    full_cov = gtsam.noiseModel.Gaussian.Covariance(np.diag([0.2, 0.3, 0.4]) + 0.05)
    for t in range(T):
        # one full-covariance model in the group forces the batched R (not diagonal) whitening path
        model = full_cov if t == 2 else jl.gaussian(D, np.array([0.2, 0.3, 0.5]))
        g.add(jl.CouplingFactor(dec, X(t), Z(t), model))
    g.add(jl.CouplingFactor(dec, X(1), None, jl.gaussian(D, 0.4), target=rng.normal(size=D)))
    g.add(jl.CouplingFactor(dec, X(3), None, jl.cauchy(D, 0.4, 0.5), target=rng.normal(size=D)))
    for f in jl.proprio_coupling_factors(prop, [Z(t) for t in range(T)], rng.normal(size=(T, S)), jl.gaussian(D, 0.7)):
        g.add(f)
    g.add(jl.latent_loop_factor(Z(0), Z(T - 1), D, sigma=0.3, cauchy_scale=1.0))
    g.add(jl.latent_loop_factor(Z(1), Z(T - 2), D, sigma=0.3, cauchy_scale=1.0))
    for t in range(T):
        g.add(jl.landmark_factor(Z(t), M(t % 2), D, sigma=1.0))
    g.add(jl.latent_prior(M(0), np.zeros(D), sigma=10.0))
    return g, v, dict(pred=pred, dec=dec, prop=prop)
