"""Visual encoders ``E(o_t)``: pixels in, one latent vector per image out.

Three architectures share one interface (``encoder(pixels) -> (B, latent_dim)``):

- ``CNNEncoder`` (the default, ``kind="cnn"``): four strided convolutions at
  64 px and a projector MLP (Linear, BatchNorm, GELU, Linear) to a 64-d
  latent. Small enough to train on two CPU cores.
- ``KeypointEncoder`` (``kind="keypoint"``): the PushT world model's encoder
  (96 px, small convolutions, spatial soft-argmax keypoints, a linear head;
  docs/pusht.md "World model"). Keeps positions: the 2 px agent survives.
- ``ViTEncoder`` (``kind="vit"``): the LeWM encoder. A ViT-tiny (patch 14 at
  224 px, width 192, 12 pre-norm blocks with 3 heads) whose CLS token goes
  through the projector MLP 192 -> 2048 (BatchNorm, GELU) -> 192.

Both take uint8 images (B, H, W, 3) in [0, 255] or float images (B, 3, H, W)
in [0, 1], resize them to the model's input size (so 96 px PushT frames and
224 px frames both work; non-square images are stretched to a square) and
apply the ImageNet normalisation inside the model. ``encoder.config()`` is a
JSON-able dict from which ``build_encoder`` rebuilds the same architecture.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from jlaw_gtsam.core.errors import JlawError

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ---------------------------------------------------------------------------
# Pixels -> normalised (B, 3, S, S) float tensor


def to_image_tensor(pixels, device=None, dtype=torch.float32) -> torch.Tensor:
    """Images -> float (B, 3, H, W) in [0, 1].

    uint8 (B, H, W, 3) or (B, 3, H, W) in [0, 255]; float (B, 3, H, W) or (B, H, W, 3) in [0, 1].

    The channel axis is the one of size 3: axis 1 if it is 3, else the last
    axis (uint8 arrays are read channels-last first, as recorded frames are).
    """
    if isinstance(pixels, np.ndarray):
        if pixels.dtype == object:
            raise JlawError("pixels must be a numeric array, got dtype object")
        x = torch.from_numpy(np.ascontiguousarray(pixels))
    elif isinstance(pixels, torch.Tensor):
        x = pixels
    else:
        raise JlawError(f"pixels must be a numpy array or torch tensor, got {type(pixels).__name__}")
    if x.ndim != 4:
        raise JlawError(f"pixels must have shape (B, H, W, 3) or (B, 3, H, W), got {tuple(x.shape)}")
    is_int = not (x.is_floating_point() or x.is_complex())
    if x.dtype == torch.bool or x.is_complex():
        raise JlawError(f"pixels must be uint8 or float, got {x.dtype}")
    if is_int:
        channels_last = x.shape[-1] == 3
        if not channels_last and x.shape[1] != 3:
            raise JlawError(f"pixels must have 3 colour channels, got shape {tuple(x.shape)}")
    else:
        channels_last = x.shape[1] != 3 and x.shape[-1] == 3
        if not channels_last and x.shape[1] != 3:
            raise JlawError(f"pixels must have 3 colour channels, got shape {tuple(x.shape)}")
    if device is not None:
        x = x.to(device)
    if channels_last:
        x = x.permute(0, 3, 1, 2)
    x = x.to(dtype)
    if is_int:
        x = x / 255.0
    return x


class PixelPreprocess(nn.Module):
    """Resize to ``size`` x ``size`` (bilinear, antialiased when shrinking) and normalise per channel."""

    def __init__(self, size: int, mean=IMAGENET_MEAN, std=IMAGENET_STD):
        super().__init__()
        self.size = int(size)
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1), persistent=False)

    def forward(self, pixels) -> torch.Tensor:
        x = to_image_tensor(pixels, device=self.mean.device, dtype=self.mean.dtype)
        if x.shape[0] == 0:
            raise JlawError("pixels hold no images (batch of 0)")
        if tuple(x.shape[-2:]) != (self.size, self.size):
            shrink = x.shape[-1] > self.size or x.shape[-2] > self.size
            x = F.interpolate(x, size=(self.size, self.size), mode="bilinear", align_corners=False, antialias=shrink)
        return (x - self.mean) / self.std


# ---------------------------------------------------------------------------
# Projector (shared by both encoders and by the LeWM predictor head)


class ProjectorMLP(nn.Module):
    """Linear -> BatchNorm1d -> GELU -> Linear, applied to the last axis (any leading axes)."""

    def __init__(self, in_dim: int, hidden_dim: int, out_dim: int):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden_dim)
        self.bn = nn.BatchNorm1d(hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, out_dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        lead = x.shape[:-1]
        h = self.fc1(x.reshape(-1, x.shape[-1]))
        h = F.gelu(self.bn(h))
        return self.fc2(h).reshape(*lead, -1)


def _projector(in_dim, hidden, out_dim):
    if hidden and hidden > 0:
        return ProjectorMLP(in_dim, hidden, out_dim)
    if in_dim != out_dim:
        return nn.Linear(in_dim, out_dim)
    return nn.Identity()


# ---------------------------------------------------------------------------
# CNN encoder (default)


class CNNEncoder(nn.Module):
    """Strided 4x4 convolutions (GroupNorm, GELU) halving the image each time, then the projector MLP."""

    kind = "cnn"

    def __init__(
        self,
        image_size: int = 64,
        latent_dim: int = 64,
        channels=(16, 32, 64, 128),
        projector_hidden: int = 256,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ):
        super().__init__()
        channels = [int(c) for c in channels]
        if not channels:
            raise JlawError("CNNEncoder needs at least one convolution (channels is empty)")
        feat = int(image_size)
        for _ in channels:
            feat = (feat + 2 - 4) // 2 + 1
        if feat < 1:
            raise JlawError(f"image_size {image_size} is too small for {len(channels)} stride-2 convolutions")
        self._cfg = dict(
            image_size=int(image_size),
            latent_dim=int(latent_dim),
            channels=channels,
            projector_hidden=int(projector_hidden),
            mean=list(mean),
            std=list(std),
        )
        self.latent_dim = int(latent_dim)
        self.image_size = int(image_size)
        self.preprocess = PixelPreprocess(image_size, mean, std)
        layers: list[nn.Module] = []
        c_in = 3
        for c in channels:
            layers += [nn.Conv2d(c_in, c, kernel_size=4, stride=2, padding=1), nn.GroupNorm(min(8, c), c), nn.GELU()]
            c_in = c
        self.convs = nn.Sequential(*layers)
        self.flat_dim = c_in * feat * feat
        self.projector = _projector(self.flat_dim, int(projector_hidden), int(latent_dim))

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def forward(self, pixels) -> torch.Tensor:
        x = self.preprocess(pixels)
        return self.projector(self.convs(x).flatten(1))


# ---------------------------------------------------------------------------
# ViT encoder (LeWM)


class ViTAttention(nn.Module):
    def __init__(self, width: int, heads: int):
        super().__init__()
        if width % heads:
            raise JlawError(f"ViT width {width} is not divisible by its {heads} heads")
        self.heads = heads
        self.q = nn.Linear(width, width)
        self.k = nn.Linear(width, width)
        self.v = nn.Linear(width, width)
        self.proj = nn.Linear(width, width)

    def forward(self, x):
        B, N, C = x.shape

        def split(t):
            return t.view(B, N, self.heads, C // self.heads).transpose(1, 2)

        out = F.scaled_dot_product_attention(split(self.q(x)), split(self.k(x)), split(self.v(x)))
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class ViTBlock(nn.Module):
    """Pre-norm block: x + attn(LN(x)), then x + MLP(LN(x)) with an exact GELU."""

    def __init__(self, width: int, heads: int, mlp_dim: int, eps: float):
        super().__init__()
        self.norm1 = nn.LayerNorm(width, eps=eps)
        self.attn = ViTAttention(width, heads)
        self.norm2 = nn.LayerNorm(width, eps=eps)
        self.fc1 = nn.Linear(width, mlp_dim)
        self.fc2 = nn.Linear(mlp_dim, width)

    def forward(self, x):
        x = x + self.attn(self.norm1(x))
        return x + self.fc2(F.gelu(self.fc1(self.norm2(x))))


class ViTEncoder(nn.Module):
    """ViT (CLS token, learned positions, final LayerNorm); the CLS output goes through the projector."""

    kind = "vit"

    def __init__(
        self,
        image_size: int = 224,
        patch_size: int = 14,
        width: int = 192,
        depth: int = 12,
        heads: int = 3,
        mlp_dim: int = 768,
        latent_dim: int = 192,
        projector_hidden: int = 2048,
        ln_eps: float = 1e-12,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ):
        super().__init__()
        if image_size % patch_size:
            raise JlawError(f"ViT image_size {image_size} is not a multiple of patch_size {patch_size}")
        self._cfg = dict(
            image_size=int(image_size),
            patch_size=int(patch_size),
            width=int(width),
            depth=int(depth),
            heads=int(heads),
            mlp_dim=int(mlp_dim),
            latent_dim=int(latent_dim),
            projector_hidden=int(projector_hidden),
            ln_eps=float(ln_eps),
            mean=list(mean),
            std=list(std),
        )
        self.latent_dim = int(latent_dim)
        self.image_size = int(image_size)
        self.preprocess = PixelPreprocess(image_size, mean, std)
        n_patches = (image_size // patch_size) ** 2
        self.patch_embed = nn.Conv2d(3, width, kernel_size=patch_size, stride=patch_size)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, width))
        self.pos_embed = nn.Parameter(torch.zeros(1, n_patches + 1, width))
        nn.init.trunc_normal_(self.cls_token, std=0.02)
        nn.init.trunc_normal_(self.pos_embed, std=0.02)
        self.blocks = nn.ModuleList([ViTBlock(width, heads, mlp_dim, ln_eps) for _ in range(depth)])
        self.norm = nn.LayerNorm(width, eps=ln_eps)
        self.projector = _projector(width, int(projector_hidden), int(latent_dim))

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def tokens(self, pixels) -> torch.Tensor:
        """All output tokens (B, 1 + patches, width) after the final LayerNorm; token 0 is CLS."""
        x = self.patch_embed(self.preprocess(pixels)).flatten(2).transpose(1, 2)
        x = torch.cat([self.cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        return self.norm(x)

    def forward(self, pixels) -> torch.Tensor:
        return self.projector(self.tokens(pixels)[:, 0])


# ---------------------------------------------------------------------------
# Keypoint encoder (PushT world model, docs/pusht.md "World model")


class SpatialSoftArgmax(nn.Module):
    """(B, K, H, W) logits -> expected (x, y) in [-1, 1] of each map under ``softmax(logits * exp(log_temp))``.

    ``normalize``: standardise maps over space before the softmax (each keypoint then follows its strongest
    response: sharp, good for the small agent); ``sharp`` (with ``normalize``): only the first ``sharp`` maps
    are standardised (-1: all), the others stay soft (weighted centroids, good for the large block).
    ``moments``: also return the second spatial moments (var x, cov xy, var y, times 4) of the soft maps;
    the output is then the flat vector ``[mu of all K maps (2K) | moments (3 per soft map)]``, else (B, K, 2).
    """

    def __init__(
        self,
        height: int,
        width: int,
        init_temperature: float = 1.0,
        normalize: bool = False,
        sharp: int = -1,
        moments: bool = False,
    ):
        super().__init__()
        self.normalize, self.sharp, self.moments = bool(normalize), int(sharp), bool(moments)
        ys = torch.linspace(-1.0, 1.0, height)
        xs = torch.linspace(-1.0, 1.0, width)
        gy, gx = torch.meshgrid(ys, xs, indexing="ij")
        self.register_buffer("grid", torch.stack([gx.reshape(-1), gy.reshape(-1)], -1), persistent=False)
        self.log_temp = nn.Parameter(torch.tensor(float(init_temperature)).log())

    def forward(self, logits: torch.Tensor) -> torch.Tensor:
        B, K = logits.shape[:2]
        logits = logits.reshape(B, K, -1)
        n = (K if self.sharp < 0 else self.sharp) if self.normalize else 0
        if n:
            ls = logits[:, :n]
            ls = (ls - ls.mean(-1, keepdim=True)) / (ls.std(-1, keepdim=True) + 1e-4)
            logits = torch.cat([ls, logits[:, n:]], 1) if n < K else ls
        p = torch.softmax(logits * self.log_temp.exp(), dim=-1)
        mu = p @ self.grid  # (B, K, 2)
        if not self.moments:
            return mu
        ps, ms, g = p[:, n:], mu[:, n:], self.grid
        exx = ps @ (g[:, 0] * g[:, 0]) - ms[..., 0] ** 2
        exy = ps @ (g[:, 0] * g[:, 1]) - ms[..., 0] * ms[..., 1]
        eyy = ps @ (g[:, 1] * g[:, 1]) - ms[..., 1] ** 2
        return torch.cat([mu.flatten(1), 4.0 * torch.stack([exx, exy, eyy], -1).flatten(1)], 1)


def mass_moments(p: torch.Tensor, scale: float = 0.1) -> torch.Tensor:
    """(B, M, H, W) mass maps, each summing to 1 -> (B, 9 * M): per map [mu x, mu y, m20, m11, m02, m30, m21,
    m12, m03], the centroid in [-1, 1] and the central moments of order 2 and 3 in units of ``scale``.

    Why order 3: the second moments of a shape only give its axis modulo 180 degrees; the third moments of a
    map that covers a rigid body (the T) carry (cos, sin) of its angle linearly, so its pose becomes linear in
    the features.
    """
    B, M, H, W = p.shape
    ys = torch.linspace(-1.0, 1.0, H, dtype=p.dtype, device=p.device)
    xs = torch.linspace(-1.0, 1.0, W, dtype=p.dtype, device=p.device)
    px, py = p.sum(2), p.sum(3)  # marginals over rows (B, M, W) and columns (B, M, H)
    mx, my = px @ xs, py @ ys
    dx = (xs[None, None, :] - mx[..., None]) / scale  # (B, M, W)
    dy = (ys[None, None, :] - my[..., None]) / scale  # (B, M, H)
    q1 = (p * dx[:, :, None, :]).sum(-1)  # (B, M, H): sum over x of p dx
    q2 = (p * (dx * dx)[:, :, None, :]).sum(-1)
    feats = [
        mx,
        my,
        (px * dx**2).sum(-1),
        (q1 * dy).sum(-1),
        (py * dy**2).sum(-1),
        (px * dx**3).sum(-1),
        (q2 * dy).sum(-1),
        (q1 * dy**2).sum(-1),
        (py * dy**3).sum(-1),
    ]
    return torch.stack(feats, -1).flatten(1)


class ColourMassMaps(nn.Module):
    """Preprocessed images -> ``maps`` colour-class mass maps at full resolution -> standardised `mass_moments`.

    A pixel belongs to colour class k with weight softmax_k(-|x - c_k|^2 / ``temperature``); a map is that weight
    over the image, normalised to sum 1. The centres ``c_k`` are fitted on training frames by k-means (`fit`, no
    labels), so a rendered scene of flat-coloured objects splits into one map per object colour (PushT: background,
    border, goal, block fill, agent and anti-aliased blends); `fit` also stores the features' mean and spread on
    those frames, and the output is standardised with them and, with ``clip`` > 0, bounded as ``clip * tanh(f /
    clip)`` (a T cut by the border made a few frames 30 deviations out, and they decided a linear probe's R2; with
    clip 3 the angle's R2 went from -0.33 to 0.76 on a held-out family). Why: the learned heatmaps of the soft-
    argmax follow the block's centre but never its angle; the moments of the block's own colour map carry both,
    linearly (ridge R2 0.998 for the body origin and 0.990 for the angle on held-out PushT frames; at half
    resolution only 0.65 for the angle). No trainable weights: the head after the maps learns.
    """

    def __init__(
        self,
        maps: int,
        keep: int | None = None,
        temperature: float = 0.05,
        scale: float = 0.1,
        clip: float = 0.0,
        merge: bool = False,
    ):
        super().__init__()
        keep = int(maps) if keep is None else int(keep)
        if int(maps) < 1 or not 1 <= keep <= int(maps) or not (temperature > 0):
            raise JlawError(
                f"ColourMassMaps needs maps >= 1, 1 <= keep <= maps and temperature > 0, got {maps}, {keep} and "
                f"{temperature}"
            )
        self.register_buffer("centres", torch.zeros(int(maps), 3))
        self.register_buffer("keep_index", torch.arange(keep))  # each slot's largest class
        self.merge = bool(merge)
        if self.merge:  # (keep, maps): the classes whose maps a slot sums (the shades of one object)
            self.register_buffer("members", torch.eye(keep, int(maps)))
        self.register_buffer("slot_used", torch.ones(keep))  # 0: no object large enough for this slot
        self.register_buffer("feature_mean", torch.zeros(9 * keep))
        self.register_buffer("feature_std", torch.ones(9 * keep))
        if not clip >= 0:
            raise JlawError(f"ColourMassMaps clip must be >= 0, got {clip}")
        self.temperature, self.scale, self.clip = float(temperature), float(scale), float(clip)

    @property
    def out_features(self) -> int:
        return 9 * int(self.keep_index.numel())

    @torch.no_grad()
    def fit(self, x: torch.Tensor, seed: int = 0, iterations: int = 30, sample: int = 100_000) -> None:
        """k-means (k-means++ seeding, ``iterations`` Lloyd steps) of the pixels of ``x`` (B, 3, H, W); then
        the up to ``keep`` maps of the largest moving objects (a centroid spread over ``x`` of at least a
        quarter of the largest, and a mass of at least a quarter of the largest moving one's: the background,
        the border and the goal stay put, the agent is small; a class whose centroid stays within a quarter of
        its spread of a larger kept one's is the same object: with ``merge`` it joins that slot's map, else it is
        skipped; unused slots give 0) and the mean and standard deviation (at least 0.05) of their features."""
        pix = x.float().permute(0, 2, 3, 1).reshape(-1, 3)
        g = torch.Generator().manual_seed(int(seed))
        if len(pix) > sample:
            pix = pix[torch.randperm(len(pix), generator=g)[:sample]]
        k = self.centres.shape[0]
        if len(pix) < k:
            raise JlawError(f"ColourMassMaps.fit needs at least {k} pixels, got {len(pix)}")
        c = pix[torch.randint(len(pix), (1,), generator=g)]
        for _ in range(k - 1):
            d = torch.cdist(pix, c).min(1).values ** 2
            if float(d.sum()) > 0:
                nxt = torch.multinomial(d, 1, generator=g)
            else:  # fewer distinct colours than maps: repeat one
                nxt = torch.randint(len(pix), (1,), generator=g)
            c = torch.cat([c, pix[nxt]])
        for _ in range(int(iterations)):
            assign = torch.cdist(pix, c).argmin(1)
            for j in range(k):
                sel = assign == j
                if bool(sel.any()):
                    c[j] = pix[sel].mean(0)
        self.centres.copy_(c.to(self.centres))
        moments, shares = [], []
        for i in range(0, len(x), 256):  # the class weights of each chunk once, for its moments and its masses
            w = self.weights(x[i : i + 256].to(self.centres))
            moments.append(mass_moments(w / (w.sum((2, 3), keepdim=True) + 1e-6), self.scale))
            shares.append(w.mean((2, 3)))
        every = torch.cat(moments).reshape(len(x), k, 9)
        spread = every[:, :, :2].std(0).mean(1) if len(x) > 1 else torch.zeros(k)
        share = torch.cat(shares)
        # moving: a centroid spread of at least a quarter of the largest (static classes move 20-40x less); large:
        # a mass of at least a quarter of the largest moving class's (a small object, the 2-3 px agent, has
        # moments made of pixelation noise). The largest such classes fill the slots, the rest stay 0.
        mass = share.mean(0)
        moving = spread >= 0.25 * spread.max()
        large = moving & (mass >= 0.25 * mass[moving].max())
        order = [int(j) for j in torch.argsort(torch.where(large, mass, torch.full_like(mass, -1.0)), descending=True)]
        slots = self.keep_index.numel()
        # one object, one slot: a class whose centroid stays with a larger chosen one's (an object's second shade,
        # its outline) is that object again; with ``merge`` it joins that slot's map, so the slot sees the whole
        # object, else it is skipped
        centroid = every[:, :, :2]
        groups: list[list[int]] = []
        for j in order[: int(large.sum())]:
            same = [
                g
                for g in groups
                if float((centroid[:, j] - centroid[:, g[0]]).norm(dim=-1).mean())
                < 0.25 * float(min(spread[g[0]], spread[j]))
            ]
            if same:
                if self.merge:
                    same[0].append(j)
            elif len(groups) < slots:
                groups.append([j])
        groups.sort(key=lambda g: g[0])
        used = torch.zeros(slots)
        used[: len(groups)] = 1.0
        keep = [g[0] for g in groups] + [groups[0][0]] * (slots - len(groups))
        self.keep_index.copy_(torch.tensor(keep, dtype=self.keep_index.dtype))
        if self.merge:
            members = torch.zeros_like(self.members)
            for i, g in enumerate(groups):
                members[i, g] = 1.0
            members[len(groups) :] = members[0]  # unused slots repeat the first (their features are zeroed)
            self.members.copy_(members)
        self.slot_used.copy_(used)
        f = torch.cat([self.slot_moments(x[i : i + 256].to(self.centres)) for i in range(0, len(x), 256)])
        self.feature_mean.copy_(f.mean(0) * used.repeat_interleave(9))
        std = f.std(0).clamp_min(0.05) if len(f) > 1 else torch.ones_like(self.feature_std)
        self.feature_std.copy_(torch.where(used.repeat_interleave(9) > 0, std, torch.ones_like(std)))

    def weights(self, x: torch.Tensor) -> torch.Tensor:
        """(B, M, H, W) class weights of every pixel (they sum to 1 over the M classes)."""
        return self._weights_last(x).permute(0, 3, 1, 2)

    def _weights_last(self, x: torch.Tensor) -> torch.Tensor:
        """`weights` as (B, H, W, M). Why channels last: a merged slot's map is then one (M, S) product a pixel;
        the einsum over (B, M, H, W) it replaces made the once-per-frame feature pass ~20 % slower."""
        c = self.centres.to(x.dtype)
        # -|x - c|^2 = 2 x.c - |c|^2 - |x|^2, and |x|^2 is the same for every class: one (3, M) product a pixel
        logits = torch.matmul(x.permute(0, 2, 3, 1), (2.0 / self.temperature) * c.T) - (c * c).sum(1) / self.temperature
        return torch.softmax(logits, dim=-1)

    def slot_classes(self) -> list[list[int]]:
        """The colour classes of each used slot (one each without ``merge``)."""
        used = [i for i, u in enumerate(self.slot_used.tolist()) if u]
        if not self.merge:
            return [[int(self.keep_index[i])] for i in used]
        return [[int(m) for m in self.members[i].nonzero().flatten()] for i in used]

    def slot_moments(self, x: torch.Tensor) -> torch.Tensor:
        """Un-standardised `mass_moments` of each slot's map (with ``merge``, the sum of its classes' maps)."""
        w = self._weights_last(x)  # (B, H, W, M): a slot's map is one class's, or a sum of classes' with merge
        w = (w @ self.members.T.to(x.dtype) if self.merge else w[..., self.keep_index]).permute(0, 3, 1, 2)
        return mass_moments(w / (w.sum((2, 3), keepdim=True) + 1e-6), self.scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f = self.slot_moments(x) * self.slot_used.to(x.dtype).repeat_interleave(9)
        f = (f - self.feature_mean.to(x.dtype)) / self.feature_std.to(x.dtype)
        # a shape cut by the image border, or a nearly empty map, gives moments far out; bound them smoothly
        return self.clip * torch.tanh(f / self.clip) if self.clip > 0 else f


class KeypointEncoder(nn.Module):
    """Small convolutions -> ``num_keypoints`` heatmaps -> spatial soft-argmax -> linear head to the latent.

    Position-keeping: no pooling before the soft-argmax, so a 2 px agent survives at 96 px. Convolutions
    ``channels`` / ``strides`` / ``kernels`` / ``dilations`` with GELU, a 1x1 convolution to the heatmaps, a
    learned temperature (``init_temperature``). ``normalize_heatmaps`` + ``sharp_keypoints``: see
    ``SpatialSoftArgmax``; ``moments``: the soft maps' second moments as extra features. ``split_heads``: the
    latent is two parts, ``[linear(sharp coordinates) | linear(soft coordinates + moments)]`` (``parts``
    lists their index ranges; the recipe's SIGReg tests each part on its own). ``head_hidden`` > 0: an MLP
    head instead of the linear one (not with ``split_heads``).

    ``mass_maps`` > 0 (with ``split_heads``): that many colour-class mass maps (`ColourMassMaps`, fitted by the
    training recipe with ``fit_mass_maps``), of which the ``mass_keep`` largest moving ones give their standardised
    centroids and moments up to order 3 as a third latent part of 9 x ``mass_keep`` dimensions (``mass_head``
    "linear": through a square linear head that starts as the identity; "fixed": as they are; ``mass_clip``: see
    `ColourMassMaps`; ``mass_merge``: a slot's map sums every class that moves with its object, as its fill and
    outline shades); the other two parts share the rest of ``latent_dim``. Why: the block's angle, which no soft-
    argmax feature carries, is linear in those moments, and a head narrower than them loses it.
    """

    kind = "keypoint"

    def __init__(
        self,
        image_size: int = 96,
        latent_dim: int = 64,
        channels=(16, 32, 32),
        strides=(2, 2, 1),
        kernels=(5, 3, 3),
        dilations=None,
        num_keypoints: int = 32,
        head_hidden: int = 0,
        init_temperature: float = 1.0,
        normalize_heatmaps: bool = False,
        sharp_keypoints: int = -1,
        moments: bool = False,
        split_heads: bool = False,
        mass_maps: int = 0,
        mass_keep: int = 2,
        mass_temperature: float = 0.05,
        mass_head: str = "linear",
        mass_clip: float = 0.0,
        mass_merge: bool = False,
        mean=IMAGENET_MEAN,
        std=IMAGENET_STD,
    ):
        super().__init__()
        channels, strides, kernels = [int(c) for c in channels], [int(s) for s in strides], [int(k) for k in kernels]
        dilations = [1] * len(channels) if dilations is None else [int(d) for d in dilations]
        if not (len(channels) == len(strides) == len(kernels) == len(dilations)) or not channels:
            raise JlawError("KeypointEncoder needs channels, strides, kernels (and dilations) of one non-zero length")
        K, D = int(num_keypoints), int(latent_dim)
        if K < 1 or D < 1:
            raise JlawError(f"KeypointEncoder needs num_keypoints and latent_dim >= 1, got {K} and {D}")
        n_mass = int(mass_maps)
        n_keep = min(int(mass_keep), n_mass)
        d_mass = 9 * n_keep
        if n_mass < 0 or not (float(mass_temperature) > 0) or (n_mass and int(mass_keep) < 1):
            raise JlawError(
                f"KeypointEncoder needs mass_maps >= 0, mass_keep >= 1 and mass_temperature > 0, got {mass_maps}, "
                f"{mass_keep} and {mass_temperature}"
            )
        if mass_head not in ("linear", "fixed"):
            raise JlawError(f"mass_head must be 'linear' or 'fixed', got {mass_head!r}")
        if n_mass and (not split_heads or D - d_mass < 2):
            raise JlawError(
                f"mass_maps needs split_heads and latent_dim >= 9 x mass_keep + 2 (got split_heads {split_heads}, "
                f"latent_dim {D}, mass_keep {n_keep})"
            )
        self._cfg = dict(
            image_size=int(image_size),
            latent_dim=D,
            channels=channels,
            strides=strides,
            kernels=kernels,
            dilations=dilations,
            num_keypoints=K,
            head_hidden=int(head_hidden),
            init_temperature=float(init_temperature),
            normalize_heatmaps=bool(normalize_heatmaps),
            sharp_keypoints=int(sharp_keypoints),
            moments=bool(moments),
            split_heads=bool(split_heads),
            mean=list(mean),
            std=list(std),
        )
        if n_mass:
            self._cfg.update(
                mass_maps=n_mass,
                mass_keep=n_keep,
                mass_temperature=float(mass_temperature),
                mass_head=mass_head,
                mass_clip=float(mass_clip),
            )
            if mass_merge:  # only then: older configs have no such key and keep one class per slot
                self._cfg["mass_merge"] = True
        self.image_size, self.latent_dim = int(image_size), D
        self.preprocess = PixelPreprocess(image_size, mean, std)
        layers: list[nn.Module] = []
        c_in, size = 3, int(image_size)
        for c, s, k, d in zip(channels, strides, kernels, dilations):
            layers += [nn.Conv2d(c_in, c, kernel_size=k, stride=s, padding=d * (k // 2), dilation=d), nn.GELU()]
            c_in, size = c, (size + 2 * d * (k // 2) - d * (k - 1) - 1) // s + 1
        if size < 1:
            raise JlawError(f"image_size {image_size} is too small for the KeypointEncoder's convolutions")
        self.convs = nn.Sequential(*layers)
        self.heat = nn.Conv2d(c_in, K, kernel_size=1)
        self.softargmax = SpatialSoftArgmax(size, size, init_temperature, normalize_heatmaps, sharp_keypoints, moments)
        self.feature_size = size
        n_sharp = (K if sharp_keypoints < 0 else int(sharp_keypoints)) if normalize_heatmaps else 0
        d_kp = 2 * K + (3 * (K - n_sharp) if moments else 0)
        self.split_heads, self.n_sharp = bool(split_heads), n_sharp
        if self.split_heads:
            if not (normalize_heatmaps and 0 < n_sharp < K) or head_hidden > 0 or D < 2:
                raise JlawError(
                    "split_heads needs normalize_heatmaps with 0 < sharp_keypoints < num_keypoints, head_hidden 0 "
                    f"and latent_dim >= 2 (got sharp_keypoints {sharp_keypoints}, num_keypoints {K}, "
                    f"head_hidden {head_hidden}, latent_dim {D})"
                )
            D_ab = D - d_mass
            half = D_ab // 2
            self.head_a = nn.Linear(2 * n_sharp, half)
            self.head_b = nn.Linear(d_kp - 2 * n_sharp, D_ab - half)
            self.parts = [(0, half), (half, D_ab)] + ([(D_ab, D)] if d_mass else [])
        else:
            if head_hidden > 0:
                self.head = nn.Sequential(nn.Linear(d_kp, int(head_hidden)), nn.GELU(), nn.Linear(int(head_hidden), D))
            else:
                self.head = nn.Linear(d_kp, D)
            self.parts = [(0, D)]
        # the parts SIGReg should test: a fixed mass part has no weights, so its test is a constant that would
        # only dilute the others' (each part's test is averaged)
        self.regularized_parts = self.parts[:2] if (d_mass and mass_head == "fixed") else list(self.parts)
        # built last, so that without mass maps the other layers draw the same initial weights as before
        self.mass = (
            ColourMassMaps(n_mass, n_keep, float(mass_temperature), clip=float(mass_clip), merge=bool(mass_merge))
            if n_mass
            else None
        )
        self.head_c = None
        if n_mass and mass_head == "linear":
            self.head_c = nn.Linear(d_mass, d_mass)
            with torch.no_grad():
                self.head_c.weight.copy_(torch.eye(d_mass))
                self.head_c.bias.zero_()

    def config(self) -> dict[str, Any]:
        return {"kind": self.kind, **self._cfg}

    def fit_mass_maps(self, pixels, seed: int = 0) -> None:
        """Fit the mass maps' colour centres and feature scales on training frames (nothing to do without them)."""
        if self.mass is not None:
            with torch.no_grad():
                self.mass.fit(self.preprocess(pixels), seed=seed)

    def keypoints(self, pixels) -> torch.Tensor:
        """(B, K, 2) keypoints in [-1, 1] (x right, y down); with ``moments`` the flat feature vector."""
        return self._keypoints(self.preprocess(pixels))

    def _keypoints(self, x: torch.Tensor) -> torch.Tensor:
        return self.softargmax(self.heat(self.convs(x)))

    @torch.no_grad()
    def constant_features(self, pixels) -> torch.Tensor | None:
        """The mass maps' features (B, 9 x mass_keep) of images; None without mass maps.

        They have no trainable weights, so a training run computes them once per frame and passes them to
        `forward` as ``mass_features`` (the 16 full-resolution maps were a third of a training step)."""
        if self.mass is None:
            return None
        return self.mass(self.preprocess(pixels))

    def forward(self, pixels, mass_features: torch.Tensor | None = None) -> torch.Tensor:
        """Latents (B, D); ``mass_features``: `constant_features` of the same images, computed before."""
        x = self.preprocess(pixels)  # once: the mass maps read it too
        kp = self._keypoints(x).flatten(1)
        if mass_features is not None:
            want = (x.shape[0], self.mass.out_features if self.mass is not None else 0)
            if self.mass is None or tuple(mass_features.shape) != want:
                raise JlawError(
                    f"mass_features must have shape {want} (constant_features of the same images), got "
                    f"{tuple(mass_features.shape)}"
                )
        if self.split_heads:  # features: [mu of all K maps | moments of the soft maps]; the sharp maps come first
            parts = [self.head_a(kp[:, : 2 * self.n_sharp]), self.head_b(kp[:, 2 * self.n_sharp :])]
            if self.mass is not None:
                m = self.mass(x) if mass_features is None else mass_features.to(x.dtype)
                parts.append(m if self.head_c is None else self.head_c(m))
            return torch.cat(parts, -1)
        return self.head(kp)


# ---------------------------------------------------------------------------
# Construction from a config dict


ENCODERS = {"cnn": CNNEncoder, "vit": ViTEncoder, "keypoint": KeypointEncoder}


def lewm_encoder_config() -> dict[str, Any]:
    """The LeWM encoder: ViT-tiny, patch 14, 224 px, projector 192 -> 2048 -> 192."""
    return dict(
        kind="vit",
        image_size=224,
        patch_size=14,
        width=192,
        depth=12,
        heads=3,
        mlp_dim=768,
        latent_dim=192,
        projector_hidden=2048,
        ln_eps=1e-12,
    )


def build_encoder(config: dict[str, Any] | None = None, **overrides) -> nn.Module:
    """An encoder from a config dict (``{"kind": "cnn" | "vit", ...}``) and/or keyword overrides.

    ``build_encoder()`` is the default CNN; ``build_encoder(kind="vit")`` the
    LeWM-sized ViT-tiny. Unknown keys raise ``JlawError`` naming them.
    """
    cfg = dict(config or {})
    cfg.update(overrides)
    kind = cfg.pop("kind", "cnn")
    if kind not in ENCODERS:
        raise JlawError(f"unknown encoder kind {kind!r}; expected one of {sorted(ENCODERS)}")
    return construct(ENCODERS[kind], cfg, f"{kind} encoder")


def construct(cls, cfg: dict, what: str):
    """cls(**cfg), with unknown or missing keys named in a JlawError."""
    import inspect

    params = inspect.signature(cls.__init__).parameters
    known = [k for k in params if k != "self"]
    unknown = sorted(k for k in cfg if k not in known)
    if unknown:
        raise JlawError(f"{what} config has unknown key(s) {unknown}; known: {sorted(known)}")
    missing = sorted(k for k in known if params[k].default is inspect.Parameter.empty and k not in cfg)
    if missing:
        raise JlawError(f"{what} config lacks required key(s) {missing}")
    try:
        return cls(**cfg)
    except JlawError:
        raise
    except (TypeError, ValueError, RuntimeError) as exc:
        raise JlawError(f"cannot build {what} from its config: {exc}") from None


def resize_frames(pixels: np.ndarray, size: int, chunk: int = 512) -> np.ndarray:
    """A uint8 (N, H, W, 3) stack resized once to ``size`` (bilinear, antialiased when shrinking), as the encoder
    would do at every call."""
    if pixels.shape[1:3] == (size, size):
        return pixels
    if pixels.dtype != np.uint8:
        return pixels
    out = np.empty((pixels.shape[0], size, size, 3), dtype=np.uint8)
    for i in range(0, pixels.shape[0], chunk):
        x = torch.from_numpy(np.ascontiguousarray(pixels[i : i + chunk])).permute(0, 3, 1, 2).float()
        shrink = x.shape[-1] > size or x.shape[-2] > size
        y = F.interpolate(x, size=(size, size), mode="bilinear", align_corners=False, antialias=shrink)
        out[i : i + chunk] = y.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
    return out


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def encode(encoder: nn.Module, pixels, batch_size: int = 256, device=None, features=None) -> np.ndarray:
    """Embeddings (N, D) as float64 numpy of a stack of images, in eval mode and without gradients.

    ``features``: the images' `constant_features` (N, F), computed before. The encoder's train/eval mode is
    restored afterwards.
    """
    was_training = encoder.training
    encoder.eval()
    dev = device or next(iter(encoder.parameters())).device
    n = len(pixels)
    if n == 0:
        raise JlawError("no images to encode")
    out = None
    try:
        with torch.no_grad():
            for i in range(0, n, max(1, int(batch_size))):
                chunk = pixels[i : i + batch_size]
                if isinstance(chunk, np.ndarray):
                    chunk = torch.from_numpy(np.ascontiguousarray(chunk))
                if features is None:
                    z = encoder(chunk.to(dev))
                else:
                    f = torch.as_tensor(np.asarray(features[i : i + batch_size]), device=dev)
                    z = encoder(chunk.to(dev), mass_features=f)
                # one output array, filled in place: a small array kept per chunk pinned the freed
                # activations in the heap (1.4 GB more for 25,000 frames)
                out = np.empty((n, z.shape[1]), np.float64) if out is None else out
                out[i : i + len(z)] = z.to("cpu", torch.float64).numpy()
    finally:
        encoder.train(was_training)
    return out


def constant_features(encoder: nn.Module, pixels, batch_size: int = 256) -> np.ndarray | None:
    """(N, F) float32 of an encoder's weight-free features of every image (`KeypointEncoder.constant_features`),
    for a training run to compute once; None for an encoder without any."""
    if getattr(encoder, "constant_features", None) is None or encoder.constant_features(pixels[:1]) is None:
        return None
    out = None
    for i in range(0, len(pixels), max(1, int(batch_size))):
        chunk = pixels[i : i + batch_size]
        if isinstance(chunk, np.ndarray):
            chunk = torch.from_numpy(np.ascontiguousarray(chunk))
        f = encoder.constant_features(chunk)
        out = np.empty((len(pixels), f.shape[1]), np.float32) if out is None else out  # in place, as `encode`
        out[i : i + len(f)] = f.to("cpu", torch.float32).numpy()
    return out


__all__ = [
    "constant_features",
    "CNNEncoder",
    "ViTEncoder",
    "KeypointEncoder",
    "SpatialSoftArgmax",
    "ProjectorMLP",
    "PixelPreprocess",
    "build_encoder",
    "encode",
    "lewm_encoder_config",
    "to_image_tensor",
    "resize_frames",
    "count_parameters",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
]
