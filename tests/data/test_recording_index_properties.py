"""Property: random index columns (ep_len, ep_offset, episode_idx, step_idx) -> a consistent Recording or one
JlawError; never another exception, never a crash.

The reader runs in a long-lived worker subprocess (one per test session, restarted after a crash), so that a
segfault in it is observed as the worker's death, reported with the file that killed it, instead of taking
pytest down. Only the public ``jlaw_gtsam.data.recording.Recording`` is used.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import h5py
import numpy as np
import pytest
from clitools import SUB_ENV
from hypothesis import HealthCheck, event, example, given, note, settings
from hypothesis import strategies as st

WORKER = textwrap.dedent(r"""
    import json, sys, traceback
    import numpy as np
    from jlaw_gtsam.data.recording import Recording
    from jlaw_gtsam.core.errors import JlawError

    def consistent(rec, path):
        # every property a caller relies on, checked against the file itself
        import h5py
        with h5py.File(path, "r") as f:
            n = len(f["action"])
        L, O = np.asarray(rec.ep_len), np.asarray(rec.ep_offset)
        if rec.num_steps != n or int(L.sum()) != n:
            return f"num_steps {rec.num_steps}, sum(ep_len) {int(L.sum())}, rows {n}"
        if (L < 2).any():
            return f"an episode shorter than 2 steps: {L.tolist()}"
        if O.tolist() != np.r_[0, np.cumsum(L)[:-1]].tolist():
            return f"offsets {O.tolist()} are not the running sum of {L.tolist()}"
        seen = set()
        for i in range(rec.num_episodes):
            ep = rec.episode(i)
            if any(len(v) != L[i] for v in ep.values()):
                return f"episode {i}: columns of lengths {[len(v) for v in ep.values()]}, ep_len {L[i]}"
            s = ep.get("step_idx")  # a constant per-episode offset >= 0 (stable-worldmodel 0.1.1 starts at 1)
            if s is not None and (int(s[0]) < 0 or s.tolist() != list(range(int(s[0]), int(s[0]) + L[i]))):
                return f"episode {i}: step_idx {ep['step_idx'].tolist()}"
            if "episode_idx" in ep:
                ids = set(ep["episode_idx"].tolist())
                if len(ids) != 1 or ids & seen:
                    return f"episode {i}: episode_idx {ep['episode_idx'].tolist()}"
                seen |= ids
        return None

    for line in sys.stdin:
        path = line.strip()
        try:
            with Recording.open(path, require=("action",)) as rec:
                bad = consistent(rec, path)
            out = {"result": "inconsistent", "detail": bad} if bad else {"result": "ok"}
        except JlawError as exc:
            out = {"result": "JlawError", "detail": str(exc)}
        except BaseException as exc:
            out = {"result": "other", "detail": f"{type(exc).__name__}: {exc}",
                   "traceback": traceback.format_exc()[-1500:]}
        print(json.dumps(out), flush=True)
""")


class Reader:
    """The worker process: ``read(path)`` -> its JSON answer, or {"result": "crash", ...} if it died."""

    def __init__(self):
        self.proc = None

    def _start(self):
        self.proc = subprocess.Popen(
            [sys.executable, "-c", WORKER],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            env=SUB_ENV,
            text=True,
            bufsize=1,
        )

    def read(self, path) -> dict:
        if self.proc is None or self.proc.poll() is not None:
            self._start()
        try:
            self.proc.stdin.write(f"{path}\n")
            self.proc.stdin.flush()
            answer = self.proc.stdout.readline()
        except BrokenPipeError:
            answer = ""
        if not answer:
            rc = self.proc.wait()
            err = self.proc.stderr.read()[-800:]
            self.proc = None
            return {
                "result": "crash",
                "detail": f"the reader died with return code {rc} (negative: signal {-rc}) {err}",
            }
        return json.loads(answer)

    def close(self):
        if self.proc is not None and self.proc.poll() is None:
            self.proc.stdin.close()
            self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def reader():
    r = Reader()
    yield r
    r.close()


# --------------------------------------------------------------------------- strategies

INT_DTYPES = ["int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"]
OTHER_DTYPES = ["float32", "float64", "bool"]
HUGE = [2**31 - 1, 2**31, 2**32, 2**53 + 1, 2**62, 2**63 - 1, 2**63, 2**64 - 1, -1, -2, -(2**31), -(2**62), -(2**63)]


def _as_dtype(values, dtype: str) -> np.ndarray:
    """Python ints (anything in [-2**63, 2**64)) as ``dtype``, wrapping like a C cast for the integer dtypes."""
    if dtype in INT_DTYPES:
        return np.array([int(v) % 2**64 for v in values], dtype=np.uint64).astype(dtype)
    return np.array([float(v) for v in values], dtype=np.float64).astype(dtype)


@st.composite
def index_columns(draw):
    n = draw(st.integers(0, 12))
    # a valid partition of the n rows, then (often) made wrong
    cuts = sorted(draw(st.lists(st.integers(0, n), max_size=4, unique=True)))
    lengths = [b - a for a, b in zip([0, *cuts], [*cuts, n])]
    kind = draw(st.sampled_from(["valid"] * 3 + ["perturbed", "huge", "wrapping", "random"]))
    if kind == "perturbed" and lengths:
        i = draw(st.integers(0, len(lengths) - 1))
        lengths[i] += draw(st.integers(-3, 3))
    elif kind == "huge":
        lengths = lengths + [draw(st.sampled_from(HUGE))]
        if draw(st.booleans()):
            lengths[-1], lengths[0] = lengths[0], lengths[-1]
    elif kind == "wrapping":  # int64 sum wraps round to n (defect 1); the offsets then pass as running sums
        k = draw(st.integers(2, 4))
        big = draw(st.sampled_from([2**62, 2**63 - 1, 2**61 * 3, 2**63]))
        lengths = [big] * (k - 1)
        lengths.append((n - big * (k - 1)) % 2**64)
    elif kind == "random":
        lengths = draw(st.lists(st.one_of(st.integers(-3, 14), st.sampled_from(HUGE)), max_size=5))
    with np.errstate(over="ignore"):
        as_i64 = _as_dtype(lengths, "int64")
        running = np.r_[0, np.cumsum(as_i64)[:-1]].astype(np.int64) if len(lengths) else np.zeros(0, np.int64)
    offsets = [int(v) for v in running]
    okind = draw(
        st.sampled_from(
            ["running"] * (2 if kind in ("perturbed", "huge", "random") else 6) + ["perturbed", "random", "short"]
        )
    )
    if okind == "perturbed" and offsets:
        i = draw(st.integers(0, len(offsets) - 1))
        offsets[i] += draw(st.sampled_from([-1, 1, 2**62, -(2**62)]))
        offsets[i] = max(-(2**63), min(2**64 - 1, offsets[i]))
    elif okind == "random":
        offsets = draw(
            st.lists(
                st.one_of(st.integers(-3, 14), st.sampled_from(HUGE)), min_size=len(lengths), max_size=len(lengths)
            )
        )
    elif okind == "short" and offsets:
        offsets = offsets[:-1]
    len_dtype = draw(
        st.sampled_from(
            ["int64", "uint64"] * 4 + INT_DTYPES
            if kind == "wrapping"
            else ["int32", "int64"] * 4 + INT_DTYPES + OTHER_DTYPES
        )
    )
    off_dtype = draw(st.sampled_from(["int64"] * 6 + INT_DTYPES + OTHER_DTYPES))
    cols = {}
    # episode_idx / step_idx: absent, consistent with ep_len (when ep_len is a partition), or damaged
    partition = all(0 <= v <= n for v in lengths) and sum(lengths) == n
    episode_of_row = np.repeat(np.arange(len(lengths)), lengths) if partition else np.zeros(n, np.int64)
    starts = np.r_[0, np.cumsum(lengths)[:-1]].astype(np.int64) if partition and lengths else np.zeros(1, np.int64)
    for name in ("episode_idx", "step_idx"):
        ck = draw(
            st.sampled_from(["absent", "consistent", "consistent", "consistent", "damaged", "huge", "wrong-dtype"])
        )
        if ck == "absent":
            continue
        if name == "episode_idx":
            base = episode_of_row.tolist()
        else:  # 0, 1, ... in each episode, or from a per-episode first step (stable-worldmodel's recorder: 1)
            first = draw(st.sampled_from([0, 0, 1, 7, 2**62, 2**63 - 1]))
            base = (np.arange(n) - starts[episode_of_row]).tolist()
            base = [min(b + first, 2**63 - 1) for b in base]
        if ck == "damaged" and n:
            i = draw(st.integers(0, n - 1))
            base[i] += draw(st.sampled_from([-1, 1, 7]))
        if ck == "huge" and n:
            i = draw(st.integers(0, n - 1))
            base[i] = draw(st.sampled_from(HUGE))
        dtype = draw(st.sampled_from(OTHER_DTYPES + ["uint64", "int8"])) if ck == "wrong-dtype" else "int64"
        cols[name] = _as_dtype(base, dtype)
    return {
        "n": n,
        "ep_len": _as_dtype(lengths, len_dtype),
        "ep_offset": _as_dtype(offsets, off_dtype),
        "columns": cols,
    }


@settings(
    max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow]
)
@given(spec=index_columns())
@example(
    spec={
        "n": 8,
        "ep_len": np.array([2**62] * 3 + [2**62 + 8], np.int64),  # the reproduction
        "ep_offset": np.array([0, 2**62, -(2**63), -(2**62)], np.int64),
        "columns": {},
    }
)
def test_index_columns_load_consistently_or_raise_one_jlaw_error(spec, reader, tmp_path):
    n = spec["n"]
    path = tmp_path / "rec.h5"
    with h5py.File(path, "w") as f:
        f["ep_len"] = spec["ep_len"]
        f["ep_offset"] = spec["ep_offset"]
        f["action"] = np.zeros((n, 2), np.float32)
        f["pixels"] = np.zeros((n, 2, 2, 3), np.uint8)
        for k, v in spec["columns"].items():
            f[k] = v
    note(
        f"n={n} ep_len={spec['ep_len']!r} ep_offset={spec['ep_offset']!r} "
        f"columns={ {k: v for k, v in spec['columns'].items()} }"
    )
    got = reader.read(path)
    event(got["result"])
    note(json.dumps(got))
    assert got["result"] in ("ok", "JlawError"), f"{got['result']}: {got['detail']}\n{got.get('traceback', '')}"
    if got["result"] == "JlawError":
        assert str(path) in got["detail"] and "\n" not in got["detail"], got["detail"]
