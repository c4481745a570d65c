"""Where a sweep's jobs run: in this process, in local worker processes, or on a Ray cluster.

:func:`execute` calls a worker entry point (a module-level function returning a one-line summary, e.g.
:func:`~deconf.il.paper.sweep.run_group`) once per argument tuple and prints each returned line above a progress
bar. Local workers are spawned processes that end when the sweep that started them is gone.
"""

from __future__ import annotations

import os
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, Callable, Sequence


def _exit_with_parent(parent: int, interval: float = 1.0) -> None:
    """Worker initializer: end this worker when the sweep that started it is gone (killed by SIGKILL or SIGTERM,
    which the pool cannot forward), instead of running its cells on as an orphan beside a resumed sweep."""
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(interval)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def execute(fn: Callable[..., str], args: Sequence[tuple], *, executor: str, workers: int | None,
            address: str | None, progress: bool, desc: str, echo: Callable[[str], Any],
            weights: Sequence[int] | None = None) -> None:
    """Run ``fn(*a)`` for every ``a`` in local processes or on Ray; print each returned line above a tqdm bar."""
    from tqdm.auto import tqdm

    weights = list(weights) if weights is not None else [1] * len(args)
    bar = tqdm(total=sum(weights), desc=desc, disable=not progress)

    def done(line: str, w: int) -> None:
        if progress and line:
            bar.write(line)  # one line per finished cell above the overall bar
        bar.update(w)

    try:
        if executor == "ray":
            _run_ray(fn, args, weights, address, done)
        elif (workers or os.cpu_count() or 1) == 1:
            for a, w in zip(args, weights):
                done(fn(*a), w)
        else:
            import multiprocessing as mp

            with ProcessPoolExecutor(workers or os.cpu_count(), mp_context=mp.get_context("spawn"),
                                     initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
                futs = {pool.submit(fn, *a): w for a, w in zip(args, weights)}
                for f in as_completed(futs):
                    done(f.result(), futs[f])
    finally:
        bar.close()


def _run_ray(fn: Callable[..., str], args: Sequence[tuple], weights: Sequence[int], address: str | None,
             done: Callable[[str, int], None]) -> None:
    try:
        import ray
    except ImportError:
        raise SystemExit("the ray executor needs Ray: pip install 'deconf[ray]'") from None
    started = not ray.is_initialized()
    if address is None:  # a local instance for this sweep only: no dashboard, no log streaming
        # Ray runs its workers at niceness 15, so on a machine with other work they starve (the smoke cells of one
        # setting took 10x their local time beside three training jobs); a local instance's workers stand in for
        # local processes, so they get the sweep's own priority unless RAY_worker_niceness says otherwise
        saved = os.environ.get("RAY_worker_niceness")
        os.environ.setdefault("RAY_worker_niceness", "0")
        try:
            ray.init(include_dashboard=False, log_to_driver=False, ignore_reinit_error=True)
        finally:
            if saved is None:
                os.environ.pop("RAY_worker_niceness", None)
    else:
        ray.init(address=address, log_to_driver=False, ignore_reinit_error=True)
    try:
        remote = ray.remote(num_cpus=1)(fn)
        refs = {remote.remote(*a): w for a, w in zip(args, weights)}
        pending = list(refs)
        while pending:
            ready, pending = ray.wait(pending, num_returns=1)
            for r in ready:
                done(ray.get(r), refs[r])
    finally:
        if started:
            ray.shutdown()
