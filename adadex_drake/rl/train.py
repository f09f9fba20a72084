"""PPO training of the grasp policy (stable-baselines3) on vectorised subprocess environments.

    python -m adadex_drake.rl train --split seen --steps N --envs 2 --out runs/ppo_NAME --seed S
        [--config FILE.yaml]

Run folder:
    OUT/config.yaml                 the effective RLConfig (split and seed folded in)
    OUT/run.json                    seed, command, versions, per-session start/steps
    OUT/checkpoints/ppo_<N>_steps.zip   every `checkpoint_every` steps (written atomically)
    OUT/logs/progress-<N>.csv       SB3's CSV logger, one file per session starting at step N
    OUT/final_model.zip             after the last step
    OUT/curve.png                   success rate and episode reward vs steps (all sessions)
    OUT/summary.json                final numbers: rolling training success rate, deterministic evaluation

Resumable: run the same command again and it loads the latest checkpoint and continues counting steps
(SB3 `reset_num_timesteps=False`); Ctrl-C, SIGINT or SIGTERM ends the current step and writes a checkpoint
(`rl.stop_request`). A finished run is a no-op that prints
its summary. Workers are spawned (Drake, VTK and torch do not survive a fork) with one torch thread each.
"""

import contextlib
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from adadex_drake.atomic_io import atomic_path, save_figure_atomic, write_json_atomic, write_text_atomic
from adadex_drake.provenance import versions
from adadex_drake.rl.config import RLConfig, dump_yaml, load_rl_config
from adadex_drake.rl.stop_request import StopRequest, TrainingInterrupted

_CKPT = re.compile(r"ppo_(\d+)_steps\.zip$")


def latest_checkpoint(out: Path) -> tuple[Path | None, int]:
    best, steps = None, -1
    for p in (out / "checkpoints").glob("ppo_*_steps.zip"):
        m = _CKPT.search(p.name)
        if m and int(m.group(1)) > steps:
            best, steps = p, int(m.group(1))
    return best, max(steps, 0)


def save_model_atomic(model, path: Path) -> Path:
    with atomic_path(path) as tmp:
        model.save(tmp)
    return path


def make_vec_env(cfg: RLConfig, envs: int, seed: int):
    """`envs` GraspEnvs: in this process for 1, else SubprocVecEnv workers started with spawn."""
    from stable_baselines3.common.vec_env import DummyVecEnv, SubprocVecEnv

    from adadex_drake.rl.env import make_env
    text = dump_yaml(cfg.env)
    fns = [make_env(text, rank=i, seed=seed) for i in range(envs)]
    if envs == 1:
        return DummyVecEnv(fns)
    return SubprocVecEnv([_ignoring_stop_signals(fn) for fn in fns], start_method="spawn")


def _ignoring_stop_signals(env_fn):
    """Wraps a worker's env factory so the worker ignores SIGINT / SIGTERM: Ctrl-C reaches the whole process
    group, and a worker killed mid-step would break the pipe the trainer needs to finish the step, write
    its checkpoint and close the workers (which then exit on the close message, or on EOF)."""
    def _init():
        import signal
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, signal.SIG_IGN)
        return env_fn()
    return _init


def _callbacks(out: Path, cfg: RLConfig, total: int):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        """A tqdm bar over environment steps, with the rolling success rate and episode reward."""

        def _on_training_start(self):
            self.bar = tqdm(total=total, initial=self.model.num_timesteps, unit="step", dynamic_ncols=True,
                            desc="ppo", file=sys.stderr,
                            mininterval=0.5 if sys.stderr.isatty() else 30.0)

        def _on_step(self):
            self.bar.update(self.model.num_timesteps - self.bar.n)
            if self.n_calls % 64 == 0:
                self.bar.set_postfix(_rolling(self.model), refresh=False)
            return True

        def _on_training_end(self):
            self.bar.close()

    class Checkpoint(BaseCallback):
        """Atomic checkpoints every `checkpoint_every` steps, and the curve redrawn from the CSV logs."""

        def __init__(self):
            super().__init__()
            self.next = None

        def _on_step(self):
            if self.next is None:
                self.next = (self.model.num_timesteps // cfg.checkpoint_every + 1) * cfg.checkpoint_every
            if self.model.num_timesteps >= self.next:
                save_model_atomic(self.model, out / "checkpoints" / f"ppo_{self.model.num_timesteps}_steps.zip")
                self.next += cfg.checkpoint_every
                try:
                    plot_curve(out)
                except Exception as e:  # a plotting problem must not stop training
                    print(f"curve not drawn: {e}", file=sys.stderr)
            return True

    return [Progress(), Checkpoint()]


def stop_on_request_callback(stop: StopRequest):
    """An SB3 callback that ends `learn` at the next environment step once `stop` has a signal."""
    from stable_baselines3.common.callbacks import BaseCallback

    class _StopOnRequest(BaseCallback):
        def _on_step(self) -> bool:
            return not stop.requested

    return _StopOnRequest()


def _rolling(model) -> dict:
    out = {}
    if model.ep_success_buffer:
        out["success"] = f"{np.mean(model.ep_success_buffer):.2f}"
    if model.ep_info_buffer:
        out["ep_rew"] = f"{np.mean([e['r'] for e in model.ep_info_buffer]):.1f}"
    return out


def read_logs(out: Path) -> dict[str, np.ndarray]:
    """Steps, rolling success rate and episode reward from every session's CSV log, ordered by step."""
    import csv
    rows = []
    for p in sorted((Path(out) / "logs").glob("progress-*.csv")):
        with open(p, newline="") as f:
            rows += [r for r in csv.DictReader(f) if r.get("time/total_timesteps")]

    def col(r, k):
        v = r.get(k, "")
        return float(v) if v not in ("", None) else np.nan

    rows.sort(key=lambda r: col(r, "time/total_timesteps"))
    return {"steps": np.array([col(r, "time/total_timesteps") for r in rows]),
            "success_rate": np.array([col(r, "rollout/success_rate") for r in rows]),
            "ep_rew_mean": np.array([col(r, "rollout/ep_rew_mean") for r in rows]),
            "time_elapsed": np.array([col(r, "time/time_elapsed") for r in rows])}


def plot_curve(out: Path) -> Path | None:
    """OUT/curve.png: rolling success rate and mean episode reward vs environment steps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    d = read_logs(out)
    if not len(d["steps"]):
        return None
    fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
    ax[0].plot(d["steps"], d["success_rate"], color="tab:green", label="PPO (rolling)")
    bc_path = Path(out) / "bc" / "summary.json"
    if bc_path.exists():  # the warm start's rounds, drawn at step 0: expert, then each DAgger clone
        rounds = json.loads(bc_path.read_text()).get("rounds", [])
        for r in rounds:
            ax[0].scatter([0], [r["success_rate"]], marker="o" if r["driver"] == "expert" else "x",
                          color="tab:orange" if r["driver"] == "expert" else "tab:gray", zorder=3,
                          label="scripted expert (noisy)" if r["driver"] == "expert" else None)
        if len(rounds) > 1:
            ax[0].scatter([], [], marker="x", color="tab:gray", label="DAgger clone, per round")
    summary_path = Path(out) / "summary.json"
    if summary_path.exists():  # the deterministic (mean-action) evaluation at the end of training
        ev = json.loads(summary_path.read_text()).get("final_eval") or {}
        if ev.get("episodes"):
            ax[0].scatter([d["steps"][-1]], [ev["success_rate"]], marker="*", s=120, color="tab:red", zorder=3,
                          label=f"mean action, {ev['episodes']} episodes")
    if bc_path.exists() or summary_path.exists():
        ax[0].legend(loc="upper right", fontsize=8)
    ax[0].set_ylim(-0.02, 1.02)
    ax[0].set_ylabel("success rate (rolling)")
    ax[1].plot(d["steps"], d["ep_rew_mean"], color="tab:blue")
    ax[1].set_ylabel("episode reward (rolling mean)")
    for a in ax:
        a.set_xlabel("environment steps")
        a.grid(alpha=0.3)
    fig.suptitle(f"PPO grasp policy: {Path(out).name}")
    fig.tight_layout()
    path = save_figure_atomic(fig, Path(out) / "curve.png")
    plt.close(fig)
    return path


def evaluate_policy_success(model, venv, episodes: int) -> dict:
    """Deterministic-policy episodes on `venv`: success rate, mean reward and the per-episode records."""
    obs = venv.reset()
    n = venv.num_envs
    ret = np.zeros(n)
    records = []
    while len(records) < episodes:
        action, _ = model.predict(obs, deterministic=True)
        obs, rewards, dones, infos = venv.step(action)
        ret += rewards
        for i in range(n):
            if dones[i]:
                records.append({"object": infos[i].get("object"), "success": bool(infos[i].get("is_success")),
                                "reason": infos[i].get("reason", ""), "reward": float(ret[i])})
                ret[i] = 0.0
    records = records[:episodes]
    return {"episodes": len(records), "success_rate": float(np.mean([r["success"] for r in records])),
            "mean_reward": float(np.mean([r["reward"] for r in records])), "records": records}


def train(cfg: RLConfig, *, out, steps: int, envs: int = 2, seed: int = 0, command: str = "", log=print,
          stop: StopRequest | None = None) -> dict:
    """Trains (or resumes) a PPO policy into `out` until `steps` environment steps; returns the summary.

    SIGINT / SIGTERM (recorded by `stop`, or by a `StopRequest` installed here for the call) end the current
    environment step, write a checkpoint and raise `TrainingInterrupted`; the same call then resumes.
    """
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import CSVOutputFormat, Logger

    torch.set_num_threads(1)
    out = Path(out)
    (out / "checkpoints").mkdir(parents=True, exist_ok=True)
    (out / "logs").mkdir(exist_ok=True)
    cfg.env.seed = seed
    cfg.validate()
    summary_path = out / "summary.json"
    ckpt, done_steps = latest_checkpoint(out)
    final = out / "final_model.zip"
    if final.exists() and summary_path.exists():
        summary = json.loads(summary_path.read_text())
        if summary.get("steps", 0) >= steps:
            log(f"{out} is finished ({summary['steps']} steps): {json.dumps(_brief(summary))}")
            return summary
        ckpt, done_steps = final, summary["steps"]

    run_path = out / "run.json"
    run = json.loads(run_path.read_text()) if run_path.exists() else {
        "seed": seed, "config": dump_yaml(cfg), "versions": versions(), "sessions": []}
    if run["seed"] != seed:
        raise ValueError(f"{out} was trained with --seed {run['seed']}; resume with the same seed or another --out")
    write_text_atomic(out / "config.yaml", dump_yaml(cfg))
    run["sessions"].append({"start_steps": done_steps, "target_steps": steps, "command": command,
                            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "host_cpus": os.cpu_count()})
    write_json_atomic(run_path, run)

    venv = make_vec_env(cfg, envs, seed + done_steps)
    p = cfg.ppo
    if ckpt is not None:
        log(f"resuming from {ckpt} ({done_steps} steps)")
        model = PPO.load(ckpt, env=venv, device="cpu")
        model.set_random_seed(seed + done_steps)
    else:
        model = PPO("MlpPolicy", venv, learning_rate=p.learning_rate, n_steps=p.n_steps, batch_size=p.batch_size,
                    n_epochs=p.n_epochs, gamma=p.gamma, gae_lambda=p.gae_lambda, clip_range=p.clip_range,
                    ent_coef=p.ent_coef, vf_coef=p.vf_coef, max_grad_norm=p.max_grad_norm, target_kl=p.target_kl,
                    stats_window_size=cfg.stats_window, seed=seed, device="cpu", verbose=0,
                    policy_kwargs={"net_arch": {"pi": list(p.net_arch), "vf": list(p.net_arch)},
                                   "log_std_init": p.log_std_init})
        if cfg.bc.rounds > 0:
            from adadex_drake.rl.behaviour_cloning import warm_start
            log(f"behaviour-cloning warm start: {cfg.bc.rounds} DAgger rounds of {cfg.bc.episodes_per_round} "
                "episodes from the scripted controller")
            warm_start(model, venv, cfg.bc, cfg.env, out=out, seed=seed, gamma=p.gamma, log=log)
            save_model_atomic(model, out / "checkpoints" / "ppo_0_steps.zip")
    model.set_logger(Logger(str(out / "logs"), [CSVOutputFormat(str(out / "logs" / f"progress-{done_steps}.csv"))]))
    wall0 = time.perf_counter()
    remaining = steps - model.num_timesteps
    with StopRequest() if stop is None else contextlib.nullcontext(stop) as stop:
        if remaining > 0:
            callbacks = [*_callbacks(out, cfg, steps), stop_on_request_callback(stop)]
            model.learn(total_timesteps=remaining, callback=callbacks,
                        reset_num_timesteps=False)
        if stop.requested and model.num_timesteps < steps:
            # Back from `learn` at a step boundary: nothing is half done, so this is the same every time.
            save_model_atomic(model, out / "checkpoints" / f"ppo_{model.num_timesteps}_steps.zip")
            venv.close()
            log(f"interrupted at {model.num_timesteps} steps; checkpoint written, run the same command to resume")
            raise TrainingInterrupted(int(model.num_timesteps), stop.requested)
    save_model_atomic(model, final)
    plot_curve(out)
    train_rate = float(np.mean(model.ep_success_buffer)) if model.ep_success_buffer else float("nan")
    evaluation = None
    if cfg.final_eval_episodes > 0:
        log(f"deterministic evaluation over {cfg.final_eval_episodes} episodes")
        evaluation = evaluate_policy_success(model, venv, cfg.final_eval_episodes)
    venv.close()
    logs = read_logs(out)
    summary = {"steps": int(model.num_timesteps), "seed": seed, "split": cfg.env.split, "envs": envs,
               "train_success_rate_rolling": train_rate, "stats_window": cfg.stats_window,
               "final_eval": evaluation, "session_wall_time_s": time.perf_counter() - wall0,
               "total_time_elapsed_s": float(np.nanmax(logs["time_elapsed"])) if len(logs["steps"]) else None,
               "behaviour_cloning": (json.loads((out / "bc" / "summary.json").read_text())
                                     if (out / "bc" / "summary.json").exists() else None),
               "command": command, "versions": versions(), "curve": str(out / "curve.png"),
               "model": str(final)}
    write_json_atomic(summary_path, summary)
    plot_curve(out)  # again, with the deterministic evaluation
    log(f"done: {json.dumps(_brief(summary))}")
    return summary


def _brief(summary: dict) -> dict:
    ev = summary.get("final_eval") or {}
    return {"steps": summary.get("steps"), "train_success_rate_rolling": summary.get("train_success_rate_rolling"),
            "eval_success_rate": ev.get("success_rate"), "eval_episodes": ev.get("episodes")}


def load_config_for(args) -> RLConfig:
    cfg = load_rl_config(filename=args.config) if args.config else load_rl_config()
    if args.split:
        cfg.env.split = args.split
        cfg.env.objects = []
    if args.objects:
        cfg.env.objects = [o.strip() for o in args.objects.split(",") if o.strip()]
    return cfg
