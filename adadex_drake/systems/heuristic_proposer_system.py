"""LeafSystem wrapper of the heuristic grasp proposer (the station's non-learned baseline)."""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.state import STATE_DIM
from adadex_drake.planning.heuristic_proposer import GraspProposalError, HeuristicConfig, HeuristicGraspProposer


class HeuristicGraspProposerSystem(LeafSystem):
    """Proposes a grasp from the object point cloud.

    Input ports:
      object.point_cloud: PointCloud (world frame).
    Output ports:
      target_grasp: s_g (29), world frame. If no grasp is found the output is NaN, which the sequencer
        reports as a planning failure.
    The proposal is cached on the cloud's contents, so repeated evaluations cost nothing.
    """

    def __init__(self, *, table_top_z: float, config: HeuristicConfig | None = None):
        super().__init__()
        self._proposer = HeuristicGraspProposer(table_top_z=table_top_z, config=config)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
        self._out = self.DeclareVectorOutputPort("target_grasp", STATE_DIM, self._calc)
        self._cache_key = None
        self._cache_value = None
        self.last_error = ""

    def get_point_cloud_input_port(self):
        return self._cloud

    def get_target_output_port(self):
        return self._out

    def _calc(self, context, output):
        xyz = self._cloud.Eval(context).xyzs().T
        key = hash(np.ascontiguousarray(xyz).tobytes())
        if key != self._cache_key:
            try:
                self._cache_value = self._proposer.propose(xyz).to_vector()
                self.last_error = ""
            except GraspProposalError as e:
                self._cache_value = np.full(STATE_DIM, np.nan)
                self.last_error = str(e)
            self._cache_key = key
        output.SetFromVector(self._cache_value)
