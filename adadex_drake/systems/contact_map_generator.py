"""LeafSystem wrapper of the contact-map model h_psi1 (paper Sec. 3.3): object cloud -> per-point pad id."""

import numpy as np
import torch
from pydrake.common.value import AbstractValue, Value
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem, ValueProducer

from adadex_drake.models.common import NUM_CLASSES
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, object_cloud_arrays
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["ContactMapGenerator"]


class ContactMapGenerator(LeafSystem):
    """Predicts which hand part should touch each point of the object cloud.

    .. pydrake_system::

        name: ContactMapGenerator
        input_ports:
        - object.point_cloud
        output_ports:
        - contact_map.labels
        - contact_map.probabilities

    Input ports:
      object.point_cloud: PointCloud (world frame, xyz + rgb); N points, all finite.
    Output ports:
      contact_map.labels: AbstractValue numpy int64 (N,), pad ids 0 none, 1 FF, 2 MF, 3 RF, 4 LF, 5 TH,
        6 palm: the argmax of the model (row i is point i of the input cloud). A "w/o contact ID" model
        (2 classes) gives 0 / 1.
      contact_map.probabilities: AbstractValue numpy float32 (N, num_classes), the softmax.

    The model runs in frame C (`adadex_drake.systems.object_frame`: the cloud's centroid, world axes), the
    frame it was trained in. The prediction is a cache entry of the Context that depends on the cloud only,
    so both outputs cost one forward pass per cloud. An empty or non-finite cloud raises a ValueError naming the
    problem (this system has nothing meaningful to output); `GraspPoseGeneratorSystem` checks the cloud
    first and reports NaN instead.
    """

    def __init__(self, model: torch.nn.Module):
        """
        Args:
          model: a `ContactMapModel` (or any module with ``predict(p_obj (1, N, 6)) -> (labels, probs)``).
            Put in eval mode here: it is used for inference only.
        """
        super().__init__()
        self.model = model.eval()
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        empty = (np.zeros(0, dtype=np.int64), np.zeros((0, NUM_CLASSES), dtype=np.float32))
        self._prediction = self.DeclareCacheEntry(
            "contact map prediction", ValueProducer(allocate=Value[object](empty).Clone, calc=self._calc_prediction),
            {self.input_port_ticket(self._cloud.get_index())})
        ticket = {self._prediction.ticket()}
        self._labels_out = self.DeclareAbstractOutputPort(
            "contact_map.labels", lambda: AbstractValue.Make(np.zeros(0, dtype=np.int64)),
            lambda c, out: out.set_value(self._prediction.Eval(c)[0].copy()), prerequisites_of_calc=ticket)
        self._probs_out = self.DeclareAbstractOutputPort(
            "contact_map.probabilities", lambda: AbstractValue.Make(np.zeros((0, NUM_CLASSES), dtype=np.float32)),
            lambda c, out: out.set_value(self._prediction.Eval(c)[1].copy()), prerequisites_of_calc=ticket)

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_labels_output_port(self):
        return self._labels_out

    def get_probabilities_output_port(self):
        return self._probs_out

    # ---- computation --------------------------------------------------------------------------------
    def predict(self, xyz_W: np.ndarray, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(labels (N,) int64, probabilities (N, C) float32) for a cloud in W (one forward pass)."""
        p_obj = np.concatenate([cloud_to_C(xyz_W, cloud_frame(xyz_W)), rgb], axis=1)
        with torch.no_grad():
            labels, probs = self.model.predict(torch.as_tensor(p_obj, dtype=torch.float32)[None])
        return labels[0].cpu().numpy().astype(np.int64), probs[0].cpu().numpy().astype(np.float32)

    def _calc_prediction(self, context, value):
        try:
            xyz, rgb = object_cloud_arrays(self._cloud.Eval(context))
        except ValueError as e:
            raise ValueError(f"ContactMapGenerator: {e}") from None
        value.set_value(self.predict(xyz, rgb))
