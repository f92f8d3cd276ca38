"""Where many training runs go: Ray when it is installed, else the standard library's process pool.

The one executor behind ``planner sweep``, ``planner compare`` and ``planner improve``: runs are
independent (each is seeded and single-threaded), so any backend gives the same figures; it
only decides where they run and how Ctrl-C and a dead parent stop them.
"""

from __future__ import annotations

import importlib.util
import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any

BACKENDS = ("auto", "ray", "pool")


def ray_available() -> bool:
    return importlib.util.find_spec("ray") is not None


def execute(
    fn: Callable[[Any], dict[str, Any]],
    tasks: Sequence[Any],
    jobs: int = 2,
    backend: str = "auto",
    ray_address: str | None = None,
    progress: bool = True,
    desc: str = "runs",
    episodes: Callable[[Any], tuple[int, int]] | None = None,
) -> list[dict[str, Any]]:
    """``[fn(t) for t in tasks]`` on Ray or a process pool, in the order of ``tasks``.

    ``backend``: "ray", "pool", or "auto" (Ray if installed, else the pool; a ``ray_address``
    asks for Ray). ``fn`` must be a module-level function (both executors pickle it).
    ``episodes(task)``: (episodes done, episodes in all) of a training task, read from what it
    writes as it goes: the bar then counts the episodes of every run together, with an ETA,
    instead of sitting at 0 of 2 runs for half an hour.
    """
    from tqdm import tqdm

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend == "auto":
        backend = "ray" if (ray_address or ray_available()) else "pool"
    if backend == "ray" and not ray_available():
        raise ValueError("Ray is not installed: pip install '.[ray]' (or --backend pool)")
    results: list[dict[str, Any] | None] = [None] * len(tasks)
    if episodes is None:
        bar = tqdm(total=len(tasks), desc=f"{desc} ({backend})", disable=not progress)
    else:
        total = sum(episodes(t)[1] for t in tasks)
        bar = tqdm(total=total, desc=f"{len(tasks)} {desc} ({backend})", unit="ep", disable=not progress)

    def tick(finished: int = 0) -> None:
        """A run finished (counted by runs), or the episodes so far (counted by episodes)."""
        if episodes is None:
            bar.update(finished)
        else:
            done = sum(min(*episodes(t)) if results[k] is None else episodes(t)[1] for k, t in enumerate(tasks))
            bar.update(done - bar.n)

    if backend == "ray":
        import ray

        started = not ray.is_initialized()
        if started:
            kw: dict[str, Any] = {"address": ray_address} if ray_address else {"num_cpus": max(1, jobs)}
            ray.init(include_dashboard=False, log_to_driver=False, configure_logging=False, **kw)
        remote = ray.remote(num_cpus=1)(fn)
        index = {remote.remote(t): k for k, t in enumerate(tasks)}
        pending = list(index)
        try:
            while pending:
                # a bounded wait: Ctrl-C reaches Python between two waits, not after the last run
                done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                for ref in done:
                    results[index[ref]] = ray.get(ref)
                tick(len(done))
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        finally:
            bar.close()
            if started:
                ray.shutdown()
    else:
        jobs = max(1, min(jobs, len(tasks), os.cpu_count() or 1))
        # forkserver: a worker starts from a clean interpreter, not a fork of this one (whose Ray,
        # numba or zenoh threads a fork would copy half-way: workers then crash under load)
        ctx = multiprocessing.get_context("forkserver")
        # Ctrl-C ends the process at once (os._exit), before the pool's queues release their
        # semaphores; the resource tracker (a child, started with this environment) then removes
        # them, as it is there to do, but also printed a UserWarning about each one to the user
        os.environ.setdefault("PYTHONWARNINGS", "ignore:resource_tracker:UserWarning")
        pool = ProcessPoolExecutor(jobs, mp_context=ctx, initializer=_start_worker, initargs=(os.getpid(),))
        try:
            futures = {pool.submit(fn, t): k for k, t in enumerate(tasks)}
            pending = set(futures)
            while pending:
                # a bounded wait, as with Ray: this thread runs Python at least every 0.5 s
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                for f in done:
                    results[futures[f]] = f.result()
                tick(len(done))
        except KeyboardInterrupt:  # Ctrl-C: stop the workers now rather than after their runs
            workers = list(getattr(pool, "_processes", {}).values()) + multiprocessing.active_children()
            for proc in workers:
                proc.terminate()
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        finally:
            bar.close()
        pool.shutdown()
    return [r for r in results if r is not None]


def _start_worker(parent: int) -> None:
    """Set up a pool worker: Ctrl-C is the parent's to handle (it stops the workers, rather than
    each printing a traceback), and the worker ends as soon as the parent has gone.

    The parent's terminate() on Ctrl-C misses a worker whose start a signal interrupted (it is
    not yet in the pool's table); such a worker would wait on the call queue forever, and keep
    the forkserver and the resource tracker alive with it. Watching the parent also covers a
    parent killed with SIGKILL, which no handler sees.
    """
    import signal
    import threading

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threading.Thread(target=_exit_with, args=(parent,), name="parent-watch", daemon=True).start()


def _exit_with(parent: int) -> None:
    """End this process as soon as process ``parent`` has ended (a pidfd turns readable then)."""
    import select
    import time

    try:
        fd = os.pidfd_open(parent)
    except (AttributeError, OSError):  # no pidfd (old kernel, not Linux): poll instead
        while _alive(parent):
            time.sleep(0.2)
    else:
        select.select([fd], [], [])
    os._exit(1)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        pass
    return True
