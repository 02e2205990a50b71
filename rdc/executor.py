"""Where a step's per-unit work runs: in this process, in local worker processes, or on a Dask cluster.

A step hands its units (frames to render, chunks to localize, sequences to export) to
`ctx.executor.map(work, units, setup=Setup(...))`. `work(state, unit)` runs once per unit; `state` is
what `setup.build(*setup.args)` returned, built once per worker process and kept while the worker
runs the same setup (a renderer holding the cloud and the meshes, say). Units write their results
into the workspace themselves, atomically, so that a lost task only costs its own redo and an
interrupted run resumes at the units not written; what `work` returns comes back to the caller
(small things only: figures, indices).

- `local` (default): the units run in this process, or in `workers` forked processes (a worker lost,
  killed for memory say, stops the map with one line).
- `dask`: the units are tasks of a dask.distributed cluster: `address` names a running scheduler
  (tcp://host:8786); without one, a LocalCluster of `workers` processes is started for the run. The
  workspace must be on a file system every worker sees (NFS, a shared volume). The setup's
  arguments are scattered to the workers once; a task of a worker that died is retried elsewhere.
"""

from __future__ import annotations

import itertools
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Iterator

from rdc.errors import UserError

log = logging.getLogger("rdc.executor")

TASK_RETRIES = 3
_END = object()
_counter = itertools.count()


@dataclass(frozen=True)
class Setup:
    """State a worker builds once (`build(*args)`), for all the units it runs with this setup."""
    build: Callable[..., Any]
    args: tuple = ()
    token: str = field(default_factory=lambda: f"setup-{os.getpid()}-{next(_counter)}")


# The state of the setup this process last built: one at a time, so that a worker that moves on to
# the next step's units frees the previous step's cloud.
_STATE: dict = {}


def _state(setup: Setup | None):
    if setup is None:
        return None
    if _STATE.get("token") != setup.token:
        _STATE.clear()
        _STATE.update(token=setup.token, value=setup.build(*setup.args))
    return _STATE["value"]


RANDOM_SEED = 0


def seed_random_generators(seed: int = RANDOM_SEED) -> None:
    """The same global random state at the start of every step and of every unit, whether it runs
    alone or after others, in this process or a worker: a rerun gives the same result, and so does
    another executor (steps seed their own generators as well)."""
    import random
    import sys

    import numpy as np

    random.seed(seed)
    np.random.seed(seed)
    if "pycolmap" in sys.modules:
        sys.modules["pycolmap"].set_random_seed(seed)
    if "open3d" in sys.modules:
        sys.modules["open3d"].utility.random.seed(seed)


def _forget_state() -> None:
    _STATE.clear()


def _run_unit(work: Callable, setup: Setup | None, unit):
    state = _state(setup)
    seed_random_generators()  # a unit's randomness (RANSAC) never depends on the units run before it
    return work(state, unit)


def _pool_init(setup: Setup | None) -> None:
    _state(setup)


def _stop(pool: ProcessPoolExecutor) -> None:
    """The pool's units not started cancelled and its workers ended now (an error or Ctrl-C while
    units still run: the run stops at once, as multiprocessing.Pool's terminate did)."""
    processes = list((pool._processes or {}).values())  # noqa: SLF001 (no public way to end them)
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join()


def _pool_unit(args):
    """A forked worker's unit: the state its initializer built (the setup itself is not sent again)."""
    work, unit = args
    seed_random_generators()
    return work(_STATE.get("value"), unit)


class LocalExecutor:
    kind = "local"

    def __init__(self, workers: int | None = None):
        self.workers = workers  # None: each call's own `workers`

    def map(self, work: Callable, units: Iterable, setup: Setup | None = None, workers: int | None = 1,
            ordered: bool = False, at_once: int | None = None) -> Iterator:
        """Results of `work(state, unit)` for every unit, as they complete (in order with `ordered`);
        at most `at_once` units running at a time (units that each need much memory)."""
        units = list(units)
        count = self.workers if self.workers is not None else workers
        count = min(count or os.cpu_count() or 1, max(len(units), 1), at_once or len(units) or 1)
        if count <= 1:
            try:
                for unit in units:
                    yield _run_unit(work, setup, unit)
            finally:
                _forget_state()
            return
        # fork: the setup's arguments (a cloud of millions of points) are inherited, not pickled
        pool = ProcessPoolExecutor(count, mp_context=multiprocessing.get_context("fork"), initializer=_pool_init,
                                   initargs=(setup,))
        try:
            futures = [pool.submit(_pool_unit, (work, unit)) for unit in units]
            for future in futures if ordered else as_completed(futures):
                yield future.result()
        except BrokenProcessPool as error:  # multiprocessing.Pool would wait for the lost unit forever
            raise UserError(f"a worker process died in {getattr(work, '__name__', 'a unit')} (out of memory, killed, "
                            "or a native library aborted it): rerun with workers: 1 or with more memory") from error
        finally:
            _stop(pool)

    def close(self) -> None:
        pass

    def describe(self) -> str:
        return "local" + (f", {self.workers} workers" if self.workers else "")


def _refuse_closed_port(address: str) -> None:
    """A tcp:// scheduler address where nothing listens is an error at once: the client would keep
    retrying the refused connection for its whole timeout (a host that does not answer still waits)."""
    import socket
    from urllib.parse import urlsplit

    parts = urlsplit(address)
    if parts.scheme != "tcp" or not parts.hostname or not parts.port:
        return
    try:
        socket.create_connection((parts.hostname, parts.port), timeout=2).close()
    except ConnectionRefusedError:
        raise UserError(f"executor.address: no Dask scheduler answers at {address} (connection refused); start "
                        f"one with `dask scheduler` and workers with `dask worker {address}`") from None
    except OSError:
        pass  # unreachable or slow to answer: the client's own timeout decides


class DaskExecutor:
    kind = "dask"

    def __init__(self, address: str | None = None, workers: int | None = None):
        try:
            from distributed import Client, LocalCluster
        except ImportError:
            raise UserError("executor: dask needs dask.distributed: pip install 'dask[distributed]' "
                            "(or pip install -e '.[cluster]')") from None
        self.address = address
        self.cluster = None
        if address:
            _refuse_closed_port(address)
            try:
                self.client = Client(address, timeout="10s")
            except (OSError, TimeoutError) as exc:
                raise UserError(f"executor.address: no Dask scheduler answers at {address} ({exc}); start one "
                                f"with `dask scheduler` and workers with `dask worker {address}`") from None
        else:
            count = workers or os.cpu_count() or 1
            # no per-worker memory cap (Dask's default splits the machine's memory evenly): the steps'
            # own budgets (occlusion_mesh.memory_gb, parallel_tiles) bound what a unit takes
            self.cluster = LocalCluster(n_workers=count, threads_per_worker=1, processes=True, memory_limit=0,
                                        dashboard_address=":0", silence_logs=logging.ERROR)
            self.client = Client(self.cluster)

    def map(self, work: Callable, units: Iterable, setup: Setup | None = None, workers: int | None = None,
            ordered: bool = False, at_once: int | None = None) -> Iterator:
        from distributed import as_completed

        units = list(units)
        if not units:
            return
        build, token, args = (setup.build, setup.token, setup.args) if setup else (None, None, ())
        if args:  # sent to each worker once, not with every task
            args = tuple(self.client.scatter(list(args), broadcast=True, hash=False))
        waiting = iter(units)
        futures = []

        def submit_next() -> bool:
            unit = next(waiting, _END)
            if unit is not _END:
                futures.append(self.client.submit(_run_remote, work, build, token, unit, *args, pure=False,
                                                  retries=TASK_RETRIES))
            return unit is not _END

        for _ in range(at_once or len(units)):
            submit_next()
        try:
            if ordered:
                index = 0
                while index < len(futures):
                    result = _result(futures[index], work)
                    submit_next()
                    index += 1
                    yield result
            else:
                running = as_completed(list(futures))
                for future in running:
                    if submit_next():
                        running.add(futures[-1])
                    yield _result(future, work)
        finally:
            self.client.cancel(futures)
            self.client.run(_forget_state)  # the workers free this setup's state (a cloud, meshes)

    def close(self) -> None:
        self.client.close()
        if self.cluster is not None:
            self.cluster.close()

    def describe(self) -> str:
        if self.address:
            return f"dask at {self.address}"
        return f"dask LocalCluster of {len(self.cluster.workers)} processes"


def _result(future, work: Callable):
    """A task's result; a unit whose workers kept dying (memory, most often) is one line."""
    import dask
    from distributed import KilledWorker

    try:
        return future.result()
    except KilledWorker:
        deaths = dask.config.get("distributed.scheduler.allowed-failures") + 1
        raise UserError(f"executor: the Dask workers running a unit of {work.__name__} died {deaths} times (out "
                        "of memory, most often): give the workers more memory (dask worker --memory-limit), or "
                        "lower the step's budget (occlusion_mesh.memory_gb)") from None


def _run_remote(work: Callable, build: Callable | None, token: str | None, unit, *args):
    """A Dask task: the scattered setup arguments come resolved, as values, in `args`."""
    return _run_unit(work, None if build is None else Setup(build, args, token), unit)


def make_executor(options: dict | None) -> LocalExecutor | DaskExecutor:
    """The executor the config's `executor` section names."""
    options = options or {}
    kind = options.get("kind", "local")
    if kind == "local":
        return LocalExecutor(options.get("workers"))
    if kind == "dask":
        return DaskExecutor(options.get("address"), options.get("workers"))
    raise UserError(f"executor.kind: {kind!r} is not local or dask")


def executor_option(value: str) -> dict:
    """The --executor flag: `local`, `dask` (a LocalCluster) or a scheduler's address."""
    if value in ("local", "dask"):
        return {"kind": value}
    if "://" in value:
        return {"kind": "dask", "address": value}
    raise UserError(f"--executor {value}: give local, dask or a scheduler address (tcp://host:8786)")
