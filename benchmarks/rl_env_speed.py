"""Steps per second of the PPO grasp environment on one core.

Runs `GraspEnv` in this process (one thread) with random actions (the policy's initial exploration noise,
std 0.37) and prints, per object: control steps per wall second and per CPU second of this process (the
per-core figure on a shared machine; each step is 0.1 s simulated), the wall real-time factor of the
physics, and the mean reset time (cached views: a rigid re-pose; the first reset of an object builds its
station and renders, reported apart). Also the whole split mixed, as training sees it.

    python benchmarks/rl_env_speed.py [--objects box_00,mug_00,fruit_00] [--split seen] [--steps 400]
        [--contact point] [--seed 0]

Run it on an otherwise idle core: the numbers are per core (SubprocVecEnv runs one env per process).
"""

import argparse
import json
import time

import numpy as np


def measure(objects, steps: int, contact: str, seed: int) -> dict:
    import torch
    torch.set_num_threads(1)
    from adadex_drake.rl.config import EnvConfig
    from adadex_drake.rl.env import GraspEnv

    env = GraspEnv(EnvConfig(objects=list(objects), contact=contact, seed=seed))
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    for name in objects:  # station build, first render and plan of every object, outside the timing
        env.reset(seed=seed, options={"object": name})
    first = time.perf_counter() - t0
    env.reset(seed=seed + 1)
    step_wall, reset_wall, resets, n, sim = 0.0, 0.0, 0, 0, 0.0
    cpu0 = time.process_time()
    while n < steps:
        a = np.clip(0.37 * rng.standard_normal(28), -1, 1).astype(np.float32)
        t = time.perf_counter()
        _, _, terminated, truncated, _ = env.step(a)
        step_wall += time.perf_counter() - t
        n += 1
        sim += env.config.control_period
        if terminated or truncated:
            t = time.perf_counter()
            env.reset(seed=seed + 1 + resets)
            reset_wall += time.perf_counter() - t
            resets += 1
    cpu = time.process_time() - cpu0
    env.close()
    total = step_wall + reset_wall
    return {"objects": ",".join(objects), "steps": n, "steps_per_s": n / total, "steps_per_cpu_s": n / cpu,
            "steps_per_s_physics_only": n / step_wall, "real_time_factor": sim / step_wall,
            "mean_reset_s": reset_wall / max(resets, 1), "resets": resets,
            "first_reset_per_object_s": first / len(objects)}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default="box_00,mug_00,fruit_00")
    p.add_argument("--split", default="seen", help="also measure the whole split mixed ('' to skip)")
    p.add_argument("--steps", type=int, default=400)
    p.add_argument("--contact", default="point")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rows = [measure([o], args.steps, args.contact, args.seed) for o in args.objects.split(",") if o]
    if args.split:
        from adadex_drake.objects.registry import list_objects
        rows.append(measure([e.name for e in list_objects(args.split)], args.steps, args.contact, args.seed))
        rows[-1]["objects"] = f"split {args.split}"
    print(f"{'objects':<16}{'steps/s':>9}{'/cpu-s':>8}{'physics':>9}{'RTF':>6}{'reset s':>9}{'first s':>9}")
    for r in rows:
        print(f"{r['objects']:<16}{r['steps_per_s']:>9.1f}{r['steps_per_cpu_s']:>8.1f}"
              f"{r['steps_per_s_physics_only']:>9.1f}"
              f"{r['real_time_factor']:>6.1f}{r['mean_reset_s']:>9.3f}{r['first_reset_per_object_s']:>9.2f}")
    print(json.dumps({"contact": args.contact, "seed": args.seed, "rows": rows}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
