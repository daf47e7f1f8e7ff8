"""WildGS-style SE(3) pipeline: RPE, the pipeline on a tiny rendered scene set, pose-graph loop closures."""

import json

import numpy as np
import pytest
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import se3_exp
from jlaw_gtsam.eval.metrics import ate_rmse
from jlaw_gtsam.eval.rpe import relative_errors, rpe
from jlaw_gtsam.pipelines import se3 as sp


def _pose(x, yaw_deg=0.0):
    T = se3_exp(np.r_[0, 0, np.radians(yaw_deg), 0, 0, 0])
    T[:3, 3] = [x, 0, 0]
    return T


def test_rpe_matches_hand_computation():
    gt = np.stack([_pose(0), _pose(1), _pose(2), _pose(3)])
    est = np.stack([_pose(0), _pose(1), _pose(2.5), _pose(3.5, 10.0)])
    # pairs: (0,1) exact; (1,2) 1.5 m instead of 1 m: 0.5 m, 0 deg; (2,3) 1 m as GT but turned 10 deg: 0 m, 10 deg
    t, r = relative_errors(est, gt, 1)
    np.testing.assert_allclose(t, [0.0, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(r, [0.0, 0.0, 10.0], atol=1e-6)
    e = rpe(est, gt, 1)
    assert e["trans_rmse"] == pytest.approx(np.sqrt(0.25 / 3))
    assert e["rot_rmse_deg"] == pytest.approx(np.sqrt(100 / 3))
    assert e["pairs"] == 3
    # delta 2: (0,2) 2.5 vs 2 -> 0.5 m; (1,3) est rel = [R10, 2.5 x] vs 2 x -> 0.5 m, 10 deg
    t2, r2 = relative_errors(est, gt, 2)
    np.testing.assert_allclose(t2, [0.5, 0.5], atol=1e-12)
    np.testing.assert_allclose(r2, [0.0, 10.0], atol=1e-6)
    # invariant to a rigid transform of the whole estimate; zero for a perfect one
    G = se3_exp(np.array([0.3, -0.2, 1.0, 2.0, -1.0, 0.5]))
    assert rpe(G @ est, gt)["trans_rmse"] == pytest.approx(e["trans_rmse"])
    assert rpe(gt, gt)["trans_rmse"] == 0.0
    with pytest.raises(JlawError):
        rpe(est, gt, 4)


def test_ate_against_evo():
    """Cross-check with evo (a test dependency: the [test] extra installs it; skipped only where it is missing)."""
    evo_traj = pytest.importorskip("evo.core.trajectory")
    from evo.core import metrics, sync  # noqa: F401

    rng = np.random.default_rng(0)
    gt = []
    for k in range(30):
        T = _pose(0.0, 12.0 * k)
        T[:3, 3] = [np.cos(0.2 * k), np.sin(0.2 * k), 0.05 * k]  # a rising arc: alignment is well posed
        gt.append(T)
    gt = np.stack(gt)
    est = np.stack([g @ se3_exp(rng.normal(0, 0.01, 6)) for g in gt])
    ref = evo_traj.PoseTrajectory3D(poses_se3=list(gt), timestamps=np.arange(30.0))
    tr = evo_traj.PoseTrajectory3D(poses_se3=list(est), timestamps=np.arange(30.0))
    tr.align(ref)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, tr))
    assert ate_rmse(est, gt) == pytest.approx(ape.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)
    for relation, key in (
        (metrics.PoseRelation.translation_part, "trans_rmse"),
        (metrics.PoseRelation.rotation_angle_deg, "rot_rmse_deg"),
    ):
        r = metrics.RPE(relation, delta=1, delta_unit=metrics.Unit.frames, all_pairs=False)
        r.process_data((ref, tr))
        assert rpe(est, gt, 1)[key] == pytest.approx(r.get_statistic(metrics.StatisticsType.rmse), rel=1e-6)


# ---------------------------------------------------------------- the pipeline on a tiny scene set

TINY_MODEL = sp.ModelConfig(
    size=32,
    latent_dim=8,
    channels=(8, 16),
    projector_hidden=32,
    predictor_hidden=32,
    jepa_steps=15,
    batch_size=16,
    num_projections=64,
    decoder_steps=150,
    decoder_hidden=32,
)


@pytest.fixture(scope="module")
def tiny_scenes(tmp_path_factory):
    pytest.importorskip("moderngl")
    from jlaw_gtsam.data.scenes import generate_scenes

    root = tmp_path_factory.mktemp("wildgs") / "scenes"
    try:
        generate_scenes(root, frames=80, size=32, scenes=2, depth=False, progress=False)
    except JlawError as exc:  # no EGL on this machine
        pytest.skip(f"cannot render scenes: {exc}")
    return root


def test_pipeline_rows_for_every_method_and_alternating_descends(tiny_scenes, tmp_path):
    torch.set_num_threads(1)
    ev = sp.EvalConfig(rounds=3)
    res = sp.sweep([40, 80], model_cfg=TINY_MODEL, eval_cfg=ev, root=tiny_scenes, cache_dir=tmp_path)
    rows = res["rows"]
    for H in (40, 80):
        got = {r["method"] for r in rows if r["H"] == H}
        assert got == set(sp.METHODS)
    for r in rows:
        assert np.isfinite(r["latent_rmse"]) and np.isfinite(r["endpoint_error"])
        if r["method"] not in ("open-loop", "latent-fg", "latent-fg+loops"):
            assert np.isfinite(r["ate"]) and np.isfinite(r["rpe_trans"])
    # the latent factor graph and the default J-LAW solver (alternating + IRLS) beat open-loop rollout on the
    # hidden latents, and every graph solve descends. (Plain joint LM and alternating without IRLS are within
    # 0.3 % of open-loop at H=40 on this tiny shared-room model, either side of it; no ordering is asserted.)
    by = {(r["H"], r["method"]): r for r in rows}
    for H in (40, 80):
        open_loop = by[(H, "open-loop")]["latent_rmse"]
        for m in ("latent-fg", "alternating+irls"):
            assert by[(H, m)]["latent_rmse"] < open_loop, (H, m, by[(H, m)]["latent_rmse"], open_loop)
        for m in ("latent-fg", "joint", "alternating", "alternating+irls"):
            assert by[(H, m)]["final_error"] < by[(H, m)]["initial_error"], (H, m)
        if by[(H, "pose-only")]["loops"] == 0:  # no revisits: pose-only decoding is the odometry itself
            assert by[(H, "pose-only")]["ate"] == pytest.approx(by[(H, "odometry")]["ate"], rel=1e-9)
    for r in rows:
        if r["method"].startswith("alternating"):
            assert r["final_error"] <= r["initial_error"]
        if r["method"] == "alternating":  # fixed coupling weights: every block step lowers the full objective
            h = np.array(r["history"])
            assert np.all(np.diff(h) <= 1e-6 * h[:-1])
    # the checkpoint and the windows are cached: a second sweep trains nothing and gives the same rows
    assert (tmp_path / f"model-{sp.model_key(tiny_scenes, TINY_MODEL)}").is_dir()
    again = sp.sweep([40, 80], model_cfg=TINY_MODEL, eval_cfg=ev, root=tiny_scenes, cache_dir=tmp_path)
    assert json.dumps(again["rows"], sort_keys=True) == json.dumps(rows, sort_keys=True)
    # and a reloaded checkpoint reproduces the latents of the trained one
    m = sp.get_models(tiny_scenes, TINY_MODEL, tmp_path)
    T = torch.as_tensor(np.stack([np.eye(4)] * 2))
    assert m.decoder(T).shape == (2, TINY_MODEL.latent_dim)


# ---------------------------------------------------------------- loop closures on a drifting scene


def test_loop_closures_beat_odometry_on_a_drifting_scene():
    """A 600-frame stand-in camera path (no rendering) with drifting odometry; revisits close the loop."""
    from jlaw_gtsam.data.scenes import OdometryModel, make_room, simulate_odometry
    from jlaw_gtsam.models.predictor import build_decoder, build_predictor

    room = make_room(0, 4, "per-room")  # the drifting path this test was written for
    t = np.arange(600) / 30.0
    poses = room.camera_poses(t)
    odo, _ = simulate_odometry(poses, t, OdometryModel(), np.random.default_rng(1), yaw_bias=0.006, scale_bias=0.025)
    D = 4
    torch.manual_seed(0)
    models = sp.WildModels(
        None,
        build_predictor(kind="mlp", latent_dim=D, action_dim=6, hidden=8).double(),
        sp.PoseFeatureDecoder(build_decoder(input_dim=12, latent_dim=D, hidden=8).double()),
        {"pred_rms": 0.1, "decoder_rms": 0.1, "loop_rms": 0.1},
    )
    d = sp.SceneData("s", poses, odo, sp.odometry_actions(odo), np.zeros((600, D)))
    res = sp.evaluate_window(models, d, 600, sp.EvalConfig(methods=("odometry", "pose-only")))
    assert res["info"]["loops"] > 10
    ate_odo, ate_pg = res["odometry"]["ate"], res["pose-only"]["ate"]
    assert ate_odo > 0.05  # the odometry really drifts
    assert ate_pg < 0.85 * ate_odo  # the loop closures lower the aligned error
    assert res["pose-only"]["pose_rmse"] < 0.5 * res["odometry"]["pose_rmse"]  # and halve the anchored one
    assert res["pose-only"]["rpe_trans"] <= res["odometry"]["rpe_trans"] * 1.05


def test_eval_config_is_validated_and_keys_separate_settings():
    with pytest.raises(JlawError, match="couple_sigma_source"):
        sp.EvalConfig(couple_sigma_source="test")
    with pytest.raises(JlawError, match="unknown method"):
        sp.EvalConfig(methods=("alternating", "bundle-adjustment"))
    base = sp.EvalConfig()
    assert base.key() == sp.EvalConfig().key()
    assert base.key() != sp.EvalConfig(couple_sigma_source="heldout").key()
    assert base.key() != sp.EvalConfig(rounds=3).key()
    assert base.key() != sp.EvalConfig(kernel="inside").key()
