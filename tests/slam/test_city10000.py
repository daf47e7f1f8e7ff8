"""GTSAM's City10000 multi-hypothesis file read as a classical pose graph."""

import gtsam
import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.slam.g2o import CITY10000_ODOMETRY_SIGMAS, load_city10000, load_pose_graph
from jlaw_gtsam.slam.posegraph import solve_batch

CITY = gtsam.findExampleDataFile("T1_city10000_04.txt")


def test_city10000_first_hypothesis_and_sizes():
    pg = load_pose_graph(CITY)  # detected by its record shape
    assert (pg.num_poses, pg.num_edges, pg.num_factors) == (10000, 20687, 20688)
    # line 'EDGE2 93 1 94 0 2 1.001850 0.000800 0.002993 1.523285 ...': the first hypothesis is used
    for i in range(pg.graph.size()):
        f = pg.graph.at(i)
        if isinstance(f, gtsam.BetweenFactorPose2) and list(f.keys()) == [93, 94]:
            m = f.measured()
            assert (m.x(), m.y(), m.theta()) == pytest.approx((1.001850, 0.000800, 0.002993))
            np.testing.assert_allclose(f.noiseModel().sigmas(), CITY10000_ODOMETRY_SIGMAS)
            break
    else:
        pytest.fail("edge 93 -> 94 not found")


def test_city10000_prefix_solves_like_gtsam_from_ground_truth_start(tmp_path):
    pg = load_city10000(CITY, max_edges=1500)
    ours_values, ours = solve_batch(pg)
    gt = np.loadtxt(gtsam.findExampleDataFile("ISAM2_GT_city10000.txt"))
    start = gtsam.Values()
    for k in pg.initial.keys():
        start.insert(k, gtsam.Pose2(*gt[k]))
    ref = gtsam.LevenbergMarquardtOptimizer(pg.graph, start, gtsam.LevenbergMarquardtParams()).optimize()
    # from the chained initial estimate LM reaches the optimum that LM from the ground truth finds
    assert ours.final_error == pytest.approx(pg.graph.error(ref), rel=1e-6)


def test_city10000_bad_hypothesis_count(tmp_path):
    bad = tmp_path / "city.txt"
    bad.write_text("EDGE2 0 1 1 0 1 1.0 0.0 0.0\nEDGE2 1 1 2 0 2 1.0 0.0 0.0\n")
    with pytest.raises(JlawError, match=r"line 2: 2 hypotheses need 12 fields, got 9"):
        load_city10000(str(bad))
