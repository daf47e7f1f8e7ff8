"""Supervised fitting of small networks (full-batch Adam), with optional progress."""

from __future__ import annotations

from collections.abc import Callable

import torch


def fit(
    model: torch.nn.Module,
    inputs: tuple[torch.Tensor, ...],
    target: torch.Tensor,
    steps: int = 500,
    lr: float = 1e-2,
    weight_decay: float = 0.0,
    progress: Callable[[int, float], None] | None = None,
) -> float:
    """Minimise MSE(model(*inputs), target); returns the final loss. Leaves the model in eval mode."""
    model.train()
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, steps))
    loss = torch.tensor(float("nan"))
    for step in range(int(steps)):
        opt.zero_grad()
        loss = torch.mean((model(*inputs) - target) ** 2)
        loss.backward()
        opt.step()
        sched.step()
        if progress is not None:
            progress(step + 1, float(loss.detach()))
    model.eval()
    with torch.no_grad():
        return float(torch.mean((model(*inputs) - target) ** 2))
