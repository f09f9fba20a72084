"""`run_in_worker_processes`: every task runs once, in worker processes replaced every few tasks, and an
error in a task reaches the caller."""

import os

import pytest

from adadex_drake.process_pool import _exit_when_orphaned, run_in_worker_processes


def _pid_and_square(x: int) -> tuple[int, int]:
    return os.getpid(), x * x


def _fail_on_three(x: int) -> int:
    if x == 3:
        raise RuntimeError("task 3 failed")
    return x


def test_workers_are_replaced_after_their_share_of_tasks():
    """5 tasks, 1 worker, 2 tasks per worker: three pools, so three processes, none of them this one."""
    out = list(run_in_worker_processes(_pid_and_square, list(range(5)), workers=1, tasks_per_worker=2))
    assert sorted(sq for _, sq in out) == [0, 1, 4, 9, 16]
    pids = {pid for pid, _ in out}
    assert len(pids) == 3 and os.getpid() not in pids


def test_two_workers_share_a_chunk():
    out = list(run_in_worker_processes(_pid_and_square, list(range(4)), workers=2, tasks_per_worker=2))
    assert sorted(sq for _, sq in out) == [0, 1, 4, 9]
    pids = {pid for pid, _ in out}
    assert len(pids) <= 2 and os.getpid() not in pids  # one pool of (at most) two worker processes


def test_an_error_in_a_task_propagates():
    with pytest.raises(RuntimeError, match="task 3 failed"):
        list(run_in_worker_processes(_fail_on_three, list(range(5)), workers=1, tasks_per_worker=5))


def test_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="tasks_per_worker"):
        list(run_in_worker_processes(_pid_and_square, [1], workers=1, tasks_per_worker=0))


def test_a_worker_exits_once_its_parent_is_gone():
    """The orphan watch (every worker runs it in a thread): it exits the process as soon as the parent pid
    changes, and never while the parent lives. Driven by injected callables, no real processes or clocks."""
    exits, sleeps = [], []
    parents = iter([100, 100, 100, 1])  # the parent dies after three polls (re-parented to pid 1)
    _exit_when_orphaned(100, poll_s=0.5, getppid=lambda: next(parents), exit_process=exits.append,
                        sleep=sleeps.append)
    assert exits == [1] and sleeps == [0.5, 0.5, 0.5]
    _exit_when_orphaned(100, getppid=lambda: 100, exit_process=exits.append, sleep=lambda s: None, max_polls=5)
    assert exits == [1]  # a living parent: no exit
