"""PushT recordings with real gym-pusht physics, the scripted policy, revisits, and `jlaw record pusht`."""

import os

import numpy as np
import pytest

from jlaw_gtsam.cli import build_parser, main
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.pusht import AGENT_RADIUS, BLOCK_REACH, ScriptedPusher, block_cog, make_env, record_pusht, rollout
from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.data.revisits import angle_difference
from jlaw_gtsam.data.revisits import find_state_revisits as find_revisits

STATE_ONLY = ("action", "proprio", "state")


@pytest.fixture(scope="module")
def pixels_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("pusht") / "pusht.h5"
    info = record_pusht(path, episodes=2, steps=60, seed=0, progress=False)
    assert info.total_steps == 120 and info.file_bytes == os.path.getsize(path) and info.steps_per_second > 0
    return path


@pytest.fixture(scope="module")
def long_state(tmp_path_factory):
    """One longer scripted episode (state only) and a second short one."""
    path = tmp_path_factory.mktemp("pusht") / "long.h5"
    record_pusht(path, episodes=2, steps=400, seed=5, obs_type="state", progress=False)
    with Recording.open(path, require=STATE_ONLY) as rec:
        yield path, rec


def test_pixels_recording_layout(pixels_file):
    mtime = os.stat(pixels_file).st_mtime_ns
    with Recording.open(pixels_file) as rec:
        assert rec.num_episodes == 2 and list(rec.ep_len) == [60, 60]
        assert rec.fps == 10 and rec.source == "gym_pusht/PushT-v0" and rec.frameskip == 1
        for i in range(2):
            ep = rec.episode(i)
            assert ep["pixels"].dtype == np.uint8 and ep["pixels"].shape == (60, 96, 96, 3)
            assert ep["state"].shape == (60, 7) and ep["proprio"].shape == (60, 4) and ep["action"].shape == (60, 2)
            # proprio is the agent part of the state: xy and velocity
            assert np.array_equal(ep["state"][:, :2], ep["proprio"][:, :2])
            assert np.array_equal(ep["state"][:, 5:7], ep["proprio"][:, 2:4])
            assert (ep["action"] >= 0).all() and (ep["action"] <= 512).all()
            assert ((ep["state"][:, 4] >= 0) & (ep["state"][:, 4] < 2 * np.pi)).all()
            # frames are rendered, not constant: the agent moves in them
            assert ep["pixels"].std() > 10 and np.abs(np.diff(ep["pixels"].astype(int), axis=0)).sum() > 0
    assert os.stat(pixels_file).st_mtime_ns == mtime  # opened read-only


def test_physics_is_real(long_state):
    _, rec = long_state
    s = rec.episode(0)["state"]
    cog = block_cog(s)
    step = np.linalg.norm(np.diff(s[:, 2:4], axis=0), axis=1)
    assert np.ptp(s[:, 2], axis=0) + np.ptp(s[:, 3], axis=0) > 40  # the block is pushed around
    # the velocity is the agent's: the PD controller moves it about v * dt per step
    moved = np.linalg.norm(np.diff(s[:, :2], axis=0), axis=1)
    speed = np.linalg.norm(s[1:, 5:7], axis=1) * 0.1
    assert np.corrcoef(moved, speed)[0, 1] > 0.9
    # quasi-static: the block moves only while the agent touches it (no contact, no motion)
    gap = np.linalg.norm(s[:, :2] - cog, axis=1)
    apart = (gap[:-1] > BLOCK_REACH + AGENT_RADIUS + 5) & (gap[1:] > BLOCK_REACH + AGENT_RADIUS + 5)
    assert apart.sum() > 100 and step[apart].max() < 1e-6
    assert step[~apart].max() > 1.0
    # and the agent follows the commanded target (PD control) within a few steps
    a = rec.episode(0)["action"]
    assert np.median(np.linalg.norm(s[2:, :2] - a[:-2], axis=1)) < 30


def test_revisits_exist_and_satisfy_the_thresholds(long_state):
    _, rec = long_state
    rv = find_revisits(rec)
    within = rv.within_episode()
    assert len(within) > 20 and within.per_episode(2)[0] > 20
    s = rec.column("state")
    i, j = within.rows.T
    assert (i < j).all() and (within.step[:, 1] - within.step[:, 0] >= 20).all()
    assert (np.linalg.norm(s[i, 2:4] - s[j, 2:4], axis=1) < 20).all()
    assert (angle_difference(s[i, 4], s[j, 4]) < np.pi / 9).all()
    assert (np.linalg.norm(s[i, :2] - s[j, :2], axis=1) < 20).all()
    assert np.allclose(within.agent_dist, np.linalg.norm(s[i, :2] - s[j, :2], axis=1))
    # some revisits come after the block was pushed away and back (not only a resting block)
    away = [np.linalg.norm(s[a : b + 1, 2:4] - s[a, 2:4], axis=1).max() for a, b in within.rows]
    assert max(away) > 20


def test_revisit_finder_matches_brute_force():
    rng = np.random.default_rng(0)
    n = 300
    s = np.zeros((n, 7))
    s[:, :4] = rng.uniform(0, 120, (n, 4))
    s[:, 4] = rng.uniform(0, 2 * np.pi, n)
    ep = np.repeat([0, 1, 2], [100, 120, 80])
    step = np.concatenate([np.arange(100), np.arange(120), np.arange(80)])
    rv = find_revisits(s, ep, min_gap=10)
    expected = set()
    for j in range(n):
        d = (
            np.linalg.norm(s[:j, 2:4] - s[j, 2:4], axis=1),
            angle_difference(s[:j, 4], s[j, 4]),
            np.linalg.norm(s[:j, :2] - s[j, :2], axis=1),
        )
        ok = (d[0] < 20) & (d[1] < np.pi / 9) & (d[2] < 20)
        score = (d[0] / 20) ** 2 + (d[1] / (np.pi / 9)) ** 2 + (d[2] / 20) ** 2
        same = ep[:j] == ep[j]
        for mask in (ok & same & (step[j] - step[:j] >= 10), ok & ~same):
            if mask.any():
                expected.add((int(np.argmin(np.where(mask, score, np.inf))), j))
    assert expected and {tuple(p) for p in rv.rows.tolist()} == expected
    assert len(rv.across_episodes()) > 0 and len(rv.within_episode()) > 0


def test_revisits_across_episodes():
    env = make_env("state")
    try:
        ep = rollout(env, ScriptedPusher(seed=1), 80, seed=11, obs_type="state")
    finally:
        env.close()
    states = np.concatenate([ep["state"], ep["state"]])  # the same episode twice
    rv = find_revisits(states, np.repeat([0, 1], 80))
    across = rv.across_episodes()
    assert len(across) == 80 and (across.block_dist == 0).all()
    assert (across.episode == [0, 1]).all()
    assert len(find_revisits(states, np.repeat([0, 1], 80), across=False).across_episodes()) == 0


def test_recording_is_deterministic_by_seed(tmp_path):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        record_pusht(tmp_path / f"{name}.h5", episodes=1, steps=40, seed=seed, obs_type="state", progress=False)
    read = {n: Recording.open(tmp_path / f"{n}.h5", require=STATE_ONLY).column("state") for n in "abc"}
    assert np.array_equal(read["a"], read["b"]) and not np.array_equal(read["a"], read["c"])


def test_record_pusht_rejects_bad_arguments(tmp_path):
    with pytest.raises(JlawError, match="steps must be an integer >= 2"):
        record_pusht(tmp_path / "x.h5", episodes=1, steps=1)
    with pytest.raises(JlawError, match="obs_type must be one of"):
        record_pusht(tmp_path / "x.h5", episodes=1, steps=5, obs_type="keypoints")
    assert not (tmp_path / "x.h5").exists()


# --------------------------------------------------------------------------- the command


def test_cli_record_pusht(tmp_path, capsys):
    out = tmp_path / "cli.h5"
    assert (
        main(
            ["record", "pusht", "-o", str(out), "--episodes", "2", "--steps", "30", "--seed", "1", "--image-size", "64"]
        )
        == 0
    )
    err = capsys.readouterr().err
    assert "wrote" in err and "steps/s" in err and "revisits" in err and "step" in err
    with Recording.open(out) as rec:
        assert rec.num_episodes == 2 and rec.shape("pixels") == (60, 64, 64, 3)
    assert main(["record", "pusht", "-o", str(out), "--steps", "30"]) == 2  # exists, no --force
    assert "pass --force" in capsys.readouterr().err
    assert (
        main(
            ["record", "pusht", "-o", str(out), "--episodes", "1", "--steps", "5", "--force", "--quiet", "--state-only"]
        )
        == 0
    )
    with Recording.open(out, require=STATE_ONLY) as rec:
        assert rec.num_steps == 5 and "pixels" not in rec.columns


@pytest.mark.parametrize(
    "argv, text",
    [
        (["--episodes", "0"], "--episodes must be at least 1"),
        (["--steps", "1"], "--steps must be at least 2"),
        (["--image-size", "4"], "--image-size must be between"),
    ],
)
def test_cli_bad_options_are_one_line_exit_2(tmp_path, capsys, argv, text):
    assert main(["record", "pusht", "-o", str(tmp_path / "x.h5"), *argv]) == 2
    err = capsys.readouterr().err
    assert text in err and "Traceback" not in err and err.count("\n") == 1
    assert main(["record", "pusht", "-o", str(tmp_path / "nope" / "x.h5")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_cli_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["record", "pusht", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in (
        "--output",
        "--episodes",
        "--steps",
        "--seed",
        "--image-size",
        "--state-only",
        "--compression",
        "--force",
        "--quiet",
    ):
        assert opt in text
