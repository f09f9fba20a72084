"""Shared by the per-scene oracle benchmarks: resumable JSON lines, one row per (object, placement)."""

import json
import os
import sys
from pathlib import Path
from typing import Callable, Iterable


def done_scenes(path: Path) -> set:
    """(object, placement) of the rows already in `path` (a torn last line is ignored)."""
    done = set()
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
                done.add((r["object"], r["placement"]))
            except (json.JSONDecodeError, KeyError):
                continue
    return done


def run_scenes(task: Callable, tasks: list, out: Path, *, workers: int, describe: Callable[[dict], str]) -> None:
    """Runs `task(args)` for each args tuple (in worker processes when `workers` > 1) and appends each row
    to `out` as it finishes (fsync'd, so an interrupted run resumes), printing `describe(row)`."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if workers > 1:
        from adadex_drake.process_pool import run_in_worker_processes
        results: Iterable = run_in_worker_processes(task, tasks, workers=workers, tasks_per_worker=4)
    else:
        results = (task(t) for t in tasks)
    with open(out, "a") as f:
        for row in results:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
            print(describe(row), file=sys.stderr)
