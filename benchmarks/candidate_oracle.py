"""Which contact hypotheses lift, and can the contact-map model tell them apart before contact?

For every scene (object, placement), the data engine's executor observes the object at rest and executes:

- the heuristic proposer's contact hypotheses (`planning.heuristic_proposer.HeuristicGraspProposer.hypotheses`):
  the thumb-opposition grasp across 8 horizontal directions (45 deg apart, the narrowest first: the
  heuristic's own grasp) at the default height, and the narrowest at two other heights;
- the pose generator's grasp (the deployed no-adaptation first grasp), and the same grasp decoded through
  the contact map around it (`planning.map_decoder`: `map_around_grasp` + `ContactMapDecoder`).

Each row keeps, per candidate, the outcome, the IK targets, the contact-map model's per-pad probability
at each target and the DexDiffuser vision evaluator's P(lift) of the grasp before contact
(`models.diffuser.BPSGraspEvaluator`, shipped `diffuser_evaluator`, trained on the data engine's attempts),
so rankings can be compared offline: the heuristic's pick (the first), the best of all (an upper bound),
and the candidate the map or the evaluator scores highest. With `--grasp-cmap CHECKPOINT` (a model of
`python -m adadex_drake.train grasp_cmap`) each candidate also keeps the points that model predicts each pad
will touch at that grasp (`predicted_pad_points`, pads 1..6). JSON lines, resumable; the evaluation's
sequencer (not the collection timings), point contact.

    python benchmarks/candidate_oracle.py --split all --placements 1 --seed 11 --out results/cand_s11.jsonl

Choose settings on other seeds than the evaluation's (scene seeds from this --seed via
`data.collector.shard_seed`).
"""

import argparse
import sys
from pathlib import Path

import numpy as np
from scene_runs import done_scenes, run_scenes

YAWS_DEG = (0.0, 45.0, 90.0, 135.0)
EXTRA_HEIGHTS = (0.25, 0.6)


def run_scene(object_name: str, placement: int, seed: int, weights: str | None,
              grasp_cmap: str | None = None) -> dict:
    import torch

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.data.collector import shard_seed
    from adadex_drake.data.executor import AttemptExecutor, Unreachable
    from adadex_drake.hand.state import HandState
    from adadex_drake.models.pretrained import load_grasp_contact_map, load_models
    from adadex_drake.planning.contact_ik import ContactIKError
    from adadex_drake.planning.hand_kinematics import PadKinematics
    from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicGraspProposer
    from adadex_drake.planning.map_decoder import ContactMapDecoder, map_around_grasp
    from adadex_drake.systems.contact_map_generator import ContactMapGenerator
    from adadex_drake.systems.grasp_pose_generator import GraspPoseGeneratorSystem
    from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, state_to_C

    torch.set_num_threads(1)
    s_seed = shard_seed(seed, object_name, placement)
    scenario = load_scenario(data="contact: point\n").for_trial(object_name, s_seed)
    rng = np.random.default_rng(s_seed)
    ex = AttemptExecutor(scenario)
    obs = ex.observe(rng)
    xyz, rgb = obs.xyz_W, obs.rgb
    models = load_models(weights, names=("cmap", "pose"))
    labels, probs = ContactMapGenerator(models.contact_map).predict(xyz, rgb)
    row = {"object": object_name, "placement": placement, "scene_seed": s_seed, "candidates": [],
           "map_contact_fraction": float(np.mean(labels > 0)), "errors": []}
    from scipy.spatial import cKDTree
    tree = cKDTree(xyz)
    evaluator = _vision_evaluator(weights)
    p_WC = cloud_frame(xyz)
    xyz_C = torch.from_numpy(cloud_to_C(xyz, p_WC).astype(np.float32))[None]
    with torch.no_grad():
        cloud_code = evaluator.encode_cloud(xyz_C)
    map_model = load_grasp_contact_map(grasp_cmap) if grasp_cmap else None
    p_obj = torch.cat([xyz_C, torch.as_tensor(rgb, dtype=torch.float32)[None]], dim=-1)
    kin = PadKinematics()

    def execute(name: str, grasp_W: HandState, targets: dict | None):
        entry = {"name": name, "state": grasp_W.to_vector().tolist()}
        kin.set_state(grasp_W)
        pads = kin.pad_positions()
        d, idx = tree.query(pads)
        entry["pad_surface_m"] = d.tolist()
        entry["pad_probs"] = probs[idx].tolist()  # (6, 7): the map model's softmax at each pad's nearest point
        s_C = torch.from_numpy(state_to_C(grasp_W, p_WC).to_vector().astype(np.float32))[None]
        with torch.no_grad():
            entry["evaluator_p"] = float(torch.sigmoid(evaluator(cloud_code, s_C))[0])
        if map_model is not None:
            labels_pred = map_model.predict(p_obj, s_C)[0][0].numpy()
            entry["predicted_pad_points"] = [int((labels_pred == k).sum()) for k in range(1, 7)]
        if targets:
            entry["targets"] = {int(k): np.asarray(v).tolist() for k, v in targets.items()}
        try:
            rec = ex.run(grasp_W)
            entry["success"] = bool(rec.success)
            entry["reason"] = rec.reason
            entry["touch_pads"] = [int(k) + 1 for k in np.flatnonzero(np.asarray(rec.in_contact) > 0)]
            entry["force"] = float(np.sum(rec.force))
        except Unreachable as e:
            entry["success"] = False
            entry["reason"] = f"unreachable: {e}"
        row["candidates"].append(entry)

    heuristic = HeuristicGraspProposer(table_top_z=scenario.table.top_z)
    hyps = heuristic.hypotheses(xyz, yaw_offsets=tuple(np.deg2rad(YAWS_DEG)), both_sides=True)
    hyps += heuristic.hypotheses(xyz, height_fractions=EXTRA_HEIGHTS)
    for h in hyps:
        try:
            execute(f"hypothesis: {h.label}", heuristic.solve(h), h.targets)
        except GraspProposalError as e:
            row["candidates"].append({"name": f"hypothesis: {h.label}", "success": False, "reason": f"ik: {e}"})
    try:
        pose_W = HandState.from_vector(GraspPoseGeneratorSystem(models.pose).propose(xyz, rgb, labels)[0])
        execute("pose generator", pose_W, None)
        kin.set_state(pose_W)
        m = map_around_grasp(xyz, probs, kin.pad_positions())
        decoder = ContactMapDecoder()
        execute("pose generator, decoded from the map around it", decoder.decode(xyz, m, pose_W),
                decoder.targets(xyz, m))
    except (ValueError, ContactIKError) as e:
        row["errors"].append(f"pose generator: {e}")
    return row


def _vision_evaluator(weights: str | None):
    """The shipped (or `weights`) DexDiffuser vision evaluator."""
    from pathlib import Path

    from adadex_drake.data.schema import NUM_OBJECT_POINTS
    from adadex_drake.models.checkpoints import load_checkpoint
    from adadex_drake.models.pretrained import KINDS, _checkpoint, shipped_weights_dir
    folder = Path(weights) if weights else shipped_weights_dir()
    model = load_checkpoint(_checkpoint(folder, "diffuser_evaluator"), expected_kind=KINDS["diffuser_evaluator"],
                            num_points=NUM_OBJECT_POINTS)
    return model.eval()


def _task(args):
    return run_scene(*args)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--split", default="all")
    p.add_argument("--objects", help="comma-separated registry names or mesh files (overrides --split)")
    p.add_argument("--placements", type=int, default=1, help="scenes per object")
    p.add_argument("--seed", type=int, default=11)
    p.add_argument("--weights", default=None, help="trained models folder (default: the shipped weights)")
    p.add_argument("--grasp-cmap", help="grasp-conditioned contact map checkpoint: record its predicted touch")
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--out", type=Path, required=True, help="JSON lines, one per scene (resumed)")
    args = p.parse_args(argv)
    from adadex_drake.objects.registry import list_objects
    split = None if args.split == "all" else args.split
    objects = args.objects.split(",") if args.objects else [e.name for e in list_objects(split)]
    done = done_scenes(args.out)
    tasks = [(o, k, args.seed, args.weights, args.grasp_cmap) for k in range(args.placements) for o in objects
             if (o, k) not in done]
    print(f"{len(tasks)} scene(s) to run, {len(done)} done -> {args.out}", file=sys.stderr)
    run_scenes(_task, tasks, args.out, workers=args.workers, describe=lambda row: (
        f"{row['object']} #{row['placement']}: "
        + "".join("1" if c.get("success") else "0" for c in row["candidates"])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
