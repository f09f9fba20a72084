"""Where grasp candidates come from: the heuristic proposer, the synthesizer, and perturbed successes.

All functions return world-frame `HandState`s (the executor's input); the synthesizer works in the
object frame O and its states are moved to W with the true rest pose X_WO (simulation knows it; the
records themselves are in the perceived frame C).
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import HandState


@dataclass
class PerturbationConfig:
    """Noise for 'informative failures': perturbed copies of successful grasps (paper Sec. 3.5 needs
    failed states close to successful ones). Standard deviations of zero-mean Gaussians."""

    position_std: float = 0.012  # m: ~ a fingertip's width, enough to lose or gain a contact
    rotation_std: float = 0.12  # rad (~7 deg), rotation vector applied on the left
    joint_std: float = 0.12  # rad per joint
    # Each perturbation draws a scale in [min_scale, max_scale] for all three noises, so both near misses
    # and clear failures exist around a success.
    min_scale: float = 0.3
    max_scale: float = 1.5


def perturb(s: HandState, rng: np.random.Generator, config: PerturbationConfig,
            spec: HandSpec | None = None) -> HandState:
    """A random correction applied to s (frame unchanged), joints clamped to limits."""
    scale = rng.uniform(config.min_scale, config.max_scale)
    ds = np.concatenate([rng.normal(0.0, config.position_std * scale, 3),
                         rng.normal(0.0, config.rotation_std * scale, 3),
                         rng.normal(0.0, config.joint_std * scale, 22)])
    return s.apply_correction(ds, spec or shadow_hand_spec())


def states_to_world(states_O: np.ndarray, X_WO: RigidTransform) -> list[HandState]:
    """(K, 29) object-frame states -> world-frame HandStates."""
    return [HandState.from_vector(s).expressed_in(X_WO) for s in np.asarray(states_O)]
