"""Train / validation / test splits by episode, fixed-length windows with a frameskip, observation masks.

Windows follow LeWM / stable-worldmodel: a window of ``length`` H with
``frameskip`` k spans ``H * k`` consecutive rows of one episode starting at
``start``. Its observations are the rows ``start, start + k, ..., start + (H-1) k``;
its action at window step h is the concatenation of the k raw actions of rows
``start + h k, ..., start + h k + k - 1`` (the actions taken between
observation h and observation h + 1), so a PushT window with frameskip 5 has
5 x 2 = 10 action inputs per step, as LeWM's action encoder expects.

Pure numpy: nothing here knows of GTSAM.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from jlaw_gtsam.errors import JlawError

WINDOW_COLUMNS = ("pixels", "action", "proprio", "state")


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
        raise JlawError(f"{n} episode(s) cannot fill {need} non-empty splits (fractions {tuple(fractions)}); "
                        "use fewer parts, e.g. fractions (1, 0, 0)")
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
class Windows:
    """A batch of W windows of ``length`` H observations (arrays are None for columns not loaded)."""

    length: int
    frameskip: int
    episode: np.ndarray                 # (W,) episode index of each window
    start: np.ndarray                   # (W,) step (within the episode) of the first row
    steps: np.ndarray                   # (W, H) global row of each observation
    actions: np.ndarray | None = None   # (W, H, frameskip * A) concatenated raw actions
    pixels: np.ndarray | None = None    # (W, H, h, w, 3) uint8
    proprio: np.ndarray | None = None   # (W, H, 4)
    state: np.ndarray | None = None     # (W, H, 7)

    def __len__(self) -> int:
        return len(self.episode)

    def __getitem__(self, sel) -> Windows:
        """A subset of the windows (an index array, a slice or a boolean mask)."""
        pick = (lambda a: None if a is None else a[sel])
        sel = np.arange(len(self))[sel] if not isinstance(sel, np.ndarray) or sel.dtype != bool else sel
        return Windows(self.length, self.frameskip, pick(self.episode), pick(self.start), pick(self.steps),
                       pick(self.actions), pick(self.pixels), pick(self.proprio), pick(self.state))


def _lengths(source) -> np.ndarray:
    if hasattr(source, "ep_len"):
        return np.asarray(source.ep_len, dtype=np.int64)
    return np.atleast_1d(np.asarray(source, dtype=np.int64))


def _check_window_args(length: int, frameskip: int, stride: int) -> None:
    for name, value in (("length", length), ("frameskip", frameskip), ("stride", stride)):
        if int(value) != value or value < 1:
            raise JlawError(f"window {name} must be a positive integer, got {value}")


def window_index(source, length: int, frameskip: int = 1, stride: int = 1,
                 episodes: Iterable[int] | None = None) -> np.ndarray:
    """(W, 2) array of (episode, start step) of every window that fits.

    ``source``: a ``Recording`` or the per-episode lengths. A window needs
    ``length * frameskip`` rows; starts are ``0, stride, 2 stride, ...``.
    Episodes shorter than a window contribute none.
    """
    _check_window_args(length, frameskip, stride)
    lengths = _lengths(source)
    eps = np.arange(len(lengths)) if episodes is None else np.asarray(list(episodes), dtype=np.int64)
    if eps.size and (eps.min() < 0 or eps.max() >= len(lengths)):
        raise JlawError(f"episode {int(eps.max()) if eps.max() >= len(lengths) else int(eps.min())} out of range "
                        f"(there are {len(lengths)} episodes)")
    span = length * frameskip
    rows = [np.stack([np.full(len(s), e), s], axis=1)
            for e in eps for s in [np.arange(0, lengths[e] - span + 1, stride, dtype=np.int64)] if len(s)]
    return np.concatenate(rows) if rows else np.zeros((0, 2), dtype=np.int64)


def windows_from_episode(episode: dict, starts, length: int, frameskip: int = 1, *, episode_id: int = 0,
                         first_row: int = 0) -> Windows:
    """Cut windows out of one episode held in memory (a dict as ``Recording.episode`` returns)."""
    _check_window_args(length, frameskip, 1)
    starts = np.asarray(starts, dtype=np.int64).reshape(-1)
    n = len(next(iter(episode.values())))
    span = length * frameskip
    if starts.size and (starts.min() < 0 or starts.max() + span > n):
        bad = int(starts.max() if starts.max() + span > n else starts.min())
        raise JlawError(f"episode {episode_id}: a window at step {bad} of {length} x frameskip {frameskip} does "
                        f"not fit in its {n} steps")
    obs = starts[:, None] + frameskip * np.arange(length)[None, :]          # (W, H)
    out = Windows(length, frameskip, np.full(len(starts), episode_id, dtype=np.int64), starts, first_row + obs)
    if "action" in episode:
        act = np.asarray(episode["action"])
        raw = starts[:, None] + np.arange(span)[None, :]                    # (W, H*k) raw rows
        out.actions = act[raw].reshape(len(starts), length, frameskip * act.shape[1])
    for col in ("pixels", "proprio", "state"):
        if col in episode:
            setattr(out, col, np.asarray(episode[col])[obs])
    return out


def concat_windows(parts: Sequence[Windows], length: int, frameskip: int) -> Windows:
    if not parts:
        return Windows(length, frameskip, np.zeros(0, np.int64), np.zeros(0, np.int64),
                       np.zeros((0, length), np.int64))

    def cat(name):
        values = [getattr(p, name) for p in parts]
        return None if any(v is None for v in values) else np.concatenate(values)

    return Windows(length, frameskip, cat("episode"), cat("start"), cat("steps"), cat("actions"), cat("pixels"),
                   cat("proprio"), cat("state"))


def load_windows(recording, index: np.ndarray, length: int, frameskip: int = 1,
                 columns: Iterable[str] = WINDOW_COLUMNS) -> Windows:
    """Read the windows ``index`` ((W, 2) episode, start) from a ``Recording``, one episode read each.

    The result keeps the order of ``index``. ``columns``: which of pixels,
    action, proprio, state to load (others stay None).
    """
    index = np.asarray(index, dtype=np.int64).reshape(-1, 2)
    cols = [c for c in columns if c in recording.columns]
    parts, order = [], []
    for e in np.unique(index[:, 0]):
        rows = np.flatnonzero(index[:, 0] == e)
        episode = recording.episode(int(e), cols)
        parts.append(windows_from_episode(episode, index[rows, 1], length, frameskip, episode_id=int(e),
                                          first_row=int(recording.ep_offset[e])))
        order.append(rows)
    out = concat_windows(parts, length, frameskip)
    if order:
        out = out[np.argsort(np.concatenate(order), kind="stable")]
    return out


def sample_windows(recording, length: int, frameskip: int = 1, stride: int = 1, *,
                   episodes: Iterable[int] | None = None, max_windows: int | None = None, seed: int = 0,
                   columns: Iterable[str] = WINDOW_COLUMNS, skip_nonfinite_actions: bool = True) -> Windows:
    """Windows of a recording (all of them, or ``max_windows`` drawn without replacement by ``seed``).

    ``episodes``: restrict to these episodes (e.g. ``split.train``). With
    ``skip_nonfinite_actions`` windows whose actions contain NaN are dropped
    (stable-worldmodel files store NaN as the action of each episode's last
    row, which the last window of an episode may reach).
    """
    index = window_index(recording, length, frameskip, stride, episodes)
    if skip_nonfinite_actions and "action" in recording.columns and len(index) and recording.final_action_nan:
        last_ok = np.asarray(recording.ep_len)[index[:, 0]] - length * frameskip  # start reaching the last row
        act = recording.column("action")
        end_nan = np.isnan(act[recording.ep_offset + recording.ep_len - 1]).any(axis=1)
        index = index[~((index[:, 1] == last_ok) & end_nan[index[:, 0]])]
    if max_windows is not None and max_windows < len(index):
        if max_windows < 0:
            raise JlawError(f"max_windows must be non-negative, got {max_windows}")
        pick = np.sort(np.random.default_rng(seed).choice(len(index), size=max_windows, replace=False))
        index = index[pick]
    return load_windows(recording, index, length, frameskip, columns)


# --------------------------------------------------------------------------- masks (True = observed)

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
        raise JlawError(f"outage must be an integer in [0, {horizon - 1}] for windows of {horizon} steps, "
                        f"got {outage}")
    mask = np.ones(shape, dtype=bool)
    if outage:
        mask[..., horizon - int(outage):] = False
    return mask
