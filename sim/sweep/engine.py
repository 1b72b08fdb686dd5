"""Where the runs of a sweep execute: a local process pool, a Dask LocalCluster, or a Dask cluster.

Every engine takes the same run function (`worker.run_one`) and the same tasks (plain dicts), and
yields each task's record exactly once, in the order they finish:

- `local[:N]`: `concurrent.futures.ProcessPoolExecutor` with N workers (default: one per core).
  A worker that dies (killed, out of memory, a crash) breaks the pool: the pool is made anew and
  what had not finished is submitted again; a run that was running in a dying worker three times
  is recorded as `lost`.
- `dask-local:N`: a `dask.distributed.LocalCluster` of N single-threaded worker processes, bound to
  127.0.0.1, without a dashboard.
- `dask://HOST:PORT`: an existing Dask scheduler (`dask scheduler`, `dask worker` on other hosts).
  Dask reschedules a task whose worker died, and `retries=` runs it again.

Dask is an optional extra (`pip install holocart[dask]`).
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import re
import signal
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from holocart.firmware.config import ConfigError

log = logging.getLogger(__name__)

#: a run in flight in a worker that died this many times is recorded as lost (a run that kills
#: its worker every time would otherwise be tried for ever)
MAX_LOSSES = 3
#: Dask: how often a task whose worker died, or that raised inside Dask, is tried again
DASK_RETRIES = 2
#: Dask: at most this many runs submitted ahead of the results (or 2 per worker, if more)
DASK_WINDOW = 256
DASK_MISSING = "the Dask engines need Dask: pip install holocart[dask]"

RunFn = Callable[[dict], dict]


class EngineError(ConfigError):
    """An engine cannot be used (bad --engine, Dask missing, no scheduler there): exit 2."""


def _cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def parse_engine(text: str | None) -> "Engine":
    """`local`, `local:N`, `dask-local:N` or `dask://HOST:PORT` (also tcp://HOST:PORT)."""
    t = (text or "local").strip()
    m = re.fullmatch(r"local(?::(\d+))?", t)
    if m:
        n = int(m.group(1)) if m.group(1) else _cores()
        if not 1 <= n <= 1024:
            raise EngineError(f"--engine {t}: the number of workers must be 1..1024")
        return LocalEngine(n)
    m = re.fullmatch(r"dask-local(?::(\d+))?", t)
    if m:
        n = int(m.group(1)) if m.group(1) else _cores()
        if not 1 <= n <= 1024:
            raise EngineError(f"--engine {t}: the number of workers must be 1..1024")
        return DaskEngine(local_workers=n)
    m = re.fullmatch(r"(dask|tcp|tls)://([^\s/:]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})/?", t)
    if m:
        port = int(m.group(3))
        if not 1 <= port <= 65535:
            raise EngineError(f"--engine {t}: port must be 1..65535")
        scheme = "tls" if m.group(1) == "tls" else "tcp"
        return DaskEngine(address=f"{scheme}://{m.group(2)}:{port}")
    raise EngineError(f"--engine {t}: expected local, local:N, dask-local:N or dask://HOST:PORT")


def _need_dask() -> None:
    import importlib

    try:
        importlib.import_module("dask.distributed")
    except ImportError:
        raise EngineError(DASK_MISSING) from None


class Engine:
    """The interface of every engine (see the module docstring)."""

    name = "?"
    workers = 0

    def __init__(self) -> None:
        self.start_s = 0.0           # making the pool / cluster / connection
        self.worker_losses = 0       # worker processes that died under a run
        self.resubmitted = 0         # runs submitted again after a loss

    def start(self) -> None:
        raise NotImplementedError

    def map(self, fn: RunFn, tasks: list[dict]) -> Iterator[dict]:
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self) -> "Engine":
        t0 = time.perf_counter()
        self.start()
        self.start_s = time.perf_counter() - t0
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def stats(self) -> dict:
        return {"engine": self.name, "workers": self.workers, "start_s": self.start_s,
                "worker_losses": self.worker_losses, "resubmitted": self.resubmitted}


def lost_record(task: dict, reason: str, status: str = "lost") -> dict:
    """The record of a run no worker could finish: `lost` (its worker died: tried again by a
    --resume) or `error` (the run function itself raised)."""
    return {**{k: task[k] for k in ("run", "robot", "robot_file", "scenario", "scenario_file", "seed", "params",
                                    "set", "dir")},
            "status": status, "reason": reason, "figures": {}, "exit_code": None, "worker": None,
            "run_s": None}


def _why(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


# --- local: a process pool -----------------------------------------------------------------------

_STARTED = None
#: modules the pool's processes start with (imported once, in the fork server)
PRELOAD = ["holocart.sim.sweep.worker", "holocart.sim.cli.main", "holocart.sim.bench.bench",
           "holocart.sim.sweep.results"]


def _init_worker(started) -> None:
    """In each pool process: Ctrl-C is the parent's business (it stops the pool), and the runs
    it starts are announced on `started` (so the parent knows which runs a dead worker held)."""
    global _STARTED
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _STARTED = started


def _ready() -> int:
    return os.getpid()


def _call(fn: RunFn, task: dict) -> dict:
    if _STARTED is not None:
        _STARTED.put((task["run"], os.getpid()))
    return fn(task)


class LocalEngine(Engine):
    """`local[:N]`: a process pool on this machine that survives the death of its workers."""

    def __init__(self, workers: int):
        super().__init__()
        self.workers = workers
        self.name = f"local:{workers}"
        self._pool: Any = None        # a ProcessPoolExecutor once started
        # forkserver: workers fork from a clean server process that has holocart imported once
        # (`fork` from a process with threads, e.g. one that used Dask before, can deadlock)
        self._ctx: Any
        if "forkserver" in multiprocessing.get_all_start_methods():
            self._ctx = multiprocessing.get_context("forkserver")
            self._ctx.set_forkserver_preload(PRELOAD)
        else:  # pragma: no cover - Windows
            self._ctx = multiprocessing.get_context("spawn")
        self._started: Any = None     # the queue workers announce their runs on

    def start(self) -> None:
        self._pool = self._new_pool()
        # start every worker now (the pool makes them lazily), so that start_s is the start-up
        for f in [self._pool.submit(_ready) for _ in range(self.workers)]:
            f.result()

    def _new_pool(self) -> ProcessPoolExecutor:
        # a new queue with each pool: a worker killed while writing to the old one may hold its lock
        self._started = self._ctx.SimpleQueue()
        return ProcessPoolExecutor(max_workers=self.workers, mp_context=self._ctx, initializer=_init_worker,
                                   initargs=(self._started,))

    def _drain_started(self, running: dict[str, int], pending: dict) -> None:
        q = self._started
        try:
            while not q.empty():
                rid, pid = q.get()
                if rid in pending:
                    running[rid] = pid
        except (OSError, ValueError, EOFError):  # pragma: no cover - the queue went with its pool
            return

    def map(self, fn: RunFn, tasks: list[dict]) -> Iterator[dict]:
        pending = {t["run"]: t for t in tasks}
        losses: dict[str, int] = {}
        while pending:
            pool = self._pool
            futures = {pool.submit(_call, fn, t): rid for rid, t in pending.items()}
            running: dict[str, int] = {}
            broken = False
            todo = set(futures)
            while todo and not broken:
                done, todo = wait(todo, return_when=FIRST_COMPLETED)
                for fut in done:
                    rid = futures[fut]
                    try:
                        rec = fut.result()
                    except BrokenProcessPool:
                        broken = True
                        continue
                    except Exception as exc:   # the run function raised: that run's result
                        rec = lost_record(pending[rid], f"the run function raised {_why(exc)}", "error")
                    running.pop(rid, None)
                    if rid in pending:
                        del pending[rid]
                        yield rec
                self._drain_started(running, pending)
            if not broken:
                continue
            # a worker died: the pool is unusable. Collect what finished, blame what was running.
            for fut, rid in futures.items():
                if (fut.done() and not fut.cancelled() and rid in pending
                        and not isinstance(fut.exception(), BrokenProcessPool)):
                    failure = fut.exception()
                    task = pending.pop(rid)
                    yield fut.result() if failure is None else lost_record(
                        task, f"the run function raised {_why(failure)}", "error")
            self._drain_started(running, pending)
            self.worker_losses += 1
            log.warning("a worker process died; making the pool anew (%d runs to go)", len(pending))
            pool.shutdown(wait=True, cancel_futures=True)
            self._started.close()
            for rid in running:
                if rid in pending:
                    losses[rid] = losses.get(rid, 0) + 1
                    if losses[rid] >= MAX_LOSSES:
                        task = pending.pop(rid)
                        yield lost_record(task, f"its worker process died each of the {MAX_LOSSES} times it ran "
                                                "(killed, out of memory or crashed)")
            self.resubmitted += len(pending)
            self._pool = self._new_pool()

    def close(self) -> None:
        if self._pool is not None:
            pool, self._pool = self._pool, None
            procs = list(getattr(pool, "_processes", {}).values())  # to stop runs in progress at once
            pool.shutdown(wait=False, cancel_futures=True)
            for p in procs:
                if p.is_alive():
                    p.terminate()
            for p in procs:
                p.join(timeout=5)
        if self._started is not None:
            self._started.close()
            self._started = None


# --- Dask ------------------------------------------------------------------------------------------

class DaskEngine(Engine):
    """`dask-local:N` (a LocalCluster on 127.0.0.1) or `dask://HOST:PORT` (a running scheduler)."""

    def __init__(self, local_workers: int | None = None, address: str | None = None,
                 retries: int = DASK_RETRIES):
        super().__init__()
        self.local_workers = local_workers
        self.address = address
        self.retries = retries
        self.name = f"dask-local:{local_workers}" if local_workers else f"dask {address}"
        self.workers = local_workers or 0
        self._cluster: Any = None
        self._client: Any = None
        _need_dask()

    def start(self) -> None:
        from dask.distributed import Client, LocalCluster

        # Dask logs its life at INFO (scheduler, nannies, workers): the sweep reports what matters
        self._levels = {}
        for name in ("distributed", "tornado"):
            lg = logging.getLogger(name)
            self._levels[name] = lg.level
            lg.setLevel(max(lg.getEffectiveLevel(), logging.ERROR))
        if self.local_workers:
            # every socket on the loopback interface; the scheduler's HTTP routes on a free
            # loopback port, without the dashboard
            self._cluster = LocalCluster(n_workers=self.local_workers, threads_per_worker=1, processes=True,
                                         host="127.0.0.1", scheduler_port=0, dashboard_address=None,
                                         worker_dashboard_address=None,
                                         scheduler_kwargs={"dashboard": False, "dashboard_address": "127.0.0.1:0"},
                                         silence_logs=logging.ERROR)
            self._client = Client(self._cluster)
        else:
            try:
                self._client = Client(self.address, timeout=10)
            except (OSError, TimeoutError) as exc:
                raise EngineError(f"--engine {self.address}: no Dask scheduler answers there "
                                  f"({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})") from None
            self.workers = len(self._client.scheduler_info().get("workers", {}))
            if not self.workers:
                log.warning("the Dask scheduler at %s has no workers yet: the runs wait for them", self.address)

    def map(self, fn: RunFn, tasks: list[dict]) -> Iterator[dict]:
        from dask.distributed import as_completed

        if not tasks:
            return
        client = self._client
        todo = iter(tasks)
        futures: dict = {}
        # a bounded window of submitted runs: each task carries its files' text, and a sweep of
        # 100 000 runs submitted at once would hold them all in the scheduler
        window = max(DASK_WINDOW, 2 * (self.workers or len(client.scheduler_info().get("workers", {})) or 1))

        def submit() -> bool:
            t = next(todo, None)
            if t is None:
                return False
            fut = client.submit(fn, t, key=f"holocart-run-{t['run']}", pure=False, retries=self.retries)
            futures[fut] = t
            return True

        for _ in range(window):
            if not submit():
                break
        self._futures = futures
        done = as_completed(list(futures))
        for fut in done:
            task = futures.pop(fut)
            try:
                rec = fut.result()
            except Exception as exc:   # KilledWorker after the retries, a worker without holocart, ...
                if type(exc).__name__ == "KilledWorker":
                    self.worker_losses += 1
                    rec = lost_record(task, f"its Dask workers died each time it ran ({_why(exc)})")
                else:
                    rec = lost_record(task, f"the run function raised {_why(exc)} (after {self.retries} retries)",
                                      "error")
            fut.release()
            if submit():
                done.add(next(reversed(futures)))
            yield rec

    def close(self) -> None:
        if self._client is not None:
            try:
                futs = list(getattr(self, "_futures", {}))
                if futs:
                    self._client.cancel(futs)
                self._client.close()
            finally:
                self._client = None
        if self._cluster is not None:
            self._cluster.close()
            self._cluster = None
        for name, level in getattr(self, "_levels", {}).items():
            logging.getLogger(name).setLevel(level)
