"""Atomic file output: write to a temporary file beside the target, then rename.

The temporary file is created with mode ``0o666`` filtered by the user's umask (as ``open(path, "w")`` would
create the target), not ``tempfile.mkstemp``'s ``0o600``: ``os.replace`` keeps the temporary file's mode, so
the output ends up with the permissions the user expects.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import re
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


def write_error(exc: BaseException, target: str | os.PathLike) -> JlawError | None:
    """A one-line `JlawError` naming ``target`` (never the temporary file) for an IO failure while writing it:
    an `OSError` (disk full, file too large, read-only medium, permission), the `RuntimeError` / `OSError`
    h5py raises for a failed HDF5 write (its message carries ``errno = N``) or any error whose message carries
    ``(os error N)`` (safetensors' writer). None for anything else."""
    if isinstance(exc, JlawError) or not isinstance(exc, Exception):
        return None
    if isinstance(exc, OSError) and exc.errno is not None:
        return JlawError(f"cannot write {target}: {os.strerror(exc.errno)}")
    # h5py says "errno = 28", a Rust writer (safetensors) "(os error 28)"
    m = re.search(r"errno = (\d+)|\(os error (\d+)\)", str(exc))
    if m:
        return JlawError(f"cannot write {target}: {os.strerror(int(m.group(1) or m.group(2)))}")
    if isinstance(exc, (OSError, RuntimeError)):
        if isinstance(exc, OSError) or re.search(
            r"write failed|can't write|unable to (write|flush|close)", str(exc), re.I
        ):
            return JlawError(f"cannot write {target}: {str(exc).splitlines()[0][:200]}")
    return None


def _unlink_quietly(path: str | os.PathLike) -> None:
    try:
        os.unlink(path)
    except FileNotFoundError:
        pass
    except OSError:  # pragma: no cover - nothing better to do while another error propagates
        pass


def _temp_for(target: Path) -> str:
    if str(target.parent) and not target.parent.exists():
        raise JlawError(f"output directory {target.parent} does not exist")
    try:
        fd, tmp = create_temp_beside(target)
    except OSError as exc:
        raise write_error(exc, target) from None
    os.close(fd)
    return tmp


@contextmanager
def atomic_outputs(*paths: str | os.PathLike | None) -> Iterator[list[str | None]]:
    """Temporary paths beside each target (None stays None); on success they are renamed onto their targets in
    the order given (put the file whose presence means "finished" last), on any failure all are removed and
    nothing is renamed. IO failures become one `JlawError` naming the target, not the temporary file."""
    targets = [None if p is None else Path(p) for p in paths]
    tmps: list[str | None] = []
    try:
        for t in targets:
            tmps.append(None if t is None else _temp_for(t))
        try:
            yield tmps
        except BaseException as exc:
            err = write_error(exc, _which(exc, targets, tmps))
            if err is not None:
                raise err from None
            raise
        for t, tmp in zip(targets, tmps):
            if t is None:
                continue
            try:
                os.replace(tmp, t)
            except OSError as exc:
                raise write_error(exc, t) from None
    finally:
        for tmp in tmps:
            if tmp is not None and os.path.exists(tmp):
                _unlink_quietly(tmp)


def _which(exc: BaseException, targets: list, tmps: list) -> Path | str:
    """The target whose temporary file an error message names (else all targets)."""
    named = [t for t in targets if t is not None]
    if len(named) == 1:
        return named[0]
    text = f"{exc} {getattr(exc, 'filename', '') or ''}"
    for t, tmp in zip(targets, tmps):
        if t is not None and tmp is not None and os.path.basename(tmp) in text:
            return t
    return " and ".join(str(t) for t in named)


def write_outputs(items: list[tuple[str | os.PathLike | None, bytes | None]]) -> None:
    """Write several outputs made in memory, together: each ``(target, data)`` (None: not written) goes to a
    temporary file beside its target (fsync'd), and only when all are written are they renamed onto their
    targets, in the order given (put the file whose presence means "finished" last). A failure removes every
    temporary file, renames nothing and is one `JlawError` naming the target that failed."""
    items = [(Path(t), d) for t, d in items if t is not None]
    with atomic_outputs(*(t for t, _ in items)) as tmps:
        for (target, data), tmp in zip(items, tmps):
            try:
                with open(tmp, "wb") as fh:
                    fh.write(data)
                    fh.flush()
                    os.fsync(fh.fileno())
            except OSError as exc:
                raise write_error(exc, target) from None


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[str]:
    """Yield a temporary path in the target's directory; rename it onto ``path`` only on success (IO failures:
    one `JlawError` naming ``path``; the temporary file is removed)."""
    with atomic_outputs(path) as (tmp,):
        yield tmp


def write_hdf5_atomic(path: str | os.PathLike, fill, **file_kwargs) -> None:
    """Build an HDF5 file in memory (h5py's core driver, no backing store) with ``fill(f)``, then write its bytes
    atomically to ``path``: a full disk or any other IO failure is then one plain `OSError` of ordinary file
    IO (-> one `JlawError` naming ``path``), never a failure inside HDF5's own writer (h5py's tracebacks, a
    half-closed file, a crash at exit)."""
    import h5py

    with h5py.File(f"{Path(path).name}.in-memory", "w", driver="core", backing_store=False, **file_kwargs) as f:
        fill(f)
        f.flush()
        image = f.id.get_file_image()
    write_bytes_atomic(path, image)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())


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


# --------------------------------------------------------------------------- resume keys


def digest_files(files, root: str | os.PathLike | None = None) -> str:
    """sha256 (16 hex digits) over the names (relative to ``root``) and bytes of ``files``, in the order given:
    what a resume key holds for inputs whose content, not their path or modification time, decides a result."""
    h = hashlib.sha256()
    for f in files:
        f = Path(f)
        name = os.path.relpath(f, root) if root is not None else f.name
        h.update(name.encode() + b"\0")
        try:
            with open(f, "rb") as fh:
                for block in iter(lambda: fh.read(1 << 20), b""):
                    h.update(block)
        except OSError as exc:
            raise JlawError(f"cannot read {f}: {exc.strerror or exc}") from None
        h.update(b"\0")
    return h.hexdigest()[:16]


def package_version() -> str:
    """The running jlaw_gtsam's version (``jlaw_gtsam.__version__``, the source tree's own; a resume key holds it)."""
    import sys

    return str(getattr(sys.modules.get(__name__.split(".")[0]), "__version__", "unknown"))


# --------------------------------------------------------------------------- the output guard


def _real(p: str | os.PathLike) -> str:
    return os.path.realpath(os.fspath(p))


def _file_ids(paths) -> dict[tuple[int, int], str]:
    out = {}
    for p in paths:
        try:
            st = os.stat(p)
        except OSError:
            continue
        out[(st.st_dev, st.st_ino)] = str(p)
    return out


def check_outputs(
    outputs: dict[str, str | os.PathLike | None],
    *,
    input_files=(),
    input_dirs=(),
    force: bool | None = None,
    need_bytes: int = 0,
    work_dirs=(),
) -> None:
    """Refuse, before any work, every output a command would write that could lose data or fail at the end.

    ``outputs`` maps the option that names each output (``"-o"``, ``"--json"``, ...) to its path (None: not
    written). Refused: a path that resolves (symlinks, ``..``, hard links) to one of ``input_files`` or to a
    file of one of ``input_dirs`` (a sequence, a checkpoint), or lies inside one of ``input_dirs``; an existing
    directory; two outputs naming the same file; a missing or unwritable directory (probed by creating and
    removing a temporary file there, which also catches read-only media); less than ``need_bytes`` free space;
    with ``force=False``, an existing file; a path that is, or lies inside, one of ``work_dirs`` (the command's
    own working directories, such as ``OUT.h5.partial/``). ``force=None`` leaves existing files to the caller."""
    for opt, path in outputs.items():
        if path is not None and not os.fspath(path):
            raise JlawError(f"{opt} needs a file name, got an empty one")
    files = [Path(p) for p in input_files if p is not None]
    dirs = [Path(d) for d in input_dirs if d is not None]
    ids = _file_ids(files)
    for d in dirs:  # every file of the input tree (images in rgb/, depth/ too), for hard links to them
        for top, _, names in os.walk(d):
            ids.update(_file_ids(os.path.join(top, n) for n in names))
    real_files = {_real(p): p for p in files}
    real_dirs = [(_real(d), d) for d in dirs]
    seen: dict[str, str] = {}
    for opt, path in outputs.items():
        if path is None:
            continue
        path = Path(path)
        r = _real(path)
        what = f"{opt} {path}"
        if os.path.isdir(r):
            raise JlawError(f"{what} is a directory; give a file name")
        if r in real_files:
            raise JlawError(f"{what} is the input {real_files[r]}: inputs are never overwritten")
        for rd, d in real_dirs:
            if r == rd or r.startswith(rd.rstrip(os.sep) + os.sep):
                raise JlawError(f"{what} lies inside the input {d}: outputs are never written into an input")
        for wd in work_dirs:
            rw = _real(wd)
            if r == rw or r.startswith(rw.rstrip(os.sep) + os.sep):
                raise JlawError(f"{what} is the run's working directory {wd}; give another file name")
        if os.path.exists(r):
            st = os.stat(r)
            if (st.st_dev, st.st_ino) in ids:
                raise JlawError(
                    f"{what} is the input {ids[(st.st_dev, st.st_ino)]} (the same file): inputs are never overwritten"
                )
            if not os.path.isfile(r):
                raise JlawError(f"{what} exists and is not a regular file")
            if force is False:
                raise JlawError(f"{path} exists; pass --force to replace it")
        if r in seen:
            raise JlawError(f"{what} and {seen[r]} name the same file")
        seen[r] = what
        parent = os.path.dirname(r)
        if not os.path.isdir(parent):
            raise JlawError(f"output directory {os.path.dirname(os.path.abspath(path))} does not exist")
        check_writable_dir(parent, str(path), need_bytes)


def check_writable_dir(directory: str | os.PathLike, what: str, need_bytes: int = 0) -> None:
    """Refuse, before any work, a directory an output cannot be created in (probed by creating and removing a
    temporary file, which also catches read-only media) or with less than ``need_bytes`` free."""
    d = os.fspath(directory)
    try:
        fd, tmp = create_temp_beside(os.path.join(d, "probe"), suffix=".probe")
    except OSError as exc:
        raise JlawError(f"cannot write {what}: {os.strerror(exc.errno or 0)} ({d})") from None
    os.close(fd)
    _unlink_quietly(tmp)
    if need_bytes:
        free = shutil.disk_usage(d).free
        if free < need_bytes:
            raise JlawError(f"cannot write {what}: {size_text(free)} free in {d}, about {size_text(need_bytes)} needed")


def size_text(n: float) -> str:
    """A byte count for messages: ``812 B``, ``41.7 kB``, ``3.2 MiB``, ``1.5 GiB``."""
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("kB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{int(n)} B"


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
