"""TUM RGB-D directories as they are downloaded: write one from the project's renderer, and read its streams.

A download (``rgbd_dataset_freiburg1_xyz``, or a Bonn RGB-D Dynamic sequence)
holds ``rgb/``, ``depth/``, ``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` and
``accelerometer.txt``, each list opening with three ``#`` lines; **no
odometry and no intrinsics file**. The three streams run on their own clocks:
rgb and depth at 30 Hz with the depth frame 10-30 ms off the colour frame
(a Kinect v1 does not synchronise them), ground truth at 100 Hz from motion
capture. Depth PNGs are 16-bit, 5000 units per metre, 0 where the sensor
gave nothing.

`export_tum` renders a stand-in room (`jlaw_gtsam.data.scenes`) into exactly
that layout: 640 x 480 with a published TUM calibration, every colour image
rendered at its own stamp and every depth image at its own (so a depth image
is seen from a pose 10-30 ms away from its colour image, as in the real
data), Kinect-like depth (`kinect_depth`: axial noise growing with the square
of the distance, disparity quantisation, no reading outside 0.5-8 m, holes
along depth edges and in blobs), a few dropped frames in each stream, and
ground truth sampled from the camera path at 100 Hz on its own stamps.

`read_depth_stream` reads every line of ``depth.txt`` (not only those that
associate with an RGB frame: frame-to-frame odometry runs on the depth
stream), and `check_inside` refuses a list whose paths leave the directory.
"""

from __future__ import annotations

import math
import os
import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import write_json_atomic
from jlaw_gtsam.data.camera import TUM_CAMERAS, TUM_SIZE
from jlaw_gtsam.data.tum import DEFAULT_DEPTH_SCALE, format_stamp, pose_to_tum, read_image_list

#: Kinect v1 axial noise sigma(z) = a + b (z - c)^2 [m] (Nguyen, Izadi, Lovell 2012)
AXIAL_NOISE = (0.0012, 0.0019, 0.4)
#: Kinect v1 disparity: z = BASELINE_FOCAL / d, d in 1/8 pixel units (75 mm baseline, 580 px focal length)
BASELINE_FOCAL = 0.075 * 580.0
DISPARITY_STEP = 1.0 / 8.0
DEPTH_RANGE = (0.5, 8.0)  # OpenNI reports up to ~8-10 m (noisy and coarse out there)
#: stream clocks of a download: colour / depth at 30 Hz, ground truth at 100 Hz
RGB_HZ, GT_HZ = 30.0, 100.0
DEPTH_OFFSET = (0.010, 0.030)
DROP_RATE = (0.004, 0.01)  # fraction of rgb / depth frames a recording loses
TIME_ORIGIN = 1_305_031_102.0  # near TUM fr1's stamps


def sequence_dir_name(camera: str, name: str) -> str:
    """``rgbd_dataset_freiburg1_<name>``: the name TUM gives a download (and camera detection reads)."""
    return f"rgbd_dataset_freiburg{camera[-1]}_{name}"


def _box_mean(a: np.ndarray, r: int) -> np.ndarray:
    """Mean over a (2r+1)^2 window (edges replicated), by cumulative sums."""
    p = np.pad(a, r, mode="edge")
    c = np.cumsum(np.cumsum(p, 0), 1)
    c = np.pad(c, ((1, 0), (1, 0)))
    k = 2 * r + 1
    return (c[k:, k:] - c[:-k, k:] - c[k:, :-k] + c[:-k, :-k]) / (k * k)


def kinect_depth(z: np.ndarray, rng: np.random.Generator, *, quantize: bool = True) -> np.ndarray:
    """What a Kinect v1 reports for the true depth ``z`` (metres, 0 = nothing): noise, quantisation, holes."""
    z = np.asarray(z, np.float64)
    h, w = z.shape
    a, b, c = AXIAL_NOISE
    out = z + (a + b * (z - c) ** 2) * rng.standard_normal(z.shape)
    if quantize:  # disparity in 1/8 px steps: the staircase real depth images show at a distance
        d = BASELINE_FOCAL / np.maximum(out, 1e-3)
        out = BASELINE_FOCAL / np.maximum(np.round(d / DISPARITY_STEP) * DISPARITY_STEP, 1e-6)
    bad = (z <= DEPTH_RANGE[0]) | (z >= DEPTH_RANGE[1])
    # depth edges: the projector's shadow and the correlation window lose the pixels along a jump
    zz = np.where(z > 0, z, 0.0)
    jump = np.zeros_like(bad)
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        s = np.roll(np.roll(zz, dy, 0), dx, 1)
        jump |= np.abs(zz - s) > 0.05 * np.maximum(zz, s)
    jump = _box_mean(jump.astype(float), 1) > 0
    bad |= jump & (rng.random(z.shape) < 0.8)
    # blobs: low-frequency dropouts (dark or shiny surfaces)
    coarse = rng.random((h // 16 + 2, w // 16 + 2))
    field = np.kron(coarse, np.ones((16, 16)))[:h, :w]
    bad |= _box_mean(field, 6) < 0.2
    bad |= rng.random(z.shape) < 0.005
    return np.where(bad, 0.0, out).astype(np.float32)


@dataclass(frozen=True)
class ExportOptions:
    frames: int = 600
    width: int = TUM_SIZE[0]
    height: int = TUM_SIZE[1]
    camera: str = "fr1"
    supersample: int = 1
    noise: bool = True
    quantize: bool = True
    drops: bool = True


def _stamps(rng: np.random.Generator, n: int, hz: float, start: float, jitter: float) -> np.ndarray:
    t = start + np.arange(n) / hz + jitter * rng.standard_normal(n)
    return np.maximum.accumulate(t + np.arange(n) * 1e-7)  # strictly increasing


def _keep(rng: np.random.Generator, n: int, rate: float) -> np.ndarray:
    keep = rng.random(n) >= rate
    keep[:2] = keep[-2:] = True
    return keep


def _header(kind: str, bag: str, columns: str) -> list[str]:
    return [f"# {kind}", f"# file: '{bag}'", f"# {columns}"]


def export_tum(
    parent: str | os.PathLike,
    *,
    name: str | None = None,
    seed: int = 0,
    index: int = 0,
    options: ExportOptions = ExportOptions(),
    layout: str = "shared-room",
    progress: Callable[[int], None] | None = None,
    threads: int = 2,
) -> Path:
    """Render scene ``index`` of ``seed`` as a TUM download into ``parent/rgbd_dataset_freiburgN_<name>``.

    Written into a hidden sibling and renamed when complete. Returns the directory.
    """
    from concurrent.futures import ThreadPoolExecutor

    from PIL import Image

    from jlaw_gtsam.data.scenes import Intrinsics, RoomRenderer, make_room

    o = options
    if o.camera not in TUM_CAMERAS:
        raise JlawError(f"--camera must be one of {', '.join(TUM_CAMERAS)}, got {o.camera!r}")
    if o.frames < 2:
        raise JlawError(f"--frames must be at least 2, got {o.frames}")
    if o.width < 16 or o.height < 16 or o.supersample < 1:
        raise JlawError(f"image size must be at least 16 x 16 and supersample positive, got {o.width}x{o.height}")
    name = name or f"jlaw{seed}_{index}"
    if not name.replace("_", "").replace("-", "").isalnum():
        raise JlawError(f"--name {name!r}: letters, digits, '_' and '-' only")
    par = Path(parent)
    if not par.is_dir():
        raise JlawError(f"output directory {par} does not exist")
    out = par / sequence_dir_name(o.camera, name)
    if out.exists():
        raise JlawError(f"{out} already exists")
    fx, fy, cx, cy = TUM_CAMERAS[o.camera]
    sx, sy = o.width / TUM_SIZE[0], o.height / TUM_SIZE[1]
    intr = Intrinsics(o.width, o.height, fx * sx, fy * sy, (cx + 0.5) * sx - 0.5, (cy + 0.5) * sy - 0.5)
    room = make_room(seed, index, layout)
    rng = np.random.default_rng(np.random.SeedSequence([seed, index, 43]))
    rgb_t = _stamps(rng, o.frames, RGB_HZ, TIME_ORIGIN + 0.01 * rng.random(), 0.0005)
    depth_t = rgb_t + rng.uniform(*DEPTH_OFFSET, o.frames)
    rgb_keep = _keep(rng, o.frames, DROP_RATE[0] if o.drops else 0.0)
    depth_keep = _keep(rng, o.frames, DROP_RATE[1] if o.drops else 0.0)
    span = (rgb_t[0] - 0.3, depth_t[-1] + 0.3)
    n_gt = int((span[1] - span[0]) * GT_HZ)
    gt_t = _stamps(rng, n_gt, GT_HZ, span[0] + 0.0037, 0.0002)
    gt_poses = room.camera_poses(gt_t - TIME_ORIGIN)
    bag = f"{out.name}.bag"
    tmp = par / f".{out.name}.partial"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "rgb").mkdir(parents=True)
    (tmp / "depth").mkdir()
    pool = ThreadPoolExecutor(max_workers=max(1, int(threads)))
    pending = []

    def save(path: Path, array: np.ndarray) -> None:
        Image.fromarray(array).save(path, format="PNG", compress_level=1)

    try:
        rr = RoomRenderer(room, intr, supersample=o.supersample)
        try:
            for k in range(o.frames):
                if rgb_keep[k]:
                    t = float(rgb_t[k] - TIME_ORIGIN)
                    rgb, _ = rr.render(room.camera_pose(t), t)
                    if o.noise:
                        rgb = np.clip(rgb + rng.normal(0, 2.0, rgb.shape), 0, 255).astype(np.uint8)
                    pending.append(pool.submit(save, tmp / "rgb" / f"{format_stamp(rgb_t[k])}.png", rgb))
                if depth_keep[k]:
                    t = float(depth_t[k] - TIME_ORIGIN)
                    _, z = rr.render(room.camera_pose(t), t)
                    z = kinect_depth(z, rng, quantize=o.quantize) if o.noise else z
                    d16 = np.round(np.clip(z, 0, 65535 / DEFAULT_DEPTH_SCALE) * DEFAULT_DEPTH_SCALE).astype(np.uint16)
                    pending.append(pool.submit(save, tmp / "depth" / f"{format_stamp(depth_t[k])}.png", d16))
                if len(pending) > 32:
                    for f in pending[:16]:
                        f.result()
                    pending = pending[16:]
                if progress is not None:
                    progress(k + 1)
        finally:
            rr.close()
        for f in pending:
            f.result()
        lines = _header("color images", bag, "timestamp filename")
        lines += [f"{format_stamp(t)} rgb/{format_stamp(t)}.png" for t in rgb_t[rgb_keep]]
        (tmp / "rgb.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        lines = _header("depth maps", bag, "timestamp filename")
        lines += [f"{format_stamp(t)} depth/{format_stamp(t)}.png" for t in depth_t[depth_keep]]
        (tmp / "depth.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        lines = _header("ground truth trajectory", bag, "timestamp tx ty tz qx qy qz qw")
        lines += [f"{t:.4f} " + " ".join(f"{v:.4f}" for v in pose_to_tum(T)) for t, T in zip(gt_t, gt_poses)]
        (tmp / "groundtruth.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        acc_t = rgb_t[::1]
        lines = _header("accelerometer data", bag, "timestamp ax ay az")
        for t in acc_t:  # specific force of a resting sensor (gravity only), in the camera frame
            R = room.camera_pose(float(t - TIME_ORIGIN))[:3, :3]
            a = R.T @ np.array([0.0, 0.0, 9.81])
            lines.append(f"{format_stamp(t)} {a[0]:.6f} {a[1]:.6f} {a[2]:.6f}")
        (tmp / "accelerometer.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        os.replace(tmp, out)
    except BaseException:
        pool.shutdown(wait=True, cancel_futures=True)
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    pool.shutdown(wait=True)
    return out


def write_export_info(out: Path, path: str | os.PathLike, info: dict) -> None:
    """What was exported (kept outside the sequence directory: a download has no such file)."""
    write_json_atomic(path, {"sequence": str(out), **info})


# ---------------------------------------------------------------- reading


def check_inside(root: str | os.PathLike, list_path: str | os.PathLike) -> None:
    """Refuse a list file whose image paths leave ``root`` (``../x.png``, ``/abs/x.png``, a link outside)."""
    root = Path(root).resolve()
    lf = read_image_list(list_path, check_files=False)
    for k, (rel,) in enumerate(lf.fields):
        target = (lf.path.parent / rel).resolve()
        if os.path.isabs(rel) or root not in target.parents:
            raise JlawError(f"{lf.where(k)}: {rel!r} points outside the sequence directory {root}")


@dataclass
class DepthStream:
    """Every depth image of ``depth.txt``, in order: stamps and files."""

    stamps: np.ndarray  # (M,)
    files: list[Path]
    scale: float = DEFAULT_DEPTH_SCALE

    def __len__(self) -> int:
        return len(self.stamps)

    def read(self, k: int) -> np.ndarray:
        from jlaw_gtsam.data.tum import read_depth

        return read_depth(self.files[k], self.scale)


def read_depth_stream(root: str | os.PathLike, scale: float = DEFAULT_DEPTH_SCALE) -> DepthStream:
    """The depth stream of a TUM directory (every line of depth.txt; a missing file fails when it is read)."""
    root = Path(root)
    path = root / "depth.txt"
    check_inside(root, path)
    lf = read_image_list(path, check_files=False, what="depth list")
    if len(lf.stamps) < 2:
        raise JlawError(f"{path}: odometry needs at least 2 depth images, found {len(lf.stamps)}")
    return DepthStream(lf.stamps, [root / f[0] for f in lf.fields], float(scale))


def stream_fingerprint(root: str | os.PathLike, names=("rgb.txt", "depth.txt")) -> str:
    """sha256 of the list files and of every depth image's bytes: the content the odometry is computed from."""
    import hashlib

    root = Path(root)
    h = hashlib.sha256()
    for name in names:
        p = root / name
        h.update(name.encode() + b"\0")
        h.update(p.read_bytes() if p.is_file() else b"")
    stream = read_depth_stream(root)
    for f in stream.files:
        try:
            with open(f, "rb") as fh:
                h.update(hashlib.sha256(fh.read()).digest())
        except OSError:
            h.update(b"missing")
    return h.hexdigest()


def interpolate_poses(stamps: np.ndarray, poses: np.ndarray, query: np.ndarray) -> np.ndarray:
    """Poses at ``query`` stamps, linear in translation and geodesic in rotation between the two neighbours
    (constant-velocity extrapolation past either end)."""
    from jlaw_gtsam.core.lie import relative, se3_exp, se3_log

    stamps = np.asarray(stamps, float)
    out = np.empty((len(query), 4, 4))
    for n, t in enumerate(np.asarray(query, float)):
        j = int(np.clip(np.searchsorted(stamps, t) - 1, 0, len(stamps) - 2))
        a = (t - stamps[j]) / (stamps[j + 1] - stamps[j])
        if math.isclose(a, 0.0, abs_tol=1e-12):
            out[n] = poses[j]
            continue
        xi = se3_log(relative(poses[j], poses[j + 1]))
        # translation linear: interpolate R geodesically, t linearly (not the screw motion)
        T = np.eye(4)
        T[:3, :3] = (poses[j] @ se3_exp(np.r_[a * xi[:3], 0, 0, 0]))[:3, :3]
        T[:3, 3] = (1 - a) * poses[j][:3, 3] + a * poses[j + 1][:3, 3]
        out[n] = T
    return out


__all__ = [
    "export_tum",
    "ExportOptions",
    "kinect_depth",
    "sequence_dir_name",
    "check_inside",
    "DepthStream",
    "read_depth_stream",
    "stream_fingerprint",
    "interpolate_poses",
    "write_export_info",
]
