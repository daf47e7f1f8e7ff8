"""`jl.Graph` and how learned factors are found: from the graph's own table or by noise-model identity, never by
calling anyone's callback."""

from __future__ import annotations

import gc

import gtsam
import nets
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam import X, Z
from jlaw_gtsam.factors import TransitionRecord, record_of
from jlaw_gtsam.linear.linearizer import BatchLinearizer


class CountingFactor:
    """A user's own gtsam.CustomFactor on (x1, z1): ||z - c||-ish residual; counts calls and records whether
    GTSAM (or we) ever passed it Values that lack one of its keys."""

    def __init__(self, keys, dim):
        self.keys, self.dim, self.calls, self.bad = list(keys), dim, 0, 0
        self.factor = gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(dim, 0.5), self.keys, self)

    def __call__(self, this, values, H):
        self.calls += 1
        if not all(values.exists(k) for k in self.keys):
            self.bad += 1
            raise RuntimeError("called with Values that lack my keys")
        z = values.atVector(self.keys[0])
        if H is not None:
            H[0] = np.eye(self.dim)
        return z - 0.25


def test_graph_owns_records_and_terms_and_is_a_gtsam_graph():
    g0, v, nn = nets.mixed_graph(seed=3)
    g = jl.Graph(g0)
    assert isinstance(g, gtsam.NonlinearFactorGraph) and g.size() == g0.size()
    kinds = {type(r).__name__ for r in g.records}
    assert kinds == {"TransitionRecord", "CouplingRecord", "LatentTargetRecord"}
    assert set(g.terms) >= {"obs", "pred", "mot", "couple", "loop", "loop_x", "lmk", "prior"}
    assert len(g.records) == sum(record_of(g0.at(i)) is not None for i in range(g0.size()))
    # GTSAM's own optimizer takes it as a NonlinearFactorGraph, and agrees with ours on the objective
    assert g.error(v) == pytest.approx(g0.error(v), rel=1e-12)
    ours, _ = jl.optimize(g, v)
    theirs = gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    assert g.error(ours) == pytest.approx(g.error(theirs), rel=1e-5)
    with pytest.raises(jl.JlawError, match="unknown term"):
        g.add(jl.latent_prior(Z(0), np.zeros(3)), term="observation")
    with pytest.raises(jl.JlawError, match="takes a gtsam.NonlinearFactor"):
        g.add("not a factor")


def test_records_are_found_in_plain_graphs_after_the_python_factor_is_gone():
    pred = nets.MLPPredictor(3, 2, seed=1)
    g = gtsam.NonlinearFactorGraph()
    g.add(jl.TransitionFactor(pred, Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.2)))  # no reference kept
    gc.collect()
    f = g.at(0)
    assert type(f) is gtsam.CustomFactor  # the Python subclass object is gone ...
    rec = record_of(f)  # ... but its record is still found, by its noise model
    assert isinstance(rec, TransitionRecord) and rec.network is pred and rec.keys == (Z(0), Z(1))
    user = CountingFactor([Z(0)], 3)
    assert record_of(user.factor) is None and user.calls == 0
    # two factors sharing one user noise model still map to their own records
    noise = jl.gaussian(3, 0.2)
    a = jl.TransitionFactor(pred, Z(1), Z(2), np.zeros(2), noise)
    b = jl.TransitionFactor(pred, Z(2), Z(3), np.zeros(2), noise)
    assert record_of(a).keys == (Z(1), Z(2)) and record_of(b).keys == (Z(2), Z(3))
    # the records die with the factors (nothing is kept alive by the registry)
    import weakref

    ref = weakref.ref(record_of(g.at(0)))
    del g, f, rec
    gc.collect()
    assert ref() is None


@pytest.mark.parametrize("solve", ["optimize", "alternating", "lbfgs", "terms", "gtsam-lm"])
def test_a_user_custom_factor_is_only_called_with_proper_values(solve):
    g, v, _ = nets.mixed_graph(seed=5)
    user = CountingFactor([Z(1)], 3)
    g.add(user.factor)
    if solve == "optimize":
        jl.optimize(g, v)
    elif solve == "alternating":
        jl.alternating(g, v, rounds=2, irls=True)
    elif solve == "lbfgs":
        jl.lbfgs(g, v, max_iterations=5)
    elif solve == "terms":
        BatchLinearizer(g).term_errors(v)
    else:
        gtsam.LevenbergMarquardtOptimizer(g, v, gtsam.LevenbergMarquardtParams()).optimize()
    assert user.calls > 0 and user.bad == 0


def test_learned_factor_callback_reports_unknown_variables():
    pred = nets.MLPPredictor(3, 2, seed=1)
    f = jl.TransitionFactor(pred, Z(0), Z(1), np.ones(2), jl.gaussian(3, 0.2))
    v = gtsam.Values()
    v.insert(Z(0), np.zeros(3))
    with pytest.raises(Exception, match="no value for variable z1"):
        f.unwhitenedError(v)
    v.insert(X(1), gtsam.Pose3())
    assert record_of(f).describe() == "TransitionRecord(z0, z1)"
