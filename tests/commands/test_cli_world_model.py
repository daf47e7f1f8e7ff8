"""`jlaw record pusht --policy`, `jlaw train pusht --plot` (the keypoint recipe) and `jlaw eval-model`, tiny."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from clitools import CKPT as PKG_CKPT
from clitools import cli, cut_sample, one_line_error

from jlaw_gtsam.data.recording import Recording, write_recording
from jlaw_gtsam.models.checkpoint import load_checkpoint, state_digest

TINY = ["--steps", "3", "--decoder-steps", "2", "--batch-size", "4", "--latent-dim", "20", "--image-size", "32"]


@pytest.fixture(scope="module")
def rec(tmp_path_factory):
    """4 episodes of 26-34 steps from two families (real physics, 96 px)."""
    path = tmp_path_factory.mktemp("wm") / "mix.h5"
    rc, _, err = cli(
        ["record", "pusht", "-o", path, "--policy", "contact:0.5,jab:0.5", "--episodes", "4", "--lengths", "26:34"]
        + ["--seed", "3", "--quiet"]
    )
    assert rc == 0, err
    return path


def test_record_with_a_policy_mixture(rec):
    with Recording.open(rec) as r:
        assert r.num_episodes == 4 and all(26 <= n <= 34 for n in r.ep_len)
        assert set(r.attrs["episode_family"].split(",")) <= {"contact", "jab"}
        assert r.attrs["policy"].startswith("mixture contact:0.5,jab:0.5")


def test_record_refuses_bad_policy_options(tmp_path):
    rc, _, err = cli(["record", "pusht", "-o", tmp_path / "a.h5", "--policy", "push:1"])
    one_line_error(rc, err, "unknown family 'push'", command="record")
    rc, _, err = cli(["record", "pusht", "-o", tmp_path / "a.h5", "--lengths", "5:9"])
    one_line_error(rc, err, "need --policy", command="record")
    rc, _, err = cli(["record", "pusht", "-o", tmp_path / "a.h5", "--policy", "goal", "--lengths", "9:5"])
    one_line_error(rc, err, "--lengths", command="record")
    rc, _, err = cli(["record", "pusht", "-o", tmp_path / "a.h5", "--policy", "goal", "--shard", "2/2"])
    one_line_error(rc, err, "--shard", command="record")
    assert not (tmp_path / "a.h5").exists()


def test_train_keypoint_recipe_with_plot_then_eval_model(rec, tmp_path):
    ck, png, out = tmp_path / "ck", tmp_path / "curves.png", tmp_path / "m.json"
    rc, stdout, err = cli(["train", "pusht", rec, "-o", ck, "--val", rec, "--plot", png, "--quiet", *TINY])
    assert rc == 0, err
    assert "wrote" in stdout and "one-step / identity" in stdout and png.stat().st_size > 1000
    c = load_checkpoint(ck)
    assert c.config["frameskip"] == 5 and c.meta["steps"] == 3 and c.meta["args"]["segments"] == 4
    assert type(c.encoder).__name__ == "KeypointEncoder" and c.encoder.image_size == 32
    assert c.meta["action_convention"] == "absolute"
    rc, stdout, err = cli(["eval-model", rec, "--checkpoint", ck, "--json", out, "--quiet"])
    assert rc == 0, err
    assert "one-step / identity" in stdout and "probe R2 block xy" in stdout and "mix.h5" in stdout
    res = json.loads(out.read_text())
    assert len(res) == 1 and res[0]["frameskip"] == 5 and res[0]["episodes"] == 4 and "decoder_r2" in res[0]
    # the same recording twice: two columns
    rc, stdout, err = cli(["eval-model", rec, rec, "--checkpoint", ck, "--quiet"])
    assert rc == 0 and stdout.splitlines()[1].count("mix.h5") == 2


def test_train_with_substeps_ships_a_raw_step_predictor_composed_over_the_model_step(rec, tmp_path):
    """--predictor-substeps: phase 1b replaces the phase-1 predictor by a fresh raw-step one (one raw action wide,
    width --substep-hidden) trained on frames one raw step apart, its horizon in raw steps (default 2 x --rollout x
    --frameskip, 40: longer than this recording's episodes, which is a named error), and the checkpoint's P(z, a)
    still takes a model step's 5 raw actions."""
    from jlaw_gtsam.models import load_world_model
    from jlaw_gtsam.models.predictor import SubstepPredictor

    ck = tmp_path / "sub"
    args = ["train", "pusht", rec, "-o", ck, "--quiet", *TINY, "--predictor-minutes", "0.02"]
    sub = [*args, "--predictor-substeps", "--substep-hidden", "16", "--predictor-starts", "first"]
    rc, _, err = cli(sub)
    one_line_error(rc, err, "segment of 41 frames", "the longest has 33", "= 40 (--predictor-rollout)", command="train")
    rc, _, err = cli([*sub, "--predictor-rollout", "20"])
    assert rc == 0, err
    wm = load_world_model(ck)
    pred = wm.transition()
    assert isinstance(wm.predictor, SubstepPredictor) and wm.predictor.substeps == wm.frameskip == 5
    assert wm.predictor.step.action_dim == 2 and wm.predictor.step.config()["hidden"] == 16
    meta = load_checkpoint(ck).meta
    assert (meta["phase1b"]["rollout"], meta["phase1b"]["seg_len"], meta["phase1b"]["substeps"]) == (20, 21, 5)
    assert meta["args"]["predictor_substeps"] is True and meta["args"]["substep_hidden"] == 16
    with Recording.open(rec) as r:
        z = torch.as_tensor(wm.encode(r.column("pixels")[:3]), dtype=torch.float32)
        a = torch.as_tensor(r.column("action")[:5].reshape(1, -1), dtype=torch.float32).expand(3, -1)
    with torch.no_grad():  # the composition by hand: the step over the five raw actions in order
        hand = z
        for i in range(5):
            hand = wm.predictor.step(hand, a[:, 2 * i : 2 * i + 2])
        assert torch.allclose(pred(z, a), hand, atol=1e-6)
    # a step budget for phase 1b instead of CPU minutes: exactly that many steps, whatever the machine's load
    stepped = ["train", "pusht", rec, "-o", tmp_path / "stepped", "--quiet", *TINY, "--predictor-rollout", "20"]
    stepped += ["--predictor-steps", "7"]
    rc, _, err = cli([*stepped, "--substep-hidden", "16", "--device", "cpu"])
    assert rc == 0, err
    meta = load_checkpoint(tmp_path / "stepped").meta
    assert meta["phase1b"]["steps"] == meta["args"]["predictor_steps"] == 7 and meta["phase1b"]["curve"]
    assert meta["args"]["predictor_minutes"] == 0.0 and meta["args"]["predictor_substeps"] is True
    assert meta["args"]["device"] == meta["phase1b"]["device"] == "cpu"
    rc, _, err = cli([*stepped, "--predictor-minutes", "0.02"])
    one_line_error(rc, err, "give --predictor-minutes or --predictor-steps, not both", command="train")
    rc, _, err = cli([*stepped[:-1], "0"])
    one_line_error(rc, err, "--predictor-steps must be at least 1", command="train")
    if not torch.cuda.is_available():
        rc, _, err = cli([*stepped, "--device", "cuda"])
        one_line_error(rc, err, "torch sees no CUDA device", command="train")


def test_predictor_data_trains_phase_1b_on_more_frames_than_phase_1(rec, tmp_path):
    """--predictor-data: every frame of these recordings joins phase 1b (after the training recordings' own,
    encoded by the frozen encoder one recording at a time), none joins phase 1; the meta counts both."""
    from jlaw_gtsam.models.encoder import constant_features, encode
    from jlaw_gtsam.pipelines.pusht_train import _encode_recording

    more = tmp_path / "more.h5"
    rc, _, err = cli(["record", "pusht", "-o", more, "--policy", "strike", "--episodes", "2", "--lengths", "26:30"]
                     + ["--seed", "4", "--quiet"])  # fmt: skip
    assert rc == 0, err
    with Recording.open(more) as r:
        n_more, pixels = r.num_steps, r.column("pixels")
    args = ["train", "pusht", rec, "-o", tmp_path / "ck", "--quiet", *TINY, "--mass-maps", "2", "--mass-keep", "1"]
    args += ["--predictor-rollout", "20"]  # the default 40 is longer than these episodes
    args += ["--predictor-steps", "4", "--substep-hidden", "16"]
    rc, _, err = cli([*args, "--predictor-data", more])
    assert rc == 0, err
    ck = load_checkpoint(tmp_path / "ck")
    meta = ck.meta
    assert meta["phase1b"]["train_frames"] == meta["train_frames"] + n_more and meta["phase1b"]["steps"] == 4
    assert meta["phase1b"]["predictor_recordings"] == ["more"] and meta["predictor_recordings"] == ["more.h5"]
    # the predictor-only frames are encoded as the encoder encodes them itself (mass features computed on the way)
    enc = ck["encoder"]
    direct = encode(enc, pixels).astype(np.float32)
    z_more, feature_cpu = _encode_recording(enc, more)
    assert np.allclose(z_more, direct, atol=1e-5) and feature_cpu > 0
    assert meta["phase1b"]["extra_feature_cpu_seconds"] > 0 and meta["phase1b"]["encode_cpu_seconds"] > 0
    assert np.allclose(encode(enc, pixels, features=constant_features(enc, pixels)), direct, atol=1e-5)
    rc, _, err = cli([*args[:3], *args[5:], "-o", tmp_path / "k2", "--predictor-data", rec])
    one_line_error(rc, err, "is given twice", command="train")
    rc, _, err = cli([*args[:-4], "-o", tmp_path / "k3", "--predictor-minutes", "0", "--predictor-data", more])
    one_line_error(rc, err, "predictor_data trains phase 1b", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--predictor-substeps", *TINY])
    one_line_error(rc, err, "predictor_substeps is a phase-1b predictor", command="train")
    rc, _, err = cli([*args[:4], tmp_path / "k", *args[5:], "--predictor-substeps", "--substep-hidden", "0"])
    one_line_error(rc, err, "substep_hidden must be an integer >= 1", command="train")


def test_encode_threads_run_the_passes_that_train_nothing_and_change_no_weight(rec, tmp_path, monkeypatch):
    """--encode-threads 2: the mass-map features and every encoding (phase 1b's, phase 2's targets) run on 2
    torch threads, phases 1 and 1b train on --threads 1, and the checkpoint is the one --threads 1 alone writes."""
    import jlaw_gtsam.pipelines.pusht_train as pt

    train = tmp_path / "train.h5"  # a copy: a --predictor-data recording may not also be a training one
    train.write_bytes(rec.read_bytes())
    args = ["train", "pusht", train, "--quiet", *TINY, "--mass-maps", "2", "--mass-keep", "1", "--seed", "5"]
    args += ["--predictor-rollout", "20", "--predictor-steps", "3", "--substep-hidden", "16", "--predictor-data", rec]
    rc, _, err = cli([*args, "-o", tmp_path / "one"])
    assert rc == 0, err
    seen: list[tuple[str, int]] = []
    for name in ("encode", "constant_features", "train_world_model", "fit_predictor", "train_decoder"):

        def spy(*a, _orig=getattr(pt, name), _name=name, **k):
            seen.append((_name, torch.get_num_threads()))
            return _orig(*a, **k)

        monkeypatch.setattr(pt, name, spy)
    before = torch.get_num_threads()
    rc, _, err = cli([*args, "-o", tmp_path / "two", "--encode-threads", "2"])
    assert rc == 0, err
    assert torch.get_num_threads() == before
    assert {n for n, t in seen if t == 2} == {"encode", "constant_features"}
    assert {n for n, t in seen if t == 1} == {"train_world_model", "fit_predictor", "train_decoder"}
    one, two = load_checkpoint(tmp_path / "one"), load_checkpoint(tmp_path / "two")
    for part in ("encoder", "predictor", "decoder"):
        a, b = one[part].state_dict(), two[part].state_dict()
        assert a.keys() == b.keys() and all(torch.allclose(a[k], b[k], atol=1e-6) for k in a), part
    rc, _, err = cli([*args, "-o", tmp_path / "bad", "--encode-threads", "0"])
    one_line_error(rc, err, "--encode-threads must be at least 1", command="train")


def test_train_with_mass_maps_writes_an_encoder_that_loads_with_them(rec, tmp_path):
    from jlaw_gtsam.models import load_world_model

    ck = tmp_path / "ck"
    merged_by_default = ["train", "pusht", rec, "-o", ck, "--mass-maps", "3", "--mass-keep", "2", "--quiet", *TINY]
    rc, _, err = cli([*merged_by_default, "--latent-dim", "8"])
    one_line_error(rc, err, "--latent-dim 8 is too small for 2 mass maps", "at least 20", command="train")
    args = [*merged_by_default, "--no-mass-merge"]
    rc, _, err = cli([*args, "--latent-dim", "24"])
    assert rc == 0, err
    wm = load_world_model(ck)
    cfg = wm.encoder.config()
    assert cfg["mass_maps"] == 3 and cfg["mass_keep"] == 2 and wm.encoder.parts[-1] == (6, 24)
    with Recording.open(rec) as r:
        z = wm.encode(r.column("pixels")[:5])
    assert z.shape == (5, 24) and np.isfinite(z).all()
    assert "mass_merge" not in cfg and "members" not in wm.encoder.mass.state_dict()
    # with phase 1b refining the phase-1 predictor: the predictor alone on the frozen encoder's latents (5-step
    # rollouts on 6-frame segments, 25 raw steps, while phase 1 rolls out 4), recorded in the meta
    phase_1b = ["--predictor-minutes", "0.02", "--predictor-rollout", "5", "--predictor-long-weight", "0.5"]
    phase_1b += ["--predictor-starts", "first", "--no-predictor-substeps"]
    rc, _, err = cli([*merged_by_default, "--latent-dim", "24", *phase_1b, "-o", tmp_path / "merged"])
    assert rc == 0, err
    meta = load_checkpoint(tmp_path / "merged").meta
    assert meta["phase1b"]["steps"] > 0 and meta["phase1b"]["encode_cpu_seconds"] > 0
    assert (meta["phase1b"]["rollout"], meta["phase1b"]["seg_len"], meta["args"]["predictor_rollout"]) == (5, 6, 5)
    assert meta["phase1b"]["long_weight"] == meta["args"]["predictor_long_weight"] == 0.5
    assert meta["phase1b"]["starts"] == meta["args"]["predictor_starts"] == "first"
    assert meta["args"]["predictor_minutes"] == 0.02 and meta["feature_cache_seconds"] > 0
    assert meta["args"]["predictor_substeps"] is False and meta["phase1b"]["substeps"] is None
    merged = load_world_model(tmp_path / "merged")
    assert merged.predictor.kind == "resmlp"
    assert merged.encoder.config()["mass_merge"] is True and merged.encoder.mass.merge
    assert merged.encoder.mass.members.shape == (2, 3) and float(merged.encoder.mass.members.sum()) >= 2
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--mass-maps", "-1", *TINY])
    one_line_error(rc, err, "--mass-maps must be at least 0", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--predictor-minutes", "-1", *TINY])
    one_line_error(rc, err, "predictor_minutes must be a finite number >= 0", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--predictor-rollout", "0", *TINY])
    one_line_error(rc, err, "--predictor-rollout must be at least 1", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--predictor-long-weight", "-1", *TINY])
    one_line_error(rc, err, "--predictor-long-weight must be a non-negative number", command="train")
    long_1b = ["--predictor-minutes", "0.02", "--predictor-rollout", "9", "--no-predictor-substeps"]  # 45 raw steps
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", *long_1b, "--quiet", *TINY])
    one_line_error(rc, err, "no episode is long enough for a segment of 10 frames", command="train")
    assert not (tmp_path / "k").exists()  # refused before phase 1


def test_train_cnn_recipe_stays_reachable_and_refuses_keypoint_options(rec, tmp_path):
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "ck", "--encoder", "cnn", "--plot", tmp_path / "p.png"])
    one_line_error(rc, err, "--plot", "only for --encoder keypoint", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "ck", "--encoder", "cnn", "--mass-maps", "2"])
    one_line_error(rc, err, "--mass-maps", "only for --encoder keypoint", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "ck", "--encoder", "cnn", "--no-mass-merge"])
    one_line_error(rc, err, "--mass-merge", "only for --encoder keypoint", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "ck", "--encoder", "cnn", "--predictor-minutes", "1"])
    one_line_error(rc, err, "--predictor-minutes", "only for --encoder keypoint", command="train")
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "ck", "--encoder", "cnn", "--quiet", *TINY])
    assert rc == 0, err
    assert type(load_checkpoint(tmp_path / "ck").encoder).__name__ == "CNNEncoder"
    rc, _, err = cli(["train", "pusht", rec, "-o", tmp_path / "k", "--minutes", "1", "--steps", "2"])
    one_line_error(rc, err, "--minutes or --steps", command="train")


def test_eval_model_on_the_shipped_checkpoint_by_default(rec):
    rc, stdout, err = cli(["eval-model", rec, "--quiet"])
    assert rc == 0, err
    assert "pusht_ckpt (frameskip 5)" in stdout and "<= 0.1" in stdout


def test_eval_model_errors_are_one_line(tmp_path, rec):
    rc, _, err = cli(["eval-model", tmp_path / "none.h5"])
    one_line_error(rc, err, "no recording", command="eval-model")
    rc, _, err = cli(["eval-model", rec, "--checkpoint", tmp_path / "nock"])
    one_line_error(rc, err, "no checkpoint directory", command="eval-model")
    rng = np.random.default_rng(0)
    pix = rng.integers(0, 256, (30, 96, 96, 3), dtype=np.uint8)
    no_state = write_recording(tmp_path / "ns.h5", [{"pixels": pix, "action": rng.uniform(0, 512, (30, 2))}] * 2)
    rc, _, err = cli(["eval-model", no_state])
    one_line_error(rc, err, "state", command="eval-model")
    state = rng.uniform(0, 512, (30, 7))
    bad = {"pixels": pix, "action": rng.uniform(0, 512, (30, 3)), "state": state}
    rc, _, err = cli(["eval-model", write_recording(tmp_path / "a3.h5", [bad] * 2)])
    one_line_error(rc, err, "actions have 3 dims", command="eval-model")
    short = cut_sample(tmp_path / "short.h5", [0, 1], 4)
    rc, _, err = cli(["eval-model", short])
    one_line_error(rc, err, "too short", command="eval-model")


def test_train_defaults_are_the_recipe_that_made_the_shipped_checkpoint():
    """`jlaw train pusht` with no options, `RecipeConfig()` / `KEYPOINT_ENCODER` and the meta of the shipped
    checkpoint must name one recipe: a default changed in one place only fails here."""
    from dataclasses import asdict, replace

    from jlaw_gtsam.cli import build_parser
    from jlaw_gtsam.commands.train import KEYPOINT_DEFAULTS, _recipe_config
    from jlaw_gtsam.pipelines.pusht_train import KEYPOINT_ENCODER
    from jlaw_gtsam.training.jepa import resolve_device
    from jlaw_gtsam.training.recipe import RecipeConfig

    args = build_parser().parse_args(["train", "pusht", "r.h5", "-o", "ck"])
    assert {name: getattr(args, name) for name in KEYPOINT_DEFAULTS} == KEYPOINT_DEFAULTS  # what cnn refuses
    cli_cfg = _recipe_config(args)
    lib_cfg = RecipeConfig().validate()
    # the one setting that depends on the machine: the CLI's --device auto is cuda where torch sees one, the
    # library's default the CPU the shipped checkpoint was trained on
    assert cli_cfg.device == str(resolve_device("auto")) and lib_cfg.device == "cpu"
    assert asdict(replace(cli_cfg, device="cpu")) == asdict(lib_cfg)
    assert lib_cfg.minutes == 10.0 and lib_cfg.predictor_minutes == 49.5  # phase 1b: 4.95 x the phase-1 budget
    assert lib_cfg.predictor_substeps is True  # phase 1b runs: a raw-step predictor...
    assert lib_cfg.predictor_rollout == 2 * lib_cfg.rollout * lib_cfg.frameskip == 40  # ...over twice phase 1's span
    assert RecipeConfig(minutes=2.0).validate().predictor_minutes == pytest.approx(9.9)
    stepped = RecipeConfig(minutes=None, steps=5).validate()  # a step budget: no phase 1b, so no substeps
    assert (stepped.predictor_minutes, stepped.predictor_substeps, stepped.predictor_rollout) == (0.0, False, 4)
    refined = RecipeConfig(predictor_substeps=False).validate()  # phase 1b on the phase-1 predictor itself
    assert (refined.predictor_minutes, refined.predictor_rollout) == (49.5, 4)
    cli_enc = {k: getattr(args, k) for k in ("mass_maps", "mass_keep", "mass_head", "mass_clip", "mass_merge")}
    assert cli_enc == {k: KEYPOINT_ENCODER[k] for k in cli_enc}
    assert args.latent_dim == KEYPOINT_ENCODER["latent_dim"]
    ck = load_checkpoint(PKG_CKPT)
    meta = ck.meta
    # The shipped run: phase 1 by `jlaw train pusht ... --seed 1 --predictor-minutes 0`, then phase 1b by
    # experiments/world_model_refit_predictor.py on its frozen encoder (the `refit` record; docs/pusht.md).
    # Phase 1's settings are in `args`, phase 1b's in `refit`, under the refit script's names.
    shipped, refit = meta["args"], meta["refit"]
    phase_1b = {
        "predictor_minutes": refit["minutes"],
        "predictor_lr": refit["lr"],
        "predictor_segments": refit["batch"],
        "predictor_rollout": refit["rollout"],
        "predictor_long_weight": refit["long_weight"],
        "predictor_starts": refit["starts"],
        "predictor_substeps": refit["substeps"],
        "substep_hidden": refit["hidden"],
        "substep_depth": refit["depth"],
        "substep_dropout": refit["dropout"],
        "wd_pred": refit["wd"],
        "predictor_precision": refit["precision"],
    }
    assert refit["fresh"] and refit["zero_init"] and refit["first_start"]  # what `raw_step_predictor` builds
    assert (refit["pushforward"], refit["input_noise"], refit["steps"] > 0) == (0, 0.0, True)  # no extra terms
    assert refit["encoder_digest"] == state_digest(ck["encoder"])  # its encoder is phase 1's
    resolved = asdict(lib_cfg)
    for name, value in resolved.items():
        if name in ("log_every", "stop_if_no_gain", "seed", "predictor_steps"):
            continue
        was = phase_1b[name] if name in phase_1b else shipped[name]
        assert was == value, (name, was, value)
    assert shipped["predictor_minutes"] == 0.0  # phase 1b did not run inside phase 1's process
    assert {k: shipped["encoder"][k] for k in KEYPOINT_ENCODER} == KEYPOINT_ENCODER
    assert shipped["seed"] == 1 and refit["seed"] == 1  # `--seed 1` for both (docs/pusht.md)
