"""Recordings between jlaw and stable-worldmodel 0.1.1, against the real package (issue 14, point 5 and the
read directions that work today). Everything skips when swm is not installed; the swm/PushT-v1 test also
needs JLAW_SWM_RECORDER_PYTHON, a second python with swm and pymunk >= 7 (.ci/run makes it).

swm's recorder numbers ``step_idx`` from 1; the reader accepts that offset (tests/data/test_swm_layout.py), so the
recordings of swm's own recorder are smoothed as they are.
"""

import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
from swm_support import missing

from jlaw_gtsam.cli import main
from jlaw_gtsam.data.actions import ABSOLUTE, RELATIVE, convert_actions, infer_convention
from jlaw_gtsam.data.recording import Recording

CANON = ("pixels", "action", "proprio", "state", "episode_idx", "step_idx")
RECORDER = os.environ.get("JLAW_SWM_RECORDER_PYTHON")


def jlaw_record(path, *extra, episodes=2, steps=30, image=32):
    argv = ["record", "pusht", "-o", str(path), "--episodes", str(episodes), "--steps", str(steps)]
    assert main([*argv, "--image-size", str(image), "--quiet", *extra]) == 0
    return Path(path)


def swm_write(path, episodes):
    from stable_worldmodel.data import HDF5Writer

    with HDF5Writer(str(path), mode="overwrite") as w:
        for ep in episodes:
            w.write_episode(ep)
    return Path(path)


def warnings_of(err):
    return [line for line in err.splitlines() if line.startswith("warning:")]


# --------------------------------------------------------------------------- jlaw writes -> swm reads


@pytest.mark.parametrize("relative", [False, True])
def test_jlaw_recordings_read_in_swm_every_column(swm, tmp_path, relative):
    path = jlaw_record(tmp_path / "rec.h5", *(["--relative-actions"] if relative else []))
    with Recording.open(path) as rec:  # closed before swm opens it: h5py refuses a plain and a SWMR handle
        columns = rec.columns
        episodes = [rec.episode(e) for e in range(rec.num_episodes)]
    ds = swm.data.load_dataset(str(path))
    assert set(ds.column_names) == set(columns) >= set(CANON)
    for e, ours in enumerate(episodes):
        theirs = ds.load_episode(e)
        for c in columns:
            got = theirs[c].numpy()
            if c == "pixels":  # swm hands out (T, 3, H, W)
                got = got.transpose(0, 2, 3, 1)
            np.testing.assert_array_equal(got, ours[c], err_msg=c)
    assert (np.abs(np.concatenate([ep["action"] for ep in episodes])) <= 1).all() == relative
    clips = swm.data.load_dataset(str(path), frameskip=5, num_steps=4)
    assert len(clips) == 2 * (30 - 20 + 1)
    for i in range(len(clips)):
        ep = clips[i]["episode_idx"].numpy()
        assert (ep == ep[0]).all()  # a clip never crosses an episode
        assert clips[i]["action"].shape == (4, 10)


# --------------------------------------------------------------------------- swm writes -> jlaw reads


def swm_like_episode(rng, T, image=32):
    """What swm's PushT writes per step: relative actions in [-1, 1], the agent xy in state[:, :2]."""
    state = np.c_[rng.uniform(100, 400, (T, 2)), rng.uniform(100, 400, (T, 2)), rng.uniform(0, 6, T), np.zeros((T, 2))]
    return {
        "pixels": rng.integers(0, 256, (T, image, image, 3), dtype=np.uint8),
        "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
        "proprio": state[:, [0, 1, 5, 6]],
        "state": state,
    }


def test_swm_relative_actions_are_warned_about_and_converted(swm, tmp_path, capsys):
    """An HDF5Writer file with swm-style relative actions and no attributes: `jlaw smooth` infers the
    convention, warns on stderr with --quiet, and --convert-actions gives what the same episodes with absolute
    targets (state xy + 100 a, also written by HDF5Writer) give."""
    rng = np.random.default_rng(3)
    eps = [swm_like_episode(rng, 20) for _ in range(2)]
    rel = swm_write(tmp_path / "rel.h5", eps)
    with h5py.File(rel) as f:
        assert dict(f.attrs) == {}  # swm writes no attributes: the convention must come from the values
    absolute = [{**ep, "action": (ep["state"][:, :2] + 100 * ep["action"].astype(np.float64))} for ep in eps]
    abs_path = swm_write(tmp_path / "abs.h5", absolute)
    base = ["--window", "4", "--quiet"]
    assert main(["smooth", str(rel), "-o", str(tmp_path / "r.h5"), *base]) == 0
    lines = warnings_of(capsys.readouterr().err)
    assert len(lines) == 2 and "relative actions" in lines[0] and "inferred" in lines[0]
    assert main(["smooth", str(rel), "-o", str(tmp_path / "c.h5"), *base, "--convert-actions"]) == 0
    assert main(["smooth", str(abs_path), "-o", str(tmp_path / "a.h5"), *base]) == 0
    assert warnings_of(capsys.readouterr().err) == []
    with h5py.File(tmp_path / "c.h5") as c, h5py.File(tmp_path / "a.h5") as a:
        np.testing.assert_allclose(c["latent"][()], a["latent"][()], atol=1e-5)


def test_swm_world_collect_on_gym_pusht(swm, tmp_path, capsys):
    """swm's own recorder (World.collect -> HDF5Writer) driving gym-pusht's PushT-v0 in jlaw's venv: absolute
    actions, inferred as such; smoothing it with the shipped (absolute) checkpoint raises no warning."""
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

    path = tmp_path / "world.h5"
    world = swm.World("gym_pusht/PushT-v0", num_envs=1, image_shape=(32, 32), max_episode_steps=20, obs_type="state")
    world.set_policy(swm.policy.RandomPolicy(seed=0))
    world.collect(str(path), episodes=2, seed=0, format="hdf5", progress=False)
    with h5py.File(path) as f:
        actions = f["action"][()]
        assert list(f["ep_len"][()]) == [20, 20] and dict(f.attrs) == {}
    assert infer_convention(actions).name == ABSOLUTE
    assert main(["smooth", str(path), "-o", str(tmp_path / "out.h5"), "--window", "4", "--quiet"]) == 0
    assert capsys.readouterr().err == ""


def test_swm_pusht_v1_recorder_actions_convert_exactly(swm, tmp_path, capsys):
    """swm/PushT-v1 recorded by swm's World.collect in the second venv. Its relative actions are inferred as
    such, and converting each row's action with that row's agent xy gives exactly the target swm's PD
    controller was driven towards (logged inside swm's environment) on every row but each episode's last,
    which holds the episode's first action (applied at the reset observation, which swm does not record)."""
    if not RECORDER:
        missing("JLAW_SWM_RECORDER_PYTHON (a python with swm and pymunk>=7, made by .ci/run) is not set")
    path, log = tmp_path / "pusht_v1.h5", tmp_path / "targets.npy"
    script = Path(__file__).with_name("swm_record_pusht.py")
    env = {**os.environ, "STABLEWM_HOME": str(tmp_path / "home"), "OMP_NUM_THREADS": "1"}
    subprocess.run([RECORDER, str(script), str(path), "2", "30", "32", str(log)], check=True, env=env)
    steps = np.load(log)  # per environment step: action (2), target (2)
    with h5py.File(path) as f:
        action, state, ep_len = f["action"][()], f["state"][()], f["ep_len"][()]
    assert list(ep_len) == [30, 30]
    assert infer_convention(action).name == RELATIVE and np.abs(action).max() <= 1
    converted = convert_actions(action, state[:, :2], ABSOLUTE, 100.0)
    last = np.cumsum(ep_len) - 1
    for row in range(len(action)):
        match = np.flatnonzero((steps[:, :2] == action[row].astype(np.float64)).all(axis=1))
        assert len(match) == 1, row  # random actions: each appears at one step
        if row in last:
            continue
        np.testing.assert_allclose(converted[row], steps[match[0], 2:], rtol=0, atol=1e-9, err_msg=str(row))
    copy = path
    assert main(["smooth", str(copy), "-o", str(tmp_path / "out.h5"), "--window", "4", "--quiet"]) == 0
    lines = warnings_of(capsys.readouterr().err)
    assert len(lines) == 2 and "relative actions" in lines[0]
    argv = ["smooth", str(copy), "-o", str(tmp_path / "c.h5"), "--window", "4", "--quiet", "--convert-actions"]
    assert main(argv) == 0
    assert warnings_of(capsys.readouterr().err) == []
