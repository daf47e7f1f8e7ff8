"""jlaw_gtsam.optimize: closed form on a linear problem, agreement with GTSAM's LM, robustness to false loops."""

from __future__ import annotations

import gtsam
import nets
import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam import M, X, Z

# ---------------------------------------------------------------------------
# Linear-Gaussian: optimize() is the least-squares solution


def _linear_problem(seed=0, T=8, D=3, A_DIM=2, S=2):
    """A latent-only linear-Gaussian graph and, built independently, its dense whitened system."""
    rng = np.random.default_rng(seed)
    Am = np.eye(D) + 0.3 * rng.normal(size=(D, D))
    Bm = rng.normal(size=(D, A_DIM))
    C, d = rng.normal(size=(D, S)), rng.normal(size=D)
    pred = nets.LinearPredictor(Am, Bm)
    dec = nets.LinearDecoder(C, d)
    n = (T + 1) * D  # z_0..z_{T-1}, m_0

    def col(key_index):
        return slice(key_index * D, (key_index + 1) * D)

    m_idx = T
    graph = gtsam.NonlinearFactorGraph()
    rows, rhs = [], []

    def add_row(blocks, b, sig):
        row = np.zeros((D, n))
        for idx, J in blocks:
            row[:, col(idx)] += J
        w = 1.0 / np.broadcast_to(np.asarray(sig, dtype=float), (D,))
        rows.append(row * w[:, None])
        rhs.append(b * w)

    # Phi_obs: z_t - y_t, Gaussian (no robust kernel)
    obs_sig = np.array([0.3, 0.5, 0.4])
    for t in range(T):
        if t == 4:
            continue  # one latent without an observation: only the other terms pin it
        y = rng.normal(size=D)
        graph.add(jl.observation_factor(Z(t), y, sigma=obs_sig, cauchy_scale=None))
        add_row([(t, np.eye(D))], y, obs_sig)
    # Phi_pred: z_{t+1} - A z_t - B a_t
    tr_sig = 0.2
    for t in range(T - 1):
        a = rng.normal(size=A_DIM)
        graph.add(jl.TransitionFactor(pred, Z(t), Z(t + 1), a, jl.gaussian(D, tr_sig)))
        add_row([(t, -Am), (t + 1, np.eye(D))], Bm @ a, tr_sig)
    # Phi_loop: z_j - z_i
    graph.add(jl.latent_loop_factor(Z(1), Z(6), D, sigma=0.25, cauchy_scale=None))
    add_row([(1, -np.eye(D)), (6, np.eye(D))], np.zeros(D), 0.25)
    # Phi_lmk: m - z
    for t in (0, 3, 7):
        graph.add(jl.landmark_factor(Z(t), M(0), D, sigma=0.6))
        add_row([(t, -np.eye(D)), (m_idx, np.eye(D))], np.zeros(D), 0.6)
    # proprio coupling: z_t - (C s_t + d)
    Smeas = rng.normal(size=(T, S))
    for f in jl.proprio_coupling_factors(dec, [Z(t) for t in range(T)], Smeas, jl.gaussian(D, 0.7)):
        graph.add(f)
    for t in range(T):
        add_row([(t, np.eye(D))], C @ Smeas[t] + d, 0.7)

    initial = gtsam.Values()
    for t in range(T):
        initial.insert(Z(t), rng.normal(scale=3.0, size=D))
    initial.insert(M(0), rng.normal(scale=3.0, size=D))
    return graph, initial, np.vstack(rows), np.concatenate(rhs), T, D


@pytest.mark.parametrize("seed", [0, 1])
def test_linear_gaussian_matches_dense_least_squares(seed):
    graph, initial, Ad, bd, T, D = _linear_problem(seed)
    x, *_ = np.linalg.lstsq(Ad, bd, rcond=None)
    est, report = jl.optimize(graph, initial)
    got = np.concatenate([est.atVector(Z(t)) for t in range(T)] + [est.atVector(M(0))])
    np.testing.assert_allclose(got, x, rtol=0, atol=1e-8)
    # the minimum of GTSAM's 0.5 * sum ||whitened r||^2 is the dense residual norm
    best = 0.5 * float(np.sum((Ad @ x - bd) ** 2))
    assert report.final_error == pytest.approx(best, rel=1e-10)
    assert graph.error(est) == pytest.approx(best, rel=1e-10)
    assert report.initial_error == pytest.approx(graph.error(initial), rel=1e-12)
    assert report.initial_error > 10 * best


# ---------------------------------------------------------------------------
# A nonlinear graph: optimize() agrees with gtsam.LevenbergMarquardtOptimizer


def _nonlinear_problem(seed=0, T=15, D=3, A_DIM=2):
    rng = np.random.default_rng(seed)
    pred = nets.MLPPredictor(D, A_DIM, hidden=10, seed=seed + 1, scale=0.5)
    dec = nets.PoseMLPDecoder(D, hidden=10, seed=seed + 2)
    # ground truth: a loop in the plane with some wobble, so x_14 returns near x_0
    truth = []
    for t in range(T):
        th = 2 * np.pi * t / (T - 1)
        truth.append(
            gtsam.Pose3(
                gtsam.Rot3.Ypr(th + 0.1 * np.sin(3 * th), 0.05 * np.cos(th), 0.0),
                np.array([3 * np.cos(th), 3 * np.sin(th), 0.2 * np.sin(2 * th)]),
            )
        )
    z_true = [dec.numpy_forward(p) for p in truth]
    graph = gtsam.NonlinearFactorGraph()
    graph.add(jl.pose_prior(X(0), truth[0]))
    for t in range(T - 1):
        odo = truth[t].between(truth[t + 1]).retract(rng.normal(scale=0.02, size=6))
        graph.add(jl.motion_factor(X(t), X(t + 1), odo, sigmas=np.array([0.02] * 3 + [0.05] * 3)))
    graph.add(jl.pose_loop_factor(X(0), X(T - 1), truth[0].between(truth[T - 1]), sigmas=0.05))
    for t in range(T):
        y = z_true[t] + rng.normal(scale=0.05, size=D)
        if t in (3, 9):
            y = y + 4.0  # outliers for the Cauchy observation kernel
        graph.add(jl.observation_factor(Z(t), y, sigma=0.1, cauchy_scale=1.0))
        graph.add(jl.CouplingFactor(dec, X(t), Z(t), jl.gaussian(D, 0.1)))
    for t in range(T - 1):
        graph.add(jl.TransitionFactor(pred, Z(t), Z(t + 1), rng.normal(size=A_DIM), jl.gaussian(D, 0.5)))
    for t in range(T):
        graph.add(jl.landmark_factor(Z(t), M(t % 2), D, sigma=1.0))
    initial = gtsam.Values()
    for t in range(T):
        initial.insert(X(t), truth[t].retract(rng.normal(scale=0.1, size=6)))
        initial.insert(Z(t), z_true[t] + rng.normal(scale=0.3, size=D))
    for k in range(2):
        initial.insert(M(k), rng.normal(size=D))
    return graph, initial, T


@pytest.fixture(scope="module")
def nonlinear_solutions():
    graph, initial, T = _nonlinear_problem()
    est, report = jl.optimize(graph, initial)
    ref = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams()).optimize()
    return graph, initial, T, est, report, ref


def test_optimize_matches_gtsam_levenberg_marquardt(nonlinear_solutions):
    graph, initial, T, est, report, ref = nonlinear_solutions
    e_mine, e_ref = graph.error(est), graph.error(ref)
    print(
        f"\ninitial error {graph.error(initial):.6g}, jlaw {e_mine:.10g}, gtsam {e_ref:.10g}, "
        f"{report.iterations} iterations"
    )
    assert e_mine == pytest.approx(e_ref, rel=1e-6)
    assert e_mine < 0.01 * graph.error(initial)
    for t in range(T):
        assert nets.pose_distance(est.atPose3(X(t)), ref.atPose3(X(t))) < 1e-5, t
        np.testing.assert_allclose(est.atVector(Z(t)), ref.atVector(Z(t)), rtol=0, atol=1e-5)
    for k in range(2):
        np.testing.assert_allclose(est.atVector(M(k)), ref.atVector(M(k)), rtol=0, atol=1e-5)


def test_report_is_consistent(nonlinear_solutions):
    graph, initial, T, est, report, _ = nonlinear_solutions
    assert report.iterations >= 1
    assert report.final_error == pytest.approx(graph.error(est), rel=1e-12)
    assert report.initial_error == pytest.approx(graph.error(initial), rel=1e-12)
    assert sum(report.terms.values()) == pytest.approx(report.final_error, rel=1e-12)
    assert set(report.terms) == {"prior", "mot", "loop_x", "obs", "couple", "pred", "lmk"}
    assert report.history[0] == report.initial_error and report.history[-1] == report.final_error
    assert all(b <= a for a, b in zip(report.history, report.history[1:]))  # LM only accepts descents
    assert report.converged


# ---------------------------------------------------------------------------
# Robust latent loops: false loop closures do not drag the Cauchy solution


def _loop_problem(loop_cauchy, with_false, seed=0, T=40, D=4, period=20):
    rng = np.random.default_rng(seed)
    # the agent goes round the same circuit twice: z(t) and z(t + period) are true revisits
    E = np.linalg.qr(rng.normal(size=(D, D)))[0]
    th = 2 * np.pi * np.arange(T) / period
    z_true = 2.0 * np.stack([np.cos(th), np.sin(th), np.cos(2 * th), np.sin(2 * th)], axis=1) @ E.T
    obs = z_true + rng.normal(scale=0.3, size=(T, D))
    actions = np.diff(z_true, axis=0) + rng.normal(scale=0.05, size=(T - 1, D))
    true_loops = [(t, t + period) for t in rng.choice(period, size=14, replace=False)]
    # 30 % of all loops are false: pairs half a circuit apart, where the latents are far apart
    false_loops = [(t, (t + period // 2 + int(rng.integers(-1, 2))) % T) for t in rng.choice(T, size=6, replace=False)]
    for i, j in true_loops:
        assert np.linalg.norm(z_true[i] - z_true[j]) < 1e-9
    for i, j in false_loops:
        assert np.linalg.norm(z_true[i] - z_true[j]) > 2.0

    step = nets.LinearPredictor(np.eye(D), np.eye(D))  # z_{t+1} = z_t + a_t
    graph = gtsam.NonlinearFactorGraph()
    for t in range(T):
        graph.add(jl.observation_factor(Z(t), obs[t], sigma=0.3, cauchy_scale=None))
    for t in range(T - 1):
        graph.add(jl.TransitionFactor(step, Z(t), Z(t + 1), actions[t], jl.gaussian(D, 0.1)))
    scale = 1.0 if loop_cauchy else None
    for i, j in true_loops + (false_loops if with_false else []):
        graph.add(jl.latent_loop_factor(Z(i), Z(j), D, sigma=0.1, cauchy_scale=scale))
    initial = gtsam.Values()
    for t in range(T):
        initial.insert(Z(t), obs[t])
    return graph, initial, z_true


def _solve_latents(graph, initial, T):
    est, _ = jl.optimize(graph, initial)
    return np.stack([est.atVector(Z(t)) for t in range(T)])


def _rmse(a, b):
    return float(np.sqrt(np.mean((a - b) ** 2)))


@pytest.mark.parametrize("seed", [0, 1])
def test_cauchy_loops_reject_false_loop_closures(seed):
    sols = {}
    for kernel in ("cauchy", "gaussian"):
        for false in (False, True):
            g, init, z_true = _loop_problem(kernel == "cauchy", false, seed=seed)
            sols[kernel, false] = _solve_latents(g, init, len(z_true))
    clean = sols["gaussian", False]  # least squares with only the true loops
    r_cauchy = _rmse(sols["cauchy", True], clean)
    r_gauss = _rmse(sols["gaussian", True], clean)
    print(
        f"\nseed {seed}: RMSE vs clean: cauchy {r_cauchy:.4f}, gaussian {r_gauss:.4f}; "
        f"vs truth: clean {_rmse(clean, z_true):.4f}, cauchy {_rmse(sols['cauchy', True], z_true):.4f}, "
        f"gaussian {_rmse(sols['gaussian', True], z_true):.4f}, "
        f"cauchy clean vs gaussian clean {_rmse(sols['cauchy', False], clean):.4f}"
    )
    assert r_gauss > 0.1  # the false loops really pull the Gaussian solution
    assert r_cauchy < 0.3 * r_gauss
    # and the false loops hardly move the Cauchy solution from its own clean solution
    assert _rmse(sols["cauchy", True], sols["cauchy", False]) < 0.1 * r_gauss
    # the clean solution is a better estimate than the raw observations
    assert _rmse(clean, z_true) < 0.5 * 0.3


# ---------------------------------------------------------------------------
# Variables no factor touches


def _with_extras():
    graph, initial = _linear_problem(0)[:2]
    extra_pose = nets.random_pose(np.random.default_rng(1))
    extra_vec = np.array([1.5, -2.0, 3.25, 7.0])
    extra_rot = gtsam.Rot3.Rz(0.3)
    initial.insert(X(99), extra_pose)
    initial.insert(Z(99), extra_vec)
    initial.insert(M(42), extra_rot)
    return graph, initial, extra_pose, extra_vec, extra_rot


def test_untouched_values_are_an_error_by_default():
    graph, initial, *_ = _with_extras()
    with pytest.raises(jl.JlawError, match=r"variables m42, x99, z99 have initial values but no factor"):
        jl.optimize(graph, initial)


def test_untouched_values_pass_through_unchanged_when_allowed():
    graph, initial, extra_pose, extra_vec, extra_rot = _with_extras()
    est, report = jl.optimize(graph, initial, allow_unused=True)
    assert report.iterations >= 1
    assert set(est.keys()) == set(initial.keys())
    assert np.array_equal(est.atPose3(X(99)).matrix(), extra_pose.matrix())
    assert np.array_equal(est.atVector(Z(99)), extra_vec)
    assert np.array_equal(est.atRot3(M(42)).matrix(), extra_rot.matrix())
    # and the rest was optimised: the touched variables moved
    assert not np.allclose(est.atVector(Z(0)), initial.atVector(Z(0)))
    # the input Values is not modified in place
    assert np.array_equal(initial.atVector(Z(99)), extra_vec)


def test_already_optimal_initial_is_returned():
    graph, initial, *_ = _linear_problem(1)
    est, _ = jl.optimize(graph, initial)
    est2, report2 = jl.optimize(graph, est)
    assert report2.final_error == pytest.approx(graph.error(est), rel=1e-12)
    for k in est.keys():
        np.testing.assert_allclose(est2.atVector(k), est.atVector(k), rtol=0, atol=1e-10)


def test_gauge_free_group_is_reported_by_name():
    """Two latents tied only by a loop, and a pose pair only by odometry: free offsets, named."""
    graph, initial, *_ = _linear_problem(0)
    initial.insert(Z(50), np.zeros(3))
    initial.insert(Z(51), np.ones(3))
    graph.add(jl.latent_loop_factor(Z(50), Z(51), 3, cauchy_scale=None))
    initial.insert(X(7), gtsam.Pose3())
    initial.insert(X(8), gtsam.Pose3())
    graph.add(jl.motion_factor(X(7), X(8), gtsam.Pose3()))
    with pytest.raises(jl.JlawError, match=r"under-constrained graph: variables x7, x8, z50, z51"):
        jl.optimize(graph, initial)
    # anchoring one of each group with a prior makes the problem well posed
    graph.add(jl.latent_prior(Z(50), np.zeros(3), sigma=10.0))
    graph.add(jl.pose_prior(X(7), gtsam.Pose3()))
    est, _ = jl.optimize(graph, initial)
    np.testing.assert_allclose(est.atVector(Z(50)), est.atVector(Z(51)), atol=1e-6)
