"""The staged grasp reward, after UniDexGrasp's goal-conditioned first stage.

Per control step (all terms from the simulator's ground truth; the policy never observes them):

  reach    w_r * (0.5 g(d_p / s_p) + 0.2 g(d_R / s_R) + 0.3 g(d_j / s_j)),  g(x) = 1 - tanh(x)
           d_p: distance (m) between the measured palm and the target grasp's palm, both in the *current*
           object frame O (the target moves with the object, so reaching stays rewarded while lifting);
           d_R: their geodesic angle (rad); d_j: RMS error (rad) between the *commanded* joints and the
           target's closing joints (the pads pushed `squeeze_depth` past the surface, as the sequencer
           closes): the measured joints stop at the surface, the command must press for a firm grasp.
  contact  w_c * (0.5 [thumb touches] + 0.5 min(1, fingers and palm touching / 2))
  lift     w_l * clip(rise / lift_height, 0, 1), only while >= min_contact_pads pads touch
  push     - w_p * min(1, horizontal object displacement / push_scale)
  success  + bonus, once: the object rose 80% of the lift height and stayed in the palm (the shared
           criterion of `adadex_drake.eval.success`) for the environment's hold time; the episode ends.

g(x) = 1 - tanh(x) keeps the reach, contact and lift terms positive (the push penalty is at most
`push_weight` per step), so ending an episode early (the object pushed off) loses reward. Distances in metres,
angles in radians.
"""

from dataclasses import dataclass

import numpy as np

from adadex_drake.hand.state import HandState, quat_geodesic_angle
from adadex_drake.rl.config import RewardConfig

THUMB = 4  # index of pad 5 (TH) in the pad arrays (pads 1..6 at 0..5)


@dataclass
class RewardTerms:
    reach: float
    contact: float
    lift: float
    push: float
    success: float

    @property
    def total(self) -> float:
        return self.reach + self.contact + self.lift + self.push + self.success


def _g(x: float) -> float:
    return float(1.0 - np.tanh(x))


def grasp_reward(cfg: RewardConfig, *, hand_O: HandState, target_O: HandState, command_j: np.ndarray,
                 closed_j: np.ndarray, in_contact: np.ndarray, rise: float, lift_height: float,
                 object_shift_xy: float, success: bool) -> RewardTerms:
    """The reward terms of one step.

    Args:
      hand_O: measured hand state in the current object frame O; target_O: the target grasp in O.
      command_j: (22,) commanded joints, rad; closed_j: (22,) the target's closing joints, rad.
      in_contact: (6,) pad flags. rise: object centre height above its rest height, m.
      object_shift_xy: horizontal object displacement from rest, m. success: the step completed the hold.
    """
    d_p = float(np.linalg.norm(hand_O.p - target_O.p))
    d_R = quat_geodesic_angle(hand_O.q, target_O.q)
    d_j = float(np.sqrt(np.mean((np.asarray(command_j) - np.asarray(closed_j)) ** 2)))
    reach = cfg.reach_weight * (0.5 * _g(d_p / cfg.reach_position_scale) + 0.2 * _g(d_R / cfg.reach_rotation_scale)
                                + 0.3 * _g(d_j / cfg.reach_joint_scale))
    touching = np.asarray(in_contact) > 0.5
    others = int(touching.sum() - touching[THUMB])
    contact = cfg.contact_weight * (0.5 * float(touching[THUMB]) + 0.5 * min(1.0, others / 2.0))
    lift = 0.0
    if touching.sum() >= cfg.min_contact_pads:
        lift = cfg.lift_weight * float(np.clip(rise / lift_height, 0.0, 1.0))
    push = -cfg.push_weight * min(1.0, object_shift_xy / cfg.push_scale)
    return RewardTerms(reach, contact, lift, push, cfg.success_bonus if success else 0.0)
