"""Atomic file output: write to a temporary file beside the target, then rename.

The temporary file is created with mode ``0o666`` filtered by the user's umask (as ``open(path, "w")`` would
create the target), not ``tempfile.mkstemp``'s ``0o600``: ``os.replace`` keeps the temporary file's mode, so
the output ends up with the permissions the user expects.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import secrets
import shutil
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


# --------------------------------------------------------------------------- resumable output


class Sidecar:
    """``OUT.partial/``: the finished pieces of a run that writes ``OUT``, held by one process at a time.

    ``acquire()`` creates the directory if needed and takes an exclusive ``fcntl.flock`` on its ``lock``
    file, which names the holder's pid; a second run on the same output is refused with
    ``another COMMAND is writing OUT (pid N)``. The kernel drops the lock of a killed process, so a run
    killed with SIGKILL can be resumed. ``release()`` lets the lock go; a run that created the directory
    and finished no piece removes it (``remove_if_empty``), so an early failure leaves nothing behind.
    ``manifest()`` reads ``options.json`` (a JSON object), refusing a missing or corrupt one by name.
    """

    LOCK = "lock"
    MANIFEST = "options.json"

    def __init__(self, output: str | os.PathLike, command: str):
        self.output = Path(output)
        self.path = self.output.with_name(self.output.name + ".partial")
        self.command = command
        self.created = False
        self._fd: int | None = None

    def acquire(self) -> Sidecar:
        lock = self.path / self.LOCK
        for _ in range(20):
            try:
                self.path.mkdir()
                self.created = True
            except FileExistsError:
                if not self.path.is_dir():
                    raise JlawError(f"{self.path} exists and is not a directory; remove it") from None
            try:
                fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
            except FileNotFoundError:  # the directory was removed by the run that held it: start again
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
                os.close(fd)
                raise JlawError(
                    f"another {self.command} is writing {self.output} (pid {holder}); wait for it to finish"
                ) from None
            try:  # the run that held the lock may have finished and removed it between our open and flock
                same = os.fstat(fd).st_ino == os.stat(lock).st_ino
            except FileNotFoundError:
                same = False
            if same:
                os.ftruncate(fd, 0)
                os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
                self._fd = fd
                return self
            os.close(fd)
        raise JlawError(f"cannot lock {lock}")  # pragma: no cover

    def pieces(self, pattern: str) -> list[Path]:
        return sorted(self.path.glob(pattern))

    def manifest(self) -> dict | None:
        """The manifest's JSON object; None when there is none yet (a sidecar holding only its lock)."""
        p = self.path / self.MANIFEST
        if not p.exists():
            if any(q.name != self.LOCK for q in self.path.iterdir()):
                raise JlawError(f"{p} is missing; remove {self.path} to restart")
            return None
        try:
            obj = json.loads(p.read_text())
        except (OSError, ValueError) as exc:
            raise JlawError(f"{p} is corrupt ({type(exc).__name__}); remove {self.path} to restart") from None
        if not isinstance(obj, dict):
            raise JlawError(f"{p} is corrupt (not a JSON object); remove {self.path} to restart")
        return obj

    def write_manifest(self, payload: dict) -> None:
        write_json_atomic(self.path / self.MANIFEST, payload)

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)

    def release(self, remove_if_empty: str | None = None) -> None:
        """Let the lock go; with ``remove_if_empty`` (a glob of the pieces), remove a directory this run created
        when it holds no such piece."""
        if self._fd is None:
            return
        try:
            if remove_if_empty is not None and self.created and self.path.is_dir() and not self.pieces(remove_if_empty):
                self.remove()
        finally:
            os.close(self._fd)
            self._fd = None
