"""LeafSystem wrapper of the grasp classifier f_theta (paper Sec. 3.4): P(success | P_vt, hand cloud, s).

Also home of `VisuoTactileInputs`, the base of every system that reads the visuo-tactile observation (the
classifier, the adapter and `GraspRefinement`): the six input ports and their conversion to frame C, the
same for all of them and the same as the training data's (`adadex_drake.data.executor`).
"""

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.object_frame import (
    VisuoTactileObservation,
    object_cloud_arrays,
    visuo_tactile_in_C,
)
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["ClassifierJudge", "GraspClassifierSystem", "VisuoTactileInputs", "as_judge"]


class ClassifierJudge:
    """A `Judge` (see `adadex_drake.systems.grasp_refinement`) around a `GraspClassifier`."""

    def __init__(self, model: torch.nn.Module):
        self.model = model.eval()

    def probability(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState) -> float:
        """P(success) in [0, 1] of the grasp observed as P_vt (N, 13), hand cloud (M, 4) and state, all in C."""
        with torch.no_grad():
            y = self.model.predict_proba(torch.as_tensor(p_vt_C, dtype=torch.float32)[None],
                                         torch.as_tensor(hand_cloud_C, dtype=torch.float32)[None],
                                         torch.as_tensor(state_C.to_vector(), dtype=torch.float32)[None])
        return float(y.reshape(-1)[0])


def as_judge(judge_or_model):
    """A Judge as it is, a classifier model (``predict_proba``) wrapped in `ClassifierJudge`."""
    if hasattr(judge_or_model, "probability"):
        return judge_or_model
    if hasattr(judge_or_model, "predict_proba"):
        return ClassifierJudge(judge_or_model)
    raise TypeError(f"{type(judge_or_model).__name__} is neither a Judge (probability(p_vt_C, hand_cloud_C, "
                    "state_C)) nor a classifier model (predict_proba)")


class VisuoTactileInputs(LeafSystem):
    """Base class: declares the visuo-tactile input ports and builds the observation in frame C.

    .. pydrake_system::

        name: VisuoTactileInputs
        input_ports:
        - object.point_cloud
        - tactile.in_contact
        - tactile.intensity
        - tactile.contact_points_W
        - hand.point_cloud
        - hand.state_estimated

    Input ports (world frame W):
      object.point_cloud: PointCloud xyz + rgb; its centroid is the origin of C.
      tactile.in_contact: (6) 0/1 per pad (FF MF RF LF TH palm).
      tactile.intensity: (6) in [0, 1].
      tactile.contact_points_W: (18) pad-major contact points, m (read for pads in contact only).
      hand.point_cloud: AbstractValue numpy (M, 4) [x y z in W, part id 1..6].
      hand.state_estimated: (29) the measured hand state s = [p_WP, q_WP (w x y z), j].
    """

    def __init__(self, mapping_radius: float):
        super().__init__()
        TactileConfig(mapping_radius=float(mapping_radius))  # validates the radius
        self.mapping_radius = float(mapping_radius)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._in_contact = self.DeclareVectorInputPort("tactile.in_contact", NUM_PADS)
        self._intensity = self.DeclareVectorInputPort("tactile.intensity", NUM_PADS)
        self._contact_points = self.DeclareVectorInputPort("tactile.contact_points_W", 3 * NUM_PADS)
        self._hand_cloud = self.DeclareAbstractInputPort("hand.point_cloud",
                                                         AbstractValue.Make(np.zeros((0, 4), dtype=np.float32)))
        self._measured = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_in_contact_input_port(self):
        return self._in_contact

    def get_intensity_input_port(self):
        return self._intensity

    def get_contact_points_input_port(self):
        return self._contact_points

    def get_hand_point_cloud_input_port(self):
        return self._hand_cloud

    def get_measured_state_input_port(self):
        return self._measured

    def visuo_tactile_input_ports(self) -> tuple:
        """The six input ports the observation is made of."""
        return (self._cloud, self._in_contact, self._intensity, self._contact_points, self._hand_cloud,
                self._measured)

    # ---- observation --------------------------------------------------------------------------------
    def read_object_cloud(self, context) -> tuple[np.ndarray, np.ndarray]:
        """(xyz_W (N, 3), rgb (N, 3)) of the object cloud input; ValueError if it is empty or non-finite."""
        return object_cloud_arrays(self._cloud.Eval(context))

    def _tactile_vectors(self, context):
        return (np.asarray(self._in_contact.Eval(context), dtype=np.float64).copy(),
                np.asarray(self._intensity.Eval(context), dtype=np.float64).copy(),
                np.asarray(self._contact_points.Eval(context), dtype=np.float64).copy(),
                np.asarray(self._hand_cloud.Eval(context), dtype=np.float64).copy(),
                np.asarray(self._measured.Eval(context), dtype=np.float64).copy())

    def observation(self, context, cloud: tuple[np.ndarray, np.ndarray] | None = None) -> VisuoTactileObservation:
        """P_vt, hand cloud and measured state in C, from the inputs (or from ``cloud`` = (xyz_W, rgb)).

        Raises ValueError on malformed inputs.
        """
        xyz, rgb = cloud if cloud is not None else self.read_object_cloud(context)
        in_contact, intensity, points, hand, state = self._tactile_vectors(context)
        return visuo_tactile_in_C(xyz, rgb, in_contact, intensity, points, hand, state, self.mapping_radius)


class GraspClassifierSystem(VisuoTactileInputs):
    """Predicts whether the current grasp will hold when lifted.

    .. pydrake_system::

        name: GraspClassifierSystem
        input_ports:
        - object.point_cloud
        - tactile.in_contact
        - tactile.intensity
        - tactile.contact_points_W
        - hand.point_cloud
        - hand.state_estimated
        output_ports:
        - classifier.probability
        - classifier.error

    Input ports: those of `VisuoTactileInputs` (object.point_cloud, tactile.in_contact, tactile.intensity,
      tactile.contact_points_W, hand.point_cloud, hand.state_estimated), world frame.
    Output ports:
      classifier.probability: (1) P(success) in [0, 1]; NaN when the inputs are malformed or the model
        fails (`classifier.error` says why).
      classifier.error: AbstractValue str: why there is no probability ("" when there is one).

    The observation is expressed in frame C exactly as the training records are (`visuo_tactile_in_C`).
    Pull-based; the probability is a cache entry of the Context that depends on the six inputs only. Note
    that C is the centroid of the *connected* cloud:
    feed the cloud seen at rest (as the data engine does), not one re-rendered with the hand in view.
    """

    def __init__(self, model, mapping_radius: float = TactileConfig().mapping_radius):
        """
        Args:
          model: a `GraspClassifier` (eval mode is set here), or any `Judge` (``probability(p_vt_C,
            hand_cloud_C, state_C) -> float``).
          mapping_radius: m, P_vt's mapping radius: the scenario's ``tactile.mapping_radius`` (that of the data).
        """
        super().__init__(mapping_radius)
        self.judge = as_judge(model)
        self._outcome = declare_outcome_cache(self, "classifier probability", self.visuo_tactile_input_ports(),
                                              self._compute_probability, lambda: np.nan)
        ticket = {self._outcome.ticket()}
        self._prob_out = self.DeclareVectorOutputPort(
            "classifier.probability", 1, lambda c, out: out.SetAtIndex(0, self._outcome.Eval(c).value),
            prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "classifier.error", self._outcome)

    def get_probability_output_port(self):
        return self._prob_out

    def get_error_output_port(self):
        return self._error_out

    def _compute_probability(self, context) -> float:
        obs = self.observation(context)
        y = float(self.judge.probability(obs.p_vt, obs.hand_cloud, obs.state))
        if not 0.0 <= y <= 1.0:
            raise ValueError(f"the classifier returned {y}, not a probability")
        return y
