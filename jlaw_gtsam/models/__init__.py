"""Networks and checkpoints. The names below load on first use (PEP 562), so importing the package is cheap."""

from __future__ import annotations

import importlib
from typing import Any

_PUBLIC = {
    "load_world_model": "jlaw_gtsam.models.checkpoint",
    "load_checkpoint": "jlaw_gtsam.models.checkpoint",
    "save_checkpoint": "jlaw_gtsam.models.checkpoint",
    "Checkpoint": "jlaw_gtsam.models.checkpoint",
    "WorldModel": "jlaw_gtsam.models.world_model",
    "build_world_model": "jlaw_gtsam.models.world_model",
    "KeypointEncoder": "jlaw_gtsam.models.encoder",
    "ResMLPPredictor": "jlaw_gtsam.models.predictor",
    "EnsemblePredictor": "jlaw_gtsam.models.predictor",
    "SubstepPredictor": "jlaw_gtsam.models.predictor",
}

__all__ = sorted(_PUBLIC)


def __getattr__(name: str) -> Any:
    module = _PUBLIC.get(name)
    if module is None:
        raise AttributeError(f"module 'jlaw_gtsam.models' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_PUBLIC))
