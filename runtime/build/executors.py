"""Executors for offline work (map building): the same task functions in-process, on a local
process pool, or on a Ray cluster. Not a scheduler: the pool and Ray do the scheduling; this
module gives them one interface, retries and progress.

* ``workers == 1``: :class:`SerialExecutor`, in this process (no start-up, easiest to debug); not with
  ``executor="ray"``, where it is the local Ray's one CPU.
* ``executor="local"`` (the default, no extra): :class:`PoolExecutor`, a
  ``concurrent.futures.ProcessPoolExecutor`` of ``workers`` processes started with ``forkserver``
  (``spawn`` where there is none): a worker never inherits the driver's threads or locks.
* ``executor="ray"`` (extra ``[cluster]``): :class:`RayExecutor`; ``address=None`` starts a local
  Ray with ``workers`` CPUs, ``"auto"`` or ``"ray://..."``/``"HOST:PORT"`` joins a running cluster.

A task is ``Task(name, fn, args)``: ``fn`` a module-level function (importable by name in the
worker), ``args`` small (paths, ids, config dataclasses): large arrays travel through files the
task reads itself (map building's work directory, :mod:`hierloc.build.graph`), which the page cache
shares between the processes of one machine, not through pickles per task. ``run`` returns the
results in task order, whatever order they finished in.

Every worker runs with one thread each for OpenCV, BLAS/OpenMP and numba (:func:`single_threaded`)
so that N workers use N cores. Each call of a task seeds numpy's and OpenCV's global generators
from the task's name (:func:`task_seed`), so a task that draws random numbers draws the same ones
on any executor.

Failures: a task that raises is tried ``retries`` more times, then the stage stops with a
:class:`TaskError` naming the task (an image or a pair) and the error; a ``ValueError`` (bad input:
the same every time) stops it at once. A worker that dies (killed,
out of memory) breaks the pool: the pool is rebuilt and the tasks it was running are submitted
again; Ray reports a dead worker for its task, which is submitted again the same way. Every retry
is logged with the task's name and counted in :attr:`Executor.retried`.

Testing hook: ``HIERLOC_TASK_FAULT="raise:NAME"`` makes the task called ``NAME`` raise,
``"exit:NAME"`` makes the process running it exit at once (a killed worker; with the serial
executor, a killed build); a ``*`` at the end of NAME matches a prefix; ``"...@FILE"`` fires only
while FILE does not exist and creates it (a fault that happens once).
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..log import get_logger
from ..threads import usable_cores

logger = get_logger("executors")

EXECUTORS = ("local", "ray")
FAULT_ENV = "HIERLOC_TASK_FAULT"
# Environment of a worker: one thread per library, so that N workers use N cores.
THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}


class TaskError(ValueError):
    """A task failed after its retries, or on bad input (the message names the task). A
    ValueError, so that the command lines report it in one line (:func:`hierloc.cli.run.run_command`)."""


@dataclass(frozen=True)
class Task:
    name: str  # what the task works on, for messages: "features:IMAGE", "match:IMAGE_A|IMAGE_B"
    fn: Callable
    args: tuple = ()


def task_seed(name: str) -> int:
    """A task's seed: from its name only, never from the worker or the order of execution."""
    return int.from_bytes(hashlib.sha256(name.encode("utf-8")).digest()[:4], "little") & 0x7FFFFFFF  # cv2 takes a C int


def single_threaded() -> None:
    """One thread each for OpenCV, BLAS/OpenMP and numba in this process (a worker)."""
    for key, value in THREAD_ENV.items():
        os.environ.setdefault(key, value)
    import cv2
    from threadpoolctl import threadpool_limits

    cv2.setNumThreads(1)
    threadpool_limits(1)
    try:
        import numba

        numba.set_num_threads(1)
    except (ImportError, ValueError):  # numba absent, or its thread pool fixed already
        pass


def _fault(name: str, spec: str | None) -> str | None:
    """The fault ``spec`` (``HIERLOC_TASK_FAULT`` as the driver saw it) asks for this task: None,
    ``"raise"`` or ``"exit"``."""
    if not spec:
        return None
    spec, _, once_file = spec.partition("@")
    kind, _, pattern = spec.partition(":")
    matches = name.startswith(pattern[:-1]) if pattern.endswith("*") else name == pattern
    if kind not in ("raise", "exit") or not matches:
        return None
    if once_file:
        try:
            with open(once_file, "x"):
                pass
        except FileExistsError:
            return None
    return kind


def call_task(name: str, fn: Callable, args: tuple, fault_spec: str | None = None) -> Any:
    """Run one task as a worker does: seeded from its name, with the testing hook (``fault_spec``:
    the driver's ``HIERLOC_TASK_FAULT``, passed along: a forkserver's workers do not see the
    driver's environment as it is now)."""
    import cv2
    import numpy as np

    fault = _fault(name, fault_spec)
    if fault == "exit":
        os._exit(17)  # as a process killed by the OOM killer would, without a Python exception
    if fault is not None:
        raise RuntimeError(f"fault injected by {FAULT_ENV}")
    seed = task_seed(name)
    np.random.seed(seed)
    cv2.setRNGSeed(seed)
    return fn(*args)


def _status_mb(field: bytes) -> float | None:
    """A ``/proc/self/status`` memory field (``VmHWM``, ``VmRSS``) in MB; None off Linux."""
    try:
        with open("/proc/self/status", "rb") as status:
            for line in status:
                if line.startswith(field + b":"):
                    return int(line.split()[1]) / 1024.0  # kB
    except (OSError, ValueError, IndexError):
        pass
    return None


def peak_rss_mb() -> float:
    """This process's peak resident memory (MB): Linux's ``VmHWM``, the high-water mark of this
    program's own memory. ``getrusage``'s ``ru_maxrss`` is the fallback (other systems) only:
    Linux carries it over fork and exec, so a child started by a large parent reported the
    parent's size (issue 29: a 10,000-keyframe serve "peaked" at 2.65 GB, the benchmark's parent
    holding the padded map; its own peak was 0.65 GB)."""
    peak = _status_mb(b"VmHWM")
    if peak is not None:
        return peak
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # kB on Linux


def resident_mb() -> float:
    """This process's resident memory now (MB; ``VmRSS``, memory-mapped map pages read so far
    included); the peak where the system has no ``/proc``."""
    now = _status_mb(b"VmRSS")
    return now if now is not None else peak_rss_mb()


def _measured_call(name: str, fn: Callable, args: tuple, fault_spec: str | None = None) -> tuple:
    """``call_task`` -> (result, (seconds, CPU seconds), the worker's peak RSS in MB): what the
    stats report. CPU seconds do not count the time a loaded machine kept the task waiting."""
    started, cpu = time.perf_counter(), time.process_time()
    value = call_task(name, fn, args, fault_spec)
    return value, (time.perf_counter() - started, time.process_time() - cpu), peak_rss_mb()


@dataclass
class _Progress:
    """Progress over a stage's tasks with rate and ETA: a redrawn line on a terminal, else a log
    line every ``every`` tasks (about 10 per stage)."""

    label: str
    total: int
    enabled: bool = True
    done: int = 0
    start: float = field(default_factory=time.perf_counter)

    def __post_init__(self):
        self.tty = sys.stderr.isatty()
        self.every = max(1, math.ceil(self.total / 10))

    def update(self, step: int = 1) -> None:
        self.done += step
        if not self.enabled or self.total == 0:
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        eta = (self.total - self.done) / rate if rate > 0 else float("nan")
        text = f"{self.label}: {self.done}/{self.total} tasks, {rate:.1f}/s, {elapsed:.0f} s, ETA {eta:.0f} s"
        if self.tty:
            width = 24
            filled = width * self.done // self.total
            end = "\n" if self.done >= self.total else ""
            print(
                f"\r{self.label}: [{'#' * filled}{'.' * (width - filled)}] {text[len(self.label) + 2 :]}",
                end=end,
                file=sys.stderr,
                flush=True,
            )
        elif self.done >= self.total or self.done % self.every < step:
            logger.info("%s", text)


class Executor:
    """Runs a stage's tasks: ``run(label, tasks) -> results in task order``."""

    kind = "serial"

    def __init__(self, workers: int = 1, retries: int = 2, progress: bool = True):
        self.workers = int(workers)
        self.retries = int(retries)
        self.progress = progress
        self.retried: list[str] = []  # "NAME (why)" per retry, for the build's stats
        self.task_seconds: dict[str, float] = {}  # per stage label, the tasks' own seconds summed
        self.task_cpu_seconds: dict[str, float] = {}  # and their CPU seconds
        self.worker_peak_rss_mb = 0.0

    def describe(self) -> dict:
        return {"executor": self.kind, "workers": self.workers}

    def report(self) -> dict:
        """What the build's stats record of the run: the tasks' own seconds per stage, the workers'
        peak memory, the retries."""
        out = {f"task_seconds_{label}": round(seconds, 3) for label, seconds in self.task_seconds.items()}
        out.update({f"task_cpu_seconds_{label}": round(seconds, 3) for label, seconds in self.task_cpu_seconds.items()})
        out["worker_peak_rss_mb"] = round(self.worker_peak_rss_mb, 1)
        if self.retried:
            out["tasks_retried"] = list(self.retried)
        return out

    def run(self, label: str, tasks: list[Task]) -> list:
        results: list = [None] * len(tasks)
        if not tasks:
            return results
        bar = _Progress(label, len(tasks), self.progress)
        failures = [0] * len(tasks)
        pending = list(range(len(tasks)))
        while pending:
            retry = []
            for index, outcome in self._submit(tasks, pending):
                kind, value = outcome
                if kind == "ok":
                    results[index], (seconds, cpu), rss = value
                    self.task_seconds[label] = self.task_seconds.get(label, 0.0) + seconds
                    self.task_cpu_seconds[label] = self.task_cpu_seconds.get(label, 0.0) + cpu
                    self.worker_peak_rss_mb = max(self.worker_peak_rss_mb, rss)
                    bar.update()
                    continue
                task = tasks[index]
                if kind == "died":  # the worker died under the task: not the task's own error
                    why = f"its worker died ({value})"
                else:
                    why = f"{type(value).__name__}: {value}"
                failures[index] += 1
                # Bad input (a ValueError: a wrong image size, an unreadable file) fails the same way
                # every time: reported at once, not retried.
                if failures[index] > self.retries or (kind == "error" and isinstance(value, ValueError)):
                    tries = f"failed {failures[index]} times; last" if failures[index] > 1 else "failed"
                    raise TaskError(f"{label}: task {task.name} {tries}: {why}") from (value if isinstance(value, BaseException) else None)
                logger.warning("%s: task %s failed (%s); retrying (%d of %d)", label, task.name, why, failures[index], self.retries)
                self.retried.append(f"{task.name} ({why})")
                retry.append(index)
            pending = sorted(retry)
        return results

    def _submit(self, tasks: list[Task], indices: list[int]):
        """Yields ``(index, ("ok", result) | ("error", exception) | ("died", why))``."""
        for index in indices:
            task = tasks[index]
            try:
                yield index, ("ok", _measured_call(task.name, task.fn, task.args, os.environ.get(FAULT_ENV)))
            except Exception as error:  # noqa: BLE001 (a task's own error is retried, then reported by name)
                yield index, ("error", error)

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()


class SerialExecutor(Executor):
    """Every task in this process, one after the other (``workers == 1``)."""


def _pool_context():
    import multiprocessing

    methods = multiprocessing.get_all_start_methods()
    return multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")


# Also what a script without ``if __name__ == "__main__":`` gets: each worker imports the script
# and starts a build of its own, which multiprocessing refuses.
_BROKEN_POOL = (
    "the process pool broke: a worker was killed or ran out of memory; a script that builds with "
    "workers > 1 needs its code under if __name__ == '__main__':"
)


class PoolExecutor(Executor):
    """A local ``ProcessPoolExecutor`` (forkserver/spawn) of ``workers`` single-threaded processes."""

    kind = "local"

    def __init__(self, workers: int, retries: int = 2, progress: bool = True):
        super().__init__(workers, retries, progress)
        self._pool = None
        self.pool_rebuilds = 0
        self._abort = False  # stopped (SIGTERM, Ctrl-C, an error): the workers are killed, not waited for
        self._previous_sigterm = None

    def _get_pool(self):
        from concurrent.futures import ProcessPoolExecutor

        if self._pool is None:
            self._pool = ProcessPoolExecutor(self.workers, mp_context=_pool_context(), initializer=single_threaded)
            self._catch_sigterm()
        return self._pool

    def _catch_sigterm(self) -> None:
        """SIGTERM (systemd, kill) ends the build through Python, so that :meth:`close` stops the
        workers, the forkserver and the resource tracker (killed outright, they would live on).
        Only from the main thread, and only where nobody else handles SIGTERM."""
        import signal
        import threading

        if threading.current_thread() is not threading.main_thread() or self._previous_sigterm is not None:
            return
        if signal.getsignal(signal.SIGTERM) not in (signal.SIG_DFL, None):
            return

        def terminate(signum, frame):
            self._abort = True
            raise SystemExit(128 + signum)

        self._previous_sigterm = signal.signal(signal.SIGTERM, terminate)

    def _submit(self, tasks, indices):
        try:
            yield from self._submit_pool(tasks, indices)
        except BaseException:
            self._abort = True
            raise

    def _submit_pool(self, tasks, indices):
        from concurrent.futures import FIRST_COMPLETED, wait
        from concurrent.futures.process import BrokenProcessPool

        pool = self._get_pool()
        # One task in flight per worker: when a worker dies, the pool fails every future in flight,
        # so only the tasks that were running are retried for it (and 100,000 tasks are not queued at once).
        window = self.workers
        queue = list(indices)
        running: dict = {}
        broken = False
        while queue or running:
            while queue and len(running) < window and not broken:
                index = queue.pop(0)
                task = tasks[index]
                try:
                    running[pool.submit(_measured_call, task.name, task.fn, task.args, os.environ.get(FAULT_ENV))] = index
                except BrokenProcessPool:
                    queue.insert(0, index)
                    broken = True
            if not running:
                break
            done, _ = wait(running, return_when=FIRST_COMPLETED)
            for future in done:
                index = running.pop(future)
                error = future.exception()
                if error is None:
                    yield index, ("ok", future.result())
                elif isinstance(error, BrokenProcessPool):
                    broken = True
                    yield index, ("died", _BROKEN_POOL)
                else:
                    yield index, ("error", error)
            if broken and not running:
                # Every future of a broken pool fails; those not yet started are not to blame:
                # they go back to the queue without counting as failures.
                self._pool.shutdown(wait=True, cancel_futures=True)
                self._pool = None
                self.pool_rebuilds += 1
                logger.warning("the process pool broke (a worker died); starting a new one")
                pool = self._get_pool()
                broken = False
        return

    def close(self) -> None:
        if self._pool is not None:
            if self._abort:
                stop_pool(self._pool)
            else:
                self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._previous_sigterm is not None:
            import signal

            signal.signal(signal.SIGTERM, self._previous_sigterm)
            self._previous_sigterm = None


def stop_pool(pool) -> None:
    """Stop a ``ProcessPoolExecutor`` now: its workers killed (a task is not waited for), then
    the forkserver and the resource tracker that started with it (both restart on demand)."""
    import multiprocessing.forkserver
    import multiprocessing.resource_tracker

    processes = list((getattr(pool, "_processes", None) or {}).values())
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=2.0)
        if process.is_alive():
            process.kill()
            process.join(timeout=1.0)
    pool.shutdown(wait=False, cancel_futures=True)
    for stop in (multiprocessing.forkserver._forkserver._stop, multiprocessing.resource_tracker._resource_tracker._stop):
        try:
            stop()
        except (OSError, ChildProcessError, AttributeError):
            pass
    logger.info("stopped: %d worker(s) ended, the forkserver and the resource tracker with them", len(processes))


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ValueError('--executor ray needs Ray: pip install "hierloc[cluster]" (or pip install "ray==2.60.0")') from None
    return ray


class RayExecutor(Executor):
    """The tasks as Ray tasks (one CPU each); ``address=None`` starts a local Ray of ``workers`` CPUs."""

    kind = "ray"

    def __init__(self, workers: int, address: str | None = None, retries: int = 2, progress: bool = True):
        super().__init__(workers, retries, progress)
        ray = _import_ray()
        self.address = address
        self._started = False
        if not ray.is_initialized():
            options: dict = {"runtime_env": {"env_vars": dict(THREAD_ENV)}, "include_dashboard": False, "logging_level": "WARNING"}
            if address:
                check_ray_address(address)  # ray.init waits forever for a cluster that is not there
            try:
                if address:
                    ray.init(address=address, **options)
                else:
                    ray.init(num_cpus=self.workers, **options)
            except (ConnectionError, RuntimeError, ValueError, TimeoutError) as error:
                where = f"--ray-address {address}" if address else "--executor ray (a local Ray)"
                raise ValueError(
                    f"{where}: Ray did not start: {str(error).splitlines()[0] if str(error) else type(error).__name__}"
                ) from None
            self._started = True
        if address:
            self.workers = int(ray.cluster_resources().get("CPU", self.workers))
        # Ray's own retries (max_retries) would hide which task was retried: retried here instead.
        self._remote = ray.remote(num_cpus=1, max_retries=0)(_ray_call)

    def _submit(self, tasks, indices):
        ray = _import_ray()
        window = max(4 * self.workers, 16)
        queue = list(indices)
        running: dict = {}
        while queue or running:
            while queue and len(running) < window:
                index = queue.pop(0)
                task = tasks[index]
                running[self._remote.remote(task.name, task.fn, task.args, os.environ.get(FAULT_ENV))] = index
            done, _ = ray.wait(list(running), num_returns=1)
            for ref in done:
                index = running.pop(ref)
                try:
                    yield index, ("ok", ray.get(ref))
                except ray.exceptions.RayTaskError as error:
                    yield index, ("error", getattr(error, "cause", None) or error)
                except (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError, ray.exceptions.ObjectLostError) as error:
                    yield index, ("died", type(error).__name__)

    def close(self) -> None:
        if self._started:
            import ray

            ray.shutdown()
            self._started = False


#: seconds to wait for a Ray cluster's address to answer before refusing it
RAY_CONNECT_TIMEOUT_S = 10.0


def check_ray_address(address: str, timeout_s: float | None = None) -> None:
    """Refuse, within ``timeout_s``, a ``HOST:PORT`` (or ``ray://HOST:PORT``) that nothing answers
    on: a TCP connection to it must open (``auto`` is Ray's own lookup of a local cluster)."""
    import socket

    timeout_s = RAY_CONNECT_TIMEOUT_S if timeout_s is None else timeout_s
    if address == "auto" or address == "local":
        return
    target = address.split("://", 1)[1] if "://" in address else address
    host, _, port = target.rpartition(":")
    if not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ValueError(f"--ray-address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            pass
    except socket.timeout:
        raise ValueError(f"--ray-address {address}: no answer within {timeout_s:g} s; is the Ray cluster running and reachable?") from None
    except OSError as error:
        raise ValueError(
            f"--ray-address {address}: cannot connect ({error.strerror or error}); is the Ray cluster running there?"
        ) from None


def _ray_call(name, fn, args, fault_spec):
    single_threaded()
    return _measured_call(name, fn, args, fault_spec)


def make_executor(executor: str = "local", workers: int | None = None, address: str | None = None, retries: int = 2, progress: bool = True):
    """The executor for ``--executor``/``--workers``/``--ray-address`` (``workers`` None: every core)."""
    check_options(executor, workers, address)
    workers = usable_cores() if workers is None else int(workers)
    if executor == "ray":
        return RayExecutor(workers, address, retries, progress)
    if workers == 1:
        return SerialExecutor(1, retries, progress)
    return PoolExecutor(workers, retries, progress)


def check_options(executor: str, workers: int | None, address: str | None) -> None:
    if executor not in EXECUTORS:
        raise ValueError(f"--executor: must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if workers is not None and int(workers) < 1:
        raise ValueError(f"--workers: must be >= 1, got {workers}")
    if address and executor != "ray":
        raise ValueError("--ray-address needs --executor ray")


def add_executor_arguments(parser, work: bool = True) -> None:
    """``--workers``, ``--executor``, ``--ray-address`` (and ``--work``) of the map verbs."""
    parser.add_argument(
        "--workers",
        type=int,
        default=None,
        help="worker processes (default: every core this process may use; 1: in-process; with --executor ray: the local Ray's "
        "CPUs, 1 included; refused with --ray-address, the cluster's own)",
    )
    parser.add_argument(
        "--executor", default="local", choices=EXECUTORS, help="local: a process pool (default); ray: Ray (extra [cluster])"
    )
    parser.add_argument("--ray-address", default=None, help="join this Ray cluster (auto: the running one; default: start a local Ray)")
    if work:
        parser.add_argument(
            "--work", default=None, help="keep each finished task's result here: a build started again with it redoes only what is missing"
        )


def executor_options(args) -> dict:
    """The keyword arguments of ``build_map`` / ``import_colmap`` from those options (checked
    before any input is read)."""
    check_options(args.executor, args.workers, args.ray_address)
    return {"workers": args.workers, "executor": args.executor, "ray_address": args.ray_address}
