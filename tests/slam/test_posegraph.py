"""Pose-graph SLAM on g2o / TORO files: loading, validation, LM, iSAM2, writing, and the CLI."""

from __future__ import annotations

import os

import gtsam
import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.slam import g2o
from jlaw_gtsam.slam import posegraph as pgm


def data(name: str) -> str:
    return gtsam.findExampleDataFile(name)


def direct_lm(graph: gtsam.NonlinearFactorGraph, initial: gtsam.Values):
    """GTSAM's own LM, run to the end by GTSAM itself (the independent reference path)."""
    opt = gtsam.LevenbergMarquardtOptimizer(graph, initial, gtsam.LevenbergMarquardtParams())
    result = opt.optimize()
    return graph.error(result), opt.iterations(), result


def write(tmp_path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


# A valid 3-pose 2D g2o graph (odometry 0-1, 1-2 and a loop 0-2) to be broken in tests.
SE2_INFO = "100 0 0 100 0 400"
GOOD_2D = f"""VERTEX_SE2 0 0 0 0
VERTEX_SE2 1 1.1 0.1 0.05
VERTEX_SE2 2 2.0 -0.1 0.0
EDGE_SE2 0 1 1 0 0 {SE2_INFO}
EDGE_SE2 1 2 1 0 0 {SE2_INFO}
EDGE_SE2 0 2 2.05 0.02 0.01 {SE2_INFO}
"""
SE3_INFO = " ".join("100" if (r == c) else "0" for r in range(6) for c in range(r, 6))  # upper triangle of 100 * I6


# --------------------------------------------------------------------------- loading


def test_detects_dimension_and_counts():
    pg = g2o.load_pose_graph(data("pose3example.txt"))
    assert pg.is3d and pg.num_poses == 5 and pg.num_edges == 6 and pg.num_factors == 7
    assert pg.initial_source == "vertices" and pg.first_key == 0
    pg = g2o.load_pose_graph(data("w100.graph"))  # TORO VERTEX2 / EDGE2 (TORO noise order) / EQUIV
    assert not pg.is3d and pg.num_poses == 100 and pg.num_edges == 300


def test_prior_matches_gtsam_example():
    pg = g2o.load_pose_graph(data("pose3example.txt"))
    prior = pg.graph.at(pg.graph.size() - 1)
    assert isinstance(prior, gtsam.PriorFactorPose3)
    assert list(prior.keys()) == [0]
    np.testing.assert_allclose(prior.noiseModel().sigmas() ** 2, [1e-6] * 3 + [1e-4] * 3, rtol=1e-12)
    pg2 = g2o.load_pose_graph(data("w100.graph"))
    prior2 = pg2.graph.at(pg2.graph.size() - 1)
    np.testing.assert_allclose(prior2.noiseModel().sigmas() ** 2, [1e-6, 1e-6, 1e-8], rtol=1e-12)


def test_sphere2500_is_chained_from_edges():
    pg = g2o.load_pose_graph(g2o.default_dataset())
    assert pg.is3d and pg.num_poses == 2500 and pg.num_edges == 4949
    assert pg.initial_source == "chained"
    # pose 1 is pose 0 (identity) composed with the odometry edge 0 -> 1 from the file
    e = pg.graph.at(0)
    assert list(e.keys()) == [0, 1]
    assert pg.initial.atPose3(0).equals(gtsam.Pose3(), 1e-12)
    assert pg.initial.atPose3(1).equals(e.measured(), 1e-12)


def test_chaining_follows_edge_direction(tmp_path):
    # TORO 2D, no vertices, second edge written backwards (2 -> 1), as w100.graph does
    p = write(tmp_path, "chain.graph", "EDGE2 0 1 1 0 0.5 1 0 1 1 0 0\nEDGE2 2 1 -1 0 0 1 0 1 1 0 0\n")
    pg = g2o.load_pose_graph(p)
    assert pg.initial_source == "chained" and not pg.is3d
    x1 = gtsam.Pose2(1, 0, 0.5)
    assert pg.initial.atPose2(1).equals(x1, 1e-12)
    assert pg.initial.atPose2(2).equals(x1.compose(gtsam.Pose2(-1, 0, 0).inverse()), 1e-12)
    assert pg.graph.error(pg.initial) == pytest.approx(0.0, abs=1e-20)


def test_edge2_in_g2o_order_is_accepted(tmp_path):
    # w20000.txt writes EDGE2 with g2o-order information (I11 I12 I13 I22 I23 I33)
    p = write(
        tmp_path, "g2oorder.txt", "EDGE2 0 1 1 0 0 3.16228 0 0 3.16228 0 5\nEDGE2 1 2 1 0 0 3.16228 0 0 3.16228 0 5\n"
    )
    pg = g2o.load_pose_graph(p)
    info = pg.graph.at(0).noiseModel().sigmas() ** -2
    np.testing.assert_allclose(info, [3.16228, 3.16228, 5], rtol=1e-9)


# --------------------------------------------------------------------------- bad input


BAD_FILES = {
    "empty.g2o": "",
    "comments_only.g2o": "# nothing here\n\n",
    "garbage.g2o": "hello world\nthis is not a pose graph\n",
    "garbage_after_good.g2o": GOOD_2D + "VERTEX_SE2 3 0 0\n",  # too few fields
    "extra_fields.g2o": GOOD_2D + f"EDGE_SE2 1 0 -1 0 0 {SE2_INFO} 7\n",  # GTSAM would read '7' as a tag
    "unknown_vertex.g2o": GOOD_2D + f"EDGE_SE2 2 7 1 0 0 {SE2_INFO}\n",
    "nan.g2o": GOOD_2D.replace("VERTEX_SE2 1 1.1", "VERTEX_SE2 1 nan"),
    "inf_info.g2o": GOOD_2D + "EDGE_SE2 1 0 -1 0 0 inf 0 0 100 0 400\n",
    "overflow.g2o": GOOD_2D.replace("2.05", "1e999"),
    "not_a_number.g2o": GOOD_2D.replace("2.05", "2.05x"),
    "no_edges.g2o": "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0\n",
    "mixed_dims.g2o": GOOD_2D + "VERTEX_SE3:QUAT 9 0 0 0 0 0 0 1\n",
    "not_pd.g2o": GOOD_2D + "EDGE_SE2 1 0 -1 0 0 1 0 0 1 0 -1\n",
    "self_loop.g2o": GOOD_2D + f"EDGE_SE2 1 1 0 0 0 {SE2_INFO}\n",
    "duplicate_vertex.g2o": GOOD_2D + "VERTEX_SE2 2 0 0 0\n",
    "negative_id.g2o": GOOD_2D + f"EDGE_SE2 -1 2 1 0 0 {SE2_INFO}\n",
    "disconnected.g2o": GOOD_2D + f"VERTEX_SE2 5 0 0 0\nVERTEX_SE2 6 1 0 0\nEDGE_SE2 5 6 1 0 0 {SE2_INFO}\n",
    "zero_quaternion.g2o": f"VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 0\n"
    f"EDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {SE3_INFO}\n",
    "edge3_no_info.graph": "VERTEX3 0 0 0 0 0 0 0\nVERTEX3 1 1 0 0 0 0 0\nEDGE3 0 1 1 0 0 0 0 0\n",
    "landmarks.g2o": GOOD_2D + "VERTEX_XY 10 1 2\n",
    "form_feed_split.g2o": GOOD_2D.replace("VERTEX_SE2 2 2.0", "VERTEX_SE2 2\x1c2.0"),
    "long_line.g2o": GOOD_2D + " " * 5000 + "\n",
}


@pytest.mark.parametrize("name", sorted(BAD_FILES))
def test_bad_files_raise_jlaw_error_naming_the_file(tmp_path, name):
    p = write(tmp_path, name, BAD_FILES[name])
    with pytest.raises(JlawError) as info:
        g2o.load_pose_graph(p)
    msg = str(info.value)
    assert p in msg
    assert "\n" not in msg


@pytest.mark.parametrize(
    "name, line",
    [
        ("garbage.g2o", 1),
        ("garbage_after_good.g2o", 7),
        ("unknown_vertex.g2o", 7),
        ("nan.g2o", 2),
        ("overflow.g2o", 6),
        ("not_pd.g2o", 7),
        ("duplicate_vertex.g2o", 7),
        ("edge3_no_info.graph", 3),
    ],
)
def test_bad_files_name_the_line(tmp_path, name, line):
    p = write(tmp_path, name, BAD_FILES[name])
    with pytest.raises(JlawError, match=rf"line {line}:"):
        g2o.load_pose_graph(p)


def test_specific_messages(tmp_path):
    with pytest.raises(JlawError, match="unknown vertex 7"):
        g2o.load_pose_graph(write(tmp_path, "a.g2o", BAD_FILES["unknown_vertex.g2o"]))
    with pytest.raises(JlawError, match="non-finite"):
        g2o.load_pose_graph(write(tmp_path, "b.g2o", BAD_FILES["nan.g2o"]))
    with pytest.raises(JlawError, match="no edges"):
        g2o.load_pose_graph(write(tmp_path, "c.g2o", BAD_FILES["no_edges.g2o"]))
    with pytest.raises(JlawError, match="not connected"):
        g2o.load_pose_graph(write(tmp_path, "d.g2o", BAD_FILES["disconnected.g2o"]))


def test_missing_unreadable_and_binary(tmp_path):
    missing = str(tmp_path / "does_not_exist.g2o")
    with pytest.raises(JlawError, match="no such file") as info:
        g2o.load_pose_graph(missing)
    assert missing in str(info.value)
    with pytest.raises(JlawError, match="directory"):
        g2o.load_pose_graph(str(tmp_path))
    binary = tmp_path / "binary.g2o"
    binary.write_bytes(b"VERTEX_SE2 0 0 0 0\n\x00\xff\xfe\x01")
    with pytest.raises(JlawError, match="binary"):
        g2o.load_pose_graph(str(binary))
    latin = tmp_path / "latin.g2o"
    latin.write_bytes(b"VERTEX_SE2 0 0 0 0\n\xe9\xe9\n")
    with pytest.raises(JlawError, match="line 2"):
        g2o.load_pose_graph(str(latin))
    if hasattr(os, "geteuid") and os.geteuid() != 0:
        locked = tmp_path / "locked.g2o"
        locked.write_text(GOOD_2D)
        locked.chmod(0)
        try:
            with pytest.raises(JlawError, match="cannot read"):
                g2o.load_pose_graph(str(locked))
        finally:
            locked.chmod(0o600)


# --------------------------------------------------------------------------- batch LM


def test_lm_matches_gtsam_directly_on_pose3example():
    path = data("pose3example.txt")
    pg = g2o.load_pose_graph(path)
    res_values, res = pgm.solve_batch(pg)
    # independent path: GTSAM's reader, the prior of Pose3SLAMExample_g2o.py, GTSAM's optimize()
    graph, initial = gtsam.readG2o(path, True)
    graph.add(
        gtsam.PriorFactorPose3(
            0, gtsam.Pose3(), gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-6, 1e-4, 1e-4, 1e-4]))
        )
    )
    err, iters, _ = direct_lm(graph, initial)
    assert res.method == "lm" and res.step_seconds == [] and res.converged
    assert res.final_error == pytest.approx(err, rel=1e-9)
    assert res.iterations == iters
    assert res.initial_error == pytest.approx(graph.error(initial), rel=1e-12)
    assert res.final_error < res.initial_error


def test_lm_matches_gtsam_directly_on_w100_and_reference():
    path = data("w100.graph")
    pg = g2o.load_pose_graph(path)
    calls = []
    res_values, res = pgm.solve_batch(pg, progress=lambda it, e: calls.append((it, e)))
    graph, initial = gtsam.load2D(path, None, 0, False, True, gtsam.NoiseFormat.NoiseFormatTORO)
    graph.add(
        gtsam.PriorFactorPose2(0, gtsam.Pose2(), gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8])))
    )
    err, iters, _ = direct_lm(graph, initial)
    assert res.final_error == pytest.approx(err, rel=1e-9)
    assert res.final_error == pytest.approx(0.568927, rel=1e-5)  # reference in shared/NOTES.md
    assert res.iterations == iters == len(calls)
    assert [c[0] for c in calls] == list(range(1, iters + 1))
    assert calls[-1][1] == pytest.approx(res.final_error, rel=1e-12)


def test_lm_reference_klaus3():
    res_values, res = pgm.solve_batch(g2o.load_pose_graph(data("Klaus3.g2o")))
    assert res.final_error == pytest.approx(0.00702779, rel=1e-5)  # reference in shared/NOTES.md


def test_lm_iteration_limit():
    pg = g2o.load_pose_graph(g2o.default_dataset())
    res_values, res = pgm.solve_batch(pg, max_iterations=2)
    assert res.iterations == 2 and not res.converged
    with pytest.raises(JlawError):
        pgm.solve_batch(pg, max_iterations=0)


def test_lm_sphere2500():
    """sphere2500 (TORO EDGE3, no vertices), LM from the edge-chained initial estimate.

    GTSAM's own LM, Dogleg and Gauss-Newton all end at 1133.0 on this graph, also when started
    from GTSAM's chordal initialisation or from the ground-truth file, so 1133.018 is the
    reference here. (shared/NOTES.md quotes 675.701, which no initialisation reproduced with
    the noise model that gtsam 4.3.0's readG2o builds for these EDGE3 lines.)
    """
    pg = g2o.load_pose_graph(g2o.default_dataset())
    res_values, res = pgm.solve_batch(pg)
    err, iters, _ = direct_lm(pg.graph, pg.initial)
    assert res.final_error == pytest.approx(err, rel=1e-9)
    assert res.iterations == iters
    assert res.final_error == pytest.approx(1133.018, rel=1e-5)
    assert res.converged


# --------------------------------------------------------------------------- iSAM2


def test_isam2_close_to_lm_on_w100():
    pg = g2o.load_pose_graph(data("w100.graph"))
    lm_values, lm = pgm.solve_batch(pg)
    calls = []
    inc_values, inc = pgm.solve_isam2(pg, progress=lambda done, total: calls.append((done, total)))
    assert inc.method == "isam2"
    assert len(inc.step_seconds) == inc.iterations == pg.num_poses
    assert all(s > 0 for s in inc.step_seconds)
    assert calls[-1] == (100, 100) and len(calls) == 100
    assert inc.final_error == pytest.approx(lm.final_error, rel=1e-3)
    assert inc.final_error == pytest.approx(pg.graph.error(inc_values), rel=1e-12)
    summary = inc.latency_summary()
    assert summary["median"] <= summary["p95"] <= summary["max"]


def test_isam2_final_updates_reach_lm_on_pose2example():
    pg = g2o.load_pose_graph(data("pose2example.txt"))
    lm_values, lm = pgm.solve_batch(pg)
    inc_values, inc = pgm.solve_isam2(pg, final_updates=1)
    assert inc.iterations == pg.num_poses + 1
    assert inc.final_error == pytest.approx(lm.final_error, rel=1e-4)


def test_isam2_3d_grid():
    pg = g2o.load_pose_graph(data("pose3example-grid.txt"))
    lm_values, lm = pgm.solve_batch(pg)
    inc_values, inc = pgm.solve_isam2(pg, relinearize_skip=1, final_updates=2)
    assert inc.final_error == pytest.approx(lm.final_error, rel=1e-2)
    assert inc.final_error < pg.graph.error(pg.initial) / 2


def test_isam2_defers_a_pose_without_earlier_neighbour(tmp_path):
    # pose 1 is linked only to pose 2, so it cannot be added before pose 2 arrives
    text = (
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 5 5 0\nVERTEX_SE2 2 2 0 0\n"
        f"EDGE_SE2 0 2 2 0 0 {SE2_INFO}\nEDGE_SE2 2 1 -1 0 0 {SE2_INFO}\n"
    )
    pg = g2o.load_pose_graph(write(tmp_path, "defer.g2o", text))
    inc_values, inc = pgm.solve_isam2(pg)
    assert len(inc.step_seconds) == 2  # {0}, then {1, 2} together
    assert inc.final_error == pytest.approx(0.0, abs=1e-12)
    assert inc_values.atPose2(1).equals(gtsam.Pose2(1, 0, 0), 1e-6)


def test_isam2_initialises_from_the_most_recent_neighbour():
    # pose 2 is linked to pose 0 (loop) and pose 1 (odometry); its initial value must come
    # from pose 1's current estimate composed with the odometry edge
    noise = gtsam.noiseModel.Unit.Create(3)
    loop = gtsam.BetweenFactorPose2(0, 2, gtsam.Pose2(5, 5, 0), noise)
    odo = gtsam.BetweenFactorPose2(1, 2, gtsam.Pose2(1, 0, 0.1), noise)
    estimates = {0: gtsam.Pose2(), 1: gtsam.Pose2(1, 2, 0.3)}
    placed = pgm.place_pending([2], [loop, odo], {0, 1}, estimates.__getitem__, gtsam.Values(), False)
    assert placed[2].equals(estimates[1].compose(gtsam.Pose2(1, 0, 0.1)), 1e-12)
    # reversed edge direction: x2 = x1 * m^-1
    rev = gtsam.BetweenFactorPose2(2, 1, gtsam.Pose2(1, 0, 0.1), noise)
    placed = pgm.place_pending([2], [loop, rev], {0, 1}, estimates.__getitem__, gtsam.Values(), False)
    assert placed[2].equals(estimates[1].compose(gtsam.Pose2(1, 0, 0.1).inverse()), 1e-12)
    # not connected to anything known yet: deferred
    assert pgm.place_pending([3], [], {0, 1}, estimates.__getitem__, gtsam.Values(), False) is None


# --------------------------------------------------------------------------- writing


@pytest.mark.parametrize("name", ["pose3example.txt", "w100.graph"])
def test_write_reload_round_trip(tmp_path, name):
    pg = g2o.load_pose_graph(data(name))
    res_values, res = pgm.solve_batch(pg)
    out = str(tmp_path / "opt.g2o")
    assert g2o.write_pose_graph(pg, res_values, out) == out
    assert sorted(os.listdir(tmp_path)) == ["opt.g2o"]  # no temporary left behind
    back = g2o.load_pose_graph(out)
    assert back.is3d == pg.is3d and back.num_poses == pg.num_poses and back.num_edges == pg.num_edges
    for k in pg.initial.keys():
        if pg.is3d:
            assert back.initial.atPose3(k).equals(res_values.atPose3(k), 1e-12)
        else:
            assert back.initial.atPose2(k).equals(res_values.atPose2(k), 1e-12)
    # the edges and their noise models survive too
    assert back.graph.error(back.initial) == pytest.approx(res.final_error, rel=1e-9)


@pytest.mark.parametrize("name", ["pose3example.txt", "sphere2500.txt", "pose3example-offdiagonal.txt", "w100.graph"])
def test_writer_agrees_with_gtsam_writeg2o(tmp_path, name):
    # sphere2500 and the off-diagonal example have anisotropic / correlated information
    pg = g2o.load_pose_graph(data(name))
    res_values, res = pgm.solve_batch(pg, max_iterations=3)
    ours = str(tmp_path / "ours.g2o")
    theirs = str(tmp_path / "theirs.g2o")
    g2o.write_pose_graph(pg, res_values, ours)
    gtsam.writeG2o(pg.graph, res_values, theirs)  # GTSAM skips the prior itself; 6 significant digits
    a = [ln.split() for ln in open(ours)]
    b = [ln.split() for ln in open(theirs)]
    # same records, same keys, in the same order
    ids = [x[:3] if x[0].startswith("EDGE") else x[:2] for x in a]
    assert ids == [y[:3] if y[0].startswith("EDGE") else y[:2] for y in b]
    assert len(a) == pg.num_poses + pg.num_edges
    for x, y in zip(a, b):
        start = 3 if x[0].startswith("EDGE") else 2
        np.testing.assert_allclose([float(v) for v in x[start:]], [float(v) for v in y[start:]], rtol=1e-5, atol=1e-5)
    back = g2o.load_pose_graph(ours)
    assert back.graph.error(back.initial) == pytest.approx(pg.graph.error(res_values), rel=1e-9)


def test_write_errors(tmp_path):
    pg = g2o.load_pose_graph(data("pose2example.txt"))
    with pytest.raises(JlawError, match="does not exist"):
        g2o.write_pose_graph(pg, pg.initial, str(tmp_path / "no" / "such" / "dir.g2o"))
    with pytest.raises(JlawError, match="directory"):
        g2o.write_pose_graph(pg, pg.initial, str(tmp_path))


# --------------------------------------------------------------------------- CLI


def _cli():
    try:
        from jlaw_gtsam import cli
    except ImportError as exc:  # pragma: no cover - another command module missing
        pytest.skip(f"jlaw_gtsam.cli not importable: {exc}")
    try:
        cli.build_parser()
    except ImportError as exc:  # pragma: no cover
        pytest.skip(f"jlaw_gtsam.cli not importable: {exc}")
    return cli


@pytest.mark.parametrize("name", ["garbage.g2o", "unknown_vertex.g2o", "nan.g2o", "empty.g2o"])
def test_cli_bad_input_exits_2(tmp_path, capsys, name):
    cli = _cli()
    p = write(tmp_path, name, BAD_FILES[name])
    assert cli.main(["posegraph", p]) == 2
    err = capsys.readouterr().err
    assert err.startswith("jlaw posegraph: error: ") and p in err
    assert err.count("\n") == 1


def test_cli_missing_file_and_bad_combinations(tmp_path, capsys):
    cli = _cli()
    assert cli.main(["posegraph", str(tmp_path / "missing.g2o")]) == 2
    assert "no such file" in capsys.readouterr().err
    assert cli.main(["posegraph", data("w100.graph"), "--isam2", "--max-iterations", "5"]) == 2
    assert cli.main(["posegraph", data("w100.graph"), "--final-updates", "1"]) == 2
    assert cli.main(["posegraph", data("w100.graph"), "-o", str(tmp_path / "nodir" / "x.g2o")]) == 2


def test_cli_lm_writes_output(tmp_path, capsys):
    cli = _cli()
    out = str(tmp_path / "w100_opt.g2o")
    assert cli.main(["posegraph", data("w100.graph"), "-o", out]) == 0
    captured = capsys.readouterr()
    assert "final error:    0.56892738" in captured.out
    assert "2D" in captured.out and "iterations:     3 (converged)" in captured.out
    assert f"output:         {out}" in captured.out
    assert "LM iteration   1" in captured.err
    assert g2o.load_pose_graph(out).num_poses == 100


def test_cli_isam2_quiet(capsys):
    cli = _cli()
    assert cli.main(["posegraph", data("w100.graph"), "--isam2", "--quiet"]) == 0
    captured = capsys.readouterr()
    assert "iSAM2" in captured.out and "step latency:   median" in captured.out
    assert "steps:          100 updates" in captured.out
    assert "not written" in captured.out
    assert captured.err == ""
