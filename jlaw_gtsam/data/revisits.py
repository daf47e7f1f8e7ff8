"""Revisits: pairs of rows (i, j), i earlier than j, where a recording comes back to an earlier state.

One return type (`Revisits`) for every finder: `find_state_revisits` on
PushT state rows (block pose and agent within tolerances, within and across
episodes) and `find_pose_revisits` on camera or robot poses (position, and
optionally viewing direction, within tolerances). A `Revisits` reads like a
list of ``(i, j)`` tuples (``len``, iteration, slicing, ``np.array``) and
also holds each pair's episode, step and distances (``measures``).

Pure numpy: nothing here knows of GTSAM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from jlaw_gtsam.core.errors import JlawError


@dataclass(eq=False)
class Revisits:
    """Revisit pairs; ``rows`` (K, 2) row indices, ``episode`` / ``step`` (K, 2), ``measures`` {name: (K,)}."""

    rows: np.ndarray
    episode: np.ndarray | None = None
    step: np.ndarray | None = None
    measures: dict[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        self.rows = np.asarray(self.rows, dtype=np.int64).reshape(-1, 2)
        if self.episode is None:
            self.episode = np.zeros_like(self.rows)
        if self.step is None:
            self.step = self.rows.copy()

    def __getattr__(self, name: str) -> np.ndarray:
        measures = self.__dict__.get("measures", {})
        if name in measures:
            return measures[name]
        raise AttributeError(f"Revisits has no attribute or measure {name!r}")

    # list-of-pairs behaviour -------------------------------------------------
    def __len__(self) -> int:
        return len(self.rows)

    def __iter__(self):
        return ((int(i), int(j)) for i, j in self.rows)

    def __getitem__(self, sel):
        if isinstance(sel, (int, np.integer)):
            i, j = self.rows[sel]
            return int(i), int(j)
        return self.subset(np.arange(len(self))[sel])

    def __array__(self, dtype=None, copy=None):
        return self.rows if dtype is None else self.rows.astype(dtype)

    def __eq__(self, other) -> bool:
        other_rows = other.rows if isinstance(other, Revisits) else np.asarray(list(other), np.int64).reshape(-1, 2)
        return bool(np.array_equal(self.rows, other_rows))

    def pairs(self) -> list[tuple[int, int]]:
        return list(self)

    # selections --------------------------------------------------------------
    def subset(self, keep: np.ndarray) -> Revisits:
        return Revisits(
            self.rows[keep], self.episode[keep], self.step[keep], {k: v[keep] for k, v in self.measures.items()}
        )

    @property
    def within(self) -> np.ndarray:
        """(K,) True where both rows are in the same episode."""
        return self.episode[:, 0] == self.episode[:, 1]

    def within_episode(self) -> Revisits:
        return self.subset(self.within)

    def across_episodes(self) -> Revisits:
        return self.subset(~self.within)

    def per_episode(self, num_episodes: int) -> np.ndarray:
        """Number of pairs whose later row j lies in each episode."""
        return np.bincount(self.episode[:, 1], minlength=num_episodes)


def angle_difference(a, b) -> np.ndarray:
    """Circular difference |a - b| wrapped into [0, pi]."""
    d = np.abs((np.asarray(a) - np.asarray(b) + np.pi) % (2 * np.pi) - np.pi)
    return d


def find_state_revisits(
    states,
    episode_idx=None,
    *,
    block_tol: float = 20.0,
    angle_tol: float = np.pi / 9,
    agent_tol: float = 20.0,
    min_gap: int = 20,
    across: bool = True,
) -> Revisits:
    """Pairs of rows where the scene comes back: block xy within ``block_tol``, block angle within
    ``angle_tol`` (circular), agent xy within ``agent_tol``.

    ``states``: (N, 7) state rows, or a ``Recording`` (its state and episode
    columns are used). ``episode_idx``: (N,) episode of each row, contiguous
    (default: one episode). For each row j the closest earlier match i is
    returned within its episode (``step_j - step_i >= min_gap``) and, with
    ``across``, the closest match in an earlier episode; "closest" by the sum
    of squared distances each divided by its tolerance.
    """
    if hasattr(states, "column"):
        rec = states
        states = rec.column("state")
        episode_idx = np.repeat(np.arange(rec.num_episodes), rec.ep_len)
    states = np.asarray(states, dtype=np.float64)
    if states.ndim != 2 or states.shape[1] < 5:
        raise JlawError(f"states must be (N, 7) rows (agent xy, block xy, angle, ...), got {states.shape}")
    n = len(states)
    ep = np.zeros(n, np.int64) if episode_idx is None else np.asarray(episode_idx, dtype=np.int64)
    if ep.shape != (n,):
        raise JlawError(f"episode_idx must have one entry per state row ({n}), got {ep.shape}")
    if n > 1 and (np.diff(ep) < 0).any():
        raise JlawError("episode_idx must be non-decreasing (episodes stored one after another)")
    starts = np.r_[0, np.flatnonzero(np.diff(ep) != 0) + 1] if n else np.zeros(0, np.int64)
    step = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n])) if n else np.zeros(0, np.int64)
    for name, tol in (("block_tol", block_tol), ("angle_tol", angle_tol), ("agent_tol", agent_tol)):
        if not tol > 0:
            raise JlawError(f"{name} must be positive, got {tol}")

    agent, block, angle = states[:, 0:2], states[:, 2:4], states[:, 4]
    # hash rows into cells of (block xy, agent xy); matches lie in the 3^4 neighbouring cells
    keys = np.floor(np.c_[block / block_tol, agent / agent_tol]).astype(np.int64)
    cells: dict[tuple, np.ndarray] = {}
    order = np.lexsort(keys.T[::-1])
    sorted_keys = keys[order]
    bounds = np.r_[0, np.flatnonzero((np.diff(sorted_keys, axis=0) != 0).any(axis=1)) + 1, n]
    for a, b in zip(bounds[:-1], bounds[1:]):
        cells[tuple(sorted_keys[a])] = order[a:b]
    offsets = np.stack(np.meshgrid(*[[-1, 0, 1]] * 4, indexing="ij"), -1).reshape(-1, 4)

    found_i, found_j = [], []
    for key, rows_j in cells.items():
        neigh = [cells.get(tuple(np.add(key, o))) for o in offsets]
        cand = np.concatenate([c for c in neigh if c is not None])
        bd = np.linalg.norm(block[rows_j, None] - block[None, cand], axis=-1)
        ad = angle_difference(angle[rows_j, None], angle[None, cand])
        gd = np.linalg.norm(agent[rows_j, None] - agent[None, cand], axis=-1)
        ok = (bd < block_tol) & (ad < angle_tol) & (gd < agent_tol) & (cand[None, :] < rows_j[:, None])
        score = (bd / block_tol) ** 2 + (ad / angle_tol) ** 2 + (gd / agent_tol) ** 2
        same = ep[cand][None, :] == ep[rows_j][:, None]
        kinds = [ok & same & (step[rows_j][:, None] - step[cand][None, :] >= min_gap)]
        if across:
            kinds.append(ok & ~same)
        for mask in kinds:
            s = np.where(mask, score, np.inf)
            best = np.argmin(s, axis=1)
            hit = np.isfinite(s[np.arange(len(rows_j)), best])
            found_i.append(cand[best[hit]])
            found_j.append(rows_j[hit])
    if found_i:
        i, j = np.concatenate(found_i), np.concatenate(found_j)
    else:
        i = j = np.zeros(0, np.int64)
    sort = np.lexsort((i, j))
    i, j = i[sort].astype(np.int64), j[sort].astype(np.int64)
    return Revisits(
        rows=np.stack([i, j], 1),
        episode=np.stack([ep[i], ep[j]], 1),
        step=np.stack([step[i], step[j]], 1),
        measures={
            "block_dist": np.linalg.norm(block[i] - block[j], axis=-1),
            "angle_diff": angle_difference(angle[i], angle[j]),
            "agent_dist": np.linalg.norm(agent[i] - agent[j], axis=-1),
        },
    )


def find_pose_revisits(
    poses: np.ndarray,
    *,
    max_distance: float = 0.3,
    max_angle_deg: float | None = 20.0,
    min_gap: int = 90,
    timestamps: np.ndarray | None = None,
    min_gap_seconds: float | None = None,
) -> Revisits:
    """Loop-closure pairs (i, j), i < j, from (N, 4, 4) poses (camera- or body-to-world).

    Frame ``j`` revisits ``i`` when their positions are within ``max_distance``,
    their optical (z) axes within ``max_angle_deg`` (None: any direction), and
    they are at least ``min_gap`` frames apart (or ``min_gap_seconds`` apart
    when given, which needs ``timestamps``). For each ``j`` the best ``i`` is
    kept (smallest ``distance / max_distance + angle / max_angle``); pairs are
    sorted by ``j``.
    """
    P = np.asarray(poses, float)
    if P.ndim != 3 or P.shape[1:] != (4, 4):
        raise JlawError(f"poses must be (N, 4, 4), got {P.shape}")
    if max_distance <= 0 or (max_angle_deg is not None and not 0 < max_angle_deg <= 180):
        raise JlawError(f"need max_distance > 0 and 0 < max_angle_deg <= 180, got {max_distance}, {max_angle_deg}")
    n = len(P)
    if min_gap_seconds is not None:
        if timestamps is None or len(timestamps) != n:
            raise JlawError("min_gap_seconds needs one timestamp per pose")
        ts = np.asarray(timestamps, float)
    elif min_gap < 1:
        raise JlawError(f"min_gap must be at least 1 frame, got {min_gap}")
    pos = P[:, :3, 3]
    axis = P[:, :3, 2] / np.linalg.norm(P[:, :3, 2], axis=1, keepdims=True)
    cos_max = -1.0 if max_angle_deg is None else math.cos(math.radians(max_angle_deg))
    found_i, found_j, dist, ang = [], [], [], []
    for j in range(n):
        last = (
            int(np.searchsorted(ts, ts[j] - min_gap_seconds, side="right"))
            if min_gap_seconds is not None
            else j - min_gap + 1
        )
        if last <= 0:
            continue
        d = np.linalg.norm(pos[:last] - pos[j], axis=1)
        c = np.clip(axis[:last] @ axis[j], -1.0, 1.0)
        ok = (d <= max_distance) & (c >= cos_max)
        if ok.any():
            idx = np.nonzero(ok)[0]
            deg = np.degrees(np.arccos(c[idx]))
            score = d[idx] / max_distance + (0.0 if max_angle_deg is None else deg / max_angle_deg)
            best = int(np.argmin(score))
            found_i.append(int(idx[best]))
            found_j.append(j)
            dist.append(d[idx[best]])
            ang.append(deg[best])
    rows = np.stack([np.asarray(found_i, np.int64), np.asarray(found_j, np.int64)], 1)
    return Revisits(rows, measures={"distance": np.asarray(dist, float), "angle_deg": np.asarray(ang, float)})


__all__ = ["Revisits", "find_state_revisits", "find_pose_revisits", "angle_difference"]
