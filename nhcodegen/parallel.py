"""Independent pieces of offline work (data chains, training seeds) on local processes.

Workers die with their parent: they ignore SIGINT (the parent decides), ask the kernel to
kill them when the parent dies (Linux ``PR_SET_PDEATHSIG``, so even a SIGKILLed parent
leaves no orphan), and an interrupted parent terminates them at once instead of waiting
for the running jobs.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import time
from queue import Empty
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, Callable, Sequence

from .errors import NhError

_PR_SET_PDEATHSIG = 1


def _worker_start(parent: int, initializer: Callable[..., None], *initargs: Any) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
    if os.getppid() != parent:  # the parent died before the request above
        os._exit(1)
    initializer(*initargs)


def _no_init(*args: Any) -> None:
    pass


def spawn_pool(workers: int, initializer: Callable[..., None] = _no_init, initargs: tuple = ()) -> ProcessPoolExecutor:
    """A pool of spawned workers that die with this process (see the module docstring)."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn"), initializer=_worker_start,
                               initargs=(os.getpid(), initializer, *initargs))


def terminate(pool: ProcessPoolExecutor) -> None:
    """Stop every worker now (the pool's own shutdown would wait for the running jobs)."""
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for p in processes:
        with contextlib.suppress(Exception):
            p.terminate()
    for p in processes:
        with contextlib.suppress(Exception):
            p.join(1.0)
    pool.shutdown(wait=False, cancel_futures=True)


def _drain(queue, on_message, timeout: float = 0.0) -> None:
    while True:
        try:
            message = queue.get(timeout=timeout) if timeout else queue.get_nowait()
        except Empty:
            return
        on_message(message)


def map_with_progress(fn: Callable[[Any], Any], jobs: Sequence[Any], *, workers: int, initializer: Callable[..., None],
                      initargs: tuple = (), on_message: Callable[[Any], None] | None = None) -> list[Any]:
    """``[fn(job) for job in jobs]`` in spawned worker processes (CasADi and torch are not
    fork-safe). The initializer gets ``initargs`` plus a queue (None without ``on_message``)
    on which workers report progress; the parent passes every message to ``on_message``."""
    ctx = mp.get_context("spawn")
    # a plain queue handed to each worker at spawn: no manager process that could outlive us
    queue = ctx.Queue() if on_message else None
    pool = spawn_pool(workers, initializer, (*initargs, queue))
    try:
        futures = [pool.submit(fn, job) for job in jobs]
        while not all(f.done() for f in futures):
            if queue is not None:
                _drain(queue, on_message)
            time.sleep(0.1)
        results = [f.result() for f in futures]
        if queue is not None:
            _drain(queue, on_message, timeout=0.2)  # the last messages may still be in flight
    except BrokenProcessPool:
        terminate(pool)
        raise NhError("a worker process died (out of memory or killed); rerun with fewer --workers or smaller sizes") from None
    except MemoryError:
        terminate(pool)
        raise NhError("a worker process ran out of memory; rerun with fewer --workers or smaller sizes") from None
    except BaseException:
        terminate(pool)
        raise
    pool.shutdown(wait=True)
    return results
