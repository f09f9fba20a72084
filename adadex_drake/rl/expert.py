"""A scripted grasp controller on the policy's own observation and action: the demonstrator of the
behaviour-cloning warm start (`adadex_drake.rl.behaviour_cloning`).

It does what the grasp sequencer does (`adadex_drake.systems.grasp_sequencer`), but as a feedback law on
the 196-float observation of `adadex_drake.rl.observation`, so a network can imitate it exactly:

  approach  the command moves to the target grasp: palm at <= `approach_speed` x the position step,
            orientation and joints at up to one step;
  close     palm at the target, joints towards the closing target (pads `squeeze_depth` past the
            surface, the sequencer's squeeze) at `close_speed` x the joint step;
  lift      joints at the closing target: the palm command rises at `lift_speed` x the position step
            (1 = 0.2 m/s, the sequencer's lift), the rest held.

The phase is read from the observation alone (no memory): the command's joints at the closing target
means lift (kept, with a looser joint tolerance, once the command has risen above the target); the
command's palm at the target with the joints between the target and the closing target means close;
anything else, approach. The tolerances are loose enough for exploration noise on the actions, and every
phase keeps correcting the other components.

Inputs are in the observation's scaled units (`adadex_drake.rl.observation`); the expert undoes the
scales of the `target_minus_command` and `squeeze_j` blocks.
"""

from dataclasses import dataclass

import numpy as np

from adadex_drake.rl.observation import ACTION_DIM, SQUEEZE_SCALE, TARGET_MINUS_COMMAND_SCALES, obs_slices


@dataclass
class ExpertConfig:
    """The scripted controller's speeds (fractions of the action's step sizes) and phase tolerances."""

    approach_speed: float = 1.0  # x max_position_step per step: 2 cm / 0.1 s with the default 2 cm
    close_speed: float = 1.0  # x max_joint_step per step: 0.15 rad / 0.1 s
    lift_speed: float = 1.0  # x max_position_step per step, upwards: 0.2 m/s
    # Phase tolerances: loose enough that exploration noise on the actions (std 0.1-0.2, i.e. 2-4 mm and
    # 0.015-0.03 rad of command per step) does not hide a reached phase; the actions keep correcting.
    position_tolerance: float = 0.01  # m: the command's palm "at" the target
    rotation_tolerance: float = 0.1  # rad
    joint_tolerance: float = 0.06  # rad (largest joint)
    lift_hysteresis: float = 0.01  # m: command this far above the target, and within this of it in xy ...
    lift_joint_tolerance: float = 0.15  # rad: ... keeps lifting while the joints are this close to closed

    def validate(self):
        for name in ("approach_speed", "close_speed", "lift_speed"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"ExpertConfig.{name} must be in (0, 1]")
        for name in ("position_tolerance", "rotation_tolerance", "joint_tolerance", "lift_hysteresis",
                     "lift_joint_tolerance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"ExpertConfig.{name} must be > 0")
        return self


class ScriptedGraspExpert:
    """expert(obs) -> action: the approach-close-lift feedback law on observations of `GraspEnv`.

    Args:
      step_scales: the env's (max_position_step m, max_rotation_step rad, max_joint_step rad).
      bps_points: basis points in the observation (sets its layout).
    """

    PHASES = ("approach", "close", "lift")

    def __init__(self, step_scales, *, bps_points: int = 32, config: ExpertConfig | None = None):
        self.config = (config or ExpertConfig()).validate()
        self.step = np.asarray(step_scales, dtype=np.float64)
        if self.step.shape != (3,) or np.any(self.step <= 0):
            raise ValueError(f"step_scales must be 3 positive step sizes, got {step_scales}")
        self._s = obs_slices(bps_points)
        self._dim = self._s["phase"].stop

    @classmethod
    def for_env(cls, env_config, config: ExpertConfig | None = None) -> "ScriptedGraspExpert":
        return cls((env_config.max_position_step, env_config.max_rotation_step, env_config.max_joint_step),
                   bps_points=env_config.bps_points, config=config)

    def phase(self, obs: np.ndarray) -> str:
        return self.PHASES[self._decide(np.asarray(obs, dtype=np.float64).reshape(-1))[0]]

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """Actions (…, 28) in [-1, 1] for observations (…, 196)."""
        obs = np.asarray(obs, dtype=np.float64)
        if obs.shape[-1] != self._dim:
            raise ValueError(f"expected observations of {self._dim} floats, got shape {obs.shape}")
        flat = obs.reshape(-1, self._dim)
        out = np.stack([self._decide(o)[1] for o in flat])
        return out.reshape(obs.shape[:-1] + (ACTION_DIM,)).astype(np.float32)

    def _decide(self, o: np.ndarray) -> tuple[int, np.ndarray]:
        cfg, step = self.config, self.step
        tmc = o[self._s["target_minus_command"]]
        sp, sw, sj = TARGET_MINUS_COMMAND_SCALES
        dp, dw, dj = tmc[:3] * sp, tmc[3:6] * sw, tmc[6:] * sj
        to_closed = dj + o[self._s["squeeze_j"]] * SQUEEZE_SCALE  # closing target minus command joints
        a = np.zeros(ACTION_DIM)
        joint_error = float(np.max(np.abs(to_closed)))
        # Lift: joints at the closing target; once the command has risen above the target, a looser
        # joint tolerance keeps the phase (noise on the joints must not send the hand back down).
        lifting = joint_error < cfg.joint_tolerance or (
            dp[2] < -cfg.lift_hysteresis and joint_error < cfg.lift_joint_tolerance
            and np.linalg.norm(dp[:2]) < cfg.lift_hysteresis)
        if lifting:
            a[:2] = dp[:2] / step[0]  # palm held over the target, orientation held, joints squeezing
            a[2] = cfg.lift_speed
            a[3:6] = dw / step[1]
            a[6:] = to_closed / step[2]
            return 2, np.clip(a, -1.0, 1.0)
        at_palm = (np.linalg.norm(dp) < cfg.position_tolerance and np.linalg.norm(dw) < cfg.rotation_tolerance)
        if at_palm and self._closing(dj, to_closed):
            a[:3] = dp / step[0]
            a[3:6] = dw / step[1]
            a[6:] = np.clip(to_closed / step[2], -cfg.close_speed, cfg.close_speed)
            return 1, np.clip(a, -1.0, 1.0)
        a[:3] = _clip_norm(dp / step[0], cfg.approach_speed)
        a[3:6] = _clip_norm(dw / step[1], 1.0)
        a[6:] = np.clip(dj / step[2], -1.0, 1.0)
        return 0, a

    def _closing(self, dj: np.ndarray, to_closed: np.ndarray) -> bool:
        """Joints between the target and the closing target: every joint's remaining distance to the
        closing target no longer than its distance from the target (the close phase has begun)."""
        squeeze = to_closed - dj  # closing target minus target joints
        progressed = -dj  # command minus target joints
        return bool(np.all(progressed * np.sign(squeeze) >= -self.config.joint_tolerance)
                    and np.all(np.abs(progressed) <= np.abs(squeeze) + self.config.joint_tolerance))


def _clip_norm(v: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(v))
    return v if n <= limit else v * (limit / n)
