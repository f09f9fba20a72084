"""The evaluation's baseline pieces: rule-based judge and corrector, resampling corrector, analytic proposer.

All of them plug into the pipeline the learned models use (`adadex_drake.diagrams.pipeline`), so a
baseline differs from AdaDexGrasp only in what it decides, never in how the grasp is executed:

- `ContactCountJudge` + `MoveCloserCorrector`: the paper's "Intuitive Closed-Loop" baseline, the rule
  "move closer when no contact is detected". The judge says success (1.0) iff at least two pads read
  contact and one of them is the thumb, else failure (0.0); the corrector flexes the finger of every pad
  that reads nothing by `flexion_step` rad on each of its flexion joints (`FLEXION_JOINTS`) and moves the
  palm `palm_step` (1 cm) towards the object cloud's centroid.
- `ResampleCorrector`: the "UniDexGrasp-CL" baseline's correction, a fresh grasp from the pose generator
  with no use of the failed attempt's touch (see the class for the deterministic-generator case).
- `AnalyticGraspProposer`: a proposer that runs the differentiable grasp synthesizer
  (`adadex_drake.data.synthesis`) on the convex hull of the *perceived* cloud: the robot never sees the
  true mesh. Open loop.
- `DenseTactileJudge` / `DenseTactileCorrector`: adapters that let the ``dense_tactile`` ablation's models
  read the 13-column P_vt the closed loop builds (see `dense_p_vt`).

Frames: every Judge / Corrector argument is in frame C (`adadex_drake.systems.object_frame`), as in
`adadex_drake.systems.grasp_refinement`.
"""

from __future__ import annotations

import numpy as np
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import NUM_PADS, HandSpec, shadow_hand_spec
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.systems.cached_outcome import declare_error_output_port, declare_outcome_cache
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, content_digest, object_cloud_arrays, state_from_C
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

__all__ = ["FLEXION_JOINTS", "THUMB_PAD", "AnalyticGraspProposer", "ContactCountJudge", "DenseTactileCorrector",
           "DenseTactileJudge", "MoveCloserCorrector", "ResampleCorrector", "dense_p_vt", "pads_in_contact"]

THUMB_PAD = 5  # pad id of the thumb (ids: 1 FF, 2 MF, 3 RF, 4 LF, 5 TH, 6 palm)

#: The joints that close each finger pad towards the palm (flexion), by pad id. For every one a positive
#: increment moves the pad along its outward normal (checked with the pad Jacobians of
#: `adadex_drake.planning.hand_kinematics.PadKinematics` at the open and the pre-shaped hand): J3 (MCP),
#: J2 and J1 of the fingers, THJ2 and THJ1 of the thumb (THJ4 / THJ3 swing the thumb sideways).
FLEXION_JOINTS: dict[int, tuple[str, ...]] = {
    1: ("FFJ3", "FFJ2", "FFJ1"),
    2: ("MFJ3", "MFJ2", "MFJ1"),
    3: ("RFJ3", "RFJ2", "RFJ1"),
    4: ("LFJ3", "LFJ2", "LFJ1"),
    5: ("THJ2", "THJ1"),
}


def pads_in_contact(p_vt_C: np.ndarray) -> np.ndarray:
    """(6,) bool: which pads (ids 1..6 at 0..5) read contact, from P_vt alone.

    A pad is in contact when some point carries its id in the k column, or when its intensity c_k is
    positive on a contact-labelled point (every point with k > 0 carries the full intensity vector, so a
    pad whose contact point lies farther than the mapping radius from every cloud point still counts).
    """
    p = np.asarray(p_vt_C, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 13:
        raise ValueError(f"P_vt must be (N, 13) [x y z r g b k c1..c6], got {p.shape}")
    k = np.rint(p[:, 6]).astype(int)
    active = np.zeros(NUM_PADS, dtype=bool)
    for pad in range(1, NUM_PADS + 1):
        active[pad - 1] = bool(np.any(k == pad))
    labelled = k > 0
    if labelled.any():
        active |= p[labelled, 7:13].max(axis=0) > 0.0
    return active


class ContactCountJudge:
    """Rule-based `Judge`: success iff >= `min_pads` pads read contact, the thumb among them (if required).

    Returns 1.0 or 0.0, so with the refinement's tau = 0.5 it lifts exactly when the rule holds.
    """

    def __init__(self, min_pads: int = 2, require_thumb: bool = True):
        if min_pads < 1:
            raise ValueError(f"ContactCountJudge: min_pads must be >= 1, got {min_pads}")
        self.min_pads = int(min_pads)
        self.require_thumb = bool(require_thumb)

    def probability(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState) -> float:
        active = pads_in_contact(p_vt_C)
        ok = active.sum() >= self.min_pads and (active[THUMB_PAD - 1] or not self.require_thumb)
        return 1.0 if ok else 0.0


class MoveCloserCorrector:
    """Rule-based `Corrector`: "move closer when no contact is detected".

    For each finger pad (FF, MF, RF, LF, TH) with no contact, every flexion joint of that finger
    (`FLEXION_JOINTS`) is increased by `flexion_step` rad; the palm moves `palm_step` m towards the
    centroid of the object cloud, along the line from the palm pad (the centre of the palm face, which is
    on the palm link, so no kinematics are needed) to the centroid. The orientation is kept. The result is
    applied to the commanded target (what the sequencer closes from) and clamped to the joint limits.
    """

    def __init__(self, flexion_step: float = 0.1, palm_step: float = 0.01, spec: HandSpec | None = None):
        if flexion_step < 0 or palm_step < 0:
            raise ValueError("MoveCloserCorrector: flexion_step and palm_step must be >= 0")
        self.flexion_step = float(flexion_step)
        self.palm_step = float(palm_step)
        self.spec = spec or shadow_hand_spec()
        names = self.spec.joint_names()
        self._joints = {pad: np.array([names.index(n) for n in joints]) for pad, joints in FLEXION_JOINTS.items()}
        self._palm_pad_P = np.asarray(self.spec.pad(NUM_PADS).xyz, dtype=np.float64)

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        active = pads_in_contact(p_vt_C)
        j = target_C.j.copy()
        for pad, idx in self._joints.items():
            if not active[pad - 1]:
                j[idx] += self.flexion_step
        centroid = np.asarray(p_vt_C, dtype=np.float64)[:, :3].mean(axis=0)
        palm_pad = target_C.p + target_C.X_AP().rotation().matrix() @ self._palm_pad_P
        d = centroid - palm_pad
        n = float(np.linalg.norm(d))
        p = target_C.p + (self.palm_step * d / n if n > 1e-9 else 0.0)
        return HandState(p, target_C.q, j).clamped(self.spec)


def _generator(seed: int, key: int) -> torch.Generator:
    return torch.Generator().manual_seed(
        content_digest(np.array([seed], dtype=np.int64), np.array([key], dtype=np.uint64)) >> 1)


class ResampleCorrector:
    """`Corrector` of the resampling baseline (UniDexGrasp-CL): a new grasp from the grasp generator.

    The failed attempt's touch is not used (that is the point of the baseline): the new target is a fresh
    draw of the proposer on the object cloud of P_vt (its x y z r g b columns, the cloud at rest in C).

    - A stochastic pose generator (``latent_dim > 0``, a CVAE) draws `pose_model.sample` with a new latent.
    - A deterministic one would return the same grasp every time, so the contact-map generator and the pose
      generator are run on a perturbed cloud instead: a random `keep_fraction` of the points, resampled with
      replacement back to N points, plus Gaussian jitter of `jitter` m; the model runs in the perturbed
      cloud's own centroid frame (as the proposer does) and the grasp is shifted back into C.

    Every draw is seeded from `seed` and a digest of the inputs, so a trial is reproducible and successive
    iterations get different draws.
    """

    def __init__(self, contact_map_model, pose_model, *, seed: int = 0, keep_fraction: float = 0.8,
                 jitter: float = 0.002, spec: HandSpec | None = None):
        if not 0.0 < keep_fraction <= 1.0:
            raise ValueError(f"ResampleCorrector: keep_fraction must be in (0, 1], got {keep_fraction}")
        self.contact_map_model = contact_map_model.eval() if contact_map_model is not None else None
        self.pose_model = pose_model.eval()
        self.seed = int(seed)
        self.keep_fraction = float(keep_fraction)
        self.jitter = float(jitter)
        self.spec = spec or shadow_hand_spec()
        self.stochastic = bool(getattr(pose_model, "latent_dim", 0))
        self._uses_map = bool(getattr(pose_model, "num_map", 1))
        if self._uses_map and self.contact_map_model is None:
            raise ValueError("ResampleCorrector: this pose generator reads a contact map: give the contact-map model")

    def _labels(self, p_obj: torch.Tensor):
        if not self._uses_map:
            return None
        labels, _ = self.contact_map_model.predict(p_obj)
        return labels

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        p_obj = np.asarray(p_vt_C, dtype=np.float64)[:, :6].copy()
        key = content_digest(np.asarray(p_vt_C), state_C.to_vector(), target_C.to_vector())
        g = _generator(self.seed, key)
        shift = np.zeros(3)
        if not self.stochastic:
            n = len(p_obj)
            keep = torch.randperm(n, generator=g)[:max(1, int(round(self.keep_fraction * n)))].numpy()
            pick = keep[torch.randint(len(keep), (n,), generator=g).numpy()]
            p_obj = p_obj[pick]
            p_obj[:, :3] += self.jitter * torch.randn(n, 3, generator=g, dtype=torch.float64).numpy()
            shift = p_obj[:, :3].mean(axis=0)
            p_obj[:, :3] -= shift
        x = torch.as_tensor(p_obj, dtype=torch.float32)[None]
        with torch.no_grad():
            labels = self._labels(x)
            if self.stochastic:
                s = self.pose_model.sample(x, labels, 1, generator=g)[0, 0]
            else:
                s = self.pose_model(x, labels)[0]
        s = s.double().cpu().numpy()
        if not np.all(np.isfinite(s)):
            raise ValueError("the pose generator returned a non-finite grasp")
        s[:3] += shift
        return HandState.from_vector(s).clamped(self.spec)


# ---- dense-tactile ablation -------------------------------------------------------------------------
def dense_p_vt(p_vt_C: np.ndarray, saturation_force: float) -> np.ndarray:
    """The 13-column P_vt -> the ``dense_tactile`` layout (N, 8) ``x y z r g b k f``, f = force[k - 1].

    The closed loop hands the judge and the corrector P_vt, not the pad forces; the forces are recovered
    from the intensities, c = clip(force / saturation_force, 0, 1), that every contact-labelled point
    carries: exact below saturation, `saturation_force` for a saturated pad.
    """
    p = np.asarray(p_vt_C, dtype=np.float32)
    k = np.rint(p[:, 6]).astype(int).clip(0, NUM_PADS)
    labelled = k > 0
    force = (p[labelled, 7:13].max(axis=0) if labelled.any() else np.zeros(NUM_PADS)) * float(saturation_force)
    f = np.where(labelled, force[(k - 1).clip(0)], 0.0).astype(np.float32)
    return np.concatenate([p[:, :7], f[:, None]], axis=1)


class DenseTactileJudge:
    """A `Judge` around a ``dense_tactile`` classifier: converts P_vt with `dense_p_vt` first."""

    def __init__(self, model, saturation_force: float):
        from adadex_drake.systems.grasp_classifier_system import ClassifierJudge
        self._judge = ClassifierJudge(model)
        self.saturation_force = float(saturation_force)

    def probability(self, p_vt_C, hand_cloud_C, state_C) -> float:
        return self._judge.probability(dense_p_vt(p_vt_C, self.saturation_force), hand_cloud_C, state_C)


class DenseTactileCorrector:
    """A `Corrector` around a ``dense_tactile`` adapter: converts P_vt with `dense_p_vt` first."""

    def __init__(self, model, saturation_force: float, *, seed: int = 0, correction_target: str = "target"):
        from adadex_drake.systems.grasp_adapter_system import AdapterCorrector
        self._corrector = AdapterCorrector(model, seed=seed, correction_target=correction_target)
        self.saturation_force = float(saturation_force)

    def propose(self, p_vt_C, hand_cloud_C, state_C, target_C, *, iteration: int = 0) -> HandState:
        return self._corrector.propose(dense_p_vt(p_vt_C, self.saturation_force), hand_cloud_C, state_C, target_C,
                                       iteration=iteration)


# ---- analytic proposer ------------------------------------------------------------------------------
class AnalyticGraspProposer(LeafSystem):
    """Grasp synthesis on the convex hull of the perceived object cloud (the "analytic" baseline).

    .. pydrake_system::

        name: AnalyticGraspProposer
        input_ports:
        - object.point_cloud
        output_ports:
        - target_grasp
        - proposal.error

    Input ports:
      object.point_cloud: PointCloud (world frame).
    Output ports:
      target_grasp: (29) world frame: the lowest-energy of `num_candidates` synthesized candidates that pass
        the synthesizer's filter (`SynthesisResult.valid`: mean pad distance and penetration under the
        config's thresholds, hand above the table); NaN when none passes or the cloud is unusable
        (`proposal.error` says why; the sequencer reports a planning failure).
      proposal.error: AbstractValue str: why there is no grasp ("" when there is one).

    The hull (`trimesh.convex.convex_hull`) is built in frame C from the camera cloud, never from the true
    mesh; the table plane is passed to the synthesizer in C. The result is a cache entry of the Context that
    depends on the cloud only, seeded with `seed`, so a trial is reproducible.
    """

    def __init__(self, *, table_top_z: float, num_candidates: int = 16, seed: int = 0, config=None,
                 spec: HandSpec | None = None):
        super().__init__()
        from adadex_drake.data.synthesis import GraspSynthesizer
        if num_candidates < 1:
            raise ValueError(f"AnalyticGraspProposer: num_candidates must be >= 1, got {num_candidates}")
        self.table_top_z = float(table_top_z)
        self.num_candidates = int(num_candidates)
        self.seed = int(seed)
        self.spec = spec or shadow_hand_spec()
        self.synthesizer = GraspSynthesizer(spec=self.spec, config=config)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud",
                                                    AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._outcome = declare_outcome_cache(
            self, "analytic proposal", (self._cloud,),
            lambda c: self.propose(object_cloud_arrays(self._cloud.Eval(c))[0]),
            lambda: np.full(STATE_DIM, np.nan), errors=(ValueError,))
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

    def propose(self, xyz_W: np.ndarray) -> np.ndarray:
        """The grasp (29) in W for a cloud (N, 3) in W; raises ValueError when there is none."""
        import trimesh
        p_WC = cloud_frame(xyz_W)
        xyz_C = cloud_to_C(xyz_W, p_WC)
        if len(xyz_C) < 4:
            raise ValueError(f"the object cloud has {len(xyz_C)} points: too few for a convex hull")
        try:
            hull = trimesh.convex.convex_hull(xyz_C)
        except Exception as e:  # qhull raises its own error types on degenerate clouds
            raise ValueError(f"no convex hull of the object cloud: {e}") from e
        if not hull.is_watertight or hull.volume <= 1e-9:
            raise ValueError("the convex hull of the object cloud is degenerate (flat or open)")
        result = self.synthesizer.synthesize(hull, self.num_candidates, seed=self.seed,
                                             table_z=self.table_top_z - float(p_WC[2]))
        ok = np.flatnonzero(result.valid)
        if len(ok) == 0:
            raise ValueError(f"none of the {self.num_candidates} synthesized grasps passed the filter "
                             f"(best mean pad distance {result.contact_distance.min() * 100:.1f} cm, "
                             f"least penetration {result.penetration.min() * 1000:.1f} mm)")
        best = ok[np.argmin(result.energy[ok])]
        return state_from_C(result.states[best], p_WC).clamped(self.spec).to_vector()
