"""Atomic file output: write to a temporary file beside the target, then rename.

The temporary file is created with mode ``0o666`` filtered by the user's umask (as ``open(path, "w")`` would
create the target), not ``tempfile.mkstemp``'s ``0o600``: ``os.replace`` keeps the temporary file's mode, so
the output ends up with the permissions the user expects.
"""

from __future__ import annotations

import json
import math
import os
import secrets
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from jlaw_gtsam.core.errors import JlawError


def create_temp_beside(path: str | os.PathLike, suffix: str = ".tmp") -> tuple[int, str]:
    """Create a new, empty hidden file ``.NAME.XXXXXXXX.tmp`` in ``path``'s directory; returns (fd, path).

    Created with ``O_EXCL`` and mode ``0o666``, so the kernel applies the umask (thread-safe, unlike reading
    the umask with ``os.umask``)."""
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    for _ in range(100):
        tmp = directory / f".{target.name}.{secrets.token_hex(4)}{suffix}"
        try:
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
        except FileExistsError:
            continue
        return fd, str(tmp)
    raise JlawError(f"cannot create a temporary file beside {target}")  # pragma: no cover


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path in the target's directory; rename it onto ``path`` only on success."""
    target = Path(path)
    if target.parent and not target.parent.exists():
        raise JlawError(f"output directory {target.parent} does not exist")
    fd, tmp = create_temp_beside(target)
    os.close(fd)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _clean(obj):
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if hasattr(obj, "tolist"):
        return _clean(obj.tolist())
    return obj


def write_json_atomic(path, payload) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "w") as fh:
            json.dump(_clean(payload), fh, indent=2)
