"""The benchmark code on tiny sizes: its figures are consistent, and the block-tridiagonal solver equals GTSAM's.

Nothing here asserts on a timing: only that every method solved the problem it
claims to, that objectives agree where the same graph was solved twice, and
that ratios are positive numbers.
"""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam.bench import theseus
from jlaw_gtsam.bench.linsolve import study
from jlaw_gtsam.bench.problems import ChainSpec, make_problem
from jlaw_gtsam.bench.smoother import SmootherConfig, run_smoother
from jlaw_gtsam.bench.solve import bench_solve
from jlaw_gtsam.bench.suite import SuitePlan, format_table, run_suite
from jlaw_gtsam.cli import main
from jlaw_gtsam.core.keys import X, Z
from jlaw_gtsam.linear.chain import ChainSystem, solve_block_tridiagonal
from jlaw_gtsam.linear.linearizer import BatchLinearizer
from jlaw_gtsam.solvers.lm import damping_graph

TINY = dict(hidden=8, action_dim=2)


def _damped_reference(graph, values, lam):
    lin = BatchLinearizer(graph)
    dims = values.dims()
    damped = gtsam.GaussianFactorGraph()
    linear = lin.linearize(values)
    damped.push_back(linear)
    damped.push_back(damping_graph(sorted((k, dims[k]) for k in lin.keys), lam))
    return lin, linear, damped.optimize()


# ---------------------------------------------------------------------------
# The block-tridiagonal solver


def test_block_tridiagonal_solve_matches_dense_solve():
    rng = np.random.default_rng(0)
    S, n = 7, 5
    Hd = np.stack([(lambda a: a @ a.T + n * np.eye(n))(rng.normal(size=(n, n))) for _ in range(S)])
    Ho = rng.normal(size=(S - 1, n, n)) * 0.5
    g = rng.normal(size=(S, n))
    H = np.zeros((S * n, S * n))
    for s in range(S):
        H[s * n : (s + 1) * n, s * n : (s + 1) * n] = Hd[s] + 0.1 * np.eye(n)
        if s + 1 < S:
            H[s * n : (s + 1) * n, (s + 1) * n : (s + 2) * n] = Ho[s]
            H[(s + 1) * n : (s + 2) * n, s * n : (s + 1) * n] = Ho[s].T
    x = solve_block_tridiagonal(Hd, Ho, g, lam=0.1)
    np.testing.assert_allclose(x.reshape(-1), np.linalg.solve(H, g.reshape(-1)), rtol=1e-10, atol=1e-12)
    one = solve_block_tridiagonal(Hd[:1], Ho[:0], g[:1])
    np.testing.assert_allclose(one[0], np.linalg.solve(Hd[0], g[0]), rtol=1e-12)


def test_block_tridiagonal_solve_rejects_indefinite():
    Hd = np.stack([np.eye(2), -np.eye(2)])
    with pytest.raises(np.linalg.LinAlgError):
        solve_block_tridiagonal(Hd, np.zeros((1, 2, 2)), np.ones((2, 2)))


@pytest.mark.parametrize("poses", [False, True])
def test_chain_system_equals_gtsam_solve(poses):
    p = make_problem(ChainSpec(T=20, D=6, poses=poses, **TINY))
    graph, values = p.learned_graph(), p.initial
    lam = 1e-3
    lin, linear, ref = _damped_reference(graph, values, lam)
    chain, why = ChainSystem.build(lin, values)
    assert chain is not None, why
    eq = chain.assemble(values)
    x = chain.solve(eq, lam)
    vv = chain.vector_values(x)
    scale = max(np.abs(ref.at(k)).max() for k in lin.keys)
    diff = max(np.abs(vv.at(k) - ref.at(k)).max() for k in lin.keys)
    assert diff <= 1e-9 * scale
    # 0.5||b||^2 and the model decrease agree with GTSAM's own linear error
    zero = values.zeroVectors()
    assert eq.half_bb == pytest.approx(linear.error(zero), rel=1e-12)
    assert eq.model_decrease(x) == pytest.approx(linear.error(zero) - linear.error(vv), rel=1e-9)


def test_chain_system_handles_uneven_steps_and_mixed_layouts():
    """A pose prior and an extra latent at step 0 only: stages of different sizes (padded) still solve exactly."""
    p = make_problem(ChainSpec(T=10, D=4, poses=True, **TINY))
    graph, values = p.learned_graph(), gtsam.Values(p.initial)
    extra = gtsam.symbol("a", 0)
    values.insert(extra, np.ones(3))
    graph.add(gtsam.PriorFactorVector(extra, np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.5)))
    graph.add(gtsam.BetweenFactorVector(Z(3), Z(4), np.zeros(4), gtsam.noiseModel.Isotropic.Sigma(4, 2.0)))
    graph.add(gtsam.PriorFactorVector(Z(5), np.zeros(4), gtsam.noiseModel.Isotropic.Sigma(4, 2.0)))  # two on Z(5)
    lam = 1e-2
    lin, _, ref = _damped_reference(graph, values, lam)
    chain, why = ChainSystem.build(lin, values)
    assert chain is not None, why
    x = chain.solve(chain.assemble(values), lam)
    vv = chain.vector_values(x)
    for k in lin.keys:
        np.testing.assert_allclose(vv.at(k), ref.at(k), rtol=1e-9, atol=1e-11)


def test_loops_and_landmarks_get_a_border_or_levels_and_solve_as_gtsam():
    graph, values, _ = nets.mixed_graph(seed=1)  # loops and landmarks: not block-tridiagonal by key index
    lam = 1e-2
    lin, linear, ref = _damped_reference(graph, values, lam)
    layouts, why = ChainSystem.candidates(lin, values)
    assert {lay.how for lay in layouts} == {"index", "levels"}, why
    index = next(lay for lay in layouts if lay.how == "index")
    assert index.m > 0  # landmarks and loop ends moved to the border
    zero = values.zeroVectors()
    for lay in layouts:
        chain = ChainSystem(lin, lay)
        eq = chain.assemble(values)
        x = chain.solve(eq, lam)
        vv = chain.vector_values(x)
        scale = max(np.abs(ref.at(k)).max() for k in lin.keys)
        assert max(np.abs(vv.at(k) - ref.at(k)).max() for k in lin.keys) <= 1e-9 * scale, lay.how
        assert eq.half_bb == pytest.approx(linear.error(zero), rel=1e-12)
        exact = linear.error(zero) - linear.error(vv)
        assert eq.model_decrease(x) == pytest.approx(exact, rel=1e-9)
        assert eq.decrease_from_solution(x, lam) == pytest.approx(exact, rel=1e-9)
    with pytest.raises(jl.JlawError, match="linear_solver"):
        jl.optimize(graph, values, jl.LMParams(linear_solver="cholmod"))


@pytest.mark.parametrize("poses", [False, True])
def test_optimize_chain_solver_matches_gtsam_solver(poses):
    p = make_problem(ChainSpec(T=24, D=5, poses=poses, **TINY))
    graph, values = p.learned_graph(), p.initial
    e1, r1 = jl.optimize(graph, values)
    e2, r2 = jl.optimize(graph, values, jl.LMParams(linear_solver="chain"))
    assert r1.details["linear_solver"] == "gtsam" and r2.details["linear_solver"] == "chain"
    assert r2.iterations == r1.iterations
    assert r2.final_error == pytest.approx(r1.final_error, rel=1e-9)
    assert r2.final_error == pytest.approx(graph.error(e2), rel=1e-12)
    for t in range(24):
        np.testing.assert_allclose(e2.atVector(Z(t)), e1.atVector(Z(t)), rtol=1e-7, atol=1e-9)
        if poses:
            assert np.abs(gtsam.Pose3.Logmap(e1.atPose3(X(t)).between(e2.atPose3(X(t))))).max() < 1e-8


# ---------------------------------------------------------------------------
# The LM comparison


def test_bench_solve_figures_are_consistent():
    spec = ChainSpec(T=16, D=4, **TINY)
    case = bench_solve(spec, methods=("a", "a_gtsam", "b", "c", "d", "e"), repeats=2, lbfgs_max_iterations=300)
    rows = case.rows
    p = make_problem(spec)
    graph, native = p.learned_graph(), p.native_graph()
    # (a), (a, GTSAM solve) and (b) solve one graph with one algorithm: one objective, one iteration count
    assert rows["a"].final_error == pytest.approx(rows["a_gtsam"].final_error, rel=1e-9)
    assert rows["b"].final_error == pytest.approx(rows["a"].final_error, rel=1e-6)
    assert rows["b"].iterations == rows["a"].iterations and not rows["b"].extrapolated
    assert rows["a"].initial_error == pytest.approx(graph.error(p.initial), rel=1e-12)
    assert rows["a"].final_error < rows["a"].initial_error
    # (c) converges to the optimum of its own (native) graph, which jlaw's optimize finds as well
    _, rep_c = jl.optimize(native, p.initial)
    assert rows["c"].objective == "native"
    assert rows["c"].final_error == pytest.approx(rep_c.final_error, rel=1e-6)
    # (d) ran until it reached (a)'s objective
    assert rows["d"].reached and rows["d"].final_error <= rows["a"].final_error * (1 + 1e-6)
    assert np.isnan(rows["e"].seconds) and rows["e"].note
    for m in ("a_gtsam", "b", "c", "d"):
        r = case.ratio(m, "a")
        assert r is not None and np.isfinite(r) and r > 0
        assert len(rows[m].runs) == 2
    assert case.ratio_per_iteration("a", "c") > 0


def test_bench_solve_extrapolates_b_and_says_so():
    spec = ChainSpec(T=12, D=3, **TINY)
    case = bench_solve(spec, methods=("a", "b"), repeats=1, b_max_iterations=1)
    b, a = case.rows["b"], case.rows["a"]
    assert b.extrapolated and "EXTRAPOLATED" in b.note and b.final_error is None
    assert b.seconds == pytest.approx(b.runs[0] * a.iterations)


def test_native_graph_has_the_same_sparsity():
    p = make_problem(ChainSpec(T=9, D=3, poses=True, **TINY))
    learned = {tuple(sorted(p.learned_graph().at(i).keys())) for i in range(p.learned_graph().size())}
    native = {tuple(sorted(p.native_graph().at(i).keys())) for i in range(p.native_graph().size())}
    latent_pairs = {(Z(t), Z(t + 1)) for t in range(8)}
    assert latent_pairs <= learned and latent_pairs <= native


# ---------------------------------------------------------------------------
# iSAM2, the linear-solve study, the suite


def test_smoother_runs_report_per_step_figures():
    spec = ChainSpec(T=60, D=4, **TINY)
    full = run_smoother(spec, SmootherConfig(relinearize_threshold=0.0), checkpoints=(30, 60), batch_reference=True)
    assert set(full.checkpoints) == {30, 60}
    assert all(m > 0 and p95 >= m for m, p95 in full.checkpoints.values())
    assert len(full.step_seconds) == 60 and full.peak_mb >= 0
    # online, iSAM2 ends near the batch optimum of the same graph (it does not iterate to it); finish() gets there
    assert full.online_error == pytest.approx(full.batch_error, rel=1e-2)
    assert full.online_error >= full.batch_error * (1 - 1e-9)
    assert full.final_error == pytest.approx(full.batch_error, rel=1e-6) and full.finish_seconds > 0
    assert full.cpu_checkpoints.keys() == full.checkpoints.keys() and set(full.rss_mb) == {30, 60}
    lag = run_smoother(spec, SmootherConfig(lag=10, relinearize_threshold=0.5), checkpoints=(60,))
    assert lag.final_error is None and np.isfinite(lag.growth_ms_per_1000_steps())


def test_linear_solve_study_agrees_with_gtsam():
    ways = study(T=12, D=5, repeats=1)
    solves = [w for w in ways if w.max_rel_diff is not None]
    assert len(solves) == 5
    assert all(w.max_rel_diff < 1e-9 for w in solves), [(w.way, w.max_rel_diff) for w in solves]
    assert all(w.seconds > 0 for w in ways)


def test_suite_on_a_tiny_plan_prints_one_table():
    plan = SuitePlan(
        solve_cases=[(ChainSpec(T=16, D=4, **TINY), dict(methods=("a", "c", "d")))],
        smoother_runs=[(40, SmootherConfig(lag=10, relinearize_threshold=0.5))],
        linsolve=[(8, 3)],
        windows=None,
        repeats=1,
        theseus_spec=ChainSpec(T=12, D=4, **TINY),
        profile_spec=ChainSpec(T=16, D=4, **TINY),
        startup_repeats=1,
        smoother_D=4,
    )
    res = run_suite(plan)
    table = format_table(res)
    lines = table.splitlines()
    assert lines[0].startswith("| section |") and all(line.startswith("|") for line in lines)
    assert len(lines) == 2 + len(res.rows) + len(res.targets)
    if not theseus.available():
        assert any(t.met is None and "Theseus" in t.limit for t in res.targets)
    assert any(t.name.startswith("(a) vs (d)") for t in res.targets)
    sections = [r["section"] for r in res.to_json()["rows"]]
    assert sections[0] == "start-up" and {"LM solve", "profile", "iSAM2", "linear solve"} <= set(sections)
    help_target = next(t for t in res.targets if t.name.startswith("jlaw --help"))
    assert help_target.met is not None
    shares = [r for r in res.rows if r.section == "profile" and r.method != "one warm jl.optimize (CPU time)"]
    assert shares and all(r.detail.endswith("%") for r in shares)


def test_cli_bench_rejects_bad_arguments(capsys, tmp_path):
    assert main(["bench", "--repeats", "0"]) == 2
    assert "--repeats" in capsys.readouterr().err
    assert main(["bench", "--json", str(tmp_path / "missing" / "x.json")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_auto_uses_the_chain_solve_only_for_large_blocks():
    small = make_problem(ChainSpec(T=6, D=4, **TINY))
    _, rep = jl.optimize(small.learned_graph(), small.initial, jl.LMParams(linear_solver="auto"))
    assert rep.details["linear_solver"] == "gtsam"
    large = make_problem(ChainSpec(T=4, D=130, **TINY))
    est, rep = jl.optimize(large.learned_graph(), large.initial, jl.LMParams(linear_solver="auto", max_iterations=2))
    assert rep.details["linear_solver"] == "chain"
    ref, rep_g = jl.optimize(large.learned_graph(), large.initial, jl.LMParams(max_iterations=2))
    assert rep.final_error == pytest.approx(rep_g.final_error, rel=1e-9)


def test_phase1b_precision_bench_times_both_precisions_on_the_same_batches():
    """Both rows come from the recipe's own `fit_predictor` on the same batches: float32 is the baseline (ratio 1),
    and the bfloat16 run's last loss agrees with float32's to rounding (a different problem or seed would not)."""
    import re

    from jlaw_gtsam.bench.phase1b import Phase1bSpec, run_phase1b_precision

    rows = run_phase1b_precision(Phase1bSpec(steps=6, episodes=6, length=40, batch=8, rollout=5, hidden=16), 1)
    assert [r.method for r in rows] == ["fp32", "bf16"] and rows[0].ratio == "1.00x fp32 speed"
    loss = [float(re.search(r"loss ([0-9.]+)", r.detail).group(1)) for r in rows]
    assert loss[0] > 0 and loss[1] == pytest.approx(loss[0], rel=0.05)
    per_step = [float(r.figure.split()[0]) for r in rows]
    ratio = float(rows[1].ratio.split("x")[0])
    assert ratio == pytest.approx(per_step[0] / per_step[1], abs=0.01)
