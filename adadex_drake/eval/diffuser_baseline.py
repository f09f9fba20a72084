"""The DexDiffuser baselines' pieces (paper, Baselines): a diffusion grasp proposer and its evaluator loop.

- `DiffuserGraspProposer` (methods ``diffuser`` and ``diffuser-vt``): samples N grasps from the BPS-conditioned
  diffusion model (`adadex_drake.models.diffuser.BPSGraspDiffuser`) for the perceived cloud, scores them with
  the vision-only evaluator and proposes the best. ``diffuser`` runs it open loop.
- `EvaluatorJudge` and `EvaluatorGradientCorrector` (method ``diffuser-vt``): DexDiffuser-VT's closed loop in
  `adadex_drake.systems.grasp_refinement.GraspRefinement`. The judge is the visuo-tactile evaluator
  (BPS of the cloud, the hand state and the tactile vector recovered from P_vt); the corrector refines the
  grasp by gradient ascent of the same evaluator's log-probability of success with respect to the grasp
  (DexDiffuser's evaluator-guided refinement), a few bounded steps, applied with
  `HandState.apply_correction` (joint limits clamped).

The BPS encoding is global (one distance per basis point), so none of these pieces sees where on the object
the hand touches beyond the tactile vector: the paper's point about this baseline.

Frames: the proposer reads the cloud in W and works in C (`adadex_drake.systems.object_frame`); every
Judge / Corrector argument and result is in C, as in `adadex_drake.systems.grasp_refinement`.
"""

from __future__ import annotations

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import CORRECTION_DIM, STATE_DIM, HandState
from adadex_drake.models.bps import tactile_features
from adadex_drake.models.state_torch import apply_correction_torch
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, object_cloud_arrays, state_from_C
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["DiffuserGraspProposer", "EvaluatorGradientCorrector", "EvaluatorJudge"]


def _cloud_tensor(xyz_C: np.ndarray) -> torch.Tensor:
    xyz = np.asarray(xyz_C, dtype=np.float32)
    if xyz.ndim != 2 or xyz.shape[1] < 3 or len(xyz) == 0:
        raise ValueError(f"the object cloud must be a non-empty (N, 3+) array in C, got shape {xyz.shape}")
    if not np.all(np.isfinite(xyz[:, :3])):
        raise ValueError("the object cloud has non-finite (NaN/inf) points")
    return torch.from_numpy(np.ascontiguousarray(xyz[:, :3]))[None]


class DiffuserGraspProposer(LeafSystem):
    """DexDiffuser's proposer: N diffusion samples for the perceived cloud, the evaluator's best.

    .. pydrake_system::

        name: DiffuserGraspProposer
        input_ports:
        - object.point_cloud
        output_ports:
        - target_grasp
        - grasp_candidates
        - grasp_scores
        - proposal.error

    Input ports:
      object.point_cloud: PointCloud (world frame, xyz [+ rgb]; only xyz is read).
    Output ports:
      target_grasp: (29) WORLD frame: the sample with the highest evaluator probability (the first sample
        without an evaluator); clamped to the joint limits, unit quaternion. NaN when the cloud is unusable or
        the model fails (`proposal.error` says why; the sequencer reports a planning failure).
      grasp_candidates: AbstractValue numpy float64 (N, 29), every sample, world frame ((0, 29) on failure).
      grasp_scores: AbstractValue numpy float64 (N,), the evaluator's P(success) of each sample (NaN without
        an evaluator; (0,) on failure).
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).

    Frame C is the perceived cloud's centroid (axes of W); the samples are drawn in C from a torch generator
    seeded with ``seed`` for every new cloud, so the same cloud and seed give the same grasps. The result is a
    cache entry of the Context that depends on the cloud only.
    """

    def __init__(self, diffuser, evaluator=None, *, num_samples: int = 16, seed: int = 0,
                 spec: HandSpec | None = None):
        """
        Args:
          diffuser: a `BPSGraspDiffuser` (put in eval mode here).
          evaluator: a vision-only `BPSGraspEvaluator` (``tactile=False``) ranking the samples, or None.
          num_samples: N >= 1 samples per cloud.
          seed: seed of the samples' initial noise.
          spec: hand whose joint limits clamp the output (default ShadowHand).
        """
        super().__init__()
        if num_samples < 1:
            raise ValueError(f"DiffuserGraspProposer: num_samples must be >= 1, got {num_samples}")
        if evaluator is not None and getattr(evaluator, "tactile", False):
            raise ValueError("DiffuserGraspProposer: the proposals are scored before anything touches the object: "
                             "give a vision-only evaluator (tactile=False)")
        self.diffuser = diffuser.eval()
        self.evaluator = evaluator.eval() if evaluator is not None else None
        self.num_samples = int(num_samples)
        self.seed = int(seed)
        self.spec = spec or shadow_hand_spec()
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._outcome = declare_outcome_cache(
            self, "diffuser samples", (self._cloud,),
            lambda c: self.propose(object_cloud_arrays(self._cloud.Eval(c))[0]),
            lambda: (np.zeros((0, STATE_DIM)), np.zeros(0), -1))
        ticket = {self._outcome.ticket()}
        self._target_out = self.DeclareVectorOutputPort("target_grasp", STATE_DIM, self._calc_target,
                                                        prerequisites_of_calc=ticket)
        self._candidates_out = self.DeclareAbstractOutputPort(
            "grasp_candidates", lambda: AbstractValue.Make(np.zeros((0, STATE_DIM))),
            lambda context, out: out.set_value(self._outcome.Eval(context).value[0].copy()),
            prerequisites_of_calc=ticket)
        self._scores_out = self.DeclareAbstractOutputPort(
            "grasp_scores", lambda: AbstractValue.Make(np.zeros(0)),
            lambda context, out: out.set_value(self._outcome.Eval(context).value[1].copy()),
            prerequisites_of_calc=ticket)
        self._error_out = declare_error_output_port(self, "proposal.error", self._outcome)

    # ---- port getters -------------------------------------------------------------------------------
    def get_point_cloud_input_port(self):
        return self._cloud

    def get_target_output_port(self):
        return self._target_out

    def get_candidates_output_port(self):
        return self._candidates_out

    def get_scores_output_port(self):
        return self._scores_out

    def get_error_output_port(self):
        return self._error_out

    # ---- computation --------------------------------------------------------------------------------
    def propose(self, xyz_W: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
        """(candidates (N, 29) in W, scores (N,), index of the best) for a cloud (N_pts, 3) in W. Raises
        ValueError on a bad cloud or non-finite model output."""
        p_WC = cloud_frame(xyz_W)
        x = _cloud_tensor(cloud_to_C(xyz_W, p_WC))
        with torch.no_grad():
            g = torch.Generator().manual_seed(self.seed)
            s_C = self.diffuser.sample(self.diffuser.encode_cloud(x), self.num_samples, generator=g)[0]
            if self.evaluator is not None:
                scores = torch.sigmoid(self.evaluator(self.evaluator.encode_cloud(x).expand(len(s_C), -1), s_C))
                scores = scores.double().numpy()
            else:
                scores = np.full(len(s_C), np.nan)
        s_C = s_C.double().numpy()
        if not np.all(np.isfinite(s_C)):
            raise ValueError("the diffuser returned non-finite grasps")
        best = int(np.argmax(scores)) if self.evaluator is not None else 0
        cands = np.stack([state_from_C(s, p_WC).clamped(self.spec).to_vector() for s in s_C])
        return cands, scores, best

    def _calc_target(self, context, output):
        cands, _, best = self._outcome.Eval(context).value
        output.SetFromVector(cands[best] if len(cands) else np.full(STATE_DIM, np.nan))


class _EvaluatorInputs:
    """The evaluator's inputs from a Judge / Corrector call: BPS of P_vt's cloud, touch, the grasp."""

    def __init__(self, evaluator):
        if not getattr(evaluator, "tactile", False):
            raise ValueError("the DexDiffuser-VT judge and corrector need the visuo-tactile evaluator "
                             "(a BPSGraspEvaluator built with tactile=True: `train diffuser_evaluator_vt`)")
        self.evaluator = evaluator.eval()
        self.state_input = evaluator.config.get("state_input", "state")

    def inputs(self, p_vt_C: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        p = np.asarray(p_vt_C, dtype=np.float32)
        if p.ndim != 2 or p.shape[1] != 13:
            raise ValueError(f"P_vt must be (N, 13) [x y z r g b k c1..c6], got {p.shape}")
        with torch.no_grad():
            bps = self.evaluator.encode_cloud(_cloud_tensor(p[:, :3]))
        return bps, tactile_features(torch.from_numpy(p))[None]

    def grasp(self, state_C: HandState, target_C: HandState | None) -> HandState:
        """The grasp the evaluator was trained on: the measured state or the commanded target."""
        if self.state_input == "target":
            if target_C is None:
                raise ValueError("this evaluator scores the commanded grasp, which a Judge is not given: "
                                 "use one trained with state_input='state' (`train diffuser_evaluator_vt`)")
            return target_C
        return state_C


class EvaluatorJudge(_EvaluatorInputs):
    """`Judge` of DexDiffuser-VT: sigmoid(f(BPS(P_vt xyz), s_measured, tactile(P_vt))) in [0, 1]."""

    def probability(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState) -> float:
        bps, touch = self.inputs(p_vt_C)
        s = torch.from_numpy(self.grasp(state_C, None).to_vector().astype(np.float32))[None]
        with torch.no_grad():
            y = float(torch.sigmoid(self.evaluator(bps, s, touch))[0])
        if not np.isfinite(y):
            raise ValueError("the evaluator returned a non-finite probability")
        return y


class EvaluatorGradientCorrector(_EvaluatorInputs):
    """`Corrector` of DexDiffuser-VT: gradient ascent of log P(success) over the grasp, bounded steps.

    With s the evaluator's grasp input (the measured state for a ``state_input="state"`` evaluator) and the
    touch and cloud fixed, Δs (28: Δp m, Δω rad, Δj rad) starts at 0 and takes `steps` steps

        Δs_g <- Δs_g + step_g * ∇_g / ||∇_g||,   ∇ = ∂ log σ(f(BPS, s (+) Δs, touch)) / ∂Δs,

    for each group g (position, rotation, joints) with its own length (`position_step` m, `rotation_step`
    rad, `joint_step` rad), so one correction moves the palm at most steps * position_step. The result is the
    commanded grasp moved by the same Δs, ``target_C.apply_correction(Δs)`` (joints clamped to the limits),
    as the adapter's corrections are applied to the commanded grasp.
    """

    def __init__(self, evaluator, *, steps: int = 5, position_step: float = 0.005, rotation_step: float = 0.05,
                 joint_step: float = 0.05, spec: HandSpec | None = None):
        super().__init__(evaluator)
        if steps < 1 or min(position_step, rotation_step, joint_step) < 0:
            raise ValueError("EvaluatorGradientCorrector: steps must be >= 1 and the step lengths >= 0")
        self.steps = int(steps)
        self.step = (float(position_step), float(rotation_step), float(joint_step))
        self.spec = spec or shadow_hand_spec()

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        return target_C.apply_correction(self.ascend(p_vt_C, state_C, target_C)[0], self.spec)

    def ascend(self, p_vt_C: np.ndarray, state_C: HandState, target_C: HandState) -> tuple[np.ndarray, list]:
        """(the correction Δs (28), the evaluator's log p at each step and after the last) for this
        observation in C: `steps` normalised gradient steps per group (position, rotation, joints)."""
        bps, touch = self.inputs(p_vt_C)
        ev = self.evaluator
        base = torch.from_numpy(self.grasp(state_C, target_C).to_vector().astype(np.float32))[None]
        lower, upper = ev.state_norm.lower, ev.state_norm.upper
        delta = torch.zeros(1, CORRECTION_DIM)
        groups = ((0, 3, self.step[0]), (3, 6, self.step[1]), (6, CORRECTION_DIM, self.step[2]))
        logp = []
        for _ in range(self.steps):
            d = delta.clone().requires_grad_(True)
            lp = torch.nn.functional.logsigmoid(ev(bps, apply_correction_torch(base, d, lower, upper), touch)).sum()
            grad, = torch.autograd.grad(lp, d)
            logp.append(float(lp.detach()))
            for a, b, length in groups:
                n = grad[:, a:b].norm()
                if float(n) > 1e-12:
                    delta[:, a:b] += length * grad[:, a:b] / n
        with torch.no_grad():
            final = float(torch.nn.functional.logsigmoid(
                ev(bps, apply_correction_torch(base, delta, lower, upper), touch)).sum())
        ds = delta[0].double().numpy()
        if not np.all(np.isfinite(ds)):
            raise ValueError("the evaluator's gradient is not finite")
        return ds, logp + [final]
