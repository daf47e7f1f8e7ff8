"""Run one function over many windows of data in parallel: local processes, or a Ray cluster.

A factor graph holding learned factors cannot cross a process boundary
(``gtsam.CustomFactor`` cannot be pickled), so what travels is data: each
item is a plain description of one window (arrays, sizes, a checkpoint path),
and ``fn`` -- a picklable, top-level function -- builds and solves that
window's graph inside the worker::

    from jlaw_gtsam.core.parallel import map_windows
    results = map_windows(solve_window, windows)              # local cores
    results = map_windows(solve_window, windows, workers=1)   # serial, in this process
    results = map_windows(solve_window, windows, ray_address="auto")   # an existing Ray cluster
    results = map_windows(solve_window, windows, ray_address="local")  # a local Ray instance (2 CPUs)

Results come back in input order and equal those of the serial run (each
worker runs torch with one intra-op thread unless told otherwise, so the
arithmetic is the same as in a single-threaded serial run).
"""

from __future__ import annotations

import atexit
import os
import pickle
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from jlaw_gtsam.core.errors import JlawError

Progress = Callable[[int, int], None]

LOCAL_RAY_CPUS = 2


def available_cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


def _set_threads(torch_threads: int | None) -> None:
    if torch_threads is not None:
        import torch

        torch.set_num_threads(int(torch_threads))


def init_worker(torch_threads: int | None, sys_path: list[str]) -> None:
    for p in reversed(sys_path):  # so functions defined next to the caller's modules import in the worker
        if p not in sys.path:
            sys.path.insert(0, p)
    _set_threads(torch_threads)


def _ray_call(fn, item, torch_threads):
    _set_threads(torch_threads)
    return fn(item)


def _progress_fn(progress, total: int) -> Progress | None:
    if progress is None or progress is False:
        return None
    if progress is True:
        from jlaw_gtsam.core.progress import progress_bar

        bar = progress_bar(total=total, file=sys.stderr, unit="window", leave=True)

        def tick(done, _total):
            bar.update(done - bar.n)
            if done == _total:
                bar.close()

        return tick
    if not callable(progress):
        raise JlawError(f"progress must be a callable(done, total), True or None, got {type(progress).__name__}")
    return progress


def _check_picklable(fn) -> None:
    try:
        pickle.dumps(fn)
    except Exception as exc:  # noqa: BLE001 - lambdas, closures, bound methods of unpicklable objects
        raise JlawError(
            f"fn must be a picklable top-level function (defined at module level, not a lambda "
            f"or closure) to run in worker processes: {type(exc).__name__}: {exc}"
        ) from None


def _failed(index: int, exc: BaseException) -> JlawError:
    hint = ""
    if isinstance(exc, (pickle.PicklingError, TypeError)) and "pickle" in str(exc).lower():
        hint = (
            " (items must be picklable data: gtsam.CustomFactor and graphs holding learned factors cannot be "
            "pickled, so pass arrays or a checkpoint path and build the graph inside fn)"
        )
    return JlawError(f"window {index} failed: {type(exc).__name__}: {exc}{hint}")


def map_windows(
    fn: Callable[[Any], Any],
    items: Iterable[Any],
    workers: int | None = None,
    ray_address: str | None = None,
    progress: Progress | bool | None = None,
    torch_threads: int | None = 1,
) -> list:
    """``[fn(item) for item in items]``, run in parallel; results in input order.

    - ``workers=1`` (and no ``ray_address``): serial, in this process.
    - ``workers=None``: one process per available core (at most one per item),
      a ``ProcessPoolExecutor`` with the *spawn* start method (safe with torch
      and GTSAM, whose state a fork would share), kept for the next call with
      the same number of workers (`close_pool` stops it; so does exit).
    - ``ray_address``: run on Ray instead -- ``"local"`` starts a local instance
      with 2 CPUs, anything else (``"auto"``, ``"ray://host:10001"``) is passed
      to ``ray.init(address=...)``. A Ray instance started here is shut down
      at the end; one that was already running is left running.
    - ``progress``: ``progress(done, total)`` after every finished item, or
      ``True`` for a progress bar on stderr.
    - ``torch_threads``: torch intra-op threads in each worker (default 1, as
      the workers already share the cores; None leaves torch's default). The
      serial path leaves this process's setting alone.

    The first failing item raises `JlawError` naming its index; the remaining
    ones are cancelled.
    """
    items = list(items)
    total = len(items)
    tick = _progress_fn(progress, total)
    if not callable(fn):
        raise JlawError(f"fn must be callable, got {type(fn).__name__}")
    if workers is not None and (isinstance(workers, bool) or int(workers) < 1):
        raise JlawError(f"workers must be a positive integer or None, got {workers!r}")
    if total == 0:
        return []
    if ray_address is not None:
        return _map_ray(fn, items, ray_address, tick, torch_threads)
    n = available_cores() if workers is None else int(workers)
    n = min(n, total)
    if n == 1:
        out = []
        for i, item in enumerate(items):
            try:
                out.append(fn(item))
            except JlawError:
                raise
            except Exception as exc:  # noqa: BLE001
                raise _failed(i, exc) from exc
            if tick:
                tick(i + 1, total)
        return out
    _check_picklable(fn)
    results: list = [None] * total
    pool = _pool(n, torch_threads)
    futures = {}
    try:
        for i, item in enumerate(items):
            futures[pool.submit(fn, item)] = i
        pending, done_count = set(futures), 0
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in sorted(done, key=futures.__getitem__):
                i = futures[fut]
                exc = fut.exception()
                if exc is not None:
                    raise (exc if isinstance(exc, JlawError) else _failed(i, exc)) from exc
                results[i] = fut.result()
                done_count += 1
                if tick:
                    tick(done_count, total)
    except BaseException as exc:
        for fut in futures:
            fut.cancel()
        if not isinstance(exc, JlawError) or isinstance(exc.__cause__, BrokenProcessPool):
            close_pool()  # interrupted, or a worker died: the next call starts fresh workers
        raise
    return results


#: the worker pool kept between `map_windows` calls: (workers, torch threads, sys.path) -> executor. Spawned
#: workers import torch and GTSAM and load their models once (seconds each); an experiment that maps a dozen
#: grids over its windows would otherwise pay that per grid.
_POOL: dict[tuple, ProcessPoolExecutor] = {}


def _pool(n: int, torch_threads: int | None) -> ProcessPoolExecutor:
    import multiprocessing

    key = (n, torch_threads, tuple(sys.path))
    if key in _POOL:
        return _POOL[key]
    close_pool()
    pool = ProcessPoolExecutor(
        max_workers=n,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=init_worker,
        initargs=(torch_threads, list(sys.path)),
    )
    _POOL[key] = pool
    return pool


def close_pool() -> None:
    """Stop the kept workers (at exit, after an interrupt or a dead worker; harmless when there are none)."""
    while _POOL:
        _, pool = _POOL.popitem()
        pool.shutdown(wait=False, cancel_futures=True)


atexit.register(close_pool)


def _map_ray(fn, items: Sequence, address: str, tick, torch_threads) -> list:
    try:
        import ray
    except ImportError:
        raise JlawError("ray_address was given but ray is not installed (pip install 'ray[default]')") from None
    started = False
    if not ray.is_initialized():
        kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        try:
            if address == "local":
                ray.init(num_cpus=LOCAL_RAY_CPUS, **kwargs)
            else:
                ray.init(address=address, **kwargs)
        except Exception as exc:  # noqa: BLE001 - no cluster at that address, bad address, ...
            raise JlawError(f"could not connect to Ray at {address!r}: {type(exc).__name__}: {exc}") from None
        started = True
    try:
        remote = ray.remote(num_cpus=1)(_ray_call)
        fn_ref = ray.put(fn)
        refs = [remote.remote(fn_ref, item, torch_threads) for item in items]
        index = {ref: i for i, ref in enumerate(refs)}
        results: list = [None] * len(items)
        pending, done_count = list(refs), 0
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                i = index[ref]
                try:
                    results[i] = ray.get(ref)
                except Exception as exc:  # noqa: BLE001 - ray wraps the worker's exception
                    for p in pending:
                        ray.cancel(p)
                    cause = getattr(exc, "cause", None) or exc
                    if isinstance(cause, JlawError):
                        raise JlawError(f"window {i} failed: {cause}") from None
                    raise _failed(i, cause) from None
                done_count += 1
                if tick:
                    tick(done_count, len(items))
        return results
    finally:
        if started:
            ray.shutdown()
