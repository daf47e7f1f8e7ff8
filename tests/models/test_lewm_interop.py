"""LeWM checkpoints of stable-worldmodel 0.1.1, against the real package (issue 14, points 4 and 7).

The LeWM is built from swm's own classes (``stable_worldmodel.wm.lewm.LeWM``, ``.module.Predictor`` /
``Embedder`` / ``MLP``) and the HF ``ViTModel`` that stable_pretraining's ``vit_hf`` returns, and saved with
swm's ``save_pretrained`` as LeWM's training callback does; swm's ``load_pretrained`` reads our export.
Everything skips when swm is not installed.
"""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest
import torch
from swm_support import SMALL, build_lewm, save_like_training, swm_latents

from jlaw_gtsam.cli import main
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.models.lewm import export_lewm, load_lewm


@pytest.fixture(scope="module")
def swm_model(swm_lewm):
    return build_lewm(SMALL, seed=0)


@pytest.fixture()
def training_folder(swm_model, tmp_path):
    """What LeWM's training callback leaves: <home>/checkpoints/lewm/{weights_epoch_3.pt, config.json}."""
    return save_like_training(swm_model, tmp_path, epoch=3)


def pixels(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (n, SMALL["image"], SMALL["image"], 3), dtype=torch.uint8, generator=g)


def swm_predict(model, z, a):
    with torch.no_grad():
        return model.predict(z, model.action_encoder(a))


def test_load_lewm_of_a_training_folder_matches_swm(swm_model, training_folder):
    """The folder with its one weights_epoch_N.pt (as swm's resolver), frameskip from data.dataset.frameskip."""
    assert sorted(p.name for p in training_folder.iterdir()) == ["config.json", "weights_epoch_3.pt"]
    ours = load_lewm(training_folder)
    assert ours.frameskip == SMALL["frameskip"] and ours.latent_dim == SMALL["embed"]
    px = pixels()
    torch.testing.assert_close(ours.encoder(px), swm_latents(swm_model, ours.encoder.preprocess(px)), atol=1e-5, rtol=0)
    z = torch.randn(2, 3, SMALL["embed"], generator=torch.Generator().manual_seed(1))
    a = torch.randn(2, 3, 10, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        mine = ours.predictor(z, a)
    torch.testing.assert_close(mine, swm_predict(swm_model, z, a), atol=1e-5, rtol=0)


def test_an_ambiguous_folder_is_refused_naming_the_files(training_folder, capsys):
    shutil.copy(training_folder / "weights_epoch_3.pt", training_folder / "weights_epoch_4.pt")
    with pytest.raises(JlawError, match=r"weights_epoch_3\.pt, weights_epoch_4\.pt.*pass the file"):
        load_lewm(training_folder)
    assert main(["smooth", "x.h5", "-o", "y.h5", "--checkpoint", str(training_folder)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "weights_epoch_4.pt" in err
    load_lewm(training_folder / "weights_epoch_4.pt")  # naming the file works


def test_jlaw_smooth_with_a_lewm_folder_matches_load_lewm(swm_model, training_folder, tmp_path, capsys):
    """`jlaw smooth --checkpoint DIR`: the encoder targets are load_lewm's, the action z-scoring is LeWM's
    normaliser fitted on the recording (the default for a LeWM, and --action-stats auto), and the transition
    residuals are those of swm's own predictor on the same z-scored actions."""
    rec = tmp_path / "rec.h5"
    argv = ["record", "pusht", "-o", str(rec), "--episodes", "1", "--steps", "30", "--image-size", "28", "--quiet"]
    assert main(argv) == 0
    out, out_auto = tmp_path / "out.h5", tmp_path / "out_auto.h5"
    # window 6 = each phase chain (30 steps / frameskip 5) in one window: every one-step residual counted once
    argv = ["smooth", str(rec), "--checkpoint", str(training_folder), "--window", "6"]
    assert main([*argv, "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert "keeps no action statistics" in err and "warning" not in err
    assert main([*argv, "-o", str(out_auto), "--action-stats", "auto", "--quiet"]) == 0
    ours = load_lewm(training_folder)
    with Recording.open(rec) as r:
        ep = r.episode(0)
    with torch.no_grad():
        want = ours.encoder(torch.from_numpy(ep["pixels"])).double().numpy()
    with h5py.File(out) as f, h5py.File(out_auto) as g:
        np.testing.assert_allclose(f["target"][()], want, atol=1e-5)
        np.testing.assert_array_equal(f["latent"][()], g["latent"][()])
        assert np.isfinite(f["latent"][()]).all()
        assert "weights_epoch_3.pt" in str(f.attrs["checkpoint"])
        pred_sigma = json.loads(f.attrs["options"])["pred_sigma"]
    # the transition sigma of the run (RMS one-step residual) is that of swm's predictor on actions z-scored
    # per dimension over the recording (LeWM's normaliser), each frame's 5 raw actions concatenated
    a = ep["action"].astype(np.float64)
    k = SMALL["frameskip"]
    za = (a - a.mean(0)) / a.std(0)
    res = []
    for phi in range(k):
        frames = np.arange(phi, len(a), k)
        acts = np.stack([za[t : t + k].reshape(-1) for t in frames[:-1]])
        z_in = torch.from_numpy(want[frames[:-1]]).float()[:, None]
        pred = swm_predict(swm_model, z_in, torch.from_numpy(acts).float()[:, None])[:, 0].double().numpy()
        res.append(pred - want[frames[1:]])
    np.testing.assert_allclose(pred_sigma, np.sqrt(np.mean(np.concatenate(res) ** 2)), rtol=1e-5)


def test_explicit_action_stats_change_the_result(training_folder, tmp_path, capsys):
    rec = tmp_path / "rec.h5"
    argv = ["record", "pusht", "-o", str(rec), "--episodes", "1", "--steps", "20", "--image-size", "28", "--quiet"]
    assert main(argv) == 0
    base = ["smooth", str(rec), "--checkpoint", str(training_folder), "--window", "4", "--quiet"]
    assert main([*base, "-o", str(tmp_path / "a.h5"), "--action-stats", "250,250:100,100"]) == 0
    stats = tmp_path / "stats.json"
    stats.write_text(json.dumps({"action_mean": [250, 250], "action_std": [100, 100]}))
    assert main([*base, "-o", str(tmp_path / "b.h5"), "--action-stats", str(stats)]) == 0
    assert main([*base, "-o", str(tmp_path / "c.h5"), "--action-stats", "0,0:1,1"]) == 0
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "median |z|" in err  # unscaled targets of 23..490: far outside
    with h5py.File(tmp_path / "a.h5") as a, h5py.File(tmp_path / "b.h5") as b, h5py.File(tmp_path / "c.h5") as c:
        np.testing.assert_array_equal(a["latent"][()], b["latent"][()])
        assert not np.allclose(a["latent"][()], c["latent"][()])
    assert main([*base, "-o", str(tmp_path / "d.h5"), "--action-stats", "1,2,3:1,1,1"]) == 2
    assert "give 2 or 10" in capsys.readouterr().err


@pytest.mark.parametrize("names", ["auto", "5", "4"])
def test_export_lewm_loads_in_swm_with_the_same_latents(swm_lewm, training_folder, tmp_path, names):
    """export_lewm -> swm's load_pretrained(folder): the `_target_` config instantiates swm's LeWM with a
    transformers ViTModel; the latents and predictions equal ours. transformers-4 names cannot load under the
    installed transformers 5 (its ViTModel does not map them), which the export refuses to hide."""
    import transformers
    from stable_worldmodel.wm.utils import load_pretrained

    ours = load_lewm(training_folder)
    exp = export_lewm(ours, tmp_path / "export", transformers_names=names)
    major = transformers.__version__.split(".")[0]
    if names == "4" and major != "4":
        with pytest.raises(RuntimeError, match="Missing key"):
            load_pretrained(str(exp))
        return
    theirs = load_pretrained(str(exp)).eval()
    assert type(theirs).__module__ == "stable_worldmodel.wm.lewm.lewm"
    px = pixels(seed=5)
    torch.testing.assert_close(swm_latents(theirs, ours.encoder.preprocess(px)), ours.encoder(px), atol=1e-5, rtol=0)
    z = torch.randn(2, 3, SMALL["embed"], generator=torch.Generator().manual_seed(3))
    a = torch.randn(2, 3, 10, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        torch.testing.assert_close(swm_predict(theirs, z, a), ours.predictor(z, a), atol=1e-5, rtol=0)
    # and back: load_lewm reads the export (frameskip and statistics included)
    again = load_lewm(exp)
    assert again.frameskip == ours.frameskip
    torch.testing.assert_close(again.encoder(px), ours.encoder(px), atol=0, rtol=0)


def test_export_keeps_action_statistics_for_jlaw_smooth(training_folder, tmp_path):
    """A LeWM exported with statistics is smoothed with them (no auto fit) and swm still loads it."""
    ours = load_lewm(training_folder, action_mean=[250.0, 250.0] * 5, action_std=[100.0, 100.0] * 5)
    exp = export_lewm(ours, tmp_path / "export", action_convention="absolute")
    cfg = json.loads((exp / "config.json").read_text())
    assert cfg["jlaw_action_mean"][:2] == [250.0, 250.0] and cfg["jlaw_action_convention"] == "absolute"
    again = load_lewm(exp)
    z = torch.randn(2, 1, SMALL["embed"], generator=torch.Generator().manual_seed(5))
    a = 250 + 100 * torch.randn(2, 1, 10, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        torch.testing.assert_close(again.predictor(z, a), ours.predictor(z, a), atol=0, rtol=0)
