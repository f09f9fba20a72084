"""LeafSystem wrapper of the heuristic grasp proposer (the station's non-learned baseline)."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.state import STATE_DIM
from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicConfig, HeuristicGraspProposer
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache

__all__ = ["HeuristicGraspProposerSystem"]


class HeuristicGraspProposerSystem(LeafSystem):
    """Proposes a grasp from the object point cloud.

    .. pydrake_system::

        name: HeuristicGraspProposerSystem
        input_ports:
        - object.point_cloud
        output_ports:
        - target_grasp
        - proposal.error

    Input ports:
      object.point_cloud: PointCloud (world frame).
    Output ports:
      target_grasp: s_g (29), world frame. If no grasp is found the output is NaN, which the sequencer
        reports as a planning failure.
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).
    The proposal is a cache entry of the Context that depends on the cloud only.
    """

    def __init__(self, *, table_top_z: float, config: HeuristicConfig | None = None):
        super().__init__()
        self._proposer = HeuristicGraspProposer(table_top_z=table_top_z, config=config)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
        self._outcome = declare_outcome_cache(
            self, "heuristic proposal", (self._cloud,),
            lambda c: self._proposer.propose(self._cloud.Eval(c).xyzs().T).to_vector(),
            lambda: np.full(STATE_DIM, np.nan), errors=(GraspProposalError,))
        ticket = {self._outcome.ticket()}
        self._out = self.DeclareVectorOutputPort(
            "target_grasp", STATE_DIM, lambda c, out: out.SetFromVector(self._outcome.Eval(c).value),
            prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "proposal.error", self._outcome)

    def get_point_cloud_input_port(self):
        return self._cloud

    def get_target_output_port(self):
        return self._out

    def get_error_output_port(self):
        return self._error_out
