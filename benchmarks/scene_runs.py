"""Shared by the per-scene oracle benchmarks: resumable JSON lines, one row per (object, placement)."""

import functools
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


def scene_rows(path: Path) -> list[dict]:
    """The rows of `path` that ran (a scene that raised is a row with an "error", reported here and left out)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    failed = [r for r in rows if r.get("error")]
    for r in failed:
        print(f"{path}: {r['object']} #{r['placement']} left out: {r['error']}", file=sys.stderr)
    return [r for r in rows if not r.get("error")]


def _recorded(task: Callable, args: tuple) -> dict:
    """task(args), or the row of a scene that raised: its object and placement (args[0], args[1]) and the
    error, so the run goes on and a resume does not retry a mesh that cannot be built."""
    try:
        return task(args)
    except Exception as e:  # recorded in the row, never swallowed
        return {"object": args[0], "placement": args[1], "error": f"{type(e).__name__}: {e}"}


def run_scenes(task: Callable, tasks: list, out: Path, *, workers: int, describe: Callable[[dict], str]) -> None:
    """Runs `task(args)` for each args tuple (in worker processes when `workers` > 1) and appends each row
    to `out` as it finishes (fsync'd, so an interrupted run resumes), printing `describe(row)`, or the
    error of a scene that raised (its row records it; `scene_rows` leaves it out)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    recorded = functools.partial(_recorded, task)
    if workers > 1:
        from adadex_drake.process_pool import run_in_worker_processes
        results: Iterable = run_in_worker_processes(recorded, tasks, workers=workers, tasks_per_worker=4)
    else:
        results = (recorded(t) for t in tasks)
    with open(out, "a") as f:
        for row in results:
            f.write(json.dumps(row) + "\n")
            f.flush()
            os.fsync(f.fileno())
            print(f"{row['object']} #{row['placement']}: {row['error']}" if row.get("error") else describe(row),
                  file=sys.stderr)
