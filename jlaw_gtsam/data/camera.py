"""Camera intrinsics for recordings that ship none: TUM's published calibrations, a file, or four numbers.

A TUM RGB-D download (and Bonn RGB-D Dynamic) holds images and lists but no
intrinsics file: the calibration is published on the dataset's web page. So
``--camera`` takes

- ``fr1`` / ``fr2`` / ``fr3``: the published Freiburg calibrations (`TUM_CAMERAS`);
- ``fx,fy,cx,cy[,depth_scale]``: four (or five) numbers, commas or spaces;
- ``FILE``: a text file whose one data line holds the same numbers
  (``intrinsics.txt`` of `jlaw_gtsam.data.sequence` is such a file);

and without ``--camera`` the calibration is detected from the directory name
(``rgbd_dataset_freiburg1_*`` ...). When none of these says it, `resolve_camera`
raises an error that names the option: guessing a focal length gives a
silently wrong metric trajectory.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.data.sequence import Camera
from jlaw_gtsam.data.tum import DEFAULT_DEPTH_SCALE

#: published TUM RGB-D calibrations (fx, fy, cx, cy) of the 640 x 480 images (fr1/fr2 carry lens distortion
#: that the dataset leaves in the images; fr3 is undistorted)
TUM_CAMERAS = {
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
TUM_SIZE = (640, 480)
_NAME = re.compile(r"freiburg([123])", re.IGNORECASE)


def tum_camera(name: str) -> Camera:
    """The published calibration ``fr1``, ``fr2`` or ``fr3`` (640 x 480)."""
    key = name.lower().replace("freiburg", "fr")
    if key not in TUM_CAMERAS:
        raise JlawError(f"--camera {name!r}: unknown calibration (built in: {', '.join(TUM_CAMERAS)})")
    return Camera(*TUM_CAMERAS[key], *TUM_SIZE)


def detect_camera(root: str | os.PathLike) -> str | None:
    """``fr1``/``fr2``/``fr3`` from a TUM directory name (``rgbd_dataset_freiburg2_desk``), else None."""
    m = _NAME.search(Path(root).resolve().name)
    return f"fr{m.group(1)}" if m else None


def _numbers(text: str, what: str) -> tuple[Camera, float]:
    parts = [p for p in re.split(r"[\s,]+", text.strip()) if p]
    if len(parts) not in (4, 5):
        raise JlawError(f"{what}: expected fx,fy,cx,cy[,depth_scale] (4 or 5 numbers), got {text.strip()!r}")
    try:
        v = [float(p) for p in parts]
    except ValueError:
        raise JlawError(f"{what}: intrinsics must be numbers, got {text.strip()!r}") from None
    if not all(math.isfinite(x) for x in v) or v[0] <= 0 or v[1] <= 0:
        raise JlawError(f"{what}: fx and fy must be positive and every value finite, got {text.strip()!r}")
    scale = v[4] if len(v) == 5 else DEFAULT_DEPTH_SCALE
    if not scale > 0:
        raise JlawError(f"{what}: depth_scale must be positive, got {scale}")
    return Camera(v[0], v[1], v[2], v[3]), scale


def parse_camera(spec: str) -> tuple[Camera, float]:
    """(intrinsics, depth scale) of a ``--camera`` value (see the module docstring)."""
    spec = str(spec).strip()
    if spec.lower().replace("freiburg", "fr") in TUM_CAMERAS:
        return tum_camera(spec), DEFAULT_DEPTH_SCALE
    p = Path(spec)
    if p.is_file():
        try:
            rows = [ln for ln in p.read_text(encoding="utf-8").splitlines() if ln.strip() and not ln.startswith("#")]
        except (OSError, UnicodeDecodeError) as exc:
            raise JlawError(f"--camera {spec}: cannot read the file ({exc})") from None
        if len(rows) != 1:
            raise JlawError(f"--camera {spec}: expected one data line 'fx fy cx cy [depth_scale]', found {len(rows)}")
        return _numbers(rows[0], f"--camera {spec}")
    if re.fullmatch(r"[\d.eE+\-,\s]+", spec):
        return _numbers(spec, f"--camera {spec!r}")
    raise JlawError(f"--camera {spec!r}: not fr1/fr2/fr3, an existing file, or fx,fy,cx,cy[,depth_scale]")


def resolve_camera(
    root: str | os.PathLike, spec: str | None, existing: Camera | None = None, existing_scale: float | None = None
) -> tuple[Camera, float, str]:
    """(intrinsics, depth scale, where they came from) for the sequence in ``root``.

    ``spec`` (``--camera``) wins; else the directory's own file (``existing``: scene.json / intrinsics.txt);
    else the calibration named by the directory; else an error naming ``--camera``.
    """
    if spec:
        cam, scale = parse_camera(spec)
        return cam, scale, f"--camera {spec}"
    if existing is not None:
        return existing, float(existing_scale or DEFAULT_DEPTH_SCALE), "the sequence's intrinsics file"
    name = detect_camera(root)
    if name is not None:
        return tum_camera(name), DEFAULT_DEPTH_SCALE, f"{name} (from the directory name)"
    raise JlawError(
        f"{root}: the camera intrinsics are not known (no scene.json or intrinsics.txt, and the directory name "
        "does not say freiburg1/2/3); pass --camera fr1|fr2|fr3|FILE|fx,fy,cx,cy[,depth_scale]"
    )


__all__ = ["TUM_CAMERAS", "TUM_SIZE", "tum_camera", "detect_camera", "parse_camera", "resolve_camera"]
