"""`jlaw demo` through the real command-line entry point."""

import json

import pytest

from jlaw_gtsam.cli import build_parser, main


@pytest.fixture(scope="module")
def demo_json(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo") / "demo.json"
    png = out.with_suffix(".png")
    assert main(["demo", "--synthetic", "--steps", "80", "--quiet", "--json", str(out), "--plot", str(png)]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:4] == b"\x89PNG"
    return json.loads(out.read_text())


def test_demo_rows_and_structural_orderings(demo_json):
    rows = {r["method"]: r for r in demo_json["rows"]}
    assert set(rows) == {
        "open-loop rollout",
        "latent-only FG",
        "pose-only (z = h(x))",
        "J-LAW alternating",
        "J-LAW alternating+IRLS",
    }
    # the factor graph corrects the open-loop drift by a wide margin (the paper's first question)
    assert rows["latent-only FG"]["latent_rmse"] < 0.5 * rows["open-loop rollout"]["latent_rmse"]
    assert rows["J-LAW alternating"]["endpoint_error"] < rows["open-loop rollout"]["endpoint_error"]
    # loop closures bring the pose estimate well below dead-reckoned odometry
    odo = demo_json["config"]["odometry_pose_rmse"]
    assert rows["pose-only (z = h(x))"]["pose_rmse"] < 0.5 * odo
    assert rows["open-loop rollout"]["pose_rmse"] is None


def test_demo_help_explains_every_option(capsys):
    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args(["demo", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--seed", "--steps", "--latent-dim", "--rounds", "--plot", "--json", "--quiet"):
        assert opt in text


def test_demo_bad_option_is_one_line_exit_2(capsys):
    assert main(["demo", "--synthetic", "--steps", "5"]) == 2
    err = capsys.readouterr().err
    assert "--steps must be at least 40" in err and "Traceback" not in err


def test_demo_output_directory_missing(tmp_path, capsys):
    assert main(["demo", "--synthetic", "--steps", "40", "--quiet", "--json", str(tmp_path / "nope" / "x.json")]) == 2
    assert "does not exist" in capsys.readouterr().err
