"""Collects labelled grasp attempts into a zarr store, or reports on one.

    python -m adadex_drake.collect --split seen --attempts-per-object 200 --out data/seen.zarr --workers 2
    python -m adadex_drake.collect stats data/seen.zarr
    python -m adadex_drake.collect pairs data/seen.zarr [--metric combined|se3|joints|all]

Interrupt with Ctrl-C at any time and run the same command again: finished shards are kept and skipped,
interrupted ones are redone. `--ray ADDRESS` runs the same shards on a Ray cluster ("local" starts one
on this machine bound to 127.0.0.1).
"""

import argparse
import sys

import numpy as np
from tqdm import tqdm

from adadex_drake.config.scenario import CONTACT_MODELS, load_scenario
from adadex_drake.data.collector import changed_meshes, load_collect_config, plan_tasks, provenance, run_tasks
from adadex_drake.data.pairs import METRICS, PAIR_KINDS, PAPER_PAIRING, PairingRule, write_pairs
from adadex_drake.data.stats import format_stats, write_report
from adadex_drake.data.store import AttemptStore, shard_name
from adadex_drake.errors import AdadexError
from adadex_drake.objects.registry import SPLITS, TRAIN_EXTRA_SPLIT
from adadex_drake.objects.selection import resolve_objects


def _run(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.collect", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", default="seen", choices=[*SPLITS, "all", TRAIN_EXTRA_SPLIT],
                   help=f"objects to collect on; {TRAIN_EXTRA_SPLIT}: the registry's training-only extras "
                        "(more instances of the training categories, some lying on their side)")
    p.add_argument("--objects", help="comma-separated registry names, mesh files (.obj/.stl/.ply) or folders of "
                                     "them: your own objects (default: every object of --split)")
    p.add_argument("--strict", action="store_true",
                   help="stop on a mesh file that cannot be imported (default: skip it and say why)")
    p.add_argument("--attempts-per-object", type=int, default=200)
    p.add_argument("--out", required=True, help="store directory (created, or resumed if it exists)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--contact", choices=sorted(CONTACT_MODELS), default="point")
    p.add_argument("--ray", metavar="ADDRESS", help="Ray cluster address, or 'local'")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--scenario", help="station scenario YAML (default: the shipped one)")
    p.add_argument("--config", help="collection config YAML (see adadex_drake/data/collector.py CollectConfig)")
    args = p.parse_args(argv)
    if args.attempts_per_object < 1:
        p.error("--attempts-per-object must be >= 1")
    skipped = None if args.strict else []
    try:
        objects = resolve_objects(args.split, args.objects, skipped=skipped)
    except (AdadexError, KeyError, ValueError) as e:
        p.error(str(e))
    for s in skipped or []:
        print(f"skipped {s['file']}: {s['reason']}", file=sys.stderr)
    scenario = load_scenario(filename=args.scenario) if args.scenario else load_scenario()
    scenario.contact = args.contact
    config = load_collect_config(filename=args.config)
    prov = provenance(args.seed, ["python", "-m", "adadex_drake.collect", *argv])
    store = AttemptStore(args.out, create=True, attrs={"command": prov["command"], "seed": args.seed})
    done = store.finished_shards(repair=True, log=lambda m: tqdm.write(m))
    tasks = plan_tasks(str(store.path), objects, args.attempts_per_object, args.seed, scenario, config, prov)
    changed = changed_meshes(tasks, done)
    if changed:
        print(f"{args.out}: the store's shards of these objects came from other mesh files, so a resumed store "
              f"would mix two meshes under one name; use another --out:\n  " + "\n  ".join(changed),
              file=sys.stderr)
        return 2
    todo = [t for t in tasks if shard_name(t.object_name, t.shard_index) not in done]
    attempts = sum(a["num_attempts"] for a in done.values())
    successes = 0
    if done:
        rows, _ = store.read_all(fields=["success"])
        successes = int(rows["success"].sum())
    # A store may hold other objects' shards too (a training-extras command run into an existing store):
    # the counts below are of this command's shards.
    planned_done = len(tasks) - len(todo)
    other = len(done) - planned_done
    print(f"{len(objects)} objects, {len(tasks)} shards: {planned_done} already done, {len(todo)} to collect "
          f"({args.contact} contact, {args.workers if not args.ray else 'ray'} workers, seed {args.seed})"
          + (f"; the store holds {other} other shards" if other else ""))
    bar = tqdm(total=len(tasks) * config.attempts_per_shard, initial=planned_done * config.attempts_per_shard,
               unit="attempt", smoothing=0.1)
    try:
        for s in run_tasks(todo, workers=args.workers, ray_address=args.ray):
            attempts += s.attempts
            successes += s.successes
            bar.update(config.attempts_per_shard)  # a shard may record fewer (unreachable candidates)
            bar.set_postfix(success=f"{successes / max(attempts, 1):.0%}", shard=s.name)
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: {len(store.finished_shards(repair=False))} finished shards are kept in "
              f"{store.path}; run the same command again to resume", file=sys.stderr)
        return 130
    bar.close()
    for m in METRICS:
        write_pairs(store, m)
    stats, files = write_report(store)
    print(format_stats(stats))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


def _stats(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.collect stats")
    p.add_argument("store")
    p.add_argument("--out", help="report folder (default STORE/stats)")
    args = p.parse_args(argv)
    stats, files = write_report(AttemptStore(args.store), args.out)
    print(format_stats(stats))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


def _pairs(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.collect pairs")
    p.add_argument("store")
    p.add_argument("--metric", default="all", choices=[*METRICS, "all"])
    p.add_argument("--max-distance", type=float, default=PairingRule.max_distance,
                   help="largest d of a nearest-success pair (perturbations pair with their parent)")
    p.add_argument("--paper-pairing", action="store_true",
                   help="the paper's rule: every failure with its nearest success, no distance bound")
    args = p.parse_args(argv)
    rule = PAPER_PAIRING if args.paper_pairing else PairingRule(max_distance=args.max_distance)
    store = AttemptStore(args.store)
    for m in (METRICS if args.metric == "all" else (args.metric,)):
        pairs = write_pairs(store, m, rule)
        d = pairs["distance"]
        parents = int(np.sum(pairs["kind"] == PAIR_KINDS["parent"]))
        print(f"{m}: {len(d)} pairs ({parents} with the parent success)"
              + (f", distance median {float(np.median(d)):.3f}" if len(d) else ""))
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "stats":
        return _stats(argv[1:])
    if argv and argv[0] == "pairs":
        return _pairs(argv[1:])
    return _run(argv)


if __name__ == "__main__":
    sys.exit(main())
