"""Interop with stable-worldmodel 0.1.1's data path, against the real package (issue 14, points 1, 2, 3 and 6).

swm writes -> jlaw reads (its own recorder ``World.collect`` and its ``HDF5Writer``); jlaw writes (``jlaw record``,
``jlaw smooth``) -> swm's ``load_dataset`` / ``load_episode`` read every column; swm appends to our files
(``HDF5Writer(mode="append")``) and we read the result. Every test skips when swm is not installed
(tests/swm_support.py says how it is installed).
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest
from swm_support import close

from jlaw_gtsam.cli import main
from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import Recording

CANON = ("pixels", "action", "proprio", "state", "episode_idx", "step_idx")


def jlaw_record(path, episodes=2, steps=30, image=32) -> Path:
    argv = ["record", "pusht", "-o", str(path), "--episodes", str(episodes), "--steps", str(steps)]
    assert main([*argv, "--image-size", str(image), "--quiet"]) == 0
    return Path(path)


def smooth(src, out, *extra) -> Path:
    assert main(["smooth", str(src), "-o", str(out), "--window", "4", "--quiet", *extra]) == 0
    return Path(out)


def swm_write(swm, path, episodes, mode="overwrite") -> Path:
    from stable_worldmodel.data import HDF5Writer

    with HDF5Writer(path, mode=mode) as w:
        for ep in episodes:
            w.write_episode(ep)
    return Path(path)


def swm_episodes(swm, path, **kw) -> tuple[list[str], list[dict]]:
    """Every episode as swm's ``load_dataset(path).load_episode(i)`` returns it (numpy), and its column names."""
    ds = swm.data.load_dataset(str(path), **kw)
    try:
        eps = [{k: v.numpy() for k, v in ds.load_episode(i).items()} for i in range(len(ds.lengths))]
        return list(ds.column_names), eps
    finally:
        close(ds)


def episode_like_swm(rng, T, step0=1, image=32) -> dict:
    """The per-step columns swm 0.1.1's PushT recorder writes (step_idx from 1, no episode column)."""
    return {
        "pixels": rng.integers(0, 256, (T, image, image, 3), dtype=np.uint8),
        "action": rng.uniform(-1, 1, (T, 2)).astype(np.float32),
        "proprio": rng.uniform(0, 512, (T, 4)),
        "state": rng.uniform(0, 512, (T, 7)),
        "step_idx": np.arange(step0, step0 + T, dtype=np.int64),
    }


# --------------------------------------------------------------------------- jlaw writes -> swm reads


def test_jlaw_recording_reads_in_swm_every_column(swm, tmp_path):
    path = jlaw_record(tmp_path / "rec.h5")
    with Recording.open(path) as rec:  # closed before swm opens the file
        columns = rec.columns
        ours = [rec.episode(e) for e in range(rec.num_episodes)]
    names, theirs = swm_episodes(swm, path)
    assert set(names) == set(columns) >= set(CANON)
    for mine, got in zip(ours, theirs):
        for c in columns:
            v = got[c].transpose(0, 2, 3, 1) if c == "pixels" else got[c]  # swm hands out (T, 3, H, W)
            np.testing.assert_array_equal(v, mine[c], err_msg=c)
    clips = swm.data.load_dataset(str(path), frameskip=5, num_steps=4)
    try:
        assert len(clips) == 2 * (30 - 20 + 1)
        for i in range(len(clips)):
            ep = clips[i]["episode_idx"].numpy()
            assert (ep == ep[0]).all() and clips[i]["action"].shape == (4, 10)  # never across an episode
    finally:
        close(clips)


def test_smoothed_output_reads_in_swm_every_column(swm, tmp_path):
    src = jlaw_record(tmp_path / "rec.h5")
    out = smooth(src, tmp_path / "out.h5")
    with h5py.File(out, "r") as f:
        assert all(isinstance(f[k], h5py.Dataset) for k in f), "only datasets at the top level"
        per_row = {k: f[k][()] for k in f if k not in ("ep_len", "ep_offset")}
        ep_len, ep_offset = f["ep_len"][()], f["ep_offset"][()]
        n_windows = len(f.attrs["window_rmse_all"])
    assert {"latent", "target", "observed", "episode_idx", "step_idx", "window"} <= set(per_row)
    assert set(per_row["window"]) == set(range(n_windows))  # each window gave some row its latent
    names, theirs = swm_episodes(swm, out)
    assert set(names) == set(per_row)
    for e, got in enumerate(theirs):
        a, b = int(ep_offset[e]), int(ep_offset[e] + ep_len[e])
        for k, v in per_row.items():
            np.testing.assert_array_equal(got[k], v[a:b], err_msg=k)
    ds = swm.data.load_dataset(str(out), num_steps=3)  # clips work too
    try:
        assert ds[0]["latent"].shape == (3, per_row["latent"].shape[1])
    finally:
        close(ds)


# --------------------------------------------------------------------------- swm writes -> jlaw reads


def test_swm_world_collect_recording_is_read_and_smoothed(swm, tmp_path):
    """swm's own recorder (``World.collect(format="hdf5")``, here driving gym-pusht's PushT-v0: swm's own PushT
    needs pymunk >= 7, see test_swm_pusht_v1_recorder) writes step_idx 1..T and no episode column."""
    import gym_pusht  # noqa: F401  (registers gym_pusht/PushT-v0)

    path = tmp_path / "world.h5"
    world = swm.World("gym_pusht/PushT-v0", num_envs=1, image_shape=(32, 32), max_episode_steps=20, obs_type="state")
    world.set_policy(swm.policy.RandomPolicy(seed=0))
    world.collect(str(path), episodes=2, seed=0, format="hdf5", progress=False)
    with h5py.File(path, "r") as f:
        steps = f["step_idx"][()]
    assert list(steps[:3]) == [1, 2, 3]  # swm 0.1.1's convention: the premise of this test
    with Recording.open(path, require=("pixels", "action")) as rec:
        assert rec.num_episodes == 2
        np.testing.assert_array_equal(rec.episode(1)["step_idx"], np.arange(1, 21))
    out = smooth(path, tmp_path / "out.h5")
    with h5py.File(out, "r") as f:
        assert f["latent"].shape[0] == 40
        np.testing.assert_array_equal(f["step_idx"][()], steps)  # the input's step numbers are kept


def test_swm_writer_file_without_step_or_episode_columns_reads(swm, tmp_path):
    rng = np.random.default_rng(0)
    eps = [{k: v for k, v in episode_like_swm(rng, T).items() if k != "step_idx"} for T in (12, 15)]
    path = swm_write(swm, tmp_path / "w.h5", eps)
    with Recording.open(path) as rec:
        assert list(rec.ep_len) == [12, 15]
        np.testing.assert_array_equal(rec.episode(1)["action"], eps[1]["action"])


@pytest.mark.parametrize("step0", [0, 1, 7])
def test_constant_step_offset_is_accepted(swm, tmp_path, step0):
    rng = np.random.default_rng(1)
    path = swm_write(swm, tmp_path / "w.h5", [episode_like_swm(rng, 10, step0), episode_like_swm(rng, 10, step0)])
    with Recording.open(path) as rec:
        np.testing.assert_array_equal(rec.episode(1)["step_idx"], step0 + np.arange(10))


@pytest.mark.parametrize("kind", ["gap", "repeat"])
def test_step_gaps_and_repeats_are_still_refused(swm, tmp_path, kind):
    rng = np.random.default_rng(2)
    bad = episode_like_swm(rng, 10)
    bad["step_idx"][5] = bad["step_idx"][5] + 1 if kind == "gap" else bad["step_idx"][4]
    path = swm_write(swm, tmp_path / "w.h5", [episode_like_swm(rng, 10), bad])
    with pytest.raises(JlawError, match=r"step_idx.*row 15 \(episode 1, step 5\) is \d+, expected 6 \(a gap or"):
        Recording.open(path)


def test_swm_writes_uncompressed(swm, tmp_path):
    """Pins the fact `jlaw record --help` states: swm 0.1.1's HDF5Writer uses no filter and one row a chunk."""
    path = swm_write(swm, tmp_path / "w.h5", [episode_like_swm(np.random.default_rng(4), 5)])
    with h5py.File(path, "r") as f:
        assert all(f[k].compression is None for k in f)
        assert f["pixels"].chunks == (1, 32, 32, 3)


def test_compression_help_does_not_credit_swm_with_blosc(capsys):
    with pytest.raises(SystemExit):
        main(["record", "pusht", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "as stable-worldmodel writes" not in text
    assert "stable-worldmodel 0.1.1 itself writes uncompressed" in text


# --------------------------------------------------------------------------- swm appends to jlaw files


def test_swm_appends_to_jlaw_recording(swm, tmp_path):
    path = jlaw_record(tmp_path / "rec.h5")
    with Recording.open(path) as rec:
        new = {k: v[:25] for k, v in rec.episode(0).items()}
    new["episode_idx"] = np.full(25, 2, np.int32)
    swm_write(swm, path, [new], mode="append")
    with Recording.open(path) as rec:
        assert list(rec.ep_len) == [30, 30, 25] and list(rec.ep_offset) == [0, 30, 60]
        for c, v in new.items():
            np.testing.assert_array_equal(rec.episode(2)[c], v, err_msg=c)
    ds = swm.data.load_dataset(str(path))
    try:
        assert list(ds.lengths) == [30, 30, 25]
    finally:
        close(ds)


def test_swm_appends_to_smoothed_output(swm, tmp_path):
    out = smooth(jlaw_record(tmp_path / "rec.h5"), tmp_path / "out.h5")
    with h5py.File(out, "r") as f:
        new = {k: f[k][0:10] for k in f if k not in ("ep_len", "ep_offset")}
    swm_write(swm, out, [new], mode="append")
    with h5py.File(out, "r") as f:
        assert list(f["ep_len"][()]) == [30, 30, 10] and list(f["ep_offset"][()]) == [0, 30, 60]
        assert f["latent"].shape[0] == 70
        np.testing.assert_array_equal(f["latent"][60:], new["latent"])


# --------------------------------------------------------------------------- swm's own PushT (pymunk >= 7)

RECORDER = os.environ.get("JLAW_SWM_RECORDER_PYTHON")  # a python with swm and pymunk >= 7


@pytest.mark.skipif(not RECORDER, reason="JLAW_SWM_RECORDER_PYTHON (a python with swm and pymunk>=7) is not set")
def test_swm_pusht_v1_recorder(tmp_path):
    """swm/PushT-v1 through ``World.collect(format="hdf5")``, recorded by another python (swm's PushT needs
    pymunk >= 7, gym-pusht pymunk < 7): step_idx from 1; jlaw reads it and smooths it."""
    path = tmp_path / "pusht_v1.h5"
    script = Path(__file__).with_name("swm_record_pusht_layout.py")
    env = {**os.environ, "STABLEWM_HOME": str(tmp_path / "home"), "OMP_NUM_THREADS": "1"}
    subprocess.run([RECORDER, str(script), str(path), "2", "30", "32"], check=True, env=env, timeout=600)
    with Recording.open(path) as rec:
        assert {"pixels", "action", "proprio", "state", "step_idx"} <= set(rec.columns)
        assert rec.episode(0)["step_idx"][0] == 1
    out = smooth(path, tmp_path / "out.h5")
    with h5py.File(out, "r") as f:
        assert f["latent"].shape[0] == 60
