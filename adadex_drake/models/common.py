"""Pieces shared by the learned models: the model base class and registry, input featurisers.

Every model is a `GraspModel`: an `nn.Module` with a ``KIND`` string, a JSON-serialisable ``config`` (its
constructor keyword arguments, enough to rebuild it), ``feature_layout()`` (the column names of each input
it reads, checked when a checkpoint is loaded), ``normalization()`` (the dataset statistics it keeps as
buffers, saved with its weights) and ``loss(batch) -> (loss, logs)`` taking the dataset's batch dict.

Point clouds are in the object frame O, metres; states are object-centric s = [p, q (w x y z), j].
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np
import torch
from torch import nn

from adadex_drake.hand.spec import NUM_JOINTS, shadow_hand_spec
from adadex_drake.models.pointnet2 import MLP
from adadex_drake.models.state_torch import STATE_DIM, matrix_to_rot6d, quat_to_matrix

__all__ = [
    "HAND_CLOUD_COLUMNS", "P_OBJ_COLUMNS", "P_VT_COLUMNS", "P_VT_DENSE_COLUMNS", "NUM_CLASSES",
    "GraspModel", "HandCloudFeatures", "StateFeatures", "TactileCloudFeatures", "MODEL_REGISTRY",
    "collapse_contact_ids", "default_joint_limits", "register_model", "sa_to_json", "success_mask_mean",
]

NUM_CLASSES = 7  # 0 none, 1 FF, 2 MF, 3 RF, 4 LF, 5 TH, 6 palm
P_OBJ_COLUMNS = ("x", "y", "z", "r", "g", "b")
P_VT_COLUMNS = ("x", "y", "z", "r", "g", "b", "k", "c1", "c2", "c3", "c4", "c5", "c6")
P_VT_DENSE_COLUMNS = ("x", "y", "z", "r", "g", "b", "k", "f")
"""The ``dense_tactile`` layout: per point its contact id k and ``f``, the normal contact force magnitude
(N) acting on the object at that point (0 off contact), e.g. each pad's force spread over the points its
contact patch covers. The model scales f by ``force_scale`` (N) and squashes it with log1p."""
HAND_CLOUD_COLUMNS = ("x", "y", "z", "part_id")

MODEL_REGISTRY: dict[str, type] = {}


def register_model(cls):
    """Class decorator: makes ``cls.KIND`` loadable by `load_checkpoint`."""
    MODEL_REGISTRY[cls.KIND] = cls
    return cls


def default_joint_limits(hand_id: str, lower, upper) -> tuple[list[float], list[float]]:
    """Joint limits as lists: the given ones, or the ShadowHand spec's for its hand id."""
    if lower is None or upper is None:
        spec = shadow_hand_spec()
        if hand_id != spec.hand_id:
            raise ValueError(f"hand {hand_id!r} is not the built-in {spec.hand_id!r}: pass joint_lower and "
                             "joint_upper explicitly")
        lower, upper = spec.lower_limits(), spec.upper_limits()
    lower, upper = [float(v) for v in lower], [float(v) for v in upper]
    if len(lower) != NUM_JOINTS or len(upper) != NUM_JOINTS:
        raise ValueError(f"joint limits need {NUM_JOINTS} entries, got {len(lower)} and {len(upper)}")
    if any(hi <= lo for lo, hi in zip(lower, upper)):
        raise ValueError("every upper joint limit must exceed its lower limit")
    return lower, upper


def collapse_contact_ids(k: torch.Tensor) -> torch.Tensor:
    """The ``contact_ids=False`` ablation: pad ids 1..6 -> 1 (contact), 0 stays 0."""
    return (k > 0).to(k.dtype)


class GraspModel(nn.Module):
    """Base class: config, feature layout, normalisation stats and the generic loss interface."""

    KIND = "base"

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = dict(config)

    @property
    def hand_id(self) -> str:
        return self.config["hand_id"]

    @property
    def num_points(self) -> int:
        return int(self.config["num_points"])

    def feature_layout(self) -> dict[str, list[str]]:
        raise NotImplementedError

    def normalization(self) -> dict[str, list[float]]:
        """Dataset statistics kept in buffers (name -> values), for the checkpoint's JSON."""
        return {name: buf.detach().cpu().reshape(-1).tolist() for name, buf in self.named_buffers()
                if name.split(".")[-1].startswith("stat_")}

    def loss(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        raise NotImplementedError

    @property
    def device(self) -> torch.device:
        return next(self.parameters()).device


class StateFeatures(nn.Module):
    """Embeds a hand state s (B, 29) -> (B, width).

    Input to the MLP (31): position normalised by dataset stats ``stat_pos_mean``/``stat_pos_std`` (m),
    orientation as the continuous 6D representation of its rotation matrix (no quaternion double cover),
    joints mapped from [lower, upper] onto [-1, 1]. With ``widths=()`` it is just this normaliser.
    """

    def __init__(self, lower: Sequence[float], upper: Sequence[float], widths: Sequence[int] = (128, 128)):
        super().__init__()
        self.register_buffer("lower", torch.tensor(lower, dtype=torch.float32))
        self.register_buffer("upper", torch.tensor(upper, dtype=torch.float32))
        self.register_buffer("stat_pos_mean", torch.zeros(3))
        self.register_buffer("stat_pos_std", torch.full((3,), 0.1))
        self.mlp = MLP(31, widths, norm="layer", last_act=True)
        self.out_channels = self.mlp.out_channels

    def set_position_stats(self, mean, std) -> None:
        self.stat_pos_mean.copy_(torch.as_tensor(mean, dtype=torch.float32).reshape(3))
        self.stat_pos_std.copy_(torch.as_tensor(std, dtype=torch.float32).reshape(3).clamp_min(1e-4))

    def raw(self, state: torch.Tensor) -> torch.Tensor:
        """(B, 29) -> (B, 31) normalised vector (the MLP input)."""
        if state.shape[-1] != STATE_DIM:
            raise ValueError(f"a hand state has {STATE_DIM} entries, got shape {tuple(state.shape)}")
        p = (state[..., :3] - self.stat_pos_mean) / self.stat_pos_std
        r6 = matrix_to_rot6d(quat_to_matrix(state[..., 3:7]))
        j = 2.0 * (state[..., 7:] - self.lower) / (self.upper - self.lower) - 1.0
        return torch.cat([p, r6, j], dim=-1)

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.raw(state))


class TactileCloudFeatures(nn.Module):
    """Splits a tactile-mapped cloud into xyz (B, N, 3) and per-point features (B, N, C) for PointNet++.

    Layouts (the ablation switches):
      - default: P_vt (13 columns ``P_VT_COLUMNS``) -> rgb (3), one-hot k (7), c (6): C = 16;
      - ``contact_ids=False``: k collapsed to contact / no contact, one-hot (2): C = 11;
      - ``tactile_features=False``: xyz + rgb only (``P_OBJ_COLUMNS``; a 13-column P_vt is accepted and its
        k, c columns are ignored): C = 3;
      - ``dense_tactile=True``: ``P_VT_DENSE_COLUMNS`` (8 columns) -> rgb, one-hot k, log1p(f / force_scale).
    """

    def __init__(self, *, contact_ids: bool = True, tactile_features: bool = True, dense_tactile: bool = False,
                 force_scale: float = 10.0):
        super().__init__()
        if dense_tactile and not tactile_features:
            raise ValueError("dense_tactile needs tactile_features=True (it is a tactile layout)")
        self.contact_ids, self.tactile, self.dense = contact_ids, tactile_features, dense_tactile
        self.force_scale = float(force_scale)
        self.num_k = NUM_CLASSES if contact_ids else 2
        if not tactile_features:
            self.columns, self.out_channels = P_OBJ_COLUMNS, 3
        elif dense_tactile:
            self.columns, self.out_channels = P_VT_DENSE_COLUMNS, 3 + self.num_k + 1
        else:
            self.columns, self.out_channels = P_VT_COLUMNS, 3 + self.num_k + 6

    def forward(self, cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        w = cloud.shape[-1]
        ok = w == len(self.columns) or (not self.tactile and w == len(P_VT_COLUMNS))
        if cloud.dim() != 3 or not ok:
            raise ValueError(f"tactile cloud must be (B, N, {len(self.columns)}) with columns "
                             f"{' '.join(self.columns)}; got {tuple(cloud.shape)}")
        xyz, rgb = cloud[..., :3], cloud[..., 3:6]
        if not self.tactile:
            return xyz, rgb
        k = cloud[..., 6].round().long().clamp(0, NUM_CLASSES - 1)
        if not self.contact_ids:
            k = collapse_contact_ids(k)
        onehot = nn.functional.one_hot(k, self.num_k).to(cloud.dtype)
        if self.dense:
            f = torch.log1p(cloud[..., 7:8].clamp_min(0.0) / self.force_scale)
            return xyz, torch.cat([rgb, onehot, f], dim=-1)
        return xyz, torch.cat([rgb, onehot, cloud[..., 7:13]], dim=-1)


class HandCloudFeatures(nn.Module):
    """Hand cloud (B, M, 4: x y z (O, m), part id 1..6) -> xyz (B, M, 3), one-hot part (B, M, 7).

    Gradients flow to xyz only (the part id is a label)."""

    columns = HAND_CLOUD_COLUMNS
    out_channels = NUM_CLASSES

    def forward(self, cloud: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if cloud.dim() != 3 or cloud.shape[-1] != 4:
            raise ValueError(f"hand cloud must be (B, M, 4) [x y z part_id]; got {tuple(cloud.shape)}")
        part = cloud[..., 3].detach().round().long().clamp(0, NUM_CLASSES - 1)
        return cloud[..., :3], nn.functional.one_hot(part, NUM_CLASSES).to(cloud.dtype)


def success_bce_loss(model: nn.Module, logits: torch.Tensor, success: torch.Tensor):
    """The classifiers' loss: BCE with the model's `pos_weight`, and the logs (loss, accuracy)."""
    y = success.to(logits)
    pw = torch.tensor(model.config["pos_weight"], device=logits.device, dtype=logits.dtype)
    loss = nn.functional.binary_cross_entropy_with_logits(logits, y, pos_weight=pw)
    with torch.no_grad():
        acc = ((logits > 0).to(y) == y).float().mean()
    return loss, {"loss": float(loss.detach()), "accuracy": float(acc)}


def success_mask_mean(values: torch.Tensor, success: torch.Tensor | None) -> torch.Tensor:
    """Mean of per-sample values (B,) over the samples with success > 0.5 (all samples if None)."""
    if success is None:
        return values.mean()
    m = (success.to(values) > 0.5).to(values)
    return (values * m).sum() / m.sum().clamp_min(1.0)


def sa_to_json(sa) -> list[list]:
    """PointNet++ SA settings ((npoint, radius, nsample, widths), ...) as JSON lists."""
    return [[int(n), float(r), int(k), [int(w) for w in widths]] for n, r, k, widths in sa]


def to_float_list(x) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=float).reshape(-1)]
