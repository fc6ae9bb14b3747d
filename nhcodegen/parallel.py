"""Independent pieces of offline work (data chains, training seeds) on local processes."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable, Sequence


def map_with_progress(fn: Callable[[Any], Any], jobs: Sequence[Any], *, workers: int, initializer: Callable[..., None],
                      initargs: tuple = (), on_message: Callable[[Any], None] | None = None) -> list[Any]:
    """``[fn(job) for job in jobs]`` in spawned worker processes (CasADi and torch are not
    fork-safe). The initializer gets ``initargs`` plus a queue (None without ``on_message``)
    on which workers report progress; the parent passes every message to ``on_message``."""
    ctx = mp.get_context("spawn")
    with contextlib.ExitStack() as stack:
        queue = stack.enter_context(ctx.Manager()).Queue() if on_message else None
        pool = stack.enter_context(ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=initializer,
                                                       initargs=(*initargs, queue)))
        futures = [pool.submit(fn, job) for job in jobs]
        while True:
            done = all(f.done() for f in futures)
            while queue is not None and not queue.empty():
                on_message(queue.get())
            if done:
                break
            time.sleep(0.1)
        return [f.result() for f in futures]
