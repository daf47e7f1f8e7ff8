"""The pose-aware encoder term and h(x) on a room whose embedding is a known smooth function of pose."""

import numpy as np
import pytest
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.lie import se3_exp
from jlaw_gtsam.models.networks import PoseFeatureDecoder, pose_features
from jlaw_gtsam.models.world_model import build_world_model
from jlaw_gtsam.training.decoder import train_decoder
from jlaw_gtsam.training.jepa import TrainConfig, augment_clips, jepa_losses, train_jepa


def tiny_model(D=4):
    return build_world_model(
        1,
        encoder={"kind": "cnn", "image_size": 16, "latent_dim": D, "channels": [4, 8], "projector_hidden": 16},
        predictor={"kind": "mlp", "hidden": 16},
        seed=0,
    )


def test_pose_term_is_the_mse_to_g_on_the_usable_rows_only():
    torch.manual_seed(0)
    model = tiny_model()
    pix = torch.randint(0, 255, (3, 2, 16, 16, 3), dtype=torch.uint8)
    act = torch.zeros(3, 1, 1)
    feats = torch.randn(3, 2, 5)
    feats[1, 0] = float("nan")  # a frame whose pose must not be used
    head = torch.nn.Linear(5, 4)
    cfg = TrainConfig(pose_weight=0.7, num_projections=8)
    with torch.no_grad():
        out = jepa_losses(model, pix, act, cfg, torch.Generator().manual_seed(0), (head, feats))
        plain = jepa_losses(model, pix, act, TrainConfig(num_projections=8), torch.Generator().manual_seed(0))
        emb = model.encoder(pix.reshape(6, 16, 16, 3))
        f = feats.reshape(6, 5)
        keep = [0, 1, 3, 4, 5]
        e = emb[keep]
        expected = torch.mean((e - head(f[keep])) ** 2) / (e.var(dim=0).mean() + 1e-6)
    torch.testing.assert_close(out["pose_loss"], expected)
    torch.testing.assert_close(out["loss"], plain["loss"] + 0.7 * expected)


def test_pose_term_makes_the_embedding_follow_the_features():
    """Frames whose brightness pattern encodes a scalar f: with the term, the embedding is (nearly) a function of
    f that g has learned; without it g, fitted afterwards, explains much less."""
    rng = np.random.default_rng(0)
    n = 240
    f = rng.uniform(-1, 1, n)
    xs = np.linspace(0, 1, 16)
    img = 0.5 + 0.4 * np.sin(2 * np.pi * (xs[None, None, :] * 2 + f[:, None, None]))  # (n, 1, 16)
    img = np.repeat(img, 16, axis=1)[..., None].repeat(3, -1)
    img = (np.clip(img + 0.05 * rng.standard_normal(img.shape), 0, 1) * 255).astype(np.uint8)
    acts = np.zeros((n, 1), np.float32)
    feats = np.stack([f, f**2], 1).astype(np.float32)
    kw = dict(steps=300, batch_size=16, num_projections=16, val_fraction=0.0, progress=False, device="cpu", lr=1e-3)

    def explained(pose_weight):
        res = train_jepa(
            tiny_model(), img, acts, [n], pose_weight=pose_weight, frame_features=feats if pose_weight else None, **kw
        )
        with torch.no_grad():
            z = res.model.encoder(img).numpy()
        h = train_decoder(None, feats, targets=z, steps=500, hidden=32, progress=False, val_fraction=0.0, device="cpu")
        with torch.no_grad():
            pred = h.model.eval()(torch.from_numpy(feats)).numpy()
        return 1 - np.mean((z - pred) ** 2) / np.mean(z.var(axis=0)), res

    with_term, res = explained(2.0)
    without, _ = explained(0.0)
    assert with_term > 0.9 and without < 0.6, (with_term, without)
    assert res.history["pose_loss"][-1] < res.history["pose_loss"][0]


def test_pose_term_input_errors():
    img = np.zeros((10, 16, 16, 3), np.uint8)
    acts = np.zeros((10, 1), np.float32)
    kw = dict(steps=2, batch_size=2, num_projections=8, val_fraction=0.0, progress=False, device="cpu")
    with pytest.raises(JlawError, match="frame_features"):
        train_jepa(tiny_model(), img, acts, [10], pose_weight=1.0, **kw)
    with pytest.raises(JlawError, match=r"\(10, F\)"):
        train_jepa(tiny_model(), img, acts, [10], pose_weight=1.0, frame_features=np.zeros((9, 2)), **kw)
    with pytest.raises(JlawError, match="no finite row"):
        train_jepa(tiny_model(), img, acts, [10], pose_weight=1.0, frame_features=np.full((10, 2), np.nan), **kw)
    with pytest.raises(JlawError, match="non-negative"):
        train_jepa(tiny_model(), img, acts, [10], pose_weight=-1.0, **kw)


def test_augmentation_changes_every_frame_of_a_clip_alike():
    pix = torch.full((64, 2, 16, 16, 3), 128, dtype=torch.uint8)
    out = augment_clips(pix, torch.Generator().manual_seed(1))
    assert out.shape == pix.shape and out.dtype == torch.float32
    torch.testing.assert_close(out[:, 0], out[:, 1])  # one change per clip
    assert 0.0 <= float(out.min()) and float(out.max()) <= 1.0
    assert float(out.std()) > 0.05  # clips differ from each other


def room_poses(radius: float, height: float, phase: float, n: int = 300) -> np.ndarray:
    """A camera on a horizontal circle looking at the room's centre."""
    out = []
    for t in np.linspace(0, 2 * np.pi, n, endpoint=False):
        a = t + phase
        c = np.array([radius * np.cos(a), radius * np.sin(a), height])
        fwd = -c / np.linalg.norm(c)
        right = np.cross(fwd, [0, 0, 1.0])
        right /= np.linalg.norm(right)
        down = np.cross(fwd, right)
        T = np.eye(4)
        T[:3, :3] = np.stack([right, down, fwd], 1)
        T[:3, 3] = c
        out.append(T @ se3_exp(np.r_[0.02 * np.sin(5 * t), 0.02 * np.cos(3 * t), 0, 0, 0, 0]))
    return np.stack(out)


def test_h_recovers_a_smooth_embedding_of_pose_on_a_new_path_of_the_room():
    """The embedding is a known smooth function of pose; h fitted on three paths predicts it on a fourth path
    (other radius, height, phase) to well under the embedding's spread."""
    rng = np.random.default_rng(0)
    W = rng.standard_normal((12, 6))

    def embed(P):
        return np.tanh(pose_features(torch.as_tensor(P)).numpy() @ W * 0.7)

    train = [room_poses(1.0, 1.2, 0.0), room_poses(1.3, 1.4, 0.5), room_poses(1.15, 1.3, 1.1)]
    test = room_poses(1.22, 1.35, 2.0)
    P = np.concatenate(train)
    dec = (
        train_decoder(
            None,
            pose_features(torch.as_tensor(P)).numpy(),
            targets=embed(P),
            steps=1500,
            hidden=64,
            progress=False,
            val_fraction=0.0,
            device="cpu",
        )
        .model.double()
        .eval()
    )
    with torch.no_grad():
        pred = PoseFeatureDecoder(dec)(torch.as_tensor(test)).numpy()
    truth = embed(test)
    rms = np.sqrt(np.mean((pred - truth) ** 2))
    assert rms < 0.2 * truth.std(axis=0).mean(), (rms, truth.std(axis=0).mean())
