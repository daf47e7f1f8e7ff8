"""PushT Tables I and III (quick paths on the shipped sample) and the loop model's metrics (`jlaw demo`:
test_pusht_demo.py, a file of its own so that pytest-xdist runs it beside these)."""

import numpy as np
import pytest

from jlaw_gtsam.experiments import pusht_table1, pusht_table3
from jlaw_gtsam.models.loops import LoopModel, choose_threshold, fit_loop_model, precision_recall, propose_loops
from jlaw_gtsam.pipelines.pusht import prepare
from jlaw_gtsam.pipelines.stats import bootstrap_ci


@pytest.fixture(scope="module")
def data():
    return prepare(True, 0, max_test=6, max_val=4)


def test_table1_quick_rows_and_ordering(data):
    r = pusht_table1.run(True, 0, data=data)
    rows = {x["method"]: x for x in r["rows"]}
    assert list(rows) == pusht_table1.METHODS
    assert all(x["windows"] == 6 for x in r["rows"])
    ol, fg = rows["open-loop rollout"], rows["FG, no loop factor"]
    assert fg["latent_rmse"] < 0.5 * ol["latent_rmse"] and fg["endpoint_error"] < ol["endpoint_error"]
    assert rows["one-step prediction"]["latent_rmse"] < ol["latent_rmse"]
    assert "| open-loop rollout |" in pusht_table1.markdown(r)
    # the kernel ablation: the same loops in the paper's form, with c on r/sigma_obs, and the earlier form
    kernels = {x["kernel"] for x in r["rows"] if x["kernel"]}
    assert kernels == {"paper", "outside", "inside"}
    for x in r["rows"]:
        if x["kernel"] and x["windows_with_revisits"]:
            lo, hi = x["rel_reduction_ci95"]
            assert lo <= x["rel_reduction"] <= hi  # an episode-bootstrap interval around the estimate
    assert r["config"]["obs_cauchy"] == 1.0


@pytest.fixture(scope="module")
def few():
    """Fewer windows than `data`: Table III solves every validation window once per grid point of three loop
    kernels and the coupling weights (158 learned-factor solves at 3 test / 2 validation windows, ~6 CPU-min)."""
    return prepare(True, 0, max_test=3, max_val=2)


def test_table3_quick_rows(few):
    r = pusht_table3.run(True, 0, data=few)
    got = [(x["setting"], x["method"]) for x in r["rows"]]
    want = [("Masked", m) for m in pusht_table3.MASKED + pusht_table3.ABLATION]
    assert got == want + [("Outage", m) for m in pusht_table3.OUTAGE_METHODS]
    assert all(np.isfinite(x["latent_rmse"]) for x in r["rows"])
    out = {x["method"]: x["latent_rmse"] for x in r["rows"] if x["setting"] == "Outage"}
    assert out["Direct proprio predictor"] != out["No coupling"]
    lm = r["config"]["loop_model"]["test"]
    assert 0 <= lm["precision"] <= 1 and 0 <= lm["recall"] <= 1
    assert set(r["config"]["paired_differences"]) >= {
        "Paired coupling - No coupling",
        "Paired coupling - Permuted coupling control",
    }
    assert "Paired differences" in pusht_table3.markdown(r)
    sel = r["config"]["selections"]
    assert set(sel) == {"paper", "outside", "inside", "couple_weight", "calibrated_scale"}
    cs = sel["calibrated_scale"]  # chosen on validation by the outage error, no coupling (0) in the grid
    assert 0.0 in cs["grid"] and cs["val_rmse"][f"{cs['chosen']:g}"] <= cs["val_rmse"]["0"]
    assert out["Calibrated coupling"] == out["No coupling"] or cs["chosen"] > 0
    for k in ("paper", "outside", "inside"):  # every loop / landmark choice comes from a validation grid
        assert sel[k]["loops"]["best"]["loop_weight"] in sel[k]["loops"]["grid"]["loop_weight"]
    assert (
        r["config"]["paired_differences"]["Paired coupling - No coupling"]["ci95"][0]
        <= (r["config"]["paired_differences"]["Paired coupling - No coupling"]["mean"])
    )


def test_precision_recall_hand_made():
    pred = [(0, 5), (7, 2), (3, 9), (1, 8)]  # (7, 2) is (2, 7) unordered
    truth = [(0, 5), (2, 7), (4, 10)]
    r = precision_recall(pred, truth)
    assert (r["tp"], r["fp"], r["fn"]) == (2, 2, 1)
    assert r["precision"] == pytest.approx(0.5) and r["recall"] == pytest.approx(2 / 3)
    assert np.isnan(precision_recall([], truth)["precision"])


def test_loop_model_separates_near_from_far_pairs():
    rng = np.random.default_rng(0)
    zi = rng.normal(size=(400, 8))
    near = rng.random(400) < 0.3
    zj = np.where(near[:, None], zi + 0.05 * rng.normal(size=(400, 8)), rng.normal(size=(400, 8)))
    lm = fit_loop_model(zi, zj, near)
    lm.threshold = choose_threshold(lm, zi, zj, near)
    assert ((lm.prob(zi, zj) >= lm.threshold) == near).mean() > 0.95
    lm2 = LoopModel.from_dict(lm.to_dict())
    np.testing.assert_allclose(lm2.prob(zi, zj), lm.prob(zi, zj))
    # a window that comes back to its start: the model proposes (0, 9)
    z = rng.normal(size=(10, 8))
    z[9] = z[0] + 0.01
    assert (0, 9) in propose_loops(lm2, z, min_gap=4)


def test_bootstrap_ci_contains_the_mean():
    m, lo, hi = bootstrap_ci(np.random.default_rng(1).normal(0.5, 1.0, 500))
    assert lo < m < hi and lo > 0.3 and hi < 0.7


def test_loop_components_make_one_landmark_per_cluster():
    from jlaw_gtsam.core.components import components_of_pairs as loop_components

    assert loop_components([(0, 5), (5, 9), (2, 7)]) == [(0, 0), (2, 1), (5, 0), (7, 1), (9, 0)]
    assert loop_components([]) == []
