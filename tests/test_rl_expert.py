"""The scripted grasp controller and the behaviour-cloning warm start of PPO.

- the expert, driving GraspEnv through the policy's action interface, goes approach -> close -> lift and
  lifts the box (the shared success criterion, online);
- its phase logic on hand-made observations;
- the DAgger warm start: round files, an actor that reproduces the expert's labels, the first checkpoint,
  and a resumed run that reuses finished rounds.
"""

import json

import numpy as np
import pytest
import torch

from adadex_drake.rl.config import EnvConfig, load_rl_config
from adadex_drake.rl.env import GraspEnv
from adadex_drake.rl.expert import ExpertConfig, ScriptedGraspExpert
from adadex_drake.rl.observation import obs_dim, obs_slices
from adadex_drake.rl.train import latest_checkpoint, train

torch.set_num_threads(1)


def test_expert_lifts_the_box_through_the_action_interface():
    env = GraspEnv(EnvConfig(objects=["box_00"], views_per_object=1))
    expert = ScriptedGraspExpert.for_env(env.config)
    obs, _ = env.reset(seed=0)
    phases, done, info, total = [], False, {}, 0.0
    while not done:
        phases.append(expert.phase(obs))
        obs, r, terminated, truncated, info = env.step(expert(obs))
        total += r
        done = terminated or truncated
    env.close()
    assert info["is_success"], info["reason"]
    assert terminated and total > env.config.reward.success_bonus
    # The phases come in order and each happens: approach, then close, then lift.
    order = [p for k, p in enumerate(phases) if k == 0 or p != phases[k - 1]]
    assert order == ["approach", "close", "lift"]


def _obs(**blocks) -> np.ndarray:
    o = np.zeros(obs_dim(), dtype=np.float32)
    s = obs_slices(32)
    for name, value in blocks.items():
        o[s[name]] = value
    return o


def test_expert_phases_on_hand_made_observations():
    step = (0.02, 0.1, 0.15)
    expert = ScriptedGraspExpert(step)
    squeeze = np.full(22, 0.3 / 0.3)  # closing target 0.3 rad past the target joints
    # Palm 5 cm short along x: approach at the full position step (1.0 x 2 cm), towards +x.
    far = _obs(target_minus_command=np.r_[0.05 / 0.05, 0, 0, 0, 0, 0, np.zeros(22)], squeeze_j=squeeze)
    a = expert(far)
    assert expert.phase(far) == "approach"
    np.testing.assert_allclose(a[:3], [1.0, 0, 0], atol=1e-6)
    # At the target grasp: close, the joints towards the closing target at the close speed.
    at = _obs(squeeze_j=squeeze)
    assert expert.phase(at) == "close"
    np.testing.assert_allclose(expert(at)[6:], np.ones(22), atol=1e-6)
    # Joints at the closing target: lift, palm up at the lift speed.
    closed = _obs(target_minus_command=np.r_[np.zeros(6), -np.full(22, 0.3) / 0.3], squeeze_j=squeeze)
    assert expert.phase(closed) == "lift"
    np.testing.assert_allclose(expert(closed)[:3], [0, 0, 1.0], atol=1e-6)
    # Risen 5 cm with a joint knocked 0.1 rad off: still lifting (hysteresis), the joint corrected.
    knocked = -np.full(22, 0.3)
    knocked[4] += 0.1
    risen = _obs(target_minus_command=np.r_[0, 0, -0.05 / 0.05, 0, 0, 0, knocked / 0.3], squeeze_j=squeeze)
    assert expert.phase(risen) == "lift"
    assert expert(risen)[6 + 4] > 0.5
    with pytest.raises(ValueError, match="196"):
        expert(np.zeros(10))
    with pytest.raises(ValueError):
        ScriptedGraspExpert(step, config=ExpertConfig(approach_speed=0.0))


BC = """
env: {objects: [box_00], views_per_object: 1}
ppo: {n_steps: 32, batch_size: 32, n_epochs: 2, net_arch: [64, 64], learning_rate: 0.0001, log_std_init: -2.0}
bc: {rounds: 2, episodes_per_round: 3, epochs: 200, value_epochs: 20, expert_noise: 0.05}
checkpoint_every: 1000
final_eval_episodes: 2
stats_window: 10
"""


@pytest.mark.slow
def test_behaviour_cloning_warm_start_imitates_the_expert_and_resumes(tmp_path):
    out = tmp_path / "ppo_bc"
    summary = train(load_rl_config(data=BC), out=out, steps=32, envs=1, seed=2, log=lambda *a: None)
    bc = json.loads((out / "bc" / "summary.json").read_text())
    assert [r["driver"] for r in bc["rounds"]] == ["expert", "policy"]
    assert all((out / "bc" / f"round_{k}.npz").is_file() for k in range(2))
    assert summary["behaviour_cloning"]["rounds"] == bc["rounds"]
    # The first checkpoint is the warm-started policy; its mean action reproduces the expert's labels.
    ckpt, steps = latest_checkpoint(out)
    assert ckpt is not None
    assert (out / "checkpoints" / "ppo_0_steps.zip").is_file()
    from stable_baselines3 import PPO
    model = PPO.load(out / "checkpoints" / "ppo_0_steps.zip", device="cpu")
    with np.load(out / "bc" / "round_1.npz") as z:
        obs, act = z["obs"], z["act"]
    pred, _ = model.predict(obs, deterministic=True)
    err = float(np.mean((pred - np.clip(act, -1, 1)) ** 2))
    assert err < 0.5 * float(np.mean(np.clip(act, -1, 1) ** 2))  # explains most of the expert's action
    # A second run with another --out but the same round files reuses them without re-collecting.
    again = tmp_path / "again"
    (again / "bc").mkdir(parents=True)
    for k in range(2):
        (again / "bc" / f"round_{k}.npz").write_bytes((out / "bc" / f"round_{k}.npz").read_bytes())
    logs = []
    train(load_rl_config(data=BC), out=again, steps=32, envs=1, seed=2, log=logs.append)
    assert sum("loaded" in line for line in logs) == 2
    # A truncated round file is refused with a clear error.
    broken = tmp_path / "broken"
    (broken / "bc").mkdir(parents=True)
    with np.load(out / "bc" / "round_0.npz") as z:
        np.savez(broken / "bc" / "round_0.npz", obs=z["obs"], act=z["act"][:-3], ret=z["ret"], outcomes=z["outcomes"])
    with pytest.raises(ValueError, match="truncated"):
        train(load_rl_config(data=BC), out=broken, steps=32, envs=1, seed=2, log=lambda *a: None)
