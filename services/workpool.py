"""Where a study's independent tasks run (a campaign's virtual runs, a validation's probes):
in this process, in worker processes on this machine (`--jobs N`), or on a Dask cluster
(`--cluster tcp://HOST:8786`). Campaign and validate hand their tasks to one WorkPool and
take them back as they finish; which pool runs them changes nothing in the results, since
each task builds its own seeded virtual lab.

A task's exception is raised where its result is taken (a bug, or a renderer that cannot
run, stops the study as it would in one process). A task whose worker died is different:
the local pool runs it once more in a new worker, then gives it up with the reason; a Dask
scheduler reschedules it itself (its `distributed.scheduler.allowed-failures`) and then
reports it lost. Either way the task comes back, as a value or as `lost`, never silently.
A local worker that dies between tasks is replaced when it is next given one, no attempt
counted.
"""

from __future__ import annotations

import multiprocessing
import os
import platform
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable, Hashable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from contextlib import contextmanager
from dataclasses import dataclass, field
from importlib import metadata
from typing import Any, Protocol

# What a result is computed with (the report's Software table and every study's JSON).
PACKAGES = ("fixlab", "numpy", "scipy", "sapien", "eclipse-zenoh", "matplotlib", "mcap",
            "opencv-python-headless")
ATTEMPTS = 2  # a task whose worker dies is run once more, then given up
INTERRUPT_WAIT_S = 60.0  # how long an interrupted run gets to close its session


def default_jobs() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


def package_versions() -> dict[str, str]:
    """Python's version and each of PACKAGES' (as installed where this runs)."""
    versions = {"python": platform.python_version()}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = "not installed"
    return versions


def describe_execution(execution: dict[str, Any]) -> str:
    """A study's execution (WorkPool.execution, with its seed) in a line."""
    versions = execution.get("versions", {})
    seed = f", seed {execution['seed']}" if execution.get("seed") is not None else ""
    return (f"with {execution.get('jobs')} jobs, {execution.get('cluster')} "
            f"({execution.get('workers')}){seed}; fixlab {versions.get('fixlab', '?')}, "
            f"Python {versions.get('python', '?')}")


@dataclass(frozen=True, slots=True)
class Finished:
    """A task back from the pool: its value, or why it was lost (its worker died;
    `interrupted`: stopped by Ctrl-C before it gave anything back)."""

    tag: Hashable
    value: Any = None
    lost: str = ""
    attempts: int = 1
    interrupted: bool = False


class WorkPool(Protocol):
    """Runs tasks (picklable callables with their arguments) and gives them back as they
    finish. `jobs`: how many run at once; `where`: "this process", "local" or the
    cluster's address."""

    jobs: int
    where: str

    def submit(self, tag: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        """Queue fn(*args); its Finished carries `tag`."""

    def pending(self) -> int:
        """Tasks submitted and not yet taken back."""

    def next_finished(self) -> Finished:
        """The next task to finish (waits for it); re-raises the task's exception."""

    def interrupt(self) -> list[Finished]:
        """Ask the running tasks to stop (Ctrl-C: a run closes its session as aborted) and
        give back what they returned; queued tasks are dropped."""

    def execution(self) -> dict[str, Any]:
        """How this pool runs tasks, for a study's JSON: jobs, cluster, versions."""

    def close(self) -> None:
        """Stop every worker this pool started."""


class InProcessPool:
    """Runs each task in this process, when it is taken back (`--jobs 1`, and the live
    lab's runs, whose Zenoh session cannot leave this process). Ctrl-C reaches the task
    itself."""

    jobs = 1
    where = "this process"

    def __init__(self) -> None:
        self._queue: deque[tuple[Hashable, Callable[..., Any], tuple[Any, ...]]] = deque()

    def submit(self, tag: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        self._queue.append((tag, fn, args))

    def pending(self) -> int:
        return len(self._queue)

    def next_finished(self) -> Finished:
        tag, fn, args = self._queue.popleft()
        return Finished(tag, fn(*args))

    def interrupt(self) -> list[Finished]:
        self._queue.clear()  # the running task, if any, had the interrupt itself
        return []

    def execution(self) -> dict[str, Any]:
        return {"jobs": 1, "cluster": "local", "workers": "this process",
                "versions": package_versions()}

    def close(self) -> None:
        self._queue.clear()


# --- worker processes on this machine ---------------------------------------------------


class _WorkerState:
    """In a worker process: whether a task runs (Ctrl-C is for a task, not for the
    worker's wait between tasks)."""

    running = False


def _on_interrupt(_signum: int, _frame: object) -> None:
    if _WorkerState.running:
        raise KeyboardInterrupt


def _worker_started(study_pid: int) -> None:
    """A worker's start: out of the terminal's process group (Ctrl-C and Ctrl-Z go to the
    study, which decides what its workers do), and gone when the study is."""
    import psutil

    os.setpgrp()
    signal.signal(signal.SIGINT, _on_interrupt)
    if hasattr(signal, "SIGTSTP"):
        signal.signal(signal.SIGTSTP, signal.SIG_IGN)
    study = psutil.Process(study_pid)

    def watch() -> None:
        # Not the parent (the forkserver, which lives as long as its children do): the
        # study itself, by pid and start time.
        while study.is_running() and study.status() != psutil.STATUS_ZOMBIE:
            threading.Event().wait(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="study-watch", daemon=True).start()


def _run_task(fn: Callable[..., Any], args: tuple[Any, ...]) -> Any:
    _WorkerState.running = True
    try:
        return fn(*args)
    finally:
        _WorkerState.running = False


@dataclass
class _Task:
    tag: Hashable
    fn: Callable[..., Any]
    args: tuple[Any, ...]
    attempts: int = 0


@dataclass
class _Slot:
    """One worker process (a ProcessPoolExecutor of one, so that a worker's death is
    known to be its task's) and the task it runs."""

    executor: ProcessPoolExecutor
    pid: Future[int]
    task: _Task | None = None
    future: Future[Any] | None = None
    lost: list[str] = field(default_factory=list)


def _context() -> multiprocessing.context.BaseContext:
    # A fresh interpreter per worker: never a fork of a process with threads (Zenoh's,
    # OpenCV's) or a SAPIEN device.
    method = "forkserver" if "forkserver" in multiprocessing.get_all_start_methods() else "spawn"
    return multiprocessing.get_context(method)


class ProcessPool:
    """`jobs` worker processes on this machine, each running one task at a time."""

    where = "local"

    def __init__(self, jobs: int) -> None:
        if jobs < 1:
            raise ValueError(f"--jobs must be at least 1, not {jobs}")
        self.jobs = jobs
        self._slots = [self._slot() for _ in range(jobs)]
        self._queue: deque[_Task] = deque()
        self._ready: deque[Finished] = deque()

    def _slot(self) -> _Slot:
        executor = ProcessPoolExecutor(max_workers=1, mp_context=_context(),
                                       initializer=_worker_started,
                                       initargs=(os.getpid(),))
        return _Slot(executor, executor.submit(os.getpid))

    def submit(self, tag: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        self._queue.append(_Task(tag, fn, args))

    def pending(self) -> int:
        return len(self._queue) + len(self._ready) + sum(s.task is not None for s in self._slots)

    def _start(self) -> None:
        for index, slot in enumerate(self._slots):
            if slot.task is not None or not self._queue:
                continue
            task = self._queue[0]
            try:
                future = slot.executor.submit(_run_task, task.fn, task.args)
            except BrokenProcessPool:
                # Its worker died while idle (killed, out of memory): no task of its was
                # lost, so nothing counts against this one, which a new worker takes.
                slot.executor.shutdown(wait=False, cancel_futures=True)
                slot = self._slots[index] = self._slot()
                future = slot.executor.submit(_run_task, task.fn, task.args)
            self._queue.popleft()
            task.attempts += 1
            slot.task, slot.future = task, future

    def next_finished(self) -> Finished:
        while not self._ready:
            self._start()
            busy = {s.future: s for s in self._slots if s.future is not None}
            if not busy:
                raise LookupError("no task is pending")
            done, _ = wait(busy, return_when=FIRST_COMPLETED)
            for future in done:
                self._take(busy[future], future)
        return self._ready.popleft()

    def _take(self, slot: _Slot, future: Future[Any]) -> None:
        task = slot.task
        assert task is not None
        slot.task = slot.future = None
        try:
            value = future.result()
        except BrokenProcessPool:
            self._replace(slot, task)
            return
        self._ready.append(Finished(task.tag, value, attempts=task.attempts))

    def _replace(self, slot: _Slot, task: _Task) -> None:
        """A new worker in the slot; the dead worker's task runs again, or is given up."""
        pid = slot.pid.result() if slot.pid.done() and not slot.pid.exception() else None
        died = f"its worker process{f' (pid {pid})' if pid else ''} died"
        slot.executor.shutdown(wait=False, cancel_futures=True)
        self._slots[self._slots.index(slot)] = self._slot()
        if task.attempts < ATTEMPTS:
            print(f"fixlab: {task.tag}: {died}; running it again", file=sys.stderr, flush=True)
            self._queue.appendleft(task)
        else:
            self._ready.append(Finished(
                task.tag, lost=f"{died}, {task.attempts} times (killed, or out of memory)",
                attempts=task.attempts))

    def interrupt(self) -> list[Finished]:
        self._queue.clear()
        busy = [s for s in self._slots if s.future is not None]
        for slot in busy:
            try:
                os.kill(slot.pid.result(timeout=5.0), signal.SIGINT)
            except (OSError, TimeoutError, BrokenProcessPool):
                continue
        back = list(self._ready)
        self._ready.clear()
        futures = {s.future: s for s in busy if s.future is not None}
        done, _ = wait(futures, timeout=INTERRUPT_WAIT_S)
        for future in futures:
            slot = futures[future]
            task = slot.task
            assert task is not None
            slot.task = slot.future = None
            if future in done and future.exception() is None:
                back.append(Finished(task.tag, future.result(), attempts=task.attempts))
            else:
                back.append(Finished(task.tag, lost="its worker gave nothing back",
                                     attempts=task.attempts, interrupted=True))
        return back

    def execution(self) -> dict[str, Any]:
        return {"jobs": self.jobs, "cluster": "local",
                "workers": f"{self.jobs} processes, {_context().get_start_method()}",
                "versions": package_versions()}

    def close(self) -> None:
        if any(s.future is not None for s in self._slots):  # a study stopped by an error
            self.interrupt()
        self._queue.clear()
        for slot in self._slots:
            slot.executor.shutdown(wait=True, cancel_futures=True)


# --- a Dask cluster -------------------------------------------------------------------------


class DaskPool:
    """Tasks sent to a Dask distributed scheduler (`distributed` is imported only here).
    `jobs` (None: every worker thread the cluster has) bounds what is in flight."""

    def __init__(self, address: str, jobs: int | None = None) -> None:
        import distributed

        # distributed is untyped where this uses it: its objects are Any here.
        dask: Any = distributed
        self.where = address
        self._client: Any = dask.Client(address, timeout="20s")
        threads = sum(self._client.nthreads().values())
        if threads == 0:
            self._client.close()
            raise RuntimeError(f"the Dask scheduler at {address} has no workers")
        self.jobs = jobs or threads
        self._completed: Any = dask.as_completed()
        self._tags: dict[str, Hashable] = {}
        self._futures: dict[str, Any] = {}

    def submit(self, tag: Hashable, fn: Callable[..., Any], *args: Any) -> None:
        future = self._client.submit(fn, *args, pure=False)
        self._tags[future.key] = tag
        self._futures[future.key] = future
        self._completed.add(future)

    def pending(self) -> int:
        return len(self._tags)

    def next_finished(self) -> Finished:
        from distributed import KilledWorker

        if not self._tags:
            raise LookupError("no task is pending")
        future = next(self._completed)
        tag = self._tags.pop(future.key)
        self._futures.pop(future.key)
        try:
            return Finished(tag, future.result())
        except KilledWorker as exc:
            return Finished(tag, lost=f"the cluster lost it: {exc}")

    def interrupt(self) -> list[Finished]:
        # A task running on a Dask worker cannot be interrupted: cancelled, its run is lost.
        self._client.cancel(list(self._futures.values()))
        back = [Finished(tag, lost="its task on the cluster was cancelled", interrupted=True)
                for tag in self._tags.values()]
        self._tags.clear()
        self._futures.clear()
        return back

    def execution(self) -> dict[str, Any]:
        versions = self._client.run(package_versions)
        return {"jobs": self.jobs, "cluster": self.where,
                "workers": f"{len(versions)} Dask workers",
                "versions": package_versions(), "worker_versions": versions}

    def close(self) -> None:
        if self._futures:
            self._client.cancel(list(self._futures.values()))
        self._client.close()


@contextmanager
def open_pool(jobs: int | None = None, cluster: str | None = None) -> Iterator[WorkPool]:
    """The pool a study's `--jobs`/`--cluster` ask for (jobs None: every core here, or
    every worker thread of the cluster), closed (its workers stopped) when done."""
    pool: WorkPool
    if cluster:
        pool = DaskPool(cluster, jobs)
    else:
        jobs = default_jobs() if jobs is None else jobs
        pool = InProcessPool() if jobs == 1 else ProcessPool(jobs)
    try:
        yield pool
    finally:
        pool.close()


def each_finished(pool: WorkPool) -> Iterator[Finished]:
    """Every task as it finishes, until none is pending (tasks may be submitted meanwhile)."""
    while pool.pending():
        yield pool.next_finished()
