"""GraspPoseGenerator h'_psi2 (paper Sec. 3.3): (object cloud, contact map) -> initial grasp state s0.

Inputs, object frame O:
  - ``p_obj`` (B, N, 6): x y z (m), r g b;
  - ``contact_map``: (B, N) int64 pad ids 0..6, or (B, N, 7) one-hot / class probabilities (the output of
    `ContactMapModel.predict`; training sees the one-hot ids of recorded maps, so at inference the argmax
    labels match the training inputs best, probabilities give a softer input). With ``contact_ids=False``
    ids collapse to contact / no contact (a (B, N, 2) input is also accepted). With
    ``use_contact_map=False`` (the supplementary's "w/o contact map" variant) the map is not used and the
    pose comes straight from P_obj.

Output s0 (B, 29) = [p (m, O), q (w x y z, unit, w >= 0), j (rad)]: p = mean + std * head (dataset position
stats ``stat_pos_*``), the rotation from a continuous 6D output (Zhou et al. 2019) by Gram-Schmidt, then
converted to a quaternion; joints lower + sigmoid(head) * (upper - lower), always inside the limits.

Loss (paper Eq. 5, ||s0 - s^s||^2, split per part so the units are comparable): on successful samples only
(``batch["success"] > 0.5`` when the key is present)

    w_pos * mean(((p - p*) / pos_std)^2) + w_rot * mean((R - R*)^2) + w_joint * mean(((j - j*) / range)^2)

with R the rotation matrices (no quaternion sign ambiguity).

Stochastic variant (``latent_dim > 0``): a conditional VAE. Training encodes (cloud feature, target state)
into a Gaussian posterior q(z | P, M, s^s), decodes (cloud feature, z) and adds ``kl_weight`` * KL(q || N(0, I)).
`forward` decodes z = 0 (the prior mean: one deterministic "mode" grasp); `sample(..., num)` draws z ~ N(0, I)
for several candidates, e.g. for the resampling baseline.
"""

from __future__ import annotations

import torch
from torch import nn

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import (
    NUM_CLASSES,
    P_OBJ_COLUMNS,
    GraspModel,
    StateFeatures,
    collapse_contact_ids,
    default_joint_limits,
    register_model,
    sa_to_json,
    success_mask_mean,
)
from adadex_drake.models.pointnet2 import DEFAULT_GLOBAL, DEFAULT_SA, MLP, PointNet2Encoder
from adadex_drake.models.state_torch import matrix_to_quat, quat_to_matrix, rot6d_to_matrix

__all__ = ["GraspPoseGenerator"]

_OUT = 3 + 6 + 22


@register_model
class GraspPoseGenerator(GraspModel):
    """h'_psi2: (P_obj, M) -> s0.

    Args:
      hand_id, joint_lower, joint_upper: the hand and its 22 joint limits (rad; default: the spec's).
      num_points: N of the training clouds.
      use_contact_map: False: the pose from P_obj alone (no contact map input).
      contact_ids: False: the "w/o contact ID in generation" ablation (one-hot of contact / no contact).
      latent_dim: 0 for a deterministic regressor, > 0 for the CVAE (see module docstring).
      kl_weight: weight of the CVAE's KL term.
      sa, global_widths, norm, coord_scale: PointNet++ encoder settings.
      head_widths: hidden widths of the decoder MLP.
      w_pos, w_rot, w_joint: loss weights.
    """

    KIND = "pose_generator"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, joint_lower=None, joint_upper=None,
                 use_contact_map: bool = True, contact_ids: bool = True, latent_dim: int = 0,
                 kl_weight: float = 1e-2, sa=DEFAULT_SA, global_widths=DEFAULT_GLOBAL, head_widths=(256, 256),
                 norm: str = "batch", coord_scale: float = 0.1, w_pos: float = 1.0, w_rot: float = 1.0,
                 w_joint: float = 1.0):
        lower, upper = default_joint_limits(hand_id, joint_lower, joint_upper)
        config = dict(hand_id=hand_id, num_points=int(num_points), joint_lower=lower, joint_upper=upper,
                      use_contact_map=bool(use_contact_map), contact_ids=bool(contact_ids),
                      latent_dim=int(latent_dim), kl_weight=float(kl_weight), sa=sa_to_json(sa),
                      global_widths=list(global_widths), head_widths=list(head_widths), norm=norm,
                      coord_scale=float(coord_scale), w_pos=float(w_pos), w_rot=float(w_rot),
                      w_joint=float(w_joint))
        super().__init__(config)
        self.num_map = (NUM_CLASSES if contact_ids else 2) if use_contact_map else 0
        self.encoder = PointNet2Encoder(3 + self.num_map, sa=sa, global_widths=global_widths, norm=norm,
                                        coord_scale=coord_scale)
        self.latent_dim = int(latent_dim)
        g = self.encoder.out_channels
        self.decoder = MLP(g + self.latent_dim, list(head_widths) + [_OUT], norm="layer", last_act=False)
        self.state_norm = StateFeatures(lower, upper, widths=())  # buffers + normalised target vector
        if self.latent_dim:
            self.posterior = MLP(g + 31, list(head_widths) + [2 * self.latent_dim], norm="layer",
                                 last_act=False)

    # ---- configuration -----------------------------------------------------------------------------
    def feature_layout(self) -> dict[str, list[str]]:
        layout = {"p_obj": list(P_OBJ_COLUMNS)}
        if self.num_map:
            layout["contact_map"] = [f"class{i}" for i in range(self.num_map)]
        return layout

    def set_position_stats(self, mean, std) -> None:
        """Dataset mean and std (m) of the palm position in O."""
        self.state_norm.set_position_stats(mean, std)

    # ---- network -----------------------------------------------------------------------------------
    def _map_features(self, contact_map: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
        if contact_map is None:
            raise ValueError("this pose generator conditions on a contact map: pass contact_map")
        if contact_map.dim() == 2:  # integer ids
            k = contact_map.long().clamp(0, NUM_CLASSES - 1)
            if self.num_map == 2:
                k = collapse_contact_ids(k)
            return nn.functional.one_hot(k, self.num_map).to(like)
        c = contact_map.to(like)
        if c.shape[-1] == self.num_map:
            return c
        if c.shape[-1] == NUM_CLASSES and self.num_map == 2:
            return torch.stack([c[..., 0], c[..., 1:].sum(-1)], dim=-1)
        raise ValueError(f"contact_map must be (B, N) ids or (B, N, {self.num_map}) probabilities; "
                         f"got {tuple(contact_map.shape)}")

    def encode(self, p_obj: torch.Tensor, contact_map: torch.Tensor | None = None) -> torch.Tensor:
        """(B, N, 6), M -> the global cloud feature (B, G)."""
        if p_obj.dim() != 3 or p_obj.shape[-1] != 6:
            raise ValueError(f"p_obj must be (B, N, 6) [x y z r g b]; got {tuple(p_obj.shape)}")
        feats = p_obj[..., 3:6]
        if self.num_map:
            feats = torch.cat([feats, self._map_features(contact_map, p_obj)], dim=-1)
        return self.encoder(p_obj[..., :3], feats)

    def decode(self, g: torch.Tensor, z: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Feature (B, G) [+ latent (B, Z)] -> dict p (B, 3), R (B, 3, 3), j (B, 22), state (B, 29)."""
        if self.latent_dim:
            z = g.new_zeros(g.shape[0], self.latent_dim) if z is None else z
            g = torch.cat([g, z], dim=-1)
        o = self.decoder(g)
        sn = self.state_norm
        p = sn.stat_pos_mean + sn.stat_pos_std * o[:, :3]
        R = rot6d_to_matrix(o[:, 3:9])
        j = sn.lower + torch.sigmoid(o[:, 9:]) * (sn.upper - sn.lower)
        return {"p": p, "R": R, "j": j, "state": torch.cat([p, matrix_to_quat(R), j], dim=-1)}

    def forward(self, p_obj: torch.Tensor, contact_map: torch.Tensor | None = None) -> torch.Tensor:
        """-> s0 (B, 29); the CVAE decodes the prior mean z = 0."""
        return self.decode(self.encode(p_obj, contact_map))["state"]

    @torch.no_grad()
    def sample(self, p_obj: torch.Tensor, contact_map: torch.Tensor | None = None, num: int = 8, *,
               generator: torch.Generator | None = None) -> torch.Tensor:
        """``num`` candidates per cloud, z ~ N(0, I) drawn from ``generator``: (B, num, 29). CVAE only."""
        if not self.latent_dim:
            raise ValueError("sample() needs a stochastic generator: build it with latent_dim > 0")
        g = self.encode(p_obj, contact_map)
        B = g.shape[0]
        z = torch.randn(B * num, self.latent_dim, generator=generator, device=g.device, dtype=g.dtype)
        return self.decode(g.repeat_interleave(num, dim=0), z)["state"].reshape(B, num, -1)

    # ---- training ----------------------------------------------------------------------------------
    def loss(self, batch):
        g = self.encode(batch["p_obj"], batch.get("contact_map"))
        target = batch["state"].to(g)
        kl = None
        z = None
        if self.latent_dim:
            mu, logvar = self.posterior(torch.cat([g, self.state_norm.raw(target)], dim=-1)).chunk(2, dim=-1)
            logvar = logvar.clamp(-10.0, 10.0)
            z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
            kl = 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(-1)  # (B,)
        out = self.decode(g, z)
        sn, c = self.state_norm, self.config
        pos = (((out["p"] - target[:, :3]) / sn.stat_pos_std) ** 2).mean(-1)
        rot = ((out["R"] - quat_to_matrix(target[:, 3:7])) ** 2).flatten(1).mean(-1)
        jnt = (((out["j"] - target[:, 7:]) / (sn.upper - sn.lower)) ** 2).mean(-1)
        per = c["w_pos"] * pos + c["w_rot"] * rot + c["w_joint"] * jnt
        if kl is not None:
            per = per + c["kl_weight"] * kl
        success = batch.get("success")
        loss = success_mask_mean(per, success)
        logs = {"loss": float(loss.detach()), "pos": float(success_mask_mean(pos, success).detach()),
                "rot": float(success_mask_mean(rot, success).detach()),
                "joint": float(success_mask_mean(jnt, success).detach())}
        if kl is not None:
            logs["kl"] = float(success_mask_mean(kl, success).detach())
        return loss, logs
