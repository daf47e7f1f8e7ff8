"""map_windows: serial, local processes and a local Ray instance give the serial results, in input order."""

from __future__ import annotations

import importlib.util
import os
import time

import numpy as np
import pytest

import jlaw_gtsam as jl
from jlaw_gtsam.bench.windows import solve_window, window_specs
from jlaw_gtsam.core.parallel import close_pool, map_windows


def slow_square(x):
    """Later items finish first, so results must be put back in input order."""
    time.sleep(0.02 * (4 - x % 4))
    return x * x


def fail_on_three(x):
    if x == 3:
        raise ValueError("bad window")
    return x


def pid_of(x):
    time.sleep(0.05)
    return os.getpid()


def die_on_two(x):
    if x == 2:
        os._exit(3)  # a worker killed outright (as the OOM killer would)
    return x


def _same(a, b):
    assert len(a) == len(b)
    for ra, rb in zip(a, b):
        assert ra["seed"] == rb["seed"] and ra["iterations"] == rb["iterations"]
        assert ra["final_error"] == rb["final_error"]
        assert np.array_equal(ra["z"], rb["z"])


@pytest.fixture(scope="module")
def windows():
    specs = window_specs(3, T=10, D=3, seed=5)
    for s in specs:
        s["hidden"] = 8
    specs[0]["T"] = 60  # the first window is the slowest, so it finishes last: order must be restored
    return specs, [solve_window(s) for s in specs]


def test_serial_is_the_plain_loop_with_progress():
    calls = []
    out = map_windows(slow_square, range(5), workers=1, progress=lambda d, n: calls.append((d, n)))
    assert out == [0, 1, 4, 9, 16]
    assert calls == [(i, 5) for i in range(1, 6)]
    assert map_windows(slow_square, [], workers=2) == []


def test_processes_equal_serial_in_input_order(windows):
    specs, serial = windows
    seen = []
    out = map_windows(solve_window, specs, workers=2, progress=lambda d, n: seen.append(d))
    _same(out, serial)  # seeds in input order, arrays bitwise equal
    assert seen == [1, 2, 3]


def test_failures_name_the_window():
    with pytest.raises(jl.JlawError, match="window 3 failed: ValueError: bad window"):
        map_windows(fail_on_three, range(6), workers=1)
    with pytest.raises(jl.JlawError, match="window 3 failed"):
        map_windows(fail_on_three, range(6), workers=2)
    with pytest.raises(jl.JlawError, match="picklable top-level function"):
        map_windows(lambda x: x, range(3), workers=2)
    with pytest.raises(jl.JlawError, match="workers"):
        map_windows(slow_square, range(3), workers=0)


def test_unpicklable_items_get_a_hint():
    import gtsam

    factor = gtsam.CustomFactor(gtsam.noiseModel.Unit.Create(1), [1], lambda this, v, H: np.zeros(1))
    with pytest.raises(jl.JlawError, match="cannot be pickled"):
        map_windows(type, [factor, factor], workers=2)


@pytest.mark.skipif(importlib.util.find_spec("ray") is None, reason="ray is not installed")
def test_local_ray_equals_serial(windows):
    specs, serial = windows
    out = map_windows(solve_window, specs, ray_address="local")
    _same(out, serial)


def test_workers_are_kept_between_calls_and_replaced_after_a_death_or_a_failure():
    """The pool outlives one call (each spawned worker imports torch and GTSAM once, not once per grid); a
    failed item leaves it usable, a dead worker gets a fresh one, and close_pool stops them."""
    close_pool()
    first = set(map_windows(pid_of, range(6), workers=2))
    second = set(map_windows(pid_of, range(6), workers=2))
    assert len(first) == 2 and first == second and os.getpid() not in first
    with pytest.raises(jl.JlawError, match="window 3 failed"):
        map_windows(fail_on_three, range(6), workers=2)
    assert map_windows(slow_square, range(5), workers=2) == [0, 1, 4, 9, 16]
    with pytest.raises(jl.JlawError, match="window 2 failed"):
        map_windows(die_on_two, range(4), workers=2)
    after = set(map_windows(pid_of, range(6), workers=2))
    assert len(after) == 2 and not (after & first)  # fresh workers
    close_pool()
    assert not (set(map_windows(pid_of, range(4), workers=2)) & after)
    close_pool()
