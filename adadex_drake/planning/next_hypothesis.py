"""A closed-loop corrector that re-grasps at the next contact hypothesis instead of adjusting the grasp.

The paper's loop corrects a grasp the classifier judges a failure with the diffusion adapter: a small move
from where the hand is. Executing every candidate showed that on real meshes the deployed first hypothesis
lifts 65% of the development scenes and some other hypothesis 100% (`docs/closed_loop.md`), so a failure
is often better answered by another grasp altogether. `NextHypothesisCorrector` proposes, after a
predicted failure, the contact hypothesis that follows the current target in the deployed order
(`planning.map_grasp.MapGraspProposer.ordered_hypotheses`, solved by the same IK); the sequencer's
re-grasp (open, retreat, re-plan the reach, approach) takes the hand there. It keeps no state: the
current hypothesis is the one nearest the current target. `max_turn_deg` bounds the palm rotation of a
proposed hypothesis from the first one (default 180: any). The simulated hand's root is a chain of six
joints read in a chart (`hand.model`); the episode re-centres that chart on the re-grasp's turn
(`eval.episode.recentre_chart_for_regrasp`), so a hypothesis with the thumb on the other side is
reachable (before that, a bound of 60 deg kept re-grasps inside the chart centred on the first grasp).

All positions in frame C (W translated to the cloud's centroid: its axes are W's), metres.
"""

import numpy as np

from adadex_drake.hand.state import HandState, quat_geodesic_angle, state_distance
from adadex_drake.planning.heuristic_proposer import GraspProposalError
from adadex_drake.planning.map_grasp import MapGraspConfig, MapGraspProposer

__all__ = ["AdaptThenSwitchCorrector", "NextHypothesisCorrector"]


class NextHypothesisCorrector:
    """`systems.grasp_refinement.Corrector`: the contact hypothesis after the current one (wrapping around).

    Args:
      config: the `MapGraspConfig` of the first grasp (its hypothesis order; defaults if None).
      max_turn_deg: the largest palm rotation (deg) of a proposed hypothesis from the first one.
    """

    def __init__(self, config: MapGraspConfig | None = None, *, max_turn_deg: float = 180.0):
        if not 0.0 < max_turn_deg <= 180.0:
            raise ValueError(f"NextHypothesisCorrector: max_turn_deg must be in (0, 180], got {max_turn_deg}")
        self.config = config or MapGraspConfig()
        self.max_turn = np.deg2rad(max_turn_deg)

    def hypothesis_grasps(self, xyz_C: np.ndarray) -> list[HandState]:
        """The reachable hypotheses' grasps in the deployed order, for an object cloud (N, 3) in C. The table
        is taken at the cloud's lowest point (its height only bounds how low a grasp goes)."""
        xyz = np.asarray(xyz_C, dtype=float)[:, :3]
        proposer = MapGraspProposer(table_top_z=float(xyz[:, 2].min()), config=self.config)
        grasps = []
        for h in proposer.ordered_hypotheses(xyz):
            try:
                grasps.append(proposer.hypotheses.solve(h))
            except GraspProposalError:
                continue
        return grasps

    def nth_hypothesis(self, xyz_C: np.ndarray, n: int) -> HandState | None:
        """The `n`-th (0: the first) reachable hypothesis's grasp in the deployed order for an object cloud
        (N, 3) in C, solving only as many IKs as it needs; None when the cloud has fewer than n + 1 reachable
        ones (or none at all). `systems.grasp_refinement.HypothesisSource`."""
        if n < 0:
            raise ValueError(f"NextHypothesisCorrector.nth_hypothesis: n must be >= 0, got {n}")
        xyz = np.asarray(xyz_C, dtype=float)[:, :3]
        proposer = MapGraspProposer(table_top_z=float(xyz[:, 2].min()), config=self.config)
        try:
            ordered = proposer.ordered_hypotheses(xyz)
        except GraspProposalError:
            return None
        found = -1
        for h in ordered:
            try:
                g = proposer.hypotheses.solve(h)
            except GraspProposalError:
                continue
            found += 1
            if found == n:
                return g
        return None

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        """The first hypothesis after the one whose palm pose is nearest `target_C`'s (in order, wrapping
        around) whose palm is within `max_turn_deg` of the first hypothesis's; `target_C` itself when there
        is none (or the cloud of P_vt, its x y z columns, gives no reachable hypothesis)."""
        try:
            grasps = self.hypothesis_grasps(np.asarray(p_vt_C)[:, :3])
        except GraspProposalError:
            return target_C
        if not grasps:
            return target_C
        current = int(np.argmin([state_distance(g, target_C, mode="se3") for g in grasps]))
        for k in range(1, len(grasps)):
            g = grasps[(current + k) % len(grasps)]
            if quat_geodesic_angle(g.q, grasps[0].q) <= self.max_turn:
                return g
        return target_C


class AdaptThenSwitchCorrector:
    """`systems.grasp_refinement.Corrector`: the adapter's local correction first, then other hypotheses.

    The first `local_corrections` corrections of an episode are `adapter`'s (the paper's diffusion adapter:
    a small move from the grasp at hand); after them each predicted failure re-grasps at the next contact
    hypothesis (`NextHypothesisCorrector`: the one after the hypothesis nearest the current target, so the
    first switch leaves the adapted first grasp for the second hypothesis). The loop passes `iteration`.
    """

    def __init__(self, adapter, switch: NextHypothesisCorrector, *, local_corrections: int = 1):
        if local_corrections < 0:
            raise ValueError(f"AdaptThenSwitchCorrector: local_corrections must be >= 0, got {local_corrections}")
        self.adapter, self.switch, self.local_corrections = adapter, switch, int(local_corrections)

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        """The adapter's correction while `iteration` < `local_corrections`, else the next hypothesis."""
        corrector = self.adapter if iteration < self.local_corrections else self.switch
        return corrector.propose(p_vt_C, hand_cloud_C, state_C, target_C, iteration=iteration)
