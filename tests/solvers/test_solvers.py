"""Solvers: alternating (+IRLS), the baselines, L-BFGS, the iSAM2 smoother and the array graph builder.

Every check compares a solver against an independent computation: GTSAM's own
Levenberg-Marquardt on a hand-built block graph, a hand-written torch rollout,
hand-computed IRLS weights, ``gtsam.Marginals``, dead reckoning with numpy.
All networks are float64 and the graphs small, so the file runs in seconds.
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import nets
import numpy as np
import pytest
import torch

import jlaw_gtsam as jl
from jlaw_gtsam import M, X, Z
from jlaw_gtsam.core.keys import POSE_CHAR, key_char, key_name
from jlaw_gtsam.factors import CouplingRecord, TransitionRecord, record_of
from jlaw_gtsam.solvers.alternating import BlockSplit, alternating, irls_weights
from jlaw_gtsam.solvers.baselines import joint, lbfgs, open_loop, pose_only
from jlaw_gtsam.solvers.incremental import IncrementalSmoother

TIGHT = jl.LMParams(max_iterations=200, relative_tolerance=1e-12, absolute_tolerance=1e-12)


def gtsam_tight_params() -> gtsam.LevenbergMarquardtParams:
    p = gtsam.LevenbergMarquardtParams()
    p.setRelativeErrorTol(1e-12)
    p.setAbsoluteErrorTol(1e-12)
    p.setMaxIterations(200)
    return p


# ---------------------------------------------------------------------------
# A small coupled problem, with its pose-only and latent-only factors kept apart


@dataclass
class Problem:
    graph: gtsam.NonlinearFactorGraph
    initial: gtsam.Values
    pose_factors: list
    latent_factors: list
    truth: list
    dec: torch.nn.Module
    pred: torch.nn.Module
    T: int
    D: int
    couple_sigma: float
    landmarks: tuple


def coupled_problem(
    seed=0,
    T=12,
    D=4,
    A_DIM=2,
    couple_sigma=0.1,
    obs_sigma=0.2,
    landmarks=True,
    loop=True,
    outlier_step=None,
    init_noise=(0.05, 0.1, 0.2),
) -> Problem:
    rng = np.random.default_rng(seed)
    pred = nets.MLPPredictor(D, A_DIM, hidden=10, seed=seed + 1, scale=0.5)
    dec = nets.PoseMLPDecoder(D, hidden=10, seed=seed + 2)
    truth = []
    for t in range(T):
        th = 1.5 * np.pi * t / max(T - 1, 1)
        truth.append(
            gtsam.Pose3(
                gtsam.Rot3.Ypr(th + 0.1 * np.sin(3 * th), 0.05 * np.cos(th), 0.03 * np.sin(th)),
                np.array([2 * np.cos(th), 2 * np.sin(th), 0.2 * np.sin(2 * th)]),
            )
        )
    z_true = np.stack([dec.numpy_forward(p) for p in truth])
    g = gtsam.NonlinearFactorGraph()
    pose_factors, latent_factors = [], []

    def add(f, bucket):
        g.add(f)
        if bucket is not None:
            bucket.append(f)

    add(jl.pose_prior(X(0), truth[0], sigmas=0.01), pose_factors)
    for t in range(T - 1):
        odo = truth[t].between(truth[t + 1]).retract(rng.normal(scale=0.02, size=6))
        add(jl.motion_factor(X(t), X(t + 1), odo, sigmas=np.array([0.02] * 3 + [0.05] * 3)), pose_factors)
    if loop:
        add(jl.pose_loop_factor(X(0), X(T - 1), truth[0].between(truth[T - 1]), sigmas=0.05), pose_factors)
    y = z_true + rng.normal(scale=0.05, size=(T, D))
    if outlier_step is not None:
        y[outlier_step] += 3.0
    for t in range(T):
        add(jl.observation_factor(Z(t), y[t], sigma=obs_sigma, cauchy_scale=None), latent_factors)
    actions = rng.normal(size=(T - 1, A_DIM))
    for t in range(T - 1):
        add(jl.TransitionFactor(pred, Z(t), Z(t + 1), actions[t], jl.gaussian(D, 0.5)), latent_factors)
    for t in range(T):
        add(jl.CouplingFactor(dec, X(t), Z(t), jl.gaussian(D, couple_sigma)), None)
    lmk = ((0, 0), (4, 0), (8, 0), (2, 1), (6, 1)) if landmarks else ()
    for t, k in lmk:
        add(jl.landmark_factor(Z(t), M(k), D, sigma=1.0), latent_factors)
    initial = gtsam.Values()
    rot, trans, zs = init_noise
    for t in range(T):
        xi = np.r_[rng.normal(scale=rot, size=3), rng.normal(scale=trans, size=3)]
        initial.insert(X(t), truth[t].retract(xi))
        initial.insert(Z(t), z_true[t] + rng.normal(scale=zs, size=D))
    for k in sorted({k for _, k in lmk}):
        initial.insert(M(k), rng.normal(size=D))
    return Problem(g, initial, pose_factors, latent_factors, truth, dec, pred, T, D, couple_sigma, lmk)


def graph_of(factors) -> gtsam.NonlinearFactorGraph:
    g = gtsam.NonlinearFactorGraph()
    for f in factors:
        g.add(f)
    return g


def is_pose(key) -> bool:
    return key_char(key) == POSE_CHAR


def max_change(a: gtsam.Values, b: gtsam.Values, keys=None) -> float:
    """Largest difference over ``keys`` (all of a's): |Logmap(between)| for poses, |a - b| for vectors."""
    out = 0.0
    for k in a.keys() if keys is None else keys:
        if is_pose(k):
            out = max(out, nets.pose_distance(a.atPose3(k), b.atPose3(k)))
        else:
            out = max(out, float(np.abs(a.atVector(k) - b.atVector(k)).max()))
    return out


def assert_identical(a: gtsam.Values, b: gtsam.Values, keys=None):
    for k in a.keys() if keys is None else keys:
        va = a.atPose3(k).matrix() if is_pose(k) else a.atVector(k)
        vb = b.atPose3(k).matrix() if is_pose(k) else b.atVector(k)
        assert np.array_equal(va, vb), key_name(k)


def decode(dec, pose: gtsam.Pose3) -> np.ndarray:
    """h(x) with torch directly, no library code."""
    with torch.no_grad():
        return dec(torch.as_tensor(pose.matrix(), dtype=torch.float64)[None])[0].numpy()


def pose_keys(p: Problem):
    return [X(t) for t in range(p.T)]


def latent_keys(p: Problem):
    return [Z(t) for t in range(p.T)] + [M(k) for k in sorted({k for _, k in p.landmarks})]


# ---------------------------------------------------------------------------
# alternating


@pytest.fixture(scope="module")
def converged_alternating():
    p = coupled_problem(seed=0)
    est, rep = alternating(p.graph, p.initial, rounds=40, lm_params=TIGHT)
    return p, est, rep


def test_alternating_fixed_point_is_block_optimal(converged_alternating):
    p, est, rep = converged_alternating
    split = BlockSplit(p.graph)
    ones = np.ones(p.T)
    assert len(split.couplings) == p.T
    assert split.pose.size() == len(p.pose_factors) and split.latent.size() == len(p.latent_factors)
    pose_est, _ = jl.optimize(split.pose_block(est, ones), est, TIGHT, allow_unused=True)
    lat_est, _ = jl.optimize(split.latent_block(est, ones), est, TIGHT, allow_unused=True)
    d_pose = max_change(est, pose_est)
    d_lat = max_change(est, lat_est)
    print(f"\nre-solving the pose block moves {d_pose:.2e}, the latent block {d_lat:.2e}")
    assert d_pose < 1e-6
    assert d_lat < 1e-6
    # the pose block only moves poses, the latent block only latents and landmarks
    assert_identical(est, pose_est, latent_keys(p))
    assert_identical(est, lat_est, pose_keys(p))


def test_alternating_fixed_point_is_the_joint_optimum(converged_alternating):
    # both blocks optimal means the full gradient vanishes: the same stationary point LM finds
    p, est, rep = converged_alternating
    ref = gtsam.LevenbergMarquardtOptimizer(p.graph, p.initial, gtsam_tight_params()).optimize()
    print(f"\nalternating {rep.final_error:.10g}, gtsam LM {p.graph.error(ref):.10g}")
    assert rep.final_error == pytest.approx(p.graph.error(ref), rel=1e-8)
    assert max_change(est, ref) < 1e-5


def test_alternating_report(converged_alternating):
    p, est, rep = converged_alternating
    assert rep.method == "alternating" and rep.iterations == 40
    assert len(rep.history) == 41 and len(rep.details["block_iterations"]) == 40
    assert rep.history[0] == pytest.approx(p.graph.error(p.initial), rel=1e-12)
    assert rep.initial_error == rep.history[0]
    assert rep.final_error == rep.history[-1] == pytest.approx(p.graph.error(est), rel=1e-12)
    assert sum(rep.terms.values()) == pytest.approx(rep.final_error, rel=1e-12)
    np.testing.assert_array_equal(rep.details["weights"], np.ones(p.T))
    assert set(est.keys()) == set(p.initial.keys())


@pytest.mark.parametrize("seed", [0, 1])
def test_alternating_history_never_increases(seed):
    p = coupled_problem(seed=seed, couple_sigma=0.05)
    seen = []
    _, rep = alternating(p.graph, p.initial, rounds=8, progress=lambda k, e: seen.append((k, e)))
    h = np.array(rep.history)
    assert seen == [(k + 1, e) for k, e in enumerate(rep.history[1:])]
    assert np.all(np.diff(h) <= 1e-9 * h[:-1]), h
    assert h[-1] < 0.2 * h[0]


def test_alternating_lm_and_isam2_blocks_agree():
    p = coupled_problem(seed=2)
    est_lm, rep_lm = alternating(p.graph, p.initial, rounds=6, block_solver="lm", lm_params=TIGHT)
    est_is, rep_is = alternating(p.graph, p.initial, rounds=6, block_solver="isam2")
    assert rep_is.details["block_solver"] == "isam2"
    d = max_change(est_lm, est_is)
    print(f"\nlm vs isam2 blocks: max change {d:.2e}, errors {rep_lm.final_error:.10g} {rep_is.final_error:.10g}")
    assert d < 1e-4
    assert rep_is.final_error == pytest.approx(rep_lm.final_error, rel=1e-6)
    assert rep_is.final_error < 0.2 * rep_is.initial_error


def hand_round(p: Problem, values: gtsam.Values, weights) -> gtsam.Values:
    """One alternating round built by hand and solved with GTSAM's own LM (per-factor path)."""
    pose_g = graph_of(p.pose_factors)
    for t in range(p.T):
        sigma = p.couple_sigma / np.sqrt(weights[t])
        pose_g.add(jl.CouplingFactor(p.dec, X(t), None, jl.gaussian(p.D, sigma), target=values.atVector(Z(t))))
    init = gtsam.Values()
    for t in range(p.T):
        init.insert(X(t), values.atPose3(X(t)))
    poses = gtsam.LevenbergMarquardtOptimizer(pose_g, init, gtsam_tight_params()).optimize()
    lat_g = graph_of(p.latent_factors)
    init = gtsam.Values()
    for t in range(p.T):
        h = decode(p.dec, poses.atPose3(X(t)))
        lat_g.add(
            gtsam.PriorFactorVector(
                Z(t), h, gtsam.noiseModel.Isotropic.Sigma(p.D, p.couple_sigma / np.sqrt(weights[t]))
            )
        )
    for k in latent_keys(p):
        init.insert(k, values.atVector(k))
    lats = gtsam.LevenbergMarquardtOptimizer(lat_g, init, gtsam_tight_params()).optimize()
    out = gtsam.Values(poses)
    out.insert(lats)
    return out


def hand_residuals(p: Problem, values: gtsam.Values) -> np.ndarray:
    return np.array([np.linalg.norm(decode(p.dec, values.atPose3(X(t))) - values.atVector(Z(t))) for t in range(p.T)])


def hand_irls(r):
    delta = np.median(r)
    return np.array([1.0 / (1.0 + (ri / delta) ** 2) for ri in r])


def test_irls_weights_formula():
    r = np.array([0.3, 1.0, 0.1, 4.0, 0.7])
    np.testing.assert_allclose(irls_weights(r), 1.0 / (1.0 + (r / 0.7) ** 2), rtol=1e-15)
    np.testing.assert_allclose(irls_weights(r), hand_irls(r), rtol=1e-15)
    assert irls_weights(np.array([0.7]))[0] == pytest.approx(0.5)  # a residual at the median weighs 1/2
    np.testing.assert_array_equal(irls_weights(np.zeros(4)), np.ones(4))  # median 0: no reweighting
    np.testing.assert_array_equal(irls_weights(np.array([0.0, 0.0, 5.0])), np.ones(3))
    assert irls_weights(np.zeros(0)).shape == (0,)


@pytest.mark.parametrize("irls", [False, True])
def test_one_alternating_round_equals_hand_built_blocks(irls):
    # the paper's IRLS schedule: weights are computed after each outer iteration, so round 1 is unweighted
    p = coupled_problem(seed=3, outlier_step=5)
    est, rep = alternating(p.graph, p.initial, rounds=1, irls=irls, lm_params=TIGHT)
    np.testing.assert_array_equal(rep.details["weights"], np.ones(p.T))
    ref = hand_round(p, p.initial, np.ones(p.T))
    d = max_change(ref, est)
    print(f"\nirls={irls}: one round vs hand-built blocks {d:.2e}")
    assert d < 1e-6
    assert rep.method == ("alternating+irls" if irls else "alternating")
    want_next = hand_irls(hand_residuals(p, est)) if irls else np.ones(p.T)
    np.testing.assert_allclose(rep.details["next_weights"], want_next, rtol=1e-8)


def test_two_irls_rounds_equal_hand_built_blocks_with_weights_from_round_one():
    p = coupled_problem(seed=3, outlier_step=5)
    est, rep = alternating(p.graph, p.initial, rounds=2, irls=True, lm_params=TIGHT)
    one = hand_round(p, p.initial, np.ones(p.T))
    w = hand_irls(hand_residuals(p, one))
    np.testing.assert_allclose(rep.details["weights"], w, rtol=1e-6)
    ref = hand_round(p, one, w)
    assert max_change(ref, est) < 1e-5


def test_alternating_converged_flag_is_measured():
    p = coupled_problem(seed=0)
    _, short = alternating(p.graph, p.initial, rounds=1, lm_params=TIGHT)
    assert short.converged is False  # one round moves the objective a lot
    _, long = alternating(p.graph, p.initial, rounds=40, lm_params=TIGHT)
    assert long.converged is True
    assert long.details["last_relative_change"] <= 1e-5
    assert all(long.details["block_converged"][-1])
    # a block solver stopped at its iteration cap is not converged, whatever the objective does
    _, capped = alternating(p.graph, p.initial, rounds=3, block_solver="lbfgs", lbfgs_params={"max_iterations": 1})
    assert capped.converged is False and not any(capped.details["block_converged"][-1])


def test_alternating_lbfgs_blocks_reach_the_lm_blocks_fixed_point():
    p = coupled_problem(seed=2)
    est_lm, rep_lm = alternating(p.graph, p.initial, rounds=6, lm_params=TIGHT)
    est_lb, rep_lb = alternating(
        p.graph, p.initial, rounds=6, block_solver="lbfgs", lbfgs_params={"max_iterations": 500}
    )
    assert rep_lb.method == "alternating-lbfgs" and rep_lb.details["block_solver"] == "lbfgs"
    print(f"\nlm blocks {rep_lm.final_error:.10g}, lbfgs blocks {rep_lb.final_error:.10g}")
    assert rep_lb.final_error == pytest.approx(rep_lm.final_error, rel=1e-4)
    h = np.array(rep_lb.history)
    assert np.all(np.diff(h) <= 1e-7 * h[:-1]), h


def test_joint_lbfgs_baseline_reaches_the_lm_optimum():
    p = coupled_problem(seed=1)
    est_lm, rep_lm = joint(p.graph, p.initial, TIGHT)
    est_lb, rep_lb = joint(p.graph, p.initial, solver="lbfgs", max_iterations=2000)
    assert rep_lb.method == "joint-lbfgs"
    assert rep_lb.final_error == pytest.approx(rep_lm.final_error, rel=1e-5)
    with pytest.raises(jl.JlawError, match="solver must be one of"):
        joint(p.graph, p.initial, solver="gauss-newton")


def test_irls_downweights_the_planted_bad_coupling():
    # z_5's observation is 3 units off (a tight Gaussian prior), the poses are pinned by odometry:
    # z_5 cannot agree with h(x_5), so its coupling residual is the largest and its weight the smallest
    bad = 5
    p = coupled_problem(seed=4, outlier_step=bad, obs_sigma=0.05)
    est2, _ = alternating(p.graph, p.initial, rounds=2, irls=True)
    est3, rep3 = alternating(p.graph, p.initial, rounds=3, irls=True)
    r2 = hand_residuals(p, est2)  # the weights of round 3 come from the values after round 2
    w = rep3.details["weights"]
    print(f"\nresiduals {np.round(r2, 3)}\nweights {np.round(w, 4)}")
    np.testing.assert_allclose(w, hand_irls(r2), rtol=1e-8)
    assert int(np.argmax(r2)) == bad and int(np.argmin(w)) == bad
    assert w[bad] < 0.05 and np.median(w) == pytest.approx(0.5, abs=0.1)
    # the history is the unit-weight objective, not the reweighted one
    assert rep3.final_error == pytest.approx(p.graph.error(est3), rel=1e-12)
    # a down-weighted coupling leaves z_5 nearer its (outlying) observation than plain alternating does
    est_plain, _ = alternating(p.graph, p.initial, rounds=3, irls=False)
    h5 = decode(p.dec, est3.atPose3(X(bad)))
    assert np.linalg.norm(est3.atVector(Z(bad)) - h5) > np.linalg.norm(
        est_plain.atVector(Z(bad)) - decode(p.dec, est_plain.atPose3(X(bad)))
    )


def _pose_latent_custom_factor(D):
    def cb(this, values, H):
        pose = values.atPose3(this.keys()[0])
        z = values.atVector(this.keys()[1])
        return z[:3] - pose.translation()

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(3, 1.0), [X(0), Z(0)], cb)


def test_alternating_error_paths():
    p = coupled_problem(seed=0, T=6, landmarks=False)
    no_coupling = graph_of(p.pose_factors + p.latent_factors)
    with pytest.raises(jl.JlawError, match="no CouplingFactor"):
        alternating(no_coupling, p.initial)
    mixed = gtsam.NonlinearFactorGraph(p.graph)
    mixed.add(_pose_latent_custom_factor(p.D))
    with pytest.raises(jl.JlawError, match=rf"factor {p.graph.size()} \(CustomFactor\) joins poses and latents"):
        alternating(mixed, p.initial)
    with pytest.raises(jl.JlawError, match="block_solver must be one of"):
        alternating(p.graph, p.initial, block_solver="gauss-newton")
    for bad in (0, -2):
        with pytest.raises(jl.JlawError, match="rounds must be >= 1"):
            alternating(p.graph, p.initial, rounds=bad)
    missing = gtsam.Values(p.initial)
    missing.erase(Z(3))
    with pytest.raises(jl.JlawError, match="no initial value: z3"):
        alternating(p.graph, missing)


# ---------------------------------------------------------------------------
# joint and pose_only


def test_joint_is_optimize():
    p = coupled_problem(seed=5)
    est_j, rep_j = joint(p.graph, p.initial)
    est_o, rep_o = jl.optimize(p.graph, p.initial)
    assert rep_j.method == "joint"
    assert rep_j.final_error == rep_o.final_error and rep_j.iterations == rep_o.iterations
    assert_identical(est_j, est_o)
    assert rep_j.final_error < 0.05 * rep_j.initial_error


def test_pose_only_is_pose_graph_then_decoder():
    p = coupled_problem(seed=6)
    est, rep = pose_only(p.graph, p.initial, TIGHT)
    assert rep.method == "pose_only"
    init = gtsam.Values()
    for t in range(p.T):
        init.insert(X(t), p.initial.atPose3(X(t)))
    ref = gtsam.LevenbergMarquardtOptimizer(graph_of(p.pose_factors), init, gtsam_tight_params()).optimize()
    assert max_change(ref, est, pose_keys(p)) < 1e-7
    for t in range(p.T):
        np.testing.assert_allclose(est.atVector(Z(t)), decode(p.dec, est.atPose3(X(t))), rtol=0, atol=1e-12)
        np.testing.assert_allclose(est.atVector(Z(t)), decode(p.dec, ref.atPose3(X(t))), rtol=0, atol=1e-6)
    for _, k in p.landmarks:  # not coupled: passed through
        np.testing.assert_array_equal(est.atVector(M(k)), p.initial.atVector(M(k)))
    # the report is about the pose graph alone
    assert rep.final_error == pytest.approx(graph_of(p.pose_factors).error(est), rel=1e-10)
    # and the input is not modified in place
    assert_identical(p.initial, coupled_problem(seed=6).initial)


# ---------------------------------------------------------------------------
# open_loop


def test_open_loop_equals_a_torch_rollout():
    rng = np.random.default_rng(7)
    D, A_DIM, T = 5, 3, 15
    pred = nets.MLPPredictor(D, A_DIM, hidden=12, seed=7, scale=0.7)
    z0 = rng.normal(size=D)
    actions = rng.normal(size=(T - 1, A_DIM))
    got = open_loop(pred, z0, actions)
    z = torch.as_tensor(z0, dtype=torch.float64)[None]
    rows = [z0]
    with torch.no_grad():
        for a in actions:
            z = pred(z, torch.as_tensor(a, dtype=torch.float64)[None])
            rows.append(z[0].numpy().copy())
    assert got.shape == (T, D) and got.dtype == np.float64
    np.testing.assert_allclose(got, np.stack(rows), rtol=0, atol=1e-13)
    # linear predictor: closed form z_{t+1} = A z_t + B a_t
    Am, Bm = 0.9 * np.eye(D) + 0.05 * rng.normal(size=(D, D)), rng.normal(size=(D, A_DIM))
    got = open_loop(nets.LinearPredictor(Am, Bm), z0, actions)
    ref = [z0]
    for a in actions:
        ref.append(Am @ ref[-1] + Bm @ a)
    np.testing.assert_allclose(got, np.stack(ref), rtol=0, atol=1e-12)
    assert open_loop(pred, z0, np.zeros((0, A_DIM))).shape == (1, D)


def test_open_loop_errors():
    D, A_DIM = 3, 2
    pred = nets.MLPPredictor(D, A_DIM, seed=0)
    z0 = np.zeros(D)
    with pytest.raises(jl.JlawError, match="diverged to NaN/Inf at step 1"):
        open_loop(nets.NaNPredictor(), z0, np.ones((4, A_DIM)))
    with pytest.raises(jl.JlawError, match=r"actions must have shape \(T-1, A\)"):
        open_loop(pred, z0, np.ones(4))
    with pytest.raises(jl.JlawError, match="predictor failed on inputs of shape"):
        open_loop(pred, z0, np.ones((4, A_DIM + 1)))
    with pytest.raises(jl.JlawError, match="actions contain NaN"):
        open_loop(pred, z0, np.array([[0.0, np.nan]]))
    with pytest.raises(jl.JlawError, match="z0 contains NaN"):
        open_loop(pred, np.array([0.0, np.inf, 0.0]), np.ones((2, A_DIM)))
    with pytest.raises(jl.JlawError, match="z0 must be 1-D"):
        open_loop(pred, np.zeros((1, D)), np.ones((2, A_DIM)))


# ---------------------------------------------------------------------------
# lbfgs


@pytest.fixture(scope="module")
def lbfgs_problem():
    p = coupled_problem(seed=8, T=10, landmarks=True, init_noise=(0.2, 0.3, 0.3))
    ref, ref_rep = jl.optimize(p.graph, p.initial, TIGHT)
    return p, ref, ref_rep


def test_lbfgs_reaches_the_lm_optimum(lbfgs_problem):
    p, ref, ref_rep = lbfgs_problem
    est, rep = lbfgs(p.graph, p.initial, max_iterations=1000)
    print(
        f"\nL-BFGS {rep.final_error:.10g} in {rep.iterations} iterations / {rep.details['evaluations']} "
        f"evaluations, LM {ref_rep.final_error:.10g}, initial {rep.initial_error:.6g}"
    )
    assert rep.method == "lbfgs"
    assert rep.initial_error == pytest.approx(p.graph.error(p.initial), rel=1e-12)
    assert rep.final_error == pytest.approx(p.graph.error(est), rel=1e-12)
    assert abs(rep.final_error - ref_rep.final_error) <= 1e-3 * ref_rep.final_error
    assert max_change(est, ref) < 1e-2
    assert set(est.keys()) == set(p.initial.keys())


def test_lbfgs_stops_at_target_error(lbfgs_problem):
    p, ref, ref_rep = lbfgs_problem
    target = ref_rep.final_error + 0.05 * (ref_rep.initial_error - ref_rep.final_error)
    est, rep = lbfgs(p.graph, p.initial, max_iterations=1000, target_error=target)
    full_est, full = lbfgs(p.graph, p.initial, max_iterations=1000)
    print(
        f"\ntarget {target:.6g}: stopped at {rep.final_error:.6g} after {rep.iterations} iterations "
        f"(full run {full.iterations})"
    )
    assert rep.final_error <= target
    assert rep.final_error == pytest.approx(p.graph.error(est), rel=1e-12)
    assert rep.final_error > 1.01 * ref_rep.final_error  # it did stop early
    assert rep.iterations < full.iterations
    # and not an iteration later than needed: one iteration fewer has not reached the target yet
    _, short = lbfgs(p.graph, p.initial, max_iterations=rep.iterations - 1, target_error=target)
    assert short.final_error > target
    # an unreachable target runs to the iteration cap
    _, capped = lbfgs(p.graph, p.initial, max_iterations=5, target_error=0.0)
    assert capped.iterations == 5


class _GradientProbe:
    """Stands in for torch.optim.LBFGS: evaluates lbfgs's closure at chosen points and records the gradient."""

    points: list = []
    seen: list = []

    def __init__(self, params, **kwargs):
        self._params = params
        self.param_groups = [dict(kwargs)]
        self.state = {params[0]: {"n_iter": 0}}

    def step(self, closure):
        delta = self._params[0]
        for d in self.points:
            with torch.no_grad():
                delta.copy_(torch.as_tensor(d))
            loss = float(closure())
            self.seen.append((d, loss, delta.grad.detach().numpy().copy()))
        return loss


def test_lbfgs_gradient_matches_finite_differences(monkeypatch):
    # Far from delta = 0 the pose gradient needs the right Jacobian of Expmap; on a graph with every
    # factor kind (robust kernels included) it must equal central differences of graph.error(retract)
    g, v, _ = nets.mixed_graph(seed=1, T=4)
    keys = sorted({k for i in range(g.size()) for k in g.at(i).keys()})
    dims = [v.dims()[k] for k in keys]
    n = sum(dims)
    rng = np.random.default_rng(0)
    points = [rng.normal(scale=0.4, size=n), rng.normal(scale=0.8, size=n)]
    monkeypatch.setattr(_GradientProbe, "points", points)
    monkeypatch.setattr(_GradientProbe, "seen", [])
    monkeypatch.setattr(torch.optim, "LBFGS", _GradientProbe)

    def f(d):
        vv = gtsam.VectorValues()
        off = 0
        for k, dk in zip(keys, dims):
            vv.insert(k, d[off : off + dk])
            off += dk
        return g.error(v.retract(vv))

    est, rep = lbfgs(g, v, max_iterations=1)
    assert len(_GradientProbe.seen) == 2
    for d, loss, grad in _GradientProbe.seen:
        assert loss == pytest.approx(f(d), rel=1e-12)
        eps = 1e-6
        num = np.array([(f(d + eps * e) - f(d - eps * e)) / (2 * eps) for e in np.eye(n)])
        err = np.abs(grad - num).max() / np.abs(num).max()
        print(f"\n|d| {np.abs(d).max():.2f}: gradient relative error {err:.2e}")
        assert err < 1e-6
    # the best point evaluated is what comes back
    best = min(_GradientProbe.seen, key=lambda s: s[1])
    assert rep.final_error == pytest.approx(best[1], rel=1e-12)
    assert g.error(est) == pytest.approx(best[1], rel=1e-12)


def test_lbfgs_passes_untouched_values_through(lbfgs_problem):
    p, _, _ = lbfgs_problem
    init = gtsam.Values(p.initial)
    extra = nets.random_pose(np.random.default_rng(1))
    init.insert(X(99), extra)
    init.insert(Z(99), np.array([1.0, 2.0]))
    est, rep = lbfgs(p.graph, init, max_iterations=5)
    assert np.array_equal(est.atPose3(X(99)).matrix(), extra.matrix())
    assert np.array_equal(est.atVector(Z(99)), [1.0, 2.0])
    assert rep.final_error < rep.initial_error


# ---------------------------------------------------------------------------
# IncrementalSmoother


def _step_of(graph: gtsam.NonlinearFactorGraph):
    """The step at which each variable becomes available: its index for X/Z, first use for M."""
    step = {}
    for i in range(graph.size()):
        for k in graph.at(i).keys():
            if key_char(k) != "m":
                step[k] = gtsam.Symbol(k).index()
    for i in range(graph.size()):
        keys = graph.at(i).keys()
        here = max((step[k] for k in keys if key_char(k) != "m"), default=0)
        for k in keys:
            if key_char(k) == "m":
                step[k] = min(step.get(k, here), here)
    return step


def step_batches(p: Problem):
    """Per time step: (factors whose keys are all available now, not added before; new variables)."""
    step = _step_of(p.graph)
    out = []
    for t in range(p.T):
        fs = gtsam.NonlinearFactorGraph()
        for i in range(p.graph.size()):
            f = p.graph.at(i)
            if max(step[k] for k in f.keys()) == t:
                fs.add(f)
        vals = gtsam.Values()
        for k in sorted(k for k, s in step.items() if s == t):
            vals.insert(k, p.initial.atPose3(k)) if is_pose(k) else vals.insert(k, p.initial.atVector(k))
        out.append((fs, vals))
    assert sum(fs.size() for fs, _ in out) == p.graph.size()
    return out


@pytest.fixture(scope="module")
def smoothing_problem():
    p = coupled_problem(seed=9, T=12)
    batch, _ = jl.optimize(p.graph, p.initial, TIGHT)
    return p, batch


def run_smoother(p: Problem, **kw) -> IncrementalSmoother:
    sm = IncrementalSmoother(**kw)
    fed = set()
    for t, (fs, vals) in enumerate(step_batches(p)):
        fed |= set(vals.keys())
        if t % 3 == 2:  # every variable, on request
            est = sm.step(fs, vals, estimate="all")
            assert set(est.keys()) == fed
        else:  # by default only what is new or was touched in this update
            est = sm.step(fs, vals)
            assert set(vals.keys()) <= set(est.keys()) <= fed and est.exists(X(t)) and est.exists(Z(t))
            full = sm.estimate()
            for k in est.keys():
                assert max_change(est, full, [k]) < 1e-12
    assert sm.steps == p.T and len(sm.step_seconds) == p.T
    return sm


def test_incremental_matches_batch(smoothing_problem):
    p, batch = smoothing_problem
    final = run_smoother(p, relinearize_threshold=0.0).finish()
    dp = max_change(batch, final, pose_keys(p))
    dz = max_change(batch, final, latent_keys(p))
    print(f"\nthreshold 0: poses {dp:.2e}, latents {dz:.2e}")
    assert dp < 1e-5 and dz < 1e-5
    assert set(final.keys()) == set(p.initial.keys())


def test_incremental_default_threshold_is_near_batch(smoothing_problem):
    p, batch = smoothing_problem
    final = run_smoother(p).finish()
    d = max_change(batch, final)
    print(f"\ndefault threshold 0.01: {d:.2e} off batch")
    assert d < 1e-3


def test_incremental_default_threshold_matches_batch(smoothing_problem):
    p, batch = smoothing_problem
    final = run_smoother(p).finish()
    assert max_change(batch, final) < 1e-5


def test_incremental_marginals_match_gtsam_marginals(smoothing_problem):
    p, batch = smoothing_problem
    sm = IncrementalSmoother(relinearize_threshold=0.0)
    for fs, vals in step_batches(p):
        sm.step(fs, vals)
    sm.finish()
    marg = gtsam.Marginals(p.graph, batch)
    for key in (Z(0), Z(5), Z(p.T - 1), X(3), M(0)):
        cov = sm.marginal_covariance(key)
        ref = marg.marginalCovariance(key)
        assert cov.shape == ref.shape == ((6, 6) if is_pose(key) else (p.D, p.D))
        np.testing.assert_allclose(cov, cov.T, rtol=0, atol=1e-12 * np.abs(cov).max())
        assert np.linalg.eigvalsh(cov).min() > 0
        rel = np.abs(cov - ref).max() / np.abs(ref).max()
        assert rel < 1e-4, (key_name(key), rel)
    with pytest.raises(jl.JlawError, match="no variable z99"):
        sm.marginal_covariance(Z(99))


def test_incremental_rejects_bad_steps_and_stays_usable(smoothing_problem):
    p, batch = smoothing_problem
    sm = IncrementalSmoother(relinearize_threshold=0.0)
    batches = step_batches(p)
    for t, (fs, vals) in enumerate(batches):
        if t == 4:
            before = sm.estimate()
            bad = gtsam.NonlinearFactorGraph(fs)
            bad.add(jl.latent_loop_factor(Z(4), Z(p.T + 3), p.D, sigma=0.1))
            with pytest.raises(
                jl.JlawError, match=f"factor {fs.size()} of this step uses unknown variables z{p.T + 3}"
            ):
                sm.step(bad, vals)
            assert sm.steps == 4
            after = sm.estimate()
            assert set(after.keys()) == set(before.keys())
            assert_identical(before, after)
            # a duplicate variable: x3 is already there
            dup = gtsam.Values(vals)
            dup.insert(X(3), p.initial.atPose3(X(3)))
            with pytest.raises(jl.JlawError, match="variables already in the smoother: x3"):
                sm.step(fs, dup)
            assert sm.steps == 4
        sm.step(fs, vals)
    with pytest.raises(jl.JlawError, match="variables already in the smoother: m0, x0, z0"):
        sm.step(gtsam.NonlinearFactorGraph(), batches[0][1])
    with pytest.raises(jl.JlawError, match="takes a gtsam.NonlinearFactorGraph"):
        sm.step([], gtsam.Values())
    final = sm.finish()
    assert max_change(batch, final) < 1e-5


def _plain_isam2(threshold, lag=None):
    params = gtsam.ISAM2Params()
    params.setRelinearizeThreshold(threshold)
    params.relinearizeSkip = 1
    return gtsam.ISAM2(params) if lag is None else gtsam.IncrementalFixedLagSmoother(lag, params)


def _mirror_error(sm: IncrementalSmoother) -> float:
    """How far the smoother's copy of iSAM2's linearization point is from iSAM2's own (must be exact)."""
    lp = sm._isam.getLinearizationPoint()
    out = 0.0
    for k, v in sm._theta.items():
        if is_pose(k):
            out = max(out, float(np.abs(lp.atPose3(k).matrix() - v.matrix()).max()))
        else:
            out = max(out, float(np.abs(lp.atVector(k) - v).max()))
    return out


@pytest.mark.parametrize("lag", [None, 4.0])
def test_batched_learned_factors_match_gtsam_isam2_calling_them_back(lag):
    # Poses, latents, landmarks, a pose loop, MLP transitions and pose-latent couplings, robust observations:
    # plain GTSAM iSAM2 (each learned factor a Python callback) and the smoother (learned factors batched and
    # swapped as LinearContainerFactors) take the same relinearization decisions, so the newest estimate agrees
    # to rounding at every step, through many relinearizations (threshold 0.01) and fixed-lag marginalisation.
    # (fixed lag: no landmark or loop reaching back past the window)
    p = coupled_problem(seed=11, T=14, outlier_step=5, landmarks=lag is None, loop=lag is None)
    sm = IncrementalSmoother(relinearize_threshold=0.01, lag=lag)
    ref = _plain_isam2(0.01, lag)
    worst = 0.0
    for t, (fs, vals) in enumerate(step_batches(p)):
        est = sm.step(fs, vals)
        if lag is None:
            ref.update(fs, vals)
        else:
            ref.update(fs, vals, {k: float(t) for k in vals.keys()})
        worst = max(worst, max_change(est, ref.calculateEstimate(), [X(t), Z(t)]))
        assert _mirror_error(sm) == 0.0
    print(
        f"\nlag {lag}: newest estimate vs GTSAM iSAM2 {worst:.1e}; relinearized {sum(sm.relinearized)}, "
        f"learned factors swapped {sum(sm.swapped)}"
    )
    assert sum(sm.relinearized) > 10 and sum(sm.swapped) > 10
    assert worst < 1e-9
    if lag is not None:  # the same variables marginalised
        assert set(sm.estimate().keys()) == set(ref.calculateEstimate().keys())


def test_finish_reaches_the_batch_objective_and_the_smoother_goes_on(smoothing_problem):
    p, batch = smoothing_problem
    sm = run_smoother(p, relinearize_threshold=0.1)
    online = p.graph.error(sm.estimate())
    final = sm.finish()
    ref = p.graph.error(batch)
    rel = (p.graph.error(final) - ref) / ref
    print(f"\nonline objective {online:.8g}, finish {p.graph.error(final):.10g}, batch {ref:.10g} ({rel:+.1e})")
    assert abs(rel) < 1e-9 and max_change(batch, final) < 1e-5
    assert max_change(final, sm.estimate()) < 1e-6  # the smoother restarted at the optimum (one GN step on)
    # and keeps going: one more step with a new latent tied to the last one
    fs, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    vals.insert(Z(p.T), final.atVector(Z(p.T - 1)))
    fs.add(jl.TransitionFactor(p.pred, Z(p.T - 1), Z(p.T), np.zeros(2), jl.gaussian(p.D, 0.5)))
    fs.add(jl.observation_factor(Z(p.T), final.atVector(Z(p.T - 1)), sigma=0.2))
    est = sm.step(fs, vals)
    assert est.exists(Z(p.T)) and sm.estimate().size() == final.size() + 1


def test_a_learned_factor_joining_an_older_native_only_variable(smoothing_problem):
    # z_0..z_5 enter with observation priors only; later a transition joins z_5 (iSAM2 may relinearize z_5 in
    # that very update: the smoother must linearize the new factor at the moved point)
    p, _ = smoothing_problem
    sm, ref = IncrementalSmoother(relinearize_threshold=0.01), _plain_isam2(0.01)
    rng = np.random.default_rng(0)
    for t in range(6):
        fs, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
        vals.insert(Z(t), rng.normal(size=p.D))
        fs.add(jl.observation_factor(Z(t), rng.normal(size=p.D), sigma=0.2))
        if t:
            fs.add(jl.latent_loop_factor(Z(t - 1), Z(t), p.D, sigma=1.0, cauchy_scale=None))
        sm.step(fs, vals)
        ref.update(fs, vals)
    fs, vals = gtsam.NonlinearFactorGraph(), gtsam.Values()
    vals.insert(Z(6), rng.normal(size=p.D))
    fs.add(jl.TransitionFactor(p.pred, Z(5), Z(6), np.zeros(2), jl.gaussian(p.D, 0.5)))
    est = sm.step(fs, vals)
    ref.update(fs, vals)
    assert max_change(est, ref.calculateEstimate(), [Z(5), Z(6)]) < 1e-9
    assert _mirror_error(sm) == 0.0


def test_incremental_parameter_errors():
    with pytest.raises(jl.JlawError, match="relinearize_threshold"):
        IncrementalSmoother(relinearize_threshold=-1)
    with pytest.raises(jl.JlawError, match="relinearize_skip"):
        IncrementalSmoother(relinearize_skip=0)
    with pytest.raises(jl.JlawError, match="lag must be positive"):
        IncrementalSmoother(lag=0)


def test_fixed_lag_tracks_the_batch_latest_step():
    # A Markov chain (no loops or landmarks), 40 steps, lag 5. Tolerances are loose and measured:
    # - each step gives the newest variables, which enter at the noisy initial guess (~0.45 off),
    #   one iSAM2 Gauss-Newton update, so even the full (no-lag) smoother's latest step is ~3e-2
    #   off the batch optimum until more updates run; lag and no-lag agree to ~8e-3 at every step
    #   (the difference is the marginalisation of old variables at their linearisation points);
    # - after 5 more (empty) updates the latest step is ~5e-3 off batch, the remaining error
    #   being the marginals frozen at linearisation points older than the window.
    p = coupled_problem(seed=10, T=40, landmarks=False, loop=False)
    batch, _ = jl.optimize(p.graph, p.initial, TIGHT)
    lagged, full = IncrementalSmoother(lag=5), IncrementalSmoother()
    worst = 0.0
    last = p.T - 1
    for t, (fs, vals) in enumerate(step_batches(p)):
        est = lagged.step(fs, vals, estimate="all")
        ref = full.step(fs, vals, estimate="all")
        assert est.size() == 2 * min(t + 1, 6)  # steps t-5..t are kept, older ones marginalised
        worst = max(worst, max_change(est, ref, [X(t), Z(t)]))
    off_now = max_change(batch, est, [X(last), Z(last)])
    for _ in range(5):
        est = lagged.step(gtsam.NonlinearFactorGraph(), gtsam.Values(), estimate="all")
    assert lagged.finish().size() == 12
    off_later = max_change(batch, est, [X(last), Z(last)])
    init_off = max_change(batch, p.initial, [X(last), Z(last)])
    print(
        f"\nlag vs no-lag latest step: worst {worst:.2e}; latest vs batch {off_now:.2e}, after 5 more "
        f"updates {off_later:.2e} (initial guess {init_off:.2e})"
    )
    assert worst < 0.03
    assert off_now < 0.1 and off_now < 0.2 * init_off
    assert off_later < 0.02
    assert not est.exists(X(0)) and not est.exists(Z(last - 6)) and est.exists(Z(last - 5))
    # a marginalised variable is no longer available to new factors
    with pytest.raises(jl.JlawError, match="unknown variables z0"):
        lagged.step(graph_of([jl.latent_loop_factor(Z(0), Z(last), p.D, sigma=0.1)]), gtsam.Values())
    with pytest.raises(jl.JlawError, match="no variable z0"):
        lagged.marginal_covariance(Z(0))
    cov = lagged.marginal_covariance(Z(last))
    assert np.linalg.eigvalsh(0.5 * (cov + cov.T)).min() > 0


# ---------------------------------------------------------------------------
# build_graph


@pytest.fixture(scope="module")
def recording():
    from jlaw_gtsam.data.synthetic import WorldLatentMap, circuit, record

    world = WorldLatentMap(latent_dim=4, seed=0, hidden=16)
    rec = record(world, circuit(24, laps=2.0, seed=0), seed=0)
    pred = nets.MLPPredictor(4, 6, hidden=8, seed=1, scale=0.5)
    return world, rec, pred


def test_build_graph_counts_and_initial_values(recording):
    from jlaw_gtsam.factors.build import TermWeights, build_graph

    world, rec, pred = recording
    T = rec.length
    assert not rec.observed.all() and rec.observed[0]
    targets = rec.targets.copy()
    targets[~rec.observed] = np.nan  # unobserved rows are meaningless: NaN there must be fine
    latent_loops = [(0, 12), (3, 15)]
    pose_loops = [(i, j, np.linalg.inv(rec.poses[i]) @ rec.poses[j]) for i, j in [(1, 13), (2, 14), (5, 17)]]
    landmarks = [(0, 0), (12, 0), (6, 1), (18, 1), (20, 1)]
    w = TermWeights(couple_sigma=0.3)
    b = build_graph(
        steps=T,
        predictor=pred,
        decoder=world,
        targets=targets,
        observed=rec.observed,
        actions=rec.actions,
        odometry=rec.odometry,
        prior_pose=rec.poses[0],
        latent_loops=latent_loops,
        pose_loops=pose_loops,
        landmarks=landmarks,
        weights=w,
    )
    assert b.steps == T and b.has_poses and b.has_latents
    assert b.graph.size() == len(b.terms)
    counts = {term: b.terms.count(term) for term in set(b.terms)}
    assert counts == {
        "obs": int(rec.observed.sum()),
        "pred": T - 1,
        "couple": T,
        "loop": 2,
        "loop_x": 3,
        "lmk": 5,
        "prior": 1,
        "mot": T - 1,
    }
    # each factor is on the right keys, with the right data
    obs_steps = []
    for i, term in enumerate(b.terms):
        f = b.graph.at(i)
        keys = list(f.keys())
        rec_i = record_of(f)
        if term == "obs":
            t = gtsam.Symbol(keys[0]).index()
            obs_steps.append(t)
            np.testing.assert_array_equal(f.prior(), rec.targets[t])
        elif term == "pred":
            assert isinstance(rec_i, TransitionRecord) and rec_i.network is pred
            t = gtsam.Symbol(keys[0]).index()
            assert keys == [Z(t), Z(t + 1)]
            np.testing.assert_array_equal(rec_i.action, rec.actions[t])
        elif term == "couple":
            assert isinstance(rec_i, CouplingRecord) and rec_i.network is world
            t = gtsam.Symbol(keys[0]).index()
            assert keys == [X(t), Z(t)]
            np.testing.assert_allclose(f.noiseModel().sigmas(), 0.3)
        elif term == "mot":
            t = gtsam.Symbol(keys[0]).index()
            assert keys == [X(t), X(t + 1)]
            np.testing.assert_allclose(f.measured().matrix(), rec.odometry[t], atol=1e-12)
    assert obs_steps == list(np.nonzero(rec.observed)[0])
    lmk_keys = [list(b.graph.at(i).keys()) for i, t in enumerate(b.terms) if t == "lmk"]
    assert lmk_keys == [[Z(t), M(k)] for t, k in landmarks]
    loop_keys = [list(b.graph.at(i).keys()) for i, t in enumerate(b.terms) if t == "loop"]
    assert loop_keys == [[Z(i), Z(j)] for i, j in latent_loops]
    # initial latents: targets where observed, else the predictor rolled from the previous latent
    Z0 = np.stack([b.initial.atVector(Z(t)) for t in range(T)])
    np.testing.assert_array_equal(Z0[rec.observed], rec.targets[rec.observed])
    for t in np.nonzero(~rec.observed)[0]:
        with torch.no_grad():
            ref = pred(torch.as_tensor(Z0[t - 1])[None], torch.as_tensor(rec.actions[t - 1])[None])[0].numpy()
        np.testing.assert_allclose(Z0[t], ref, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.initial.atVector(M(1)), Z0[[6, 18, 20]].mean(axis=0), atol=1e-12)
    # initial poses: dead reckoning x_{t+1} = x_t * odo_t from the prior pose
    P = rec.poses[0]
    for t in range(T):
        np.testing.assert_allclose(b.initial.atPose3(X(t)).matrix(), P, atol=1e-9)
        if t < T - 1:
            P = P @ rec.odometry[t]
    assert b.initial.size() == 2 * T + 2
    assert np.isfinite(b.graph.error(b.initial))
    assert b.latent_keys() == [Z(t) for t in range(T)] and b.pose_keys() == [X(t) for t in range(T)]


def test_build_graph_latents_only_and_poses_only(recording):
    from jlaw_gtsam.factors.build import build_graph

    world, rec, pred = recording
    T = rec.length
    lat = build_graph(steps=T, predictor=pred, targets=rec.targets, actions=rec.actions)
    assert lat.has_latents and not lat.has_poses
    assert sorted(set(lat.terms)) == ["obs", "pred"] and lat.terms.count("obs") == T
    assert lat.initial.size() == T
    pos = build_graph(steps=T, odometry=rec.odometry, prior_pose=rec.poses[0])
    assert pos.has_poses and not pos.has_latents
    assert {t: pos.terms.count(t) for t in set(pos.terms)} == {"prior": 1, "mot": T - 1}


def test_build_graph_errors(recording):
    from jlaw_gtsam.factors.build import build_graph

    world, rec, pred = recording
    T = rec.length
    base = dict(
        steps=T,
        predictor=pred,
        decoder=world,
        targets=rec.targets,
        observed=rec.observed,
        actions=rec.actions,
        odometry=rec.odometry,
        prior_pose=rec.poses[0],
    )

    def call(**kw):
        return build_graph(**{**base, **kw})

    tg = rec.targets.copy()
    tg[3, 1] = np.nan
    tg[7, 0] = np.inf
    with pytest.raises(jl.JlawError, match=r"targets contains NaN or Inf at rows \[3, 7\]"):
        call(targets=tg)
    with pytest.raises(jl.JlawError, match=f"actions has {T - 2} rows, expected {T - 1}"):
        call(actions=rec.actions[:-1])
    with pytest.raises(jl.JlawError, match="actions must have 2 dimensions"):
        call(actions=None)
    with pytest.raises(jl.JlawError, match=f"odometry has {T} rows, expected {T - 1}"):
        call(odometry=np.concatenate([rec.odometry, rec.odometry[:1]]))
    with pytest.raises(jl.JlawError, match=f"latent loop refers to step {T}, outside the window of {T} steps"):
        call(latent_loops=[(0, T)])
    with pytest.raises(jl.JlawError, match="latent loop refers to step -1"):
        call(latent_loops=[(-1, 3)])
    with pytest.raises(jl.JlawError, match=f"pose loop refers to step {T + 2}"):
        call(pose_loops=[(0, T + 2, np.eye(4))])
    with pytest.raises(jl.JlawError, match="landmark association refers to step 99"):
        call(landmarks=[(99, 0)])
    with pytest.raises(jl.JlawError, match="coupling needs both latents and poses"):
        build_graph(steps=T, decoder=world, targets=rec.targets, predictor=pred, actions=rec.actions)
    with pytest.raises(jl.JlawError, match="coupling needs both latents and poses"):
        build_graph(steps=T, decoder=world, odometry=rec.odometry, prior_pose=rec.poses[0])
    with pytest.raises(jl.JlawError, match="poses need initial_poses, or odometry and a prior pose"):
        call(prior_pose=None)
    with pytest.raises(jl.JlawError, match="the first step must be observed"):
        call(observed=np.r_[False, np.ones(T - 1, bool)])
    with pytest.raises(jl.JlawError, match="at least 2 steps"):
        build_graph(steps=1, targets=rec.targets[:1])


@pytest.mark.parametrize("what", ["targets", "observed"])
def test_build_graph_wrong_length_targets_or_mask(recording, what):
    from jlaw_gtsam.factors.build import build_graph

    world, rec, pred = recording
    T = rec.length
    kw = dict(targets=rec.targets[:-1]) if what == "targets" else dict(targets=rec.targets, observed=rec.observed[:-1])
    try:
        build_graph(steps=T, predictor=pred, actions=rec.actions, **kw)
    except jl.JlawError:
        return  # the intended behaviour
    raise AssertionError("no error at all")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lbfgs_pullback_gradient_equals_the_linearization_gradient(seed):
    """The reverse-mode path (one pullback per network) gives GTSAM's -A^T b on every factor kind: robust and
    full-covariance learned factors, pose-block couplings, proprio targets, native robust factors."""
    from jlaw_gtsam.linear.linearizer import BatchLinearizer
    from jlaw_gtsam.solvers.lbfgs import ObjectiveGradient

    g, v, _ = nets.mixed_graph(seed=seed, T=5)
    lin = BatchLinearizer(g)
    keys = sorted(lin.keys)
    err, grad = ObjectiveGradient(lin)(v, keys)
    assert err == pytest.approx(g.error(v), rel=1e-12)
    ref = lin.linearize(v).gradientAtZero()
    for k in keys:
        np.testing.assert_allclose(grad[k], ref.at(k), rtol=1e-9, atol=1e-10)
    with pytest.raises(jl.JlawError, match="gradient must be one of"):
        lbfgs(g, v, gradient="adjoint")
    a, ra = lbfgs(g, v, max_iterations=15)
    b, rb = lbfgs(g, v, max_iterations=15, gradient="linearize")
    assert ra.final_error == pytest.approx(rb.final_error, rel=1e-8)
