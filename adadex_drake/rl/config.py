"""Configuration of the reinforcement-learning path, as dataclasses loaded from YAML.

    load_rl_config(filename=...) / load_rl_config(data="...")   -> RLConfig (validated)

The shipped default is ``assets/rl/default.yaml``; values not given keep the defaults below. Loaded with
`pydrake.common.yaml.yaml_load_typed`, which reads the class annotations at run time: this module must not
use ``from __future__ import annotations`` (the annotations would be strings).

Units: metres, radians, seconds. Frames: W world (z up, origin on the table top's centre); C the
object-centred record frame of `adadex_drake.data.executor` (origin at the perceived cloud's centroid at
rest, axes parallel to W).
"""

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from adadex_drake.config.loader import load_typed_config
from adadex_drake.rl.behaviour_cloning import BehaviourCloningConfig


@dataclass
class RewardConfig:
    """The staged reward of `adadex_drake.rl.reward` (UniDexGrasp's first stage, goal-conditioned).

    Per control step: reach (in [0, reach_weight]) + contact (in [0, contact_weight]) + lift (in
    [0, lift_weight], only while at least `min_contact_pads` pads touch) - push; once on success: the bonus.
    """

    reach_weight: float = 1.0
    reach_position_scale: float = 0.06  # m: palm-to-target distance where the reach term has fallen by 76%
    reach_rotation_scale: float = 0.4  # rad
    reach_joint_scale: float = 0.25  # rad, RMS over the 22 joints (command vs the closing target)
    contact_weight: float = 1.0
    min_contact_pads: int = 2  # pads touching before the lift term counts (a lift, not a flick)
    lift_weight: float = 4.0
    push_weight: float = 0.5  # per step, times min(1, horizontal object displacement / push_scale)
    push_scale: float = 0.05  # m
    success_bonus: float = 50.0

    def validate(self):
        for name in ("reach_position_scale", "reach_rotation_scale", "reach_joint_scale", "push_scale"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RewardConfig.{name} must be > 0")
        if self.min_contact_pads < 0 or self.min_contact_pads > 6:
            raise ValueError("RewardConfig.min_contact_pads must be in 0..6")


@dataclass
class EnvConfig:
    """The grasp environment (`adadex_drake.rl.env.GraspEnv`).

    objects: registry names; empty means every object of `split` (registry splits: seen, unseen_objects,
      unseen_categories).
    scenario: a scenario YAML file ("" = the shipped default); `contact` overrides its contact model
      (point contact runs ~5-7x real time, hydroelastic ~0.6x).
    views_per_object: training caches this many rendered placements per object (camera cloud, heuristic
      grasp, reach plan) and re-poses one of them rigidly (random table xy and yaw) at each reset; with
      `fresh_views` every reset renders and plans anew (rollouts and evaluation).
    target_perturbation: scale of the data engine's `PerturbationConfig` noise applied to the heuristic
      target at reset (0: the proposer's grasp itself); diversifies the goals of rollouts.
    """

    split: str = "seen"
    objects: list[str] = field(default_factory=list)
    scenario: str = ""
    contact: str = "point"
    control_period: float = 0.1  # s: 10 Hz policy
    episode_time: float = 4.0  # s simulated; truncation after episode_time / control_period steps
    max_position_step: float = 0.02  # m of palm command per step at |a| = 1 (0.2 m/s)
    max_rotation_step: float = 0.1  # rad of palm command per step (rotation vector, world axes)
    max_joint_step: float = 0.15  # rad of joint command per step
    workspace_xy: float = 0.25  # m: palm command kept within this square half-width around p_WC
    workspace_z: float = 0.45  # m: palm command kept below table top + this
    lift_height: float = 0.2  # m, the lift goal (paper, UniDexGrasp)
    hold_time: float = 0.5  # s the lifted object must stay lifted without slipping for success
    views_per_object: int = 4
    fresh_views: bool = False
    target_perturbation: float = 0.0
    bps_points: int = 32  # basis points of the object descriptor (a fixed Fibonacci sphere)
    bps_radius: float = 0.12  # m
    max_object_shift: float = 0.25  # m: the episode ends when the object is pushed this far on the table
    seed: int = 0  # seeds the cached views (placement and camera noise of view k of an object)
    reward: RewardConfig = field(default_factory=RewardConfig)

    def validate(self):
        if self.control_period <= 0 or self.episode_time < self.control_period:
            raise ValueError("EnvConfig: need 0 < control_period <= episode_time")
        for name in ("max_position_step", "max_rotation_step", "max_joint_step", "lift_height", "hold_time",
                     "bps_radius", "workspace_xy", "workspace_z", "max_object_shift"):
            if getattr(self, name) <= 0:
                raise ValueError(f"EnvConfig.{name} must be > 0")
        if self.views_per_object < 1 or self.bps_points < 1:
            raise ValueError("EnvConfig: views_per_object and bps_points must be >= 1")
        if self.target_perturbation < 0:
            raise ValueError("EnvConfig.target_perturbation must be >= 0")
        if self.contact not in ("point", "hydroelastic"):
            raise ValueError(f"EnvConfig.contact must be point or hydroelastic, got {self.contact!r}")
        self.reward.validate()
        return self


@dataclass
class PPOConfig:
    """stable-baselines3 PPO hyperparameters (see its documentation); sized for 2 CPU envs."""

    learning_rate: float = 3e-4
    n_steps: int = 256  # per environment per update
    batch_size: int = 128
    n_epochs: int = 10
    gamma: float = 0.98
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    ent_coef: float = 0.0
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    target_kl: float = 0.05
    log_std_init: float = -1.0  # initial exploration std 0.37 in action units
    net_arch: list[int] = field(default_factory=lambda: [256, 256])

    def validate(self):
        if self.n_steps < 2 or self.batch_size < 2 or self.n_epochs < 1:
            raise ValueError("PPOConfig: n_steps and batch_size >= 2, n_epochs >= 1")
        if not self.net_arch:
            raise ValueError("PPOConfig.net_arch must list at least one layer width")


@dataclass
class RLConfig:
    """A training run: the environment, PPO, the optional behaviour-cloning warm start and the run's
    bookkeeping."""

    env: EnvConfig = field(default_factory=EnvConfig)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    bc: BehaviourCloningConfig = field(default_factory=BehaviourCloningConfig)
    checkpoint_every: int = 10_000  # environment steps between checkpoints
    final_eval_episodes: int = 20  # deterministic-policy episodes after training (0: none)
    stats_window: int = 50  # episodes in the rolling success rate and reward of the logs

    def validate(self):
        self.env.validate()
        self.ppo.validate()
        self.bc.validate()
        if self.checkpoint_every < 1:
            raise ValueError("RLConfig.checkpoint_every must be >= 1")
        return self


def default_rl_config_path() -> Path:
    return Path(str(resources.files("adadex_drake") / "assets" / "rl" / "default.yaml"))


def load_rl_config(*, filename=None, data: str | None = None) -> RLConfig:
    """Reads an RLConfig from a YAML file or string (defaults fill what is missing) and validates it."""
    return load_typed_config(RLConfig, filename=filename, data=data, default_path=default_rl_config_path(),
                             what="RL config file")


def env_config_from_yaml(text: str) -> EnvConfig:
    return yaml_load_typed(schema=EnvConfig, data=text, defaults=EnvConfig()).validate()


def dump_yaml(cfg) -> str:
    return yaml_dump_typed(cfg)
