"""`jlaw smooth`: layout, agreement with a direct solve, atomic output and resume, read-only input, errors."""

import hashlib

import h5py
import numpy as np
import pytest

from jlaw_gtsam.cli import main
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.windows import covering_windows as plan_windows
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT, SAMPLE_RECORDING, load_model
from jlaw_gtsam.pipelines.smooth import SmoothOptions, smooth_recording

OPTS = dict(window=16, mask="random:0.3")


def sha(path):
    return hashlib.sha256(open(path, "rb").read()).hexdigest()


STEPS = 100  # a short copy of the shipped sample keeps the tests fast


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    """The first 100 steps of the shipped sample's episodes 0 and 1, as a recording."""
    from jlaw_gtsam.data.recording import Recording, write_recording

    with Recording.open(SAMPLE_RECORDING) as rec:
        eps = [{k: v[:STEPS] for k, v in rec.episode(e).items()} for e in (0, 1)]
    return write_recording(tmp_path_factory.mktemp("src") / "short.h5", eps)


@pytest.fixture(scope="module")
def smoothed(short, tmp_path_factory):
    out = tmp_path_factory.mktemp("smooth") / "out.h5"
    before = sha(short)
    assert main(["smooth", str(short), "-o", str(out), "--episodes", "1", "--mask", "random:0.3", "--quiet"]) == 0
    assert sha(short) == before  # the input is never modified
    return out


def test_plan_covers_every_step_once():
    for T, L, k in ((300, 16, 5), (37, 4, 3), (10, 16, 5), (2, 16, 1)):
        seen = np.zeros(T, int)
        for phi, s, n in plan_windows(T, L, k):
            seen[phi + k * (s + np.arange(n))] += 1
        assert seen.min() >= 1


def test_layout_and_shapes(smoothed):
    with h5py.File(smoothed, "r") as f:
        lat, tgt = f["latent"][:], f["target"][:]
        assert lat.shape == (STEPS, 64) and tgt.shape == (STEPS, 64) and np.isfinite(lat).all()
        assert f["ep_len"][:].tolist() == [STEPS] and f["ep_offset"][:].tolist() == [0]
        assert (f["episode_idx"][:] == 1).all() and f["step_idx"][:].tolist() == list(range(STEPS))
        assert f["observed"][:].dtype == bool and 0 < f["observed"][:].sum() < STEPS
        assert "windows" not in f  # a group would trip stable-worldmodel's reader: the table is in attributes
        n = len(f.attrs["window_episode"])
        assert n == len(plan_windows(STEPS, 16, 5)) and len(f.attrs["window_rmse_hidden"]) == n
        assert np.isfinite(f.attrs["window_rmse_all"]).all() and (f.attrs["window_episode"] == 1).all()
        # every row names the window its latent came from, and that window covers the row
        win, start, length = f["window"][:], f.attrs["window_start_frame"], f.attrs["window_length"]
        phase = f.attrs["window_phase"]
        rows = np.arange(STEPS)
        frame = (rows - phase[win]) // 5
        assert ((rows - phase[win]) % 5 == 0).all() and (
            (start[win] <= frame) & (frame < start[win] + length[win])
        ).all()


def hold_last_observation(f) -> np.ndarray:
    """Per phase chain (raw steps phi, phi + k, ...), each step's estimate = the last observed target."""
    tgt, obs = f["target"][:], f["observed"][:]
    k = int(f.attrs["frameskip"])
    hold = np.full_like(tgt, np.nan)
    for off, n in zip(f["ep_offset"][:], f["ep_len"][:]):
        for phi in range(k):
            last = None
            for r in off + np.arange(phi, n, k):
                if obs[r]:
                    last = r
                if last is not None:
                    hold[r] = tgt[last]
    return hold


def test_smoothing_is_no_worse_than_copying_the_last_observation(short, tmp_path):
    """On the hidden steps of both episodes (mask random:0.3) the smoothed latents are at least as close to the
    encoder targets as holding the last observed target of the same phase chain.

    Measured, not tuned: over episodes 0 and 1 smoothing is clearly better (about 0.11-0.14 against 0.14-0.24
    for mask seeds 0-2); on episode 1 alone the two are level (0.1406 against 0.1400, the claim fails there
    by 0.4 %), and with ``--mask outage:6`` smoothing is about twice as bad as holding (the rollout drifts):
    the shipped predictor barely beats the identity (val pred MSE 0.04706 against 0.04720).
    """
    out = tmp_path / "both.h5"
    assert main(["smooth", str(short), "-o", str(out), "--mask", "random:0.3", "--quiet"]) == 0
    with h5py.File(out, "r") as f:
        lat, tgt, obs = f["latent"][:], f["target"][:], f["observed"][:]
        hold = hold_last_observation(f)
    hid = ~obs & np.isfinite(hold).all(axis=1)
    assert hid.sum() >= 20

    def rmse(est):
        return float(np.sqrt(np.mean((est[hid] - tgt[hid]) ** 2)))

    assert rmse(lat) <= rmse(hold), f"smoothed {rmse(lat):.4f} vs copying the last observation {rmse(hold):.4f}"


def test_latents_equal_a_direct_optimize(smoothed, short):
    import json

    from jlaw_gtsam.core.keys import Z
    from jlaw_gtsam.core.values import stack_vectors
    from jlaw_gtsam.data.recording import Recording
    from jlaw_gtsam.factors.build import TermWeights, build_graph
    from jlaw_gtsam.pipelines.pusht import encode_pixels
    from jlaw_gtsam.pipelines.smooth import parse_mask
    from jlaw_gtsam.solvers.lm import LMParams, optimize

    model = load_model(DEFAULT_CHECKPOINT)
    with h5py.File(smoothed, "r") as f:
        opts = json.loads(f.attrs["options"])
        lat = f["latent"][:]
    k, H = model.frameskip, 16
    rows = k * np.arange(H)  # the first window: phase 0, frames 0..15
    with Recording.open(short) as rec:
        ep = rec.episode(1, ["pixels", "action"])
    targets = encode_pixels(model, ep["pixels"][rows])
    actions = ep["action"][: (H - 1) * k].reshape(H - 1, -1)
    mask = parse_mask("random:0.3", H, 0)  # window 0 uses mask seed 0 + 0
    built = build_graph(
        steps=H,
        predictor=model.predictor,
        targets=np.where(mask[:, None], targets, np.nan),
        observed=mask,
        actions=actions,
        weights=TermWeights(obs_sigma=opts["obs_sigma"], obs_cauchy=None, pred_sigma=opts["pred_sigma"]),
    )
    est, _ = optimize(built.graph, built.initial, LMParams(max_iterations=30), terms=built.terms)
    direct = stack_vectors(est, [Z(t) for t in range(H)])
    np.testing.assert_allclose(lat[rows], direct, atol=1e-5)


def test_interrupted_run_leaves_no_output_and_resume_matches(tmp_path, smoothed, short, monkeypatch):
    out = tmp_path / "out.h5"
    opts = SmoothOptions(**OPTS)
    fail_after(monkeypatch, 3)
    with pytest.raises(JlawError, match="simulated failure"):
        smooth_recording(short, out, episodes=[1], options=opts)
    monkeypatch.undo()
    assert not out.exists()
    partial = out.with_name(out.name + ".partial")
    assert len(list(partial.glob("w*.npz"))) == 3
    with pytest.raises(JlawError, match="--resume"):
        smooth_recording(short, out, episodes=[1], options=opts)
    s = smooth_recording(short, out, episodes=[1], options=opts, resume=True)
    assert s["resumed_windows"] == 3 and not partial.exists()
    with h5py.File(out, "r") as a, h5py.File(smoothed, "r") as b:
        np.testing.assert_array_equal(a["latent"][:], b["latent"][:])
        np.testing.assert_array_equal(a["observed"][:], b["observed"][:])


def fail_after(monkeypatch, n: int) -> None:
    """Make the window solver fail from the (n+1)-th window on (a crash in the middle of a run)."""
    import jlaw_gtsam.pipelines.smooth as smooth_module

    real, calls = smooth_module.smooth_job, []

    def flaky(item):
        calls.append(item["index"])
        if len(calls) > n:
            raise RuntimeError(f"simulated failure at window {item['index']}")
        return real(item)

    monkeypatch.setattr(smooth_module, "smooth_job", flaky)


def test_resume_refuses_other_options(tmp_path, short, monkeypatch):
    out = tmp_path / "out.h5"
    fail_after(monkeypatch, 1)
    with pytest.raises(JlawError):
        smooth_recording(short, out, episodes=[1], options=SmoothOptions(window=16))
    monkeypatch.undo()
    with pytest.raises(JlawError, match="other options"):
        smooth_recording(short, out, episodes=[1], options=SmoothOptions(window=8), resume=True)


def test_224_pixel_recording(tmp_path):
    import torch
    import torch.nn.functional as F

    from jlaw_gtsam.data.recording import Recording, write_recording

    with Recording.open(SAMPLE_RECORDING) as rec:
        ep = rec.episode(0)
    ep = {k: v[:20] for k, v in ep.items()}
    x = torch.from_numpy(ep["pixels"]).permute(0, 3, 1, 2).float()
    ep["pixels"] = (
        F.interpolate(x, size=(224, 224), mode="bilinear").round().clamp(0, 255).byte().permute(0, 2, 3, 1).numpy()
    )
    src = write_recording(tmp_path / "big.h5", [ep])
    out = tmp_path / "big_out.h5"
    assert main(["smooth", str(src), "-o", str(out), "--window", "4", "--quiet"]) == 0
    with h5py.File(out, "r") as f:
        assert f["latent"].shape == (20, 64)


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--mask", "bogus"], "--mask must be"),
        (["--window", "1"], "--window must be at least 2"),
        (["--episodes", "99"], "out of range"),
        (["--episodes", "a,b"], "comma-separated"),
        (["--checkpoint", "/nonexistent"], "no checkpoint directory"),
    ],
)
def test_bad_options_exit_2(tmp_path, capsys, short, argv, message):
    assert main(["smooth", str(short), "-o", str(tmp_path / "o.h5"), "--quiet", *argv]) == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o.h5").exists()


def test_bad_input_file_exit_2(tmp_path, capsys):
    bad = tmp_path / "bad.h5"
    bad.write_bytes(b"not hdf5")
    assert main(["smooth", str(bad), "-o", str(tmp_path / "o.h5"), "--quiet"]) == 2
    assert "not a readable HDF5 file" in capsys.readouterr().err
    assert main(["smooth", str(tmp_path / "missing.h5"), "-o", str(tmp_path / "o.h5"), "--quiet"]) == 2


def test_coupling_and_state_loops_run(tmp_path, short):
    s = smooth_recording(
        short,
        tmp_path / "c.h5",
        episodes=[0],
        options=SmoothOptions(window=16, mask="outage:4", coupling=True, loops="state", landmarks=True),
    )
    assert s["steps"] == STEPS and np.isfinite(s["latent_rmse_hidden"])


def test_existing_output_needs_force(tmp_path, capsys, short):
    out = tmp_path / "o.h5"
    out.write_bytes(b"keep")
    assert main(["smooth", str(short), "-o", str(out), "--quiet"]) == 2
    assert "--force" in capsys.readouterr().err and out.read_bytes() == b"keep"
