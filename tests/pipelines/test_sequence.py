"""Whole-trajectory smoothing of TUM-layout sequences (`jlaw_gtsam.pipelines.sequence`), on tiny rendered ones."""

from __future__ import annotations

import sys
from pathlib import Path

import gtsam
import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sequences import copy_without_groundtruth, shared_data  # noqa: E402

from jlaw_gtsam.core.errors import JlawError  # noqa: E402
from jlaw_gtsam.core.keys import X, Z  # noqa: E402
from jlaw_gtsam.data.sequence import load_sequence  # noqa: E402
from jlaw_gtsam.data.tum import read_trajectory  # noqa: E402
from jlaw_gtsam.models.checkpoint import load_checkpoint  # noqa: E402
from jlaw_gtsam.pipelines import sequence as sq  # noqa: E402


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = shared_data(tmp_path_factory)
    return root, load_checkpoint(root / "ckpt").meta


def _prepared(root, **opts):
    """``couple_scale`` defaults to 1 here: these tests check the coupled graph, whatever scale the tiny
    checkpoint's validation chose."""
    opts.setdefault("couple_scale", 1.0)
    seq = load_sequence(root / "s0")
    model = sq.load_sequence_model(root / "ckpt")
    o = sq.SequenceOptions(**opts).validate()
    return seq, model, o, sq.prepare(seq, model, o)


def test_checkpoint_meta_has_training_metrics_and_calibration(data):
    _, meta = data
    m = meta["metrics"]
    for k in ("pred_rms", "identity_rms", "decoder_rms", "heldout_decoder_rms", "loop_rms", "target_std"):
        assert np.isfinite(m[k]), k
    held = meta["metrics"]["heldout_decoder"]
    assert "tested on s2 (held out of all training)" in held["method"]
    assert set(held["per_sequence"]) == {"s2"}
    assert meta["train"]["phase1_frames"] == meta["train"]["frames"][0]  # s2 took no part in Phase 1
    s = meta["sigmas"]
    assert s["couple"] == m["heldout_decoder_rms"] and len(s["mot"]) == 6 and len(s["loop_x"]) == 6
    cal = held["calibration"]
    np.testing.assert_allclose(s["couple_per_dim"], np.asarray(cal["rms"]) * np.sqrt(cal["tau"]), rtol=1e-12)
    assert np.all(np.asarray(cal["tau"]) >= 1) and len(s["couple_per_dim"]) == 4
    sc = m["coupling_scale"]  # chosen by smoothing the held-out s2, no coupling (0) among the candidates
    assert "0" in sc["ate"] and s["couple_scale"] == sc["chosen"]
    assert sc["ate"][f"{sc['chosen']:g}"] == min(sc["ate"].values())
    assert meta["places"]["min_gap"] == 10 and 0 < meta["places"]["loop"]["threshold"] < 1


def test_coupling_scale_zero_leaves_the_poses_to_the_pose_graph(data):
    """With scale 0 (validation found the coupling does not help) the graph has no coupling factor, and the
    poses are the classical pose graph's (solved independently, without latents)."""
    root, _ = data
    seq, model, opts, prep = _prepared(root, couple_scale=0.0)
    fg = sq.FrameGraph(prep, model, opts)
    graph, _ = fg.whole()
    assert "couple" not in graph.terms and "obs" in graph.terms
    sol = sq.solve_batch(fg)
    assert sol.report["method"].startswith("joint LM (no coupling")
    pg = sq.solve_batch(sq.FrameGraph(prep, model, sq.SequenceOptions(solver="pose-graph")))
    np.testing.assert_allclose(sol.poses, pg.poses, atol=1e-6)
    with_coupling = sq.solve_batch(sq.FrameGraph(prep, model, sq.SequenceOptions(couple_scale=1.0)))
    assert np.abs(with_coupling.poses - pg.poses).max() > 1e-5  # the comparison can tell coupling apart


def test_the_graph_has_every_term_and_joint_matches_gtsam_lm(data):
    root, _ = data
    seq, model, opts, prep = _prepared(root, solver="joint")
    assert len(prep.pose_loops) > 0 and len(prep.proposals) > 0 and len(prep.landmarks) > 0
    fg = sq.FrameGraph(prep, model, opts)
    graph, initial = fg.whole()
    assert {"prior", "obs", "pred", "mot", "couple", "loop", "loop_x", "lmk"} <= set(graph.terms)
    ours = sq.solve_batch(fg)
    params = gtsam.LevenbergMarquardtParams()  # GTSAM's defaults: relative and absolute tolerance 1e-5
    ref = gtsam.LevenbergMarquardtOptimizer(graph, initial, params).optimize()
    ref_poses = np.stack([ref.atPose3(X(t)).matrix() for t in range(fg.n)])
    ref_lat = np.stack([ref.atVector(Z(t)) for t in range(fg.n)])
    assert np.abs(ours.poses[:, :3, 3] - ref_poses[:, :3, 3]).max() < 1e-4
    assert np.abs(ours.latents - ref_lat).max() < 5e-3  # both stop at a relative error change of 1e-5
    assert abs(graph.error(ours.values) - graph.error(ref)) <= 1e-5 * graph.error(ref)


def test_online_ends_within_a_centimetre_of_batch(data):
    root, _ = data
    seq, model, opts, prep = _prepared(root, solver="joint", online=True)
    sol, online = sq.solve_online(sq.FrameGraph(prep, model, opts))
    batch = sq.solve_batch(sq.FrameGraph(prep, model, sq.SequenceOptions(solver="joint")))
    d = np.linalg.norm(sol.poses[:, :3, 3] - batch.poses[:, :3, 3], axis=1)
    assert d.max() < 0.01 and d[-1] < 0.01
    # the online estimate of each frame is the one available when it arrived: the first is at the anchor,
    # the last is the smoother's estimate of the last frame before finishing
    assert np.allclose(online["online_pose"][0], prep.anchor, atol=1e-3)
    assert online["online_pose"].shape == (fg_n := len(prep.timestamps), 4, 4)
    assert online["online_latent"].shape == (fg_n, model.latent_dim)
    assert (online["online_step_seconds"] > 0).all()
    assert 0 < sol.report["step_seconds_median"] <= sol.report["step_seconds_p95"]


def test_online_final_is_the_batch_optimum_of_the_default_solver(data):
    """The online finish solves the whole graph with the options' solver (alternating + IRLS by default) from
    iSAM2's estimate: it ends on batch's optimum (within 1 mm), not on another solver's."""
    root, _ = data
    seq, model, opts, prep = _prepared(root, online=True)
    assert opts.solver == "alternating"
    sol, _ = sq.solve_online(sq.FrameGraph(prep, model, opts))
    batch = sq.solve_batch(sq.FrameGraph(prep, model, sq.SequenceOptions(couple_scale=1.0)))
    joint = sq.solve_batch(sq.FrameGraph(prep, model, sq.SequenceOptions(solver="joint", couple_scale=1.0)))
    d = np.linalg.norm(sol.poses[:, :3, 3] - batch.poses[:, :3, 3], axis=1)
    dj = np.linalg.norm(joint.poses[:, :3, 3] - batch.poses[:, :3, 3], axis=1)
    assert sol.report["finish_method"] == batch.report["method"] == "alternating+irls"
    assert d.max() < 1e-3, d.max()
    assert dj.max() > 10 * d.max()  # the two solvers' optima do differ: the check can tell them apart


def test_marginals_match_gtsam_marginals(data):
    root, _ = data
    seq, model, opts, prep = _prepared(root, solver="joint")
    fg = sq.FrameGraph(prep, model, opts)
    sol = sq.solve_batch(fg)
    ps, ls = sq.marginal_sigmas(sol.graph, sol.values, fg.n, True)
    ref = gtsam.Marginals(sol.graph, sol.values)
    for t in (0, fg.n // 2, fg.n - 1):
        assert np.allclose(ps[t], np.sqrt(np.diag(ref.marginalCovariance(X(t)))), rtol=1e-6)
        assert np.allclose(ls[t], np.sqrt(np.diag(ref.marginalCovariance(Z(t)))), rtol=1e-6)
    assert ps[0, 3:].max() < 2e-3  # anchored by the prior
    assert ps[-1, 3:].max() > ps[0, 3:].max()  # uncertainty grows away from the anchor


def test_learned_loops_never_use_groundtruth(data, tmp_path):
    root, _ = data
    blind = copy_without_groundtruth(root / "s0", tmp_path / "s0")
    outs = {}
    for name, src in (("with", root / "s0"), ("without", blind)):
        out = tmp_path / f"{name}.h5"
        s = sq.smooth_sequence(
            src, out, checkpoint=root / "ckpt", options=sq.SequenceOptions(solver="joint", anchor="identity")
        )
        outs[name] = (out, s)
    with h5py.File(outs["with"][0]) as a, h5py.File(outs["without"][0]) as b:
        for k in (
            "loops/proposals",
            "loops/source",
            "loops/pose_loops",
            "loops/relative",
            "landmarks/assignments",
            "pose",
        ):
            assert np.array_equal(a[k][()], b[k][()]), k
        assert len(a["loops/pose_loops"]) > 0
        assert "groundtruth" in a and "groundtruth" not in b
    assert outs["without"][1]["metrics"] == {} and outs["with"][1]["metrics"]["smoothed"]["frames"] == 48


def test_geometric_proposals_join_the_place_models_for_pose_loops_only(data):
    root, _ = data
    _, model, _, place = _prepared(root, loop_proposals="place")
    _, _, opts, both = _prepared(root, loop_proposals="both")
    _, _, _, geo = _prepared(root, loop_proposals="geometric")
    src = both.proposal_source
    assert set(src) <= {"place", "geometric", "both"} and (src != "place").any()
    # the union: the place model's proposals, in order of j, plus the geometric ones, each pair once
    pairs = [tuple(p) for p in both.proposals[:, :2].astype(int)]
    assert len(set(pairs)) == len(pairs) and [j for _, j in pairs] == sorted(j for _, j in pairs)
    assert {tuple(p) for p in place.proposals[:, :2].astype(int)} == {p for p, s in zip(pairs, src) if s != "geometric"}
    assert {tuple(p) for p in geo.proposals[:, :2].astype(int)} == {p for p, s in zip(pairs, src) if s != "place"}
    assert np.isnan(both.proposals[src == "geometric", 2]).all()
    # latent loops and landmarks stay the place model's: the same factors with or without the geometric ones
    assert np.array_equal(both.place_proposals(), place.proposals)
    assert np.array_equal(both.landmarks, place.landmarks) and len(geo.landmarks) == 0
    g_both, _ = sq.FrameGraph(both, model, opts).whole()
    g_place, _ = sq.FrameGraph(place, model, opts).whole()
    for term in ("loop", "lmk"):
        assert g_both.terms.count(term) == g_place.terms.count(term) > 0, term
    assert g_both.terms.count("loop_x") == len(both.pose_loops)
    with pytest.raises(JlawError, match="--loop-proposals"):
        sq.SequenceOptions(loop_proposals="learned").validate()


def test_smooth_writes_every_frame_and_resumes(data, tmp_path, monkeypatch):
    root, _ = data
    out, traj = tmp_path / "o.h5", tmp_path / "o.txt"
    calls = {"n": 0}
    real = sq.IncrementalSmoother.step

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == sq.ONLINE_CHUNK + 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(sq.IncrementalSmoother, "step", flaky)
    opts = sq.SequenceOptions(solver="joint", online=True)
    with pytest.raises(KeyboardInterrupt):
        sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", trajectory=traj, options=opts)
    side = tmp_path / "o.h5.partial"
    assert not out.exists() and (side / "prepared.npz").is_file() and (side / "online.npz").is_file()
    with pytest.raises(JlawError, match="--resume"):
        sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", options=opts)
    with pytest.raises(JlawError, match="other options"):
        sq.smooth_sequence(
            root / "s0", out, checkpoint=root / "ckpt", options=sq.SequenceOptions(solver="joint"), resume=True
        )
    s = sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", trajectory=traj, options=opts, resume=True)
    assert s["solve"]["resumed_at"] == sq.ONLINE_CHUNK and not side.exists()
    stamps, poses = read_trajectory(traj)
    seq = load_sequence(root / "s0")
    assert np.array_equal(np.round(stamps, 6), np.round(seq.timestamps, 6)) and len(poses) == len(seq)
    with h5py.File(out) as f:
        assert f["pose"].shape == (48, 4, 4) and f["pose_sigma"].shape == (48, 6)
        assert f["latent_sigma"].shape == (48, 4) and f["online_pose"].shape == (48, 4, 4)
        assert np.isfinite(f["online_step_seconds"][()]).all()
        assert np.allclose(poses, f["pose"][()], atol=1e-6)
    with pytest.raises(JlawError, match="exists"):
        sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", options=opts)


def test_pose_graph_baseline_has_no_latents(data, tmp_path):
    root, _ = data
    out = tmp_path / "pg.h5"
    s = sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", options=sq.SequenceOptions(solver="pose-graph"))
    with h5py.File(out) as f:
        assert "latent" not in f and "latent_sigma" not in f and f["pose_sigma"].shape == (48, 6)
    assert s["solve"]["terms"].keys() <= {"prior", "mot", "loop_x"}
    m = s["metrics"]
    assert m["smoothed"]["ate"] <= m["odometry"]["ate"]  # verified loops remove drift


def test_landmark_assignments_follow_proposals_in_order():
    props = [(0, 10, 0.9), (1, 12, 0.8), (10, 30, 0.9), (0, 31, 0.7)]
    assert sq.landmark_assignments(props) == [(0, 0), (10, 0), (1, 1), (12, 1), (30, 0), (31, 0)]


def test_options_are_validated():
    for bad, match in (
        ({"solver": "magic"}, "--solver"),
        ({"lag": 5}, "--lag needs --online"),
        ({"online": True, "lag": 1}, "at least 2"),
        ({"online": True, "solver": "pose-only"}, "batch only"),
        ({"anchor": "moon"}, "--anchor"),
        ({"couple_sigma": -1.0}, "--couple-sigma"),
        ({"couple_scale": -0.5}, "--couple-scale"),
    ):
        with pytest.raises(JlawError, match=match):
            sq.SequenceOptions(**bad).validate()


def test_fixed_lag_drops_factors_older_than_the_lag(data, tmp_path):
    root, _ = data
    out = tmp_path / "lag.h5"
    s = sq.smooth_sequence(
        root / "s0", out, checkpoint=root / "ckpt", options=sq.SequenceOptions(solver="joint", online=True, lag=8)
    )
    assert s["solve"]["method"] == "online (fixed lag 8)" and s["solve"]["dropped_factors"] > 0
    with h5py.File(out) as f:
        assert np.isfinite(f["pose"][()]).all() and np.isfinite(f["online_pose"][()]).all()
        sig = f["pose_sigma"][()]
        assert np.isnan(sig[0]).all() and np.isfinite(sig[-1]).all()  # marginalised frames have no marginal left


def test_resume_keeps_only_a_finished_output_of_the_same_run(data, tmp_path):
    root, _ = data
    out = tmp_path / "o.h5"
    opts = sq.SequenceOptions(solver="pose-graph")
    first = sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", options=opts)
    again = sq.smooth_sequence(root / "s0", out, checkpoint=root / "ckpt", options=opts, resume=True)
    assert again == first
    with pytest.raises(JlawError, match="other options"):
        sq.smooth_sequence(
            root / "s0", out, checkpoint=root / "ckpt", options=sq.SequenceOptions(solver="joint"), resume=True
        )
