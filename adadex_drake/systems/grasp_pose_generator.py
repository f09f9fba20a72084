"""LeafSystem wrapper of the grasp pose generator h'_psi2 (paper Sec. 3.3): (cloud, contact map) -> s0.

`GraspPoseGeneratorSystem` has the proposer contract of `HeuristicGraspProposerSystem` (an
`object.point_cloud` input, a `target_grasp` output: 29, world frame, NaN when there is no grasp) plus the
contact map input; `LearnedGraspProposer` is the diagram ContactMapGenerator -> GraspPoseGeneratorSystem
with exactly the heuristic's ports, so `MakeGraspPipeline(..., proposer=LearnedGraspProposer(...))` takes
it unchanged.
"""

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import Diagram, DiagramBuilder, LeafSystem

from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import STATE_DIM
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.contact_map_generator import ContactMapGenerator
from adadex_drake.systems.grasp_contact_map import GraspContactMapSystem
from adadex_drake.systems.map_grasp_decoder import MapGraspDecoderSystem
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, object_cloud_arrays, state_from_C
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["GraspPoseGeneratorSystem", "LearnedGraspProposer"]


class GraspPoseGeneratorSystem(LeafSystem):
    """Proposes the initial grasp s0 from the object cloud and its predicted contact map.

    .. pydrake_system::

        name: GraspPoseGeneratorSystem
        input_ports:
        - object.point_cloud
        - contact_map.labels
        output_ports:
        - target_grasp
        - grasp_candidates
        - proposal.error

    Input ports:
      object.point_cloud: PointCloud (world frame, xyz + rgb).
      contact_map.labels: AbstractValue numpy int (N,) pad ids per cloud point (`ContactMapGenerator`);
        not read (may stay unconnected) by a model built with ``use_contact_map=False``.
    Output ports:
      target_grasp: s0 (29), WORLD frame: the first candidate. NaN when the model fails or the inputs
        are bad; `proposal.error` then says why (the sequencer reports a NaN target as a planning failure).
      grasp_candidates: AbstractValue numpy float64 (K, 29), all candidates, world frame ((0, 29) on
        failure).
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).

    The model works in frame C (`adadex_drake.systems.object_frame`); its outputs are converted to W with
    p_WC. With ``num_candidates == 1`` the output is the model's deterministic grasp (`forward`; a CVAE
    decodes its prior mean). With ``num_candidates > 1`` (a CVAE only) K grasps are drawn by
    `GraspPoseGenerator.sample` from a torch generator seeded with ``seed`` for every new cloud, so the
    same cloud and seed give the same candidates. The candidates are a cache entry of the Context that
    depends on the two inputs only (`systems.cached_outcome`).
    """

    def __init__(self, model: torch.nn.Module, *, num_candidates: int = 1, seed: int = 0,
                 spec: HandSpec | None = None):
        """
        Args:
          model: a `GraspPoseGenerator` (put in eval mode here).
          num_candidates: K >= 1; K > 1 needs a stochastic model (``latent_dim > 0``).
          seed: seed of the candidates' latent draws.
          spec: hand whose joint limits clamp the output (default ShadowHand).
        """
        super().__init__()
        if num_candidates < 1:
            raise ValueError(f"GraspPoseGeneratorSystem: num_candidates must be >= 1, got {num_candidates}")
        if num_candidates > 1 and not getattr(model, "latent_dim", 0):
            raise ValueError("GraspPoseGeneratorSystem: num_candidates > 1 needs a stochastic pose generator "
                             "(built with latent_dim > 0)")
        self.model = model.eval()
        self.num_candidates = int(num_candidates)
        self.seed = int(seed)
        self.spec = spec or shadow_hand_spec()
        self._uses_map = bool(getattr(model, "num_map", 1))
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._labels = self.DeclareAbstractInputPort("contact_map.labels",
                                                     AbstractValue.Make(np.zeros(0, dtype=np.int64)))
        self._outcome = declare_outcome_cache(self, "pose generator candidates", (self._cloud, self._labels),
                                              self._compute_candidates, lambda: np.zeros((0, STATE_DIM)))
        ticket = {self._outcome.ticket()}
        self._target_out = self.DeclareVectorOutputPort("target_grasp", STATE_DIM, self._calc_target,
                                                        prerequisites_of_calc=ticket)
        self._candidates_out = self.DeclareAbstractOutputPort(
            "grasp_candidates", lambda: AbstractValue.Make(np.zeros((0, STATE_DIM))),
            lambda c, out: out.set_value(self._outcome.Eval(c).value.copy()), prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "proposal.error", self._outcome)

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_contact_map_input_port(self):
        return self._labels

    def get_target_output_port(self):
        return self._target_out

    def get_candidates_output_port(self):
        return self._candidates_out

    def get_error_output_port(self):
        return self._error_out

    # ---- computation --------------------------------------------------------------------------------
    def propose(self, xyz_W: np.ndarray, rgb: np.ndarray, labels: np.ndarray | None) -> np.ndarray:
        """The candidates (K, 29) in W for a cloud (N, 3) in W, rgb (N, 3) and labels (N,). Raises on error."""
        p_WC = cloud_frame(xyz_W)
        p_obj = torch.as_tensor(np.concatenate([cloud_to_C(xyz_W, p_WC), rgb], axis=1), dtype=torch.float32)[None]
        cmap = None
        if self._uses_map:
            labels = np.asarray(labels).reshape(-1)
            if labels.shape[0] != xyz_W.shape[0]:
                raise ValueError(f"the contact map has {labels.shape[0]} labels for {xyz_W.shape[0]} cloud points "
                                 "(is contact_map.labels computed from the same cloud?)")
            cmap = torch.as_tensor(labels.astype(np.int64))[None]
        with torch.no_grad():
            if self.num_candidates == 1:
                s_C = self.model(p_obj, cmap)[:1]
            else:
                g = torch.Generator().manual_seed(self.seed)
                s_C = self.model.sample(p_obj, cmap, self.num_candidates, generator=g)[0]
        s_C = s_C.double().cpu().numpy()
        if not np.all(np.isfinite(s_C)):
            raise ValueError("the pose generator returned non-finite grasps")
        return np.stack([state_from_C(s, p_WC).clamped(self.spec).to_vector() for s in s_C])

    def _compute_candidates(self, context) -> np.ndarray:
        xyz, rgb = object_cloud_arrays(self._cloud.Eval(context))
        labels = None
        if self._uses_map:
            if not self._labels.HasValue(context):
                raise ValueError("input port contact_map.labels is not connected")
            labels = np.asarray(self._labels.Eval(context))
        return self.propose(xyz, rgb, labels)

    def _calc_target(self, context, output):
        c = self._outcome.Eval(context).value
        output.SetFromVector(c[0] if len(c) else np.full(STATE_DIM, np.nan))


class LearnedGraspProposer(Diagram):
    """The learned proposer: ContactMapGenerator -> GraspPoseGeneratorSystem [-> MapGraspDecoderSystem].

    .. pydrake_system::

        name: LearnedGraspProposer
        input_ports:
        - object.point_cloud
        output_ports:
        - target_grasp
        - grasp_candidates
        - contact_map.labels
        - proposal.error
        - proposal (with the decoder)

    Without `decoder` (the paper's regression): the pose generator's grasp is the target. With a
    `MapGraspConfig`: the pose generator's grasps are coarse guesses, and `MapGraspDecoderSystem` reads
    the grasp off the contact map's probabilities by IK (candidates ranked by the map); with a
    `grasp_contact_map_model` too, `GraspContactMapSystem` then predicts the map the chosen grasp will
    leave (the exported contact_map.labels).

    Input ports:
      object.point_cloud: PointCloud (world frame).
    Output ports:
      target_grasp: s0 (29), world frame, NaN when there is none (`proposal.error` says why).
      grasp_candidates: AbstractValue numpy (K, 29), world frame.
      contact_map.labels: AbstractValue numpy int64 (N,), the contact map (the unconditional prediction's
        argmax; with the decoder, the chosen grasp's map: the grasp-conditioned model's prediction where
        there is one, else the unconditional map's regions around its pads), for display.
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).
      proposal: AbstractValue `MapGraspProposal` (ranked candidates, sources, scores), only with the decoder.
    """

    def __init__(self, contact_map_model: torch.nn.Module, pose_model: torch.nn.Module, *,
                 num_candidates: int = 1, seed: int = 0, spec: HandSpec | None = None,
                 decoder=None, table_top_z: float | None = None, grasp_contact_map_model=None):
        """
        Args:
          decoder: a `planning.map_grasp.MapGraspConfig`, or None (the regressed grasp).
          table_top_z: the table's height in W (m); needed with a decoder.
          grasp_contact_map_model: a grasp-conditioned `ContactMapModel` (`train grasp_cmap`), or None;
            used with a decoder only.
        """
        super().__init__()
        builder = DiagramBuilder()
        self.contact_map = builder.AddNamedSystem("contact_map", ContactMapGenerator(contact_map_model))
        self.pose_generator = builder.AddNamedSystem(
            "pose_generator", GraspPoseGeneratorSystem(pose_model, num_candidates=num_candidates, seed=seed,
                                                       spec=spec))
        builder.ExportInput(self.contact_map.get_point_cloud_input_port(), "object.point_cloud")
        builder.ConnectInput("object.point_cloud", self.pose_generator.get_point_cloud_input_port())
        builder.Connect(self.contact_map.get_labels_output_port(), self.pose_generator.get_contact_map_input_port())
        self.decoder = None
        if decoder is None:
            builder.ExportOutput(self.pose_generator.get_target_output_port(), "target_grasp")
            builder.ExportOutput(self.pose_generator.get_candidates_output_port(), "grasp_candidates")
            builder.ExportOutput(self.contact_map.get_labels_output_port(), "contact_map.labels")
            builder.ExportOutput(self.pose_generator.get_error_output_port(), "proposal.error")
        else:
            if table_top_z is None:
                raise ValueError("LearnedGraspProposer: a decoder needs table_top_z")
            self.decoder = builder.AddNamedSystem(
                "map_decoder", MapGraspDecoderSystem(table_top_z=table_top_z, config=decoder))
            builder.ConnectInput("object.point_cloud", self.decoder.get_point_cloud_input_port())
            builder.Connect(self.contact_map.get_probabilities_output_port(),
                            self.decoder.get_probabilities_input_port())
            builder.Connect(self.pose_generator.get_candidates_output_port(),
                            self.decoder.get_coarse_grasps_input_port())
            builder.ExportOutput(self.decoder.get_target_output_port(), "target_grasp")
            builder.ExportOutput(self.decoder.get_candidates_output_port(), "grasp_candidates")
            labels = self.decoder.get_labels_output_port()
            if grasp_contact_map_model is not None:
                touch = builder.AddNamedSystem("grasp_contact_map", GraspContactMapSystem(grasp_contact_map_model))
                builder.ConnectInput("object.point_cloud", touch.get_point_cloud_input_port())
                builder.Connect(self.decoder.get_target_output_port(), touch.get_grasp_input_port())
                labels = touch.get_labels_output_port()
            builder.ExportOutput(labels, "contact_map.labels")
            builder.ExportOutput(self.decoder.get_error_output_port(), "proposal.error")
            builder.ExportOutput(self.decoder.get_proposal_output_port(), "proposal")
        builder.BuildInto(self)
