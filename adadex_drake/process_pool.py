"""Running independent tasks in worker processes that are replaced every few tasks, shared by the data
engine and the evaluation.

Why replaced: every station a task builds leaves ~30 MB behind in its process that gc does not free
(measured: the collector's RSS 743 -> 893 MB over 6 shards; the evaluation's single process reached 20 GB
after 638 trials and was killed by the kernel's OOM killer). So a worker runs at most `tasks_per_worker`
tasks, which bounds each process's memory for a few seconds of start-up per replacement.

How replaced: the tasks run in chunks of ``workers * tasks_per_worker``, a fresh pool per chunk, not with
`ProcessPoolExecutor`'s `max_tasks_per_child`: with it, Python 3.11's executor hangs for good once every
worker has reached its limit (CPython gh-115634; seen here twice, at exactly 2 x 20 shards with 2 workers).

Processes are spawned, not forked: Drake, VTK and torch hold threads and GL state that do not survive a
fork. Workers ignore Ctrl-C; on an interrupt (or the consumer closing the generator) this module stops the
processes it started, so their unfinished tasks are simply not yielded and a rerun redoes them. A worker
whose parent dies without that clean-up (SIGTERM, SIGKILL, a crash) exits within a second: an orphan
would go on writing results beside the rerun that redoes its task.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor, as_completed
from multiprocessing import get_context


def one_torch_thread():
    """A worker's initializer: one torch thread, since the workers are the parallelism (more threads
    would oversubscribe the cores)."""
    import torch
    torch.set_num_threads(1)


def _exit_when_orphaned(parent_pid: int, *, poll_s: float = 1.0, getppid=None, exit_process=None,
                        sleep=None, max_polls: int | None = None) -> None:
    """Polls the parent's pid every `poll_s` seconds and exits this process (status 1) once it changed (the
    parent died and the process was re-parented). The callables are injectable for tests."""
    import os
    import time
    getppid = getppid or os.getppid
    exit_process = exit_process or os._exit
    sleep = sleep or time.sleep
    polls = 0
    while max_polls is None or polls < max_polls:
        if getppid() != parent_pid:
            exit_process(1)
            return
        sleep(poll_s)
        polls += 1


def _ignore_sigint_then(initializer, initargs, parent_pid=None):
    import signal
    import threading
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid is not None:
        threading.Thread(target=_exit_when_orphaned, args=(parent_pid,), daemon=True,
                         name="exit-when-orphaned").start()
    if initializer is not None:
        initializer(*initargs)


def run_in_worker_processes(fn, tasks: list, *, workers: int, tasks_per_worker: int, initializer=None,
                            initargs: tuple = ()):
    """Yields fn(task) for every task, in the order they finish, from `workers` spawned processes, each
    replaced after `tasks_per_worker` tasks. `fn`, the tasks and `initializer` must be picklable (module
    level). An exception in fn propagates (the remaining tasks of its chunk are cancelled)."""
    if tasks_per_worker < 1 or workers < 1:
        raise ValueError(f"workers ({workers}) and tasks_per_worker ({tasks_per_worker}) must be >= 1")
    chunk = workers * tasks_per_worker
    for start in range(0, len(tasks), chunk):
        part = tasks[start:start + chunk]
        yield from _run_one_pool(fn, part, min(workers, len(part)), initializer, initargs)


def _run_one_pool(fn, tasks, workers, initializer, initargs):
    import os
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=get_context("spawn"),
                               initializer=_ignore_sigint_then, initargs=(initializer, initargs, os.getpid()))
    try:
        futures = [pool.submit(fn, t) for t in tasks]
        for f in as_completed(futures):
            yield f.result()
    except BaseException:  # KeyboardInterrupt, an error in fn, or the consumer closing the generator
        # The workers ignore SIGINT and would finish their task first: stop the processes this pool started.
        procs = list((getattr(pool, "_processes", None) or {}).values())
        pool.shutdown(wait=False, cancel_futures=True)
        for p in procs:
            if p.is_alive():
                p.terminate()
        for p in procs:
            p.join(timeout=10)
        raise
    pool.shutdown(wait=True)
