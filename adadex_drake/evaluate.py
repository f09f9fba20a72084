"""Evaluates grasping methods on the object splits and writes the paper-style report.

    python -m adadex_drake.evaluate --split seen --method heuristic,no-adaptation,adadexgrasp \\
        --trials-per-object 10 --workers 2 --weights runs/NAME --out results/NAME
    python -m adadex_drake.evaluate --objects ~/meshes/ --scale 0.001 --method adadexgrasp --out results/mine
    python -m adadex_drake.evaluate report results/NAME        # rebuild the report from trials.jsonl
    python -m adadex_drake.evaluate merge results/ALL results/A results/B   # one report from several runs
    python -m adadex_drake.evaluate --list-methods

A trial is (method, split, object, trial index); its seed comes from (--seed, object, trial index) only,
so every method sees the same placements and camera noise (paired comparison). Each finished trial is
appended to OUT/trials.jsonl; interrupt with Ctrl-C at any time and run the same command again to finish
(finished trials are skipped). The report (results.json / .csv / .md, PNG plots) is written at the end.

--objects takes registry names, mesh files or folders of meshes (comma-separated; meshes get split "user")
and overrides --split. The default contact model is point contact: 3-4x faster than hydroelastic in our
prototype timings, and the data engine's default, so the models are evaluated under the physics they were
trained on; use --contact hydroelastic for the compliant-fingertip physics. Methods: see --list-methods
and docs/evaluation.md. Exit status: 0 done, 2 bad input (unknown method, missing weights, bad object),
130 interrupted.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    from adadex_drake.config.scenario import CONTACT_MODELS
    p = argparse.ArgumentParser(prog="python -m adadex_drake.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", default="seen", choices=["seen", "unseen_objects", "unseen_categories", "all"])
    p.add_argument("--method", default="heuristic", help="method name(s), comma-separated (see --list-methods)")
    p.add_argument("--trials-per-object", type=int, default=10)
    p.add_argument("--workers", type=int, default=1, help="worker processes (spawned; 1 torch thread each)")
    p.add_argument("--ray", metavar="ADDRESS", help="run the trials on Ray: a cluster address, or 'local'")
    p.add_argument("--objects", help="registry names, mesh files or mesh folders, comma-separated (overrides --split)")
    p.add_argument("--scale", type=float, default=1.0, help="scale of mesh files to metres (e.g. 0.001 for mm)")
    p.add_argument("--weights", help="trained models folder (runs/NAME); default: the shipped weights")
    p.add_argument("--ppo-policy", help="the ppo method's policy: a run folder of `python -m adadex_drake.rl "
                                        "train` or a model .zip (default: <weights>/ppo/)")
    p.add_argument("--ablation-weights", help="run folder with the ablations' <model>-<ablation>/ folders "
                                              "(default: --weights)")
    p.add_argument("--contact", choices=sorted(CONTACT_MODELS), default="point",
                   help="contact model (default point: 3-4x faster, the data engine's default)")
    p.add_argument("--seed", type=int, default=0, help="command seed; trial seeds derive from it")
    p.add_argument("--scenario", help="station scenario YAML (default: the shipped one)")
    p.add_argument("--tau", type=float, default=0.5, help="closed loop: success threshold (paper 0.5)")
    p.add_argument("--max-iterations", type=int, default=5, help="closed loop: corrections at most, K (paper 5)")
    p.add_argument("--num-candidates", type=int, default=1,
                   help="learned proposer: candidates drawn by a stochastic pose generator (first is used)")
    p.add_argument("--analytic-candidates", type=int, default=16, help="analytic baseline: grasps optimised per trial")
    p.add_argument("--map-grasp", default="",
                   help="YAML overrides of the decoded first grasp's MapGraspConfig, e.g. 'hypotheses: false'")
    p.add_argument("--max-sim-time", type=float, default=40.0,
                   help="simulated seconds per trial at most (K = 5 re-grasps take ~26 s)")
    p.add_argument("--push-test", action="store_true",
                   help="stricter peer test: after the hold push the object with 1 g along +-x, +-y, +-z")
    p.add_argument("--out", help="output folder (created, or resumed)")
    p.add_argument("--retry-errors", action="store_true",
                   help="when resuming, also rerun the trials recorded with an error (the trial raised, or its "
                        "judge / corrector did; after fixing the cause); "
                        "each new record replaces the old one")
    p.add_argument("--strict", action="store_true",
                   help="stop when a mesh file of --objects cannot be imported (default: skip it, say why, and "
                        "list it in the report)")
    p.add_argument("--list-methods", action="store_true", help="print the methods and exit")
    return p


def _list_methods() -> int:
    from adadex_drake.eval.methods import METHODS
    for name, spec in METHODS.items():
        tag = "" if spec.implemented else " [not implemented]"
        needs = f" (needs {', '.join(spec.models)})" if spec.models else ""
        print(f"{name:32s} {spec.description}{needs}{tag}")
    return 0


def _report(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.evaluate report")
    p.add_argument("out", help="an evaluation folder (with trials.jsonl)")
    args = p.parse_args(argv)
    from adadex_drake.eval.report import write_report
    try:
        files = write_report(args.out, log=print)
    except FileNotFoundError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    _print_table(Path(args.out))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0


def _merge(argv) -> int:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.evaluate merge",
                                description="merge evaluation folders with the same settings into one report")
    p.add_argument("out", help="a new output folder")
    p.add_argument("sources", nargs="+", help="evaluation folders (config.json + trials.jsonl)")
    args = p.parse_args(argv)
    from adadex_drake.eval.merge import MergeError, merge_evaluations
    try:
        cfg = merge_evaluations(args.out, args.sources)
    except MergeError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"merged {sum(s['trials'] for s in cfg['merged_from'])} trial records from {len(args.sources)} "
          f"folder(s) into {args.out} ({len(cfg['methods'])} methods)")
    return _report([args.out])


def _print_table(out: Path) -> None:
    md = (out / "results.md").read_text().splitlines()
    try:
        start = md.index("## Success rate") + 2
    except ValueError:
        return
    for line in md[start:]:
        if not line.startswith("|"):
            break
        print(line)


def _run(argv) -> int:
    p = _parser()
    args = p.parse_args(argv)
    if args.list_methods:
        return _list_methods()
    if not args.out:
        p.error("--out is required (e.g. --out results/NAME)")
    if args.trials_per_object < 1:
        p.error("--trials-per-object must be >= 1")
    if args.workers < 1:
        p.error("--workers must be >= 1")

    from pydrake.common.yaml import yaml_dump_typed
    from tqdm import tqdm

    from adadex_drake.atomic_io import write_json_atomic
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.eval.methods import MethodError, check_method
    from adadex_drake.eval.protocol import (
        EvalConfig,
        TrialLog,
        TrialTask,
        build_object_models,
        check_resumable,
        error_text,
        has_error,
        merged_config,
        one_task_per_object,
        plan_trials,
        run_trials,
    )
    from adadex_drake.eval.report import write_report
    from adadex_drake.objects import MeshImportError
    from adadex_drake.objects.registry import UnknownObjectError
    from adadex_drake.objects.selection import resolve_objects

    def fail(msg: str) -> int:
        print(f"python -m adadex_drake.evaluate: error: {msg}", file=sys.stderr)
        return 2

    methods = list(dict.fromkeys(m.strip() for m in args.method.split(",") if m.strip()))
    if not methods:
        return fail("--method: no method given")
    cfg = EvalConfig(seed=args.seed, contact=args.contact, weights=args.weights, ablation_weights=args.ablation_weights,
                     tau=args.tau, max_iterations=args.max_iterations, num_candidates=args.num_candidates,
                     analytic_candidates=args.analytic_candidates, max_sim_time=args.max_sim_time,
                     push_test=args.push_test, ppo_policy=args.ppo_policy, map_grasp=args.map_grasp,
                     methods=methods,
                     trials_per_object=args.trials_per_object,
                     command=shlex.join(["python", "-m", "adadex_drake.evaluate", *argv]))
    ctx = cfg.context()
    for m in methods:
        try:
            check_method(m, ctx)
        except (MethodError, NotImplementedError) as e:
            return fail(str(e))
    skipped = None if args.strict else []
    try:
        objects = resolve_objects(args.split, args.objects, scale=args.scale, skipped=skipped)
    except (UnknownObjectError, MeshImportError, ValueError, FileNotFoundError) as e:
        return fail(str(e) + (" (--strict: stopping at the first mesh that cannot be imported)"
                              if args.strict and isinstance(e, MeshImportError) else ""))
    for s in skipped or []:
        print(f"skipping {s['file']}: {s['reason']}", file=sys.stderr)
    if skipped:
        print(f"{len(skipped)} mesh file(s) skipped, {len(objects)} object(s) kept (--strict stops instead); "
              "the report lists them", file=sys.stderr)
    try:
        scenario = load_scenario(filename=args.scenario) if args.scenario else load_scenario()
        scenario.contact = args.contact
        scenario.validate()
        from adadex_drake.systems.grasp_refinement import RefinementConfig
        RefinementConfig(tau=args.tau, max_iterations=args.max_iterations)
    except (ValueError, FileNotFoundError) as e:
        return fail(str(e))
    cfg.scenario_yaml = yaml_dump_typed(scenario)
    cfg.objects = [o.__dict__.copy() for o in objects]
    cfg.skipped_objects = list(skipped or [])

    out = Path(args.out)
    try:
        old = check_resumable(out, cfg)
    except ValueError as e:
        return fail(str(e))
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "config.json", merged_config(old, cfg))
    log = TrialLog(out / "trials.jsonl")
    done_records = log.load(repair=True, log=lambda m: print(m, file=sys.stderr))
    if args.retry_errors:
        retried = [r for r in done_records if has_error(r)]
        done_records = [r for r in done_records if not has_error(r)]
        if retried:
            print(f"--retry-errors: rerunning {len(retried)} trial(s) recorded with an error", file=sys.stderr)
    done = {TrialLog.key(r) for r in done_records}
    trials = plan_trials(methods, objects, args.trials_per_object, args.seed)
    todo = [t for t in trials if t.key not in done]
    tasks = [TrialTask(t, cfg.scenario_yaml, ctx, args.max_sim_time, args.push_test) for t in todo]

    planned = {t.key for t in trials}
    tally = {m: [0, 0] for m in methods}  # successes, trials (of this command's plan)
    for r in done_records:
        if TrialLog.key(r) in planned:
            tally[r["method"]][0] += int(bool(r["success"]))
            tally[r["method"]][1] += 1
    where = f"ray {args.ray}" if args.ray else f"{args.workers} worker{'s' * (args.workers > 1)}"
    print(f"{len(methods)} method(s) x {len(objects)} object(s) x {args.trials_per_object} trials = {len(trials)} "
          f"trials: {len(trials) - len(todo)} already done, {len(todo)} to run ({args.contact} contact, {where}, "
          f"seed {args.seed}) -> {out}")
    if tasks and not args.ray:  # each object's model once, before the trials (Ray workers keep their own caches)
        objects_todo = one_task_per_object(tasks)
        for built in tqdm(build_object_models(objects_todo, workers=args.workers), total=len(objects_todo),
                          unit="object", desc="object models", dynamic_ncols=True):
            if built["error"]:
                tqdm.write(f"object {built['object']}: its model could not be written ({built['error']}); its "
                           "trials will record the error")
    bar = tqdm(total=len(trials), initial=len(trials) - len(todo), unit="trial", smoothing=0.1, dynamic_ncols=True)

    def postfix() -> str:
        return " ".join(f"{m} {100 * k / n:.0f}% ({n})" for m, (k, n) in tally.items() if n)

    bar.set_postfix_str(postfix())
    errors = 0
    try:
        for rec in run_trials(tasks, workers=args.workers, ray_address=args.ray):
            log.append(rec)
            tally[rec["method"]][0] += int(bool(rec["success"]))
            tally[rec["method"]][1] += 1
            if has_error(rec):
                errors += 1
                tqdm.write(f"trial {rec['method']} / {rec['object']} #{rec['trial']}: error: {error_text(rec)}")
            bar.update(1)
            bar.set_postfix_str(postfix())
    except KeyboardInterrupt:
        bar.close()
        print(f"\ninterrupted: the finished trials are kept in {log.path}; run the same command again to resume",
              file=sys.stderr)
        if log.path.exists():
            try:
                write_report(out)
                print(f"partial report in {out}/results.md", file=sys.stderr)
            except Exception as e:  # a partial report is a convenience; never mask the interrupt
                print(f"(no partial report: {e})", file=sys.stderr)
        return 130
    bar.close()
    files = write_report(out)
    _print_table(out)
    if errors:
        print(f"warning: {errors} trial(s) recorded an error (see 'error' and 'refinement_errors' in {log.path}; "
              f"once fixed, rerun them with the same command and --retry-errors)", file=sys.stderr)
    print("wrote " + ", ".join(str(f) for f in [log.path, *files]))
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "report":
        return _report(argv[1:])
    if argv and argv[0] == "merge":
        return _merge(argv[1:])
    return _run(argv)


if __name__ == "__main__":
    sys.exit(main())
