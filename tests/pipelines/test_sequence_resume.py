"""``smooth SEQ --online --resume`` continues only the very run that was interrupted, keyed by content.

A run is interrupted (KeyboardInterrupt inside the online loop, after the first saved chunk); then each part of
the run key is changed in turn (a checkpoint file's bytes, an RGB image replaced with its size and mtime kept, a
list file, an option, the package version) and ``--resume`` must refuse, naming that part; with everything back
as it was, the resumed run must end where an uninterrupted run ends (poses within 1e-9 m and 1e-9 rad).
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sequences import private_copy  # noqa: E402

from jlaw_gtsam.core.errors import JlawError  # noqa: E402
from jlaw_gtsam.core.lie import se3_log  # noqa: E402
from jlaw_gtsam.pipelines import sequence as sq  # noqa: E402

OPTS = sq.SequenceOptions(solver="joint", online=True)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    w = private_copy(tmp_path_factory, "resume")
    whole = sq.smooth_sequence(w / "seq", w / "whole.h5", checkpoint=w / "ck", options=OPTS)
    assert whole["solve"]["resumed_at"] == 0
    return w


def _interrupt(w: Path, out: Path, monkeypatch) -> None:
    calls = {"n": 0}
    real = sq.IncrementalSmoother.step

    def flaky(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == sq.ONLINE_CHUNK + 3:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    with monkeypatch.context() as m:
        m.setattr(sq.IncrementalSmoother, "step", flaky)
        with pytest.raises(KeyboardInterrupt):
            sq.smooth_sequence(w / "seq", out, checkpoint=w / "ck", options=OPTS)
    assert (out.with_name(out.name + ".partial") / "online.npz").is_file() and not out.exists()


def _resume(w: Path, out: Path, options=OPTS) -> dict:
    return sq.smooth_sequence(w / "seq", out, checkpoint=w / "ck", options=options, resume=True)


def _pose_gap(a: Path, b: Path) -> tuple[float, float]:
    with h5py.File(a) as fa, h5py.File(b) as fb:
        pa, pb = fa["pose"][()], fb["pose"][()]
    d = np.array([se3_log(np.linalg.inv(x) @ y) for x, y in zip(pa, pb)])
    return float(np.abs(d[:, 3:]).max()), float(np.abs(d[:, :3]).max())


def _changed(path: Path, edit):
    """Apply ``edit(path)``, then put the old bytes and times back when the block ends."""

    class _Ctx:
        def __enter__(self):
            self.data, st = path.read_bytes(), path.stat()
            self.times = (st.st_atime_ns, st.st_mtime_ns)
            edit(path)
            return self

        def __exit__(self, *exc):
            path.write_bytes(self.data)
            os.utime(path, ns=self.times)

    return _Ctx()


def _sigma_edit(p: Path) -> None:
    """The issue's case: the checkpoint's calibrated sigmas changed in config.json (the weights untouched)."""
    cfg = json.loads(p.read_text())
    cfg["meta"]["sigmas"]["pred"] *= 2
    cfg["meta"]["sigmas"]["couple"] *= 2
    p.write_text(json.dumps(cfg))


def _same_size_same_mtime(p: Path) -> None:
    """Replace an image with other bytes of the same size and the same mtime (what a size+mtime key misses)."""
    st = p.stat()
    data = bytearray(p.read_bytes())
    data[-20] ^= 0xFF  # inside the PNG's last chunk: a different file of the same length
    p.write_bytes(bytes(data))
    os.utime(p, ns=(st.st_atime_ns, st.st_mtime_ns))


def test_resume_refuses_every_changed_part_of_the_key_then_ends_where_an_uninterrupted_run_ends(
    world, tmp_path, monkeypatch
):
    out = tmp_path / "o.h5"
    _interrupt(world, out, monkeypatch)
    rgb0 = sorted((world / "seq" / "rgb").iterdir())[3]
    cases = [
        (world / "ck" / "config.json", _sigma_edit, "another checkpoint"),
        (rgb0, _same_size_same_mtime, "another input"),
        (world / "seq" / "odometry.txt", lambda p: p.write_text(p.read_text() + "\n"), "another input"),
        (world / "seq" / "intrinsics.txt", lambda p: p.write_text(p.read_text() + "# a comment\n"), "another input"),
    ]
    for path, edit, needle in cases:
        if not path.is_file():
            continue
        with _changed(path, edit):
            with pytest.raises(JlawError, match=needle):
                _resume(world, out)
    with _changed(world / "ck" / "weights.safetensors", _same_size_same_mtime):  # one weight's last bytes
        with pytest.raises(JlawError, match="another checkpoint"):
            _resume(world, out)
    extra = world / "ck" / "notes.txt"  # every file of the checkpoint directory is in the key
    extra.write_text("a file added to the checkpoint\n")
    try:
        with pytest.raises(JlawError, match="another checkpoint"):
            _resume(world, out)
    finally:
        extra.unlink()
    with pytest.raises(JlawError, match="other options"):
        _resume(world, out, sq.SequenceOptions(solver="joint", online=True, relinearize_skip=3))
    with monkeypatch.context() as m:
        m.setattr(sq, "package_version", lambda: "0.0.0-other")
        with pytest.raises(JlawError, match="another jlaw_gtsam version"):
            _resume(world, out)
    s = _resume(world, out)  # everything as it was: the interrupted run goes on
    assert s["solve"]["resumed_at"] == sq.ONLINE_CHUNK
    trans, rot = _pose_gap(out, world / "whole.h5")
    # the issue asks for 1e-6 m; a resumed run replays the saved frames' iSAM2 steps, so it ends where an
    # uninterrupted run ends up to rounding (the earlier restart from the saved estimate in one update ended
    # 2e-7 m away on this sequence, so 1e-9 tells the two apart)
    assert trans < 1e-9 and rot < 1e-9, (trans, rot)
    with h5py.File(out) as a, h5py.File(world / "whole.h5") as b:
        assert np.allclose(a["online_pose"][()], b["online_pose"][()], rtol=0, atol=1e-9)


def test_a_finished_output_is_kept_only_for_the_same_content(world, tmp_path):
    out = tmp_path / "b.h5"
    opts = sq.SequenceOptions(solver="pose-graph")
    first = sq.smooth_sequence(world / "seq", out, checkpoint=world / "ck", options=opts)
    rgb = sorted((world / "seq" / "rgb").iterdir())[5]
    with _changed(rgb, _same_size_same_mtime):
        with pytest.raises(JlawError, match="another input"):
            sq.smooth_sequence(world / "seq", out, checkpoint=world / "ck", options=opts, resume=True)
    with _changed(world / "ck" / "config.json", _sigma_edit):
        with pytest.raises(JlawError, match="another checkpoint"):
            sq.smooth_sequence(world / "seq", out, checkpoint=world / "ck", options=opts, resume=True)
    assert sq.smooth_sequence(world / "seq", out, checkpoint=world / "ck", options=opts, resume=True) == first
