"""How much the pose generator's validation error depends on where its contact map comes from.

The pose generator h'_psi2 is trained and validated (`adadex_drake.training.tasks.PoseTask`) on the
**measured** contact map of each successful attempt (teacher forcing, as in the paper). Deployed, it reads
the contact-map model's **predicted** labels (`ContactMapGeneratorSystem`: the arg-max). This command
scores one pose generator on the validation split of a store with both, and with three references, so
the gap between training-time and deployed inputs is a measured number:

- "predicted, density-matched": the contact-map model's map at the measured maps' contact density (the
  top fraction of points by P(contact), each labelled with its most likely pad);
- "measured, other sample": a real measured map, of another validation sample (seeded);
- "none": every point "no contact"; and the training-mean pose.


    python -m adadex_drake.training.pose_cmap_source --data data/seen.zarr [--weights DIR] [--pose DIR] [--cmap DIR]

``--weights`` holds ``cmap`` and ``pose`` checkpoints (default: the shipped weights); ``--pose`` and
``--cmap`` override one of them (a run folder ``runs/NAME/pose-<ablation>`` or a flat ``pose.json``'s folder). The split
is the training CLI's (by object, ``--val-fraction``, ``--split-seed``). Output: one row per map source
with the pose cost (the training loss's reconstruction terms), position error (m), rotation error (rad)
and joint RMSE (rad); ``--json`` also writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from adadex_drake.atomic_io import write_text_atomic
from adadex_drake.data.dataset import GraspAttemptDataset
from adadex_drake.data.schema import NUM_OBJECT_POINTS
from adadex_drake.data.store import AttemptStore
from adadex_drake.models.checkpoints import CheckpointError, load_checkpoint
from adadex_drake.models.pretrained import KINDS, _checkpoint, shipped_weights_dir
from adadex_drake.training.metrics import mean_quaternion, state_errors
from adadex_drake.training.tasks import PoseTask

__all__ = ["score_map_sources"]


def _load(folder: Path, name: str):
    path = folder / "best.json" if (folder / "best.json").exists() else _checkpoint(folder, name)
    return load_checkpoint(path, expected_kind=KINDS[name], num_points=NUM_OBJECT_POINTS)


@torch.no_grad()
def score_map_sources(cmap_model, pose_model, train: GraspAttemptDataset, val: GraspAttemptDataset,
                      batch_size: int = 64, seed: int = 0) -> dict[str, dict[str, float]]:
    """{source: metrics} for each contact-map source (module docstring) and the "mean pose" reference;
    `seed` picks the "other sample" whose measured map each validation sample is given."""
    cmap_model.eval(), pose_model.eval()
    # The measured maps' contact fraction on the training split: the density the pose generator saw.
    density = float(np.mean([(train[i]["contact_map"] > 0).float().mean() for i in range(len(train))]))
    # Another sample's map: a seeded permutation (a sample keeps its own only at a fixed point, ~1 in all).
    other = torch.randperm(len(val), generator=torch.Generator().manual_seed(seed))
    preds = {k: [] for k in ("measured", "predicted", "predicted, density-matched", "measured, other sample",
                             "none")}
    targets, agree, fraction = [], [], []
    for start in range(0, len(val), batch_size):
        idx = range(start, min(start + batch_size, len(val)))
        rows = [val[i] for i in idx]
        p_obj = torch.stack([r["p_obj"] for r in rows])
        measured = torch.stack([r["contact_map"] for r in rows])
        predicted, prob = cmap_model.predict(p_obj)
        # The same model's map at the measured density: the top `density` of points by P(contact), each
        # labelled with its most likely pad.
        p_contact = 1.0 - prob[..., 0]
        k = max(1, round(density * p_obj.shape[1]))
        top = p_contact >= p_contact.topk(k, dim=1).values[:, -1:]
        pad = prob[..., 1:].argmax(-1) + 1 if prob.shape[-1] > 2 else torch.ones_like(predicted)
        matched = torch.where(top, pad, torch.zeros_like(pad))
        shuffled = torch.stack([val[int(other[i])]["contact_map"] for i in idx])
        targets.append(torch.stack([r["target"] for r in rows]))
        agree.append(((predicted > 0) == (measured > 0)).float().mean(-1))
        fraction.append((predicted > 0).float().mean(-1))
        for key, m in (("measured", measured), ("predicted", predicted), ("predicted, density-matched", matched),
                       ("measured, other sample", shuffled), ("none", torch.zeros_like(measured))):
            preds[key].append(pose_model(p_obj, m) if pose_model.num_map else pose_model(p_obj))
    target = torch.cat(targets)
    tr = torch.stack([train[i]["target"] for i in range(len(train))])
    mean = torch.cat([tr[:, :3].mean(0), mean_quaternion(tr[:, 3:7]).to(tr), tr[:, 7:].mean(0)])
    out = {}
    for key, pred in [*((k, torch.cat(v)) for k, v in preds.items()), ("mean pose", mean.expand_as(target))]:
        err = state_errors(pred, target)
        out[key] = {"pose_cost": float(PoseTask.pose_cost(pose_model, pred, target).mean()),
                    "pos_err_m": float(err["pos"].mean()), "rot_err_rad": float(err["rot"].mean()),
                    "joint_rmse_rad": float(err["joint_mse"].mean().sqrt())}
    out["predicted"]["point_contact_agreement"] = float(torch.cat(agree).mean())
    out["predicted"]["contact_fraction"] = float(torch.cat(fraction).mean())
    out["measured"]["contact_fraction"] = density  # on the training split
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="attempt store (zarr) the pose generator was trained on")
    ap.add_argument("--weights", default=None, help="folder with cmap and pose checkpoints (default: shipped)")
    ap.add_argument("--pose", default=None, help="pose checkpoint folder overriding --weights' pose")
    ap.add_argument("--cmap", default=None, help="contact-map checkpoint folder overriding --weights' cmap")
    ap.add_argument("--val-fraction", type=float, default=0.2)
    ap.add_argument("--split-seed", type=int, default=0)
    ap.add_argument("--seed", type=int, default=0, help="seeds which other sample's map each one is given")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", default=None, help="also write the metrics to this JSON file")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    weights = Path(args.weights) if args.weights else shipped_weights_dir()
    try:
        cmap_model = _load(Path(args.cmap) if args.cmap else weights, "cmap")
        pose_model = _load(Path(args.pose) if args.pose else weights, "pose")
        store = AttemptStore(args.data)
        kw = dict(val_fraction=args.val_fraction, seed=args.split_seed, successes_only=True)
        train, val = GraspAttemptDataset(store, "train", **kw), GraspAttemptDataset(store, "val", **kw)
    except (OSError, ValueError, CheckpointError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if len(val) == 0 or len(train) == 0:
        print(f"error: {args.data}: no successful attempts in the train or validation split", file=sys.stderr)
        return 2
    res = score_map_sources(cmap_model, pose_model, train, val, seed=args.seed)
    print(f"{len(val)} validation successes ({args.data}); pose generator conditions on a contact map: "
          f"{bool(pose_model.num_map)}")
    print(f"{'contact map':<27} {'pose cost':>9} {'pos err (m)':>11} {'rot err (rad)':>13} {'joint rmse':>10}")
    for key, m in res.items():
        print(f"{key:<27} {m['pose_cost']:9.3f} {m['pos_err_m']:11.4f} {m['rot_err_rad']:13.3f} "
              f"{m['joint_rmse_rad']:10.4f}")
    print(f"points marked as contact: predicted {res['predicted']['contact_fraction']:.3f}, measured "
          f"{res['measured']['contact_fraction']:.3f} (training split); predicted vs measured contact / no "
          f"contact per point: {res['predicted']['point_contact_agreement']:.3f}")
    if args.json:
        write_text_atomic(Path(args.json), json.dumps({"data": args.data, "weights": str(weights), "pose": args.pose,
                                                       "cmap": args.cmap, "seed": args.seed, "metrics": res}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
