"""How well does a grasp classifier judge the grasps the closed loop actually meets?

The classifier's validation AUROC (training summary) is over every attempt of held-out objects, mostly
perturbations of a grasp, many of them clear misses. The loop only ever judges the deployed first grasp
(and its own corrections). This scores classifiers on every attempt of an attempt store and prints the
AUROC against the outcome over all attempts, over the deployed first grasps alone (source ``learned``),
over the perturbations, and per category, with the success rate and the mean predicted probability.

    python benchmarks/classifier_by_source.py data/diag_uc.zarr adadex_drake/assets/weights/classifier.json \
        runs/r7/classifier/best.json [--objects lblock_00,tool_00]

A store of unseen-category attempts (``collect --split unseen_categories``) is for this diagnosis only:
never train shipped weights on it.
"""

import argparse
import sys

import numpy as np
import torch


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("store", help="attempt store (python -m adadex_drake.collect --out ...)")
    p.add_argument("classifiers", nargs="+", help="classifier checkpoints (.json, folder or prefix)")
    p.add_argument("--objects", help="comma-separated object names to keep (default: every object)")
    p.add_argument("--batch-size", type=int, default=64)
    args = p.parse_args(argv)
    torch.set_num_threads(1)

    from adadex_drake.data.dataset import GraspAttemptDataset
    from adadex_drake.data.schema import SOURCES
    from adadex_drake.data.store import AttemptStore
    from adadex_drake.models.checkpoints import load_checkpoint
    from adadex_drake.training.metrics import auroc

    store = AttemptStore(args.store)
    data = GraspAttemptDataset(store, "all")
    rows, _ = store.read_all(fields=["source"])
    source = rows["source"][data.indices]
    tensors = data[slice(None)]
    objects = np.array([data.object_names[i] for i in tensors["object_index"].numpy()])
    keep = np.ones(len(objects), dtype=bool)
    if args.objects:
        wanted = [o.strip() for o in args.objects.split(",") if o.strip()]
        unknown = sorted(set(wanted) - set(objects))
        if unknown:
            p.error(f"objects not in {args.store}: {', '.join(unknown)}")
        keep = np.isin(objects, wanted)
    y = tensors["success"].numpy()[keep]
    categories = np.array([o.rsplit("_", 1)[0] for o in objects[keep]])
    source = source[keep]
    groups = {"all": np.ones(len(y), dtype=bool), "first grasps": source == SOURCES["learned"],
              "perturbations": source == SOURCES["perturbation"]}
    groups.update({c: categories == c for c in sorted(set(categories))})
    print(f"{args.store}: {len(y)} attempts, success {y.mean():.1%}")
    print(f"{'classifier':<48} {'group':<14} {'n':>5} {'success':>8} {'mean p':>7} {'AUROC':>6}")
    for path in args.classifiers:
        model = load_checkpoint(path, expected_kind="classifier")
        model.eval()
        probs, kept = [], np.flatnonzero(keep)
        with torch.no_grad():
            for start in range(0, len(kept), args.batch_size):
                idx = torch.from_numpy(kept[start:start + args.batch_size])
                logits = model(tensors["p_vt"][idx], tensors["hand_cloud"][idx], tensors["state"][idx])
                probs.append(torch.sigmoid(logits).numpy())
        p_all = np.concatenate(probs)
        for name, mask in groups.items():
            if not mask.any():
                continue
            print(f"{path[-48:]:<48} {name:<14} {int(mask.sum()):>5} {y[mask].mean():>8.1%} "
                  f"{p_all[mask].mean():>7.2f} {auroc(p_all[mask], y[mask]):>6.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
