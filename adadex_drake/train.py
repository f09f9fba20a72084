"""Trains the four learned models of AdaDexGrasp on an attempt store.

    python -m adadex_drake.train {cmap,pose,classifier,adapter,all} --data STORE --out runs/NAME
        [--epochs N] [--seed S] [--batch-size B] [--lr LR] [--workers 0] [--ablation NAME]
        [--max-train-samples K] [--device cpu|cuda] [--model-config tiny|JSON|FILE]
        [--adapter-target target|state] [--lambda-cls L] [--classifier PATH] [--source rl|synthesis|both]
        [--init CHECKPOINT]  (fine-tune one model from a checkpoint)

``diffuser``, ``diffuser_evaluator`` and ``diffuser_evaluator_vt`` train the DexDiffuser baselines' models
(`adadex_drake.training.diffuser_tasks`; not part of ``all``).

``grasp_cmap`` trains the grasp-conditioned contact map (the map a given grasp leaves, on every attempt;
`adadex_drake.models.contact_map`; not part of ``all``).

``all`` trains cmap, pose, classifier and adapter in that order (the adapter's classifier term uses the
classifier just trained); with ``--ablation`` only the models that ablation changes.

Defaults (Adam; batch size and learning rate from the paper's supplementary, epochs sized for a CPU and a
~5,000-attempt store, override with --epochs):

    model       batch  lr     epochs   data
    cmap        32     1e-3   30       successful attempts: P_obj -> contact map
    grasp_cmap  32     1e-3   10       every attempt: (P_obj, commanded grasp) -> its contact map
    pose        32     1e-3   30       successful attempts: (P_obj, contact map) -> commanded grasp
    classifier  128    3e-4   20       every attempt: (P_vt, hand cloud, s) -> success
    adapter     256    1e-4   40       adaptation pairs: (P_vt^f, s^f) -> correction (+ lambda classifier term)

Each epoch ends with a re-estimation of the batch-norm statistics on ``--bn-batches`` training batches
(with the running averages alone the eval-mode classifier was badly off early in training), validation
against trivial references (``baseline_*`` in metrics and summary) and the checkpoints.

Outputs in ``runs/NAME/<model>[-<ablation>]/``: best / last checkpoints (``.safetensors`` + ``.json``),
metrics.csv, curves.png, train_state.pt, summary.json (and reliability*.png for the classifier). Interrupt
with Ctrl-C at any time and run the same command again: it resumes after the last finished epoch; a
finished run is a no-op that prints its summary. Ablations (``--ablation``): see
`adadex_drake.training.ablations`. Details: `adadex_drake.training.tasks` and `adadex_drake.training.loop`.
"""

from __future__ import annotations

import argparse
import shlex
import sys

from adadex_drake.errors import AdadexError, exit_with
from adadex_drake.training.ablations import ABLATIONS, EXTRA_MODELS, MODELS, applies_to, get_ablation
from adadex_drake.training.diffuser_tasks import DIFFUSER_MODELS, DiffuserTrainConfig
from adadex_drake.training.errors import TrainingError


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", choices=[*MODELS, "all", *EXTRA_MODELS, *DIFFUSER_MODELS])
    p.add_argument("--data", required=True, help="attempt store (python -m adadex_drake.collect --out ...)")
    p.add_argument("--out", required=True, help="run directory, e.g. runs/NAME")
    p.add_argument("--epochs", type=int, help="epochs (default per model, see above)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batch-size", type=int, help="batch size (default per model)")
    p.add_argument("--lr", type=float, help="Adam learning rate (default per model)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--ablation", choices=sorted(ABLATIONS), help="train an ablated model into <model>-<ablation>/")
    p.add_argument("--max-train-samples", type=int, help="train on a seeded random subset of this size")
    p.add_argument("--device", default="cpu", help="torch device (cpu, cuda, cuda:1, ...)")
    p.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    p.add_argument("--model-config", help="model constructor options: a preset (default, tiny), a JSON object "
                                          "or a JSON file mapping cmap/pose/classifier/image_classifier/adapter "
                                          "to keyword arguments")
    p.add_argument("--adapter-target", choices=("target", "state"), default="target",
                   help="adapter: learn the correction between the commanded grasps (target, default) or "
                        "between the measured states (state)")
    p.add_argument("--lambda-cls", type=float, default=0.1,
                   help="adapter: weight of the classifier term lambda (1 - f(P_vt^f, s^f + ds)); 0 disables it")
    p.add_argument("--classifier", help="adapter: classifier checkpoint prefix (default "
                                        "OUT/classifier[-ABLATION]/best)")
    p.add_argument("--val-fraction", type=float, default=0.2, help="fraction of objects held out for validation")
    p.add_argument("--split-seed", type=int, default=0, help="seed of the object split (shared by every model)")
    p.add_argument("--source", choices=("rl", "synthesis", "both"), default="both",
                   help="which records to train on: the PPO rollouts' (rl), the data engine's synthesis, heuristic "
                        "and perturbation records (synthesis), or both (default)")
    p.add_argument("--init", help="fine-tune: start from this checkpoint (folder, prefix or file, e.g. "
                                   "adadex_drake/assets/weights/classifier) instead of random weights")
    p.add_argument("--bn-batches", type=int, default=10, help="training batches used to re-estimate the batch "
                                                               "norm statistics after each epoch (0: keep the "
                                                               "running averages)")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    from adadex_drake.data.dataset import set_default_source
    from adadex_drake.training.loop import train
    from adadex_drake.training.tasks import TrainConfig

    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    command = shlex.join(["python", "-m", "adadex_drake.train", *argv])
    previous_source = set_default_source(args.source)  # every model's datasets read only these records
    try:
        models = MODELS if args.model == "all" else (args.model,)
        if args.ablation and args.model == "all":
            abl = get_ablation(args.ablation)
            skipped = [m for m in models if not applies_to(args.ablation, m)]
            if skipped:
                print(f"ablation {args.ablation} ({abl.description}) does not change {', '.join(skipped)}: "
                      "those are the base run's")
            models = tuple(m for m in models if applies_to(args.ablation, m))
        for m in models:
            config_class = DiffuserTrainConfig if m in DIFFUSER_MODELS else TrainConfig  # DexDiffuser baselines
            if args.init and (config_class is not TrainConfig or args.model == "all"):
                raise TrainingError("--init fine-tunes one of cmap, pose, classifier, adapter (not all, not the "
                                    "DexDiffuser models)")
            extra = {"init": args.init} if config_class is TrainConfig else {}
            cfg = config_class(model=m, data=args.data, out=args.out, epochs=args.epochs, seed=args.seed,
                               batch_size=args.batch_size, lr=args.lr, workers=args.workers, ablation=args.ablation,
                               max_train_samples=args.max_train_samples, device=args.device,
                               model_config=args.model_config, adapter_target=args.adapter_target,
                               lambda_cls=args.lambda_cls, classifier=args.classifier,
                               val_fraction=args.val_fraction, split_seed=args.split_seed,
                               bn_batches=args.bn_batches, source=args.source, command=command, **extra)
            train(cfg)
    except AdadexError as e:  # TrainingError, CheckpointError, ...: bad input, exit status 2
        exit_with(e, "python -m adadex_drake.train: error")
    except KeyboardInterrupt:
        print("interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    finally:
        set_default_source(previous_source)
    return 0


if __name__ == "__main__":
    sys.exit(main())
