"""Independent pieces of offline work, on local processes or on a Dask cluster: one protocol.

Every parallel command (``datagen``'s chains, ``train``'s seeds, ``robustness``'s starts,
``reproduce``'s tasks) hands a :class:`Runner` a top-level function and a list of plain-data
jobs; ``runner.map(fn, jobs, initializer=..., initargs=...)`` returns ``[fn(job) for job in
jobs]``. The state the jobs share (a data set, a controller, a problem) is made once per
worker process by ``initializer(*initargs, queue)``; a job reports progress with
``queue.put(message)`` (``queue`` is None when the caller asked for none) and the parent
passes every message to ``on_message``. ``on_done(i, result)`` sees each result as it
arrives, so that a caller can store finished work before the rest is done.

:class:`LocalRunner` (``--workers N``): spawned processes (CasADi and torch are not
fork-safe) that die with their parent: they ignore SIGINT (the parent decides), ask the
kernel to kill them when the parent dies (Linux ``PR_SET_PDEATHSIG``, so even a SIGKILLed
parent leaves no orphan), and an interrupted parent terminates them at once instead of
waiting for the running jobs. With one worker (or one job) the jobs run in this process.

:class:`DaskRunner` (``--scheduler ADDRESS``): the same functions on a Dask distributed
cluster, whose workers must see the paths the jobs name. A worker process runs one job at a
time (Debian's MUMPS is not thread-safe) and calls the initializer before its first job of a
map; progress messages travel as Dask events.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import multiprocessing as mp
import os
import re
import signal
import sys
import threading
import time
import uuid
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from queue import Empty
from typing import Any, Callable, Iterator, Protocol, Sequence

from .errors import NhError

_PR_SET_PDEATHSIG = 1
POLL = 0.1  # seconds between looks at the progress queue while jobs run


class Runner(Protocol):
    workers: int  # how many jobs run at once
    description: str  # where they run, for reports

    def map(self, fn: Callable[[Any], Any], jobs: Sequence[Any], *, initializer: Callable[..., None] | None = None,
            initargs: tuple = (), on_message: Callable[[Any], None] | None = None,
            on_done: Callable[[int, Any], None] | None = None) -> list[Any]: ...

    def close(self) -> None: ...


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


class _Direct:
    """The queue of jobs run in this process: a message goes straight to ``on_message``."""

    def __init__(self, on_message: Callable[[Any], None]):
        self.put = on_message


class LocalRunner:
    """Jobs on spawned local processes that die with this one (see the module docstring)."""

    def __init__(self, workers: int | None = None):
        if workers is not None and workers < 1:
            raise NhError(f"workers {workers}: must be at least 1", args_named=("workers",))
        self.workers = workers or os.cpu_count() or 1
        self.description = f"local processes ({self.workers} workers)"

    def map(self, fn, jobs, *, initializer=None, initargs=(), on_message=None, on_done=None) -> list[Any]:
        jobs = list(jobs)
        initializer = initializer or _no_init
        results: list[Any] = [None] * len(jobs)
        if min(self.workers, len(jobs)) <= 1:  # no process to spawn for one job at a time
            initializer(*initargs, _Direct(on_message) if on_message else None)
            for i, job in enumerate(jobs):
                results[i] = fn(job)
                if on_done:
                    on_done(i, results[i])
            return results
        # a plain queue handed to each worker at spawn: no manager process that could outlive us
        queue = mp.get_context("spawn").Queue() if on_message else None
        pool = spawn_pool(min(self.workers, len(jobs)), initializer, (*initargs, queue))
        try:
            futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
            pending = set(futures)
            while pending:
                done, pending = wait(pending, timeout=POLL, return_when=FIRST_COMPLETED)
                if queue is not None:
                    _drain(queue, on_message)
                for future in done:
                    i = futures[future]
                    results[i] = future.result()
                    if on_done:
                        on_done(i, results[i])
            if queue is not None:
                _drain(queue, on_message, timeout=0.2)  # the last messages may still be in flight
        except BrokenProcessPool:
            terminate(pool)
            raise NhError("a worker process died (out of memory or killed); rerun with fewer workers or smaller sizes",
                          args_named=("workers",)) from None
        except MemoryError:
            terminate(pool)
            raise NhError("a worker process ran out of memory; rerun with fewer workers or smaller sizes",
                          args_named=("workers",)) from None
        except BaseException:
            terminate(pool)  # an interrupt waits neither for the queue nor for the running jobs
            raise
        pool.shutdown(wait=True)
        return results

    def close(self) -> None:
        pass

    def __enter__(self) -> "LocalRunner":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


SCHEDULER_ADDRESS = re.compile(r"^((tcp|tls|ucx|ws|wss)://)?(\[[0-9a-fA-F:]+\]|[A-Za-z0-9._-]+):[0-9]{1,5}$")


def check_scheduler_address(address: str) -> None:
    """A Dask scheduler address (tcp://host:port), checked before any connection or output."""
    if not SCHEDULER_ADDRESS.match(address):
        raise NhError(f"scheduler {address!r}: not a scheduler address; give tcp://HOST:PORT (dask scheduler prints it)",
                      args_named=("scheduler",))


# worker side of a Dask map: the initialised state of this process and the lock that makes
# its threads take one job at a time
_DASK_LOCK = threading.Lock()
_DASK_STATE: dict[str, Any] = {"token": None}


class _EventQueue:
    """A job's progress queue on a Dask worker: each message is an event of the map's topic."""

    def __init__(self, topic: str):
        self.topic = topic

    def put(self, message: Any) -> None:
        from distributed import get_worker

        get_worker().log_event(self.topic, message)


def _dask_job(token: str, init: tuple, topic: str | None, fn: Callable[[Any], Any], job: Any) -> Any:
    initializer, initargs = init
    with _DASK_LOCK:
        if _DASK_STATE["token"] != token:  # this process's first job of this map
            _DASK_STATE["token"] = None
            initializer(*initargs, _EventQueue(topic) if topic else None)
            _DASK_STATE["token"] = token
        return fn(job)


class DaskRunner:
    """The same jobs on a Dask distributed cluster (see the module docstring)."""

    def __init__(self, address: str):
        check_scheduler_address(address)
        try:
            from distributed import Client
        except ImportError:
            raise NhError("scheduler: a Dask cluster needs Dask: pip install 'nhcodegen[cluster]' (pinned in requirements.lock)",
                          args_named=("scheduler",)) from None
        try:
            self.client = Client(address, timeout=30)
        except (OSError, TimeoutError) as exc:
            raise NhError(f"scheduler {address}: cannot connect ({exc})", args_named=("scheduler",)) from None
        self.workers = max(1, len(self.client.scheduler_info().get("workers", {})))
        self.description = f"Dask cluster at {address} ({self.workers} workers)"

    def map(self, fn, jobs, *, initializer=None, initargs=(), on_message=None, on_done=None) -> list[Any]:
        from distributed import KilledWorker

        jobs = list(jobs)
        results: list[Any] = [None] * len(jobs)
        if not jobs:
            return results
        token = uuid.uuid4().hex
        topic = f"nhcodegen-progress-{token}" if on_message else None
        messages: collections.deque = collections.deque()
        if topic:  # the handler runs on the client's thread; messages are passed on from this one
            self.client.subscribe_topic(topic, lambda event: messages.append(event[1]))
        [init] = self.client.scatter([(initializer or _no_init, tuple(initargs))], hash=False)
        futures = [self.client.submit(_dask_job, token, init, topic, fn, job, pure=False) for job in jobs]
        index = {f.key: i for i, f in enumerate(futures)}

        def drain() -> None:
            while messages:
                on_message(messages.popleft())

        pending = list(futures)
        try:
            while pending:
                finished = [f for f in pending if f.done()]
                if not finished:
                    time.sleep(POLL)
                pending = [f for f in pending if f not in finished]
                if topic:
                    drain()
                for future in finished:
                    i = index[future.key]
                    results[i] = future.result()
                    if on_done:
                        on_done(i, results[i])
            if topic:
                time.sleep(0.2)  # the last events may still be in flight
                drain()
        except KilledWorker as exc:
            self.client.cancel(futures)
            raise NhError(f"scheduler: a Dask worker died running a job ({exc}); give the workers more memory or "
                          "use smaller sizes", args_named=("scheduler",)) from None
        except BaseException:
            self.client.cancel(futures)
            raise
        finally:
            if topic:
                with contextlib.suppress(Exception):
                    self.client.unsubscribe_topic(topic)
        return results

    def close(self) -> None:
        self.client.close()

    def __enter__(self) -> "DaskRunner":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def open_runner(workers: int | None = None, scheduler: str | None = None) -> LocalRunner | DaskRunner:
    """The runner of ``--scheduler ADDRESS`` if given, else of ``--workers N`` (default: all cores)."""
    return DaskRunner(scheduler) if scheduler else LocalRunner(workers)


@contextlib.contextmanager
def progress_bar(enabled: bool, total: int, desc: str, unit: str, **options: Any) -> Iterator[Any]:
    """A tqdm bar (None when ``enabled`` is false), closed however the block ends."""
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, **options)
    try:
        yield bar
    finally:
        bar.close()


def map_with_progress(fn: Callable[[Any], Any], jobs: Sequence[Any], *, workers: int | None = None,
                      scheduler: str | None = None, initializer: Callable[..., None] | None = None,
                      initargs: tuple = (), on_message: Callable[[Any], None] | None = None) -> list[Any]:
    """``[fn(job) for job in jobs]`` on a runner opened for this call (see :class:`Runner`)."""
    with open_runner(workers, scheduler) as runner:
        return runner.map(fn, jobs, initializer=initializer, initargs=initargs, on_message=on_message)
