"""A trained PPO grasp policy: finding and loading it, and the policy-driven evaluation episode.

`load_policy(path)` accepts a model ``.zip`` or a run folder of ``python -m adadex_drake.rl train`` (its
``final_model.zip``, else its latest checkpoint); the environment settings the policy was trained with are
read from the run's ``config.yaml`` (observation and action scales must match). Policies are cached per
process (path and modification time), so an evaluation worker loads one once.

`run_policy_episode` is the evaluation method ``ppo`` (the paper's "UniDexGrasp (PPO)" row): the same
trial set-up as every method (placement from ``scenario.seed``, camera noise from the scenario), the
heuristic proposer's grasp as the policy's goal, the policy's mean action at 10 Hz until it reports success,
pushes the object away or runs out of time, then the evaluation's hold (``scenario.sequencer.hold_time``,
command frozen) judged by the shared criterion of `adadex_drake.eval.success` (and the optional push test).
"""

import copy
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from adadex_drake.errors import AdadexError
from adadex_drake.rl.config import EnvConfig, RLConfig, load_rl_config

_CACHE: dict[tuple, "LoadedPolicy"] = {}


class PolicyNotFoundError(AdadexError, FileNotFoundError):
    """No trained policy where one was expected."""


@dataclass
class LoadedPolicy:
    model: object  # stable_baselines3.PPO
    path: Path
    config: RLConfig

    def act(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=deterministic)
        return np.asarray(action, dtype=np.float64)


def resolve_policy_path(path) -> Path:
    """The model file for `path` (a .zip, or a run folder: final_model.zip, else the latest checkpoint)."""
    from adadex_drake.rl.train import latest_checkpoint
    p = Path(path).expanduser()
    if p.is_file():
        return p
    if p.is_dir():
        if (p / "final_model.zip").is_file():
            return p / "final_model.zip"
        ckpt, _ = latest_checkpoint(p)
        if ckpt is not None:
            return ckpt
        zips = sorted(p.glob("*.zip"))
        if len(zips) == 1:
            return zips[0]
    raise PolicyNotFoundError(
        f"no trained PPO policy at {p} (expected a model .zip or a run folder with final_model.zip or "
        "checkpoints/ppo_<N>_steps.zip); train one with `python -m adadex_drake.rl train --split seen --steps N "
        "--envs 2 --out runs/ppo_NAME` and pass it with --ppo-policy runs/ppo_NAME (or put it in <weights>/ppo/)")


def _run_config(model_path: Path) -> RLConfig:
    for folder in (model_path.parent, model_path.parent.parent):
        if (folder / "config.yaml").is_file():
            return load_rl_config(filename=folder / "config.yaml")
    return load_rl_config()


def load_policy(path) -> LoadedPolicy:
    """Loads (once per process) the PPO policy at `path`; raises PolicyNotFoundError if there is none."""
    model_path = resolve_policy_path(path)
    key = (str(model_path.resolve()), model_path.stat().st_mtime_ns)
    if key not in _CACHE:
        import torch
        from stable_baselines3 import PPO
        torch.set_num_threads(1)
        model = PPO.load(model_path, device="cpu")
        _CACHE[key] = LoadedPolicy(model, model_path, _run_config(model_path))
    return _CACHE[key]


def policy_env_config(policy: LoadedPolicy, **changes) -> EnvConfig:
    cfg = copy.deepcopy(policy.config.env)
    for k, v in changes.items():
        setattr(cfg, k, v)
    return cfg.validate()


def run_policy_episode(scenario, policy: LoadedPolicy, *, criteria=None, max_sim_time: float = 40.0,
                       push_test: bool = False, deterministic: bool = True, log=print):
    """One evaluation trial of the policy on `scenario` (its object, seed and contact model).

    Returns an `adadex_drake.eval.episode.EpisodeResult` judged by the shared success criterion."""
    from adadex_drake.eval.episode import EpisodeResult, push_test_reason
    from adadex_drake.eval.success import SuccessCriteria, lift_failure_reason
    from adadex_drake.rl.env import GraspEnv

    criteria = criteria or SuccessCriteria()
    wall0 = time.perf_counter()
    cfg = policy_env_config(policy, objects=[scenario.object], contact=scenario.contact, target_perturbation=0.0)
    env = GraspEnv(cfg, scenario=copy.deepcopy(scenario))
    obs, info = env.reset(seed=int(scenario.seed % (2**32)),
                          options={"object": scenario.object, "placement_seed": int(scenario.seed)})
    build_time = time.perf_counter() - wall0
    ep = env.episode
    hold_time = scenario.sequencer.hold_time
    steps, terminated, truncated = 0, False, False
    while not (terminated or truncated):
        if ep.sim.context.get_time() + cfg.control_period + hold_time > max_sim_time:
            break
        obs, _, terminated, truncated, info = env.step(policy.act(obs, deterministic))
        steps += 1
    t_hold = ep.sim.context.get_time()
    slip, slip_angle = env.hold(hold_time)
    rise = ep.rise
    lift = scenario.sequencer.lift_height
    reason = lift_failure_reason(rise, lift, slip, slip_angle, criteria)
    if not reason and push_test:
        reason = push_test_reason(ep.sim.simulator, ep.sim.station, ep.sim.context, criteria)
    snap = ep.snapshot or {}
    result = EpisodeResult(
        success=not reason, reason=reason, timeline=[("policy", 0.0), ("hold", round(t_hold, 4)),
                                                     ("done", round(ep.sim.context.get_time(), 4))],
        tactile_force=np.asarray(snap.get("force", np.zeros(6))), tactile_intensity=np.asarray(
            snap.get("intensity", np.zeros(6))), object_rise=rise, slip=slip, sim_time=ep.sim.context.get_time(),
        wall_time=time.perf_counter() - wall0, target=ep.target_W,
        extras={"build_time": build_time, "policy_steps": steps, "policy_success": bool(info.get("is_success")),
                "object_size": float(ep.sim.station.object_model.max_dimension), "policy": str(policy.path)})
    env.close()
    return result
