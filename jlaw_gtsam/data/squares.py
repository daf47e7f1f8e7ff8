"""A tiny synthetic video for tests and examples: one square moved by its action over a plain background."""

from __future__ import annotations

import numpy as np


def moving_squares(
    n_episodes: int = 16, length: int = 32, size: int = 64, square: int = 12, max_step: float = 4.0, seed: int = 0
) -> dict[str, np.ndarray]:
    """Episodes of a coloured square on a per-episode background, moved each step by its action.

    Returns ``pixels`` (N, size, size, 3) uint8, ``action`` (N, 2) float32
    (the displacement in pixels from frame t to t + 1, clipped at the walls;
    the last action of an episode is drawn but never executed), ``proprio``
    (N, 2) the square's top-left corner, and ``ep_len`` (E,).
    """
    rng = np.random.default_rng(seed)
    N = n_episodes * length
    pixels = np.empty((N, size, size, 3), dtype=np.uint8)
    action = np.empty((N, 2), dtype=np.float32)
    proprio = np.empty((N, 2), dtype=np.float32)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    hi = float(size - square)
    i = 0
    for _ in range(n_episodes):
        bg = rng.uniform(0, 90, size=3)
        fg = rng.uniform(150, 255, size=3)
        pos = rng.uniform(0, hi, size=2)
        for t in range(length):
            # anti-aliased square: coverage of each pixel by [pos, pos + square)
            cy = np.clip(np.minimum(yy + 1, pos[0] + square) - np.maximum(yy, pos[0]), 0, 1)
            cx = np.clip(np.minimum(xx + 1, pos[1] + square) - np.maximum(xx, pos[1]), 0, 1)
            cov = (cy * cx)[..., None]
            pixels[i] = np.clip(bg * (1 - cov) + fg * cov, 0, 255).astype(np.uint8)
            proprio[i] = pos
            new = np.clip(pos + rng.uniform(-max_step, max_step, size=2), 0, hi)
            action[i] = new - pos
            pos = new
            i += 1
    return {
        "pixels": pixels,
        "action": action,
        "proprio": proprio,
        "ep_len": np.full(n_episodes, length, dtype=np.int64),
    }


__all__ = ["moving_squares"]
