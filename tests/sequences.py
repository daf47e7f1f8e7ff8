"""Tiny TUM-layout sequences with revisits and drifting odometry, and a tiny checkpoint trained on them.

A sequence is rendered in a stand-in room (`jlaw_gtsam.data.scenes`) along a stretch of the room's camera
path driven forward, back and forward again, so frame 40 + k comes back to frame k (and the backward leg
passes the forward leg's places): revisits within 48 frames. Odometry is simulated with a strong yaw bias,
so it drifts. Intrinsics are written to ``intrinsics.txt`` (no scene.json), as a user would.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from jlaw_gtsam.data.scenes import Intrinsics, OdometryModel, RoomRenderer, make_room, simulate_odometry
from jlaw_gtsam.data.tum import TumWriter, write_relative_poses

FRAMES = 48
SIZE = 48
T0 = 1_700_000_000.0


def path_times(frames: int = FRAMES, leg: int = 20, dt: float = 0.12) -> np.ndarray:
    """Times along the room's camera path: forward for ``leg`` frames, back, forward again."""
    k = np.arange(frames)
    phase = k % (2 * leg)
    pos = np.where(phase < leg, phase, 2 * leg - 1 - phase)
    return pos * dt


def make_sequence(
    root, *, seed: int = 0, index: int = 0, frames: int = FRAMES, size: int = SIZE, groundtruth: bool = True
) -> Path:
    root = Path(root)
    room = make_room(seed, index)
    intr = Intrinsics.for_size(size)
    poses = room.camera_poses(path_times(frames))
    poses[frames // 2 :, :3, 3] += [0.02, -0.01, 0.01]  # later passes are near, not at, the earlier places
    stamps = T0 + np.arange(frames) / 10.0
    odo, _ = simulate_odometry(
        poses,
        stamps - T0,
        OdometryModel(yaw_bias_range=(0.015, 0.02), scale_bias_range=(0.015, 0.02)),
        np.random.default_rng([seed, index, 7]),
    )
    with RoomRenderer(room, intr, supersample=1) as rr:
        with TumWriter(root, depth=True, header="test sequence") as w:
            for k in range(frames):
                rgb, depth = rr.render(poses[k], k / 10.0)
                w.add(stamps[k], poses[k], rgb, depth)
    write_relative_poses(root / "odometry.txt", stamps[:-1], stamps[1:], odo)
    (root / "intrinsics.txt").write_text(
        f"# fx fy cx cy width height\n{intr.fx} {intr.fy} {intr.cx} {intr.cy} {size} {size}\n"
    )
    if not groundtruth:
        (root / "groundtruth.txt").unlink()
    return root


def copy_without_groundtruth(src, dst) -> Path:
    dst = Path(dst)
    shutil.copytree(src, dst)
    (dst / "groundtruth.txt").unlink()
    return dst


def tiny_train_config():
    from jlaw_gtsam.pipelines.sequence_train import TumTrainConfig

    return TumTrainConfig(
        steps=8,
        decoder_steps=30,
        batch_size=8,
        image_size=16,
        latent_dim=4,
        channels=(4, 8),
        projector_hidden=16,
        predictor_hidden=16,
        decoder_hidden=16,
        num_projections=16,
        place_min_gap=10,
        place_stride=1,
        negatives_per_sequence=60,
        device="cpu",
    )


def shared_data(tmp_path_factory) -> Path:
    """Three tiny sequences s0 (to smooth), s1, s2 and a checkpoint ``ckpt`` trained on s1 and s2, made once per
    test session (under pytest's base temporary directory) and shared by the test modules that ask."""
    root = Path(tmp_path_factory.getbasetemp()) / "jlaw-sequences"
    if (root / "ckpt" / "config.json").is_file():
        return root
    from jlaw_gtsam.pipelines.sequence_train import train_tum

    root.mkdir(exist_ok=True)
    for i in range(3):
        if not (root / f"s{i}" / "odometry.txt").is_file():
            shutil.rmtree(root / f"s{i}", ignore_errors=True)
            make_sequence(root / f"s{i}", index=i)
    train_tum([root / "s1", root / "s2"], root / "ckpt", tiny_train_config(), progress=False)
    return root


def private_copy(tmp_path_factory, name: str) -> Path:
    """A writable copy of the shared sequence (``seq``) and its checkpoint (``ck``) for tests that change them."""
    root = shared_data(tmp_path_factory)
    w = tmp_path_factory.mktemp(name)
    shutil.copytree(root / "s0", w / "seq")
    shutil.copytree(root / "ckpt", w / "ck")
    return w
