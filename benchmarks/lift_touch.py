"""What the pads feel while a grasp lifts: how many failing grasps lose their touch on the way up.

The paper's loop judges the touch once, before the lift; on real meshes most failures are drops during the
lift whose pre-lift touch looks like a success's (docs/closed_loop.md). This reruns the trials of an
evaluation (a `trials.jsonl[.gz]` of `python -m adadex_drake.evaluate`; the same scenes, seeds and method,
open loop by default) and records, every 0.05 s of the first lift, the palm's rise and the pads pressing at least
`--min-intensity`; then prints, for successes and failures, how many had fewer than `--min-pads` pressing
at some point of the lift (what `RefinementConfig.lift_check` watches) and at what palm rise.

    python benchmarks/lift_touch.py docs/results/dev_switch/pbdev_chart.trials.jsonl.gz \
        --out results/lift_touch_pbdev.jsonl --workers 2

Rows are appended as trials finish (a rerun resumes); `--report` only prints the summary of the rows.
"""

import argparse
import gzip
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scene_runs import done_scenes, run_scenes, scene_rows  # noqa: E402


def trace_trial(args) -> dict:
    """Reruns one trial: (object, trial, object_spec, seed, method, contact) -> a row with the lift trace."""
    name, trial, spec, seed, method, contact = args
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.methods import MethodContext, build_method
    from adadex_drake.systems.grasp_sequencer import Mode

    scenario = load_scenario()
    scenario.contact = contact
    scenario = scenario.for_trial(spec, seed)
    parts = build_method(method, MethodContext(seed=seed), scenario)
    pipeline = MakeGraspPipeline(scenario, proposer=parts.proposer, refinement=parts.refinement)
    trace, last = [], {}

    def observe(t, mode, station, st_ctx):
        """Samples the first lift only (a closed-loop method may abort it and lift again)."""
        if last.get("ended"):
            return
        z = float(station.hand.palm_body.EvalPoseInWorld(station.plant_context(st_ctx)).translation()[2])
        intensity = station.GetOutputPort("tactile.intensity").Eval(st_ctx)
        if mode == Mode.LIFT:
            if not trace:
                trace.append([0.0, last.get("pads", intensity.tolist())])  # the touch just before the lift
                last["z0"] = last.get("z", z)
            trace.append([z - last["z0"], intensity.tolist()])
        elif trace:
            last["ended"] = True
        else:
            last.update(z=z, pads=intensity.tolist())

    result = run_episode(scenario, pipeline=pipeline, log=lambda *a: None, observer=observe)
    return {"object": name, "placement": int(trial), "seed": int(seed), "method": method,
            "success": bool(result.success), "reason": result.reason,
            "lift": [[round(r, 4), [round(c, 3) for c in pads]] for r, pads in trace]}


def first_loss(row: dict, min_pads: int, min_intensity: float):
    """The palm rise (m) at the first lift sample with fewer than `min_pads` pads at `min_intensity`, or None."""
    for rise, pads in row["lift"]:
        if int(np.sum(np.asarray(pads) >= min_intensity)) < min_pads:
            return rise
    return None


def report(rows: list[dict], min_pads: int, min_intensity: float) -> None:
    print(f"{len(rows)} trials; 'lost': fewer than {min_pads} pad(s) at intensity >= {min_intensity:g} at some "
          f"sample of the lift")
    for label, keep in (("successes", True), ("failures", False)):
        group = [r for r in rows if r["success"] == keep]
        losses = [first_loss(r, min_pads, min_intensity) for r in group]
        rises = sorted(100 * x for x in losses if x is not None)
        print(f"  {label:10s} {len(group):4d}  lost during the lift {len(rises):4d}"
              + (f"  palm rise at the loss (cm): median {np.median(rises):.1f}, "
                 f"{sum(x <= 6 for x in rises)} within 6 cm" if rises else ""))
    missed = {}
    for r in rows:
        if not r["success"] and first_loss(r, min_pads, min_intensity) is None:
            key = r["reason"].split("(")[0].strip()
            missed[key] = missed.get(key, 0) + 1
    print("  failures the pads keep touching:", ", ".join(f"{k} {v}" for k, v in missed.items()) or "none")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("trials", nargs="+", help="trials.jsonl[.gz] files of evaluate (their scenes are rerun)")
    p.add_argument("--out", required=True, help="JSON lines of the traced trials (appended, resumable)")
    p.add_argument("--method", default="no-adaptation", help="method to rerun on those scenes")
    p.add_argument("--contact", default="point", choices=("point", "hydroelastic"))
    p.add_argument("--min-pads", default="1,2", help="comma-separated: one summary per value (the lift "
                   "check's alarm is fewer than this many pads pressing; RefinementConfig.lift_check_min_pads 1)")
    p.add_argument("--min-intensity", type=float, default=0.05)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--report", action="store_true", help="only print the summary of --out")
    args = p.parse_args(argv)
    out = Path(args.out)
    if not args.report:
        scenes = {}
        for path in args.trials:
            with (gzip.open(path, "rt") if path.endswith(".gz") else open(path)) as f:
                for line in f:
                    r = json.loads(line)
                    scenes.setdefault((r["object"], r["trial"]), (r["object_spec"], r["seed"]))
        done = done_scenes(out)
        tasks = [(o, t, spec, seed, args.method, args.contact) for (o, t), (spec, seed) in sorted(scenes.items())
                 if (o, t) not in done]
        print(f"{len(scenes)} scenes, {len(scenes) - len(tasks)} already traced, {len(tasks)} to run")
        run_scenes(trace_trial, tasks, out, workers=args.workers,
                   describe=lambda r: f"{r['object']} #{r['placement']} {'lifted' if r['success'] else r['reason']}")
    rows = scene_rows(out)
    for min_pads in (int(v) for v in args.min_pads.split(",")):
        report(rows, min_pads, args.min_intensity)
    return 0


if __name__ == "__main__":
    sys.exit(main())
