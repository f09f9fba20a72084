"""The data engine's job runner: plans shards, runs them in worker processes or on Ray, resumes.

A shard is one object placement and `attempts_per_shard` attempts on it. Its seed is derived from the
command's seed, the object name and the shard index only, and a shard builds its own station from that
seed (placement, camera noise, candidates), so a shard's records do not depend on which worker ran it, in
what order, or whether it ran in a process pool or on Ray.

Candidates per shard, in order:
  1. the heuristic proposer's grasp (one; a reliable success on most objects),
  2. `synthesis_per_shard` grasps from the differentiable synthesizer (`adadex_drake.data.synthesis`),
     the lowest-energy ones among `synthesis_pool` optimised candidates that pass its quality filter,
  2b. `learned_per_shard` grasps of the learned proposer (contact map + pose generator from
     `learned_weights`, the shipped ones by default): the closed loop's own first grasp, so the classifier
     and the adapter can be trained on the grasps they judge and correct at run time (on-policy data);
  3. perturbations of the shard's successful grasps until `attempts_per_shard` (informative failures:
     states near successes, the adaptation model's training signal). If nothing succeeded yet, the
     perturbations are drawn around the base candidates.
"""

import dataclasses
import sys
import time
import zlib
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from adadex_drake.config.scenario import Scenario
from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.data.candidates import PerturbationConfig, perturb, states_to_world
from adadex_drake.data.executor import AttemptExecutor, AttemptRecord, Unreachable
from adadex_drake.data.schema import FIELDS, NUM_HAND_POINTS, NUM_OBJECT_POINTS, SOURCES
from adadex_drake.data.store import AttemptStore, shard_name
from adadex_drake.data.synthesis import GraspSynthesizer, SynthesisConfig
from adadex_drake.hand.state import HandState
from adadex_drake.objects.registry import get_object
from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicGraspProposer
from adadex_drake.planning.map_grasp import MapGraspConfig
from adadex_drake.process_pool import one_torch_thread as _worker_init
from adadex_drake.process_pool import run_in_worker_processes
from adadex_drake.provenance import git_revision, versions
from adadex_drake.ray_tasks import run_on_ray


def collection_sequencer() -> SequencerConfig:
    """Stage timings for data collection: the station episode's stages, shortened where nothing happens.

    The hand starts at the pre-grasp (no reach); closing, settling, the 0.2 m lift and the hold keep the
    physics that decides the label: the lift's smoothstep peaks at 0.5 m/s and ~3 m/s^2, a third of g on
    top of gravity, so weak grasps fail as they would in a slower lift plus a push.
    """
    return SequencerConfig(min_reach_time=0.05, approach_time=0.3, close_time=0.4, settle_time=0.2,
                           lift_time=0.6, hold_time=0.5)


@dataclass
class CollectConfig:
    """What one shard does. Loaded from YAML with yaml_load_typed (the defaults below; assets/collect/on_policy.yaml
    is the on-policy variant)."""

    # 25 attempts per placement amortise the station build and the camera render (~1.5 s per shard).
    attempts_per_shard: int = 25
    heuristic_per_shard: int = 1
    synthesis_per_shard: int = 12
    synthesis_pool: int = 24  # candidates optimised per shard; the best pass the filter and are run
    learned_per_shard: int = 0  # grasps of the learned proposer (1 with a deterministic pose generator)
    learned_weights: str = ""  # folder of the cmap and pose models ("" = the shipped weights)
    # The learned grasps read off the contact map by IK (the deployed first grasp, `planning.map_grasp`):
    # the best `learned_per_shard` of its ranked candidates. False: the pose generator's regressed grasp.
    learned_decoded: bool = False
    learned_map_grasp: MapGraspConfig = field(default_factory=MapGraspConfig)
    max_penetration: float = 0.005  # m, synthesized candidates deeper in the object are not run
    max_contact_distance: float = 0.012  # m, mean pad-to-surface distance of the chosen pads
    # Stop an attempt as soon as its lift can no longer succeed (`data.lift_foresight`: the hand clear above
    # an object that cannot rise on its own); the label is the full run's, the attempt ~1 s shorter.
    stop_decided_failures: bool = True
    perturbation: PerturbationConfig = field(default_factory=PerturbationConfig)
    synthesis: SynthesisConfig = field(default_factory=SynthesisConfig)
    sequencer: SequencerConfig = field(default_factory=collection_sequencer)

    def validate(self):
        if self.attempts_per_shard < 1:
            raise ValueError("CollectConfig.attempts_per_shard must be >= 1")
        if self.heuristic_per_shard + self.synthesis_per_shard + self.learned_per_shard > self.attempts_per_shard:
            raise ValueError("CollectConfig: heuristic + synthesis + learned candidates exceed attempts_per_shard")
        if self.learned_per_shard < 0:
            raise ValueError("CollectConfig.learned_per_shard must be >= 0")
        self.learned_map_grasp.validate()


def load_collect_config(filename=None, data=None) -> CollectConfig:
    cfg = CollectConfig()
    if filename is not None or data is not None:
        cfg = yaml_load_typed(schema=CollectConfig, filename=filename, data=data, defaults=cfg)
    cfg.validate()
    return cfg


@dataclass
class ShardTask:
    """Everything a worker needs, as plain data (picklable, YAML for the configs)."""

    store: str
    object_name: str  # the object's key: registry name or mesh stem (shard names, seeds, the split by object)
    shard_index: int
    shard_seed: int
    scenario_yaml: str
    config_yaml: str
    provenance: dict
    object_spec: str = ""  # what the scenario's `object` gets (a mesh file path); "" = object_name
    object_scale: float = 1.0
    object_split: str = ""  # "" = the registry entry's
    object_category: str = ""
    object_sha256: str = ""  # a mesh file's bytes: resuming refuses a store whose shards had another file


@dataclass
class ShardSummary:
    name: str
    attempts: int
    successes: int
    unreachable: int
    wall_time: float
    skipped: bool = False


def shard_seed(seed: int, object_name: str, shard_index: int) -> int:
    """A 63-bit seed from (command seed, object, shard), independent of scheduling."""
    ss = np.random.SeedSequence([seed, zlib.crc32(object_name.encode()), shard_index])
    return int(ss.generate_state(2, np.uint32).astype(np.uint64).view(np.uint64)[0] >> np.uint64(1))


def provenance(seed: int, argv=None) -> dict:
    """Versions and git revision ("-dirty" with local changes) recorded with every shard."""
    return {"seed": seed, "command": " ".join(argv if argv is not None else sys.argv),
            "git_revision": git_revision(mark_dirty=True), "versions": versions()}


# ---- one shard --------------------------------------------------------------------------------------
def _rows(records: list[tuple[AttemptRecord, int, int, int]]) -> dict[str, np.ndarray]:
    """Stacks (record, source, parent, attempt seed) into schema arrays."""
    cols = {f: [] for f in FIELDS}
    for r, source, parent, seed in records:
        values = {
            "object_cloud": r.object_cloud, "p_vt": r.p_vt, "contact_map": r.contact_map,
            "hand_cloud": r.hand_cloud, "state": r.state, "target": r.target, "force": r.force,
            "intensity": r.intensity, "in_contact": r.in_contact, "contact_points": r.contact_points,
            "X_CO": r.X_CO_prelift, "success": r.success, "outcome": r.outcome, "object_rise": r.object_rise,
            "slip": r.slip, "slip_angle": r.slip_angle, "sim_time": r.sim_time, "wall_time": r.wall_time,
            "source": source, "parent": parent, "attempt_seed": seed}
        for f in FIELDS:
            cols[f].append(values[f])
    out = {}
    for f, (shape, dtype, _) in FIELDS.items():
        out[f] = (np.asarray(cols[f], dtype=dtype).reshape(len(records), *shape) if records
                  else np.zeros((0, *shape), dtype=dtype))
    return out


def _fit_points(cloud: np.ndarray, n: int) -> np.ndarray:
    if len(cloud) == n:
        return cloud
    raise ValueError(f"cloud has {len(cloud)} points, the schema needs {n}")


def run_shard(task: ShardTask) -> ShardSummary:
    """Collects one shard and writes it atomically. Safe to call in any process."""
    wall0 = time.perf_counter()
    store = AttemptStore(task.store)
    name = shard_name(task.object_name, task.shard_index)
    if (store.shards_dir / name).exists():
        return ShardSummary(name, 0, 0, 0, 0.0, skipped=True)
    scenario = yaml_load_typed(schema=Scenario, data=task.scenario_yaml)
    cfg = load_collect_config(data=task.config_yaml)
    scenario.sequencer = cfg.sequencer
    scenario = scenario.for_trial(task.object_spec or task.object_name, task.shard_seed, scale=task.object_scale)
    rng = np.random.default_rng(task.shard_seed)
    executor = AttemptExecutor(scenario, stop_decided_failures=cfg.stop_decided_failures)
    obs = executor.observe(rng)
    if task.object_split:
        split, category = task.object_split, task.object_category
    else:
        entry = get_object(task.object_name)
        split, category = entry.split, entry.category

    records: list[tuple[AttemptRecord, int, int, int]] = []
    unreachable: list[str] = []

    def attempt(target, source: int, parent: int = -1) -> AttemptRecord | None:
        seed = int(rng.integers(2**62))
        try:
            rec = executor.run(target)
        except Unreachable as e:
            unreachable.append(f"{list(SOURCES)[source]}: {e}")
            return None
        rec.object_cloud = _fit_points(rec.object_cloud, NUM_OBJECT_POINTS)
        rec.hand_cloud = _fit_points(rec.hand_cloud, NUM_HAND_POINTS)
        records.append((rec, source, parent, seed))
        return rec

    base_targets = []
    for _ in range(cfg.heuristic_per_shard):
        try:
            g = HeuristicGraspProposer(table_top_z=scenario.table.top_z).propose(obs.xyz_W)
            base_targets.append(g)
            attempt(g, SOURCES["heuristic"])
        except GraspProposalError as e:
            unreachable.append(f"heuristic: {e}")
    if cfg.synthesis_per_shard > 0:
        model = executor.station.object_model
        synth = GraspSynthesizer(config=cfg.synthesis).synthesize(
            model.mesh, cfg.synthesis_pool, seed=int(rng.integers(2**31)), table_z=model.bottom_z)
        ok = (synth.penetration <= cfg.max_penetration) & (synth.contact_distance <= cfg.max_contact_distance)
        order = [i for i in np.argsort(synth.energy) if ok[i]][:cfg.synthesis_per_shard]
        for g in states_to_world(synth.states[order], obs.X_WO):
            base_targets.append(g)
            attempt(g, SOURCES["synthesis"])
    for g in _learned_grasps(cfg, obs, seed=int(rng.integers(2**31)), table_top_z=scenario.table.top_z):
        base_targets.append(g)
        attempt(g, SOURCES["learned"])
    # Perturbations around successes (round robin), or around the base candidates if none succeeded.
    guard = 0
    while len(records) < cfg.attempts_per_shard and guard < 3 * cfg.attempts_per_shard:
        guard += 1
        successes = [i for i, (r, *_rest) in enumerate(records) if r.success]
        if successes:
            parent = successes[guard % len(successes)]
            centre = HandState.from_vector(records[parent][0].target).expressed_in(obs.X_WC)
        elif base_targets:
            parent, centre = -1, base_targets[guard % len(base_targets)]
        else:
            break
        attempt(perturb(centre, rng, cfg.perturbation), SOURCES["perturbation"], parent)

    rows = _rows(records)
    attrs = {
        "object": task.object_name, "category": category, "split": split,
        "object_spec": task.object_spec or task.object_name, "object_scale": task.object_scale,
        "object_sha256": task.object_sha256,
        "contact": scenario.contact, "shard_index": task.shard_index, "shard_seed": task.shard_seed,
        "num_unreachable": len(unreachable), "unreachable": unreachable,
        "reasons": [r.reason for r, *_ in records], "timelines": [r.timeline for r, *_ in records],
        "p_WC": obs.p_WC, "X_CO_rest": np.concatenate([obs.X_WO.translation() - obs.p_WC,
                                                       obs.X_WO.rotation().ToQuaternion().wxyz()]),
        "config": task.config_yaml, "scenario": task.scenario_yaml, "wall_time": time.perf_counter() - wall0,
        **task.provenance,
    }
    store.write_shard(name, rows, attrs)
    return ShardSummary(name, len(records), int(rows["success"].sum()), len(unreachable),
                        time.perf_counter() - wall0)


_LEARNED_MODELS: dict[str, object] = {}  # weights folder -> GraspModels (cmap, pose), per process


def _learned_grasps(cfg: CollectConfig, obs, *, seed: int, table_top_z: float) -> list[HandState]:
    """The learned proposer's grasps (world frame) for the shard's cloud: the deployed `LearnedGraspProposer`
    system evaluated on a fixed point-cloud input (decoded from the map when `learned_decoded`). Its models
    are loaded once per process."""
    if cfg.learned_per_shard <= 0:
        return []
    from adadex_drake.models.pretrained import load_models
    from adadex_drake.systems.grasp_pose_generator import LearnedGraspProposer
    from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud
    key = cfg.learned_weights or "<shipped>"
    if key not in _LEARNED_MODELS:
        _LEARNED_MODELS[key] = load_models(cfg.learned_weights or None, names=("cmap", "pose"))
    m = _LEARNED_MODELS[key]
    n = cfg.learned_per_shard if getattr(m.pose, "latent_dim", 0) else 1
    decoder = cfg.learned_map_grasp if cfg.learned_decoded else None
    proposer = LearnedGraspProposer(m.contact_map, m.pose, num_candidates=n, seed=seed, decoder=decoder,
                                    table_top_z=table_top_z)
    ctx = proposer.CreateDefaultContext()
    proposer.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(obs.xyz_W, obs.rgb))
    candidates = np.asarray(proposer.GetOutputPort("grasp_candidates").Eval(ctx), dtype=np.float64)
    return [HandState.from_vector(c) for c in candidates[:cfg.learned_per_shard] if np.all(np.isfinite(c))]


# ---- many shards ------------------------------------------------------------------------------------
def plan_tasks(store_path: str, objects: list, attempts_per_object: int, seed: int, scenario: Scenario,
               config: CollectConfig, prov: dict) -> list[ShardTask]:
    """The shards of a collection: `objects` are registry names or `objects.selection.SelectedObject`s (a
    user's mesh files: `collect --objects DIR`); a shard's seed comes from (seed, object key, shard)."""
    shards = max(1, -(-attempts_per_object // config.attempts_per_shard))
    scenario_yaml = yaml_dump_typed(scenario)
    config_yaml = yaml_dump_typed(config)
    tasks = []
    for k in range(shards):
        for obj in objects:
            key = obj if isinstance(obj, str) else obj.key
            task = ShardTask(store_path, key, k, shard_seed(seed, key, k), scenario_yaml, config_yaml, prov)
            if not isinstance(obj, str) and obj.split == "user":  # a mesh file: the registry does not know it
                task = dataclasses.replace(task, object_spec=obj.spec, object_scale=obj.scale, object_split=obj.split,
                                           object_category=obj.category, object_sha256=obj.sha256)
            tasks.append(task)
    return tasks


def changed_meshes(tasks: list[ShardTask], done: dict[str, dict]) -> list[str]:
    """Why some finished shards of a store do not match the planned tasks' mesh files: a shard collected on
    a file with other contents (`object_sha256`) under the same name. Empty when they all match."""
    out = []
    for t in tasks:
        attrs = done.get(shard_name(t.object_name, t.shard_index))
        if attrs and t.object_sha256 and attrs.get("object_sha256", t.object_sha256) != t.object_sha256:
            out.append(f"{t.object_name}: shard {t.shard_index} was collected on another {t.object_spec}")
    return out


SHARDS_PER_WORKER = 20


def run_tasks(tasks: list[ShardTask], *, workers: int = 1, ray_address: str | None = None, progress=None):
    """Runs the tasks, yielding ShardSummary as they finish. `progress(summary)` is called for each."""
    if ray_address:
        yield from _run_on_ray(tasks, ray_address)
        return
    if workers <= 1 and len(tasks) <= SHARDS_PER_WORKER:  # a short run: in this process
        _worker_init()
        for t in tasks:
            yield run_shard(t)
        return
    # Workers are replaced every SHARDS_PER_WORKER shards: each shard's station leaves ~30 MB behind
    # (`adadex_drake.process_pool`, which also says why chunks and not `max_tasks_per_child`).
    yield from run_in_worker_processes(run_shard, tasks, workers=max(1, workers),
                                       tasks_per_worker=SHARDS_PER_WORKER, initializer=_worker_init)


def _run_on_ray(tasks: list[ShardTask], address: str):
    """The same `run_shard` as Ray tasks on an existing cluster (`address`), or a local one ("local").

    The store path must be on a filesystem every Ray node sees (the shard is written by the worker)."""
    yield from run_on_ray(_ray_shard, tasks, address, max_calls=SHARDS_PER_WORKER)


def _ray_shard(task: ShardTask) -> ShardSummary:
    _worker_init()
    return run_shard(task)


def config_as_dict(cfg) -> dict:
    return dataclasses.asdict(cfg)
