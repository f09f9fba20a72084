"""LeafSystem wrapper of the grasp-conditioned contact map: the map a given grasp is predicted to leave.

`models.contact_map.ContactMapModel(condition_on_grasp=True)` (`python -m adadex_drake.train grasp_cmap`)
sees the object cloud and the pads of a grasp and labels the points that grasp's pads will touch: one
unimodal map per grasp, closer to the measured maps than the pads' own neighbourhoods
(`benchmarks/contact_map_quality.py`, docs/first_grasp.md). In `LearnedGraspProposer` it labels the chosen
first grasp's map, the one MeshCat draws.
"""

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import BasicVector, LeafSystem

from adadex_drake.hand.state import STATE_DIM
from adadex_drake.models.common import NUM_CLASSES
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, object_cloud_arrays, state_to_C
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["GraspContactMapSystem"]


class GraspContactMapSystem(LeafSystem):
    """Predicts which pad each cloud point will touch when the hand closes at a grasp.

    .. pydrake_system::

        name: GraspContactMapSystem
        input_ports:
        - object.point_cloud
        - grasp
        output_ports:
        - contact_map.labels
        - contact_map.probabilities
        - contact_map.error

    Input ports:
      object.point_cloud: PointCloud (world frame, xyz + rgb), N points.
      grasp: (29) the grasp s [p_WP (m), q_WP wxyz, j (rad)] in the world frame, pre-squeeze (a proposer's
        target_grasp); NaN when there is none.
    Output ports:
      contact_map.labels: AbstractValue numpy int64 (N,): pad ids 0 none, 1 FF, 2 MF, 3 RF, 4 LF, 5 TH,
        6 palm, the model's labels at its contact threshold (`ContactMapModel.predict`); all 0 when there
        is no grasp or the cloud is unusable.
      contact_map.probabilities: AbstractValue numpy float32 (N, 7), the model's softmax ((0, 7) then).
      contact_map.error: AbstractValue str: why there is no map ("" when there is one).

    The model runs in frame C (the cloud's centroid, world axes), the frame of the attempt store it was
    trained on. The prediction is a cache entry of the Context that depends on the two inputs only.
    """

    def __init__(self, model: torch.nn.Module):
        """
        Args:
          model: a grasp-conditioned `ContactMapModel` (``condition_on_grasp=True``), put in eval mode.
        """
        super().__init__()
        if not getattr(model, "condition_on_grasp", False):
            raise ValueError("GraspContactMapSystem needs a grasp-conditioned contact map "
                             "(ContactMapModel(condition_on_grasp=True), `train grasp_cmap`)")
        self.model = model.eval()
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._grasp = self.DeclareVectorInputPort("grasp", BasicVector(STATE_DIM))
        self._outcome = declare_outcome_cache(
            self, "grasp contact map", (self._cloud, self._grasp), self.predict_in_context,
            lambda: (np.zeros(0, dtype=np.int64), np.zeros((0, NUM_CLASSES), dtype=np.float32)))
        ticket = {self._outcome.ticket()}
        self._labels_out = self.DeclareAbstractOutputPort(
            "contact_map.labels", lambda: AbstractValue.Make(np.zeros(0, dtype=np.int64)),
            self._calc_labels, prerequisites_of_calc=ticket)
        self._probs_out = self.DeclareAbstractOutputPort(
            "contact_map.probabilities", lambda: AbstractValue.Make(np.zeros((0, NUM_CLASSES), dtype=np.float32)),
            lambda c, out: out.set_value(self._outcome.Eval(c).value[1].copy()), prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "contact_map.error", self._outcome)

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_grasp_input_port(self):
        return self._grasp

    def get_labels_output_port(self):
        return self._labels_out

    def get_probabilities_output_port(self):
        return self._probs_out

    def get_error_output_port(self):
        return self._error_out

    # ---- computation --------------------------------------------------------------------------------
    def predict(self, xyz_W: np.ndarray, rgb: np.ndarray, grasp_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels (N,) int64, probabilities (N, 7) float32) for a cloud (N, 3) + colours (N, 3) in W and a
        grasp (29,) in W. Raises ValueError for a non-finite grasp."""
        grasp_W = np.asarray(grasp_W, dtype=float)
        if grasp_W.shape != (STATE_DIM,) or not np.all(np.isfinite(grasp_W)):
            raise ValueError("no grasp (the grasp input is NaN or not 29 values)")
        p_WC = cloud_frame(xyz_W)
        p_obj = np.concatenate([cloud_to_C(xyz_W, p_WC), rgb], axis=1)
        s_C = state_to_C(grasp_W, p_WC).to_vector()
        labels, probs = self.model.predict(torch.as_tensor(p_obj, dtype=torch.float32)[None],
                                           torch.as_tensor(s_C, dtype=torch.float32)[None])
        return labels[0].numpy().astype(np.int64), probs[0].numpy().astype(np.float32)

    def predict_in_context(self, context) -> tuple[np.ndarray, np.ndarray]:
        xyz, rgb = object_cloud_arrays(self._cloud.Eval(context))
        return self.predict(xyz, rgb, self._grasp.Eval(context))

    def _calc_labels(self, context, output):
        outcome = self._outcome.Eval(context)
        labels = outcome.value[0]
        if outcome.error:  # no map: every point of the cloud unlabelled (the display's length)
            cloud = self._cloud.Eval(context)
            labels = np.zeros(cloud.size() if cloud.has_xyzs() else 0, dtype=np.int64)
        output.set_value(labels.copy())
