"""Action conventions (issue 14, point 5): recorded as a file attribute, kept in checkpoints, checked by
`jlaw smooth` (warnings on stderr, also with --quiet) and converted exactly with --convert-actions."""

import json

import h5py
import numpy as np
import pytest

from jlaw_gtsam.cli import main
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.actions import (
    ABSOLUTE,
    RELATIVE,
    UNKNOWN,
    convert_actions,
    fit_action_stats,
    infer_convention,
    model_convention,
    parse_action_stats,
    recording_convention,
    stats_warnings,
)
from jlaw_gtsam.data.recording import Recording, write_recording
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT, load_model


def record(path, *extra, episodes=2, steps=40):
    argv = ["record", "pusht", "-o", str(path), "--episodes", str(episodes), "--steps", str(steps)]
    assert main([*argv, "--image-size", "64", "--quiet", *extra]) == 0
    return path


@pytest.fixture(scope="module")
def pair(tmp_path_factory):
    """The same episodes (same seed, same policy) recorded with absolute and with relative actions."""
    d = tmp_path_factory.mktemp("actions")
    return record(d / "abs.h5"), record(d / "rel.h5", "--relative-actions")


def warnings_of(err):
    return [line for line in err.splitlines() if line.startswith("warning:")]


def test_record_stores_the_convention_and_relative_actions_invert_exactly(pair):
    absolute, relative = pair
    with h5py.File(absolute) as a, h5py.File(relative) as r:
        assert a.attrs["action_convention"] == "absolute" and "action_scale" not in a.attrs
        assert r.attrs["action_convention"] == "relative" and float(r.attrs["action_scale"]) == 100.0
        np.testing.assert_array_equal(a["pixels"][()], r["pixels"][()])  # the same physics either way
        np.testing.assert_array_equal(a["state"][()], r["state"][()])
        rel, agent, target = r["action"][()], r["state"][:, :2], a["action"][()]
    assert np.abs(rel).max() < 1 < np.abs(target).min()
    np.testing.assert_allclose(agent + 100 * rel, target, atol=1e-3)  # swm's PushT: target = agent + 100 a
    np.testing.assert_allclose(convert_actions(target, agent, RELATIVE, 100), rel, atol=1e-6)
    with Recording.open(absolute) as ra, Recording.open(relative) as rr:
        assert recording_convention(ra).name == ABSOLUTE and recording_convention(rr).name == RELATIVE
        assert "attribute" in recording_convention(rr).source


def test_inference_from_values_and_from_statistics():
    rng = np.random.default_rng(0)
    assert infer_convention(rng.uniform(-1, 1, (50, 2))).name == RELATIVE
    assert infer_convention(rng.uniform(20, 490, (50, 2))).name == ABSOLUTE
    assert infer_convention(rng.uniform(-5, 5, (50, 2))).name == UNKNOWN
    assert infer_convention(np.full((3, 2), np.nan)).name == UNKNOWN
    shipped = load_model(DEFAULT_CHECKPOINT)  # `jlaw train` wrote the convention into its meta
    assert shipped.action_convention.name == ABSOLUTE and "meta" in shipped.action_convention.source
    # a checkpoint trained before conventions were recorded: judged from the same statistics
    judged = model_convention({}, shipped.action_mean, shipped.action_std)
    assert judged.name == ABSOLUTE and "statistics" in judged.source
    assert model_convention({}, [0.0] * 4, [0.2] * 4).name == RELATIVE
    assert model_convention({"action_convention": "relative", "action_scale": 50}, None, None).scale == 50
    with pytest.raises(JlawError, match="action_convention is 'sideways'"):
        model_convention({"action_convention": "sideways"}, None, None)


def test_a_substep_checkpoint_has_the_statistics_of_its_raw_step_once_per_raw_action():
    """A raw-step predictor composed over the model step (`jlaw train pusht --predictor-substeps`) keeps the
    raw action's statistics on its step; the model must see them for each of the step's raw actions, or the
    convention checks go blind (they did: 'unknown', and no warning about relative actions)."""
    model = load_model(DEFAULT_CHECKPOINT)  # the shipped checkpoint is a substep one
    step = load_checkpoint(DEFAULT_CHECKPOINT).predictor.step.config()
    assert model.action_mean.shape == model.action_std.shape == (model.action_dim,) == (10,)
    np.testing.assert_allclose(model.action_mean, np.tile(step["action_mean"], 5))
    np.testing.assert_allclose(model.action_std, np.tile(step["action_std"], 5))
    assert model.action_convention.name == ABSOLUTE
    judged = model_convention({}, model.action_mean, model.action_std)
    assert judged.name == ABSOLUTE and "statistics" in judged.source


def test_explicit_action_statistics_reach_every_raw_step_of_a_substep_checkpoint():
    """`load_model(..., action_stats=)` (jlaw smooth --action-stats) on a substep checkpoint: the model step's
    statistics (one raw action's, tiled) become the raw step's, and P(z, a) standardises each raw action with
    them (checked against the step run by hand on (a - mean) / std); statistics that differ between the raw
    actions of a step cannot be honoured by one step and are refused."""
    import torch

    from jlaw_gtsam.models.predictor import SubstepPredictor

    ck = load_checkpoint(DEFAULT_CHECKPOINT)
    assert isinstance(ck.predictor, SubstepPredictor)
    k, A = ck.predictor.substeps, ck.predictor.raw_action_dim
    raw_mean, raw_std = np.array([200.0, 310.0][:A]), np.array([90.0, 70.0][:A])
    model = load_model(DEFAULT_CHECKPOINT, (np.tile(raw_mean, k), np.tile(raw_std, k)))
    np.testing.assert_allclose(model.action_mean, np.tile(raw_mean, k))
    np.testing.assert_allclose(model.action_std, np.tile(raw_std, k))
    step = ck.predictor.step.to(torch.float64)
    step.set_action_stats(np.zeros(A), np.ones(A))  # the step alone, with standardisation done by hand
    gen = torch.Generator().manual_seed(0)
    z = torch.randn(3, model.latent_dim, generator=gen, dtype=torch.float64)
    a = 250.0 + 80.0 * torch.randn(3, k * A, generator=gen, dtype=torch.float64)
    want = z
    for i in range(k):
        ai = a[:, i * A : (i + 1) * A]
        want = step(want, (ai - torch.as_tensor(raw_mean)) / torch.as_tensor(raw_std))
    with torch.no_grad():
        torch.testing.assert_close(model.predictor(z, a), want)
    uneven = np.r_[raw_mean, raw_mean + 1.0, np.tile(raw_mean, k - 2)]
    with pytest.raises(JlawError, match="must repeat one raw action"):
        load_model(DEFAULT_CHECKPOINT, (uneven, np.tile(raw_std, k)))
    with pytest.raises(JlawError, match=f"takes {A} .one raw action. or {k * A}"):
        ck.predictor.set_action_stats(np.zeros(A + 1), np.ones(A + 1))
    shipped = load_checkpoint(DEFAULT_CHECKPOINT).predictor.step.config()["action_mean"]
    np.testing.assert_allclose(load_model(DEFAULT_CHECKPOINT).action_mean, np.tile(shipped, k))  # not overwritten


def test_the_spread_test_catches_what_a_mean_test_misses(pair):
    """Relative actions under the shipped checkpoint's statistics: z is about -2.4 (under a median |z| > 3
    rule), but its spread is about 0.002 instead of 1."""
    m = load_model(DEFAULT_CHECKPOINT)
    with Recording.open(pair[1]) as r:
        rel = r.column("action")
    with Recording.open(pair[0]) as r:
        absolute = r.column("action")
    z = (rel - m.action_mean[:2]) / m.action_std[:2]
    assert np.median(np.abs(z)) < 3 and z.std(axis=0).max() < 0.1
    assert "spread" in stats_warnings(rel, m.action_mean, m.action_std)
    assert stats_warnings(absolute, m.action_mean, m.action_std) is None
    assert "median |z|" in stats_warnings(absolute * 50, m.action_mean, m.action_std)


def test_smooth_warns_about_relative_actions_also_when_quiet(pair, tmp_path, capsys):
    absolute, relative = pair
    assert main(["smooth", str(absolute), "-o", str(tmp_path / "a.h5"), "--quiet"]) == 0
    assert capsys.readouterr().err == ""  # the shipped checkpoint and a jlaw recording: nothing to say
    assert main(["smooth", str(relative), "-o", str(tmp_path / "r.h5"), "--quiet"]) == 0
    lines = warnings_of(capsys.readouterr().err)
    assert len(lines) == 2
    assert "relative actions" in lines[0] and "absolute" in lines[0] and "--convert-actions" in lines[0]
    assert "spread" in lines[1]


def test_convert_actions_reproduces_the_absolute_recording(pair, tmp_path, capsys):
    absolute, relative = pair
    assert main(["smooth", str(absolute), "-o", str(tmp_path / "a.h5"), "--quiet"]) == 0
    assert main(["smooth", str(relative), "-o", str(tmp_path / "c.h5"), "--quiet", "--convert-actions"]) == 0
    assert main(["smooth", str(relative), "-o", str(tmp_path / "r.h5"), "--quiet"]) == 0
    assert len(warnings_of(capsys.readouterr().err)) == 2  # only the unconverted run warns
    with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "c.h5") as c, h5py.File(tmp_path / "r.h5") as r:
        np.testing.assert_allclose(c["latent"][()], a["latent"][()], atol=1e-5)
        assert np.abs(r["latent"][()] - a["latent"][()]).max() > 1e-3  # unconverted actions do change the result


def test_conversion_needs_the_agent_xy_and_known_conventions(tmp_path, capsys):
    rng = np.random.default_rng(1)
    ep = {"pixels": rng.integers(0, 256, (20, 32, 32, 3), dtype=np.uint8), "action": rng.uniform(-1, 1, (20, 2))}
    write_recording(tmp_path / "no_state.h5", [ep])
    assert main(["smooth", str(tmp_path / "no_state.h5"), "-o", str(tmp_path / "o.h5"), "--convert-actions"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "no state or proprio column" in err
    write_recording(tmp_path / "odd.h5", [{**ep, "action": rng.uniform(-5, 5, (20, 2))}])
    assert main(["smooth", str(tmp_path / "odd.h5"), "-o", str(tmp_path / "o.h5"), "--convert-actions"]) == 2
    assert "unknown convention" in capsys.readouterr().err


def test_a_contradicting_attribute_is_reported(tmp_path, capsys):
    rng = np.random.default_rng(2)
    ep = {"pixels": rng.integers(0, 256, (20, 32, 32, 3), dtype=np.uint8), "action": rng.uniform(-1, 1, (20, 2))}
    write_recording(tmp_path / "liar.h5", [ep], attrs={"action_convention": "absolute"})
    assert main(["smooth", str(tmp_path / "liar.h5"), "-o", str(tmp_path / "o.h5"), "--quiet", "--window", "4"]) == 0
    lines = warnings_of(capsys.readouterr().err)
    assert any("says action_convention = absolute but its actions look relative" in line for line in lines)


def test_train_stores_the_convention_and_smooth_sees_the_mismatch(pair, tmp_path, capsys):
    absolute, _ = pair
    rel3 = record(tmp_path / "rel3.h5", "--relative-actions", episodes=3, steps=30)
    ck = tmp_path / "ck"
    argv = ["train", "pusht", str(rel3), "-o", str(ck), "--steps", "2", "--decoder-steps", "2", "--batch-size", "4"]
    assert main([*argv, "--quiet"]) == 0
    meta = json.loads((ck / "config.json").read_text())["meta"]
    assert meta["action_convention"] == "relative" and meta["action_scale"] == 100.0
    capsys.readouterr()
    out = tmp_path / "o.h5"
    assert main(["smooth", str(absolute), "-o", str(out), "--checkpoint", str(ck), "--quiet", "--window", "4"]) == 0
    lines = warnings_of(capsys.readouterr().err)
    assert "absolute target actions" in lines[0] and "trained on relative actions" in lines[0]
    assert "median |z|" in lines[1]
    argv = ["smooth", str(absolute), "-o", str(tmp_path / "c.h5"), "--checkpoint", str(ck), "--quiet", "--window", "4"]
    assert main([*argv, "--convert-actions"]) == 0
    assert warnings_of(capsys.readouterr().err) == []


def test_action_stats_parsing(tmp_path):
    assert parse_action_stats("auto") == "auto"
    m, s = parse_action_stats("1,2:3,4")
    assert m.tolist() == [1, 2] and s.tolist() == [3, 4]
    f = tmp_path / "s.json"
    f.write_text(json.dumps({"mean": [1, 2], "std": [3, 4]}))
    assert parse_action_stats(str(f))[1].tolist() == [3, 4]
    for bad, msg in (("1,2:3", "2 means but 1"), ("1,2:0,1", "positive"), ("x", "auto, FILE.json"),
                     (str(tmp_path / "none.json"), "no file")):  # fmt: skip
        with pytest.raises(JlawError, match=msg):
            parse_action_stats(bad)
    a = np.array([[0.0, 10.0], [2.0, 10.0], [np.nan, np.nan]])
    mean, std = fit_action_stats(a, 3)
    assert mean.tolist() == [1, 10] * 3 and std.tolist() == [1, 1e-8] * 3  # ddof 0; a constant dim clamped


def test_recordings_agree_on_a_convention_whatever_it_was_read_from():
    from jlaw_gtsam.data.actions import ActionConvention, common_convention

    stated = ActionConvention(ABSOLUTE, None, "from the file attribute action_convention")
    inferred = infer_convention(np.random.default_rng(1).uniform(20, 490, (50, 2)))
    assert inferred.source != stated.source
    assert common_convention([stated, inferred]).name == ABSOLUTE  # older files have no attribute: same convention
    with pytest.raises(JlawError, match="different action conventions"):
        common_convention([stated, ActionConvention(RELATIVE, 100.0)])
    with pytest.raises(JlawError, match="different action conventions"):
        common_convention([ActionConvention(RELATIVE, 100.0), ActionConvention(RELATIVE, 50.0)])
    with pytest.raises(JlawError, match="no recordings"):
        common_convention([])
