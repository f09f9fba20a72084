"""The PPO grasp environment: Gymnasium's checker, the action's meaning, the observation, the reward stages."""

import numpy as np
import pytest
import torch

from adadex_drake.hand.state import HandState
from adadex_drake.rl.config import EnvConfig, RewardConfig, load_rl_config
from adadex_drake.rl.env import GraspEnv
from adadex_drake.rl.observation import basis_points, object_features, obs_dim, obs_layout
from adadex_drake.rl.reward import grasp_reward

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def env():
    e = GraspEnv(EnvConfig(objects=["box_00"], episode_time=0.5, views_per_object=1))
    yield e
    e.close()


def test_environment_passes_gymnasium_checker(env):
    from gymnasium.utils.env_checker import check_env
    check_env(env, skip_render_check=True)


def test_zero_action_holds_the_command_and_full_action_moves_it_by_the_step(env):
    obs, info = env.reset(seed=3)
    assert env.observation_space.contains(obs) and obs.shape == (obs_dim(),)
    c0 = env.episode.command
    env.step(np.zeros(28, dtype=np.float32))
    c1 = env.episode.command
    np.testing.assert_allclose(c1.to_vector(), c0.to_vector(), atol=1e-12)
    a = np.zeros(28, dtype=np.float32)
    a[2] = 1.0  # palm up
    a[6:] = 1.0  # every joint towards its upper limit
    env.step(a)
    c2 = env.episode.command
    np.testing.assert_allclose(c2.p - c1.p, [0, 0, env.config.max_position_step], atol=1e-9)
    spec = env.object_sim("box_00").station.hand.spec
    expected = np.minimum(c1.j + env.config.max_joint_step, spec.upper_limits())
    np.testing.assert_allclose(c2.j, expected, atol=1e-9)


def test_episode_starts_at_the_pregrasp_and_truncates_at_the_time_limit(env):
    obs, info = env.reset(seed=5)
    ep = env.episode
    assert np.linalg.norm(ep.hand_W.p - ep.command.p) < 5e-3  # the hand rests at its pre-grasp command
    layout = dict(obs_layout())
    start = sum(n for name, n in obs_layout()[:obs_layout().index(("target_p", 3))])
    np.testing.assert_allclose(obs[start:start + 3], ep.target_C.p / 0.1, atol=1e-5)  # the goal, frame C
    assert layout["object_bps"] == 32
    steps, done = 0, False
    while not done:
        obs, r, terminated, truncated, info = env.step(np.zeros(28, dtype=np.float32))
        steps += 1
        done = terminated or truncated
    assert truncated and not terminated and steps == 5
    assert info["is_success"] is False and info["reason"].startswith("object not lifted")


def test_yaml_config_loads_into_the_dataclass():
    cfg = load_rl_config(data="env: {split: unseen_objects, control_period: 0.05}\nppo: {n_steps: 64}\n")
    assert cfg.env.split == "unseen_objects" and cfg.env.control_period == 0.05 and cfg.ppo.n_steps == 64
    assert cfg.env.reward.success_bonus == RewardConfig().success_bonus
    shipped = load_rl_config()
    assert shipped.env.contact == "point"
    with pytest.raises(ValueError, match="control_period"):
        load_rl_config(data="env: {control_period: -1.0}\n")


def test_object_features_see_size_and_orientation():
    bps = basis_points(32, 0.12)
    assert np.allclose(np.linalg.norm(bps, axis=1), 0.12)
    rng = np.random.default_rng(0)
    box = rng.uniform(-1, 1, size=(500, 3)) * [0.08, 0.02, 0.05]
    f = object_features(box, bps)
    np.testing.assert_allclose(f[:3], [1.6, 0.4, 1.0], atol=0.05)  # extents / 0.1 m
    assert f[5] > 0.95  # cos 2a: the long axis along x
    f_rot = object_features(box[:, [1, 0, 2]], bps)
    assert f_rot[5] < -0.95


def test_reward_stages_rise_from_reach_to_contact_to_lift_to_success():
    cfg = RewardConfig()
    target = HandState([0, 0, 0.1], [1, 0, 0, 0], np.zeros(22))
    far = HandState([0, 0.1, 0.2], [1, 0, 0, 0], np.zeros(22))
    none, grasp = np.zeros(6), np.array([1, 1, 0, 0, 1, 0.0])
    kw = dict(target_O=target, command_j=np.zeros(22), closed_j=np.zeros(22), lift_height=0.2, object_shift_xy=0.0)
    r_far = grasp_reward(cfg, hand_O=far, in_contact=none, rise=0.0, success=False, **kw)
    r_reach = grasp_reward(cfg, hand_O=target, in_contact=none, rise=0.0, success=False, **kw)
    r_touch = grasp_reward(cfg, hand_O=target, in_contact=grasp, rise=0.0, success=False, **kw)
    r_lift = grasp_reward(cfg, hand_O=target, in_contact=grasp, rise=0.1, success=False, **kw)
    r_done = grasp_reward(cfg, hand_O=target, in_contact=grasp, rise=0.18, success=True, **kw)
    assert r_far.total < r_reach.total < r_touch.total < r_lift.total < r_done.total
    assert r_reach.reach == pytest.approx(cfg.reach_weight) and r_touch.contact == pytest.approx(cfg.contact_weight)
    assert r_lift.lift == pytest.approx(cfg.lift_weight * 0.5) and r_done.success == cfg.success_bonus
    # The reach term asks the command to press: joints short of the closing target earn less.
    loose = grasp_reward(cfg, **{**kw, "command_j": np.full(22, 0.3)}, hand_O=target, in_contact=grasp, rise=0.0,
                         success=False)
    assert loose.reach < r_touch.reach
    # A flick (rise without a grasp) earns no lift reward.
    assert grasp_reward(cfg, hand_O=target, in_contact=none, rise=0.1, success=False, **kw).lift == 0.0
