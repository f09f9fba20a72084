"""Policy rollouts as data: every episode becomes one attempt record of the data engine's store.

    python -m adadex_drake.rl rollout --policy runs/ppo_NAME --store STORE --episodes N
        [--split seen | --objects a,b] [--episodes-per-shard 5] [--seed S] [--deterministic]
        [--target-perturbation 0.5]

Same schema as the data engine (`adadex_drake.data.schema`, source "rl"), so the four models train from RL
data as in the paper (``python -m adadex_drake.train ... --source rl``), from synthesis, or both.

A shard is one object placement (seeded by `shard_seed(seed, "rl/<object>", k)`, so shards do not depend
on the order they run in) and `episodes_per_shard` episodes on it: the policy's sampled actions (or its mean
with `deterministic`) from the heuristic grasp perturbed by `target_perturbation` x the data engine's
perturbation noise, so one placement yields both successes and failures near each other (the adaptation
pairs need them). Shards are named ``<object>__rl<k>`` and written atomically by `AttemptStore`; a rerun
skips finished shards and redoes interrupted ones. The adaptation pairs (``STORE/pairs/<metric>``) are
rebuilt over the whole store afterwards, as ``python -m adadex_drake.collect`` does.

Record frames and fields follow `adadex_drake.data.executor` (frame C: origin at the perceived cloud's
centroid at rest, axes parallel to W). The pre-lift moment of an RL episode is the latest control step
with the most pads in contact before the object first rose 1 cm (`adadex_drake.rl.env`); for an episode
that never lifts, the same rule over the whole episode. Labels: the environment's online shared criterion
(lifted 80% of 0.2 m, held `hold_time` without slip in the palm).
"""

import time
import zlib

import numpy as np
from pydrake.common.yaml import yaml_dump_typed
from pydrake.math import RigidTransform

from adadex_drake.data.collector import NUM_HAND_POINTS, NUM_OBJECT_POINTS, _fit_points, _rows, shard_seed
from adadex_drake.data.executor import OUTCOME_CODES, AttemptRecord, pose_vector
from adadex_drake.data.pairs import METRICS, write_pairs
from adadex_drake.data.schema import SOURCES, validate_rows
from adadex_drake.data.store import AttemptStore
from adadex_drake.objects.registry import get_object
from adadex_drake.provenance import git_revision, versions
from adadex_drake.rl.env import GraspEnv
from adadex_drake.rl.policy import LoadedPolicy, load_policy, policy_env_config
from adadex_drake.systems.tactile_mapper import map_tactile


def rl_shard_name(object_name: str, k: int) -> str:
    return f"{object_name}__rl{k:04d}"


def episode_record(env: GraspEnv, info: dict, wall0: float) -> AttemptRecord:
    """The finished episode of `env` (run with ``env.record = True``) as an attempt record in frame C."""
    ep = env.episode
    view, pre = ep.view, ep.snapshot
    X_CW = ep.X_CW
    xyz_C = view.xyz_W - ep.p_WC
    radius = env.scenario.tactile.mapping_radius
    active = pre["in_contact"] > 0.5
    points_C = pre["contact_points_W"] - ep.p_WC
    points_C[~active] = np.nan
    # P_vt as the robot computes it: the pre-lift touch mapped onto the cloud seen at rest.
    p_vt = map_tactile(xyz_C, view.rgb, pre["in_contact"], pre["intensity"], points_C, radius)
    # The contact map M: the contact points carried with the object back to its rest pose (see executor).
    X_C_rest_W = X_CW @ view.X_WO @ pre["X_WO"].inverse()
    points_rest_C = (X_C_rest_W.rotation().matrix() @ pre["contact_points_W"].T).T + X_C_rest_W.translation()
    points_rest_C[~active] = np.nan
    contact_map = map_tactile(xyz_C, view.rgb, pre["in_contact"], pre["intensity"], points_rest_C,
                              radius)[:, 6].astype(np.uint8)
    hand_cloud = pre["hand_cloud_W"].copy()
    hand_cloud[:, :3] -= ep.p_WC
    success = bool(info.get("is_success"))
    t_end = ep.sim.context.get_time()
    return AttemptRecord(
        success=success, outcome=int(info.get("outcome", OUTCOME_CODES["not_lifted"])),
        reason=str(info.get("reason", "")), target=ep.target_C.to_vector(),
        state=pre["state_W"].expressed_in(X_CW).to_vector(),
        object_cloud=np.concatenate([xyz_C, view.rgb], axis=1).astype(np.float32), p_vt=p_vt,
        contact_map=contact_map, hand_cloud=hand_cloud.astype(np.float32), force=pre["force"],
        intensity=pre["intensity"], in_contact=pre["in_contact"], contact_points=points_C,
        X_CO_prelift=pose_vector(X_CW @ pre["X_WO"]), object_rise=float(ep.rise), slip=float(ep.slip),
        slip_angle=float(ep.slip_angle), sim_time=t_end, wall_time=time.perf_counter() - wall0,
        timeline=[("policy", 0.0), ("pre_lift", round(float(pre["time"]), 4)), ("end", round(t_end, 4))])


def run_episode(env: GraspEnv, policy: LoadedPolicy, *, seed: int, placement_seed: int, object_name: str,
                deterministic: bool):
    """Resets `env` on the placement and runs the policy to the end; returns (record, episode seed)."""
    import torch
    wall0 = time.perf_counter()
    torch.manual_seed(seed % (2**63))  # the sampled actions of this episode
    obs, info = env.reset(seed=seed % (2**32), options={"object": object_name, "placement_seed": placement_seed})
    done = False
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs, deterministic))
        done = terminated or truncated
    return episode_record(env, info, wall0)


def rollout_to_store(policy_path, store_path, *, episodes: int, split: str | None = None, objects=None,
                     episodes_per_shard: int = 5, seed: int = 0, deterministic: bool = False,
                     target_perturbation: float = 0.5, command: str = "", log=print) -> dict:
    """Records `episodes` policy episodes (rounded up to whole shards) into the store; resumable.

    Returns {"shards", "attempts", "successes", "skipped"} for this call."""
    if episodes < 1 or episodes_per_shard < 1:
        raise ValueError("--episodes and --episodes-per-shard must be >= 1")
    policy = load_policy(policy_path)
    changes = {"target_perturbation": float(target_perturbation)}
    if objects:
        changes["objects"] = list(objects)
    elif split:
        changes.update(split=split, objects=[])
    cfg = policy_env_config(policy, **changes)
    env = GraspEnv(cfg)
    env.record = True
    store = AttemptStore(store_path, create=True, attrs={"command": command})
    done = store.finished_shards()
    prov = {"seed": seed, "command": command, "git_revision": git_revision(), "versions": versions(),
            "policy": str(policy.path)}
    shards = -(-episodes // episodes_per_shard)
    names = env.objects
    totals = {"shards": 0, "attempts": 0, "successes": 0, "skipped": 0}
    for k in range(shards):
        name, index = names[k % len(names)], k // len(names)
        shard = rl_shard_name(name, index)
        if shard in done:
            totals["skipped"] += 1
            continue
        wall0 = time.perf_counter()
        s_seed = shard_seed(seed, f"rl/{name}", index)
        records, unreachable = [], []
        for i in range(episodes_per_shard):
            ep_seed = int(np.random.SeedSequence([s_seed, i, zlib.crc32(b"rl-episode")]).generate_state(1)[0])
            try:
                rec = run_episode(env, policy, seed=ep_seed, placement_seed=s_seed, object_name=name,
                                  deterministic=deterministic)
            except RuntimeError as e:  # no grasp or pre-grasp at this placement: nothing to simulate
                unreachable.append(f"rl: {e}")
                break
            rec.object_cloud = _fit_points(rec.object_cloud, NUM_OBJECT_POINTS)
            rec.hand_cloud = _fit_points(rec.hand_cloud, NUM_HAND_POINTS)
            records.append((rec, SOURCES["rl"], -1, ep_seed))
        rows = _rows(records)
        validate_rows(rows)
        entry = get_object(name)
        view = env.episode.view if records else None
        p_WC = view.xyz_W.mean(axis=0) if view is not None else np.zeros(3)
        X_WO = view.X_WO if view is not None else RigidTransform()
        attrs = {"object": name, "category": entry.category, "split": entry.split, "contact": cfg.contact,
                 "shard_index": index, "shard_seed": s_seed, "num_unreachable": len(unreachable),
                 "unreachable": unreachable, "reasons": [r.reason for r, *_ in records],
                 "timelines": [r.timeline for r, *_ in records], "p_WC": p_WC,
                 "X_CO_rest": np.concatenate([X_WO.translation() - p_WC, X_WO.rotation().ToQuaternion().wxyz()]),
                 "config": yaml_dump_typed(cfg), "scenario": yaml_dump_typed(env.scenario),
                 "deterministic": deterministic, "wall_time": time.perf_counter() - wall0, **prov}
        store.write_shard(shard, rows, attrs)
        ok = int(rows["success"].sum())
        totals["shards"] += 1
        totals["attempts"] += len(records)
        totals["successes"] += ok
        log(f"{shard}: {len(records)} attempts, {ok} successes ({time.perf_counter() - wall0:.1f} s)")
    env.close()
    # The adaptation pairs over the whole store (RL and any other records), as `collect` does after a run.
    for m in METRICS:
        if totals["shards"] or not (store.path / "pairs" / m).exists():
            write_pairs(store, m)
    log(f"rollout: {totals['attempts']} attempts in {totals['shards']} new shards "
        f"({totals['successes']} successes), {totals['skipped']} shards already in {store.path}")
    return totals
