"""Data-engine throughput: synthesized candidates per second and executed attempts per core-hour.

    python benchmarks/data_speed.py [--objects box_00,mug_00] [--contacts point,hydroelastic] [--seed 0]
        [--full-attempts]   # also run every shard without stopping decided failures, side by side

1. Synthesis: `GraspSynthesizer.synthesize` for `--num` candidates on each object, one torch thread,
   timed after a warm-up call; prints candidates/s, the share passing the collector's filter, the
   joint-angle entropy and the penetration percentiles. (For scale: a published GPU synthesizer reaches
   about 49 grasps/s on an RTX 3090.)
2. Execution: one full collection shard (the default CollectConfig: 25 attempts incl. synthesis,
   station build and camera render) per object and contact model, in a fresh single-threaded process;
   prints attempts per core-hour (everything a shard does, divided by its wall time), the same per hour
   of the process's CPU time (robust to a shared or throttled machine, whose wall time stretches), the
   attempts' own mean wall time and simulated time. With `--full-attempts` each shard runs a second time with
   `CollectConfig.stop_decided_failures` off (every attempt simulated to the end of its hold), and the
   row says whether both runs gave the same labels.
Run it on otherwise idle cores: the figures are per core.
"""

import argparse
import json
import os
import subprocess
import sys
import time

SHARD = r"""
import json, sys, tempfile, time, torch
torch.set_num_threads(1)
from adadex_drake.data.collector import CollectConfig, plan_tasks, provenance, run_shard
from adadex_drake.data.store import AttemptStore
from adadex_drake.config.scenario import load_scenario
obj, contact, seed, stop = sys.argv[1], sys.argv[2], int(sys.argv[3]), sys.argv[4] == "1"
s = load_scenario(); s.contact = contact
d = tempfile.mkdtemp()
store = AttemptStore(d + "/b.zarr", create=True)
cfg = CollectConfig(); cfg.stop_decided_failures = stop
task = plan_tasks(str(store.path), [obj], 25, seed, s, cfg, provenance(seed))[0]
t, c = time.perf_counter(), time.process_time()
summary = run_shard(task)
wall, cpu = time.perf_counter() - t, time.process_time() - c
rows, _ = store.read_all(fields=["wall_time", "success", "outcome", "sim_time"])
print(json.dumps(dict(attempts=summary.attempts, successes=summary.successes, unreachable=summary.unreachable,
                      wall=wall, cpu=cpu, attempt_wall=float(rows["wall_time"].mean()),
                      sim=float(rows["sim_time"].mean()),
                      labels=[int(o) for o in rows["outcome"]])))
"""


def synthesis_figures(objects, num, seed):
    import numpy as np
    import torch

    from adadex_drake.data.collector import CollectConfig
    from adadex_drake.data.synthesis import GraspSynthesizer, joint_angle_entropy
    from adadex_drake.objects.registry import resolve_object

    torch.set_num_threads(1)
    cfg = CollectConfig()
    synth = GraspSynthesizer(config=cfg.synthesis)
    print(f"synthesis ({num} candidates, 1 thread)")
    print(f"{'object':<12}{'cand/s':>8}{'pass':>7}{'entropy':>9}{'pen p50 mm':>11}{'p90':>7}{'max':>7}")
    for name in objects:
        model = resolve_object(name)
        synth.synthesize(model.mesh, 8, seed=seed, table_z=model.bottom_z)  # warm-up (SDF, caches)
        t = time.perf_counter()
        r = synth.synthesize(model.mesh, num, seed=seed, table_z=model.bottom_z)
        dt = time.perf_counter() - t
        ok = (r.penetration <= cfg.max_penetration) & (r.contact_distance <= cfg.max_contact_distance)
        pen = np.percentile(r.penetration * 1000, [50, 90, 100])
        print(f"{name:<12}{num / dt:>8.2f}{ok.mean():>7.0%}{joint_angle_entropy(r.states[:, 7:]):>9.2f}"
              f"{pen[0]:>11.2f}{pen[1]:>7.2f}{pen[2]:>7.2f}")


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default="box_00,mug_00")
    p.add_argument("--contacts", default="point,hydroelastic")
    p.add_argument("--num", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--full-attempts", action="store_true",
                   help="also run each shard with every attempt simulated to its end (side by side)")
    args = p.parse_args()
    objects = args.objects.split(",")
    synthesis_figures(objects, args.num, args.seed)
    print("\nexecution (one 25-attempt shard per row, 1 thread, fresh process)")
    print(f"{'object':<12}{'contact':<14}{'run':<10}{'attempts':>9}{'success':>9}{'s/attempt':>10}"
          f"{'sim s':>7}{'attempts/core-h':>16}{'per CPU-h':>10}  labels")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    modes = [("stopped", "1"), ("full", "0")] if args.full_attempts else [("stopped", "1")]
    for contact in args.contacts.split(","):
        for obj in objects:
            labels = {}
            for mode, flag in modes:
                out = subprocess.run([sys.executable, "-c", SHARD, obj, contact, str(args.seed), flag],
                                     capture_output=True, text=True, env=env)
                if out.returncode != 0:
                    print(f"{obj:<12}{contact:<14}{mode:<10} failed: {out.stderr.strip().splitlines()[-1:]}")
                    continue
                r = json.loads(out.stdout.strip().splitlines()[-1])
                labels[mode] = r["labels"]
                rate = r["attempts"] / r["wall"] * 3600
                same = "" if len(labels) < 2 else ("same" if labels["full"] == labels["stopped"] else "DIFFER")
                share = r["successes"] / max(r["attempts"], 1)
                print(f"{obj:<12}{contact:<14}{mode:<10}{r['attempts']:>9}{share:>9.0%}{r['attempt_wall']:>10.2f}"
                      f"{r['sim']:>7.2f}{rate:>16.0f}{r['attempts'] / r['cpu'] * 3600:>10.0f}  {same}")


if __name__ == "__main__":
    main()
