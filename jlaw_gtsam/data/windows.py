"""Episodes and windows: splits by episode, fixed-length windows with a frameskip, observation masks.

One window convention everywhere (training, experiments, smoothing): a
window of ``frames`` observations with frameskip k starting at raw row ``s``
observes rows ``s, s + k, ..., s + (frames - 1) k`` (a span of
``(frames - 1) k + 1`` rows); its action at window step h is the k raw
actions of rows ``s + h k, ..., s + h k + k - 1`` concatenated (what was done
between observation h and h + 1), so a PushT window with frameskip 5 has
5 x 2 = 10 action inputs per step, as LeWM's action encoder expects.

Pure numpy: nothing here knows of GTSAM.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from jlaw_gtsam.core.errors import JlawError

# --------------------------------------------------------------------------- splits


@dataclass(frozen=True)
class Split:
    """Episode indices of each part (sorted); no episode is in two parts."""

    train: np.ndarray
    val: np.ndarray
    test: np.ndarray

    def part(self, name: str) -> np.ndarray:
        if name not in ("train", "val", "test"):
            raise JlawError(f"split part must be train, val or test, got {name!r}")
        return getattr(self, name)

    def of(self, episode: int) -> str:
        """Which part episode ``episode`` is in."""
        for name in ("train", "val", "test"):
            if episode in getattr(self, name):
                return name
        raise JlawError(f"episode {episode} is in no part of the split")

    def sizes(self) -> dict[str, int]:
        return {"train": len(self.train), "val": len(self.val), "test": len(self.test)}


def split_episodes(episodes, fractions: Sequence[float] = (0.8, 0.1, 0.1), seed: int = 0) -> Split:
    """Split episodes into train / val / test by episode, deterministically by ``seed``.

    ``episodes``: a count, a sequence of episode indices, or a ``Recording``.
    ``fractions``: three non-negative numbers summing to 1. Counts are rounded
    by largest remainder, and every part with a positive fraction gets at
    least one episode (a ``JlawError`` when there are too few episodes).
    """
    if hasattr(episodes, "num_episodes"):
        ids = np.arange(episodes.num_episodes)
    elif np.ndim(episodes) == 0:
        if int(episodes) < 1:
            raise JlawError(f"need at least one episode to split, got {episodes}")
        ids = np.arange(int(episodes))
    else:
        ids = np.unique(np.asarray(episodes, dtype=np.int64))
        if ids.size != len(episodes):
            raise JlawError("episode indices to split must be distinct")
    fr = np.asarray(fractions, dtype=float)
    if fr.shape != (3,) or not np.isfinite(fr).all() or (fr < 0).any() or abs(fr.sum() - 1.0) > 1e-6:
        raise JlawError(f"split fractions must be three non-negative numbers summing to 1, got {tuple(fractions)}")
    n = len(ids)
    need = int((fr > 0).sum())
    if n < need:
        raise JlawError(
            f"{n} episode(s) cannot fill {need} non-empty splits (fractions {tuple(fractions)}); "
            "use fewer parts, e.g. fractions (1, 0, 0)"
        )
    exact = fr * n
    counts = np.floor(exact).astype(int)
    for i in np.argsort(-(exact - counts), kind="stable")[: n - counts.sum()]:
        counts[i] += 1
    for i in np.flatnonzero((fr > 0) & (counts == 0)):  # a requested part never ends up empty
        donor = int(np.argmax(counts))
        counts[donor] -= 1
        counts[i] += 1
    order = ids[np.random.default_rng(seed).permutation(n)]
    a, b = counts[0], counts[0] + counts[1]
    return Split(train=np.sort(order[:a]), val=np.sort(order[a:b]), test=np.sort(order[b:]))


# --------------------------------------------------------------------------- windows


@dataclass
class Episode:
    """One episode's per-row arrays: latent targets E(o_t), raw actions, and proprio / state when recorded."""

    index: int
    targets: np.ndarray  # (T, D)
    action: np.ndarray  # (T, A) raw actions
    proprio: np.ndarray | None = None
    state: np.ndarray | None = None


@dataclass
class Window:
    """``length`` frames ``frameskip`` raw steps apart from one episode, as plain (picklable) arrays."""

    episode: int
    start: int  # raw step of frame 0 within the episode
    rows: np.ndarray  # (H,) raw steps within the episode
    targets: np.ndarray  # (H, D)
    actions: np.ndarray  # (H - 1, frameskip * A)
    proprio: np.ndarray | None = None
    state: np.ndarray | None = None
    revisits: list = field(default_factory=list)  # (i, j) frame pairs, e.g. state-derived

    @property
    def length(self) -> int:
        return len(self.rows)


def window_span(frames: int, frameskip: int) -> int:
    """Raw rows covered by a window of ``frames`` observations ``frameskip`` apart."""
    return (int(frames) - 1) * int(frameskip) + 1


def window_starts(T: int, frames: int, frameskip: int, stride: int = 1) -> np.ndarray:
    """Start rows of every window of ``frames`` frames that fits in an episode of ``T`` rows, ``stride`` apart."""
    if int(frames) < 1 or int(frameskip) < 1 or int(stride) < 1:
        raise JlawError(f"frames, frameskip and stride must be >= 1, got {frames}, {frameskip}, {stride}")
    span = window_span(frames, frameskip)
    return np.arange(0, T - span + 1, int(stride)) if T >= span else np.zeros(0, np.int64)


def episode_window_starts(ep_len: np.ndarray, episodes: Sequence[int], frames: int, frameskip: int) -> np.ndarray:
    """Absolute start rows (into rows concatenated episode after episode) of every window of the chosen episodes."""
    ep_len = np.asarray(ep_len, np.int64)
    offsets = np.concatenate([[0], np.cumsum(ep_len)[:-1]])
    starts = [offsets[e] + window_starts(int(ep_len[e]), frames, frameskip) for e in episodes]
    return np.concatenate(starts).astype(np.int64) if starts else np.zeros(0, dtype=np.int64)


def stack_actions(actions: np.ndarray, starts: np.ndarray, steps: int, frameskip: int) -> np.ndarray:
    """(B, steps, frameskip * A): raw actions [s + j k, s + (j + 1) k) concatenated for each step j."""
    idx = np.asarray(starts)[:, None] + np.arange(steps * frameskip)[None]
    a = actions[idx]  # (B, steps * k, A)
    return a.reshape(len(starts), steps, frameskip * actions.shape[1])


def cut_window(ep: Episode, start: int, frames: int, frameskip: int) -> Window | None:
    """The window of ``ep`` starting at raw row ``start``; None when one of its actions is not finite."""
    rows = start + frameskip * np.arange(frames)
    acts = stack_actions(ep.action, np.array([start]), frames - 1, frameskip)[0]
    if not np.all(np.isfinite(acts)):
        return None
    return Window(
        ep.index,
        int(start),
        rows,
        ep.targets[rows],
        acts,
        None if ep.proprio is None else ep.proprio[rows],
        None if ep.state is None else ep.state[rows],
    )


def covering_windows(T: int, frames: int, frameskip: int) -> list[tuple[int, int, int]]:
    """(phase, start frame, frames) windows that cover every raw row 0..T-1 of one episode exactly once or more.

    The episode is cut into ``frameskip`` phase chains (rows phi, phi + k, ...), each chain into windows
    of ``frames`` frames, the last one moved back to end with the chain.
    """
    out = []
    for phi in range(min(frameskip, T)):
        n = (T - 1 - phi) // frameskip + 1  # frames of this phase chain
        if n < 2:
            continue
        L = min(frames, n)
        starts = list(range(0, n - L + 1, L))
        if starts[-1] + L < n:
            starts.append(n - L)
        out.extend((phi, s, L) for s in starts)
    return out


def spread(items: list, n: int | None) -> list:
    """At most ``n`` items evenly spaced through ``items`` (all of them when n is None)."""
    if n is None or len(items) <= n:
        return list(items)
    return [items[int(i)] for i in np.linspace(0, len(items) - 1, n).round()]


# --------------------------------------------------------------------------- observation masks


def _mask_shape(shape) -> tuple[int, ...]:
    shape = (int(shape),) if np.ndim(shape) == 0 else tuple(int(s) for s in shape)
    if len(shape) not in (1, 2) or min(shape) < 1:
        raise JlawError(f"mask shape must be (H,) or (W, H) with positive sizes, got {shape}")
    return shape


def random_mask(shape, hide_prob: float, seed: int = 0) -> np.ndarray:
    """Boolean mask, True where the visual observation is kept; each step is hidden with ``hide_prob``.

    ``shape``: H or (W, H). The first step of every window is always kept
    (the smoother needs an anchor).
    """
    shape = _mask_shape(shape)
    if not 0.0 <= hide_prob <= 1.0:
        raise JlawError(f"hide_prob must be in [0, 1], got {hide_prob}")
    mask = np.random.default_rng(seed).random(shape) >= hide_prob
    mask[..., 0] = True
    return mask


def outage_mask(shape, outage: int) -> np.ndarray:
    """Boolean mask, True where observed: the last ``outage`` steps of every window are hidden.

    ``outage`` must be below H so that the first step stays observed.
    """
    shape = _mask_shape(shape)
    horizon = shape[-1]
    if int(outage) != outage or not 0 <= outage < horizon:
        raise JlawError(f"outage must be an integer in [0, {horizon - 1}] for windows of {horizon} steps, got {outage}")
    mask = np.ones(shape, dtype=bool)
    if outage:
        mask[..., horizon - int(outage) :] = False
    return mask
