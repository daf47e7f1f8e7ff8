"""What several commands share: the run-wide settings options and a stderr logger."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from jlaw_gtsam.core.settings import Settings

import sys


def add_settings_arguments(p, scenes: bool = False, workers_default: str = "1") -> None:
    """--cache-dir and --workers (and --scenes) options, resolved by `settings_from`."""
    p.add_argument(
        "--cache-dir",
        metavar="DIR",
        help="where recordings and models made once are kept (default $JLAW_CACHE or ~/.cache/jlaw_gtsam)",
    )
    p.add_argument(
        "--workers",
        type=int,
        metavar="N",
        help=f"worker processes for window-parallel work (default $JLAW_WORKERS or {workers_default}; "
        "0 = one per core)",
    )
    if scenes:
        p.add_argument(
            "--scenes",
            metavar="DIR",
            help="a scene set made by `jlaw scenes generate` (default $JLAW_WILDGS_SCENES, else one "
            "generated once under the cache)",
        )


def settings_from(args, **defaults) -> Settings:
    """The run's `Settings`: these flags, then the environment, then the command's ``defaults``, then the
    package's."""
    from jlaw_gtsam.core.errors import JlawError
    from jlaw_gtsam.core.settings import Settings

    workers = getattr(args, "workers", None)
    if workers is not None and workers < 0:
        raise JlawError(f"--workers must be >= 0, got {workers}")
    return Settings.resolve(
        defaults=defaults,
        cache_dir=getattr(args, "cache_dir", None),
        workers=workers,
        scene_dir=getattr(args, "scenes", None),
    )


def logger(quiet: bool) -> Callable[[str], None]:
    """A ``say(msg)`` that prints to stderr unless ``quiet``."""

    def say(msg: str) -> None:
        if not quiet:
            print(msg, file=sys.stderr, flush=True)

    return say
