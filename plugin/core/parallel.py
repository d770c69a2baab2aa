"""Independent tasks run here, in local processes or on a Dask distributed cluster: results in
the tasks' order, progress and cancel from the futures (docs/ARCHITECTURE.md, Parallel work)."""

import os
import sys
import time
from dataclasses import dataclass

from .errors import StripCalError
from .progress import ensure

#: how often a wait for the tasks looks at the cancel flag, seconds
POLL_S = 0.2
#: a Dask task whose worker died is run again this many times before it is reported
DASK_RETRIES = 2
#: how long to try to reach a Dask scheduler, seconds
CONNECT_TIMEOUT_S = 20


class ParallelError(StripCalError):
    """The parallel machinery itself failed (a worker process died, the cluster went away)."""


@dataclass
class Plan:
    """Where tasks run: ``workers`` local processes (1: here, in this process), or the Dask
    scheduler at ``scheduler`` (tcp://host:port)."""

    workers: int = 1
    scheduler: str = None

    @property
    def where(self):
        if self.scheduler:
            return f"the Dask cluster at {self.scheduler}"
        return "this process" if self.workers <= 1 else f"{self.workers} local processes"


def processes_allowed():
    """False where worker processes would misbehave: in a background thread (a QGIS task) and
    under a QGIS executable (spawning would start QGIS again). The blocks of each file still run
    on the cores' threads there."""
    import threading

    return (threading.current_thread() is threading.main_thread()
            and "qgis" not in os.path.basename(sys.executable).lower())


def local_workers(n):
    """The number of local processes for ``n`` asked: 1 where :func:`processes_allowed` says no."""
    return max(1, int(n)) if processes_allowed() else 1


def run(func, items, plan, progress=None, names=None, preload=()):
    """[func(item) for item in items] as ``plan`` says, in the items' order. ``func`` must be a
    module-level function and the items picklable (for processes and clusters); names[i] is said
    in the progress. Run here, func(item, progress) gets its share of ``progress`` (updates and
    cancel within the item). An exception raised by a task is raised here (the first to arrive,
    once the others are stopped). ``preload``: modules the local processes import before
    their first task, once (see :func:`prestart`)."""
    progress = ensure(progress)
    items = list(items)
    names = list(names) if names is not None else [str(i) for i in range(len(items))]
    if not items:
        return []
    if plan.scheduler:
        return _run_dask(func, items, plan.scheduler, progress, names)
    if plan.workers <= 1 or len(items) == 1:
        out = []
        for k, item in enumerate(items):
            progress.check()
            out.append(func(item, progress.sub(k / len(items), (k + 1) / len(items))))
            progress.update((k + 1) / len(items), f"{names[k]} done ({k + 1} of {len(items)})")
        return out
    return _run_processes(func, items, min(plan.workers, len(items)), progress, names, preload)


def prestart(plan, func, n_items, preload=()):
    """Start the machinery of :func:`run`'s local processes now, when it will use them: on
    Linux the forkserver, which imports ``func``'s module and the modules ``preload`` (names,
    as :func:`run` is given them) while this process goes on reading its inputs (otherwise each
    worker would import them before its first task)."""
    if plan.scheduler or plan.workers <= 1 or n_items <= 1 or not sys.platform.startswith("linux"):
        return
    from multiprocessing import forkserver

    _context(func, preload)
    forkserver.ensure_running()


def _context(func, preload=()):
    """forkserver on Linux (workers forked from a clean process that imported ``func``'s module
    and the modules ``preload`` once: no lock held by another thread of this one is inherited),
    spawn elsewhere."""
    import multiprocessing

    if sys.platform.startswith("linux"):
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([func.__module__, *preload])
        return ctx
    return multiprocessing.get_context("spawn")


def _run_processes(func, items, workers, progress, names, preload=()):
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool

    from .errors import Cancelled

    pool = ProcessPoolExecutor(max_workers=workers, mp_context=_context(func, preload))
    futures = [pool.submit(func, item) for item in items]
    index = {f: k for k, f in enumerate(futures)}
    pending, done_count = set(futures), 0
    try:
        while pending:
            progress.check()
            done, pending = wait(pending, timeout=POLL_S, return_when=FIRST_COMPLETED)
            for f in done:
                exc = f.exception()
                if exc is not None:
                    if isinstance(exc, BrokenProcessPool):
                        raise ParallelError(f"a worker process died while correcting {names[index[f]]} (killed, or "
                                            f"out of memory); run again, or with fewer workers") from None
                    raise exc
                done_count += 1
                progress.update(done_count / len(items), f"{names[index[f]]} done ({done_count} of {len(items)})")
        return [f.result() for f in futures]
    except BaseException as exc:
        for f in futures:
            f.cancel()
        if isinstance(exc, (Cancelled, KeyboardInterrupt)):
            for proc in list(getattr(pool, "_processes", {}).values()):
                proc.terminate()
        raise
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _client(address):
    try:
        from distributed import Client
    except ImportError:
        raise ParallelError(f"--scheduler {address}: the Dask distributed package is not installed; install it with "
                            "`python -m pip install \"dask[distributed]\"` (here and on every worker)") from None
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except (OSError, TimeoutError) as exc:
        raise ParallelError(f"--scheduler {address}: cannot reach the Dask scheduler ({exc}); start it with "
                            "`dask scheduler` and its workers with `dask worker ADDRESS` (README, Dask)") from None


def _run_dask(func, items, address, progress, names):
    from distributed.client import FutureCancelledError

    from .errors import Cancelled

    client = _client(address)
    tag = f"stripcal-{os.getpid()}-{time.time_ns()}"
    try:
        futures = [client.submit(func, item, key=f"{tag}-{k}", pure=False, retries=DASK_RETRIES)
                   for k, item in enumerate(items)]
        results = [None] * len(items)
        pending = list(range(len(items)))
        done_count = 0
        try:
            while pending:
                progress.check()
                ready = [k for k in pending if futures[k].done()]
                if not ready:
                    time.sleep(POLL_S)
                    continue
                for k in ready:
                    pending.remove(k)
                    try:
                        results[k] = futures[k].result()
                    except FutureCancelledError:
                        raise ParallelError(f"the Dask cluster cancelled the task correcting {names[k]}") from None
                    except StripCalError:
                        raise
                    except Exception as exc:  # noqa: BLE001 - say which task, keep the cause
                        if type(exc).__name__ == "KilledWorker":
                            raise ParallelError(f"Dask workers died {DASK_RETRIES + 1} times while correcting "
                                                f"{names[k]} (killed, or out of memory): {exc}") from None
                        raise
                    done_count += 1
                    progress.update(done_count / len(items), f"{names[k]} done on the cluster "
                                    f"({done_count} of {len(items)})")
        except BaseException as exc:
            client.cancel(futures)
            if isinstance(exc, KeyboardInterrupt):
                raise Cancelled("interrupted: the cluster's tasks were cancelled") from None
            raise
        return results
    finally:
        client.close()
