"""Running independent tasks in parallel: in this process, a local process pool, or a Ray cluster.

Dataset builds and benchmark sweeps are lists of independent tasks whose results are recorded as
they arrive (so an interrupted run keeps everything finished so far). ``executor="ray"`` connects
to ``$RAY_ADDRESS`` when set and otherwise starts a local Ray instance.

The local pool's workers start from a fresh interpreter (the ``forkserver`` method), not as forks
of this process: a fork of a process whose OpenMP runtime has threads (torch after any
multi-threaded operation, GNU libgomp) hangs at its first parallel region, and LLVM's (Dr.Jit's)
and MuJoCo's renderer threads are no safer to fork.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

EXECUTORS = ("local", "ray")


def _pool_context() -> multiprocessing.context.BaseContext:
    """Fresh worker interpreters: ``forkserver`` where the platform has it, else ``spawn``."""
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return multiprocessing.get_context(method)


def run_tasks(
    fn: Callable[..., Any],
    tasks: Sequence[tuple[Any, ...]],
    *,
    executor: str = "local",
    workers: int = 1,
    initializer: Callable[[], None] | None = None,
) -> Iterator[Any]:
    """Yield ``fn(*task)`` for every task, in completion order.

    Args:
        fn: A module-level function (workers import it by name, so it may not be defined in
            a block under ``if __name__ == "__main__"``).
        tasks: Its argument tuples.
        executor: ``"local"`` (this process when ``workers`` is 1, else a process pool) or ``"ray"``.
        workers: Processes of the local pool.
        initializer: A module-level function run once in each local worker process before its
            first task.

    Raises:
        ValueError: an unknown executor or fewer than one worker.
    """
    if executor not in EXECUTORS:
        raise ValueError(f"executor must be one of {EXECUTORS}, got {executor!r}")
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if not tasks:
        return
    if executor == "ray":
        import ray

        if not ray.is_initialized():
            ray.init(address=os.environ.get("RAY_ADDRESS") or None, include_dashboard=False, log_to_driver=False)
        remote = ray.remote(fn)
        refs = [remote.remote(*t) for t in tasks]
        while refs:
            ready, refs = ray.wait(refs, num_returns=1)
            yield ray.get(ready[0])
    elif workers == 1:
        if initializer is not None:
            initializer()
        for t in tasks:
            yield fn(*t)
    else:
        with ProcessPoolExecutor(max_workers=workers, mp_context=_pool_context(), initializer=initializer) as pool:
            futures = [pool.submit(fn, *t) for t in tasks]
            for fut in as_completed(futures):
                yield fut.result()
