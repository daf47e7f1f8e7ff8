"""`jlaw smooth` on PushT recordings: one graph per episode (``--window all``), learned loops, many inputs, Ray."""

import json
import shutil

import h5py
import numpy as np
import pytest

from jlaw_gtsam.cli import main
from jlaw_gtsam.models.loops import LoopModel
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT, SAMPLE_RECORDING

STEPS = 60


@pytest.fixture(scope="module")
def short(tmp_path_factory):
    from jlaw_gtsam.data.recording import Recording, write_recording

    with Recording.open(SAMPLE_RECORDING) as rec:
        eps = [{k: v[:STEPS] for k, v in rec.episode(e).items()} for e in (0, 1)]
    d = tmp_path_factory.mktemp("rec")
    write_recording(d / "b.h5", eps[1:])
    return write_recording(d / "a.h5", eps), d / "b.h5"


@pytest.fixture(scope="module")
def ckpt_with_loops(tmp_path_factory):
    """The shipped checkpoint plus a loop model that proposes the nearest earlier latent for every frame."""
    ck = tmp_path_factory.mktemp("ck") / "ck"
    shutil.copytree(DEFAULT_CHECKPOINT, ck)
    cfg = json.loads((ck / "config.json").read_text())
    D = 64
    lm = LoopModel(-np.ones(D + 1), 0.0, np.zeros(D + 1), np.ones(D + 1), threshold=0.0)
    cfg["meta"]["loop_model"] = lm.to_dict()
    (ck / "config.json").write_text(json.dumps(cfg))
    return ck


def test_window_all_is_one_graph_per_episode_and_phase_with_learned_loops(short, ckpt_with_loops, tmp_path):
    a, _ = short
    out = tmp_path / "o.h5"
    argv = ["smooth", str(a), "-o", str(out), "--checkpoint", str(ckpt_with_loops), "--window", "all"]
    assert main(argv + ["--loops", "learned", "--mask", "random:0.3", "--quiet"]) == 0
    with h5py.File(out) as f:
        k = int(f.attrs["frameskip"])
        assert len(f.attrs["window_episode"]) == 2 * k  # one window per episode and phase
        assert (f.attrs["window_length"] == STEPS // k).all()
        assert np.isfinite(f["latent"][()]).all()
        assert json.loads(f.attrs["options"])["loops"] == "learned"


def test_learned_loops_need_a_loop_model_and_window_is_checked(short, tmp_path, capsys):
    a, _ = short
    assert main(["smooth", str(a), "-o", str(tmp_path / "o.h5"), "--loops", "learned"]) == 2
    err = capsys.readouterr().err
    assert "no loop model" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit):
        main(["smooth", str(a), "-o", str(tmp_path / "o.h5"), "--window", "many"])
    assert "number of frames or 'all'" in capsys.readouterr().err


def test_many_recordings_into_a_directory_and_on_ray_equal_one_by_one(short, tmp_path):
    pytest.importorskip("ray")
    a, b = short
    one = tmp_path / "one.h5"
    common = ["--window", "all", "--quiet"]
    assert main(["smooth", str(b), "-o", str(one), *common]) == 0
    assert main(["smooth", str(a), str(b), "-o", str(tmp_path / "many"), "--ray", "local", *common]) == 0
    with h5py.File(one) as f, h5py.File(tmp_path / "many" / "b.h5") as g:
        assert np.array_equal(f["latent"][()], g["latent"][()])
    assert (tmp_path / "many" / "a.h5").is_file()
