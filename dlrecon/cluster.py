"""Engines that run many independent jobs: a local process pool, or Ray (one machine or a cluster).

A job is a picklable mapping handed to a module-level function; the function returns a picklable mapping.
Nothing here knows about run folders: `pipelines/batch.py` says what a job does. Ray is optional
(`pip install -e '.[cluster]'`) and imported only when its engine is used.

Both engines give every job a fresh process (no thread settings, caches or memory carried from one job to
the next) whose torch / OpenMP / BLAS thread counts come from the environment set here, before the job
imports torch.
"""

from __future__ import annotations

import concurrent.futures as cf
import contextlib
import logging
import multiprocessing as mp
import os
import sys
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Optional, Sequence

from dlrecon.errors import DlreconError

log = logging.getLogger("dlrecon")

Job = dict
JobFn = Callable[[Job], dict]
# a job's outcome: (its index in the submitted list, its result, or the error that ended it, as one line)
Outcome = tuple[int, Optional[dict], Optional[str]]

CLUSTER_EXTRA = "pip install -e '.[cluster]' (or pip install 'dlrecon[cluster]')"


@dataclass(frozen=True)
class Resources:
    """What one job needs from a node; Ray packs jobs by it. `cpus` also sets the job's thread counts."""

    cpus: int = 1
    gpus: float = 0.0
    memory_mb: int = 0  # 0: not declared

    def thread_env(self) -> dict[str, str]:
        """Environment that holds torch, OpenMP and BLAS to `cpus` threads (read when torch is imported)."""
        n = str(max(1, self.cpus))
        return {"OMP_NUM_THREADS": n, "MKL_NUM_THREADS": n, "OPENBLAS_NUM_THREADS": n, "NUMEXPR_NUM_THREADS": n}


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


@contextlib.contextmanager
def _environ(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the duration (children started inside inherit them)."""
    old = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in old.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class LocalEngine:
    """`workers` processes on this machine, a fresh one per job (spawned: never a fork of a threaded parent)."""

    name = "local"

    def __init__(self, workers: int, resources: Resources = Resources()):
        self.workers = max(1, workers)
        self.resources = resources

    def __enter__(self) -> "LocalEngine":
        return self

    def __exit__(self, *exc) -> None:
        pass

    def capacity(self) -> int:
        return self.workers

    def map(self, fn: JobFn, jobs: Sequence[Job]) -> Iterator[Outcome]:
        """Run `fn(job)` for every job; yield outcomes as jobs finish (a job's exception is its error line)."""
        ctx = mp.get_context("spawn")
        with _environ(self.resources.thread_env()):
            fresh = {"max_tasks_per_child": 1} if sys.version_info >= (3, 11) else {}  # 3.10: workers are reused
            with cf.ProcessPoolExecutor(self.workers, mp_context=ctx, **fresh) as pool:
                futures = {pool.submit(fn, job): i for i, job in enumerate(jobs)}
                for fut in cf.as_completed(futures):
                    try:
                        yield futures[fut], fut.result(), None
                    except cf.process.BrokenProcessPool:
                        yield futures[fut], None, "the worker process died (killed or out of memory)"
                    except Exception as exc:  # noqa: BLE001 - one job's failure is its outcome
                        yield futures[fut], None, _one_line(exc)


def import_ray():
    try:
        import ray
    except ImportError:
        raise DlreconError(f"--engine ray needs Ray, which is not installed: {CLUSTER_EXTRA}") from None
    return ray


class RayEngine:
    """Jobs as Ray tasks. No address: a Ray instance on this machine (`workers` jobs at once, or one per
    `resources.cpus` cores), stopped at the end; an address ("auto", "HOST:6379" or "ray://HOST:10001"):
    joins that cluster, whose free resources decide how many jobs run at once (at most `workers`).

    A task whose worker process dies (killed, out of memory, node lost) is run again, up to `retries` times;
    an exception raised by the job itself is not retried, it is the job's outcome."""

    name = "ray"

    def __init__(self, address: Optional[str] = None, workers: int = 0, resources: Resources = Resources(),
                 retries: int = 3):
        self.address = address
        self.workers = workers
        self.resources = resources
        self.retries = retries
        self._started = False

    def __enter__(self) -> "RayEngine":
        ray = import_ray()
        runtime_env = {"env_vars": self.resources.thread_env()}
        kwargs: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
        if self.address is None:
            cores = os.cpu_count() or 1
            cpus = self.workers * self.resources.cpus if self.workers > 0 else cores
            kwargs.update(num_cpus=cpus, num_gpus=int(self.resources.gpus * max(1, self.workers)) or None,
                          # Ray runs its workers at nice 15 by default: beside any other busy process they then get
                          # a fraction of a core, and an input took longer under Ray than under the local engine,
                          # whose workers run at the caller's priority. A cluster joined by address keeps its own.
                          _system_config={"worker_niceness": 0})
        else:
            kwargs["address"] = self.address
        if ray.is_initialized():  # a caller (a test, a notebook) already holds a Ray connection: use it
            self._started = False
        else:
            try:
                ray.init(runtime_env=runtime_env, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as exc:
                where = f"the Ray cluster at {self.address}" if self.address else "a local Ray instance"
                raise DlreconError(f"cannot start or reach {where}: {_one_line(exc)}") from None
            self._started = True
        self._ray = ray
        return self

    def __exit__(self, *exc) -> None:
        if self._started:
            self._ray.shutdown()

    def capacity(self) -> int:
        """Jobs at once: the cluster's CPUs over the job's, at most `workers` when set."""
        total = int(self._ray.cluster_resources().get("CPU", 1))
        n = max(1, total // max(1, self.resources.cpus))
        return min(n, self.workers) if self.workers > 0 else n

    def remote(self, fn: Callable, cpus: Optional[float] = None, fresh_process: bool = True):
        r = self.resources
        opts: dict[str, Any] = dict(num_cpus=r.cpus if cpus is None else cpus, num_gpus=r.gpus,
                                    max_retries=self.retries, retry_exceptions=False,
                                    runtime_env={"env_vars": r.thread_env()})
        if fresh_process:
            opts["max_calls"] = 1  # one job per worker process, like LocalEngine
        if r.memory_mb:
            opts["memory"] = r.memory_mb * 2**20
        return self._ray.remote(**opts)(fn)

    def map(self, fn: JobFn, jobs: Sequence[Job]) -> Iterator[Outcome]:
        ray = self._ray
        task = self.remote(fn)
        limit = self.capacity()
        waiting = list(enumerate(jobs))[::-1]
        running: dict[Any, int] = {}
        while waiting or running:
            while waiting and len(running) < limit:
                i, job = waiting.pop()
                running[task.remote(job)] = i
            done, _ = ray.wait(list(running), num_returns=1)
            i = running.pop(done[0])
            try:
                yield i, ray.get(done[0]), None
            except ray.exceptions.RayTaskError as exc:  # the job raised: its own error, not the worker's death
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                yield i, None, _one_line(cause)
            except ray.exceptions.RayError as exc:  # worker died more often than `retries`, node lost, ...
                yield i, None, f"{type(exc).__name__}: the task's worker died {self.retries + 1} times " \
                               f"(killed, out of memory or node lost)"


def ray_frame_executor(chunk: int = 4, window: int = 0, retries: int = 3):
    """A precompute frame executor (dlrecon.semantics.batch.frame_executor) that runs runs of `chunk`
    consecutive frames as Ray tasks of one CPU each, at most `window` at once (0: twice the cluster's CPUs),
    and yields their results in frame order. The caller must be connected to Ray (a task of RayEngine is).
    The ingest folder and the stage's output folder must be visible at the same path on every node."""
    ray = import_ray()
    from dlrecon.semantics.batch import run_frames

    task = ray.remote(num_cpus=1, max_retries=retries, retry_exceptions=False)(run_frames)

    def execute(args: tuple, indices: Sequence[int]) -> Iterator:
        indices = list(indices)
        runs = [indices[k:k + chunk] for k in range(0, len(indices), chunk)]
        limit = window or max(2, 2 * int(ray.cluster_resources().get("CPU", 1)))
        args_ref = ray.put(args)
        refs: list = []
        nxt = 0
        for k in range(len(runs)):
            while nxt < len(runs) and nxt < k + limit:  # keep a bounded window of runs in flight
                refs.append(task.remote(args_ref, runs[nxt]))
                nxt += 1
                execute.tasks += 1
            try:
                results = ray.get(refs[k])
            except ray.exceptions.RayTaskError as exc:
                cause = exc.cause if getattr(exc, "cause", None) is not None else exc
                raise DlreconError(f"precompute: frames {runs[k][0]}-{runs[k][-1]} failed on the cluster: "
                                   f"{_one_line(cause)}") from None
            refs[k] = None  # drop the reference: the frames' arrays leave the object store
            yield from results

    execute.tasks = 0  # tasks submitted so far (a caller's record that the frames went to the cluster)
    return execute
