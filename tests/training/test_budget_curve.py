"""experiments/world_model_budget_curve.py: the rows it gathers are the runs' own figures, sorted by budget,
with the targets counted as issue 9 counts them (one-step and 16-step <= 0.1, block after 16 <= 0.7)."""

from __future__ import annotations

import json

import pytest
from clitools import experiment_script


def _cells(one, six, block):
    return {"one_step_ratio": one, "rollout_ratio_16": six, "block_after_16": block, "probe_r2_block_xy": 0.99}


def test_rows_keep_each_runs_figures_and_count_the_targets(tmp_path, capsys):
    mod = experiment_script("world_model_budget_curve")
    long = {"refit": {"minutes": 40.0, "steps": 900, "cpu_seconds": 2400.0}}
    long["scores"] = {"test_goal.h5": _cells(0.04, 0.05, 0.2), "test_jab.h5": _cells(0.07, 0.15, 0.71)}
    short = {"refit": {"minutes": 10.0, "steps": 200, "cpu_seconds": 600.0}}
    short["scores"] = {"test_goal.h5": _cells(0.11, 0.1, 0.7), "test_jab.h5": _cells(0.2, 0.3, 0.9)}
    (tmp_path / "b40.json").write_text(json.dumps(long))
    (tmp_path / "b10.json").write_text(json.dumps(short))
    shipped = [{"recording": "data/test_jab.h5", **_cells(0.071, 0.172, 0.559)}]  # jlaw eval-model --json
    (tmp_path / "shipped.json").write_text(json.dumps(shipped))
    out, png = tmp_path / "curve.json", tmp_path / "curve.png"
    argv = [str(tmp_path / "b40.json"), str(tmp_path / "b10.json"), "--reference", f"30={tmp_path / 'shipped.json'}"]
    assert mod.main(argv + ["--json", str(out), "--plot", str(png)]) == 0
    rows = json.loads(out.read_text())["rows"]
    assert [r["minutes"] for r in rows] == [10.0, 30.0, 40.0]
    assert [r["rollout_cells_met"] for r in rows] == [2, 2, 4]  # <= is met: 0.1 and 0.7 on the 10-minute goal
    assert rows[1]["cells"] == {
        "test_jab.h5": {k: v for k, v in shipped[0].items() if k != "probe_r2_block_xy" and k != "recording"}
    }
    assert rows[2]["cells"]["test_jab.h5"]["rollout_ratio_16"] == 0.15 and rows[2]["steps"] == 900
    assert png.stat().st_size > 1000
    table = capsys.readouterr().out
    assert "| b40 | 40 | 900 | 0.040 / 0.050 / 0.200 | 0.070 / 0.150 / 0.710 | 4 |" in table
    with pytest.raises(SystemExit, match="MINUTES=EVAL.json"):
        mod.main([str(tmp_path / "b40.json"), "--reference", str(tmp_path / "shipped.json")])
    with pytest.raises(SystemExit, match="no refit.minutes"):
        mod.main([str(tmp_path / "shipped.json")])
