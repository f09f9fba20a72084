"""What the pads' shear says while a grasp slides: a probe for a slip trigger (issue 17's remaining failures).

Some grasps come up but slide down through the fingers while every pad keeps pressing (eval_v15_unseen:
bottles slid 5-7 cm during the lift), so the lift check, which watches for pads letting go, never alarms.
A sliding contact sits on its friction cone: its tangential force is mu times its normal force. This reruns
scenes with an open-loop method and records, every 0.05 s of the first lift and hold, the object's slide in
the palm frame (ground truth: how far the object's origin moved in P since the lift started) and the pads'
normal and tangential forces from the plant's point contacts (point contact at the hand: every hand-object
contact is a point pair). Then it prints, per threshold on the pressing pads' shear ratio
R = sum |f_t| / (mu sum f_n), how many of the grasps that slid >= `--slid` were flagged before they had
slid 1 cm, and how many successes and drops were flagged at all.

    python benchmarks/lift_shear.py --objects bottle_00,bottle_01,bottle_02,box_02,cylinder_00 \
        --trials 6 --seed 101 --out results/lift_shear_dev.jsonl --workers 2

Development scenes only (seed 101 here): the reported scenes use seed 0. Rows are appended as scenes finish
(a rerun resumes); `--report` only prints the summary of the rows. The rows of docs/closed_loop.md's table:
`gunzip -c docs/results/dev_switch/lift_shear_dev.jsonl.gz > /tmp/s.jsonl && python benchmarks/lift_shear.py
--out /tmp/s.jsonl --report`.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from scene_runs import done_scenes, run_scenes, scene_rows  # noqa: E402


def pad_forces(contact_results, pads_by_geometry: dict) -> tuple[np.ndarray, np.ndarray]:
    """(normal N, tangential N) per pad (6,) from the point pairs between a pad and a body outside the hand."""
    fn, ft = np.zeros(6), np.zeros(6)
    for i in range(contact_results.num_point_pair_contacts()):
        info = contact_results.point_pair_contact_info(i)
        pair = info.point_pair()
        in_a, in_b = pair.id_A in pads_by_geometry, pair.id_B in pads_by_geometry
        if in_a == in_b:
            continue
        pad_id = pads_by_geometry[pair.id_A] if in_a else pads_by_geometry[pair.id_B]
        if pad_id == 0:
            continue
        f = np.asarray(info.contact_force())  # on body B, world frame
        n = np.asarray(pair.nhat_BA_W)
        normal = max(float(-f @ n), 0.0)
        fn[pad_id - 1] += normal
        ft[pad_id - 1] += float(np.linalg.norm(f + normal * n))  # f minus its normal part (-normal n)
    return fn, ft


def trace_scene(args) -> dict:
    """(object, trial, seed, method) -> a row with the lift-and-hold trace."""
    name, trial, seed, method = args
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.methods import MethodContext, build_method
    from adadex_drake.systems.grasp_sequencer import Mode
    from adadex_drake.systems.tactile_sensor import pad_geometry_map

    scenario = load_scenario()
    scenario.contact = "point"
    scenario = scenario.for_trial(name, seed)
    parts = build_method(method, MethodContext(seed=seed), scenario)
    pipeline = MakeGraspPipeline(scenario, proposer=parts.proposer, refinement=parts.refinement)
    station = pipeline.station
    pads = pad_geometry_map(station.plant, station.hand)
    mu_hand, mu_object = station.hand.spec.friction, station.object_model.friction
    mu = 2.0 * mu_hand * mu_object / (mu_hand + mu_object)  # Drake's combination of the two coefficients
    trace, state = [], {}

    def observe(t, mode, station, st_ctx):
        if state.get("ended"):
            return
        if mode not in (Mode.LIFT, Mode.HOLD):
            if trace:
                state["ended"] = True
            return
        pc = station.plant_context(st_ctx)
        X_PO = station.hand.palm_body.EvalPoseInWorld(pc).inverse() @ station.object_body.EvalPoseInWorld(pc)
        p0 = state.setdefault("p_PO0", X_PO.translation())
        fn, ft = pad_forces(station.GetOutputPort("plant.contact_results").Eval(st_ctx), pads)
        trace.append([round(t, 3), int(mode == Mode.HOLD), round(float(np.linalg.norm(X_PO.translation() - p0)), 4),
                      [round(float(x), 3) for x in fn], [round(float(x), 3) for x in ft]])

    result = run_episode(scenario, pipeline=pipeline, log=lambda *a: None, observer=observe)
    return {"object": name, "placement": int(trial), "seed": int(seed), "method": method, "mu": mu,
            "success": bool(result.success), "reason": result.reason, "trace": trace}


def shear_ratio(fn, ft, mu: float, min_force: float = 0.2) -> float:
    """R = sum |f_t| / (mu sum f_n) over the pads pressing at least `min_force` N (0 if none)."""
    fn, ft = np.asarray(fn), np.asarray(ft)
    pressing = fn >= min_force
    return float(ft[pressing].sum() / (mu * fn[pressing].sum())) if pressing.any() else 0.0


def _rise(row: dict) -> float:
    """The recorded rise (m) from the trial's reason, or the lift height for a success."""
    if row["success"]:
        return 0.2
    reason = row["reason"]
    return float(reason.split("rose ")[1].split(" ")[0]) if "rose " in reason else 0.2


def report(rows: list[dict], slid: float) -> None:
    """Three groups: drops (the object stayed on the table: rise < 5 cm), carried failures (came up, then
    not lifted high enough or slipped in the hold), successes; how often R crossed each threshold during
    the lift or hold in each, and for the carried failures how many before they had slid 1 cm."""
    traced = [r for r in rows if r["trace"]]
    drops = [r for r in traced if not r["success"] and _rise(r) < 0.05]
    carried = [r for r in traced if not r["success"] and _rise(r) >= 0.05]
    successes = [r for r in traced if r["success"]]
    print(f"{len(traced)} scenes traced: {len(successes)} successes, {len(carried)} carried failures (came up, "
          f"then fell short or slipped), {len(drops)} drops (the object stayed on the table)")
    for r in carried:
        print(f"  carried failure: {r['object']} #{r['placement']} {r['reason']}, slid "
              f"{100 * max(x[2] for x in r['trace']):.1f} cm in the palm frame")
    slides = sorted(100 * max(x[2] for x in r["trace"]) for r in successes)
    if slides:
        print(f"  successes slid {np.median(slides):.1f} cm (median), {slides[-1]:.1f} cm at most, in the palm "
              f"frame from the lift's start; {sum(x >= 100 * slid for x in slides)} of {len(slides)} >= "
              f"{100 * slid:.0f} cm")

    def flagged(r, before_slide=np.inf):
        for _, _, s, fn, ft in r["trace"]:
            if s >= before_slide:
                return False
            if shear_ratio(fn, ft, r["mu"]) >= threshold:
                return True
        return False

    print(f"{'R >=':>6}{'carried, before 1 cm':>22}{'carried, any time':>19}{'successes':>12}{'drops':>9}")
    for threshold in (0.6, 0.7, 0.8, 0.9, 0.95):
        print(f"{threshold:>6.2f}{sum(flagged(r, 0.01) for r in carried):>16d} / {len(carried):<3d}"
              f"{sum(flagged(r) for r in carried):>13d} / {len(carried):<3d}"
              f"{sum(flagged(r) for r in successes):>6d} / {len(successes):<3d}"
              f"{sum(flagged(r) for r in drops):>4d} / {len(drops)}")


def main(argv=None) -> int:
    from adadex_drake.eval.protocol import trial_seed

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default="", help="registry names, comma-separated (not needed with --report)")
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--seed", type=int, default=101, help="development seed (the reported scenes use 0)")
    p.add_argument("--method", default="no-adaptation", help="the open-loop method whose grasps are traced")
    p.add_argument("--slid", type=float, default=0.02, help="a grasp that slid this far (m) counts as a slide")
    p.add_argument("--out", required=True, help="JSON lines of the traced scenes (appended, resumable)")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--report", action="store_true", help="only print the summary of --out")
    args = p.parse_args(argv)
    out = Path(args.out)
    if not args.report:
        if not args.objects:
            p.error("--objects is required unless --report")
        done = done_scenes(out)
        tasks = [(o, k, trial_seed(args.seed, o, k), args.method) for o in args.objects.split(",")
                 for k in range(args.trials) if (o, k) not in done]
        print(f"{len(tasks)} scenes to trace ({len(done)} already in {out})")
        run_scenes(trace_scene, tasks, out, workers=args.workers,
                   describe=lambda r: f"{r['object']} #{r['placement']} {'lifted' if r['success'] else r['reason']}")
    report(scene_rows(out), args.slid)
    return 0


if __name__ == "__main__":
    sys.exit(main())
