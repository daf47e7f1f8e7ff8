"""Property-based tests of the parsers: any input either parses or raises a one-line JlawError.

Never another exception type, never a crash inside GTSAM or h5py.
"""

import os
import tempfile

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.recording import Recording, write_recording
from jlaw_gtsam.data.tum import read_trajectory
from jlaw_gtsam.slam.g2o import load_pose_graph

SETTINGS = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])

TOKENS = st.sampled_from(
    [
        "VERTEX_SE2",
        "EDGE_SE2",
        "VERTEX_SE3:QUAT",
        "EDGE_SE3:QUAT",
        "EDGE3",
        "EDGE2",
        "VERTEX2",
        "0",
        "1",
        "2",
        "-1",
        "0.5",
        "1e3",
        "nan",
        "inf",
        "x",
        "#",
        "",
        "1.0.0",
        "99999999999999999999",
    ]
)
LINES = st.lists(st.lists(TOKENS, min_size=0, max_size=14).map(" ".join), min_size=0, max_size=8)
VALID_2D = ["VERTEX_SE2 0 0 0 0", "VERTEX_SE2 1 1 0 0", "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1"]


def _write(lines):
    fd, path = tempfile.mkstemp(suffix=".g2o")
    with os.fdopen(fd, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


def _one_line_error(exc):
    msg = str(exc)
    assert msg and "\n" not in msg.strip()
    return msg


@SETTINGS
@given(LINES, st.booleans())
def test_g2o_parser_never_crashes(lines, with_valid_prefix):
    path = _write((VALID_2D if with_valid_prefix else []) + lines)
    try:
        pg = load_pose_graph(path)
        assert pg.num_poses >= 2 and pg.num_factors >= 2
    except JlawError as exc:
        assert path in _one_line_error(exc)
    finally:
        os.unlink(path)


FIELD = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.sampled_from(["a", "", "1e", "--"]))


@SETTINGS
@given(st.lists(st.lists(FIELD, min_size=0, max_size=9).map(" ".join), min_size=0, max_size=6))
def test_tum_trajectory_parser_never_crashes(lines):
    fd, path = tempfile.mkstemp(suffix=".txt")
    with os.fdopen(fd, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    try:
        stamps, poses = read_trajectory(path)
        assert np.all(np.isfinite(poses)) and np.all(np.diff(stamps) > 0)
        np.testing.assert_allclose(
            poses[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2),
            np.broadcast_to(np.eye(3), (len(poses), 3, 3)),
            atol=1e-9,
        )
    except JlawError as exc:
        assert os.path.basename(path) in _one_line_error(exc)
    finally:
        os.unlink(path)


def _episode(n, rng):
    return {
        "pixels": rng.integers(0, 255, (n, 8, 8, 3), dtype=np.uint8),
        "action": rng.uniform(0, 512, (n, 2)),
        "proprio": rng.normal(size=(n, 4)),
        "state": rng.normal(size=(n, 7)),
    }


@SETTINGS
@given(
    episode=st.integers(0, 2),
    column=st.sampled_from(["action", "proprio", "state"]),
    row_seed=st.integers(0, 100),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_recording_reader_names_the_bad_row(episode, column, row_seed, bad):
    rng = np.random.default_rng(row_seed)
    lengths = [5, 7, 6]
    eps = [_episode(n, rng) for n in lengths]
    step = int(rng.integers(0, lengths[episode] - (1 if column == "action" else 0)))
    eps[episode][column][step, int(rng.integers(0, eps[episode][column].shape[1]))] = bad
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "rec.h5")
        write_recording(path, eps, validate=False)
        with pytest.raises(JlawError) as exc:
            Recording.open(path).episode(episode)
    msg = _one_line_error(exc.value)
    row = sum(lengths[:episode]) + step
    assert column in msg and f"row {row}" in msg
