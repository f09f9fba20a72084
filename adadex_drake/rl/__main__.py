"""python -m adadex_drake.rl {train,rollout}: the PPO grasp policy's command line (see docs/rl.md).

    python -m adadex_drake.rl train --split seen --steps N --envs 2 --out runs/ppo_NAME --seed S [--config FILE]
    python -m adadex_drake.rl rollout --policy runs/ppo_NAME[/final_model.zip] --store STORE --episodes N
        [--split seen] [--episodes-per-shard 5] [--seed S] [--deterministic] [--target-perturbation X]
"""

import argparse
import shlex
import sys

from adadex_drake.errors import INPUT_ERRORS, AdadexError, exit_with


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.rl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train", help="train (or resume) a PPO grasp policy")
    t.add_argument("--split", help="object split (seen, unseen_objects, unseen_categories, all); default: config's")
    t.add_argument("--objects", help="comma-separated object names (overrides --split)")
    t.add_argument("--steps", type=int, required=True, help="total environment steps")
    t.add_argument("--envs", type=int, default=2, help="environment processes (SubprocVecEnv, spawn)")
    t.add_argument("--out", required=True, help="run folder, e.g. runs/ppo_NAME")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--config", help="RL config YAML (default: the shipped assets/rl/default.yaml)")
    r = sub.add_parser("rollout", help="record policy rollouts into an attempt store (source rl)")
    r.add_argument("--policy", required=True, help="a model .zip or a run folder (its final_model.zip)")
    r.add_argument("--store", required=True, help="attempt store (created if missing)")
    r.add_argument("--episodes", type=int, required=True, help="episodes to record (in total, resumable)")
    r.add_argument("--split", help="object split (default: the policy's training split)")
    r.add_argument("--objects", help="comma-separated object names (overrides --split)")
    r.add_argument("--episodes-per-shard", type=int, default=5, help="episodes per object placement (shard)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--deterministic", action="store_true", help="the policy's mean action (default: sampled, "
                                                                 "for diverse successes and failures)")
    r.add_argument("--target-perturbation", type=float, default=0.5,
                   help="scale of the data engine's perturbation noise on the target grasp (0: none)")
    return p


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    args = _parser().parse_args(argv)
    import torch
    torch.set_num_threads(1)
    command = shlex.join(["python", "-m", "adadex_drake.rl", *argv])
    if args.command == "train":
        from adadex_drake.rl.stop_request import StopRequest
        # Installed for the whole command and restored only once the exit status is settled, so a signal
        # anywhere in it (start-up, training, the checkpoint, closing the workers) ends the same way.
        with StopRequest() as stop:
            return _run(args, command, stop)
    return _run(args, command, None)


def _run(args, command: str, stop) -> int:
    from adadex_drake.rl.stop_request import TrainingInterrupted
    try:
        if args.command == "train":
            from adadex_drake.rl.train import load_config_for, train
            if args.envs < 1 or args.steps < 1:
                raise ValueError("--envs and --steps must be >= 1")
            train(load_config_for(args), out=args.out, steps=args.steps, envs=args.envs, seed=args.seed,
                  command=command, stop=stop)
        else:
            from adadex_drake.rl.rollout import rollout_to_store
            objects = [o.strip() for o in args.objects.split(",")] if args.objects else None
            rollout_to_store(args.policy, args.store, episodes=args.episodes, split=args.split, objects=objects,
                             episodes_per_shard=args.episodes_per_shard, seed=args.seed,
                             deterministic=args.deterministic, target_perturbation=args.target_perturbation,
                             command=command)
    except (AdadexError, *INPUT_ERRORS) as e:
        exit_with(e, "python -m adadex_drake.rl: error")
    except RuntimeError as e:  # a run that failed (not bad input): exit status 1
        raise SystemExit(f"python -m adadex_drake.rl: error: {e}") from None
    except (TrainingInterrupted, KeyboardInterrupt):
        print("interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
