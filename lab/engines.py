"""Campaign engines: where a campaign's sample tasks run (a local process pool, or Ray).

Both engines run the same pure task function on the same arguments, so a seed gives identical
flights whatever the engine and the worker count. :func:`run_tasks` submits the tasks as its
argument iterable produces them (a generator may still be computing the later ones while the
workers fly the first) and yields ``(index, result)`` as tasks finish; on ``KeyboardInterrupt`` the caller keeps what has finished and calls
:meth:`Engine.shutdown`, which cancels the rest.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from typing import Any, Callable, Iterable, Iterator

__all__ = ["ENGINES", "EngineError", "Engine", "make_engine", "start_worker_server", "worker_context"]

_LOG = logging.getLogger(__name__)

ENGINES = ("local", "ray")


class EngineError(RuntimeError):
    """An engine cannot be started (e.g. Ray missing or the cluster unreachable)."""


class Engine:
    """Runs ``fn(*args)`` tasks; subclasses implement :meth:`run_tasks` and :meth:`shutdown`."""

    name = "engine"
    workers = 1

    def run_tasks(self, fn: Callable, arg_list: Iterable[tuple]) -> Iterator[tuple[int, Any]]:  # pragma: no cover
        raise NotImplementedError

    def shutdown(self) -> None:  # pragma: no cover
        raise NotImplementedError

    def warm(self, fn: Callable) -> None:
        """Start the workers now, each running ``fn()`` once (imports, compiled kernels); no-op by default."""


#: A worker is one core's worth of work: the workers are the parallelism. Left to themselves,
#: OpenBLAS and OpenMP start one thread per core in every worker, and on 2 cores with 2 workers
#: (plus the parent's perception) the spinning threads more than halved the campaign's speed
#: (measured: 2.7 against 5.8 flights/s on ``--n 40 --modes cdob,idob``).
_ONE_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


_single_threaded = False


def single_threaded_worker() -> None:
    """Initializer of a campaign worker: one BLAS / OpenMP thread, for libraries loaded before and after."""
    global _single_threaded
    os.environ.update(_ONE_THREAD_ENV)
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)
    _single_threaded = True


def _single_threaded_task(fn: Callable, *args: Any) -> Any:
    """``fn(*args)`` in a worker made single-threaded first (Ray has no pool initializer)."""
    if not _single_threaded:
        single_threaded_worker()
    return fn(*args)


#: What the local engine's fork server imports before forking workers (see that module).
WORKER_PRELOAD = "lab.worker_preload"


def worker_context() -> multiprocessing.context.BaseContext:
    """The local engine's process start method: a fork server that has loaded the flight code
    (:data:`WORKER_PRELOAD`), where the platform has one; else fresh spawned interpreters.

    Either way a worker inherits nothing of the parent (the fork server is a fresh interpreter
    that never imports PyTorch or the parent's state); forked from the loaded server, a worker
    starts in milliseconds instead of loading numba and the kernels itself.
    """
    if "forkserver" in multiprocessing.get_all_start_methods():
        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload([WORKER_PRELOAD])
        return ctx
    return multiprocessing.get_context("spawn")


def start_worker_server() -> None:
    """Start the local engine's fork server now, if :func:`worker_context` uses one (it loads the
    flight code in the background; the first worker is forked when it is ready). Idempotent."""
    if worker_context().get_start_method() == "forkserver":
        from multiprocessing import forkserver

        forkserver.ensure_running()


class LocalEngine(Engine):
    """A process pool (workers forked from a clean, loaded fork server: :func:`worker_context`;
    one BLAS thread each)."""

    name = "local"

    def __init__(self, workers: int) -> None:
        self.workers = workers
        start_worker_server()  # it loads the flight code while the parent sets up (no wait)
        self._pool = ProcessPoolExecutor(max_workers=workers, mp_context=worker_context(),
                                         initializer=single_threaded_worker)
        #: Set once every worker process exists (:meth:`warm`): until then a submission can wait
        #: for the fork server to finish loading.
        self._started = threading.Event()
        self._started.set()

    def warm(self, fn: Callable) -> None:
        # Creating a worker waits until the fork server has loaded the flight code (about 1.5 s):
        # done in a thread, so the parent renders and classifies meanwhile (run_tasks holds the
        # tasks back until the workers exist).
        self._started.clear()

        def start() -> None:
            try:
                for _ in range(self.workers):
                    self._pool.submit(fn)
            except Exception:  # noqa: BLE001 - a broken pool is reported by run_tasks' own submissions
                _LOG.debug("starting the workers failed", exc_info=True)
            finally:
                self._started.set()

        threading.Thread(target=start, name="campaign-workers", daemon=True).start()

    def run_tasks(self, fn, arg_list):
        futures: dict = {}
        held: list[tuple[int, tuple]] = []
        pending: set = set()

        def submit_held() -> None:
            for j, a in held:
                f = self._pool.submit(fn, *a)
                futures[f] = j
                pending.add(f)
            held.clear()

        for i, args in enumerate(arg_list):
            held.append((i, args))
            if self._started.is_set():
                submit_held()
            # what finished while the tasks are still being made (the progress bar moves meanwhile)
            for f in [f for f in pending if f.done()]:
                pending.discard(f)
                yield futures[f], f.result()
        self._started.wait()
        submit_held()
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for f in done:
                yield futures[f], f.result()

    def shutdown(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)


class RayEngine(Engine):
    """Ray tasks: a local Ray when ``address`` is empty, else the cluster at ``address``."""

    name = "ray"

    def __init__(self, workers: int, address: str | None) -> None:
        try:
            import ray
        except ImportError:
            raise EngineError("--engine ray needs Ray: pip install 'image-dob[campaign]' (ray>=2.6)") from None
        self._ray = ray
        self.workers = workers
        self._owns = not ray.is_initialized()
        if self._owns:
            try:
                if address:
                    ray.init(address=address, log_to_driver=False, include_dashboard=False)
                else:
                    ray.init(num_cpus=workers, log_to_driver=False, include_dashboard=False)
            except Exception as exc:  # ray raises ConnectionError and others
                raise EngineError(f"cannot start or join Ray{' at ' + address if address else ''}: {exc}") from None
        self._remote = ray.remote(num_cpus=1)(_single_threaded_task)
        self._refs: list = []
        self._warming: list = []

    def warm(self, fn: Callable) -> None:
        # Ray starts its workers when tasks arrive; started now, they import and load the flight
        # code while the parent does perception (measured: 3.5 s of a 40-sample campaign otherwise).
        self._warming = [self._remote.remote(fn) for _ in range(self.workers)]

    def run_tasks(self, fn, arg_list):
        ray = self._ray
        refs = []
        self._refs = refs  # the tasks not yet collected, for shutdown
        for args in arg_list:
            refs.append(self._remote.remote(fn, *args))
        index = {r: i for i, r in enumerate(refs)}
        while refs:
            done, rest = ray.wait(refs, num_returns=1)
            refs[:] = rest
            for r in done:
                yield index[r], ray.get(r)

    def shutdown(self) -> None:
        # Only tasks still running are cancelled: force-cancelling one that has just finished
        # tripped Ray's own consistency check (2.6x: "Tried to complete task that was not
        # pending", the driver aborted).
        refs = self._refs + self._warming
        if refs:
            _, running = self._ray.wait(refs, num_returns=len(refs), timeout=0)
            for r in running:
                try:
                    self._ray.cancel(r, force=True)
                except Exception:  # it finished meanwhile
                    pass
        if self._owns:
            self._ray.shutdown()


def make_engine(name: str, workers: int | None = None, address: str | None = None) -> Engine:
    """``local`` (default: one worker per core) or ``ray``.

    Raises
    ------
    EngineError
        Unknown engine name, bad worker count, or Ray unavailable.
    """
    if name not in ENGINES:
        raise EngineError(f"unknown engine {name!r}; choose from {', '.join(ENGINES)}")
    workers = workers or os.cpu_count() or 1
    if not 1 <= workers <= 256:
        raise EngineError(f"--workers must be in 1..256, got {workers}")
    if name == "ray":
        return RayEngine(workers, address)
    return LocalEngine(workers)
