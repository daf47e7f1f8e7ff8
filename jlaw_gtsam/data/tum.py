"""RGB(-D) sequences with ground-truth poses in the TUM RGB-D layout: load them lazily, write them atomically.

The layout (TUM RGB-D, Bonn RGB-D Dynamic, Wild-SLAM Mocap) is a directory with

- ``rgb.txt``:   ``timestamp relpath`` per line (e.g. ``1305031102.175304 rgb/1305031102.175304.png``);
- ``depth.txt``: the same for depth images (optional), 16-bit PNGs holding
  ``depth_scale`` units per metre (5000 in TUM and Bonn), 0 = no measurement;
- ``groundtruth.txt``: ``timestamp tx ty tz qx qy qz qw``, the camera-to-world
  pose (camera frame x right, y down, z forward), quaternion scalar last.

Lines starting with ``#`` are comments; fields are separated by spaces, tabs
or commas (as TUM's ``associate.py`` reads them). Images and poses are
associated by timestamp as TUM's ``associate.py`` does: every pair closer than
``max_difference`` seconds is a candidate, candidates are taken closest first,
and each stamp is used at most once. A frame needs an RGB image and a pose (and
a depth image when depth is read); frames without all of them are dropped and
counted (`TumSequence.dropped`).

Relative-pose files (``odometry.txt`` of the stand-in scenes) use one line per
step: ``t_from t_to tx ty tz qx qy qz qw``, the pose of frame ``t_to`` in the
camera frame of ``t_from``, i.e. ``T_from^-1 T_to``.

Numpy and Pillow only: nothing here knows of GTSAM or of rendering.
"""

from __future__ import annotations

import math
import os
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import atomic_path

DEFAULT_MAX_DIFFERENCE = 0.02
DEFAULT_DEPTH_SCALE = 5000.0
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")  # TIFF: float depth images in metres
_SPLIT = re.compile(r"[\s,]+")


# ---------------------------------------------------------------- rotations


def quaternion_to_rotation(q: Sequence[float]) -> np.ndarray:
    """3x3 rotation of the quaternion ``(qx, qy, qz, qw)``, normalised first without overflow or underflow (scaled
    by its largest component, so ``1e300 1e300 0 0`` is 180 degrees about (1,1,0)/sqrt(2)); a zero or non-finite
    quaternion is refused."""
    x, y, z, w = (float(c) for c in q)
    m = max(abs(x), abs(y), abs(z), abs(w))
    if not math.isfinite(m):
        raise JlawError(f"the quaternion {tuple(q)} is not finite")
    if m == 0.0:
        raise JlawError(f"the zero quaternion {tuple(q)} is no rotation")
    x, y, z, w = x / m, y / m, z / m, w / m
    n = math.sqrt(x * x + y * y + z * z + w * w)  # in [1, 2]
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotation_to_quaternion(R: np.ndarray) -> np.ndarray:
    """``(qx, qy, qz, qw)`` of a rotation matrix, with ``qw >= 0`` (Shepperd's method)."""
    R = np.asarray(R, float)
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * math.sqrt(1.0 + tr)
        q = np.array([(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, 0.25 * s])
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = np.array([0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s])
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * math.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = np.array([(R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s])
    else:
        s = 2.0 * math.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = np.array([(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s, (R[1, 0] - R[0, 1]) / s])
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def pose_from_tum(fields: Sequence[float]) -> np.ndarray:
    """4x4 pose of ``tx ty tz qx qy qz qw``."""
    T = np.eye(4)
    T[:3, :3] = quaternion_to_rotation(fields[3:7])
    T[:3, 3] = fields[:3]
    return T


def pose_to_tum(T: np.ndarray) -> np.ndarray:
    """``tx ty tz qx qy qz qw`` of a 4x4 pose."""
    T = np.asarray(T, float)
    return np.r_[T[:3, 3], rotation_to_quaternion(T[:3, :3])]


# ---------------------------------------------------------------- parsing


@dataclass
class ListFile:
    """The data lines of one TUM text file: stamps, the other fields as strings, and their line numbers."""

    path: Path
    stamps: np.ndarray  # (N,) float64
    fields: list[list[str]]  # the fields after the stamp
    lines: np.ndarray  # (N,) int, 1-based line numbers

    def where(self, k: int) -> str:
        return f"{self.path}, line {int(self.lines[k])}"


def _float(token: str, path: Path, line: int, name: str) -> float:
    try:
        v = float(token)
    except ValueError:
        raise JlawError(f"{path}, line {line}: {name} {token!r} is not a number") from None
    if not math.isfinite(v):
        raise JlawError(f"{path}, line {line}: {name} is {token} (NaN or Inf)")
    return v


def read_list_file(path: str | os.PathLike, names: Sequence[str], *, what: str = "") -> ListFile:
    """Read a ``timestamp field...`` file, checking field counts, numeric stamps and strictly increasing order.

    ``names`` names every field including the stamp (used in messages); the
    file must have exactly that many fields per data line.
    """
    path = Path(path)
    if not path.is_file():
        raise JlawError(f"{path}: missing{' ' + what if what else ''} file")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise JlawError(f"{path}: not a text file ({exc.reason} at byte {exc.start})") from None
    stamps, fields, lines = [], [], []
    for no, raw in enumerate(text.splitlines(), start=1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        parts = [p for p in _SPLIT.split(line) if p]
        if len(parts) != len(names):
            raise JlawError(f"{path}, line {no}: expected {len(names)} fields ({' '.join(names)}), found {len(parts)}")
        t = _float(parts[0], path, no, names[0])
        if stamps and t <= stamps[-1]:
            kind = "duplicate" if t == stamps[-1] else "unsorted"
            raise JlawError(
                f"{path}, line {no}: {kind} timestamp {parts[0]} (line {lines[-1]} has "
                f"{stamps[-1]!r}); timestamps must increase strictly"
            )
        stamps.append(t)
        fields.append(parts[1:])
        lines.append(no)
    if not stamps:
        raise JlawError(f"{path}: no data lines (empty sequence)")
    return ListFile(path, np.asarray(stamps, float), fields, np.asarray(lines, int))


def read_image_list(path: str | os.PathLike, *, check_files: bool = True, what: str = "image list") -> ListFile:
    """``timestamp relpath`` lines; relative paths are resolved against the file's directory. A path that leaves
    that directory (absolute, or ``..`` past it) is refused: a sequence is one self-contained directory (a
    symlinked ``rgb/`` inside it is fine, the check is on the path as written)."""
    lf = read_list_file(path, ("timestamp", "path"), what=what)
    root = lf.path.parent
    for k, (rel,) in enumerate(lf.fields):
        if not rel.lower().endswith(IMAGE_SUFFIXES):
            raise JlawError(f"{lf.where(k)}: {rel!r} is not a PNG or JPG path (or TIFF)")
        norm = os.path.normpath(rel)
        if os.path.isabs(rel) or norm == ".." or norm.startswith(".." + os.sep):
            raise JlawError(
                f"{lf.where(k)}: {rel!r} lies outside the sequence directory {root} (list paths are relative to "
                "it; copy or symlink the images into it)"
            )
        if check_files and not (root / rel).is_file():
            raise JlawError(f"{lf.where(k)}: image file {rel} does not exist")
    return lf


def read_trajectory(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """(stamps (N,), camera-to-world poses (N, 4, 4)) of a ``timestamp tx ty tz qx qy qz qw`` file."""
    names = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    lf = read_list_file(path, names, what="trajectory")
    poses = np.empty((len(lf.stamps), 4, 4))
    for k, f in enumerate(lf.fields):
        vals = [_float(tok, lf.path, int(lf.lines[k]), names[i + 1]) for i, tok in enumerate(f)]
        if not any(vals[3:]):
            raise JlawError(f"{lf.where(k)}: zero quaternion (qx qy qz qw all 0) is no rotation")
        poses[k] = pose_from_tum(vals)
    return lf.stamps, poses


def read_relative_poses(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(stamps_from (N,), stamps_to (N,), relative poses (N, 4, 4)) of a ``t_from t_to tx ty tz qx qy qz qw`` file."""
    names = ("t_from", "t_to", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    lf = read_list_file(path, names, what="relative-pose")
    to = np.empty(len(lf.stamps))
    rel = np.empty((len(lf.stamps), 4, 4))
    for k, f in enumerate(lf.fields):
        line = int(lf.lines[k])
        vals = [_float(tok, lf.path, line, names[i + 1]) for i, tok in enumerate(f)]
        if vals[0] <= lf.stamps[k]:
            raise JlawError(f"{lf.where(k)}: t_to {f[0]} is not after t_from")
        if not any(vals[4:]):
            raise JlawError(f"{lf.where(k)}: zero quaternion (qx qy qz qw all 0) is no rotation")
        to[k] = vals[0]
        rel[k] = pose_from_tum(vals[1:])
    return lf.stamps, to, rel


# ---------------------------------------------------------------- association


def associate(
    first: np.ndarray, second: np.ndarray, max_difference: float = DEFAULT_MAX_DIFFERENCE, offset: float = 0.0
) -> list[tuple[int, int]]:
    """Index pairs (i, j) matching ``first[i]`` with ``second[j] + offset``, as TUM's associate.py does.

    Candidates are all pairs closer than ``max_difference``; the closest are
    taken first, each index at most once. Returned sorted by ``i``.
    """
    a = np.asarray(first, float)
    b = np.asarray(second, float) + offset
    if max_difference <= 0:
        raise JlawError(f"max_difference must be positive, got {max_difference}")
    order_b = np.argsort(b, kind="stable")
    bs = b[order_b]
    lo = np.searchsorted(bs, a - max_difference, side="left")
    hi = np.searchsorted(bs, a + max_difference, side="right")
    cand = []
    for i in range(len(a)):
        for jj in range(lo[i], hi[i]):
            d = abs(a[i] - bs[jj])
            if d < max_difference:
                cand.append((d, i, int(order_b[jj])))
    cand.sort()
    used_a, used_b, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_a and j not in used_b:
            used_a.add(i)
            used_b.add(j)
            pairs.append((i, j))
    pairs.sort()
    return pairs


# ---------------------------------------------------------------- images


def _open_image(path: Path, size: tuple[int, int] | None, depth: bool):
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as img:
            img.load()
            if size is not None and img.size != tuple(size):
                img = img.resize(tuple(size), Image.Resampling.NEAREST if depth else Image.Resampling.BILINEAR)
            if depth:
                a = np.asarray(img)
                if a.ndim != 2:
                    raise JlawError(f"{path}: a depth image must have one channel, got shape {a.shape}")
                return a, img.mode
            return np.asarray(img.convert("RGB"), np.uint8)
    except FileNotFoundError:
        raise JlawError(f"{path}: image file does not exist") from None
    except (UnidentifiedImageError, OSError, SyntaxError) as exc:
        raise JlawError(f"{path}: cannot read image ({exc})") from None


def read_rgb(path: str | os.PathLike, size: tuple[int, int] | None = None) -> np.ndarray:
    """(H, W, 3) uint8; ``size=(width, height)`` resizes (bilinear)."""
    return _open_image(Path(path), size, depth=False)


def read_depth(
    path: str | os.PathLike, depth_scale: float = DEFAULT_DEPTH_SCALE, size: tuple[int, int] | None = None
) -> np.ndarray:
    """(H, W) float32 metres from a 16-bit depth PNG (``depth_scale`` units per metre) or a float image in metres
    (0 = no measurement); an 8-bit image is refused (`jlaw_gtsam.data.calibration`); resizing is nearest-neighbour."""
    from jlaw_gtsam.data.calibration import depth_metres

    a, mode = _open_image(Path(path), size, depth=True)
    return depth_metres(a, mode, depth_scale, path)


def _normalise_size(size) -> tuple[int, int] | None:
    if size is None:
        return None
    if isinstance(size, (int, np.integer)):
        size = (int(size), int(size))
    w, h = (int(s) for s in size)
    if w < 1 or h < 1:
        raise JlawError(f"image size must be positive, got {size}")
    return w, h


# ---------------------------------------------------------------- sequences


@dataclass
class TumSequence:
    """An associated sequence: one row per frame with RGB, optional depth and a ground-truth pose.

    Images are read on access (`rgb`, `depth`, `frames`); `size` resizes them.
    """

    root: Path
    timestamps: np.ndarray  # (N,) RGB stamps
    poses: np.ndarray  # (N, 4, 4) camera-to-world ground truth
    rgb_files: list[Path]
    depth_files: list[Path] | None = None
    pose_timestamps: np.ndarray | None = None  # (N,) the ground-truth stamps matched
    depth_timestamps: np.ndarray | None = None  # (N,) the depth stamps matched
    dropped: int = 0  # RGB frames without a pose (or depth) within max_difference
    rgb_count: int = 0  # data lines of rgb.txt
    size: tuple[int, int] | None = None  # (width, height) images are resized to, None = as stored
    depth_scale: float = DEFAULT_DEPTH_SCALE
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.timestamps)

    @property
    def has_depth(self) -> bool:
        return self.depth_files is not None

    @property
    def duration(self) -> float:
        return float(self.timestamps[-1] - self.timestamps[0]) if len(self) else 0.0

    def _index(self, i: int) -> int:
        if not -len(self) <= i < len(self):
            raise IndexError(f"frame {i} out of range for a sequence of {len(self)} frames")
        return i % len(self)

    def rgb(self, i: int) -> np.ndarray:
        return read_rgb(self.rgb_files[self._index(i)], self.size)

    def depth(self, i: int) -> np.ndarray:
        if self.depth_files is None:
            raise JlawError(f"{self.root}: this sequence was loaded without depth")
        return read_depth(self.depth_files[self._index(i)], self.depth_scale, self.size)

    def frames(self, start: int = 0, stop: int | None = None) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """(timestamp, pose, rgb) for each frame in ``range(start, stop)``."""
        for i in range(start, len(self) if stop is None else min(stop, len(self))):
            yield float(self.timestamps[i]), self.poses[i], self.rgb(i)

    def resized(self, size) -> TumSequence:
        """The same sequence with images resized to ``size`` (an int for square, or (width, height))."""
        return replace(self, size=_normalise_size(size))

    def subset(self, index) -> TumSequence:
        """The frames at ``index`` (a slice, or integer / boolean array)."""
        idx = np.arange(len(self))[index]
        pick = lambda a: None if a is None else a[idx]  # noqa: E731
        return replace(
            self,
            timestamps=self.timestamps[idx],
            poses=self.poses[idx],
            rgb_files=[self.rgb_files[i] for i in idx],
            depth_files=None if self.depth_files is None else [self.depth_files[i] for i in idx],
            pose_timestamps=pick(self.pose_timestamps),
            depth_timestamps=pick(self.depth_timestamps),
        )


def load_tum(
    root: str | os.PathLike,
    *,
    max_difference: float = DEFAULT_MAX_DIFFERENCE,
    depth: bool | None = None,
    size=None,
    check_files: bool = True,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    groundtruth: str = "groundtruth.txt",
) -> TumSequence:
    """Load a TUM-layout sequence directory (images are read later, on access).

    ``depth``: None reads ``depth.txt`` when it exists, True requires it, False
    ignores it. ``size`` (int or (width, height)) resizes images when read.
    ``check_files`` checks that every listed image exists (one ``stat`` each).
    """
    root = Path(root)
    if not root.is_dir():
        raise JlawError(f"{root}: sequence directory does not exist")
    size = _normalise_size(size)
    rgb = read_image_list(root / "rgb.txt", check_files=check_files, what="rgb list")
    gt_stamps, gt_poses = read_trajectory(root / groundtruth)
    depth_path = root / "depth.txt"
    use_depth = depth_path.is_file() if depth is None else bool(depth)
    if use_depth and not depth_path.is_file():
        raise JlawError(f"{depth_path}: missing depth list file (depth=True)")
    keep = np.arange(len(rgb.stamps))
    d_idx = None
    if use_depth:
        dl = read_image_list(depth_path, check_files=check_files, what="depth list")
        pairs = associate(rgb.stamps, dl.stamps, max_difference)
        keep = np.array([i for i, _ in pairs], int)
        d_idx = np.array([j for _, j in pairs], int)
    pose_pairs = associate(rgb.stamps[keep], gt_stamps, max_difference)
    sel = np.array([i for i, _ in pose_pairs], int)
    g_idx = np.array([j for _, j in pose_pairs], int)
    frames = keep[sel] if len(sel) else np.zeros(0, int)
    if len(frames) == 0:
        lists = "rgb.txt, depth.txt and groundtruth.txt" if use_depth else "rgb.txt and groundtruth.txt"
        raise JlawError(
            f"{root}: no frame of {lists} match within {max_difference} s (empty sequence after "
            f"association; rgb {rgb.stamps[0]:.6f}..{rgb.stamps[-1]:.6f}, "
            f"groundtruth {gt_stamps[0]:.6f}..{gt_stamps[-1]:.6f})"
        )
    rgb_files = [root / rgb.fields[i][0] for i in frames]
    depth_files = None
    depth_stamps = None
    if use_depth:
        dsel = d_idx[sel]
        depth_files = [root / dl.fields[j][0] for j in dsel]
        depth_stamps = dl.stamps[dsel]
    return TumSequence(
        root=root,
        timestamps=rgb.stamps[frames],
        poses=gt_poses[g_idx],
        rgb_files=rgb_files,
        depth_files=depth_files,
        pose_timestamps=gt_stamps[g_idx],
        depth_timestamps=depth_stamps,
        dropped=int(len(rgb.stamps) - len(frames)),
        rgb_count=int(len(rgb.stamps)),
        size=size,
        depth_scale=float(depth_scale),
        info={"max_difference": float(max_difference), "groundtruth_count": int(len(gt_stamps))},
    )


# ---------------------------------------------------------------- writing


def format_stamp(t: float) -> str:
    """Stamps as TUM writes them: seconds with 6 decimals."""
    return f"{t:.6f}"


def _check_pose(T: np.ndarray, what: str) -> np.ndarray:
    T = np.asarray(T, float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise JlawError(f"{what}: a pose must be a finite 4x4 matrix, got shape {T.shape}")
    R = T[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0 or np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise JlawError(f"{what}: not a rigid transform (rotation not orthonormal or last row not 0 0 0 1)")
    return T


def _write_text_atomic(path: Path, text: str) -> None:

    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)


def trajectory_text(stamps: Sequence[float], poses: np.ndarray, header: str = "") -> str:
    lines = [f"# {h}" for h in header.splitlines()] + ["# timestamp tx ty tz qx qy qz qw"]
    for k, (t, T) in enumerate(zip(stamps, poses)):
        q = pose_to_tum(_check_pose(T, f"pose {k}"))
        lines.append(format_stamp(t) + " " + " ".join(f"{v:.9f}" for v in q))
    return "\n".join(lines) + "\n"


def write_trajectory(path: str | os.PathLike, stamps: Sequence[float], poses: np.ndarray, header: str = "") -> None:
    """Write ``timestamp tx ty tz qx qy qz qw`` lines atomically (stamps must increase)."""
    stamps = np.asarray(stamps, float)
    if len(stamps) != len(poses):
        raise JlawError(f"{path}: {len(stamps)} stamps but {len(poses)} poses")
    if len(stamps) and (not np.isfinite(stamps).all() or np.any(np.diff(stamps) <= 0)):
        raise JlawError(f"{path}: stamps must be finite and strictly increasing")
    _write_text_atomic(Path(path), trajectory_text(stamps, poses, header))


def write_relative_poses(
    path: str | os.PathLike,
    stamps_from: Sequence[float],
    stamps_to: Sequence[float],
    relative: np.ndarray,
    header: str = "",
) -> None:
    """Write ``t_from t_to tx ty tz qx qy qz qw`` lines atomically (``relative[k] = T_from^-1 T_to``)."""
    a, b = np.asarray(stamps_from, float), np.asarray(stamps_to, float)
    if not len(a) == len(b) == len(relative):
        raise JlawError(f"{path}: {len(a)} from-stamps, {len(b)} to-stamps, {len(relative)} relative poses")
    if len(a) and (np.any(np.diff(a) <= 0) or np.any(b <= a)):
        raise JlawError(f"{path}: from-stamps must increase strictly and each to-stamp follow its from-stamp")
    lines = [f"# {h}" for h in header.splitlines()] + ["# t_from t_to tx ty tz qx qy qz qw  (T_from^-1 T_to)"]
    for k in range(len(a)):
        q = pose_to_tum(_check_pose(relative[k], f"{path}: relative pose {k}"))
        lines.append(f"{format_stamp(a[k])} {format_stamp(b[k])} " + " ".join(f"{v:.9f}" for v in q))
    _write_text_atomic(Path(path), "\n".join(lines) + "\n")


def _save_png_atomic(path: Path, array: np.ndarray) -> None:
    from PIL import Image

    tmp = path.with_name(f".{path.name}.tmp")
    try:
        Image.fromarray(array).save(tmp, format="PNG", compress_level=3)
        os.replace(tmp, path)
    except BaseException:
        if tmp.exists():
            tmp.unlink()
        raise


class TumWriter:
    """Write a sequence frame by frame in the TUM layout.

    Each image is written atomically as it is added (``rgb/<stamp>.png``,
    ``depth/<stamp>.png``); the list files and ``groundtruth.txt`` are written
    atomically by `close` (and by leaving a ``with`` block without an error),
    so a directory with an ``rgb.txt`` always lists complete images.
    ``threads > 0`` encodes PNGs on that many background threads (Pillow
    releases the GIL while compressing); `close` waits for them and re-raises
    the first error.
    """

    def __init__(
        self,
        root: str | os.PathLike,
        *,
        depth: bool = False,
        depth_scale: float = DEFAULT_DEPTH_SCALE,
        header: str = "",
        threads: int = 0,
        overwrite: bool = False,
    ):
        self.root = Path(root)
        if not self.root.parent.is_dir():
            raise JlawError(f"output directory {self.root.parent} does not exist")
        if (self.root / "rgb.txt").exists() and not overwrite:
            raise JlawError(f"{self.root} already holds a sequence (rgb.txt); pass overwrite=True to replace it")
        self.root.mkdir(exist_ok=True)
        (self.root / "rgb").mkdir(exist_ok=True)
        self.with_depth = bool(depth)
        if self.with_depth:
            (self.root / "depth").mkdir(exist_ok=True)
        self.depth_scale = float(depth_scale)
        self.header = header
        self.stamps: list[float] = []
        self.poses: list[np.ndarray] = []
        self._closed = False
        self._pool = None
        self._pending = []
        if threads > 0:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=int(threads), thread_name_prefix="tum-png")

    def _save(self, path: Path, array: np.ndarray) -> None:
        if self._pool is None:
            _save_png_atomic(path, array)
            return
        self._pending.append(self._pool.submit(_save_png_atomic, path, array))
        if len(self._pending) > 64:  # bound the memory held by queued frames; surface errors early
            done, self._pending = self._pending[:32], self._pending[32:]
            for f in done:
                f.result()

    def _drain(self) -> None:
        if self._pool is None:
            return
        try:
            for f in self._pending:
                f.result()
        finally:
            self._pending = []
            self._pool.shutdown(wait=True)
            self._pool = None

    def add(self, timestamp: float, pose: np.ndarray, rgb: np.ndarray, depth: np.ndarray | None = None) -> None:
        """Add one frame: ``rgb`` (H, W, 3) uint8, ``depth`` (H, W) metres (required iff the writer has depth)."""
        if self._closed:
            raise JlawError(f"{self.root}: writer already closed")
        t = float(timestamp)
        k = len(self.stamps)
        if not math.isfinite(t) or (self.stamps and t <= self.stamps[-1]):
            raise JlawError(f"{self.root}: frame {k}: timestamp {t!r} must be finite and after {self.stamps[-1:]}")
        if self.stamps and format_stamp(t) == format_stamp(self.stamps[-1]):
            raise JlawError(f"{self.root}: frame {k}: timestamp {t!r} equals the previous one at 6 decimals")
        T = _check_pose(pose, f"{self.root}: frame {k}")
        rgb = np.asarray(rgb)
        if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
            raise JlawError(f"{self.root}: frame {k}: rgb must be (H, W, 3) uint8, got {rgb.dtype} {rgb.shape}")
        if (depth is None) == self.with_depth:
            raise JlawError(
                f"{self.root}: frame {k}: depth {'missing' if self.with_depth else 'given'} but the "
                f"writer was made with depth={self.with_depth}"
            )
        name = format_stamp(t) + ".png"
        if depth is not None:
            d = np.asarray(depth, float)
            if d.shape != rgb.shape[:2]:
                raise JlawError(f"{self.root}: frame {k}: depth shape {d.shape} differs from rgb {rgb.shape[:2]}")
            limit = 65535 / self.depth_scale
            if not np.isfinite(d).all() or d.min() < 0 or d.max() > limit:
                raise JlawError(
                    f"{self.root}: frame {k}: depth must be finite, in [0, {limit:.3f}] m "
                    f"(16 bit at scale {self.depth_scale:g}); got [{np.nanmin(d):.3f}, {np.nanmax(d):.3f}]"
                )
            self._save(self.root / "depth" / name, np.round(d * self.depth_scale).astype(np.uint16))
        self._save(self.root / "rgb" / name, np.ascontiguousarray(rgb).copy())
        self.stamps.append(t)
        self.poses.append(T)

    def close(self) -> None:
        """Write rgb.txt, depth.txt and groundtruth.txt (atomically)."""
        if self._closed:
            return
        self._drain()
        if not self.stamps:
            raise JlawError(f"{self.root}: no frames were added (empty sequence)")
        head = [f"# {h}" for h in self.header.splitlines()]
        for kind in ("rgb", "depth") if self.with_depth else ("rgb",):
            lines = head + [f"# {kind} images", "# timestamp filename"]
            lines += [f"{format_stamp(t)} {kind}/{format_stamp(t)}.png" for t in self.stamps]
            _write_text_atomic(self.root / f"{kind}.txt", "\n".join(lines) + "\n")
        _write_text_atomic(
            self.root / "groundtruth.txt",
            trajectory_text(
                self.stamps,
                np.stack(self.poses),
                "\n".join(filter(None, [self.header, "ground truth, camera-to-world"])),
            ),
        )
        self._closed = True

    def __enter__(self):
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self.close()
        else:
            try:
                self._drain()
            except Exception:  # noqa: BLE001 - the error that left the block is the one to report
                pass
            self._closed = True


def write_tum(
    root: str | os.PathLike,
    timestamps: Sequence[float],
    poses: np.ndarray,
    rgb: Sequence[np.ndarray],
    depth: Sequence[np.ndarray] | None = None,
    *,
    depth_scale: float = DEFAULT_DEPTH_SCALE,
    header: str = "",
    overwrite: bool = False,
) -> Path:
    """Write a whole sequence in the TUM layout (see `TumWriter`); returns the directory."""
    if not len(timestamps) == len(poses) == len(rgb) or (depth is not None and len(depth) != len(rgb)):
        raise JlawError(f"{root}: timestamps, poses, rgb (and depth) must have the same length")
    with TumWriter(root, depth=depth is not None, depth_scale=depth_scale, header=header, overwrite=overwrite) as w:
        for k in range(len(timestamps)):
            w.add(timestamps[k], poses[k], rgb[k], None if depth is None else depth[k])
    return Path(root)
