"""The "w/o PC" ablation (paper Sec. 4.3): a grasp classifier on tactile-labelled *images* of P_vt.

`render_tactile_views` splats P_vt (object frame O, m) into three orthographic views (looking along -x, -y,
-z of O onto the planes yz, xz, xy), each ``size`` x ``size`` pixels covering a square of half-width
``extent`` (m) centred on the cloud's centroid. Per view the channels are

  0 occupancy: 1 where a point lands, else 0;
  1 depth: of the nearest point (largest coordinate along the view axis), (d - centroid_d) / (2 extent) +
    0.5 in [0, 1], 0 where empty;
  2 contact id: k / 6 of the nearest point (k > 0 collapses to 1 with ``contact_ids=False``);
  3 intensity: c_k of the nearest point (its own pad's intensity; 0 where k = 0),

so an image is (12, size, size) (channels grouped by view: x view 0..3, y view 4..7, z view 8..11). With
``tactile_features=False`` channels 2 and 3 are left out (6 channels). Each point covers a
(2 ``splat`` + 1)^2 pixel footprint; where footprints overlap the nearest point wins (a z-buffer).

`ImageGraspClassifier`: a small CNN (strided conv blocks, global average pool) on that image, concatenated
with MLP(s), -> one success logit; BCE loss like `GraspClassifier`. It renders internally from ``p_vt`` (not
differentiable) or takes a pre-rendered ``batch["image"]``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import (
    P_VT_COLUMNS,
    GraspModel,
    StateFeatures,
    default_joint_limits,
    register_model,
    success_bce_loss,
)
from adadex_drake.models.pointnet2 import MLP

__all__ = ["ImageGraspClassifier", "render_tactile_views"]

_VIEWS = ((0, (1, 2)), (1, (0, 2)), (2, (0, 1)))  # (depth axis, (u axis, v axis))


def render_tactile_views(p_vt: np.ndarray, *, size: int = 64, extent: float = 0.15, splat: int = 1,
                         contact_ids: bool = True, tactile_features: bool = True) -> np.ndarray:
    """Renders P_vt clouds into 3-view orthographic tactile images.

    Args:
      p_vt: (N, 13) or (B, N, 13) P_vt (x y z r g b k c1..c6), object frame, m.
      size: image side, pixels. extent: half-width of the imaged square, m. splat: footprint half-width, px.
      contact_ids, tactile_features: the ablation switches (see module docstring).

    Returns:
      float32 (C, size, size) or (B, C, size, size), C = 12 (6 without tactile features).
    """
    p = np.asarray(p_vt, dtype=np.float64)
    single = p.ndim == 2
    if single:
        p = p[None]
    need = len(P_VT_COLUMNS) if tactile_features else 3
    if p.ndim != 3 or p.shape[-1] < need:
        raise ValueError(f"render_tactile_views: P_vt must be (N, {need}) or (B, N, {need}) "
                         f"({' '.join(P_VT_COLUMNS[:need])}); got {p.shape}")
    per_view = 4 if tactile_features else 2
    B, N, _ = p.shape
    out = np.zeros((B, 3 * per_view, size, size), dtype=np.float32)
    offs = np.arange(-splat, splat + 1)
    du, dv = [a.reshape(-1) for a in np.meshgrid(offs, offs, indexing="ij")]
    for b in range(B):
        xyz = p[b, :, :3]
        rel = xyz - xyz.mean(axis=0)
        if tactile_features:
            k = np.clip(np.rint(p[b, :, 6]), 0, 6).astype(int)
            inten = np.where(k > 0, p[b, :, 7:13][np.arange(N), np.maximum(k - 1, 0)], 0.0)
            label = (k > 0).astype(float) if not contact_ids else k / 6.0
        for v, (d_ax, (u_ax, v_ax)) in enumerate(_VIEWS):
            pu = np.floor((rel[:, u_ax] / (2 * extent) + 0.5) * size).astype(int)
            pv = np.floor((rel[:, v_ax] / (2 * extent) + 0.5) * size).astype(int)
            depth = rel[:, d_ax] / (2 * extent) + 0.5
            # Footprints: every point at every offset; the nearest (largest depth) wins per pixel.
            U = (pu[:, None] + du[None]).reshape(-1)
            V = (pv[:, None] + dv[None]).reshape(-1)
            src = np.repeat(np.arange(N), du.size)
            ok = (U >= 0) & (U < size) & (V >= 0) & (V < size) & (depth[src] >= 0) & (depth[src] <= 1)
            U, V, src = U[ok], V[ok], src[ok]
            pix = V * size + U  # row = v, column = u
            order = np.lexsort((-depth[src], pix))  # by pixel, nearest first
            pix, src = pix[order], src[order]
            first = np.ones(pix.size, dtype=bool)
            first[1:] = pix[1:] != pix[:-1]
            pix, src = pix[first], src[first]
            img = out[b, v * per_view:(v + 1) * per_view].reshape(per_view, -1)
            img[0, pix] = 1.0
            img[1, pix] = depth[src]
            if tactile_features:
                img[2, pix] = label[src]
                img[3, pix] = inten[src]
    return out[0] if single else out


@register_model
class ImageGraspClassifier(GraspModel):
    """CNN success classifier on `render_tactile_views` images of P_vt, plus the state s.

    Args:
      hand_id, joint_lower, joint_upper: the hand. num_points: N of P_vt.
      image_size, extent, splat: rendering (pixels, m, pixels).
      contact_ids, tactile_features: ablation switches of the rendering.
      channels: conv widths (each block: 3x3 stride-2 conv, GroupNorm, ReLU, 3x3 conv, GroupNorm, ReLU).
      state_widths, head_widths: MLP widths. pos_weight: BCE positive-class weight.
    """

    KIND = "image_classifier"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, joint_lower=None, joint_upper=None,
                 image_size: int = 64, extent: float = 0.15, splat: int = 1, contact_ids: bool = True,
                 tactile_features: bool = True, channels=(32, 64, 128), state_widths=(128, 128),
                 head_widths=(128,), pos_weight: float = 1.0):
        lower, upper = default_joint_limits(hand_id, joint_lower, joint_upper)
        config = dict(hand_id=hand_id, num_points=int(num_points), joint_lower=lower, joint_upper=upper,
                      image_size=int(image_size), extent=float(extent), splat=int(splat),
                      contact_ids=bool(contact_ids), tactile_features=bool(tactile_features),
                      channels=list(channels), state_widths=list(state_widths), head_widths=list(head_widths),
                      pos_weight=float(pos_weight))
        super().__init__(config)
        c_in = 12 if tactile_features else 6
        layers, c = [], c_in
        for w in channels:
            layers += [nn.Conv2d(c, w, 3, stride=2, padding=1), nn.GroupNorm(8, w), nn.ReLU(inplace=True),
                       nn.Conv2d(w, w, 3, padding=1), nn.GroupNorm(8, w), nn.ReLU(inplace=True)]
            c = w
        self.cnn = nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten())
        self.state_features = StateFeatures(lower, upper, widths=state_widths)
        self.head = MLP(c + self.state_features.out_channels, list(head_widths) + [1], norm="layer",
                        last_act=False)
        self.in_channels = c_in

    def feature_layout(self) -> dict[str, list[str]]:
        return {"p_vt": list(P_VT_COLUMNS) if self.config["tactile_features"] else list(P_VT_COLUMNS[:3])}

    def set_position_stats(self, mean, std) -> None:
        self.state_features.set_position_stats(mean, std)

    def render(self, p_vt: torch.Tensor) -> torch.Tensor:
        c = self.config
        img = render_tactile_views(p_vt.detach().cpu().numpy(), size=c["image_size"], extent=c["extent"],
                                   splat=c["splat"], contact_ids=c["contact_ids"],
                                   tactile_features=c["tactile_features"])
        return torch.from_numpy(img).to(p_vt.device)

    def forward_image(self, image: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """image (B, C, S, S), state (B, 29) -> logits (B,)."""
        f = self.cnn(image)
        return self.head(torch.cat([f, self.state_features(state.to(f))], dim=-1))[:, 0]

    def forward(self, p_vt: torch.Tensor, hand_cloud: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """Same signature as `GraspClassifier.forward` (``hand_cloud`` is ignored) -> logits (B,)."""
        return self.forward_image(self.render(p_vt), state)

    def predict_proba(self, p_vt, hand_cloud, state) -> torch.Tensor:
        return torch.sigmoid(self.forward(p_vt, hand_cloud, state))

    def loss(self, batch):
        image = batch["image"] if "image" in batch else self.render(batch["p_vt"])
        logits = self.forward_image(image, batch["state"])
        return success_bce_loss(self, logits, batch["success"])
