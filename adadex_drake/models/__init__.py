"""The learned models of AdaDexGrasp (paper Sec. 3.3-3.5) and their checkpoints.

- `contact_map.ContactMapModel` h_psi1: P_obj -> per-point pad logits.
- `pose_generator.GraspPoseGenerator` h'_psi2: (P_obj, contact map) -> s0 (optionally a CVAE).
- `classifier.GraspClassifier` f_theta: (P_vt, hand cloud, s) -> success logit; `classification_metrics`.
- `image_classifier.ImageGraspClassifier`: the "w/o PC" ablation on rendered tactile images.
- `adapter.GraspAdapter` g_phi: diffusion model of the correction Δs given (P_vt^f, s^f).
- `diffuser.BPSGraspDiffuser` / `diffuser.BPSGraspEvaluator`: the DexDiffuser baselines (BPS encoding in `bps`).
- `checkpoints`: `save_checkpoint` / `load_checkpoint` (safetensors + JSON).
- `pointnet2`: the PointNet++ building blocks; `state_torch`: rotations and s (+) Δs in torch.

Names are imported lazily (``from adadex_drake.models import GraspClassifier``) so that importing one
submodule does not pull in diffusers.
"""

from importlib import import_module

_EXPORTS = {
    "ContactMapModel": "contact_map",
    "GraspPoseGenerator": "pose_generator",
    "GraspClassifier": "classifier",
    "classification_metrics": "classifier",
    "ImageGraspClassifier": "image_classifier",
    "render_tactile_views": "image_classifier",
    "GraspAdapter": "adapter",
    "make_success_prob": "adapter",
    "apply_correction_torch": "state_torch",
    "correction_between_torch": "state_torch",
    "BPSGraspDiffuser": "diffuser",
    "BPSGraspEvaluator": "diffuser",
    "CheckpointError": "checkpoints",
    "load_checkpoint": "checkpoints",
    "save_checkpoint": "checkpoints",
    "read_checkpoint_meta": "checkpoints",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name):
    if name in _EXPORTS:
        return getattr(import_module(f"adadex_drake.models.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'adadex_drake.models' has no attribute {name!r}")
