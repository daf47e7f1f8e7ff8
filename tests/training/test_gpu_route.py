"""experiments/world_model_gpu_route.py: the one-call GPU experiment of issue 9, run here on the CPU at a tiny
size (real recordings, the real refit), so that a session lent a GPU spends its minutes on the run, not on
debugging the script."""

from __future__ import annotations

import json

import numpy as np
import pytest
from clitools import experiment_script

from jlaw_gtsam.data.recording import Recording
from jlaw_gtsam.models.checkpoint import load_checkpoint
from jlaw_gtsam.models.predictor import SubstepPredictor


def test_route_records_shards_in_parallel_refits_on_them_and_reuses_them(tmp_path):
    mod = experiment_script("world_model_gpu_route")
    work, out = tmp_path / "work", tmp_path / "out"
    argv = ["--work", str(work), "--out", str(out), "--shards", "2", "--episodes", "2", "--lengths", "30:40"]
    argv += ["--steps", "6", "--device", "cpu", "--hidden", "16", "--batch", "8", "--jobs", "2", "--no-held-out"]
    assert mod.main(argv) == 0
    frames, policies = 0, []
    for i in range(2):
        with Recording.open(work / f"shard{i:02d}.h5") as r:
            assert len(r.ep_len) == 2 and all(30 <= n <= 40 for n in r.ep_len)
            frames += r.num_steps
            attrs = dict(r.attrs)
            policies.append((str(attrs["policy"]), int(attrs["seed"])))
    # the two training families in turn, each shard its own seed
    assert [seed for _, seed in policies] == [1000, 1001]
    assert policies[0][0] == "mixture strike:1" and policies[1][0].startswith("mixture contact:0.45,wander:0.25")
    assert not list(work.glob("*.part.h5"))
    record = json.loads((out / "route.json").read_text())
    assert record["refit"]["train_frames"] == frames and record["refit"]["steps"] == 6
    assert record["refit"]["device"] == "cpu" and record["route"]["shards"] == "2"
    ck = load_checkpoint(out / "ck")
    assert isinstance(ck["predictor"], SubstepPredictor) and ck["predictor"].step.config()["hidden"] == 16
    # the two shards are different episodes (seeds 1000, 1001), not one plan recorded twice
    with Recording.open(work / "shard00.h5") as a, Recording.open(work / "shard01.h5") as b:
        assert not np.array_equal(a.column("state")[:30], b.column("state")[:30])
    # a second call records nothing again
    stamps = {p.name: p.stat().st_mtime_ns for p in work.glob("*.h5")}
    assert mod.record_commands(work, 2, 2, "30:40", 1000, held_out=False) == {}
    assert mod.main(argv + ["--record-only"]) == 0
    assert {p.name: p.stat().st_mtime_ns for p in work.glob("*.h5")} == stamps
    # a failed recording says which, and leaves no half file where the next call would take it for done
    with pytest.raises(SystemExit, match="shard02.h5 failed"):
        mod.main([*argv[:4], "--shards", "3", "--episodes", "2", "--lengths", "40:30", "--record-only"])
    assert not (work / "shard02.h5").exists()
    with pytest.raises(SystemExit):  # shard seeds must not be the held-out recordings'
        mod.main([*argv, "--seed", "100"])
