"""Stand-in SE(3) scenes in the TUM layout: a textured room, moving distractors, a camera that comes back.

Real dynamic-scene data (Wild-SLAM Mocap, Bonn) cannot be fetched here, so
this module makes sequences in the same layout (`jlaw_gtsam.data.tum`) with
the same difficulties: a hand-held camera flying several varied laps around a
room (revisits with similar views), and a few boxes moving on their own paths
through its view (the scene is not static).

**Layouts** (`LAYOUTS`): ``"shared-room"`` (the default, as Wild-SLAM's
scene1, one room recorded several times) draws the room itself (walls,
textures, posters, cabinets) once from ``(seed, 0)`` and, per sequence
``index``, its own camera path (lap time, direction, path size, height,
phases), its own moving distractors and its own lighting (light position,
ambient and diffuse gains) from ``(seed, index)``; ``"per-room"`` (the earlier
stand-in) draws a different room for every sequence.

**Room** (`make_room`): a box room, 4.4-6.8 m by 4.4-6.8 m, 2.5-3.2 m high,
z up, floor at z = 0, centred on the origin. Walls are cut into panels
textured with tiled grey photographs (brick, gravel, grass, moon) in seeded
tints; 6-9 posters (colour and grey photographs from ``skimage.data``, aspect
kept) hang on the walls; 2-3 static cabinets stand in corners; 2-4
distractor boxes (person- or crate-sized, photo-textured) move on Lissajous
paths in the middle of the room while turning. One point light under the
ceiling. Everything is drawn from the seed: the layout, textures, tints,
poster places and distractor paths.

**Camera** (`Room.camera_pose(t)`, ``t`` in seconds from the start): a loop
around the room on an ellipse at 0.62 of the half-extents, one lap every
9-13 s (seeded) with a speed wobble, radius wobble within a lap and a slow
radius change between laps, height 1.2-1.5 m with a wobble within a lap and a
slow change between laps, looking across the room at a target beyond the
centre that pans +-40 deg (so laps see the same places from similar but not
identical views), plus hand-held sway (about 1 cm, 1 deg). The pose is a 4x4
camera-to-world matrix in the OpenCV / TUM camera frame (x right, y down,
z forward). The camera keeps at least `MIN_CLEARANCE` from every box
(checked when a scene is generated).

**Odometry** (`OdometryModel`, `simulate_odometry`): the measured relative
pose of each step, from the true one ``T_k^-1 T_{k+1} = Exp([w, v])``::

    w_meas = w + yaw_bias * dt * u_k + rot_sigma * n_w
    v_meas = (1 + scale_bias) * v + (trans_sigma + trans_sigma_rel * |v|) * n_v
    odometry_k = Exp([w_meas, v_meas])

with ``u_k = R_k^T e_z`` the world's up axis in the camera frame (a yaw bias
is a slow turn about gravity), ``n_w, n_v ~ N(0, I_3)`` independent per step,
and, per scene, ``yaw_bias`` (rad/s) and ``scale_bias`` drawn with random
sign from the model's ranges. Composed from the first true pose, the
odometry drifts: heading by about ``yaw_bias * t``, and a growing position
error. The values drawn are written to ``scene.json``.

**A scene directory** (`generate_scene`): the TUM layout (``rgb/``, ``rgb.txt``,
``depth/``, ``depth.txt``, ``groundtruth.txt``) plus ``odometry.txt``
(``t_from t_to tx ty tz qx qy qz qw``, ``T_from^-1 T_to``) and ``scene.json``
(seed, index, split, intrinsics, distractor count, the room and odometry
parameters). Frames are at ``fps`` (30) from timestamp ``TIME_ORIGIN``.
Same seed and index give identical pixels. `generate_scenes` makes a set:
scene ``i`` is drawn from ``(seed, i)``; the first half is split "train",
the rest "test".

**Revisits** (`jlaw_gtsam.data.revisits.find_pose_revisits`): pairs of frames at nearly the same place and
viewing direction, apart in time: the classical loop closures.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jlaw_gtsam.data.render import Mesh

import numpy as np

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.io import size_text, write_error, write_json_atomic
from jlaw_gtsam.core.lie import relative, se3_exp, se3_log
from jlaw_gtsam.data.calibration import check_depth_scale, check_intrinsics
from jlaw_gtsam.data.tum import (
    DEFAULT_DEPTH_SCALE,
    TumSequence,
    TumWriter,
    load_tum,
    read_relative_poses,
    write_relative_poses,
)

FORMAT = "jlaw-scene/1"
TIME_ORIGIN = 1_700_000_000.0
TEXTURE_SIZE = 256
MIN_CLEARANCE = 0.25
#: tiled grey photographs for walls, floor and ceiling
SURFACES = ("brick", "gravel", "grass", "moon")
#: photographs for posters, cabinets and distractors (colour, then grey)
PHOTOS = (
    "astronaut",
    "coffee",
    "chelsea",
    "rocket",
    "cat",
    "hubble_deep_field",
    "immunohistochemistry",
    "retina",
    "camera",
    "coins",
    "clock",
    "page",
    "text",
)
TEXTURES = SURFACES + PHOTOS
#: scene-set layouts: one room seen by every sequence (as Wild-SLAM scene1), or a room per sequence
LAYOUTS = ("shared-room", "per-room")
DEFAULT_LAYOUT = "shared-room"
#: lighting of the per-room layout (the renderer's defaults); shared-room sequences draw their own
AMBIENT, DIFFUSE = 0.45, 0.75


# ---------------------------------------------------------------- textures


@lru_cache(maxsize=1)
def _photographs() -> tuple[tuple[np.ndarray, ...], dict[str, float]]:
    try:
        import skimage.data as data
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise JlawError("scene textures need the 'scikit-image' package (pip install scikit-image)") from exc
    from PIL import Image

    layers, aspects = [], {}
    for name in TEXTURES:
        a = np.asarray(getattr(data, name)())
        aspects[name] = a.shape[0] / a.shape[1]
        if a.ndim == 2:
            a = np.repeat(a[:, :, None], 3, axis=2)
        img = Image.fromarray(np.ascontiguousarray(a[:, :, :3]).astype(np.uint8))
        layers.append(np.asarray(img.resize((TEXTURE_SIZE, TEXTURE_SIZE), Image.Resampling.LANCZOS), np.uint8))
    return tuple(layers), aspects


def texture_images() -> tuple[np.ndarray, ...]:
    """The texture layers, in `TEXTURES` order: RGB uint8, TEXTURE_SIZE square (photos from skimage.data)."""
    return _photographs()[0]


def photo_aspect(name: str) -> float:
    """Height / width of a ``skimage.data`` photograph."""
    return _photographs()[1][name]


def _layer(name: str) -> int:
    return TEXTURES.index(name)


# ---------------------------------------------------------------- camera model


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in pixels; pixel centres at integer coordinates (OpenCV / TUM)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    @staticmethod
    def for_size(width: int, height: int | None = None, hfov_deg: float = 65.0) -> Intrinsics:
        height = width if height is None else height
        if width < 8 or height < 8:
            raise JlawError(f"image size must be at least 8x8, got {width}x{height}")
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return Intrinsics(int(width), int(height), f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def resized(self, width: int, height: int) -> Intrinsics:
        """The intrinsics of the same camera with images resized to ``width`` x ``height``."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            int(width), int(height), self.fx * sx, self.fy * sy, (self.cx + 0.5) * sx - 0.5, (self.cy + 0.5) * sy - 0.5
        )


def look_at(position: np.ndarray, target: np.ndarray, roll: float = 0.0, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Camera-to-world pose at ``position`` looking at ``target`` (OpenCV camera frame, z up world)."""
    p = np.asarray(position, float)
    z = np.asarray(target, float) - p
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    n = np.linalg.norm(x)
    if n < 1e-9:
        raise JlawError("look_at: viewing direction parallel to the up axis")
    x /= n
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2] = c * x + s * y, -s * x + c * y, z
    T[:3, 3] = p
    return T


# ---------------------------------------------------------------- room


@dataclass
class Box:
    """A box standing on the floor: centre xy, size (sx, sy, sz), yaw; one texture per face (+x -x +y -y top bottom)."""

    center: tuple[float, float]
    size: tuple[float, float, float]
    yaw: float
    faces: tuple[str, ...]
    tints: tuple[tuple[float, float, float], ...]

    def pose(self) -> np.ndarray:
        return _box_pose(self.center, self.size[2], self.yaw)


@dataclass
class Distractor:
    """A box on a path of its own: ``xy(t) = centre + amp * sin(omega t + phase)`` per axis, turning as it goes."""

    box: Box
    amp: tuple[float, float]
    omega: tuple[float, float]
    phase: tuple[float, float]
    yaw_rate: float
    yaw_wobble: float

    def pose(self, t: float) -> np.ndarray:
        cx, cy = self.box.center
        x = cx + self.amp[0] * math.sin(self.omega[0] * t + self.phase[0])
        y = cy + self.amp[1] * math.sin(self.omega[1] * t + self.phase[1])
        yaw = self.box.yaw + self.yaw_rate * t + self.yaw_wobble * math.sin(0.7 * t + self.phase[0])
        return _box_pose((x, y), self.box.size[2], yaw)


def _box_pose(xy, height: float, yaw: float) -> np.ndarray:
    T = np.eye(4)
    c, s = math.cos(yaw), math.sin(yaw)
    T[:2, :2] = [[c, -s], [s, c]]
    T[:3, 3] = (xy[0], xy[1], height / 2)
    return T


@dataclass
class Poster:
    wall: int  # 0: +x, 1: -x, 2: +y, 3: -y
    photo: str
    along: float  # centre, metres from the wall's left end (seen from inside)
    height: float  # centre height
    width: float
    tint: tuple[float, float, float]


@dataclass
class CameraPath:
    """The parameters of the camera loop (see the module docstring)."""

    lap_seconds: float
    direction: float  # +1 counter-clockwise seen from above, -1 clockwise
    ellipse: tuple[float, float]
    height: float
    phases: tuple[float, ...]
    sway: tuple[tuple[float, float, float], ...]  # (amplitude, frequency Hz, phase) per sway term

    def theta(self, t) -> np.ndarray:
        w = 2 * np.pi / self.lap_seconds
        return self.direction * (w * t + 0.25 * np.sin(w * t / 1.7 + self.phases[0]) + self.phases[1])


@dataclass
class Room:
    """One seeded room: geometry, textures, distractor paths, light and camera path (no rendering state)."""

    seed: tuple[int, int]
    half: tuple[float, float]  # half-extents in x and y
    height: float
    wall_panels: list[list[tuple[str, tuple[float, float, float], float]]]  # per wall: (surface, tint, length)
    floor: tuple[str, tuple[float, float, float]]
    ceiling: tuple[str, tuple[float, float, float]]
    tile: float  # metres per texture tile on walls, floor and ceiling
    posters: list[Poster]
    cabinets: list[Box]
    distractors: list[Distractor]
    light: tuple[float, float, float]
    camera: CameraPath
    info: dict = field(default_factory=dict)
    ambient: float = AMBIENT
    diffuse: float = DIFFUSE
    layout: str = "per-room"

    # ---- camera
    def camera_pose(self, t: float) -> np.ndarray:
        """Camera-to-world pose at ``t`` seconds from the start."""
        return self.camera_poses(np.array([t], float))[0]

    def camera_poses(self, times: np.ndarray) -> np.ndarray:
        t = np.asarray(times, float)
        c = self.camera
        ph = c.phases
        th = c.theta(t)
        r = 1 + 0.05 * np.sin(3 * th + ph[2]) + 0.05 * np.sin(2 * np.pi * t / 23.0 + ph[3])
        pos = np.stack(
            [
                c.ellipse[0] * r * np.cos(th),
                c.ellipse[1] * r * np.sin(th),
                c.height + 0.12 * np.sin(2 * th + ph[4]) + 0.18 * np.sin(2 * np.pi * t / 31.0 + ph[5]),
            ],
            1,
        )
        delta = 0.5 * np.sin(th + ph[6]) + 0.2 * np.sin(2 * np.pi * t / 37.0 + ph[7])
        look = th + np.pi + delta
        target = np.stack(
            [0.45 * self.half[0] * np.cos(look), 0.45 * self.half[1] * np.sin(look), 1.1 + 0.25 * np.sin(th + ph[8])], 1
        )
        roll = 0.02 * np.sin(2 * np.pi * t / 5.3 + ph[9])
        for k, (amp, freq, phase) in enumerate(c.sway):
            wave = amp * np.sin(2 * np.pi * freq * t + phase)
            pos[:, k % 3] += wave
            target[:, (k + 1) % 3] += 2 * wave
        return np.stack([look_at(pos[k], target[k], roll[k]) for k in range(len(t))])

    # ---- moving things
    def distractor_poses(self, t: float) -> list[np.ndarray]:
        return [d.pose(t) for d in self.distractors]

    def clearance(self, position: np.ndarray, t: float) -> float:
        """Distance from a point to the nearest box (cabinet or distractor at time ``t``) or wall/floor/ceiling."""
        p = np.asarray(position, float)
        dist = [self.half[0] - abs(p[0]), self.half[1] - abs(p[1]), p[2], self.height - p[2]]
        for b, T in [(c, c.pose()) for c in self.cabinets] + [(d.box, d.pose(t)) for d in self.distractors]:
            local = T[:3, :3].T @ (p - T[:3, 3])
            out = np.maximum(np.abs(local) - np.asarray(b.size) / 2, 0)
            inside = -float(np.min(np.asarray(b.size) / 2 - np.abs(local)))
            dist.append(float(np.linalg.norm(out)) if out.any() else inside)
        return float(min(dist))

    # ---- geometry for the renderer
    def static_mesh(self) -> Mesh:
        from jlaw_gtsam.data.render import Mesh, box, quad, transform_mesh

        a, b, h = self.half[0], self.half[1], self.height
        parts = []
        for w, panels in enumerate(self.wall_panels):
            left, right, normal = _wall_frame(w, a, b)
            s = 0.0
            for surface, tint, length in panels:
                p0, p1 = left + right * s, left + right * (s + length)
                corners = [np.r_[p0, h], np.r_[p1, h], np.r_[p1, 0.0], np.r_[p0, 0.0]]
                parts.append(
                    quad(corners, np.r_[normal, 0.0], _layer(surface), tint, (length / self.tile, h / self.tile))
                )
                s += length
        fl, ft = self.floor
        parts.append(
            quad(
                [[-a, b, 0], [a, b, 0], [a, -b, 0], [-a, -b, 0]],
                [0, 0, 1],
                _layer(fl),
                ft,
                (2 * a / self.tile, 2 * b / self.tile),
            )
        )
        cl, ct = self.ceiling
        parts.append(
            quad(
                [[-a, -b, h], [a, -b, h], [a, b, h], [-a, b, h]],
                [0, 0, -1],
                _layer(cl),
                ct,
                (2 * a / self.tile, 2 * b / self.tile),
            )
        )
        for p in self.posters:
            left, right, normal = _wall_frame(p.wall, a, b)
            ph = p.width * photo_aspect(p.photo)
            c0 = left + right * (p.along - p.width / 2) + normal * 0.01
            c1 = left + right * (p.along + p.width / 2) + normal * 0.01
            top, bot = p.height + ph / 2, p.height - ph / 2
            parts.append(
                quad(
                    [np.r_[c0, top], np.r_[c1, top], np.r_[c1, bot], np.r_[c0, bot]],
                    np.r_[normal, 0.0],
                    _layer(p.photo),
                    p.tint,
                )
            )
        for c in self.cabinets:
            parts.append(transform_mesh(box(c.size, [_layer(f) for f in c.faces], c.tints), c.pose()))
        return Mesh.concat(parts)

    def moving_meshes(self) -> list[Mesh]:
        from jlaw_gtsam.data.render import box

        return [box(d.box.size, [_layer(f) for f in d.box.faces], d.box.tints) for d in self.distractors]

    def renderer(self, intrinsics: Intrinsics, supersample: int = 2, context=None) -> RoomRenderer:
        return RoomRenderer(self, intrinsics, supersample=supersample, context=context)

    def describe(self) -> dict:
        """A JSON-able summary (for scene.json)."""
        return {
            "size": [2 * self.half[0], 2 * self.half[1], self.height],
            "walls": [[p[0] for p in panels] for panels in self.wall_panels],
            "floor": self.floor[0],
            "ceiling": self.ceiling[0],
            "posters": [p.photo for p in self.posters],
            "cabinets": len(self.cabinets),
            "distractors": [
                {
                    "size": list(d.box.size),
                    "faces": list(d.box.faces),
                    "amplitude": list(d.amp),
                    "period_s": [2 * math.pi / w for w in d.omega],
                }
                for d in self.distractors
            ],
            "layout": self.layout,
            "light": list(self.light),
            "ambient": self.ambient,
            "diffuse": self.diffuse,
            "camera": {
                "lap_seconds": self.camera.lap_seconds,
                "direction": self.camera.direction,
                "ellipse": list(self.camera.ellipse),
                "height": self.camera.height,
            },
        }


def _wall_frame(w: int, a: float, b: float):
    """(left end xy, unit direction to the right, inward normal xy) of wall ``w`` seen from inside."""
    return {
        0: (np.array([a, b]), np.array([0.0, -1.0]), np.array([-1.0, 0.0])),
        1: (np.array([-a, -b]), np.array([0.0, 1.0]), np.array([1.0, 0.0])),
        2: (np.array([-a, b]), np.array([1.0, 0.0]), np.array([0.0, -1.0])),
        3: (np.array([a, -b]), np.array([-1.0, 0.0]), np.array([0.0, 1.0])),
    }[w]


def _tint(rng, lo=0.55) -> tuple[float, float, float]:
    return tuple(float(v) for v in rng.uniform(lo, 1.0, 3))


def make_room(seed: int, index: int = 0, layout: str = DEFAULT_LAYOUT) -> Room:
    """The room of scene ``index`` of a set drawn with ``seed`` (independent of frame count and image size).

    ``layout="shared-room"``: the room of ``(seed, 0)`` with the camera path, distractors and lighting of
    ``(seed, index)``; ``"per-room"``: everything from ``(seed, index)`` (the draws of the earlier stand-in).
    """
    if seed < 0 or index < 0:
        raise JlawError(f"seed and index must be non-negative, got seed={seed}, index={index}")
    if layout not in LAYOUTS:
        raise JlawError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    shared = layout == "shared-room"
    room_rng, dyn, cam = (np.random.default_rng(s) for s in np.random.SeedSequence([seed, index]).spawn(3))
    if shared:
        room_rng = np.random.default_rng(np.random.SeedSequence([seed, 0]).spawn(3)[0])
    layout = room_rng  # the room's geometry and textures
    a, b = (float(v) for v in layout.uniform(2.2, 3.4, 2))
    h = float(layout.uniform(2.5, 3.2))
    tile = float(layout.uniform(1.0, 1.6))
    panels = []
    for w in range(4):
        length = 2 * (b if w < 2 else a)
        n = int(layout.integers(1, 4))
        cuts = np.sort(layout.uniform(0.2, 0.8, n - 1)) * length
        lengths = np.diff(np.r_[0.0, cuts, length])
        panels.append([(str(layout.choice(SURFACES)), _tint(layout), float(L)) for L in lengths])
    floor = (str(layout.choice(["gravel", "grass", "brick"])), _tint(layout, 0.45))
    ceiling = (str(layout.choice(SURFACES)), _tint(layout, 0.8))
    # posters: photographs at random places on the walls, not overlapping
    n_posters = int(layout.integers(6, 10))
    photos = [str(p) for p in layout.permutation(PHOTOS)]
    posters, taken = [], {w: [] for w in range(4)}
    for photo in photos:
        if len(posters) == n_posters:
            break
        for _ in range(30):
            w = int(layout.integers(0, 4))
            length = 2 * (b if w < 2 else a)
            width = float(layout.uniform(0.7, 1.3))
            ph = width * photo_aspect(photo)
            along = float(layout.uniform(0.9 + width / 2, length - 0.9 - width / 2))
            zc = float(layout.uniform(max(1.0, ph / 2 + 0.3), min(1.9, h - ph / 2 - 0.2)))
            if all(abs(along - o) > (width + ow) / 2 + 0.1 for o, ow in taken[w]):
                taken[w].append((along, width))
                tint = (1.0, 1.0, 1.0) if photo in PHOTOS[:8] else _tint(layout, 0.7)
                posters.append(Poster(w, photo, along, zc, width, tint))
                break
    # cabinets in corners
    cabinets = []
    corners = layout.permutation(4)[: int(layout.integers(2, 4))]
    for k in corners:
        sx, sy = (float(v) for v in layout.uniform(0.4, 0.7, 2))
        sz = float(layout.uniform(0.5, 1.2))
        cx = (a - 0.1 - sx / 2) * (1 if k % 2 == 0 else -1)
        cy = (b - 0.1 - sy / 2) * (1 if k < 2 else -1)
        faces = tuple(str(f) for f in layout.choice(PHOTOS + SURFACES, 6))
        cabinets.append(Box((cx, cy), (sx, sy, sz), 0.0, faces, tuple(_tint(layout, 0.7) for _ in range(6))))
    # distractors: person- or crate-sized boxes wandering in the middle
    distractors = []
    for _ in range(int(dyn.integers(2, 5))):
        if dyn.random() < 0.5:
            size = (float(dyn.uniform(0.3, 0.4)), float(dyn.uniform(0.25, 0.35)), float(dyn.uniform(1.3, 1.8)))
        else:
            size = tuple(float(v) for v in dyn.uniform(0.3, 0.45, 3))
        photo = [str(p) for p in dyn.choice(PHOTOS[:8], 2, replace=False)]
        faces = (photo[0], photo[0], photo[1], photo[1], photo[1], photo[1])
        amp = (float(dyn.uniform(0.16, 0.22) * a), float(dyn.uniform(0.16, 0.22) * b))
        centre = (float(dyn.uniform(-0.03, 0.03) * a), float(dyn.uniform(-0.03, 0.03) * b))
        omega = tuple(float(2 * np.pi / dyn.uniform(5.0, 12.0)) for _ in range(2))
        phase = tuple(float(v) for v in dyn.uniform(0, 2 * np.pi, 2))
        distractors.append(
            Distractor(
                Box(centre, size, float(dyn.uniform(0, 2 * np.pi)), faces, tuple((1.0, 1.0, 1.0) for _ in range(6))),
                amp,
                omega,
                phase,
                float(dyn.uniform(-0.6, 0.6)),
                float(dyn.uniform(0.0, 0.5)),
            )
        )
    light = (float(layout.uniform(-0.3, 0.3) * a), float(layout.uniform(-0.3, 0.3) * b), h - 0.3)
    ambient, diffuse = AMBIENT, DIFFUSE
    if shared:  # lighting of this sequence (the room's light fitting moved, brighter or dimmer)
        lit = np.random.default_rng(np.random.SeedSequence([seed, index, 2]))
        light = (
            float(lit.uniform(-0.35, 0.35) * a),
            float(lit.uniform(-0.35, 0.35) * b),
            h - float(lit.uniform(0.2, 0.6)),
        )
        ambient, diffuse = float(lit.uniform(0.3, 0.6)), float(lit.uniform(0.5, 0.95))
    sway = tuple(
        (float(cam.uniform(0.004, 0.012)), float(cam.uniform(0.3, 1.5)), float(cam.uniform(0, 2 * np.pi)))
        for _ in range(6)
    )
    lap = float(cam.uniform(9.0, 13.0))
    direction = float(cam.choice([-1.0, 1.0]))
    height = float(cam.uniform(1.2, 1.5))
    phases = tuple(float(v) for v in cam.uniform(0, 2 * np.pi, 10))
    frac = float(cam.uniform(0.56, 0.66)) if shared else 0.62  # shared room: paths of different sizes
    camera = CameraPath(
        lap_seconds=lap,
        direction=direction,
        ellipse=(frac * a, frac * b),
        height=height,
        phases=phases,
        sway=sway,
    )
    return Room(
        seed=(int(seed), int(index)),
        half=(a, b),
        height=h,
        wall_panels=panels,
        floor=floor,
        ceiling=ceiling,
        tile=tile,
        posters=posters,
        cabinets=cabinets,
        distractors=distractors,
        light=light,
        camera=camera,
        ambient=ambient,
        diffuse=diffuse,
        layout="shared-room" if shared else "per-room",
    )


class RoomRenderer:
    """Renders a `Room` through `jlaw_gtsam.data.render.Renderer`: ``render(pose, t) -> (rgb, depth)``."""

    def __init__(self, room: Room, intrinsics: Intrinsics, supersample: int = 2, context=None):
        from jlaw_gtsam.data.render import Renderer

        self.room = room
        self.intrinsics = intrinsics
        self.renderer = Renderer(
            intrinsics.width,
            intrinsics.height,
            intrinsics.K,
            texture_images(),
            room.static_mesh(),
            room.moving_meshes(),
            light_pos=room.light,
            ambient=room.ambient,
            diffuse=room.diffuse,
            falloff=max(room.half) * 1.5,
            supersample=supersample,
            texture_size=TEXTURE_SIZE,
            context=context,
        )

    def render(self, pose: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(rgb (H, W, 3) uint8, depth (H, W) float32 metres) seen from ``pose`` with distractors at time ``t``."""
        return self.renderer.render(pose, self.room.distractor_poses(t))

    def close(self) -> None:
        self.renderer.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------- odometry


@dataclass(frozen=True)
class OdometryModel:
    """Drifting odometry (see the module docstring). Bias ranges are drawn per scene with a random sign."""

    rot_sigma: float = 0.001  # rad per step, per axis
    trans_sigma: float = 0.0005  # m per step, per axis
    trans_sigma_rel: float = 0.02  # extra per-axis sigma, as a fraction of the step length
    yaw_bias_range: tuple[float, float] = (0.003, 0.008)  # rad/s
    scale_bias_range: tuple[float, float] = (0.01, 0.03)

    @staticmethod
    def exact() -> OdometryModel:
        """No noise and no bias: odometry equal to the true relative poses."""
        return OdometryModel(0.0, 0.0, 0.0, (0.0, 0.0), (0.0, 0.0))


def simulate_odometry(
    poses: np.ndarray,
    timestamps: np.ndarray,
    model: OdometryModel = OdometryModel(),
    rng: np.random.Generator | int = 0,
    *,
    yaw_bias: float | None = None,
    scale_bias: float | None = None,
) -> tuple[np.ndarray, dict]:
    """Measured relative poses (N-1, 4, 4) of a trajectory, and the biases drawn ({'yaw_bias', 'scale_bias'}).

    ``yaw_bias`` / ``scale_bias`` override the drawn values.
    """
    rng = np.random.default_rng(rng) if not isinstance(rng, np.random.Generator) else rng
    poses = np.asarray(poses, float)
    ts = np.asarray(timestamps, float)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or len(ts) != len(poses) or len(ts) < 2:
        raise JlawError(f"need (N, 4, 4) poses and N timestamps with N >= 2, got {poses.shape} and {ts.shape}")
    sign = rng.choice([-1.0, 1.0], 2)
    drawn_yaw = float(sign[0] * rng.uniform(*model.yaw_bias_range))
    drawn_scale = float(sign[1] * rng.uniform(*model.scale_bias_range))
    yaw_bias = drawn_yaw if yaw_bias is None else float(yaw_bias)
    scale_bias = drawn_scale if scale_bias is None else float(scale_bias)
    noise = rng.standard_normal((len(ts) - 1, 6))
    out = np.empty((len(ts) - 1, 4, 4))
    for k in range(len(ts) - 1):
        xi = se3_log(relative(poses[k], poses[k + 1]))
        w, v = xi[:3], xi[3:]
        up = poses[k][:3, :3].T @ np.array([0.0, 0.0, 1.0])
        dt = ts[k + 1] - ts[k]
        w_m = w + yaw_bias * dt * up + model.rot_sigma * noise[k, :3]
        v_m = (1 + scale_bias) * v + (model.trans_sigma + model.trans_sigma_rel * np.linalg.norm(v)) * noise[k, 3:]
        out[k] = se3_exp(np.r_[w_m, v_m])
    return out, {"yaw_bias": yaw_bias, "scale_bias": scale_bias}


# ---------------------------------------------------------------- scene directories


def scene_name(index: int) -> str:
    return f"scene_{index:02d}"


def split_of(index: int, scenes: int) -> str:
    """'train' for the first half of a set (at least one scene), 'test' for the rest."""
    return "train" if index < max(1, scenes // 2) else "test"


def _identity(meta: dict) -> dict:
    keys = ("format", "seed", "index", "split", "frames", "fps", "intrinsics", "depth", "supersample")
    return {**{k: meta.get(k) for k in keys}, "layout": meta.get("layout", "per-room")}  # older sets: per-room


def generate_scene(
    out_dir: str | os.PathLike,
    seed: int,
    index: int = 0,
    *,
    frames: int = 600,
    size: int = 128,
    fps: float = 30.0,
    split: str = "train",
    depth: bool = True,
    supersample: int = 2,
    odometry: OdometryModel = OdometryModel(),
    progress: Callable[[int], None] | None = None,
    context=None,
    layout: str = DEFAULT_LAYOUT,
) -> Path:
    """Render scene ``index`` of ``seed`` into the directory ``out_dir`` (created; its parent must exist).

    The scene is written into a hidden sibling directory and renamed into
    place when complete, so ``out_dir`` either holds a whole scene or nothing.
    ``progress(k)`` is called after each rendered frame with the number done.
    """
    out = Path(out_dir)
    if frames < 2:
        raise JlawError(f"a scene needs at least 2 frames, got {frames}")
    if fps <= 0:
        raise JlawError(f"fps must be positive, got {fps}")
    if split not in ("train", "test"):
        raise JlawError(f"split must be 'train' or 'test', got {split!r}")
    if not out.parent.is_dir():
        raise JlawError(f"output directory {out.parent} does not exist")
    if out.exists():
        raise JlawError(f"{out} already exists")
    room = make_room(seed, index, layout)
    intr = Intrinsics.for_size(size)
    rel_t = np.arange(frames) / fps
    stamps = TIME_ORIGIN + rel_t
    poses = room.camera_poses(rel_t)
    for k in range(frames):  # the generator's promise: the camera never enters or grazes a box
        c = room.clearance(poses[k, :3, 3], rel_t[k])
        if c < MIN_CLEARANCE:
            raise JlawError(
                f"scene {index} of seed {seed}: camera within {c:.2f} m of an object at frame {k} "
                f"(generator bug; try another seed)"
            )
    odo_rng = np.random.default_rng(np.random.SeedSequence([seed, index, 1]))
    odo, biases = simulate_odometry(poses, rel_t, odometry, odo_rng)
    tmp = out.parent / f".{out.name}.partial"
    if tmp.exists():
        shutil.rmtree(tmp)
    header = f"jlaw_gtsam stand-in scene: seed {seed}, index {index}, split {split}, layout {layout}"
    try:
        rr = RoomRenderer(room, intr, supersample=supersample, context=context)
        try:
            with TumWriter(tmp, depth=depth, depth_scale=DEFAULT_DEPTH_SCALE, header=header, threads=2) as writer:
                for k in range(frames):
                    rgb, dep = rr.render(poses[k], rel_t[k])
                    writer.add(stamps[k], poses[k], rgb, dep if depth else None)
                    if progress is not None:
                        progress(k + 1)
        finally:
            rr.close()
        write_relative_poses(
            tmp / "odometry.txt",
            stamps[:-1],
            stamps[1:],
            odo,
            header=f"{header}\nsimulated odometry (see scene.json 'odometry')",
        )

        meta = {
            "format": FORMAT,
            "seed": int(seed),
            "index": int(index),
            "split": split,
            "layout": layout,
            "frames": int(frames),
            "fps": float(fps),
            "time_origin": TIME_ORIGIN,
            "intrinsics": asdict(intr),
            "depth": bool(depth),
            "depth_scale": DEFAULT_DEPTH_SCALE,
            "depth_kind": "camera-frame z in metres, 0 = none",
            "supersample": int(supersample),
            "distractors": len(room.distractors),
            "camera_frame": "OpenCV (x right, y down, z forward); poses camera-to-world; world z up, floor z=0",
            "room": room.describe(),
            "odometry": {
                **asdict(odometry),
                **biases,
                "model": "w_m = w + yaw_bias*dt*R^T e_z + rot_sigma*n; "
                "v_m = (1+scale_bias) v + (trans_sigma + trans_sigma_rel |v|) n",
            },
        }
        write_json_atomic(tmp / "scene.json", meta)
        os.replace(tmp, out)
    except BaseException as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        err = write_error(exc, out)  # a full disk while writing an image: one line naming the scene
        if isinstance(exc, JlawError) and str(tmp) in str(exc):  # never the hidden directory's name
            err = JlawError(str(exc).replace(str(tmp), str(out)))
        if err is not None:
            raise err from None
        raise
    return out


#: bytes of memory a scene's generation holds per frame (poses, odometry, stamps, lists), generously
BYTES_PER_FRAME = 4096
#: bytes per rendered pixel (colour and depth textures, the depth buffer, read-back and supersampling arrays)
BYTES_PER_RENDER_PIXEL = 96
#: stored PNG bytes per raw image byte (measured 0.52 on 48 px scenes; the guard uses this as "about")
PNG_RATIO = 0.6


def check_generation_budget(
    root: Path, *, frames: int, size: int, scenes: int, supersample: int, depth: bool, ctx
) -> None:
    """Refuse, before anything is created, sizes this machine cannot hold: a render target over the GL
    context's limits, more memory than is available, more disk than is free (images at ``PNG_RATIO``)."""
    px = int(size) * int(supersample)
    limit = min(int(ctx.info.get("GL_MAX_RENDERBUFFER_SIZE", 16384)), int(ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384)))
    if px > limit:
        raise JlawError(
            f"--size {size} x --supersample {supersample} = {px} px is over this GL context's limit of {limit} px"
        )
    need_mem = int(frames) * BYTES_PER_FRAME + px * px * BYTES_PER_RENDER_PIXEL
    avail = available_memory()
    if avail is not None and need_mem > avail:
        raise JlawError(
            f"--frames {frames} --size {size}: about {size_text(need_mem)} of memory needed, "
            f"{size_text(avail)} available"
        )
    need_disk = int(PNG_RATIO * int(frames) * int(scenes) * int(size) ** 2 * (3 + (2 if depth else 0)))
    where = root if root.exists() else root.parent
    free = shutil.disk_usage(where).free
    if need_disk > free:
        raise JlawError(
            f"--frames {frames} --size {size} --scenes {scenes}: about {size_text(need_disk)} of images, "
            f"{size_text(free)} free in {where}"
        )


def available_memory() -> int | None:
    """MemAvailable of /proc/meminfo in bytes (None where there is no such file)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return None


def generate_scenes(
    out_dir: str | os.PathLike,
    *,
    frames: int = 600,
    size: int = 128,
    scenes: int = 8,
    seed: int = 0,
    depth: bool = True,
    supersample: int = 2,
    overwrite: bool = False,
    progress: bool = True,
    say: Callable[[str], None] | None = None,
    layout: str = DEFAULT_LAYOUT,
) -> list[Path]:
    """Generate ``scenes`` scenes ``scene_00 ...`` under ``out_dir`` (created if its parent exists).

    ``layout``: ``"shared-room"`` (one room, a camera path, distractors and lighting per sequence) or
    ``"per-room"`` (a room per sequence); see the module docstring.

    A scene already there with the same parameters is kept (the output is
    deterministic); one with other parameters is an error unless
    ``overwrite``. Writes ``out_dir/index.json`` listing the scenes and splits.
    """
    root = Path(out_dir)
    if scenes < 1:
        raise JlawError(f"--scenes must be at least 1, got {scenes}")
    if frames < 2:
        raise JlawError(f"--frames must be at least 2, got {frames}")
    if size < 8:
        raise JlawError(f"--size must be at least 8, got {size}")
    if seed < 0:
        raise JlawError(f"--seed must be non-negative, got {seed}")
    if layout not in LAYOUTS:
        raise JlawError(f"--layout must be one of {', '.join(LAYOUTS)}, got {layout!r}")
    if supersample < 1:
        raise JlawError(f"--supersample must be at least 1, got {supersample}")
    if root.exists() and not root.is_dir():
        raise JlawError(f"{root} exists and is not a directory")
    if (root / "index.json").exists() and not _ours(root / "index.json"):
        raise JlawError(f"{root / 'index.json'} exists and was not written by jlaw scenes generate; not replacing it")
    if root.is_dir() and (root / "rgb.txt").exists():
        raise JlawError(f"-o {root} is a sequence directory; give a new directory for the scenes")
    if not root.exists() and not root.parent.is_dir():
        raise JlawError(f"output directory {root.parent} does not exist")
    from jlaw_gtsam.data.render import shared_context

    ctx = shared_context()  # fail early, with the reason, if there is no EGL
    check_generation_budget(
        root, frames=frames, size=size, scenes=scenes, supersample=supersample, depth=depth, ctx=ctx
    )
    created = not root.exists()
    if created:
        try:
            root.mkdir()
        except OSError as exc:
            raise JlawError(f"cannot create {root}: {exc.strerror}") from None
    try:
        return _generate_into(
            root, ctx, frames, size, scenes, seed, depth, supersample, overwrite, progress, say, layout
        )
    except BaseException:
        if created and root.is_dir() and not any(root.iterdir()):  # a failure leaves no empty directory
            root.rmdir()
        raise


def _ours(index: Path) -> bool:
    try:
        obj = json.loads(index.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(obj, dict) and obj.get("format") == FORMAT


def _generate_into(root, ctx, frames, size, scenes, seed, depth, supersample, overwrite, progress, say, layout):
    want = [
        {
            "format": FORMAT,
            "seed": seed,
            "index": i,
            "split": split_of(i, scenes),
            "frames": frames,
            "fps": 30.0,
            "intrinsics": asdict(Intrinsics.for_size(size)),
            "depth": depth,
            "supersample": supersample,
            "layout": layout,
        }
        for i in range(scenes)
    ]
    todo = []
    for i in range(scenes):
        d = root / scene_name(i)
        if d.exists():
            try:
                meta = _read_meta(d) if (d / "scene.json").is_file() else None
            except JlawError:  # a corrupt scene.json: a scene with other parameters (--overwrite replaces it)
                meta = None
            if meta is not None and _identity(meta) == want[i]:
                if say:
                    say(f"{d}: exists with the same parameters, kept")
                continue
            if not overwrite:
                raise JlawError(f"{d} exists with other parameters (or is incomplete); use --overwrite to replace it")
        todo.append(i)
    bar = None
    if progress and todo:
        from jlaw_gtsam.core.progress import progress_bar

        bar = progress_bar(total=frames * len(todo), unit="frame", desc="rendering", leave=True)
    try:
        for i in todo:
            d = root / scene_name(i)
            old = None
            if d.exists():
                old = d.parent / f".{d.name}.old"
                shutil.rmtree(old, ignore_errors=True)
                os.replace(d, old)
            done = [0]

            def tick(k, done=done):
                if bar is not None:
                    bar.update(k - done[0])
                done[0] = k

            try:
                generate_scene(
                    d,
                    seed,
                    i,
                    frames=frames,
                    size=size,
                    split=want[i]["split"],
                    depth=depth,
                    supersample=supersample,
                    progress=tick,
                    context=ctx,
                    layout=layout,
                )
            except BaseException:
                if old is not None and not d.exists():
                    os.replace(old, d)
                raise
            if old is not None:
                shutil.rmtree(old, ignore_errors=True)
            if bar is not None and not bar.disable:
                bar.write(f"wrote {d} ({want[i]['split']})", file=sys.stderr)
            elif say:
                say(f"wrote {d} ({want[i]['split']})")
    finally:
        if bar is not None:
            bar.close()

    write_json_atomic(
        root / "index.json",
        {
            "format": FORMAT,
            "seed": seed,
            "frames": frames,
            "size": size,
            "layout": layout,
            "scenes": [{"name": scene_name(i), "split": want[i]["split"]} for i in range(scenes)],
        },
    )
    return [root / scene_name(i) for i in range(scenes)]


# ---------------------------------------------------------------- loading


@dataclass
class Scene:
    """A generated scene read back: the TUM sequence, its odometry and its metadata."""

    sequence: TumSequence
    odometry: np.ndarray  # (N-1, 4, 4): T_k^-1 T_{k+1} as measured
    meta: dict
    intrinsics: Intrinsics

    @property
    def split(self) -> str:
        return self.meta["split"]

    @property
    def poses(self) -> np.ndarray:
        return self.sequence.poses

    @property
    def timestamps(self) -> np.ndarray:
        return self.sequence.timestamps

    def __len__(self) -> int:
        return len(self.sequence)


def _read_meta(d: Path) -> dict:
    p = d / "scene.json"
    if not p.is_file():
        raise JlawError(f"{p}: missing scene file")
    try:
        meta = json.loads(p.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise JlawError(f"{p}: not valid JSON ({exc})") from None
    if not isinstance(meta, dict):
        raise JlawError(f"{p}: expected a JSON object")
    for key in ("format", "split", "intrinsics", "seed", "index"):
        if key not in meta:
            raise JlawError(f"{p}: missing field {key!r}")
    if meta["format"] != FORMAT:
        raise JlawError(f"{p}: field 'format' is {meta['format']!r}, expected {FORMAT!r}")
    if meta["split"] not in ("train", "test"):
        raise JlawError(f"{p}: field 'split' must be 'train' or 'test', got {meta['split']!r}")
    for key in ("seed", "index"):
        v = meta[key]
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise JlawError(f"{p}: field {key!r} must be a non-negative integer, got {v!r}")
    return meta


def load_scene(path: str | os.PathLike, *, size=None, depth: bool | None = None) -> Scene:
    """Read a scene directory written by `generate_scene` (images stay on disk until accessed)."""
    d = Path(path)
    meta = _read_meta(d)
    where = d / "scene.json"
    if not isinstance(meta["intrinsics"], dict):
        raise JlawError(f"{where}: field 'intrinsics' must be an object with width, height, fx, fy, cx, cy")
    fx, fy, cx, cy, w, h = check_intrinsics(meta["intrinsics"], f"{where}: intrinsics", strict=True)
    if not w:
        raise JlawError(f"{where}: intrinsics need width and height")
    intr = Intrinsics(w, h, fx, fy, cx, cy)
    scale = check_depth_scale(meta.get("depth_scale", DEFAULT_DEPTH_SCALE), str(where))
    seq = load_tum(d, depth=depth, size=size, depth_scale=scale)
    odo_path = d / "odometry.txt"
    t_from, t_to, odo = read_relative_poses(odo_path)
    if len(odo) != len(seq) - 1:
        raise JlawError(f"{odo_path}: {len(odo)} relative poses for {len(seq)} frames (expected {len(seq) - 1})")
    tol = seq.info["max_difference"]
    bad = np.nonzero((np.abs(t_from - seq.timestamps[:-1]) > tol) | (np.abs(t_to - seq.timestamps[1:]) > tol))[0]
    if len(bad):
        raise JlawError(
            f"{odo_path}: relative pose {int(bad[0]) + 1} (data line) does not join frames "
            f"{int(bad[0])} and {int(bad[0]) + 1} of rgb.txt"
        )
    if size is not None:
        intr = intr.resized(*seq.size)
    return Scene(seq, odo, meta, intr)


def load_scenes(root: str | os.PathLike, split: str | None = None, **kw) -> list[Scene]:
    """All scenes listed in ``root/index.json`` (or only those of ``split``)."""
    idx = Path(root) / "index.json"
    if not idx.is_file():
        raise JlawError(f"{idx}: missing index file (not a directory made by 'jlaw scenes generate')")
    try:
        listing = json.loads(idx.read_text(encoding="utf-8"))["scenes"]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise JlawError(f"{idx}: malformed index ({exc})") from None
    return [load_scene(Path(root) / s["name"], **kw) for s in listing if split is None or s["split"] == split]
