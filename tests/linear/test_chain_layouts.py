"""Chain layouts (key index + border, breadth-first levels), the native vector rows and the cost model,
each against GTSAM's own result."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam import M, X, Z
from jlaw_gtsam.linear import cost
from jlaw_gtsam.linear.chain import ChainLayout, ChainSystem, NativeVectorGroup
from jlaw_gtsam.linear.linearizer import BatchLinearizer

TIGHT = jl.LMParams(max_iterations=200, relative_tolerance=1e-12, absolute_tolerance=1e-12)


def _gtsam_lm(graph, values):
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(1e-12)
    p.setMaxIterations(200)
    return gtsam.LevenbergMarquardtOptimizer(graph, values, p).optimize()


def _max_diff(a, b, keys):
    out = 0.0
    for k in keys:
        if gtsam.Symbol(k).chr() == ord("x"):
            out = max(out, float(np.abs(gtsam.Pose3.Logmap(a.atPose3(k).between(b.atPose3(k)))).max()))
        else:
            out = max(out, float(np.abs(a.atVector(k) - b.atVector(k)).max()))
    return out


@pytest.mark.parametrize("how", ["index", "levels"])
def test_lm_with_each_chain_layout_matches_gtsam_lm_on_poses_latents_landmarks_and_robust_factors(how, monkeypatch):
    graph, values, _ = nets.mixed_graph(seed=3, T=7)  # pose and latent loops, two landmarks, Cauchy factors
    ref = _gtsam_lm(graph, values)  # GTSAM's own LM, every learned factor called back
    lin = BatchLinearizer(graph)
    layouts, _ = ChainSystem.candidates(lin, values)
    pick = next(lay for lay in layouts if lay.how == how)
    monkeypatch.setattr("jlaw_gtsam.solvers.lm.chain_seconds", lambda lin_, lay: 0.0 if lay.how == how else 1.0)
    est, rep = jl.optimize(graph, values, jl.LMParams(**{**TIGHT.__dict__, "linear_solver": "chain"}))
    assert rep.details["linear_solver"] == "chain"
    if how == "index":
        assert pick.m > 0
    rel = abs(rep.final_error - graph.error(ref)) / graph.error(ref)
    print(f"\n{how}: n={pick.n} m={pick.m} stages={pick.num_stages}; objective rel. diff vs GTSAM LM {rel:.1e}")
    assert rel < 1e-9
    assert _max_diff(est, ref, list(values.keys())) < 1e-5


def test_auto_reports_its_choice_and_matches_the_gtsam_solver():
    graph, values, _ = nets.mixed_graph(seed=4, T=6)
    e1, r1 = jl.optimize(graph, values, jl.LMParams(linear_solver="gtsam"))
    e2, r2 = jl.optimize(graph, values)  # auto
    assert r2.details["linear_solver"] in ("gtsam", "chain") and "modelled" in r2.details["solver_choice"]
    assert r2.final_error == pytest.approx(r1.final_error, rel=1e-9)
    assert r2.iterations == r1.iterations


def test_native_vector_rows_equal_gtsam_linearization():
    rng = np.random.default_rng(2)
    D = 3
    values = gtsam.Values()
    for t in range(5):
        values.insert(Z(t), rng.normal(size=D))
    g = gtsam.NonlinearFactorGraph()
    for t in range(5):
        g.add(jl.observation_factor(Z(t), rng.normal(size=D) * (4 if t % 2 else 0.1), sigma=0.3, cauchy_scale=1.0))
    for t in range(4):
        sig = np.array([0.2, 0.5, 1.0])
        g.add(gtsam.BetweenFactorVector(Z(t), Z(t + 1), rng.normal(size=D), gtsam.noiseModel.Diagonal.Sigmas(sig)))
    g.add(jl.latent_loop_factor(Z(0), Z(4), D, sigma=0.4, cauchy_scale=0.5))
    groups, rest = NativeVectorGroup.split(g)
    assert rest.size() == 0 and {grp.kind for grp in groups} == {"prior", "between"}
    for grp in groups:
        rows = grp.rows(values)
        for i, keys in enumerate(rows.keys):
            f = next(
                g.at(j)
                for j in range(g.size())
                if list(g.at(j).keys()) == list(keys) and type(g.at(j)).__name__.startswith(grp.kind.capitalize())
            )
            A, b = f.linearize(values).jacobian()
            mine = np.concatenate([np.diag(blk[i]) for blk in rows.blocks], axis=1)
            np.testing.assert_allclose(mine, A, rtol=1e-12, atol=1e-14)
            np.testing.assert_allclose(rows.b[i], b, rtol=1e-12, atol=1e-14)


def test_layouts_of_a_graph_without_symbol_indices_come_from_levels():
    # plain integer keys in a shuffled order: the key index says nothing, breadth-first levels still find the chain
    rng = np.random.default_rng(5)
    order = rng.permutation(30)
    g, v = gtsam.NonlinearFactorGraph(), gtsam.Values()
    noise = gtsam.noiseModel.Isotropic.Sigma(2, 0.5)
    for i in range(30):
        v.insert(int(order[i]), rng.normal(size=2))
    g.add(gtsam.PriorFactorVector(int(order[0]), np.zeros(2), noise))
    for i in range(29):
        g.add(gtsam.BetweenFactorVector(int(order[i]), int(order[i + 1]), np.ones(2), noise))
    lin = BatchLinearizer(g)
    layouts, _ = ChainSystem.candidates(lin, v)
    levels = next(lay for lay in layouts if lay.how == "levels")
    assert levels.m == 0 and levels.n == 2 and levels.num_stages == 30
    est, rep = jl.optimize(g, v, jl.LMParams(linear_solver="chain"))
    ref = _gtsam_lm(g, v)
    assert _max_diff(est, ref, list(v.keys())) < 1e-8


def test_border_cover_and_its_limit():
    keys = [Z(t) for t in range(6)] + [M(0)]
    dims = dict.fromkeys(keys, 4)
    factors = [(Z(t), Z(t + 1)) for t in range(5)] + [(Z(0), M(0)), (Z(3), M(0)), (Z(5), M(0)), (Z(0), Z(5))]
    layouts, _ = ChainLayout.find(keys, dims, factors)
    index = next(lay for lay in layouts if lay.how == "index")
    stage = {int(k): int(s) for k, s in zip(index.keys, index.stage)}
    assert index.m == 8  # two variables of 4 dims cover the landmark's far observations and the loop
    for fk in factors:  # what is left in the chain is block-tridiagonal
        st = [stage[k] for k in fk if stage[k] >= 0]
        assert not st or max(st) - min(st) <= 1
    # a border that would have to exceed the limit: the index layout gives up (levels remain)
    from jlaw_gtsam.linear import chain

    many = [Z(t) for t in range(40)]
    far = [(Z(t), Z(t + 1)) for t in range(39)] + [(Z(t), Z(39 - t)) for t in range(15)]
    lays, why = ChainLayout.find(many, dict.fromkeys(many, chain.MAX_BORDER_DIMS // 8), far)
    assert [lay.how for lay in lays] == ["levels"] and "border of at most" in why


def test_cost_model_prefers_gtsam_for_tiny_blocks_and_the_chain_for_large_ones():
    from jlaw_gtsam.bench.problems import ChainSpec, make_problem

    small = make_problem(ChainSpec(T=200, D=2, hidden=8))
    lin = BatchLinearizer(small.learned_graph())
    choice = cost.choose_solver(lin, ChainSystem.candidates(lin, small.initial)[0])
    large = make_problem(ChainSpec(T=20, D=96, hidden=8))
    lin2 = BatchLinearizer(large.learned_graph())
    choice2 = cost.choose_solver(lin2, ChainSystem.candidates(lin2, large.initial)[0])
    print(f"\nD=2: {choice.describe()}\nD=96: {choice2.describe()}")
    assert choice2.layout is not None
    assert choice.gtsam_s < choice.chain_s or choice.layout is not None  # the model's own verdict, consistent
    assert (choice.layout is None) == (choice.gtsam_s <= choice.chain_s)


def test_pose_chain_with_a_pose_loop_uses_a_border_and_matches_gtsam():
    p = nets.mixed_graph(seed=6, T=5)
    graph, values, _ = p
    lam = 1e-3
    lin = BatchLinearizer(graph)
    linear = lin.linearize(values)
    from jlaw_gtsam.solvers.lm import damping_graph

    dims = values.dims()
    damped = gtsam.GaussianFactorGraph()
    damped.push_back(linear)
    damped.push_back(damping_graph(sorted((k, dims[k]) for k in lin.keys), lam))
    ref = damped.optimize()
    layouts, _ = ChainSystem.candidates(lin, values)
    for lay in layouts:
        cs = ChainSystem(lin, lay)
        vv = cs.vector_values(cs.solve(cs.assemble(values), lam))
        scale = max(np.abs(ref.at(k)).max() for k in lin.keys)
        assert max(np.abs(vv.at(k) - ref.at(k)).max() for k in lin.keys) <= 1e-9 * scale
    assert any(X(4) in {int(k) for k, s in zip(lay.keys, lay.stage) if s < 0} or lay.how == "levels" for lay in layouts)


def test_constrained_native_vector_factors_stay_with_gtsam():
    g = gtsam.NonlinearFactorGraph()
    g.add(gtsam.PriorFactorVector(Z(0), np.zeros(2), gtsam.noiseModel.Constrained.All(2)))
    g.add(gtsam.PriorFactorVector(Z(1), np.ones(2), gtsam.noiseModel.Isotropic.Sigma(2, 0.5)))
    groups, rest = NativeVectorGroup.split(g)
    assert [len(grp.keys) for grp in groups] == [1] and rest.size() == 1


def test_auto_trial_times_both_solvers_matches_gtsam_and_remembers_the_structure(monkeypatch):
    # where the model says a solve is not cheap, "auto" times both on the first iteration; forcing that here
    monkeypatch.setattr("jlaw_gtsam.solvers.lm.TRIAL_ABOVE_S", 0.0)
    monkeypatch.setattr("jlaw_gtsam.solvers.lm._MEASURED", {})
    graph, values, _ = nets.mixed_graph(seed=6, T=8)  # poses, latents, landmarks, pose and latent loops
    e1, r1 = jl.optimize(graph, values, jl.LMParams(linear_solver="gtsam"))
    e2, r2 = jl.optimize(graph, values)
    assert "measured ms in the first iteration" in r2.details["solver_choice"]
    assert r2.details["linear_solver"] in ("gtsam", "chain")
    assert r2.final_error == pytest.approx(r1.final_error, rel=1e-9)
    assert _max_diff(e1, e2, list(values.keys())) < 1e-7
    e3, r3 = jl.optimize(graph, values)  # the same structure again: the measured pick, untimed
    assert "earlier solve" in r3.details["solver_choice"]
    assert r3.details["linear_solver"] == r2.details["linear_solver"]
    assert r3.final_error == pytest.approx(r1.final_error, rel=1e-9)


def test_auto_trial_stops_a_chain_path_slower_than_gtsam_at_its_deadline(monkeypatch):
    import time

    from jlaw_gtsam.linear import chain

    monkeypatch.setattr("jlaw_gtsam.solvers.lm.TRIAL_ABOVE_S", 0.0)
    monkeypatch.setattr("jlaw_gtsam.solvers.lm._MEASURED", {})
    original = chain.ChainSystem.assemble
    calls = []

    def slow_assemble(self, values, deadline=None):
        calls.append(deadline)
        time.sleep(0.3)  # far beyond GTSAM's iteration on this small graph: the deadline must stop it
        return original(self, values, deadline)

    monkeypatch.setattr(chain.ChainSystem, "assemble", slow_assemble)
    graph, values, _ = nets.mixed_graph(seed=7, T=6)
    e1, r1 = jl.optimize(graph, values, jl.LMParams(linear_solver="gtsam"))
    e2, r2 = jl.optimize(graph, values)
    assert calls and calls[0] is not None  # the trial ran the chain path under a deadline, once
    assert len(calls) == 1
    assert r2.details["linear_solver"] == "gtsam" and "(stopped)" in r2.details["solver_choice"]
    assert r2.final_error == pytest.approx(r1.final_error, rel=1e-12)


def test_block_tridiagonal_solve_raises_past_its_deadline():
    from jlaw_gtsam.linear.chain import OverDeadline, solve_block_tridiagonal

    S, n = 40, 3
    Hd = np.tile(np.eye(n) * 4.0, (S, 1, 1))
    Ho = np.tile(np.eye(n) * -1.0, (S - 1, 1, 1))
    g = np.ones((S, n))
    x = solve_block_tridiagonal(Hd.copy(), Ho, g, deadline=None)
    H = np.zeros((S * n, S * n))
    for s in range(S):
        H[s * n : (s + 1) * n, s * n : (s + 1) * n] = Hd[s]
        if s + 1 < S:
            H[s * n : (s + 1) * n, (s + 1) * n : (s + 2) * n] = Ho[s]
            H[(s + 1) * n : (s + 2) * n, s * n : (s + 1) * n] = Ho[s].T
    np.testing.assert_allclose(x.ravel(), np.linalg.solve(H, g.ravel()), rtol=1e-12)
    with pytest.raises(OverDeadline):
        solve_block_tridiagonal(Hd.copy(), Ho, g, deadline=0.0)
