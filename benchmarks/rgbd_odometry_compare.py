"""Frame-to-frame odometry on TUM-download directories: ours (`slam/rgbd_odometry.py`) and Open3D's side by side.

    python benchmarks/rgbd_odometry_compare.py DIR [DIR...] [--frames N] [--camera fr1] [--no-open3d]
        [--open3d-8m] [--cache CACHE_DIR] [--json OUT]

Both run on the same frames: the RGB frames that have a depth image within 0.02 s (TUM's associate.py), in
order. Open3D 0.20 (``pip install open3d-cpu``; needs Debian's ``libusb-1.0-0``) gets each associated
(rgb, depth) pair and `compute_rgbd_odometry` with its defaults (hybrid term, `OdometryOption()`), from the
identity (``--open3d-8m`` adds a run with its depth cut-offs, 3 m in `create_from_color_and_depth` and 4 m
in `OdometryOption`, raised to 8 m: the rooms here reach past 3 m); ours gets the depth stream and
interpolates its poses to the same RGB stamps (with ``--cache``, through
`jlaw_gtsam.pipelines.recording_odometry` exactly as `jlaw smooth` computes it, reusing its cache). Per
method it prints
the per-step translation error (RPE over one frame: RMSE and median, mm), the rotation RPE (deg), the ATE of
the chained steps after SE(3) alignment (m; evo_ape -a's definition) and the milliseconds per frame.
Ground truth is the 100 Hz groundtruth.txt interpolated to the RGB stamps.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.lie import relative
from jlaw_gtsam.data.camera import resolve_camera
from jlaw_gtsam.data.tum import associate, read_image_list, read_trajectory
from jlaw_gtsam.data.tum_download import interpolate_poses, read_depth_stream
from jlaw_gtsam.eval.metrics import umeyama_alignment
from jlaw_gtsam.eval.rpe import relative_errors
from jlaw_gtsam.slam.rgbd_odometry import OdometryOptions, depth_odometry


def metrics(est: np.ndarray, gt: np.ndarray) -> dict:
    te, re = relative_errors(est, gt, 1)
    rot, tr, _ = umeyama_alignment(est[:, :3, 3], gt[:, :3, 3])
    err = np.linalg.norm((rot @ est[:, :3, 3].T).T + tr - gt[:, :3, 3], axis=1)
    return {
        "rpe_mm": 1000 * float(np.sqrt(np.mean(te**2))),
        "rpe_median_mm": 1000 * float(np.median(te)),
        "rpe_deg": float(np.sqrt(np.mean(re**2))),
        "ate_m": float(np.sqrt(np.mean(err**2))),
    }


def frames_of(root: Path, limit: int | None):
    rgb = read_image_list(root / "rgb.txt")
    dl = read_image_list(root / "depth.txt")
    pairs = associate(rgb.stamps, dl.stamps, 0.02)
    if limit:
        pairs = pairs[:limit]
    return rgb, dl, pairs


def ours(root: Path, K, scale, rgb_stamps, depth_limit_stamp, opts: OdometryOptions) -> tuple[np.ndarray, dict]:
    stream = read_depth_stream(root, scale)
    m = int(np.searchsorted(stream.stamps, depth_limit_stamp, side="right")) + 1
    t0 = time.perf_counter()
    odo = depth_odometry(stream.read, stream.stamps[:m], K, opts)
    sec = time.perf_counter() - t0
    P = interpolate_poses(odo.stamps, odo.poses, rgb_stamps)
    return P, {
        "seconds": sec,
        "ms_per_frame": 1000 * sec / len(odo.stamps),
        "failed": odo.failed,
        "skipped": len(odo.skipped),
    }


def ours_cached(root: Path, camera, cache: Path, rgb_index) -> tuple[np.ndarray, dict]:
    from jlaw_gtsam.core.lie import dead_reckon
    from jlaw_gtsam.data.sequence import load_sequence
    from jlaw_gtsam.pipelines.recording_odometry import with_computed_odometry

    seq = with_computed_odometry(load_sequence(root, require_odometry=False), cache_dir=cache, camera=camera)
    P = dead_reckon(np.eye(4), seq.odometry)[rgb_index]
    info = seq.odometry_info
    return P, {
        "seconds": info["seconds"],
        "ms_per_frame": 1000 * info["seconds"] / info["depth_frames"],
        "failed": info["failed_steps"],
        "skipped": info["skipped_frames"],
    }


def open3d_chain(root: Path, K, scale, rgb, dl, pairs, far: float | None = None) -> tuple[np.ndarray, dict]:
    import open3d as o3d

    w = h = None
    images = []
    for i, j in pairs:
        c = o3d.io.read_image(str(root / rgb.fields[i][0]))
        d = o3d.io.read_image(str(root / dl.fields[j][0]))
        kw = {} if far is None else {"depth_trunc": far}
        images.append(o3d.geometry.RGBDImage.create_from_color_and_depth(c, d, depth_scale=scale, **kw))
        w, h = np.asarray(d).shape[1], np.asarray(d).shape[0]
    intr = o3d.camera.PinholeCameraIntrinsic(w, h, K[0, 0], K[1, 1], K[0, 2], K[1, 2])
    opt = o3d.pipelines.odometry.OdometryOption()
    if far is not None:
        opt.depth_max = far
    jac = o3d.pipelines.odometry.RGBDOdometryJacobianFromHybridTerm()
    P = [np.eye(4)]
    fails = 0
    t0 = time.perf_counter()
    for k in range(1, len(images)):
        ok, T, _ = o3d.pipelines.odometry.compute_rgbd_odometry(images[k], images[k - 1], intr, np.eye(4), jac, opt)
        if not ok:
            fails += 1
            T = np.eye(4)
        P.append(P[-1] @ np.asarray(T))  # T maps frame k's points into frame k-1: T_{k-1}^-1 T_k
    sec = time.perf_counter() - t0
    return np.stack(P), {"seconds": sec, "ms_per_frame": 1000 * sec / max(1, len(images) - 1), "failed": fails}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--frames", type=int, help="first N associated frames only")
    ap.add_argument("--camera", help="fr1|fr2|fr3|FILE|fx,fy,cx,cy (default: from the directory name)")
    ap.add_argument("--no-open3d", action="store_true")
    ap.add_argument("--no-ours", action="store_true", help="Open3D only")
    ap.add_argument("--open3d-8m", action="store_true", help="also Open3D with its depth cut-offs at 8 m")
    ap.add_argument("--cache", metavar="DIR", help="ours as jlaw smooth computes it (whole stream), cached in DIR")
    ap.add_argument("--json", metavar="OUT.json")
    a = ap.parse_args(argv)
    rows = []
    for d in a.dirs:
        root = Path(d)
        cam, scale, _ = resolve_camera(root, a.camera)
        K = cam.K
        rgb, dl, pairs = frames_of(root, a.frames)
        stamps = rgb.stamps[[i for i, _ in pairs]]
        gt_t, gt_p = read_trajectory(root / "groundtruth.txt")
        G = interpolate_poses(gt_t, gt_p, stamps)
        G = np.stack([relative(G[0], g) for g in G])
        if a.no_ours:
            pass
        elif a.cache and not a.frames:
            P, info = ours_cached(root, a.camera, Path(a.cache), [i for i, _ in pairs])
        else:
            P, info = ours(root, K, scale, stamps, dl.stamps[pairs[-1][1]], OdometryOptions())
        if not a.no_ours:
            rows.append({"dir": root.name, "method": "ours", "frames": len(stamps), **metrics(P, G), **info})
            print(json.dumps(rows[-1]), flush=True)
        if not a.no_open3d:
            P, info = open3d_chain(root, K, scale, rgb, dl, pairs)
            rows.append(
                {"dir": root.name, "method": "open3d-hybrid-default", "frames": len(stamps), **metrics(P, G), **info}
            )
            print(json.dumps(rows[-1]), flush=True)
        if a.open3d_8m:
            P, info = open3d_chain(root, K, scale, rgb, dl, pairs, far=8.0)
            rows.append(
                {"dir": root.name, "method": "open3d-hybrid-8m", "frames": len(stamps), **metrics(P, G), **info}
            )
            print(json.dumps(rows[-1]), flush=True)
    print(
        f"{'directory':<40} {'method':<22} {'frames':>6} {'RPE mm':>7} {'med mm':>7} {'RPE deg':>7} "
        f"{'ATE m':>7} {'ms/frame':>8} {'failed':>6}"
    )
    for r in rows:
        print(
            f"{r['dir']:<40} {r['method']:<22} {r['frames']:>6} {r['rpe_mm']:>7.2f} {r['rpe_median_mm']:>7.2f} "
            f"{r['rpe_deg']:>7.3f} {r['ate_m']:>7.3f} {r['ms_per_frame']:>8.0f} {r['failed']:>6}"
        )
    if a.json:
        Path(a.json).write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
