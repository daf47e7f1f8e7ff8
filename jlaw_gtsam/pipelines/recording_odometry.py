"""Odometry and intrinsics for a recording as downloaded (no ``odometry.txt``, no intrinsics file).

`with_computed_odometry` is the hook `jlaw smooth SEQ` and `jlaw train tum SEQ...` call on a loaded
`jlaw_gtsam.data.sequence.Sequence`:

- **camera**: ``--camera`` (`jlaw_gtsam.data.camera.parse_camera`), else the directory's own intrinsics file,
  else the TUM calibration named by the directory (``rgbd_dataset_freiburg1_*``), else an error naming
  ``--camera`` (only when the odometry has to be computed: a sequence with ``odometry.txt`` and no camera
  just gets no pose loops, as before);
- **odometry** when ``odometry.txt`` is absent: `jlaw_gtsam.slam.rgbd_odometry.depth_odometry` over every
  image of ``depth.txt`` (the depth stream has its own clock), its poses interpolated to the RGB stamps
  (`interpolate_poses`), one relative pose per consecutive pair of RGB frames; the covariance of an RGB
  step is the sum of the depth steps' covariances weighted by the share of each depth interval the RGB
  interval covers (the small-step approximation: no adjoint between neighbouring steps), its sigmas scaled
  per axis by `COVARIANCE_INFLATION`; a failed depth step (the constant-velocity prediction,
  `FAILED_SIGMA`) makes its RGB steps wide;
- **bad input**: a list whose paths leave the directory is refused; a depth image that cannot be read
  (missing, corrupt, another size, almost empty) is skipped by the odometry, counted and reported, and
  dropped from the frames the loop verifier may read (`Sequence.depth_files` and `depth_stream_files`);
- **cache**: the depth-stamp odometry is saved as ``CACHE_DIR/NAME.odometry-KEY.npz`` (``CACHE_DIR`` is
  the directory of the output: never the input directory), KEY the sha256 of the lists, every depth
  image's bytes, the intrinsics, the depth scale, the options and `VERSION`; a second run with the same
  input reads it back. A JSON report of the failed steps sits beside it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import relative
from jlaw_gtsam.data.camera import resolve_camera
from jlaw_gtsam.data.sequence import Sequence
from jlaw_gtsam.data.tum_download import check_inside, interpolate_poses, read_depth_stream, stream_fingerprint
from jlaw_gtsam.slam.rgbd_odometry import OdometryOptions, StreamOdometry, depth_odometry

#: bump when the odometry's output changes for the same input (invalidates caches)
VERSION = 2
#: per-axis factors (rad x3, m x3 of GTSAM's tangent) on the sigmas of a step that aligned: the Gauss-Newton
#: covariance assumes independent pixels and is too confident. Measured on the training directory of
#: docs/sequences.md (seed 0 scene 0, 300 frames; not on the evaluated ones): the RMS of the step error over
#: its sigma, per axis, against ground truth interpolated to the RGB stamps
COVARIANCE_INFLATION = (3.0, 6.5, 1.6, 10.0, 3.4, 5.0)
Say = Callable[[str], None]


def rgb_steps(odo: StreamOdometry, rgb_stamps: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(relatives (N-1, 4, 4), covariances (N-1, 6, 6), ok (N-1,)) between consecutive RGB stamps."""
    t = np.asarray(rgb_stamps, float)
    P = interpolate_poses(odo.stamps, odo.poses, t)
    rel = np.stack([relative(P[k], P[k + 1]) for k in range(len(t) - 1)])
    s = odo.stamps
    lo = np.r_[-np.inf, s[1:-1]]  # depth step j covers [s_j, s_j+1]; the first and last extend outwards
    hi = np.r_[s[1:-1], np.inf]
    length = s[1:] - s[:-1]
    covs = np.zeros((len(t) - 1, 6, 6))
    ok = np.ones(len(t) - 1, bool)
    for k in range(len(t) - 1):
        a, b = t[k], t[k + 1]
        share = np.clip(np.minimum(b, hi) - np.maximum(a, lo), 0.0, None) / length
        j = np.nonzero(share > 0)[0]
        covs[k] = np.tensordot(share[j], odo.covariances[j], axes=1)
        ok[k] = bool(odo.ok[j].all())
    return rel, covs, ok


def _save(path: Path, odo: StreamOdometry) -> None:
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(
        tmp,
        stamps=odo.stamps,
        frames=odo.frames,
        poses=odo.poses,
        relatives=odo.relatives,
        covariances=odo.covariances,
        ok=odo.ok,
        reasons=np.asarray(odo.reasons, dtype="U200").reshape(-1),
        skipped_frames=np.asarray([k for k, _ in odo.skipped], np.int64),
        skipped_why=np.asarray([w for _, w in odo.skipped], dtype="U400").reshape(-1),
        seconds=np.float64(odo.seconds),
    )
    os.replace(tmp, path)


def _load(path: Path) -> StreamOdometry | None:
    try:
        with np.load(path) as f:
            return StreamOdometry(
                stamps=f["stamps"],
                frames=f["frames"],
                poses=f["poses"],
                relatives=f["relatives"],
                covariances=f["covariances"],
                ok=f["ok"],
                reasons=[str(r) for r in f["reasons"]],
                skipped=[(int(k), str(w)) for k, w in zip(f["skipped_frames"], f["skipped_why"])],
                seconds=float(f["seconds"]),
            )
    except (OSError, KeyError, ValueError):
        return None  # unreadable cache: recompute


def with_computed_odometry(
    seq: Sequence,
    *,
    cache_dir: str | os.PathLike,
    camera: str | None = None,
    options: OdometryOptions = OdometryOptions(),
    say: Say | None = None,
    progress: bool = False,
) -> Sequence:
    """``seq`` with a camera (see the module docstring) and, without ``odometry.txt``, the odometry computed
    from its depth stream (``odometry_covariance`` and ``odometry_info`` set). Never writes into ``seq.root``."""
    say = say or (lambda m: None)
    root = seq.root
    if seq.odometry is not None:
        if camera is None and seq.camera is not None:
            return seq
        try:
            cam, scale, where = resolve_camera(root, camera, seq.camera, seq.depth_scale)
        except JlawError:
            if camera is not None:
                raise
            return seq  # odometry.txt and no intrinsics: smoothing without pose loops, as before
        say(f"{seq.name}: camera {where}")
        return dataclasses.replace(seq, camera=cam, depth_scale=scale)
    if not (root / "depth.txt").is_file():
        raise JlawError(
            f"{root}: no odometry.txt and no depth.txt: the motion between frames can be neither read nor computed"
        )
    check_inside(root, root / "rgb.txt")
    check_inside(root, root / "depth.txt")
    cam, scale, where = resolve_camera(root, camera, seq.camera, seq.depth_scale if seq.camera else None)
    stream = read_depth_stream(root, scale)
    cache_dir = Path(cache_dir).resolve()
    if cache_dir == root.resolve() or root.resolve() in cache_dir.parents:
        raise JlawError(f"{cache_dir}: the odometry cache must not be written into the input sequence")
    key_blob = json.dumps(
        {
            "content": stream_fingerprint(root),
            "K": cam.K.tolist(),
            "size": [cam.width, cam.height],
            "scale": scale,
            "options": options.key(),
            "version": VERSION,
        },
        sort_keys=True,
    )
    key = hashlib.sha256(key_blob.encode()).hexdigest()[:16]
    cache = cache_dir / f"{seq.name}.odometry-{key}.npz"
    odo = _load(cache) if cache.is_file() else None
    size = None
    for k in range(len(stream)):  # the stored image size (the intrinsics are scaled to it)
        try:
            size = stream.read(k).shape
            break
        except JlawError:
            continue
    if size is None:
        raise JlawError(f"{root / 'depth.txt'}: no depth image can be read")
    K = cam.for_image(size[1], size[0]).K
    if odo is not None:
        say(f"{seq.name}: odometry read from the cache {cache}")
    else:
        say(f"{seq.name}: no odometry.txt: computing depth odometry over {len(stream)} depth images (camera {where})")
        tick = max(1, len(stream) // 10)

        def prog(k):
            if progress and k % tick == 0:
                say(f"  odometry {k}/{len(stream)}")

        odo = depth_odometry(stream.read, stream.stamps, K, options, progress=prog)
        _save(cache, odo)
        say(f"{seq.name}: depth odometry in {odo.seconds:.1f} s ({1000 * odo.seconds / len(stream):.0f} ms a frame)")
    rel, covs, ok = rgb_steps(odo, seq.timestamps)
    D = np.diag(COVARIANCE_INFLATION)
    covs[ok] = D @ covs[ok] @ D
    report = odo.report()
    info = {
        "source": f"computed from depth.txt (camera {where})",
        "key": key,
        "cache": str(cache),
        "depth_frames": len(stream),
        "failed_steps": odo.failed,
        "skipped_frames": len(odo.skipped),
        "rgb_steps_with_a_failed_depth_step": int((~ok).sum()),
        "seconds": odo.seconds,
        "report": report,
    }
    tmp = cache.with_name(cache.name[: -len(".npz")] + ".json.tmp")
    tmp.write_text(json.dumps(info, indent=2), encoding="utf-8")
    os.replace(tmp, cache.with_name(cache.name[: -len(".npz")] + ".json"))
    what = " (a failed step is the constant-velocity step with a wide sigma)" if odo.failed else ""
    say(
        f"{seq.name}: depth odometry: {odo.failed} failed step(s) of {len(odo.relatives)}, {len(odo.skipped)} "
        f"skipped depth image(s){what}"
    )
    for line in report[:10]:
        say(f"  {line}")
    if len(report) > 10:
        say(f"  ... {len(report) - 10} more in {cache.with_suffix('.json')}")
    depth_files, stream_files = seq.depth_files, seq.depth_stream_files
    if odo.skipped:
        bad = {stream.files[k].resolve() for k, _ in odo.skipped}
        if depth_files is not None:
            depth_files = [None if (f is not None and f.resolve() in bad) else f for f in depth_files]
        if stream_files is not None:
            stream_files = [None if (f is not None and f.resolve() in bad) else f for f in stream_files]
    return dataclasses.replace(
        seq,
        odometry=rel,
        odometry_covariance=covs,
        odometry_info=info,
        camera=cam,
        depth_scale=scale,
        depth_files=depth_files,
        depth_stream_files=stream_files,
    )


__all__ = ["with_computed_odometry", "rgb_steps", "VERSION", "COVARIANCE_INFLATION"]
