"""GraspClassifier f_theta (paper Sec. 3.4): P(success | P_vt, hand cloud, s).

Inputs, all in the object frame O (m):
  - ``p_vt`` (B, N, 13): the tactile-mapped object cloud, columns x y z r g b k c1..c6 (other layouts
    with the ablation switches, see `TactileCloudFeatures`);
  - ``hand_cloud`` (B, M, 4): hand surface points x y z and part id 1..6 at state s. A plain tensor, so it
    may be computed differentiably from s (gradients flow to its xyz);
  - ``state`` (B, 29): s = [p, q (w x y z), j].

Network (the paper's dual-encoder, Fig. 3 yellow): one PointNet++ encoder per cloud (SA levels + group-all);
the last SA level's centroids are tokens (feature + embedded position), fused by bidirectional multi-head
cross-attention (object tokens attend to hand tokens and hand tokens to object tokens, each with a residual,
LayerNorm and feed-forward block), max-pooled; then [object global, hand global, pooled object, pooled hand,
MLP(s)] -> MLP -> one logit. With ``use_hand_cloud=False`` (the "object-only" ablation) there is no hand
branch and the object tokens self-attend.

Loss: binary cross-entropy with logits against ``batch["success"]`` (optionally ``pos_weight``).
`classification_metrics` gives accuracy, precision, recall, AUROC, a reliability curve and the ECE.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.stats import rankdata
from torch import nn

from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import (
    HAND_CLOUD_COLUMNS,
    GraspModel,
    HandCloudFeatures,
    StateFeatures,
    TactileCloudFeatures,
    default_joint_limits,
    register_model,
    sa_to_json,
    success_bce_loss,
)
from adadex_drake.models.pointnet2 import DEFAULT_GLOBAL, DEFAULT_SA, MLP, PointNet2Encoder

__all__ = ["GraspClassifier", "classification_metrics", "HAND_SA"]

HAND_SA = ((128, 0.04, 32, (32, 32, 64)), (32, 0.10, 32, (64, 64, 128)))
"""Default SA levels of the hand branch (512 points)."""


class _AttentionBlock(nn.Module):
    """query tokens <- multi-head attention over context tokens, residual + LayerNorm, then a FFN block."""

    def __init__(self, d: int, heads: int):
        super().__init__()
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.n1, self.n2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, 2 * d), nn.ReLU(inplace=True), nn.Linear(2 * d, d))

    def forward(self, q: torch.Tensor, ctx: torch.Tensor) -> torch.Tensor:
        x = self.n1(q + self.attn(q, ctx, ctx, need_weights=False)[0])
        return self.n2(x + self.ffn(x))


class _Tokens(nn.Module):
    """(xyz (B, S, 3), feats (B, S, C)) -> tokens (B, S, d): projected features + embedded position."""

    def __init__(self, c: int, d: int, coord_scale: float):
        super().__init__()
        self.proj, self.pos = nn.Linear(c, d), nn.Linear(3, d)
        self.coord_scale = coord_scale

    def forward(self, xyz, feats):
        return self.proj(feats) + self.pos(xyz / self.coord_scale)


@register_model
class GraspClassifier(GraspModel):
    """f_theta(P_vt, hand cloud, s) -> success logit.

    Args:
      hand_id, joint_lower, joint_upper: the hand (limits normalise the joints of s).
      num_points, hand_points: N of P_vt and M of the hand cloud used in training.
      use_hand_cloud: False: object-only ablation (``hand_cloud`` is ignored and may be None).
      contact_ids: False: k collapsed to contact / no contact ("w/o contact ID in adaptation").
      tactile_features: False: P_vt without k and c (xyz + rgb only; "w/o tactile").
      dense_tactile: True: the per-point force layout `P_VT_DENSE_COLUMNS` instead of the 6-D intensity.
      force_scale: N, scale of the dense force column.
      obj_sa, hand_sa, global_widths, norm, coord_scale: PointNet++ settings of the two encoders.
      d_model, heads: attention width and heads. state_widths, head_widths: MLP widths.
      pos_weight: BCE weight of the positive class (e.g. #failures / #successes to balance).
    """

    KIND = "classifier"

    def __init__(self, *, hand_id: str = HAND_ID, num_points: int = 1024, hand_points: int = 512,
                 joint_lower=None, joint_upper=None, use_hand_cloud: bool = True, contact_ids: bool = True,
                 tactile_features: bool = True, dense_tactile: bool = False, force_scale: float = 10.0,
                 obj_sa=DEFAULT_SA, hand_sa=HAND_SA, global_widths=DEFAULT_GLOBAL, d_model: int = 128,
                 heads: int = 4, state_widths=(128, 128), head_widths=(256, 128), norm: str = "batch",
                 coord_scale: float = 0.1, pos_weight: float = 1.0):
        lower, upper = default_joint_limits(hand_id, joint_lower, joint_upper)
        config = dict(hand_id=hand_id, num_points=int(num_points), hand_points=int(hand_points),
                      joint_lower=lower, joint_upper=upper, use_hand_cloud=bool(use_hand_cloud),
                      contact_ids=bool(contact_ids), tactile_features=bool(tactile_features),
                      dense_tactile=bool(dense_tactile), force_scale=float(force_scale), obj_sa=sa_to_json(obj_sa),
                      hand_sa=sa_to_json(hand_sa), global_widths=list(global_widths), d_model=int(d_model),
                      heads=int(heads), state_widths=list(state_widths), head_widths=list(head_widths), norm=norm,
                      coord_scale=float(coord_scale), pos_weight=float(pos_weight))
        super().__init__(config)
        self.vt = TactileCloudFeatures(contact_ids=contact_ids, tactile_features=tactile_features,
                                       dense_tactile=dense_tactile, force_scale=force_scale)
        self.obj_encoder = PointNet2Encoder(self.vt.out_channels, sa=obj_sa, global_widths=global_widths,
                                            norm=norm, coord_scale=coord_scale)
        self.obj_tokens = _Tokens(self.obj_encoder.token_channels, d_model, coord_scale)
        self.obj_attn = _AttentionBlock(d_model, heads)
        feat = self.obj_encoder.out_channels + d_model
        self.use_hand = bool(use_hand_cloud)
        if self.use_hand:
            self.hand_in = HandCloudFeatures()
            self.hand_encoder = PointNet2Encoder(self.hand_in.out_channels, sa=hand_sa,
                                                 global_widths=global_widths, norm=norm, coord_scale=coord_scale)
            self.hand_tokens = _Tokens(self.hand_encoder.token_channels, d_model, coord_scale)
            self.hand_attn = _AttentionBlock(d_model, heads)
            feat += self.hand_encoder.out_channels + d_model
        self.state_features = StateFeatures(lower, upper, widths=state_widths)
        feat += self.state_features.out_channels
        self.head = MLP(feat, list(head_widths) + [1], norm="layer", last_act=False)

    def feature_layout(self) -> dict[str, list[str]]:
        layout = {"p_vt": list(self.vt.columns)}
        if self.use_hand:
            layout["hand_cloud"] = list(HAND_CLOUD_COLUMNS)
        return layout

    def set_position_stats(self, mean, std) -> None:
        """Dataset mean and std (m) of the palm position in O (normalises s)."""
        self.state_features.set_position_stats(mean, std)

    def forward(self, p_vt: torch.Tensor, hand_cloud: torch.Tensor | None, state: torch.Tensor) -> torch.Tensor:
        """-> success logits (B,)."""
        xyz, feats = self.vt(p_vt)
        g_obj, lv = self.obj_encoder(xyz, feats, return_levels=True)
        tok_o = self.obj_tokens(*lv[-1])
        parts = [g_obj]
        if self.use_hand:
            if hand_cloud is None:
                raise ValueError("this classifier reads the hand cloud: pass hand_cloud (B, M, 4)")
            hxyz, hfeats = self.hand_in(hand_cloud.to(p_vt.dtype))
            g_hand, lh = self.hand_encoder(hxyz, hfeats, return_levels=True)
            tok_h = self.hand_tokens(*lh[-1])
            a_o, a_h = self.obj_attn(tok_o, tok_h), self.hand_attn(tok_h, tok_o)
            parts += [g_hand, a_o.amax(dim=1), a_h.amax(dim=1)]
        else:
            parts.append(self.obj_attn(tok_o, tok_o).amax(dim=1))
        parts.append(self.state_features(state.to(p_vt.dtype)))
        return self.head(torch.cat(parts, dim=-1))[:, 0]

    def predict_proba(self, p_vt, hand_cloud, state) -> torch.Tensor:
        """-> P(success) (B,), differentiable (wrap in torch.no_grad() when not needed)."""
        return torch.sigmoid(self.forward(p_vt, hand_cloud, state))

    def loss(self, batch):
        logits = self.forward(batch["p_vt"], batch.get("hand_cloud"), batch["state"])
        return success_bce_loss(self, logits, batch["success"])


def classification_metrics(probs, labels, *, threshold: float = 0.5, num_bins: int = 10) -> dict:
    """Binary classification metrics of predicted success probabilities.

    Args:
      probs: (K,) predicted P(success) in [0, 1]; labels: (K,) 0/1 outcomes.
      threshold: decision threshold (the closed loop's tau_succ).
      num_bins: equal-width probability bins of the reliability curve.

    Returns:
      dict: ``accuracy``, ``precision``, ``recall``, ``f1`` (precision / recall of the "success" class; 0
      when undefined), ``auroc`` (Mann-Whitney statistic with tie-averaged ranks; NaN with one class only),
      ``ece`` (expected calibration error: sum over bins of count/K * |observed - mean predicted|), ``brier``,
      ``reliability``: a list with one dict per bin (``lo``, ``hi``, ``mean_predicted``, ``observed_frequency``,
      ``count``; the means are NaN for empty bins), ``count``, ``positives``.
    """
    p = np.asarray(probs.detach().cpu() if isinstance(probs, torch.Tensor) else probs, dtype=float).reshape(-1)
    y = np.asarray(labels.detach().cpu() if isinstance(labels, torch.Tensor) else labels, dtype=float).reshape(-1)
    if p.shape != y.shape or p.size == 0:
        raise ValueError(f"probs and labels must be equal, non-empty 1-D arrays; got {p.shape}, {y.shape}")
    y = (y > 0.5).astype(float)
    pred = (p > threshold).astype(float)
    tp, fp = float(np.sum(pred * y)), float(np.sum(pred * (1 - y)))
    fn = float(np.sum((1 - pred) * y))
    precision = tp / (tp + fp) if tp + fp > 0 else 0.0
    recall = tp / (tp + fn) if tp + fn > 0 else 0.0
    f1 = 2 * precision * recall / (precision + recall) if precision + recall > 0 else 0.0
    n_pos, n_neg = int(y.sum()), int((1 - y).sum())
    if n_pos and n_neg:
        ranks = rankdata(p)
        auroc = (ranks[y == 1].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg)
    else:
        auroc = float("nan")
    edges = np.linspace(0.0, 1.0, num_bins + 1)
    which = np.clip(np.digitize(p, edges[1:-1], right=True), 0, num_bins - 1)
    bins, ece = [], 0.0
    for b in range(num_bins):
        m = which == b
        cnt = int(m.sum())
        mp = float(p[m].mean()) if cnt else float("nan")
        of = float(y[m].mean()) if cnt else float("nan")
        if cnt:
            ece += cnt / p.size * abs(of - mp)
        bins.append({"lo": float(edges[b]), "hi": float(edges[b + 1]), "mean_predicted": mp,
                     "observed_frequency": of, "count": cnt})
    return {"accuracy": float(np.mean(pred == y)), "precision": precision, "recall": recall, "f1": f1,
            "auroc": float(auroc), "ece": float(ece), "brier": float(np.mean((p - y) ** 2)),
            "reliability": bins, "count": int(p.size), "positives": n_pos}
