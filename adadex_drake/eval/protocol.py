"""The evaluation protocol: trials, their seeds, running them in worker processes or on Ray, resuming.

A trial is (method, split, object, trial index). Its seed is derived from the command's seed, the object
and the trial index ONLY (`trial_seed`), never from the method: every method meets the same object
placement (``scenario.seed``) and the same camera noise (``scenario.point_cloud.seed``) in trial i of an
object, so methods are compared on paired trials. The seed also seeds the method's own randomness (the
proposer's candidates, the adapter's sampling; `MethodContext.seed`). A trial builds its own pipeline
from that seed in whatever process runs it, so its result does not depend on the worker, the order or
whether it ran in a process pool or on Ray.

Results are appended, one JSON line per finished trial, to ``OUT/trials.jsonl`` by the main process
(flushed and fsynced after each line). On restart `TrialLog.load` drops lines that do not parse (the
truncated last line of an interrupted write), rewriting the file without them, and the trials already in
the log are skipped: stopping with Ctrl-C at any time and running the same command again finishes the
evaluation. ``OUT/config.json`` keeps the settings that make trials comparable (seed, contact model,
scenario, weights, closed-loop settings); resuming with different ones is refused.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import socket
import sys
import time
import traceback
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from adadex_drake.atomic_io import json_safe, write_text_atomic
from adadex_drake.eval.methods import MethodContext
from adadex_drake.objects.selection import SelectedObject
from adadex_drake.process_pool import one_torch_thread as _worker_init
from adadex_drake.process_pool import run_in_worker_processes
from adadex_drake.ray_tasks import run_on_ray

__all__ = ["EVAL_SEED_DOMAIN", "Trial", "TrialLog", "TrialTask", "object_difference", "plan_trials",
           "run_trial", "run_trials", "trial_seed"]

#: Mixed into every trial seed so evaluation placements never coincide with the data engine's shards
#: (`adadex_drake.data.collector.shard_seed` uses the same (seed, object, index) inputs).
EVAL_SEED_DOMAIN = zlib.crc32(b"adadex_drake/eval")


def trial_seed(seed: int, object_key: str, trial_index: int) -> int:
    """A 63-bit seed from (command seed, object, trial index) only: the same for every method."""
    ss = np.random.SeedSequence([int(seed), zlib.crc32(object_key.encode()), int(trial_index), EVAL_SEED_DOMAIN])
    return int(ss.generate_state(2, np.uint32).astype(np.uint64).view(np.uint64)[0] >> np.uint64(1))


# ---- trials -----------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Trial:
    method: str
    split: str
    category: str
    object: str  # SelectedObject.key
    object_spec: str
    scale: float
    index: int
    seed: int

    @property
    def key(self) -> tuple[str, str, int]:
        return (self.method, self.object, self.index)


def plan_trials(methods: list[str], objects: list[SelectedObject], trials_per_object: int, seed: int) -> list[Trial]:
    """All trials, interleaved (trial index, then object, then method) so an interrupted run has balanced,
    paired results."""
    return [Trial(m, o.split, o.category, o.key, o.spec, o.scale, i, trial_seed(seed, o.key, i))
            for i in range(trials_per_object) for o in objects for m in methods]


@dataclass
class TrialTask:
    """Everything a worker needs, as plain data (picklable)."""

    trial: Trial
    scenario_yaml: str
    context: MethodContext
    max_sim_time: float = 40.0
    push_test: bool = False


def _scenario_for(task: TrialTask):
    from pydrake.common.yaml import yaml_load_typed

    from adadex_drake.config.scenario import Scenario
    scenario = yaml_load_typed(schema=Scenario, data=task.scenario_yaml, defaults=Scenario())
    t = task.trial
    return scenario.for_trial(t.object_spec, t.seed, scale=t.scale)


def run_trial(task: TrialTask) -> dict:
    """Runs one trial in this process; returns its JSON-safe record (never raises for a failed episode:
    an exception inside the episode is recorded as a failure with its ``error``)."""
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.methods import build_method

    t = task.trial
    wall0 = time.perf_counter()
    rec = new_record(t)
    try:
        scenario = _scenario_for(task)
        ctx = dataclasses.replace(task.context, seed=t.seed)
        parts = build_method(t.method, ctx, scenario)
        pipeline = None
        if parts.episode is not None:  # a policy-driven method (ppo) runs the whole trial itself
            result = parts.episode(scenario, max_sim_time=task.max_sim_time, push_test=task.push_test)
            rec["build_time"] = result.extras.get("build_time")
            rec["object_size"] = result.extras.get("object_size")
        else:
            pipeline = MakeGraspPipeline(scenario, proposer=parts.proposer, refinement=parts.refinement)
            rec["build_time"] = time.perf_counter() - wall0
            rec["object_size"] = float(pipeline.station.object_model.max_dimension)
            result = run_episode(scenario, pipeline=pipeline, max_sim_time=task.max_sim_time,
                                 push_test=task.push_test, log=lambda *a: None)
    except Exception as e:  # recorded, not raised: one broken trial must not stop an evaluation
        rec.update(reason=f"error: {type(e).__name__}: {e}", error=traceback.format_exc(limit=8),
                   wall_time=time.perf_counter() - wall0)
        return json_safe(rec)
    return episode_record(rec, result, scenario, closed_loop=pipeline is not None and pipeline.refinement is not None,
                          wall0=wall0)


def new_record(t: Trial) -> dict:
    """A trial's record before it runs: its identity, a failure with no reason, no error."""
    return {"method": t.method, "split": t.split, "category": t.category, "object": t.object,
            "object_spec": t.object_spec, "trial": t.index, "seed": t.seed, "success": False, "reason": "",
            "error": None, "worker": f"{socket.gethostname()}:{os.getpid()}"}


def episode_record(rec: dict, result, scenario, *, closed_loop: bool, wall0: float) -> dict:
    """Completes a trial record `rec` (method, object, trial, seed, ...) with an `EpisodeResult`'s outcome,
    touch, closed-loop record and errors; returns it JSON-safe. `wall0`: perf_counter at the trial's start."""
    threshold = scenario.tactile.contact_threshold
    force = np.asarray(result.tactile_force, dtype=float)
    intensity = np.asarray(result.tactile_intensity, dtype=float)
    touching = force > threshold
    ex = result.extras
    iterations = int(ex.get("iterations", 0)) if closed_loop else None
    rec = dict(rec)
    rec.update(
        success=bool(result.success), reason=result.reason, timeline=[[s, float(tt)] for s, tt in result.timeline],
        closed_loop=closed_loop, iterations=iterations, triggered=(iterations >= 1) if closed_loop else None,
        probabilities=ex.get("probabilities", []), corrections=ex.get("corrections", []),
        refinement_errors=ex.get("refinement_errors", []), lift_checks=ex.get("lift_checks", []),
        looks=ex.get("looks", []), switches=ex.get("switches", []),
        proposer_error=ex.get("proposer_error", ""),
        first_grasp=ex.get("first_grasp"),
        tactile_force=force, tactile_intensity=intensity, contact_pads=int(touching.sum()),
        fingers_in_contact=int(touching[:5].sum()),
        mean_intensity=float(intensity[touching].mean()) if touching.any() else 0.0,
        mean_intensity_all=float(intensity.mean()),
        object_rise=result.object_rise, rise_last_lift=ex.get("rise_last_lift"),
        lift_extension=ex.get("lift_extension"), slip=result.slip,
        sim_time=result.sim_time,
        wall_time=time.perf_counter() - wall0, episode_wall_time=result.wall_time,
        sim_wall_time=ex.get("sim_wall_time"),
        target=result.target.to_vector() if result.target is not None else None)
    return json_safe(rec)


def has_error(rec: dict) -> bool:
    """Whether a trial record holds an error: the trial raised (``error``, counted as a failure), or a part
    of its closed loop failed (``refinement_errors``: the judge or corrector raised, and the grasp was lifted
    as it was, so the outcome is not the method's)."""
    return bool(rec.get("error") or rec.get("refinement_errors"))


def error_text(rec: dict) -> str:
    """One line naming a record's error(s), "" when it has none."""
    if rec.get("error"):
        return rec.get("reason") or "error"
    return "; ".join(f"{e['component']} at iteration {e['iteration']}: {e['error']}"
                     for e in rec.get("refinement_errors") or [])


# ---- the log ----------------------------------------------------------------------------------------
class TrialLog:
    """``OUT/trials.jsonl``: one JSON object per finished trial, appended and fsynced line by line."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    @staticmethod
    def key(rec: dict) -> tuple[str, str, int]:
        return (rec["method"], rec["object"], int(rec["trial"]))

    def load(self, *, repair: bool = True, log=None) -> list[dict]:
        """The records; lines that do not parse (a truncated last line) are dropped and, with `repair`, the
        file is rewritten (atomically) without them so appends start on a clean line. Later duplicates
        of a trial replace earlier ones."""
        if not self.path.exists():
            return []
        raw = self.path.read_bytes()
        good, bad = [], 0
        for line in raw.split(b"\n"):
            if not line.strip():
                continue
            try:
                rec = json.loads(line)
                self.key(rec)
                good.append(rec)
            except (ValueError, KeyError, TypeError):
                bad += 1
        if bad or (raw and not raw.endswith(b"\n")):
            if repair:
                text = "".join(json.dumps(r, allow_nan=False) + "\n" for r in good)
                write_text_atomic(self.path, text)
            if bad and log:
                log(f"{self.path}: dropped {bad} unreadable line(s) (an interrupted write); those trials are redone")
        by_key = {}
        for r in good:
            by_key[self.key(r)] = r
        return list(by_key.values())

    def append(self, rec: dict) -> None:
        line = json.dumps(json_safe(rec), allow_nan=False) + "\n"
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "a", encoding="utf-8") as f:
            f.write(line)
            f.flush()
            os.fsync(f.fileno())


# ---- running many trials ----------------------------------------------------------------------------
#: Trials a worker process runs before it is replaced: each trial's station leaves ~30 MB behind
#: (`adadex_drake.process_pool`), so 50 trials bound a worker to ~2.5 GB.
TRIALS_PER_WORKER = 50


def run_trials(tasks: list[TrialTask], *, workers: int = 1, ray_address: str | None = None,
               trials_per_worker: int = TRIALS_PER_WORKER):
    """Runs the tasks, yielding records as trials finish (in any order).

    In this process when `workers` <= 1 and the tasks fit one worker's share (a short run, a test);
    otherwise in spawned worker processes replaced every `trials_per_worker` trials."""
    if not tasks:
        return
    if ray_address:
        yield from _run_on_ray(tasks, ray_address, workers, trials_per_worker)
        return
    if workers <= 1 and len(tasks) <= trials_per_worker:
        _worker_init()
        for t in tasks:
            yield run_trial(t)
        return
    yield from run_in_worker_processes(run_trial, tasks, workers=max(1, workers),
                                       tasks_per_worker=trials_per_worker, initializer=_worker_init)


def build_object_model(task: TrialTask) -> dict:
    """Writes (or finds in the cache) the Drake model of the task's object, as its trials' stations will
    (`diagrams.station.write_object_model`). Returns {"object", "error"}; an error is returned, not raised:
    every trial of that object builds its station again and records the failure itself."""
    from adadex_drake.diagrams.station import write_object_model
    try:
        write_object_model(_scenario_for(task))
        error = ""
    except Exception as e:  # recorded by the trials (see above)
        error = f"{type(e).__name__}: {e}"
    return {"object": task.trial.object_spec, "error": error}


def one_task_per_object(tasks: list[TrialTask]) -> list[TrialTask]:
    """The first task of each distinct object (mesh spec and scale) among `tasks`, in their order."""
    firsts = {}
    for t in tasks:
        firsts.setdefault((t.trial.object_spec, t.trial.scale), t)
    return list(firsts.values())


def build_object_models(tasks: list[TrialTask], *, workers: int = 1):
    """`build_object_model` for each of `one_task_per_object(tasks)`, different objects in parallel over
    `workers` processes, yielding each result as it finishes. Run before the trials, so that two workers
    never decompose the same mesh at once (a fine real mesh's convex decomposition takes minutes)."""
    todo = one_task_per_object(tasks)
    if workers <= 1:
        for t in todo:
            yield build_object_model(t)
        return
    yield from run_in_worker_processes(build_object_model, todo, workers=workers,
                                       tasks_per_worker=TRIALS_PER_WORKER, initializer=_worker_init)


def _ray_trial(task: TrialTask) -> dict:
    _worker_init()
    return run_trial(task)


def _run_on_ray(tasks: list[TrialTask], address: str, workers: int, trials_per_worker: int):
    """The same `run_trial` as Ray tasks on a cluster (`address`) or a local one ("local": bound to
    127.0.0.1, no dashboard, `workers` CPUs); Ray replaces a worker after `trials_per_worker` trials."""
    yield from run_on_ray(_ray_trial, tasks, address, local_cpus=workers, max_calls=trials_per_worker)


# ---- the run's configuration ------------------------------------------------------------------------
#: config.json fields that must match to resume into an existing output folder.
COMPARABLE = ("seed", "contact", "scenario_sha256", "weights", "ablation_weights", "tau", "max_iterations",
              "num_candidates", "analytic_candidates", "max_sim_time", "push_test", "ppo_policy", "map_grasp")


@dataclass
class EvalConfig:
    """One evaluation command's settings, saved as ``OUT/config.json``."""

    seed: int = 0
    contact: str = "point"
    scenario_yaml: str = ""
    weights: str | None = None
    ablation_weights: str | None = None
    tau: float = 0.5
    max_iterations: int = 5
    num_candidates: int = 1
    analytic_candidates: int = 16
    max_sim_time: float = 40.0
    push_test: bool = False
    ppo_policy: str | None = None
    map_grasp: str = ""  # YAML overrides of MapGraspConfig (MethodContext.map_grasp)
    methods: list = field(default_factory=list)
    objects: list = field(default_factory=list)  # [SelectedObject as dict]
    skipped_objects: list = field(default_factory=list)  # [{"file", "reason"}]: mesh files that did not import
    trials_per_object: int = 10
    command: str = ""

    def context(self) -> MethodContext:
        return MethodContext(weights=self.weights, ablation_weights=self.ablation_weights, tau=self.tau,
                             max_iterations=self.max_iterations, num_candidates=self.num_candidates,
                             analytic_candidates=self.analytic_candidates, ppo_policy=self.ppo_policy,
                             map_grasp=self.map_grasp)

    def as_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["scenario_sha256"] = hashlib.sha256(self.scenario_yaml.encode()).hexdigest()
        return d


def comparable_settings(saved: dict) -> dict:
    """The `COMPARABLE` fields of a saved config.json; a field newer than the file has its default there.
    The scenario's digest is that of its YAML read with today's `Scenario` defaults and written again, so a
    scenario setting added since the file was written (at its default) does not make its trials another run's."""
    defaults = EvalConfig().as_json()
    out = {k: saved.get(k, defaults[k]) for k in COMPARABLE}
    if saved.get("scenario_yaml") is not None:
        out["scenario_sha256"] = _normalized_scenario_digest(saved["scenario_yaml"], out["scenario_sha256"])
    return out


def _normalized_scenario_digest(text: str, raw_digest: str) -> str:
    """SHA-256 of `text` loaded as a `Scenario` over its defaults and dumped; `raw_digest` when it no longer
    loads (a field since removed: another scenario)."""
    from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

    from adadex_drake.config.scenario import Scenario
    try:
        scenario = yaml_load_typed(schema=Scenario, data=text, defaults=Scenario())
    except Exception:  # noqa: BLE001 - any parse failure means "not today's scenario": compare the raw text
        return raw_digest
    return hashlib.sha256(yaml_dump_typed(scenario).encode()).hexdigest()


def check_resumable(out: Path, cfg: EvalConfig) -> dict | None:
    """The saved config of `out` merged with `cfg`'s methods and objects; ValueError if they differ in a
    `COMPARABLE` field. None when `out` has no config yet."""
    path = Path(out) / "config.json"
    if not path.exists():
        return None
    old = json.loads(path.read_text())
    new = cfg.as_json()
    was, now = comparable_settings(old), comparable_settings(new)
    diff = [f"{k}: {was[k]!r} -> {now[k]!r}" for k in COMPARABLE if was[k] != now[k]]
    old_objects = {o["key"]: o for o in old.get("objects", [])}
    for o in new["objects"]:
        was = old_objects.get(o["key"])
        why = object_difference(was, o) if was else None
        if why:
            diff.append(f"object {o['key']}: {why}")
    if diff:
        raise ValueError(f"{out} holds an evaluation with other settings ({'; '.join(diff)}); its trials would not "
                         "be comparable. Use another --out, or the same settings to resume it")
    return old


def object_difference(a: dict, b: dict) -> str | None:
    """Why two runs' records of one object (`SelectedObject` as dict) are not the same object, or None: another
    mesh spec or scale, or the same mesh file with other bytes (records from before the SHA-256 pass)."""
    if (a.get("spec"), a.get("scale")) != (b.get("spec"), b.get("scale")):
        return f"{a.get('spec')} x {a.get('scale')} -> {b.get('spec')} x {b.get('scale')}"
    if a.get("sha256") and b.get("sha256") and a["sha256"] != b["sha256"]:
        return f"the mesh file {b.get('spec')} changed: other contents"
    return None


def still_skipped(configs: list[dict], objects: list[dict]) -> list[dict]:
    """The skipped mesh files of several configs, once each, less those that one of `objects` uses."""
    used = {o["spec"] for o in objects}
    skipped = {d["file"]: d for c in configs for d in c.get("skipped_objects", [])}
    return [d for f, d in skipped.items() if f not in used]


def merged_config(old: dict | None, cfg: EvalConfig) -> dict:
    """config.json content: `cfg`, with the methods and objects of earlier runs into the same folder kept."""
    new = cfg.as_json()
    if old:
        new["methods"] = list(dict.fromkeys([*old.get("methods", []), *new["methods"]]))
        seen = {o["key"] for o in new["objects"]}
        new["objects"] = [*new["objects"], *[o for o in old.get("objects", []) if o["key"] not in seen]]
        new["skipped_objects"] = still_skipped([old, new], new["objects"])
        new["trials_per_object"] = max(int(old.get("trials_per_object", 0)), int(new["trials_per_object"]))
        new["created"] = old.get("created")
    new.setdefault("created", None)
    if not new["created"]:
        new["created"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    new["updated"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
    new["python"] = sys.version.split()[0]
    return new
