"""LeafSystem wrapper of `planning.map_grasp.MapGraspProposer`: the pose read off the contact map by IK.

The proposal is a Drake cache entry that depends only on the three inputs, so it is computed once per new
cloud / map / coarse grasps and lives in the Context (two contexts of one diagram never share it).
"""

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem, ValueProducer

from adadex_drake.hand.state import STATE_DIM
from adadex_drake.models.common import NUM_CLASSES
from adadex_drake.planning.map_grasp import MapGraspConfig, MapGraspProposal, MapGraspProposer
from adadex_drake.systems.object_frame import object_cloud_arrays
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["MapGraspDecoderSystem"]


def _empty_proposal(n: int = 0, error: str = "") -> MapGraspProposal:
    return MapGraspProposal(np.zeros((0, STATE_DIM)), np.zeros(0), (), np.zeros(n, np.int64),
                            (error,) if error else ())


class MapGraspDecoderSystem(LeafSystem):
    """The first grasp decoded from the contact map (and coarse grasps) by IK, candidates ranked by the map.

    .. pydrake_system::

        name: MapGraspDecoderSystem
        input_ports:
        - object.point_cloud
        - contact_map.probabilities
        - coarse_grasps
        output_ports:
        - target_grasp
        - grasp_candidates
        - contact_map.labels
        - proposal.error
        - proposal

    Input ports:
      object.point_cloud: PointCloud (world frame, xyz + rgb), N points.
      contact_map.probabilities: AbstractValue numpy (N, 7): per-point pad probabilities
        (`ContactMapGenerator`).
      coarse_grasps: AbstractValue numpy (K, 29): coarse grasps in W (`GraspPoseGeneratorSystem`'s
        grasp_candidates); (0, 29) is allowed (only the hypotheses then).
    Output ports:
      target_grasp: the best grasp (29), W; NaN when there is none (the sequencer reports a planning
        failure).
      grasp_candidates: AbstractValue numpy (K', 29), every decoded grasp, best first.
      contact_map.labels: AbstractValue numpy int64 (N,): the best grasp's contact map (one region per pad).
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).
      proposal: AbstractValue `MapGraspProposal`: every candidate with its source and map score.
    """

    def __init__(self, *, table_top_z: float, config: MapGraspConfig | None = None):
        super().__init__()
        self._proposer = MapGraspProposer(table_top_z=table_top_z, config=config)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._probs = self.DeclareAbstractInputPort(
            "contact_map.probabilities", AbstractValue.Make(np.zeros((0, NUM_CLASSES), dtype=np.float32)))
        self._coarse = self.DeclareAbstractInputPort("coarse_grasps", AbstractValue.Make(np.zeros((0, STATE_DIM))))
        inputs = {self.input_port_ticket(p.get_index()) for p in (self._cloud, self._probs, self._coarse)}
        self._proposal = self.DeclareCacheEntry(
            "map grasp proposal",
            ValueProducer(allocate=Value[object](_empty_proposal()).Clone, calc=self._calc_proposal),
            inputs)
        ticket = {self._proposal.ticket()}
        self._target_out = self.DeclareVectorOutputPort("target_grasp", STATE_DIM, self._calc_target,
                                                        prerequisites_of_calc=ticket)
        self._candidates_out = self.DeclareAbstractOutputPort(
            "grasp_candidates", lambda: AbstractValue.Make(np.zeros((0, STATE_DIM))),
            lambda c, out: out.set_value(self.proposal(c).states_W.copy()), prerequisites_of_calc=ticket)
        self._labels_out = self.DeclareAbstractOutputPort(
            "contact_map.labels", lambda: AbstractValue.Make(np.zeros(0, dtype=np.int64)),
            lambda c, out: out.set_value(self.proposal(c).labels.copy()), prerequisites_of_calc=ticket)
        self._error_out = self.DeclareAbstractOutputPort(
            "proposal.error", lambda: AbstractValue.Make(""), self._calc_error, prerequisites_of_calc=ticket)
        self._proposal_out = self.DeclareAbstractOutputPort(
            "proposal", lambda: AbstractValue.Make(_empty_proposal()),
            lambda c, out: out.set_value(self.proposal(c)), prerequisites_of_calc=ticket)

    @property
    def config(self) -> MapGraspConfig:
        return self._proposer.config

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_probabilities_input_port(self):
        return self._probs

    def get_coarse_grasps_input_port(self):
        return self._coarse

    def get_target_output_port(self):
        return self._target_out

    def get_candidates_output_port(self):
        return self._candidates_out

    def get_labels_output_port(self):
        return self._labels_out

    def get_error_output_port(self):
        return self._error_out

    def get_proposal_output_port(self):
        return self._proposal_out

    # ---- computation --------------------------------------------------------------------------------
    def proposal(self, context) -> MapGraspProposal:
        """The cached proposal of this context."""
        return self._proposal.Eval(context)

    def _calc_proposal(self, context, value):
        try:
            xyz, _ = object_cloud_arrays(self._cloud.Eval(context), min_points=16)
        except ValueError as e:
            value.set_value(_empty_proposal(0, f"MapGraspDecoderSystem: {e}"))
            return
        try:
            if not self._probs.HasValue(context):
                raise ValueError("input port contact_map.probabilities is not connected")
            coarse = np.asarray(self._coarse.Eval(context)) if self._coarse.HasValue(context) \
                else np.zeros((0, STATE_DIM))
            proposal = self._proposer.propose(xyz, np.asarray(self._probs.Eval(context)), coarse)
        except ValueError as e:
            proposal = _empty_proposal(len(xyz), f"MapGraspDecoderSystem: {e}")
        value.set_value(proposal)

    def _calc_target(self, context, output):
        states = self.proposal(context).states_W
        output.SetFromVector(states[0] if len(states) else np.full(STATE_DIM, np.nan))

    def _calc_error(self, context, output):
        p = self.proposal(context)
        output.set_value("" if len(p.states_W) else
                         ("; ".join(p.failures) or "MapGraspDecoderSystem: no candidate grasp"))
