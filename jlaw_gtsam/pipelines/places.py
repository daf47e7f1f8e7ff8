"""Places for PushT: a map of recurring states (landmark prototypes), and revisit pairs to train loop models on.

A place is a cluster of frames whose states lie within the revisit
tolerances of each other (`jlaw_gtsam.data.revisits.find_state_revisits`);
its prototype is the mean latent of its member frames. `jlaw smooth
--landmarks` ties latents to the places their states fall in; the Table III
experiment trains its loop-proposal model on `loop_pairs`.
"""

from __future__ import annotations

import numpy as np

PLACE_RADIUS = 1.0  # in units of the revisit tolerances
LOOP_GAP = 4  # frames (20 raw steps at frameskip 5), as find_state_revisits' min_gap


def place_features(state) -> np.ndarray:
    s = np.atleast_2d(np.asarray(state, float))
    a = s[:, 4]
    r = 1.0 / (np.pi / 9)
    return np.c_[s[:, 0:4] / 20.0, r * np.cos(a), r * np.sin(a)]


def build_place_map(windows, min_members: int = 3, seed: int = 0) -> dict:
    """Leader clustering of train-window states with radius PLACE_RADIUS (in revisit tolerances).

    Frames are visited in a seeded random order; a frame joins the nearest place within the radius of
    its centre (the first member) or founds a new one. Places with fewer than ``min_members`` frames are
    dropped; a place's prototype is the mean train latent of its members.
    """
    seen = {}
    for w in windows:
        for t, r in enumerate(w.rows):
            seen[(w.episode, int(r))] = (w.state[t], w.targets[t])
    states = np.array([v[0] for v in seen.values()])
    lat = np.array([v[1] for v in seen.values()])
    f = place_features(states)
    centers, members = [], []
    for i in np.random.default_rng(seed).permutation(len(f)):
        if centers:
            d = np.linalg.norm(np.asarray(centers) - f[i], axis=1)
            k = int(d.argmin())
            if d[k] < PLACE_RADIUS:
                members[k].append(i)
                continue
        centers.append(f[i])
        members.append([i])
    keep = [k for k in range(len(centers)) if len(members[k]) >= min_members]
    D = lat.shape[1] if len(lat) else 0
    return {
        "centers": np.array([centers[k] for k in keep]).reshape(-1, f.shape[1]),
        "prototypes": np.array([lat[members[k]].mean(0) for k in keep]).reshape(-1, D),
    }


def state_places(place_map, state) -> list[tuple[int, int]]:
    if not len(place_map["centers"]):
        return []
    d = np.linalg.norm(place_features(state)[:, None] - place_map["centers"][None], axis=-1)
    k = d.argmin(1)
    return [(t, int(k[t])) for t in range(len(k)) if d[t, k[t]] < PLACE_RADIUS]


def learned_places(loop_model, place_map, latents) -> list[tuple[int, int]]:
    P = place_map["prototypes"]
    if not len(P):
        return []
    out = []
    for t, z in enumerate(np.asarray(latents, float)):
        p = loop_model.prob(np.repeat(z[None], len(P), 0), P)
        k = int(np.argmax(p))
        if p[k] >= loop_model.threshold:
            out.append((t, k))
    return out


# --------------------------------------------------------------------------- loop model data


def loop_pairs(windows, negatives: int = 6, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(zi, zj, label) from windows: state revisits as positives, random far-apart non-revisits as negatives."""
    rng = np.random.default_rng(seed)
    zi, zj, y = [], [], []
    for w in windows:
        pos = set(w.revisits)
        for i, j in pos:
            zi.append(w.targets[i]), zj.append(w.targets[j]), y.append(1)
        H = w.length
        for _ in range(negatives):
            i = int(rng.integers(0, H - LOOP_GAP))
            j = int(rng.integers(i + LOOP_GAP, H))
            if (i, j) not in pos:
                zi.append(w.targets[i]), zj.append(w.targets[j]), y.append(0)
    return np.array(zi), np.array(zj), np.array(y)


__all__ = [
    "PLACE_RADIUS",
    "LOOP_GAP",
    "place_features",
    "build_place_map",
    "state_places",
    "learned_places",
    "loop_pairs",
]
