"""Validation grids that grow until the selected value is inside them; episode-level bootstrap intervals."""

import numpy as np
import pytest

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.pipelines.selection import Axis, select
from jlaw_gtsam.pipelines.stats import bootstrap_ci, unit_count


def test_grid_grows_until_the_optimum_is_inside():
    calls = []

    def score(combos):
        calls.append(len(combos))
        return [(np.log10(c["w"]) - np.log10(300.0)) ** 2 + (c["c"] - 0.5) ** 2 for c in combos]

    sel = select([Axis("w", [0.1, 1, 10], step=10), Axis("c", [0.1, 0.5, 2.0], step=None)], score)
    assert sel.best == {"w": 100.0, "c": 0.5}
    assert sel.best["c"] == 0.5
    assert sel.grid["w"][-1] >= 1000 and not sel.at_edge
    assert calls[0] == 9 and all(n == 3 for n in calls[1:])  # only new combinations are evaluated
    assert len(sel.table) == len(sel.grid["w"]) * 3


def test_a_choice_still_at_the_edge_is_reported():
    sel = select([Axis("s", [1.0, 2.0], step=2, high=10)], lambda cs: [-c["s"] for c in cs])
    assert sel.best["s"] == 8.0 and sel.at_edge == ["s:high"]  # 16 is beyond the bound
    sel = select([Axis("s", [1.0, 2.0], step=2)], lambda cs: [-c["s"] for c in cs], max_extensions=2)
    assert sel.best["s"] == 8.0 and sel.at_edge == ["s:high"]
    sel = select([Axis("s", [1.0, 2.0], step=2)], lambda cs: [-c["s"] for c in cs], minimize=False)
    assert sel.best["s"] == 1 / 16 and sel.at_edge == ["s:low"]  # 4 extensions by default
    with pytest.raises(JlawError, match="step must be > 1"):
        Axis("s", [1.0], step=0.5)


def test_cluster_bootstrap_is_wider_than_the_window_bootstrap():
    rng = np.random.default_rng(0)
    ep = np.repeat(np.arange(12), 80)  # 12 episodes of 80 overlapping windows
    d = rng.normal(0, 1, 12)[ep] + rng.normal(0, 0.05, len(ep))  # the episode effect dominates
    m, lo, hi = bootstrap_ci(d, units=ep)
    m2, lo2, hi2 = bootstrap_ci(d)
    assert m == m2 == pytest.approx(d.mean())
    assert (hi - lo) > 5 * (hi2 - lo2)
    assert lo < m < hi and unit_count(ep) == 12
    # one unit per value is the ordinary bootstrap
    np.testing.assert_allclose(bootstrap_ci(d, units=np.arange(len(d))), (m2, lo2, hi2))
    # the statistic is the mean over all windows of the units drawn (unequal units weigh by their size)
    d3, u3 = np.array([1.0, 1.0, 1.0, 4.0]), np.array([0, 0, 0, 1])
    assert bootstrap_ci(d3, units=u3)[0] == pytest.approx(1.75)
    with pytest.raises(ValueError, match="one label per value"):
        bootstrap_ci(d3, units=[0, 1])


def test_a_plateau_is_a_tie_and_does_not_grow_the_grid():
    # flat beyond 10: the first value on the plateau is taken and the grid stays as it was
    sel = select([Axis("s", [1.0, 3.0, 10.0, 30.0], step=3)], lambda cs: [1.0 + 1.0 / c["s"] ** 6 for c in cs])
    assert sel.best["s"] == 10.0 and sel.grid["s"] == [1.0, 3.0, 10.0, 30.0] and not sel.at_edge
    sel = select(
        [Axis("s", [1.0, 3.0, 10.0, 30.0], step=3)], lambda cs: [1.0 + 1.0 / c["s"] ** 6 for c in cs], tolerance=0
    )
    assert sel.best["s"] > 30.0


def test_on_a_plateau_the_choice_is_the_tied_value_nearest_the_grid_centre():
    # every sigma below 0.1 fits equally well (the validation RMSE is flat there): 0.1 is kept, not 0.0026
    def score(cs):
        return [0.1484 if c["f"] <= 0.1 else 0.1484 + (c["f"] - 0.1) for c in cs]

    sel = select([Axis("f", [0.1, 0.25, 0.5, 1.0, 2.0], step=2.5)], score)
    assert sel.best["f"] == 0.1 and not sel.at_edge
    assert sel.grid["f"][0] == pytest.approx(0.04)  # one step tried below, tied, then no further
