"""LeafSystem wrapper of the grasp adapter g_phi (paper Sec. 3.5): a new grasp target from a failed one."""

import numpy as np
import torch

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import CORRECTION_DIM, STATE_DIM, HandState
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.grasp_classifier_system import VisuoTactileInputs
from adadex_drake.systems.object_frame import content_digest, state_from_C, state_to_C

__all__ = ["CORRECTION_TARGETS", "AdapterCorrector", "GraspAdapterSystem", "as_corrector"]

CORRECTION_TARGETS = ("target", "state")


class AdapterCorrector:
    """A `Corrector` (see `adadex_drake.systems.grasp_refinement`) around a `GraspAdapter`.

    The model is conditioned on (P_vt, measured state s^f) as in training; its sampled Δs (frame C) is
    applied to the commanded grasp (``correction_target="target"``: the models are trained on corrections
    between commanded grasps, `target_correction`) or to the measured state (``"state"``), clamped to the
    joint limits. Sampling is seeded from ``seed`` and a digest of the inputs, so the same observation
    always gives the same correction and different observations (iterations) different noise
    (`correction` gives the Δs that `propose` applies).
    """

    def __init__(self, model: torch.nn.Module, *, seed: int = 0, correction_target: str = "target",
                 num_steps: int | None = None, spec: HandSpec | None = None):
        if correction_target not in CORRECTION_TARGETS:
            raise ValueError(f"correction_target must be one of {CORRECTION_TARGETS}, got {correction_target!r}")
        self.model = model.eval()
        self.seed = int(seed)
        self.correction_target = correction_target
        self.num_steps = num_steps
        self.spec = spec or shadow_hand_spec()

    def sample_correction(self, p_vt_C: np.ndarray, state_C: HandState, *, key: int,
                          target_C: HandState | None = None) -> np.ndarray:
        """Δs (28) for P_vt (N, 13), the measured state and the commanded grasp in C; ``key`` seeds the noise."""
        g = torch.Generator().manual_seed(
            content_digest(np.array([self.seed], dtype=np.int64), np.array([key], dtype=np.uint64)) >> 1)
        delta = self.model.sample(torch.as_tensor(p_vt_C, dtype=torch.float32)[None],
                                  torch.as_tensor(state_C.to_vector(), dtype=torch.float32)[None],
                                  num_samples=1, num_steps=self.num_steps, generator=g,
                                  target=None if target_C is None else
                                  torch.as_tensor(target_C.to_vector(), dtype=torch.float32)[None])
        delta = delta.reshape(-1).double().cpu().numpy()
        if delta.shape != (CORRECTION_DIM,) or not np.all(np.isfinite(delta)):
            raise ValueError(f"the adapter returned a bad correction (shape {delta.shape}, finite "
                             f"{bool(np.all(np.isfinite(delta)))})")
        return delta

    def correction(self, p_vt_C: np.ndarray, state_C: HandState, target_C: HandState) -> np.ndarray:
        """Δs (28) for this observation (C), its noise seeded from the inputs' digest."""
        key = content_digest(p_vt_C, state_C.to_vector(), target_C.to_vector())
        return self.sample_correction(p_vt_C, state_C, key=key, target_C=target_C)

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        """The next grasp target in C."""
        delta = self.correction(p_vt_C, state_C, target_C)
        base = target_C if self.correction_target == "target" else state_C
        return base.apply_correction(delta, self.spec)


def as_corrector(corrector_or_model, *, seed: int = 0, correction_target: str = "target"):
    """A Corrector as it is, an adapter model (``sample``) wrapped in `AdapterCorrector`."""
    if hasattr(corrector_or_model, "propose"):
        return corrector_or_model
    if hasattr(corrector_or_model, "sample"):
        return AdapterCorrector(corrector_or_model, seed=seed, correction_target=correction_target)
    raise TypeError(f"{type(corrector_or_model).__name__} is neither a Corrector (propose(p_vt_C, hand_cloud_C, "
                    "state_C, target_C)) nor an adapter model (sample)")


class GraspAdapterSystem(VisuoTactileInputs):
    """Proposes a corrected grasp target from the observation of a failing grasp.

    .. pydrake_system::

        name: GraspAdapterSystem
        input_ports:
        - object.point_cloud
        - tactile.in_contact
        - tactile.intensity
        - tactile.contact_points_W
        - hand.point_cloud
        - hand.state_estimated
        - grasp.current_target
        output_ports:
        - adapter.new_target
        - adapter.error

    Input ports: those of `VisuoTactileInputs` (object.point_cloud, tactile.in_contact, tactile.intensity,
      tactile.contact_points_W, hand.point_cloud, hand.state_estimated), world frame, and
      grasp.current_target: (29) the grasp being executed (the sequencer's target), world frame.
    Output ports:
      adapter.new_target: (29) the corrected target, world frame; NaN on malformed inputs or a model
        failure (`adapter.error` says why).
      adapter.error: AbstractValue str: why there is no new target ("" when there is one).

    Everything is computed in frame C (`visuo_tactile_in_C`, the training records' frame) and the result
    converted back to W. Deterministic for the same context: the sampling seed is derived from ``seed``
    and the inputs' contents (see `AdapterCorrector`); the new target is a cache entry of the Context that
    depends on the seven inputs only.
    """

    def __init__(self, model, mapping_radius: float = TactileConfig().mapping_radius, seed: int = 0,
                 correction_target: str = "target"):
        """
        Args:
          model: a `GraspAdapter` (eval mode is set here), or any `Corrector`.
          mapping_radius: m, P_vt's mapping radius (the scenario's ``tactile.mapping_radius``).
          seed: seed of the diffusion sampling.
          correction_target: "target" (Δs applied to the current target) or "state" (to the measured state).
        """
        super().__init__(mapping_radius)
        if correction_target not in CORRECTION_TARGETS:
            raise ValueError(f"correction_target must be one of {CORRECTION_TARGETS}, got {correction_target!r}")
        self.corrector = as_corrector(model, seed=seed, correction_target=correction_target)
        self._current = self.DeclareVectorInputPort("grasp.current_target", STATE_DIM)
        self._outcome = declare_outcome_cache(
            self, "adapter new target", (*self.visuo_tactile_input_ports(), self._current), self._compute_new_target,
            lambda: np.full(STATE_DIM, np.nan))
        ticket = {self._outcome.ticket()}
        self._new_out = self.DeclareVectorOutputPort(
            "adapter.new_target", STATE_DIM, lambda c, out: out.SetFromVector(self._outcome.Eval(c).value),
            prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "adapter.error", self._outcome)

    def get_current_target_input_port(self):
        return self._current

    def get_new_target_output_port(self):
        return self._new_out

    def get_error_output_port(self):
        return self._error_out

    def _compute_new_target(self, context) -> np.ndarray:
        obs = self.observation(context)
        target_W = np.asarray(self._current.Eval(context), dtype=np.float64).copy()
        target_C = state_to_C(target_W, obs.p_WC)
        new_C = self.corrector.propose(obs.p_vt, obs.hand_cloud, obs.state, target_C)
        return state_from_C(new_C, obs.p_WC).to_vector()
