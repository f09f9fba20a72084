"""ContactMapModel h_psi1 (paper Sec. 3.3): object cloud -> per-point contact class.

Input ``p_obj`` (B, N, 6): x y z (object frame O, m), r g b in [0, 1]. Output logits (B, N, 7) over the
pad ids 0 none, 1 FF, 2 MF, 3 RF, 4 LF, 5 TH, 6 palm (2 classes, none / contact, with ``contact_ids=False``).
Network: PointNet++ segmenter (SA levels + feature propagation) and a per-point MLP head.

With ``condition_on_grasp=True`` (issue 17's "a map conditioned on a coarse grasp proposal, so it is
unimodal") the model also takes a grasp ``grasp`` (B, 29) in frame O (the commanded pre-squeeze state
[p, q wxyz, j]) and predicts the map *that grasp* leaves: every point gets, beside its colour, its offset to
each of the six pads at the grasp and the distance to it (`TorchHandKinematics.pad_poses`, divided by
``coord_scale``), and the geometric reference's label as a one-hot (the nearest pad, where it is within
``touch_radius``, the tactile mapping radius; 30 more input channels), so the network starts from the
geometry and learns what the grasp's closing changes. It is trained on every attempt of a store (a failed grasp leaves
a map too) with the plain cross-entropy, so its probabilities are calibrated; a point is labelled in
contact when P(contact) = 1 - p_0 reaches ``stat_contact_threshold`` (the threshold of the best contact IoU
on the training run's validation objects, set by the grasp_cmap task; a point touched by a given grasp is
seldom more likely touched than not, so the arg-max would label almost nothing), with the pad of highest
probability. It is compared with the geometric reference, the pads' own neighbourhoods at the grasp, by
`benchmarks/contact_map_quality.py`.

Loss: class-weighted cross-entropy (paper Eq. 4) against the contact map of a *successful* grasp
(``batch["contact_map"]``, (B, N) int64; samples with ``batch["success"] == 0`` are left out when the key is
present). Contact points are rare (a few % of the cloud), so classes are weighted:

- by default w_0 = 1 for "no contact" and w_c = ``contact_weight`` (5) for every pad;
- after `set_class_weights_from_counts(counts, power=1)` (per-class point counts over the training set),
  w_c ∝ freq_c^-power, inverse frequency by default (1/sqrt collapsed to "no contact", see the method),
  scaled so that the frequency-weighted mean weight is 1 (classes never seen get the largest seen weight).

The weights are a buffer (``stat_class_weights``), saved with the checkpoint.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch
from torch import nn

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import (
    NUM_CLASSES,
    P_OBJ_COLUMNS,
    GraspModel,
    collapse_contact_ids,
    register_model,
    sa_to_json,
)
from adadex_drake.models.pointnet2 import DEFAULT_GLOBAL, DEFAULT_SA, MLP, PointNet2Segmenter

__all__ = ["GRASP_FEATURES", "ContactMapModel", "inverse_sqrt_class_weights"]

#: per-point input channels of the grasp-conditioned model: offset (3) and distance (1) to each of 6 pads,
#: and the one-hot of the pad within the touch radius nearest to the point (6).
GRASP_FEATURES = 6 * 5


def inverse_sqrt_class_weights(counts: Sequence[float], power: float = 0.5) -> np.ndarray:
    """Class weights w_c ∝ freq_c^-power (default 1/sqrt), normalised so that sum_c freq_c w_c = 1."""
    counts = np.asarray(counts, dtype=float)
    if counts.ndim != 1 or np.any(counts < 0) or counts.sum() <= 0:
        raise ValueError(f"class counts must be non-negative with a positive sum, got {counts}")
    freq = counts / counts.sum()
    seen = freq > 0
    w = np.zeros_like(freq)
    w[seen] = freq[seen] ** -float(power)
    w = w / float(np.sum(freq * w))
    w[~seen] = w[seen].max()
    return w


@register_model
class ContactMapModel(GraspModel):
    """h_psi1: P_obj (B, N, 6) -> per-point logits (B, N, num_classes).

    Args:
      hand_id: the hand whose pads the classes name.
      num_points: N of the training clouds (recorded and checked on load).
      contact_ids: False for the "w/o contact ID" ablation: 2 classes (no contact, contact).
      sa, global_widths, fp_widths, norm, coord_scale: PointNet++ segmenter settings (`PointNet2Segmenter`).
      head_widths: hidden widths of the per-point head.
      contact_weight: default loss weight of the pad classes (no contact weighs 1).
    """

    KIND = "contact_map"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, contact_ids: bool = True,
                 sa=DEFAULT_SA, global_widths=DEFAULT_GLOBAL, fp_widths=((128, 128), (128, 64), (64, 64)),
                 head_widths=(64,), norm: str = "batch", coord_scale: float = 0.1, contact_weight: float = 5.0,
                 condition_on_grasp: bool = False, touch_radius: float = 0.012):
        config = dict(hand_id=hand_id, num_points=int(num_points), contact_ids=bool(contact_ids),
                      sa=sa_to_json(sa), global_widths=list(global_widths),
                      fp_widths=[list(w) for w in fp_widths], head_widths=list(head_widths), norm=norm,
                      coord_scale=float(coord_scale), contact_weight=float(contact_weight))
        if condition_on_grasp:  # absent from the unconditional model's config (its checkpoints predate it)
            config.update(condition_on_grasp=True, touch_radius=float(touch_radius))
        super().__init__(config)
        self.num_classes = NUM_CLASSES if contact_ids else 2
        self.condition_on_grasp = bool(condition_on_grasp)
        self.coord_scale = float(coord_scale)
        self.touch_radius = float(touch_radius)
        self.kinematics = None
        if self.condition_on_grasp:
            from adadex_drake.hand.spec import shadow_hand_spec
            from adadex_drake.hand.torch_kinematics import TorchHandKinematics
            spec = shadow_hand_spec()
            if hand_id != spec.hand_id:
                raise ValueError(f"the grasp-conditioned contact map knows the pads of {spec.hand_id!r} only, "
                                 f"not of {hand_id!r}")
            self.kinematics = TorchHandKinematics(spec)
        in_channels = 3 + (GRASP_FEATURES if self.condition_on_grasp else 0)
        self.segmenter = PointNet2Segmenter(in_channels, sa=sa, global_widths=global_widths, fp_widths=fp_widths,
                                            norm=norm, coord_scale=coord_scale)
        self.head = MLP(self.segmenter.out_channels, list(head_widths) + [self.num_classes], norm=norm,
                        last_act=False)
        w = torch.full((self.num_classes,), float(contact_weight))
        w[0] = 1.0
        self.register_buffer("stat_class_weights", w)
        if self.condition_on_grasp:
            self.register_buffer("stat_contact_threshold", torch.tensor(0.5))

    def feature_layout(self) -> dict[str, list[str]]:
        layout = {"p_obj": list(P_OBJ_COLUMNS)}
        if self.condition_on_grasp:
            layout["grasp"] = ["p_x", "p_y", "p_z", "q_w", "q_x", "q_y", "q_z"] + [f"j{i}" for i in range(22)]
        return layout

    def set_class_weights_from_counts(self, counts: Sequence[float], power: float = 1.0) -> None:
        """Inverse-frequency weights (freq^-power) from per-class point counts (length num_classes).

        Power 1 (plain inverse frequency): in the seen-split store ~93% of points touch nothing and each pad
        labels ~1%; with 1/sqrt weights (a pad point worth ~10 background points) training collapsed to
        "no contact everywhere" within two epochs (contact IoU 0), with inverse frequency it does not."""
        w = inverse_sqrt_class_weights(counts, power)
        if len(w) != self.num_classes:
            raise ValueError(f"need {self.num_classes} class counts, got {len(w)}")
        self.stat_class_weights.copy_(torch.as_tensor(w, dtype=torch.float32))

    def grasp_features(self, xyz: torch.Tensor, grasp: torch.Tensor) -> torch.Tensor:
        """(B, N, 30): each point's offset to the six pads at `grasp` (B, 29) and its distance to each, over
        ``coord_scale`` (pads 1..6 in order; offsets first, x y z per pad), then the one-hot of the nearest
        pad where it is within ``touch_radius`` (zeros elsewhere)."""
        if grasp.dim() != 2 or grasp.shape != (xyz.shape[0], 29):
            raise ValueError(f"grasp must be (B, 29) [p, q wxyz, j] for {xyz.shape[0]} clouds; "
                             f"got {tuple(grasp.shape)}")
        if not torch.isfinite(grasp).all():
            raise ValueError("grasp has non-finite values")
        pads, _ = self.kinematics.pad_poses(grasp.to(self.kinematics.dtype))  # (B, 6, 3)
        offset = (pads.to(xyz)[:, None, :, :] - xyz[:, :, None, :]) / self.coord_scale  # (B, N, 6, 3)
        dist = offset.norm(dim=-1)  # (B, N, 6)
        dmin, nearest = dist.min(-1)
        touch = nn.functional.one_hot(nearest, 6).to(dist) * (dmin < self.touch_radius / self.coord_scale)[..., None]
        return torch.cat([offset.flatten(2), dist, touch], dim=-1)

    def forward(self, p_obj: torch.Tensor, grasp: torch.Tensor | None = None) -> torch.Tensor:
        """p_obj (B, N, 6) [, grasp (B, 29), frame O, with ``condition_on_grasp``] -> logits (B, N, num_classes)."""
        if p_obj.dim() != 3 or p_obj.shape[-1] != 6:
            raise ValueError(f"p_obj must be (B, N, 6) [x y z r g b]; got {tuple(p_obj.shape)}")
        feats = p_obj[..., 3:6]
        if self.condition_on_grasp:
            if grasp is None:
                raise ValueError("this contact-map model is conditioned on a grasp: pass grasp (B, 29)")
            feats = torch.cat([feats, self.grasp_features(p_obj[..., :3], grasp)], dim=-1)
        elif grasp is not None:
            raise ValueError("this contact-map model is not conditioned on a grasp (condition_on_grasp=False)")
        return self.head(self.segmenter(p_obj[..., :3], feats))

    @torch.no_grad()
    def predict(self, p_obj: torch.Tensor, grasp: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """-> (labels (B, N) int64, probabilities (B, N, num_classes)): the arg-max, or for the
        grasp-conditioned model `labels_at`."""
        prob = self.forward(p_obj, grasp).softmax(-1)
        if self.condition_on_grasp:
            return self.labels_at(prob, float(self.stat_contact_threshold)), prob
        return prob.argmax(-1), prob

    @staticmethod
    def labels_at(prob: torch.Tensor, threshold: float) -> torch.Tensor:
        """(B, N) labels of probabilities (B, N, C): the most probable pad where 1 - p_0 >= threshold, else 0."""
        pad = prob[..., 1:].argmax(-1) + 1
        return torch.where(1.0 - prob[..., 0] >= threshold, pad, torch.zeros_like(pad))

    def targets(self, contact_map: torch.Tensor) -> torch.Tensor:
        k = contact_map.long()
        return k if self.num_classes == NUM_CLASSES else collapse_contact_ids(k)

    def loss(self, batch):
        logits = self.forward(batch["p_obj"], batch.get("target") if self.condition_on_grasp else None)
        target = self.targets(batch["contact_map"])
        # reduction="none" returns w[target] * nll per point; normalise by the weights like torch's mean.
        ce = nn.functional.cross_entropy(logits.transpose(1, 2), target, weight=self.stat_class_weights,
                                         reduction="none")  # (B, N)
        loss = _weighted_ce(ce, self.stat_class_weights[target], batch.get("success"))
        with torch.no_grad():
            pred = logits.argmax(-1)
            acc = (pred == target).float().mean()
            contact = target > 0
            recall = ((pred == target) & contact).float().sum() / contact.float().sum().clamp_min(1)
        return loss, {"loss": float(loss.detach()), "accuracy": float(acc), "contact_recall": float(recall)}


def _weighted_ce(ce_weighted: torch.Tensor, w: torch.Tensor, success: torch.Tensor | None) -> torch.Tensor:
    """Normalise class-weighted per-point CE like torch's weighted mean, over successful samples only."""
    if success is not None:
        m = (success.to(w) > 0.5).to(w)[:, None].expand_as(w)
        return (ce_weighted * m).sum() / (w * m).sum().clamp_min(1e-8)
    return ce_weighted.sum() / w.sum()
