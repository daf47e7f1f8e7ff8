"""Run-wide settings (cache and scene directories, worker processes), resolved once at the entry point.

The command line resolves them in this order: its flags, then the
environment (``JLAW_CACHE``, ``JLAW_WILDGS_CACHE``, ``JLAW_WILDGS_SCENES``,
``JLAW_WORKERS``), then the defaults below, and passes one `Settings` down.
Nothing below the entry points reads the environment.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError
from jlaw_gtsam.core.parallel import available_cores

ENV = {
    "cache_dir": "JLAW_CACHE",
    "wildgs_cache_dir": "JLAW_WILDGS_CACHE",
    "scene_dir": "JLAW_WILDGS_SCENES",
    "workers": "JLAW_WORKERS",
}


def default_cache_dir() -> Path:
    return Path.home() / ".cache" / "jlaw_gtsam"


@dataclass(frozen=True)
class Settings:
    """``cache_dir``: recordings and models made once; ``wildgs_cache_dir``: the SE(3) experiments' models,
    scenes and per-window results (default ``cache_dir / "wildgs"``); ``scene_dir``: a scene set to use instead
    of generating one; ``workers``: processes for window-parallel work (1 = in this process)."""

    cache_dir: Path = default_cache_dir()
    wildgs_cache_dir: Path | None = None
    scene_dir: Path | None = None
    workers: int = 1

    def __post_init__(self):
        object.__setattr__(self, "cache_dir", Path(self.cache_dir).expanduser())
        for name in ("wildgs_cache_dir", "scene_dir"):
            v = getattr(self, name)
            if v is not None:
                object.__setattr__(self, name, Path(v).expanduser())
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise JlawError(f"workers must be an integer >= 1, got {self.workers!r}")

    @property
    def wildgs_cache(self) -> Path:
        return self.wildgs_cache_dir if self.wildgs_cache_dir is not None else self.cache_dir / "wildgs"

    def with_(self, **changes) -> Settings:
        """A copy with the given fields changed (None values are ignored)."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None})

    @classmethod
    def resolve(
        cls, environ: Mapping[str, str] | None = None, defaults: Mapping[str, object] | None = None, **flags
    ) -> Settings:
        """Flags (None = not given), then the environment, then ``defaults`` (a command's own, e.g. the demo's
        ``workers=0``: every core), then the class defaults."""
        env = os.environ if environ is None else environ
        values: dict = {}
        for name, var in ENV.items():
            if flags.get(name) is not None:
                values[name] = flags[name]
            elif env.get(var):
                values[name] = env[var]
            elif defaults and defaults.get(name) is not None:
                values[name] = defaults[name]
        if "workers" in values:
            try:
                values["workers"] = int(values["workers"])
            except (TypeError, ValueError):
                raise JlawError(
                    f"workers ({ENV['workers']} or --workers) must be an integer, got {values['workers']!r}"
                ) from None
            if values["workers"] == 0:
                values["workers"] = available_cores()
        return cls(**values)


__all__ = ["Settings", "ENV", "default_cache_dir"]
