"""The tables in docs/*.md are generated from docs/results/*.json: every number in them matches its JSON."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.experiments import EXPERIMENTS
from jlaw_gtsam.experiments.doctables import BLOCK, blocks, eval_model_targets, render, renderer, update_docs, verdict

ROOT = Path(__file__).resolve().parents[1]
#: docs whose result tables must all be generated
RESULT_DOCS = ("pusht.md", "wildgs.md", "robustness.md", "posegraph.md")


def test_every_generated_table_matches_its_results_file():
    assert update_docs(ROOT, check=True) == []


def test_result_docs_have_no_hand_written_number_tables():
    for name in RESULT_DOCS:
        text = (ROOT / "docs" / name).read_text()
        outside = BLOCK.sub("", text)
        bad = [ln for ln in outside.splitlines() if ln.startswith("|") and re.search(r"\d", ln)]
        assert not bad, f"docs/{name}: table rows with numbers outside a generated block: {bad[:3]}"
        assert blocks(text), f"docs/{name} has no generated table"


def test_every_experiment_has_committed_results_and_a_table():
    keys = {k for name in RESULT_DOCS for k in blocks((ROOT / "docs" / name).read_text())}
    for name in EXPERIMENTS:
        for ext in ("json", "md"):
            assert (ROOT / "docs" / "results" / f"{name}.{ext}").is_file(), f"docs/results/{name}.{ext} missing"
        assert any(k.startswith(name + ":") for k in keys), f"no docs table from {name}"
    for key in keys:
        renderer(key)  # raises for a table nothing renders


def test_a_changed_number_is_detected(tmp_path):
    import shutil

    shutil.copytree(ROOT / "docs", tmp_path / "docs")
    doc = tmp_path / "docs" / "robustness.md"
    text = doc.read_text()
    m = next(BLOCK.finditer(text))
    body = m.group("body")
    digit = re.search(r"\d\.\d{3}", body)
    tampered = body[: digit.start()] + ("1" if body[digit.start()] != "1" else "2") + body[digit.start() + 1 :]
    doc.write_text(text.replace(body, tampered))
    assert update_docs(tmp_path, check=True) == ["docs/robustness.md: " + m.group("key")]
    assert update_docs(tmp_path) == ["docs/robustness.md: " + m.group("key")]
    assert update_docs(tmp_path, check=True) == []


@pytest.mark.parametrize(
    "sign, mean, lo, hi, want",
    [
        (-1, -0.2, -0.3, -0.1, "reproduces"),
        (-1, -0.2, -0.3, 0.1, "same sign, interval includes 0 (not resolved)"),
        (-1, 0.2, 0.1, 0.3, "does not reproduce (opposite sign, interval excludes 0)"),
        (+1, 0.2, None, None, "reproduces (means)"),
        (+1, 0.001, 0.0005, 0.002, "no material difference (|mean| < 1 % of the values)"),
    ],
)
def test_verdict(sign, mean, lo, hi, want):
    assert verdict(sign, mean, lo, hi, scale=1.0) == want


def test_verdict_materiality_follows_the_papers_own_effect():
    # the paper's effect is 0.6 % of its values: a 0.5 % effect of the opposite sign is not "immaterial"
    assert verdict(+0.006, -0.004, -0.0045, -0.0036, scale=0.7, paper_rel=0.006 / 0.945).startswith("does not")
    assert verdict(-0.012, -1e-7, -2e-7, -1e-8, scale=0.19, paper_rel=-0.012 / 1.407).startswith("no material")


def test_eval_model_table_bolds_exactly_the_met_targets_and_names_the_recordings():
    good = {"recording": "a/goal.h5", "checkpoint": "x/ck", "one_step_ratio": 0.05, "rollout_ratio_16": 0.0999}
    good |= {"probe_r2_agent_xy": 0.95, "probe_r2_block_xy": 0.9, "block_after_16": 0.7, "decoder_r2": 0.5}
    bad = good | {"recording": "jab.h5", "rollout_ratio_16": 0.1001, "probe_r2_block_xy": 0.89}
    text = eval_model_targets([good, bad])
    lines = text.splitlines()
    assert lines[0] == "| metric | goal | jab | target |"
    row = {ln.split(" | ")[0].lstrip("| "): ln.split(" | ")[1:] for ln in lines[2:] if ln.startswith("|")}
    assert row["16-step rollout / hold-first"] == ["**0.0999**", "0.1001", "<= 0.1 |"]
    assert row["probe R² block xy"] == ["**0.900**", "0.890", ">= 0.9 |"]  # the bound itself meets a target
    assert row["block xy after 16 steps / hold, where it moved"][:2] == ["**0.700**", "**0.700**"]
    assert row["h(s) proprio decoder R²"] == ["0.500", "0.500", "(reported) |"]
    assert "probe R² block angle (cos, sin)" not in row  # no result has it
    assert "Target cells met (bold): 8 of 10, the agent and block probes counted apart. Checkpoint `ck`." in text
    with pytest.raises(JlawError, match="eval-model --json"):
        eval_model_targets({"rows": []})
    with pytest.raises(JlawError, match="unknown table"):
        renderer("world-model/x:nothing")


def test_eval_model_table_of_chosen_recordings_keeps_their_order_and_names_a_missing_one(tmp_path):
    """``world-model/FILE:targets:B+A``: the columns are B then A, from the file's results of those recordings
    only (their cells, not another recording's), and a name the file lacks is an error listing what it has."""
    import json

    runs = [
        {"recording": f"rec/{n}.h5", "checkpoint": "ck", "one_step_ratio": v, "rollout_ratio_16": w}
        for n, v, w in (("a", 0.01, 0.02), ("b", 0.06, 0.07), ("c", 0.5, 0.3))
    ]
    (tmp_path / "world-model").mkdir()
    (tmp_path / "world-model" / "ev.json").write_text(json.dumps(runs))
    text = render("world-model/ev:targets:c+a", tmp_path)
    lines = text.splitlines()
    assert lines[0] == "| metric | c | a | target |"
    assert lines[2] == "| one-step / identity | 0.5000 | **0.0100** | <= 0.1 |"
    assert "0.0600" not in text and "0.0700" not in text  # nothing of b
    assert "met (bold): 2 of 4" in text
    assert render("world-model/ev:targets", tmp_path).splitlines()[0] == "| metric | a | b | c | target |"
    with pytest.raises(JlawError, match=r"no recording d \(the file has: a, b, c\)"):
        render("world-model/ev:targets:a+d", tmp_path)
    with pytest.raises(JlawError, match="named twice"):
        render("world-model/ev:targets:a+a", tmp_path)
