"""A recorded sequence to smooth or train on: every frame of ``rgb.txt``, with odometry, optional depth and poses.

Unlike `jlaw_gtsam.data.tum.load_tum` (which keeps only the frames that have a
ground-truth pose), a `Sequence` holds **every line of rgb.txt**: smoothing
writes one pose per RGB frame, and a user's own recording may have no ground
truth at all. The directory holds

- ``rgb.txt`` (required): ``timestamp relpath`` per frame;
- ``odometry.txt``: ``t_from t_to tx ty tz qx qy qz qw``, the measured pose of
  frame ``t_to`` in the camera frame of ``t_from`` (``T_from^-1 T_to``), one
  line per consecutive pair of RGB frames (stamps within ``max_difference``);
- ``groundtruth.txt`` (optional): ``timestamp tx ty tz qx qy qz qw``
  (camera-to-world), associated with the RGB stamps as TUM's associate.py does;
  frames without a pose within ``max_difference`` have ``gt_mask`` False;
- ``depth.txt`` (optional): depth images associated with the RGB stamps, in
  ``depth_scale`` units per metre (5000 unless ``scene.json`` says otherwise);
  ``depth_files`` one to one as associate.py does, and ``nearest_depth`` the
  nearest image within `LOOP_DEPTH_TOLERANCE` (what the loop verifier reads);
- camera intrinsics for depth (optional): ``scene.json``'s ``intrinsics``
  (written by ``jlaw scenes generate``) or ``intrinsics.txt`` with one data line
  ``fx fy cx cy [width height]`` in pixels of the stored images.

Numpy and Pillow only.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.tum import (
    DEFAULT_DEPTH_SCALE,
    DEFAULT_MAX_DIFFERENCE,
    associate,
    read_depth,
    read_image_list,
    read_relative_poses,
    read_rgb,
    read_trajectory,
)

#: the loop verifier reads the depth image nearest an RGB frame up to this far in time [s] (1.5 frames at 30 Hz;
#: the pose difference between the two stamps is corrected through the odometry)
LOOP_DEPTH_TOLERANCE = 0.05
SEQUENCE_FILES = ("rgb.txt", "odometry.txt", "groundtruth.txt", "depth.txt", "intrinsics.txt", "scene.json")


@dataclass(frozen=True)
class Camera:
    """Pinhole intrinsics in pixels of the stored images (width/height 0 when not given)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def for_image(self, width: int, height: int) -> Camera:
        """The intrinsics for images of ``width`` x ``height`` (scaled when the file gave another size)."""
        if not self.width or (self.width, self.height) == (width, height):
            return Camera(self.fx, self.fy, self.cx, self.cy, width, height)
        sx, sy = width / self.width, height / self.height
        return Camera(self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5, width, height)


@dataclass
class Sequence:
    """Every RGB frame of a sequence directory; see the module docstring."""

    root: Path
    timestamps: np.ndarray  # (N,) the stamps of rgb.txt
    rgb_files: list[Path]
    odometry: np.ndarray | None  # (N-1, 4, 4) T_k^-1 T_k+1 as measured, or None without odometry.txt
    groundtruth: np.ndarray | None  # (N, 4, 4) camera-to-world (identity where gt_mask is False), or None
    gt_mask: np.ndarray | None  # (N,) bool: frames with a ground-truth pose
    depth_files: list[Path | None] | None  # per frame (None where no depth image matched), or None
    camera: Camera | None
    depth_scale: float = DEFAULT_DEPTH_SCALE
    #: set by jlaw_gtsam.pipelines.recording_odometry when the odometry was computed from the depth stream
    odometry_covariance: np.ndarray | None = None  # (N-1, 6, 6) per step, GTSAM's [omega, v] tangent
    odometry_info: dict | None = None
    #: every entry of depth.txt, in order (a file set to None when the odometry skipped it as unreadable)
    depth_stream_stamps: np.ndarray | None = None
    depth_stream_files: list[Path | None] | None = None

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def name(self) -> str:
        return self.root.resolve().name

    @property
    def has_groundtruth(self) -> bool:
        return self.groundtruth is not None and bool(self.gt_mask.any())

    @property
    def has_depth(self) -> bool:
        return self.depth_files is not None and self.camera is not None

    def rgb(self, i: int, size: int | None = None) -> np.ndarray:
        return read_rgb(self.rgb_files[i], None if size is None else (int(size), int(size)))

    def frames(self, size: int | None = None) -> np.ndarray:
        """(N, H, W, 3) uint8, resized to ``size`` x ``size`` when given."""
        return np.stack([self.rgb(i, size) for i in range(len(self))])

    def depth(self, i: int) -> np.ndarray | None:
        """(H, W) metres of frame ``i`` (0 = no measurement), or None when it has no depth image."""
        if self.depth_files is None or self.depth_files[i] is None:
            return None
        return read_depth(self.depth_files[i], self.depth_scale)

    def nearest_depth(self, tolerance: float = LOOP_DEPTH_TOLERANCE) -> tuple[list[Path | None], np.ndarray]:
        """(file, stamp) per frame: the usable depth image of depth.txt nearest to the RGB stamp within
        ``tolerance`` seconds (None, NaN where none), not one-to-one as `depth_files`: what the loop verifier
        reads, with the stamp so that the pose difference between the two clocks can be corrected."""
        n = len(self)
        files: list[Path | None] = [None] * n
        stamps = np.full(n, np.nan)
        if self.depth_stream_stamps is None or self.depth_stream_files is None:
            return list(self.depth_files or files), np.where(
                [f is not None for f in (self.depth_files or files)], self.timestamps, np.nan
            )
        keep = np.asarray([f is not None for f in self.depth_stream_files], bool)
        ds = np.asarray(self.depth_stream_stamps, float)[keep]
        df = [f for f in self.depth_stream_files if f is not None]
        if not len(ds):
            return files, stamps
        order = np.argsort(ds, kind="stable")
        ds, df = ds[order], [df[k] for k in order]
        k = np.clip(np.searchsorted(ds, self.timestamps), 1, max(1, len(ds) - 1))
        lo = np.maximum(k - 1, 0)
        hi = np.minimum(k, len(ds) - 1)
        pick = np.where(np.abs(ds[lo] - self.timestamps) <= np.abs(ds[hi] - self.timestamps), lo, hi)
        for i, m in enumerate(pick):
            if abs(ds[m] - self.timestamps[i]) <= tolerance:
                files[i], stamps[i] = df[m], ds[m]
        return files, stamps

    def fingerprint(self) -> dict:
        """What a resume key holds of the input: the sha256 of every list / calibration file of the directory
        and of every image it lists (RGB and associated depth), by content, so that a replaced image, a copy
        with preserved mtimes or an edited scene.json is told apart; the cost is one read of every image per
        run (see docs/sequences.md)."""
        from jlaw_gtsam.core.io import digest_files

        lists = [self.root / n for n in SEQUENCE_FILES if (self.root / n).is_file()]
        images = list(self.rgb_files) + [p for p in (self.depth_files or []) if p is not None]
        return {
            "lists": digest_files(lists, self.root),
            "images": digest_files(images, self.root),
            "frames": len(self),
        }


def is_sequence_dir(path: str | os.PathLike) -> bool:
    """A directory with an ``rgb.txt``."""
    p = Path(path)
    return p.is_dir() and (p / "rgb.txt").is_file()


def read_camera(root: str | os.PathLike) -> tuple[Camera | None, float]:
    """(intrinsics or None, depth scale) from ``scene.json`` or ``intrinsics.txt``, both through the checks of
    `jlaw_gtsam.data.calibration`."""
    from jlaw_gtsam.data.calibration import check_depth_scale, check_intrinsics

    root = Path(root)
    scale = DEFAULT_DEPTH_SCALE
    meta_path = root / "scene.json"
    cam = None
    if meta_path.is_file():
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise JlawError(f"{meta_path}: not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise JlawError(f"{meta_path}: expected a JSON object, got {type(meta).__name__}")
        if "depth_scale" in meta:
            scale = check_depth_scale(meta["depth_scale"], str(meta_path))
        intr = meta.get("intrinsics")
        if intr is not None:
            if not isinstance(intr, dict):
                raise JlawError(f"{meta_path}: field 'intrinsics' must be an object with fx, fy, cx, cy")
            cam = Camera(*check_intrinsics(intr, f"{meta_path}: intrinsics", strict=True))
    txt = root / "intrinsics.txt"
    if txt.is_file():
        rows = [ln.split() for ln in txt.read_text(encoding="utf-8").splitlines() if ln.strip() and ln[0] != "#"]
        if len(rows) != 1 or len(rows[0]) not in (4, 6):
            raise JlawError(f"{txt}: expected one line 'fx fy cx cy [width height]'")
        cam = Camera(
            *check_intrinsics(dict(zip(("fx", "fy", "cx", "cy", "width", "height"), rows[0])), str(txt), strict=False)
        )
    return cam, scale


def load_sequence(
    root: str | os.PathLike,
    *,
    require_odometry: bool = True,
    require_groundtruth: bool = False,
    depth: bool = True,
    max_difference: float = DEFAULT_MAX_DIFFERENCE,
    check_files: bool = True,
) -> Sequence:
    """Read a sequence directory (images stay on disk); see the module docstring for the files."""
    root = Path(root)
    if not root.is_dir():
        raise JlawError(f"{root}: sequence directory does not exist")
    rgb = read_image_list(root / "rgb.txt", check_files=check_files, what="rgb list")
    n = len(rgb.stamps)
    if n < 2:
        raise JlawError(f"{root / 'rgb.txt'}: a sequence needs at least 2 frames, found {n}")
    stamps = rgb.stamps
    odo = None
    odo_path = root / "odometry.txt"
    if odo_path.is_file():
        t_from, t_to, rel = read_relative_poses(odo_path)
        if len(rel) != n - 1:
            raise JlawError(
                f"{odo_path}: {len(rel)} relative poses for {n} frames of rgb.txt (expected {n - 1}, "
                "one per consecutive pair of frames)"
            )
        bad = np.nonzero(
            (np.abs(t_from - stamps[:-1]) > max_difference) | (np.abs(t_to - stamps[1:]) > max_difference)
        )[0]
        if len(bad):
            k = int(bad[0])
            raise JlawError(
                f"{odo_path}: relative pose {k + 1} (data line) joins {t_from[k]:.6f} -> {t_to[k]:.6f}, not frames "
                f"{k} and {k + 1} of rgb.txt ({stamps[k]:.6f} -> {stamps[k + 1]:.6f})"
            )
        odo = rel
    elif require_odometry:
        raise JlawError(f"{odo_path}: missing odometry file (smoothing needs the measured motion between frames)")
    gt, gt_mask = None, None
    gt_path = root / "groundtruth.txt"
    if gt_path.is_file():
        gt_stamps, gt_poses = read_trajectory(gt_path)
        pairs = associate(stamps, gt_stamps, max_difference)
        gt = np.tile(np.eye(4), (n, 1, 1))
        gt_mask = np.zeros(n, bool)
        for i, j in pairs:
            gt[i] = gt_poses[j]
            gt_mask[i] = True
        if not gt_mask.any():
            raise JlawError(f"{gt_path}: no pose within {max_difference} s of any frame of rgb.txt")
    elif require_groundtruth:
        raise JlawError(f"{gt_path}: missing ground-truth file (training needs the poses of its frames)")
    depth_files = None
    stream_stamps, stream_files = None, None
    camera, scale = read_camera(root)
    d_path = root / "depth.txt"
    if depth and d_path.is_file():
        dl = read_image_list(d_path, check_files=check_files, what="depth list")
        depth_files = [None] * n
        for i, j in associate(stamps, dl.stamps, max_difference):
            depth_files[i] = root / dl.fields[j][0]
        stream_stamps, stream_files = np.asarray(dl.stamps, float), [root / f[0] for f in dl.fields]
    return Sequence(
        root=root,
        timestamps=stamps,
        rgb_files=[root / f[0] for f in rgb.fields],
        odometry=odo,
        groundtruth=gt,
        gt_mask=gt_mask,
        depth_files=depth_files,
        camera=camera,
        depth_scale=scale,
        depth_stream_stamps=stream_stamps,
        depth_stream_files=stream_files,
    )


__all__ = [
    "LOOP_DEPTH_TOLERANCE",
    "Camera",
    "Sequence",
    "load_sequence",
    "is_sequence_dir",
    "read_camera",
    "SEQUENCE_FILES",
]
