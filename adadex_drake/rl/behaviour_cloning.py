"""Behaviour-cloning warm start of the PPO policy from the scripted grasp controller (DAgger).

UniDexGrasp's first stage learns from scratch on thousands of GPU environments; on 2 CPU cores PPO from
scratch learns to touch but not to lift (docs/rl.md). This warm start gives PPO a policy that already
grasps, which it then improves on the reward:

  round 0      the expert (`adadex_drake.rl.expert`) drives the envs, its actions perturbed by Gaussian
               noise of std `expert_noise` (wider state coverage); every visited observation is labelled
               with the expert's clean action;
  round k > 0  the current policy drives (sampled actions, its own exploration std): DAgger, the expert
               labels what the *policy* visits, so the clone learns to recover from its own errors;
  after each round the actor's mean is fitted to all labels so far (MSE, Adam); after the last round the
  value network is fitted to the Monte-Carlo returns of the last round's episodes (gamma of PPO), so the
  first PPO updates start from a critic that knows what a grasp is worth.

Resumable: each round's data is written atomically to ``OUT/bc/round_<k>.npz``; a rerun loads finished
rounds and refits (the fit is seeded and cheap). The warm-started model is saved as the run's first
checkpoint ``checkpoints/ppo_0_steps.zip``; ``OUT/bc/summary.json`` records each round's success rate.
"""

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from adadex_drake.atomic_io import atomic_path, write_json_atomic
from adadex_drake.rl.expert import ExpertConfig, ScriptedGraspExpert


@dataclass
class BehaviourCloningConfig:
    """DAgger warm start (`rounds` 0 disables it: PPO from a random policy)."""

    rounds: int = 0
    episodes_per_round: int = 60
    expert_noise: float = 0.1  # std of the noise on the expert's executed actions in round 0 (action units)
    epochs: int = 150  # actor epochs over all labels, after each round
    value_epochs: int = 30
    batch_size: int = 256
    learning_rate: float = 1e-3
    expert: ExpertConfig = field(default_factory=ExpertConfig)

    def validate(self):
        if self.rounds < 0 or self.episodes_per_round < 1 or self.epochs < 1 or self.value_epochs < 0:
            raise ValueError("BehaviourCloningConfig: rounds >= 0, episodes_per_round >= 1, epochs >= 1, "
                             "value_epochs >= 0")
        if self.expert_noise < 0 or self.learning_rate <= 0 or self.batch_size < 1:
            raise ValueError("BehaviourCloningConfig: expert_noise >= 0, learning_rate > 0, batch_size >= 1")
        self.expert.validate()
        return self


def collect_round(venv, expert: ScriptedGraspExpert, *, episodes: int, policy=None, noise: float = 0.0,
                  gamma: float = 0.98, rng: np.random.Generator, progress=None) -> dict:
    """Runs `episodes` episodes on `venv`, driven by the expert (+ noise) or by `policy` (an SB3 model,
    sampled actions); returns observations, expert labels, returns-to-go and per-episode outcomes."""
    n = venv.num_envs
    obs = venv.reset()
    traj = [{"obs": [], "act": [], "rew": []} for _ in range(n)]
    out = {"obs": [], "act": [], "ret": []}
    outcomes = []
    while len(outcomes) < episodes:
        label = expert(obs)
        if policy is None:
            action = np.clip(label + noise * rng.standard_normal(label.shape), -1.0, 1.0)
        else:
            action, _ = policy.predict(obs, deterministic=False)
        next_obs, rewards, dones, infos = venv.step(action)
        for i in range(n):
            traj[i]["obs"].append(obs[i])
            traj[i]["act"].append(label[i])
            traj[i]["rew"].append(float(rewards[i]))
            if dones[i]:
                rew = np.asarray(traj[i]["rew"])
                ret = np.zeros_like(rew)
                acc = 0.0
                for t in range(len(rew) - 1, -1, -1):  # returns-to-go; truncation is not bootstrapped
                    acc = rew[t] + gamma * acc
                    ret[t] = acc
                out["obs"] += traj[i]["obs"]
                out["act"] += traj[i]["act"]
                out["ret"] += list(ret)
                outcomes.append({"object": infos[i].get("object"), "success": bool(infos[i].get("is_success")),
                                 "reward": float(rew.sum()), "steps": len(rew)})
                traj[i] = {"obs": [], "act": [], "rew": []}
                if progress is not None:
                    progress.update(1)
        obs = next_obs
    return {"obs": np.asarray(out["obs"], dtype=np.float32), "act": np.asarray(out["act"], dtype=np.float32),
            "ret": np.asarray(out["ret"], dtype=np.float32), "outcomes": outcomes[:episodes]}


def fit_actor(model, obs: np.ndarray, act: np.ndarray, *, epochs: int, batch_size: int, lr: float,
              seed: int) -> float:
    """Fits the SB3 policy's action mean to `act` (MSE); returns the final epoch's mean loss."""
    import torch
    policy = model.policy
    params = list(policy.mlp_extractor.policy_net.parameters()) + list(policy.action_net.parameters())
    if policy.features_extractor is not None:
        params += list(policy.features_extractor.parameters())
    return _fit(lambda o: policy.action_net(policy.mlp_extractor.forward_actor(policy.extract_features(
        o, policy.pi_features_extractor))), params, obs, np.clip(act, -1.0, 1.0), epochs=epochs,
        batch_size=batch_size, lr=lr, seed=seed, torch=torch)


def fit_critic(model, obs: np.ndarray, ret: np.ndarray, *, epochs: int, batch_size: int, lr: float,
               seed: int) -> float:
    """Fits the SB3 value network to Monte-Carlo returns (MSE); returns the final epoch's mean loss."""
    import torch
    policy = model.policy
    params = list(policy.mlp_extractor.value_net.parameters()) + list(policy.value_net.parameters())
    return _fit(lambda o: policy.value_net(policy.mlp_extractor.forward_critic(policy.extract_features(
        o, policy.vf_features_extractor))), params, obs, ret.reshape(-1, 1), epochs=epochs,
        batch_size=batch_size, lr=lr, seed=seed, torch=torch)


def _fit(forward, params, x: np.ndarray, y: np.ndarray, *, epochs, batch_size, lr, seed, torch) -> float:
    g = torch.Generator().manual_seed(seed)
    X, Y = torch.as_tensor(x, dtype=torch.float32), torch.as_tensor(y, dtype=torch.float32)
    opt = torch.optim.Adam(params, lr=lr)
    loss_mean = float("nan")
    for _ in range(epochs):
        perm = torch.randperm(len(X), generator=g)
        total, count = 0.0, 0
        for k in range(0, len(X), batch_size):
            idx = perm[k:k + batch_size]
            loss = torch.nn.functional.mse_loss(forward(X[idx]), Y[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
            total += float(loss.detach()) * len(idx)
            count += len(idx)
        loss_mean = total / max(count, 1)
    return loss_mean


def _save_round(path: Path, data: dict):
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            np.savez(f, obs=data["obs"], act=data["act"], ret=data["ret"],
                     outcomes=np.asarray(json.dumps(data["outcomes"])))


def _load_round(path: Path) -> dict:
    with np.load(path) as z:
        if not {"obs", "act", "ret", "outcomes"} <= set(z.files):
            raise ValueError(f"{path} is not a behaviour-cloning round file (obs, act, ret, outcomes)")
        data = {k: z[k] for k in ("obs", "act", "ret")}
        data["outcomes"] = json.loads(str(z["outcomes"]))
    if not (len(data["obs"]) == len(data["act"]) == len(data["ret"])):
        raise ValueError(f"{path} is truncated: obs, act and ret differ in length")
    return data


def warm_start(model, venv, cfg: BehaviourCloningConfig, env_config, *, out: Path, seed: int, gamma: float,
               log=print) -> dict:
    """Runs the DAgger rounds into `model` (an untrained SB3 PPO on `venv`); returns the summary."""
    from tqdm import tqdm
    cfg.validate()
    folder = Path(out) / "bc"
    folder.mkdir(parents=True, exist_ok=True)
    expert = ScriptedGraspExpert.for_env(env_config, cfg.expert)
    obs, act, rounds = [], [], []
    data = None
    for k in range(cfg.rounds):
        path = folder / f"round_{k}.npz"
        if path.exists():
            data = _load_round(path)
            log(f"behaviour cloning round {k}: loaded {path}")
        else:
            rng = np.random.default_rng([seed, k])
            with tqdm(total=cfg.episodes_per_round, desc=f"bc round {k} ({'expert' if k == 0 else 'policy'})",
                      unit="ep", dynamic_ncols=True) as bar:
                data = collect_round(venv, expert, episodes=cfg.episodes_per_round,
                                     policy=None if k == 0 else model, noise=cfg.expert_noise, gamma=gamma,
                                     rng=rng, progress=bar)
            _save_round(path, data)
        obs.append(data["obs"])
        act.append(data["act"])
        loss = fit_actor(model, np.concatenate(obs), np.concatenate(act), epochs=cfg.epochs,
                         batch_size=cfg.batch_size, lr=cfg.learning_rate, seed=seed + k)
        rate = float(np.mean([o["success"] for o in data["outcomes"]]))
        rounds.append({"round": k, "driver": "expert" if k == 0 else "policy", "episodes": len(data["outcomes"]),
                       "success_rate": rate, "mean_reward": float(np.mean([o["reward"] for o in data["outcomes"]])),
                       "labels": int(sum(len(o) for o in obs)), "actor_mse": loss})
        log(f"behaviour cloning round {k}: {rounds[-1]['driver']} success {rate:.2f} over "
            f"{len(data['outcomes'])} episodes; actor MSE {loss:.4f} on {rounds[-1]['labels']} labels")
    value_loss = None
    if data is not None and cfg.value_epochs > 0:
        value_loss = fit_critic(model, data["obs"], data["ret"], epochs=cfg.value_epochs,
                                batch_size=cfg.batch_size, lr=cfg.learning_rate, seed=seed)
    summary = {"config": asdict(cfg), "seed": seed, "rounds": rounds, "value_mse": value_loss}
    write_json_atomic(folder / "summary.json", summary)
    return summary
