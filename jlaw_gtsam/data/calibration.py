"""Every camera value checked where it enters: intrinsics, depth scale and depth images.

One set of checks for both sources of intrinsics (``intrinsics.txt`` and ``scene.json``):

- ``fx``, ``fy``: finite and positive; ``cx``, ``cy``: finite;
- ``width``, ``height``: both given or both absent (0), integers (``64.0`` is 64, ``64.5`` is refused), positive;
  the principal point then lies inside the image (``0 <= cx <= width``, ``0 <= cy <= height``);
- in JSON, every value a number (not a string, ``null`` or a boolean).

``depth_scale`` (units per metre of the 16-bit depth images): a finite positive number. Depth images: 16-bit
integer images (``depth_scale`` units per metre) or single-channel float images in metres; an 8-bit image (a
common export mistake that would read 256 times too small) is refused, and every depth frame of a sequence must
have the same size (`depth_image_size`), since one set of intrinsics is scaled to it.

Numpy and Pillow only.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from jlaw_gtsam.core.errors import JlawError

if TYPE_CHECKING:  # pragma: no cover
    from jlaw_gtsam.data.sequence import Camera, Sequence

INTRINSIC_KEYS = ("fx", "fy", "cx", "cy")
#: Pillow modes of the depth images read as integer units (``depth_scale`` per metre)
INTEGER_DEPTH_MODES = ("I;16", "I;16L", "I;16B", "I;16N", "I")
#: Pillow modes of the depth images read as metres
FLOAT_DEPTH_MODES = ("F",)


def _number(v, where: str, name: str, *, strict: bool) -> float:
    """``v`` as a finite float; ``strict`` (JSON): a number, never a string, null or boolean."""
    if isinstance(v, bool) or (strict and not isinstance(v, (int, float))):
        raise JlawError(f"{where}: {name} must be a number, got {v!r}")
    try:
        x = float(v)
    except (TypeError, ValueError):
        raise JlawError(f"{where}: {name} must be a number, got {v!r}") from None
    if not math.isfinite(x):
        raise JlawError(f"{where}: {name} must be finite, got {v!r}")
    return x


def _size(v, where: str, name: str, *, strict: bool) -> int:
    x = _number(v, where, name, strict=strict)
    if x != int(x) or x < 0:
        raise JlawError(f"{where}: {name} must be a non-negative integer (pixels), got {v!r}")
    return int(x)


def check_intrinsics(values: Mapping, where: str, *, strict: bool) -> tuple[float, float, float, float, int, int]:
    """``(fx, fy, cx, cy, width, height)`` of ``values`` after the checks of the module docstring (``width`` and
    ``height`` 0 when absent); ``where`` names the source in the error, ``strict`` for JSON values."""
    missing = [k for k in INTRINSIC_KEYS if k not in values]
    if missing:
        raise JlawError(f"{where}: missing {', '.join(missing)} (needs fx, fy, cx, cy in pixels)")
    fx, fy, cx, cy = (_number(values[k], where, k, strict=strict) for k in INTRINSIC_KEYS)
    if fx <= 0 or fy <= 0:
        raise JlawError(f"{where}: fx and fy must be positive, got fx {fx:g}, fy {fy:g}")
    w = _size(values.get("width", 0), where, "width", strict=strict)
    h = _size(values.get("height", 0), where, "height", strict=strict)
    if (w == 0) != (h == 0):
        raise JlawError(f"{where}: give both width and height or neither, got {w} x {h}")
    if w:
        check_principal_point(cx, cy, w, h, where)
    return fx, fy, cx, cy, w, h


def check_principal_point(cx: float, cy: float, width: int, height: int, where: str) -> None:
    if not (0 <= cx <= width and 0 <= cy <= height):
        raise JlawError(f"{where}: principal point ({cx:g}, {cy:g}) lies outside the {width} x {height} image")


def check_depth_scale(v, where: str) -> float:
    """A depth scale: a finite positive number (JSON: a number, not a string, null or boolean)."""
    x = _number(v, where, "depth_scale", strict=True)
    if x <= 0:
        raise JlawError(f"{where}: depth_scale must be positive (units per metre), got {v!r}")
    return x


def depth_metres(a: np.ndarray, mode: str, depth_scale: float, path: str | os.PathLike) -> np.ndarray:
    """(H, W) float32 metres of a depth image read by Pillow as ``a`` in ``mode`` (0 = no measurement)."""
    if mode in INTEGER_DEPTH_MODES:
        return a.astype(np.float32) / np.float32(depth_scale)
    if mode in FLOAT_DEPTH_MODES:
        m = a.astype(np.float32)
        m[~np.isfinite(m)] = 0.0  # NaN / Inf: no measurement
        if (m < 0).any():
            raise JlawError(f"{path}: a float depth image (metres) has negative values")
        return m
    bits = "8-bit" if mode in ("L", "P", "1") else f"mode {mode!r}"
    raise JlawError(
        f"{path}: a {bits} depth image; depth must be a 16-bit image (depth_scale units per metre, TUM's "
        "5000) or a float image in metres"
    )


def depth_image_size(files, what: str = "depth") -> tuple[int, int]:
    """(width, height) shared by every depth image of ``files`` (None entries skipped), read from the headers;
    refused when they differ (one set of intrinsics is scaled to one size) or when one is not a 16-bit or float
    image, so a bad frame is found before any work, not when it is first read."""
    from PIL import Image, UnidentifiedImageError

    size, first = None, None
    for f in files:
        if f is None:
            continue
        try:
            with Image.open(f) as img:
                s, mode = img.size, img.mode
        except FileNotFoundError:
            raise JlawError(f"{f}: image file does not exist") from None
        except (UnidentifiedImageError, OSError, SyntaxError) as exc:
            raise JlawError(f"{f}: cannot read image ({exc})") from None
        if mode not in INTEGER_DEPTH_MODES + FLOAT_DEPTH_MODES:
            depth_metres(np.zeros((0, 0)), mode, 1.0, f)  # the one message for a depth image of the wrong kind
        if size is None:
            size, first = s, f
        elif s != size:
            raise JlawError(
                f"{f}: a {s[0]} x {s[1]} {what} image, but {Path(first).name} is {size[0]} x {size[1]}: every "
                f"{what} image of a sequence must have the same size"
            )
    if size is None:
        raise JlawError(f"no {what} image")
    return size


def depth_camera(seq: Sequence) -> Camera:
    """The intrinsics of ``seq`` (a `jlaw_gtsam.data.sequence.Sequence` with depth) for its depth images: every
    depth image the same size, the camera scaled to it, its principal point inside it."""
    size = depth_image_size(seq.depth_files)
    cam = seq.camera.for_image(*size)
    check_principal_point(cam.cx, cam.cy, size[0], size[1], f"{seq.root}: intrinsics for the depth images")
    return cam


__all__ = [
    "depth_camera",
    "check_intrinsics",
    "check_principal_point",
    "check_depth_scale",
    "depth_metres",
    "depth_image_size",
    "INTEGER_DEPTH_MODES",
    "FLOAT_DEPTH_MODES",
]
