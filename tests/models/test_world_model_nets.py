"""The PushT world model's networks (keypoint encoder, residual MLP predictor), frameskip from every checkpoint
layout, and the shipped checkpoint through the public loader."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.models import load_world_model
from jlaw_gtsam.models.checkpoint import load_checkpoint, save_checkpoint
from jlaw_gtsam.models.encoder import KeypointEncoder, build_encoder
from jlaw_gtsam.models.predictor import ResMLPPredictor, build_predictor
from jlaw_gtsam.models.world_model import WorldModel, build_world_model
from jlaw_gtsam.pipelines.pusht import DEFAULT_CHECKPOINT

TINY_KP = dict(
    kind="keypoint",
    image_size=24,
    latent_dim=8,
    channels=(4, 4),
    strides=(2, 1),
    kernels=(3, 3),
    num_keypoints=6,
    normalize_heatmaps=True,
    sharp_keypoints=2,
    moments=True,
    split_heads=True,
)


def test_keypoint_encoder_shapes_parts_and_config_round_trip():
    torch.manual_seed(0)
    enc = build_encoder(TINY_KP)
    assert isinstance(enc, KeypointEncoder) and enc.parts == [(0, 4), (4, 8)]
    pix = np.random.default_rng(0).integers(0, 256, (3, 40, 40, 3), dtype=np.uint8)
    z = enc(pix)
    assert z.shape == (3, 8) and torch.isfinite(z).all()
    # features: 2 x 6 coordinates + 3 moments of each of the 4 soft maps
    assert enc.keypoints(pix).shape == (3, 2 * 6 + 3 * 4)
    again = build_encoder(enc.config())
    again.load_state_dict(enc.state_dict())
    torch.testing.assert_close(again(pix), z)
    # coordinates stay in [-1, 1]
    plain = build_encoder({**TINY_KP, "moments": False, "split_heads": False})
    kp = plain.keypoints(pix)
    assert kp.shape == (3, 6, 2) and kp.abs().max() <= 1.0


def test_keypoint_encoder_follows_a_bright_spot():
    """A sharp (standardised) soft-argmax of a heatmap equal to the image's brightness points at the spot."""
    from jlaw_gtsam.models.encoder import SpatialSoftArgmax

    sa = SpatialSoftArgmax(24, 24, init_temperature=20.0, normalize=True)
    logits = torch.zeros(1, 1, 24, 24)
    logits[0, 0, 18, 5] = 1.0  # row 18 (y), column 5 (x)
    with torch.no_grad():
        xy = sa(logits)[0, 0]
    grid = torch.linspace(-1, 1, 24)
    assert abs(float(xy[0] - grid[5])) < 0.05 and abs(float(xy[1] - grid[18])) < 0.05


def test_split_heads_needs_sharp_and_soft_maps():
    with pytest.raises(JlawError, match="split_heads"):
        build_encoder({**TINY_KP, "sharp_keypoints": 6})
    with pytest.raises(JlawError, match="split_heads"):
        build_encoder({**TINY_KP, "normalize_heatmaps": False})


def test_resmlp_predictor_is_not_the_identity_at_init_and_round_trips():
    torch.manual_seed(0)
    p = build_predictor(dict(kind="resmlp", latent_dim=5, action_dim=4, hidden=16, depth=2))
    assert isinstance(p, ResMLPPredictor) and p.history == 1
    z, a = torch.randn(7, 5), torch.randn(7, 4)
    out = p(z, a)
    assert out.shape == (7, 5) and (out - z).abs().max() > 1e-3  # no zero-initialised head
    p.set_action_stats(np.arange(4.0), np.full(4, 2.0))
    q = build_predictor(p.config())
    q.load_state_dict(p.state_dict())
    torch.testing.assert_close(q(z, a), p(z, a))
    assert q.config()["action_mean"] == [0.0, 1.0, 2.0, 3.0]
    zero = build_predictor(dict(kind="resmlp", latent_dim=5, action_dim=4, hidden=16, depth=1, zero_init=True))
    torch.testing.assert_close(zero(z, a), z)
    with pytest.raises(JlawError, match="action a"):
        p(z, torch.randn(7, 3))


def _tiny_world_model() -> WorldModel:
    return build_world_model(2, encoder=TINY_KP, predictor=dict(kind="resmlp", hidden=8, depth=1), frameskip=3)


def _rewrite(path, edit) -> None:
    cfg = json.loads((path / "config.json").read_text())
    edit(cfg)
    (path / "config.json").write_text(json.dumps(cfg))


@pytest.mark.parametrize(
    "layout, want",
    [
        ("top", 3),  # save_checkpoint(WorldModel) / save_checkpoint(..., frameskip=)
        ("meta", 4),  # jlaw train pusht (both recipes) keeps it in meta
        ("meta.train", 6),  # older checkpoints: only the training record has it
        ("none", 1),
    ],
)
def test_frameskip_from_every_checkpoint_layout(tmp_path, layout, want):
    wm = _tiny_world_model()
    comps = {"encoder": wm.encoder, "predictor": wm.predictor}
    path = tmp_path / "ck"
    if layout == "top":
        save_checkpoint(path, comps, frameskip=3)
    elif layout == "meta":
        save_checkpoint(path, comps, meta={"frameskip": 4, "train": {"frameskip": 9}})
    elif layout == "meta.train":
        save_checkpoint(path, comps, meta={"train": {"frameskip": 6}})
    else:
        save_checkpoint(path, comps)
    assert load_checkpoint(path).frameskip == want
    assert load_world_model(path).frameskip == want


def test_top_level_frameskip_wins_and_bad_values_are_named(tmp_path):
    wm = _tiny_world_model()
    path = tmp_path / "ck"
    save_checkpoint(path, wm, meta={"frameskip": 7})
    assert load_world_model(path).frameskip == 3
    _rewrite(path, lambda c: (c.pop("frameskip"), c["meta"].pop("frameskip"), c["meta"].update(train={"frameskip": 0})))
    with pytest.raises(JlawError, match="meta.train frameskip"):
        load_world_model(path)
    with pytest.raises(JlawError, match="frameskip"):
        save_checkpoint(tmp_path / "x", {"encoder": wm.encoder}, frameskip=0)


def test_the_old_shipped_layout_reads_frameskip_from_meta(tmp_path):
    """The CNN checkpoint shipped before issue 9 had frameskip only in meta (and meta.train): 5, not 1."""
    wm = build_world_model(2, encoder=dict(image_size=16, latent_dim=4, channels=(4,)), predictor=dict(hidden=8))
    path = tmp_path / "old"
    save_checkpoint(
        path, {"encoder": wm.encoder, "predictor": wm.predictor}, meta={"frameskip": 5, "train": {"frameskip": 5}}
    )
    assert "frameskip" not in json.loads((path / "config.json").read_text())
    assert load_world_model(path).frameskip == 5


def test_shipped_checkpoint_loads_through_the_public_names():
    wm = load_world_model(DEFAULT_CHECKPOINT)
    assert isinstance(wm, WorldModel)
    assert wm.frameskip == 5 and wm.action_dim == 10 and wm.action_dim % wm.frameskip == 0
    assert type(wm.encoder).__name__ == "KeypointEncoder" and type(wm.predictor).__name__ == "SubstepPredictor"
    assert wm.predictor.substeps == wm.frameskip and type(wm.predictor.step).__name__ == "ResMLPPredictor"
    pix = np.zeros((2, 96, 96, 3), dtype=np.uint8)
    z = wm.encode(pix)
    assert z.shape == (2, wm.latent_dim)
    step = wm.transition()
    with torch.no_grad():
        out = step(torch.from_numpy(z).float(), torch.full((2, wm.action_dim), 256.0))
    assert out.shape == (2, wm.latent_dim) and torch.isfinite(out).all()
    ck = load_checkpoint(DEFAULT_CHECKPOINT)
    assert ck.config.get("frameskip") == 5 and ck.meta["frameskip"] == 5 and "decoder" in ck.components


# --------------------------------------------------------------------------- mass maps (moments up to order 3)


def _t_mask(size: int, angle: float, centre=(0.1, -0.05)) -> np.ndarray:
    """A T (bar 0.5 x 0.12, stem 0.12 x 0.4 below it) rotated by ``angle`` about ``centre``, as a 0/1 mask."""
    g = np.linspace(-1.0, 1.0, size)
    X, Y = np.meshgrid(g, g)  # X along columns, Y along rows
    c, s = np.cos(angle), np.sin(angle)
    u = c * (X - centre[0]) + s * (Y - centre[1])  # body frame
    v = -s * (X - centre[0]) + c * (Y - centre[1])
    bar = (np.abs(u) <= 0.25) & (v >= -0.12) & (v <= 0.0)
    stem = (np.abs(u) <= 0.06) & (v > 0.0) & (v <= 0.4)
    return (bar | stem).astype(np.float32)


def _moments_of(mask: np.ndarray) -> np.ndarray:
    """The 9 features of `mass_moments` for a 0/1 mask, computed directly in numpy."""
    g = np.linspace(-1.0, 1.0, mask.shape[0])
    X, Y = np.meshgrid(g, g)
    p = mask / mask.sum()
    mx, my = (p * X).sum(), (p * Y).sum()
    dx, dy = (X - mx) / 0.1, (Y - my) / 0.1
    return np.array(
        [mx, my] + [(p * dx**a * dy**b).sum() for a, b in ((2, 0), (1, 1), (0, 2), (3, 0), (2, 1), (1, 2), (0, 3))]
    )


def _mass(mask: np.ndarray) -> np.ndarray:
    from jlaw_gtsam.models.encoder import mass_moments

    p = torch.as_tensor(mask / mask.sum(), dtype=torch.float64)[None, None]
    return mass_moments(p).numpy()[0]


def test_mass_moments_match_the_moments_of_the_mask():
    mask = _t_mask(64, 0.7)
    np.testing.assert_allclose(_mass(mask), _moments_of(mask), rtol=1e-9, atol=1e-12)


def test_third_mass_moments_turn_with_the_body():
    """The spin-1 part of the third moments, (m30 + m12, m21 + m03), rotates with the shape: it carries the
    angle over the full circle, which the second moments (angle modulo 180 degrees) cannot."""
    angles = np.linspace(-np.pi, np.pi, 9)[:-1]
    f = np.stack([_mass(_t_mask(128, a)) for a in angles])
    v = np.c_[f[:, 5] + f[:, 7], f[:, 6] + f[:, 8]]
    norms = np.linalg.norm(v, axis=1)
    assert norms.min() > 0.3 * norms.max() > 0
    turned = np.unwrap(np.arctan2(v[:, 1], v[:, 0]) - angles)
    assert np.ptp(turned) < 0.15  # the vector's direction is the body's angle plus a constant
    # the second moments repeat after a half turn, so they cannot tell a from a + pi
    a, b = _mass(_t_mask(128, 0.4)), _mass(_t_mask(128, 0.4 + np.pi))
    np.testing.assert_allclose(a[2:5], b[2:5], atol=0.05 * np.abs(a[2:5]).max())
    assert np.linalg.norm(a[5:] + b[5:]) < 0.1 * np.linalg.norm(a[5:])  # the third moments change sign


def _scene(angle: float, size: int = 48) -> np.ndarray:
    """White background, a slate T and a blue square: flat colours, uint8 (size, size, 3)."""
    img = np.full((size, size, 3), 255, np.uint8)
    img[_t_mask(size, angle) > 0] = (143, 163, 184)
    img[4:9, 30:35] = (65, 105, 225)
    return img


def test_colour_mass_maps_find_the_colours_and_give_the_moments_of_each_object():
    from jlaw_gtsam.models.encoder import PixelPreprocess

    pre = PixelPreprocess(48)
    frames = np.stack([_scene(a) for a in np.linspace(0, 3, 6)])
    enc = build_encoder({**TINY_KP, "image_size": 48, "latent_dim": 31, "mass_maps": 3, "mass_keep": 3})
    enc.fit_mass_maps(frames, seed=1)
    mm = enc.mass
    from jlaw_gtsam.models.encoder import IMAGENET_MEAN, IMAGENET_STD

    rgb = np.array([[255, 255, 255], [143, 163, 184], [65, 105, 225]]) / 255.0
    want = torch.as_tensor((rgb - np.array(IMAGENET_MEAN)) / np.array(IMAGENET_STD), dtype=torch.float32)
    got = mm.centres
    order = [int(torch.cdist(w[None], got).argmin()) for w in want]
    assert sorted(order) == [0, 1, 2]
    torch.testing.assert_close(got[order], want, atol=1e-4, rtol=0)
    # only the T moves: it takes the first slot, the other two stay empty
    assert mm.keep_index[0] == order[1] and mm.slot_used.tolist() == [1.0, 0.0, 0.0]
    # fit standardised the features on the frames
    with torch.no_grad():
        f = mm(pre(frames))
    assert abs(float(f.mean())) < 1e-4 and float(f[:, 9:].abs().max()) == 0.0
    # un-standardised, the T's map gives the T's moments
    with torch.no_grad():
        raw = (mm(pre(_scene(0.9)[None])) * mm.feature_std + mm.feature_mean)[0, :9].double()
    np.testing.assert_allclose(raw.numpy(), _moments_of(_t_mask(48, 0.9)), rtol=0, atol=2e-3)


def test_keypoint_encoder_with_mass_maps_shapes_and_round_trip():
    torch.manual_seed(0)
    enc = build_encoder({**TINY_KP, "latent_dim": 26, "mass_maps": 3, "mass_keep": 2})
    cfg = enc.config()
    assert cfg["mass_maps"] == 3 and cfg["mass_keep"] == 2
    # the mass part (9 per kept map) comes last; the other two share the rest
    assert enc.parts == [(0, 4), (4, 8), (8, 26)]
    assert enc.head_b.in_features == 2 * 4 + 3 * 4 and enc.head_c.in_features == 18
    frames = np.stack([_scene(a, 24) for a in np.linspace(0, 3, 5)])
    enc.fit_mass_maps(frames)
    z = enc(frames)
    assert z.shape == (5, 26) and torch.isfinite(z).all()
    # the mass part starts as the standardised moments themselves
    with torch.no_grad():
        torch.testing.assert_close(z[:, 8:], enc.mass(enc.preprocess(frames)))
    again = build_encoder(cfg)
    again.load_state_dict(enc.state_dict())  # the fitted centres, kept maps and feature scales are buffers
    torch.testing.assert_close(again(frames), z)
    # without mass maps the config has no mass keys (older checkpoints load), and the mass layers are built
    # last, so the layers both encoders share draw the same initial weights from one seed
    torch.manual_seed(0)
    plain = build_encoder({**TINY_KP, "latent_dim": 26})
    assert "mass_maps" not in plain.config()
    torch.manual_seed(0)
    fresh = build_encoder({**TINY_KP, "latent_dim": 26, "mass_maps": 3, "mass_keep": 2}).state_dict()
    same = [k for k in plain.state_dict() if k.startswith(("convs", "heat", "softargmax"))]
    assert same and all(torch.equal(plain.state_dict()[k], fresh[k]) for k in same)
    # "fixed": the mass part is the standardised moments, with no weights of its own
    fixed = build_encoder({**cfg, "mass_head": "fixed"})
    fixed.fit_mass_maps(frames)
    assert fixed.head_c is None and not any(k.startswith("head_c") for k in fixed.state_dict())
    # SIGReg tests only the parts with weights (a fixed part's test is a constant that dilutes the others')
    assert fixed.regularized_parts == fixed.parts[:2] and enc.regularized_parts == enc.parts
    with torch.no_grad():
        torch.testing.assert_close(fixed(frames)[:, 8:], fixed.mass(fixed.preprocess(frames)))
    with pytest.raises(JlawError, match="mass_head"):
        build_encoder({**cfg, "mass_head": "mlp"})
    with pytest.raises(JlawError, match="mass_temperature"):
        build_encoder({**TINY_KP, "latent_dim": 26, "mass_maps": 2, "mass_temperature": 0.0})
    with pytest.raises(JlawError, match="latent_dim >= 9 x mass_keep"):
        build_encoder({**TINY_KP, "mass_maps": 2})


def test_colour_mass_maps_keep_the_large_moving_objects():
    """White background, a static green square, a moving T, a moving blue square and a moving 2 px red dot:
    the T and the blue square are kept; the static square and the dot (too small: its moments are pixelation
    noise) are not, and with a third slot it stays empty (zeros)."""
    from jlaw_gtsam.models.encoder import IMAGENET_MEAN, IMAGENET_STD, ColourMassMaps, PixelPreprocess

    rng = np.random.default_rng(0)
    frames = []
    for _ in range(12):
        img = np.full((48, 48, 3), 255, np.uint8)
        img[20:28, 2:10] = (144, 238, 144)  # static
        img[_t_mask(48, rng.uniform(-3, 3), centre=tuple(rng.uniform(-0.4, 0.4, 2))) > 0] = (143, 163, 184)
        r, c = rng.integers(2, 38, 2)
        img[r : r + 8, c : c + 8] = (65, 105, 225)
        r, c = rng.integers(2, 44, 2)
        img[r : r + 2, c : c + 2] = (220, 30, 30)
        frames.append(img)
    x = PixelPreprocess(48)(np.stack(frames))
    mm = ColourMassMaps(5, keep=3)
    mm.fit(x, seed=0)
    rgb = (mm.centres.numpy() * np.array(IMAGENET_STD) + np.array(IMAGENET_MEAN)) * 255
    used = mm.slot_used.numpy()
    kept = {tuple(int(v) for v in np.round(rgb[i])) for i, u in zip(mm.keep_index.tolist(), used) if u}
    assert kept == {(143, 163, 184), (65, 105, 225)} and used.tolist() == [1.0, 1.0, 0.0]
    f = mm(x)
    assert f.shape == (12, 27) and mm.out_features == 27
    assert float(f[:, 18:].abs().max()) == 0.0 and float(f[:, [0, 1, 9, 10]].std(0).min()) > 0.5
    # clip: c tanh(f / c) of the standardised features, bounded by c, close to f in the bulk
    clipped = ColourMassMaps(5, keep=3, clip=1.5)
    clipped.load_state_dict(mm.state_dict())
    f, g = mm(x), clipped(x)
    assert float(g.abs().max()) < 1.5 <= float(f.abs().max()) or float(f.abs().max()) < 1.5
    torch.testing.assert_close(g, 1.5 * torch.tanh(f / 1.5))
    with pytest.raises(JlawError, match="clip"):
        ColourMassMaps(4, clip=-1.0)


def test_colour_mass_maps_give_one_object_one_slot():
    """A T drawn in two shades (its body and a one-pixel outline of another colour, as the renderer draws it)
    and a blue square that moves on its own: the outline's centroid stays with the body's, so both shades form
    one slot whose map is the whole T; the square takes the second slot and the third stays empty."""
    from jlaw_gtsam.models.encoder import IMAGENET_MEAN, IMAGENET_STD, ColourMassMaps, PixelPreprocess

    def grow(mask):
        out = mask.copy()
        for axis in (0, 1):
            for step in (-1, 1):
                out |= np.roll(mask, step, axis=axis)
        return out

    rng = np.random.default_rng(1)
    frames, wholes = [], []
    for _ in range(16):
        img = np.full((48, 48, 3), 255, np.uint8)
        body = _t_mask(48, rng.uniform(-3, 3), centre=tuple(rng.uniform(-0.4, 0.4, 2))) > 0
        whole = grow(body)
        img[whole & ~body] = (100, 120, 140)
        img[body] = (143, 163, 184)
        r, c = rng.integers(2, 38, 2)
        img[r : r + 8, c : c + 8] = (65, 105, 225)
        whole[r : r + 8, c : c + 8] = False  # the square hides what it covers
        frames.append(img)
        wholes.append(whole)
    x = PixelPreprocess(48)(np.stack(frames))
    mm = ColourMassMaps(4, keep=3, merge=True)
    mm.fit(x, seed=0)
    rgb = [tuple(int(v) for v in np.round(c)) for c in (mm.centres.numpy() * IMAGENET_STD + IMAGENET_MEAN) * 255]
    assert {(100, 120, 140), (143, 163, 184), (65, 105, 225)} <= set(rgb)  # k-means found both shades
    assert mm.slot_used.tolist() == [1.0, 1.0, 0.0]
    slots = [{rgb[m] for m in np.flatnonzero(row)} for row in mm.members.numpy()[:2]]
    assert sorted(slots, key=len) == [{(65, 105, 225)}, {(100, 120, 140), (143, 163, 184)}]
    t_slot = [i for i, s in enumerate(slots) if len(s) == 2][0]
    with torch.no_grad():
        raw = mm.slot_moments(x)[:, 9 * t_slot : 9 * t_slot + 9].double().numpy()
    want = np.stack([_moments_of(w.astype(np.float64)) for w in wholes])
    np.testing.assert_allclose(raw, want, rtol=0, atol=5e-3)  # the slot's moments are the whole T's
    # without merge the outline is skipped: the T's slot is its larger shade alone
    skip = ColourMassMaps(4, keep=3)
    skip.fit(x, seed=0)
    assert "members" not in skip.state_dict() and skip.slot_used.tolist() == [1.0, 1.0, 0.0]
    assert {rgb[int(i)] for i in skip.keep_index[:2]} == {(143, 163, 184), (65, 105, 225)}


@pytest.mark.parametrize("merge", [False, True])
def test_colour_mass_map_slots_are_the_softmax_class_weights_written_out(merge):
    """Each pixel's class weights softmax_k(-|x - c_k|^2 / T), summed over a slot's classes (one class without
    merge) and normalised over the image, in numpy against the module's batched channels-last path."""
    from jlaw_gtsam.models.encoder import ColourMassMaps, mass_moments

    rng = np.random.default_rng(3)
    mm = ColourMassMaps(5, keep=2, merge=merge, temperature=0.3)
    mm.centres.copy_(torch.from_numpy(rng.normal(size=(5, 3))).float())
    groups = [[1, 3], [4]] if merge else [[2], [0]]
    if merge:
        mm.members.zero_()
        for s, g in enumerate(groups):
            mm.members[s, g] = 1.0
    else:
        mm.keep_index.copy_(torch.tensor([g[0] for g in groups]))
    x = rng.normal(size=(3, 3, 7, 9))
    d2 = ((x[:, None] - mm.centres.double().numpy()[None, :, :, None, None]) ** 2).sum(2)  # (B, M, H, W)
    w = np.exp(-(d2 - d2.min(1, keepdims=True)) / 0.3)
    w /= w.sum(1, keepdims=True)
    slot = np.stack([w[:, g].sum(1) for g in groups], 1)
    want = mass_moments(torch.from_numpy(slot / (slot.sum((2, 3), keepdims=True) + 1e-6)), mm.scale).numpy()
    with torch.no_grad():
        got = mm.slot_moments(torch.from_numpy(x).float()).double().numpy()
        np.testing.assert_allclose(mm.weights(torch.from_numpy(x).float()).double().numpy(), w, atol=1e-5)
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-4)
