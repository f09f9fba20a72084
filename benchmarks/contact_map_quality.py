"""How close are the contact maps the generators draw to the maps measured in successful grasps?

For each successful attempt of a store (its object cloud in frame C, its measured contact map M*: pad id
per point, 0 = none, and its commanded grasp s*), every map below is compared with M*:

- `no contact`: the trivial map (every point 0);
- `unconditional model`: the paper's per-point generator (`ContactMapGenerator`, argmax of its softmax);
- `model | first hypothesis`: one draw of the deployed conditioned map, `planning.map_decoder.map_around_grasp`
  around the first contact hypothesis's pads (the deployed first grasp on most scenes); each draw is one
  region per pad;
- `model | best of K hypotheses`: the draw (one per hypothesis, the deployed order) closest to M* by IoU:
  what a perfect choice among the draws would give;
- `geometry | first hypothesis`: regions with no model: each point within the tactile mapping radius
  (1.2 cm, the radius the measured maps are drawn with) of a pad goes to the nearest such pad, the map the
  grasp would leave if every pad touched at its frame origin: what the model adds to the geometry;
- `model | measured grasp` and `geometry | measured grasp`: the conditioned map around s* itself;
- with `--grasp-cmap RUN` (a model of `python -m adadex_drake.train grasp_cmap`, which sees the grasp:
  the pads' offsets from every point), `learned | first hypothesis` and `learned | measured grasp`: the
  arg-max of that model's map for the grasp, the only map here that is learned *given* the grasp.

Figures (means over attempts): contact fraction (M*'s is the reference), contact IoU (points in contact in
both / in either), the share of M*'s pads (regions of >= 3 points) the map has a region for, and the
median distance (cm) between a pad's region centroid in the map and in M*, over the pads both have.

    python benchmarks/contact_map_quality.py data/diag_uc.zarr [--objects a,b] [--max-attempts 200] [--seed 0]
        [--grasp-cmap runs/NAME/grasp_cmap/best] [--plot maps.png]

`--plot` draws the first few attempts' clouds (one per object) coloured by pad: the measured map, the
geometry's and (with `--grasp-cmap`) the learned map at the measured grasp, the pads as crosses.

Use a store of objects the contact-map model never trained on (another split, or `collect --objects` on
your own meshes) for generalisation figures; docs/first_grasp.md quotes them.
"""

import argparse
import sys

import numpy as np

MIN_REGION_POINTS = 3


def regions(labels: np.ndarray, xyz: np.ndarray) -> dict[int, np.ndarray]:
    """pad id -> centroid (3,) of its region, for regions of at least MIN_REGION_POINTS points."""
    out = {}
    for k in range(1, 7):
        mask = labels == k
        if mask.sum() >= MIN_REGION_POINTS:
            out[k] = xyz[mask].mean(axis=0)
    return out


def geometry_map(xyz: np.ndarray, pads: np.ndarray, radius: float) -> np.ndarray:
    """No model: each point within `radius` (m) of a pad (pads (6, 3)) labelled with the nearest such pad
    (`map_around_grasp` with probability 1 for each point's nearest pad, 0 for the others)."""
    from adadex_drake.planning.map_decoder import map_around_grasp

    d = np.linalg.norm(xyz[:, None, :] - pads[None, :, :], axis=2)
    nearest = np.zeros((len(xyz), pads.shape[0] + 1))
    nearest[np.arange(len(xyz)), np.argmin(d, axis=1) + 1] = 1.0
    return map_around_grasp(xyz, nearest, pads, radius=radius, min_probability=0.0, min_points=MIN_REGION_POINTS)


def compare(labels: np.ndarray, measured: np.ndarray, xyz: np.ndarray) -> dict[str, float]:
    """Contact fraction, contact IoU, measured pads covered, and centroid errors (m) of one map vs M*."""
    a, b = labels > 0, measured > 0
    union = int((a | b).sum())
    got, want = regions(labels, xyz), regions(measured, xyz)
    shared = sorted(set(got) & set(want))
    return {"fraction": float(a.mean()), "iou": float((a & b).sum() / union) if union else 1.0,
            "covered": len(shared) / len(want) if want else float("nan"),
            "errors": [float(np.linalg.norm(got[k] - want[k])) for k in shared]}


def learned_map(model, cloud: np.ndarray, grasp) -> np.ndarray:
    """(N,) arg-max pad ids of the grasp-conditioned model for a cloud (N, 6: xyz rgb, frame C) and a grasp
    (`HandState` in C)."""
    import torch

    p_obj = torch.as_tensor(cloud, dtype=torch.float32)[None]
    s = torch.as_tensor(grasp.to_vector(), dtype=torch.float32)[None]
    return model.predict(p_obj, s)[0][0].numpy().astype(np.int64)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("store", help="attempt store (python -m adadex_drake.collect --out ...)")
    p.add_argument("--objects", help="comma-separated object names to keep (default: every object)")
    p.add_argument("--max-attempts", type=int, default=200, help="successful attempts sampled (seeded)")
    p.add_argument("--hypotheses", type=int, default=8, help="draws K: the first K contact hypotheses")
    p.add_argument("--weights", default=None, help="trained models folder (default: the shipped weights)")
    p.add_argument("--grasp-cmap", help="a grasp-conditioned contact map checkpoint (`train grasp_cmap`): adds "
                                        "its rows")
    p.add_argument("--plot", help="PNG of the first attempts' maps (measured / geometry / learned)")
    p.add_argument("--plot-attempts", type=int, default=4)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    import torch

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.data.store import AttemptStore
    from adadex_drake.hand.state import HandState
    from adadex_drake.models.checkpoints import CheckpointError
    from adadex_drake.models.pretrained import load_grasp_contact_map, load_models
    from adadex_drake.planning.heuristic_proposer import GraspProposalError
    from adadex_drake.planning.map_grasp import MapGraspProposer
    from adadex_drake.systems.contact_map_generator import ContactMapGenerator

    torch.set_num_threads(1)
    store = AttemptStore(args.store)
    rows, meta = store.read_all(fields=["object_cloud", "contact_map", "target", "success"])
    objects = np.array([m["object"] for m in meta])
    keep = rows["success"].astype(bool)
    if args.objects:
        wanted = [o.strip() for o in args.objects.split(",") if o.strip()]
        unknown = sorted(set(wanted) - set(objects))
        if unknown:
            p.error(f"objects not in {args.store}: {', '.join(unknown)}")
        keep &= np.isin(objects, wanted)
    chosen = np.flatnonzero(keep)
    if len(chosen) == 0:
        p.error(f"{args.store}: no successful attempt of those objects")
    rng = np.random.default_rng(args.seed)
    chosen = np.sort(rng.choice(chosen, size=min(args.max_attempts, len(chosen)), replace=False))
    generator = ContactMapGenerator(load_models(args.weights, names=("cmap",)).contact_map)
    try:
        learned = load_grasp_contact_map(args.grasp_cmap) if args.grasp_cmap else None
    except CheckpointError as e:
        p.error(str(e))
    scenario = load_scenario()
    top_z_W, mapping_radius = scenario.table.top_z, scenario.tactile.mapping_radius
    p_WC = {}  # shard -> record frame origin in W
    names = ["no contact", "unconditional model", "model | first hypothesis",
             f"model | best of {args.hypotheses} hypotheses", "geometry | first hypothesis",
             "model | measured grasp", "geometry | measured grasp"]
    if learned is not None:
        names += ["learned | first hypothesis", "learned | measured grasp"]
    results = {n: [] for n in names}
    measured_fraction, skipped = [], 0
    examples = []  # (object, xyz, pads at s*, {name: labels}) for --plot
    for i in chosen:
        shard = meta[i]["shard"]
        if shard not in p_WC:
            p_WC[shard] = np.asarray(store.read_shard(shard)[1]["p_WC"], dtype=float)
        cloud = rows["object_cloud"][i].astype(float)
        xyz, rgb = cloud[:, :3], cloud[:, 3:6]
        measured = rows["contact_map"][i].astype(np.int64)
        _, probs = generator.predict(xyz, rgb)
        proposer = MapGraspProposer(table_top_z=top_z_W - p_WC[shard][2])  # frame C: W translated by p_WC
        try:
            hyps = proposer.ordered_hypotheses(xyz)[:args.hypotheses]
            grasps = []
            for h in hyps:
                try:
                    grasps.append(proposer.hypotheses.solve(h))
                except GraspProposalError:
                    continue
        except GraspProposalError:
            grasps = []
        if not grasps:
            skipped += 1
            continue
        s_star = HandState.from_vector(rows["target"][i])
        draws = [compare(proposer.conditioned_map(xyz, probs, g), measured, xyz) for g in grasps]
        measured_fraction.append(float((measured > 0).mean()))
        results["no contact"].append(compare(np.zeros_like(measured), measured, xyz))
        results["unconditional model"].append(compare(np.argmax(probs, axis=1), measured, xyz))
        results["model | first hypothesis"].append(draws[0])
        results[names[3]].append(max(draws, key=lambda r: r["iou"]))
        radius = mapping_radius
        results["geometry | first hypothesis"].append(
            compare(geometry_map(xyz, proposer.pad_positions(grasps[0]), radius), measured, xyz))
        results["model | measured grasp"].append(compare(proposer.conditioned_map(xyz, probs, s_star), measured, xyz))
        results["geometry | measured grasp"].append(
            compare(geometry_map(xyz, proposer.pad_positions(s_star), radius), measured, xyz))
        if learned is not None:
            for name, g in (("learned | first hypothesis", grasps[0]), ("learned | measured grasp", s_star)):
                results[name].append(compare(learned_map(learned, cloud, g), measured, xyz))
        if args.plot and len(examples) < args.plot_attempts and meta[i]["object"] not in {e[0] for e in examples}:
            pads = proposer.pad_positions(s_star)
            maps = {"measured": measured, "geometry | measured grasp": geometry_map(xyz, pads, radius)}
            if learned is not None:
                maps["learned | measured grasp"] = learned_map(learned, cloud, s_star)
            examples.append((meta[i]["object"], xyz, pads, maps))
    n = len(measured_fraction)
    print(f"{args.store}: {n} successful attempts of {len(set(objects[chosen]))} objects"
          + (f" ({skipped} skipped: no hypothesis could be built)" if skipped else "")
          + f"; measured contact fraction {np.mean(measured_fraction):.3f}")
    print(f"{'map':<32} {'contact fraction':>16} {'IoU':>6} {'pads covered':>13} {'centre error cm':>16}")
    for name in names:
        r = results[name]
        errors = [e for x in r for e in x["errors"]]
        covered = [x["covered"] for x in r if np.isfinite(x["covered"])]
        print(f"{name:<32} {np.mean([x['fraction'] for x in r]):>16.3f} {np.mean([x['iou'] for x in r]):>6.3f} "
              f"{np.mean(covered):>13.2f} {(100 * np.median(errors)) if errors else float('nan'):>16.2f}")
    if args.plot:
        plot_examples(examples, args.plot)
        print(f"wrote {args.plot}")
    return 0


def plot_examples(examples: list, path: str) -> None:
    """One row per attempt, one 3-D panel per map: the cloud coloured by pad id, the pads as black crosses."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from adadex_drake.eval.episode import PAD_COLOURS

    cols = max(len(e[3]) for e in examples)
    fig = plt.figure(figsize=(4 * cols, 3.6 * len(examples)))
    for r, (obj, xyz, pads, maps) in enumerate(examples):
        for c, (name, labels) in enumerate(maps.items()):
            ax = fig.add_subplot(len(examples), cols, r * cols + c + 1, projection="3d")
            colours = np.array([PAD_COLOURS[int(k)] for k in labels])
            touched = labels > 0
            ax.scatter(*xyz[~touched].T, s=2, c=colours[~touched], alpha=0.25)
            ax.scatter(*xyz[touched].T, s=9, c=colours[touched])
            ax.scatter(*pads.T, marker="x", c="k", s=30)
            ax.set_title(f"{obj}: {name}", fontsize=9)
            ax.set_axis_off()
            ax.set_box_aspect(np.ptp(np.vstack([xyz, pads]), axis=0) + 1e-3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
