"""The traced forward-mode Jacobians (factors/jacobians.py) against torch.func.jvp, their guard and fallbacks;
batching by what a network computes (factors/batching.py)."""

from __future__ import annotations

import subprocess
import sys
import warnings

import gtsam
import numpy as np
import pytest
import torch
from torch import nn
from torch.nn import functional as F

import jlaw_gtsam as jl
from jlaw_gtsam.core.keys import X, Z
from jlaw_gtsam.core.lie import tangent_directions
from jlaw_gtsam.factors import batching, jacobians
from jlaw_gtsam.factors.evaluation import decode_poses, predict_latents
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.models.networks import mlp, pose_features

D, A, B = 5, 2, 7


def reference_predict(net, z, a):
    """dP/dz (B, D, D) by torch.func.jvp, one direction at a time (the exact path of before)."""
    zt, at = torch.as_tensor(z), torch.as_tensor(a)
    cols = []
    for k in range(z.shape[1]):
        v = torch.zeros_like(zt)
        v[:, k] = 1.0
        cols.append(torch.func.jvp(lambda x: net(x, at), (zt,), (v,))[1].detach())
    return torch.stack(cols, -1).numpy()


def reference_decode(net, T):
    Tt = torch.as_tensor(T)
    dirs = tangent_directions(Tt)
    return torch.stack([torch.func.jvp(net, (Tt,), (d,))[1].detach() for d in dirs], -1).numpy()


class MLPPredictor(nn.Module):
    def __init__(self, act, seed=0, functional=None):
        super().__init__()
        torch.manual_seed(seed)
        self.l1 = nn.Linear(D + A, 16).double()
        self.l2 = nn.Linear(16, D).double()
        self.act = act
        self.functional = functional

    def forward(self, z, a):
        h = self.l1(torch.cat([z, a], dim=-1))
        h = self.functional(h) if self.functional is not None else self.act(h)
        return 0.9 * z + self.l2(h) - z * 0.1 / 2.0


ACTIVATIONS = [
    nn.Tanh(),
    nn.Sigmoid(),
    nn.ReLU(),
    nn.GELU(),
    nn.GELU(approximate="tanh"),
    nn.SiLU(),
    nn.Softplus(beta=2.0),
    nn.ELU(alpha=0.7),
    nn.LeakyReLU(0.2),
]
FUNCTIONS = [torch.tanh, torch.sigmoid, F.relu, F.gelu, F.silu, F.softplus, F.elu, F.leaky_relu, torch.sin, torch.exp]


def _inputs(seed=1):
    rng = np.random.default_rng(seed)
    return rng.normal(size=(B, D)), rng.normal(size=(B, A))


@pytest.mark.parametrize("act", ACTIVATIONS, ids=lambda m: repr(m))
def test_traced_jacobian_matches_jvp_for_activation_modules(act):
    net = MLPPredictor(act).eval()
    z, a = _inputs()
    before = dict(jacobians.STATS)
    out, J = predict_latents(net, z, a, True)
    assert jacobians.STATS["traced"] == before["traced"] + 1 and jacobians.STATS["unsupported"] == before["unsupported"]
    ref = reference_predict(net, z, a)
    np.testing.assert_allclose(J, ref, rtol=0, atol=1e-13)
    with torch.no_grad():
        np.testing.assert_array_equal(out, net(torch.as_tensor(z), torch.as_tensor(a)).numpy())


@pytest.mark.parametrize("fn", FUNCTIONS, ids=lambda f: getattr(f, "__name__", str(f)))
def test_traced_jacobian_matches_jvp_for_functions(fn):
    net = MLPPredictor(None, functional=fn).eval()
    z, a = _inputs(2)
    before = dict(jacobians.STATS)
    _, J = predict_latents(net, z, a, True)
    assert jacobians.STATS["unsupported"] == before["unsupported"]
    np.testing.assert_allclose(J, reference_predict(net, z, a), rtol=0, atol=1e-13)


def test_traced_jacobian_of_the_package_networks_and_a_pose_decoder():
    from jlaw_gtsam.models.networks import PoseDecoder, ResidualMLPPredictor

    pred = ResidualMLPPredictor(D, A, hidden=12).double().eval()
    z, a = _inputs(3)
    _, J = predict_latents(pred, z, a, True)
    np.testing.assert_allclose(J, reference_predict(pred, z, a), rtol=0, atol=1e-13)
    dec = PoseDecoder(D, hidden=10).double().eval()
    rng = np.random.default_rng(4)
    T = np.stack([gtsam.Pose3.Expmap(rng.normal(size=6)).matrix() for _ in range(B)])
    before = dict(jacobians.STATS)
    _, Jp = decode_poses(dec, T, D, True)
    assert jacobians.STATS["unsupported"] == before["unsupported"]
    assert Jp.shape == (B, D, 6)
    np.testing.assert_allclose(Jp, reference_decode(dec, T), rtol=0, atol=1e-13)


def test_traced_jacobian_of_a_composed_raw_step_predictor_holds_few_tangents_at_once():
    """The shipped checkpoint's kind of predictor (a residual MLP composed over 5 raw actions): the traced pass
    must match jvp and drop each node's (value, tangent) after its last reader: a pass that kept every one (as
    it did, 4 GB for a chunk of 256 factors of that checkpoint) would hold about as many as the graph has
    nodes."""
    from jlaw_gtsam.models.networks import ResidualMLPPredictor
    from jlaw_gtsam.models.predictor import SubstepPredictor

    torch.manual_seed(0)
    step = ResidualMLPPredictor(D, A, hidden=12, depth=3).double()
    with torch.no_grad():  # the shipped step starts at zero; a non-zero head makes the composition matter
        for p in step.parameters():
            p.add_(0.1 * torch.randn_like(p))
    pred = SubstepPredictor(step, 5).eval()
    z, a5 = _inputs(5)[0], np.random.default_rng(6).normal(size=(B, 5 * A))
    _, J = predict_latents(pred, z, a5, True)
    np.testing.assert_allclose(J, reference_predict(pred, z, a5), rtol=0, atol=1e-12)
    tracer = jacobians._tracer(pred, (torch.as_tensor(z), torch.as_tensor(a5)))
    assert tracer is not None and len(tracer.nodes) > 50
    assert tracer.peak_live <= 8, (tracer.peak_live, len(tracer.nodes))


class WithGroupNorm(nn.Module):
    """A normalisation the tangent pass has no rule for (LayerNorm over the last axis has one)."""

    def __init__(self):
        super().__init__()
        self.l1 = nn.Linear(D + A, 8).double()
        self.norm = nn.GroupNorm(2, 8).double()
        self.l2 = nn.Linear(8, D).double()

    def forward(self, z, a):
        return z + self.l2(torch.tanh(self.norm(self.l1(torch.cat([z, a], -1)))))


class DataDependent(nn.Module):
    """Python control flow on values: not traceable by torch.fx."""

    def __init__(self):
        super().__init__()
        self.l1 = nn.Linear(D + A, D).double()

    def forward(self, z, a):
        y = self.l1(torch.cat([z, a], -1))
        return torch.tanh(y) if float(y.sum()) > 0 else torch.sigmoid(y)


class MatrixPower(nn.Module):
    """A batched matmul between two variable operands: traceable, but not in the supported op set."""

    def __init__(self):
        super().__init__()
        self.l1 = nn.Linear(D + A, D * D).double()

    def forward(self, z, a):
        M = self.l1(torch.cat([z, a], -1)).reshape(-1, D, D)
        return torch.bmm(M, z[:, :, None])[:, :, 0]


@pytest.mark.parametrize("net_cls", [WithGroupNorm, DataDependent, MatrixPower])
def test_unsupported_networks_fall_back_to_the_exact_path(net_cls):
    net = net_cls().eval()
    z, a = _inputs(5)
    before = dict(jacobians.STATS)
    _, J = predict_latents(net, z, a, True)
    assert jacobians.STATS["unsupported"] == before["unsupported"] + 1
    np.testing.assert_allclose(J, reference_predict(net, z, a), rtol=0, atol=1e-13)
    _, J2 = predict_latents(net, z, a, True)  # the verdict is cached: no second trace
    assert jacobians.STATS["unsupported"] == before["unsupported"] + 1
    np.testing.assert_array_equal(J, J2)


class Decaying(nn.Module):
    """``self.decay`` is a plain float: torch.fx bakes it into the trace as a constant."""

    def __init__(self):
        super().__init__()
        self.decay = 0.95
        self.net = mlp([D + A, 8, D]).double()

    def forward(self, z, a):
        return self.decay * z + self.net(torch.cat([z, a], -1))


def test_guard_retraces_when_a_frozen_attribute_or_a_submodule_changes():
    net = Decaying().eval()
    z, a = _inputs(6)
    _, J1 = predict_latents(net, z, a, True)
    np.testing.assert_allclose(J1, reference_predict(net, z, a), rtol=0, atol=1e-13)
    before = dict(jacobians.STATS)
    net.decay = 0.5
    _, J2 = predict_latents(net, z, a, True)
    assert jacobians.STATS["retraced"] == before["retraced"] + 1
    np.testing.assert_allclose(J2, reference_predict(net, z, a), rtol=0, atol=1e-13)
    np.testing.assert_allclose(J1 - J2, 0.45 * np.broadcast_to(np.eye(D), J1.shape), atol=1e-12)
    net.net = mlp([D + A, 6, D]).double().eval()  # a replaced submodule: the old trace would use the old one
    _, J3 = predict_latents(net, z, a, True)
    assert jacobians.STATS["retraced"] == before["retraced"] + 2
    np.testing.assert_allclose(J3, reference_predict(net, z, a), rtol=0, atol=1e-13)
    with torch.no_grad():  # in-place weight changes need no retrace: the trace reads the live parameters
        net.net[0].weight.mul_(2.0)
    _, J4 = predict_latents(net, z, a, True)
    assert jacobians.STATS["retraced"] == before["retraced"] + 2
    np.testing.assert_allclose(J4, reference_predict(net, z, a), rtol=0, atol=1e-13)


def test_first_jacobian_in_a_fresh_process_does_not_import_dynamo():
    code = (
        "import sys, numpy as np, torch\n"
        "from jlaw_gtsam.bench.problems import ChainSpec, make_problem\n"
        "import jlaw_gtsam as jl\n"
        "p = make_problem(ChainSpec(T=16, D=4, hidden=8))\n"
        "jl.optimize(p.learned_graph(), p.initial)\n"
        "print('torch._dynamo' in sys.modules)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split() == ["False"], out.stdout + out.stderr


# ---------------------------------------------------------------------------
# batching


class Wrap(nn.Module):
    def __init__(self, net, scale=1.0):
        super().__init__()
        self.net, self.scale = net, scale

    def forward(self, z, a):
        return self.scale * self.net(z, a)


def _chain(make_net, T=12):
    rng = np.random.default_rng(0)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(T):
        v.insert(Z(t), rng.normal(size=D))
        g.add(jl.observation_factor(Z(t), rng.normal(size=D), sigma=0.5))
        if t:
            g.add(jl.TransitionFactor(make_net(t), Z(t - 1), Z(t), rng.normal(size=A), jl.gaussian(D, 0.3)))
    return g, v


def test_wrappers_of_one_network_are_batched_together():
    base = MLPPredictor(nn.Tanh()).eval()
    for make in (lambda t: Wrap(base), lambda t: lambda z, a: base(z, a), lambda t: base):
        g, v = _chain(make)
        lin = BatchLinearizer(g)
        assert len(lin.groups) == 1 and len(lin.groups[0].records) == 11
        gfg, ref = lin.linearize(v), g.linearize(v)
        assert abs(gfg.error(v.zeroVectors()) - ref.error(v.zeroVectors())) < 1e-9
        assert abs(lin.error(v) - g.error(v)) < 1e-9


def test_different_state_is_not_merged_and_unbatched_factors_warn_once():
    base = MLPPredictor(nn.Tanh()).eval()
    g, v = _chain(lambda t: Wrap(base, scale=1.0 + 0.01 * t))  # a different function per factor
    batching._warned.discard(type(jl.record_of(g.at(1))))
    with pytest.warns(RuntimeWarning, match="11 TransitionRecord factors are evaluated in 11 separate torch calls"):
        lin = BatchLinearizer(g)
    assert len(lin.groups) == 11
    assert abs(lin.error(v) - g.error(v)) < 1e-9
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        BatchLinearizer(g)  # once per process


def test_network_key_sees_parameters_buffers_and_attributes():
    a, b = MLPPredictor(nn.Tanh(), seed=0), MLPPredictor(nn.Tanh(), seed=0)
    key = batching.network_key
    assert key(a) == key(a) and key(a) != key(b)  # equal weights, but different tensors
    assert key(Wrap(a)) == key(Wrap(a)) != key(Wrap(b))
    assert key(Wrap(a, 2.0)) != key(Wrap(a, 3.0))
    w = Wrap(a)
    w.register_forward_hook(lambda *args: None)
    assert key(w) != key(Wrap(a))
    t = torch.zeros(3)
    w1, w2 = Wrap(a), Wrap(a)
    w1.extra, w2.extra = t, torch.zeros(3)  # plain tensor attributes: only the same object counts
    assert key(w1) != key(w2)
    w2.extra = t
    assert key(w1) == key(w2)


def test_pose_coupling_wrappers_are_batched():
    from jlaw_gtsam.models.networks import PoseDecoder

    dec = PoseDecoder(D, hidden=8).double().eval()

    class DecWrap(nn.Module):
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, T):
            return self.inner.net(pose_features(T))

    rng = np.random.default_rng(3)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    for t in range(6):
        v.insert(X(t), gtsam.Pose3.Expmap(rng.normal(size=6)))
        v.insert(Z(t), rng.normal(size=D))
        g.add(jl.CouplingFactor(DecWrap(dec), X(t), Z(t), jl.gaussian(D, 0.2)))
    lin = BatchLinearizer(g)
    assert len(lin.groups) == 1
    assert abs(lin.error(v) - g.error(v)) < 1e-9


def test_a_record_type_with_the_old_group_key_signature_still_groups():
    from dataclasses import dataclass

    from jlaw_gtsam.factors.transition import TransitionRecord

    @dataclass(eq=False)
    class OldStyle(TransitionRecord):
        def group_key(self) -> tuple:  # written before group_key took network_key
            return (type(self), id(self.network), self.dim)

    net = MLPPredictor(nn.Tanh()).eval()
    recs = [OldStyle(jl.gaussian(D, 0.3), D, net, Z(t), Z(t + 1), np.zeros(A)) for t in range(3)]
    groups = batching.group_records(recs)
    assert len(groups) == 1 and len(next(iter(groups.values()))) == 3


@pytest.mark.parametrize("kind", ["substep", "decoder"])
def test_fast_tangents_run_in_float32_and_keep_the_values_exact(kind, monkeypatch):
    """`fast_tangents`: values bit-identical to the float64 network's, Jacobians within float32 rounding of
    jvp's, and the GEMMs really in float32 (a pass that promoted back to float64 would be exact to 1e-12)."""
    from jlaw_gtsam.models.networks import PoseDecoder, ResidualMLPPredictor
    from jlaw_gtsam.models.predictor import SubstepPredictor

    torch.manual_seed(3)
    if kind == "substep":
        step = ResidualMLPPredictor(D, A, hidden=12, depth=3).double()
        with torch.no_grad():
            for p in step.parameters():
                p.add_(0.1 * torch.randn_like(p))
        net = SubstepPredictor(step, 5).eval()
        z, a5 = _inputs(7)[0], np.random.default_rng(8).normal(size=(B, 5 * A))
        exact_v, exact_j = predict_latents(net, z, a5, True)
        ref = reference_predict(net, z, a5)
    else:
        net = PoseDecoder(D, hidden=10).double().eval()
        T = np.stack([gtsam.Pose3.Expmap(np.random.default_rng(s).normal(size=6)).matrix() for s in range(B)])
        exact_v, exact_j = decode_poses(net, T, D, True)
        ref = reference_decode(net, T)
    seen = []
    real = torch.matmul
    monkeypatch.setattr(jacobians.torch, "matmul", lambda x, y: seen.append(x.dtype) or real(x, y))
    jacobians.fast_tangents(net)
    jacobians.forget(net)
    if kind == "substep":
        fast_v, fast_j = predict_latents(net, z, a5, True)
    else:
        fast_v, fast_j = decode_poses(net, T, D, True)
    assert np.array_equal(fast_v, exact_v)
    assert seen and set(seen) == {torch.float32}, seen
    scale = np.abs(ref).max()
    assert np.abs(fast_j - ref).max() <= 1e-5 * scale
    assert np.abs(fast_j - ref).max() > 1e-12 * scale  # float32 rounding is there: the fast path ran
    np.testing.assert_allclose(exact_j, ref, rtol=0, atol=1e-12)
