"""PointNet++ (Qi et al. 2017, single-scale grouping) in vectorised, batched torch.

Layout: points are channels-last, ``xyz (B, N, 3)`` in metres (object frame O for every model here) and
per-point features ``feats (B, N, C)``. Shared MLPs are `nn.Linear` layers applied to the last axis.

Point-order invariance. Classic PointNet++ is order dependent in two places, both fixed here:

- farthest point sampling (FPS) starts at index 0. Here FPS starts at the point farthest from the
  cloud's centroid (a function of the geometry only), so the sampled centroids are the same points in the
  same order for any permutation of the input;
- ball query keeps the *first* ``nsample`` points (by index) inside the radius. Here it keeps the
  ``nsample`` *nearest* points inside the radius (neighbours outside the radius are replaced by the
  nearest one, the centroid itself, which max pooling ignores).

So the global encoder is invariant and the segmenter equivariant to point order (up to exact distance
ties and float rounding). FPS uses `fpsample` (Rust, exact FPS) for CPU tensors and a batched torch loop
on other devices; both give the same indices.

Only coordinates are gathered through indices, so gradients flow to ``xyz`` and ``feats`` (the index
choices themselves are piecewise constant): the classifier can be differentiated w.r.t. a hand cloud.
"""

from __future__ import annotations

from typing import Sequence

import fpsample
import numpy as np
import torch
from torch import nn

__all__ = [
    "MLP",
    "PointNet2Encoder",
    "PointNet2Segmenter",
    "SetAbstraction",
    "FeaturePropagation",
    "ball_query",
    "farthest_point_sample",
    "gather_points",
    "make_norm",
]


# ---- building blocks ---------------------------------------------------------------------------------
class _BatchNormLast(nn.BatchNorm1d):
    """BatchNorm1d over the last axis of a (..., C) tensor."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        return super().forward(x.reshape(-1, shape[-1])).reshape(shape)


def make_norm(kind: str, c: int) -> nn.Module:
    """Normalisation over channels of a (..., C) tensor.

    ``"batch"`` (the original PointNet++; in eval mode `MLP` folds it into the preceding linear layer, so
    it costs nothing at inference), ``"layer"`` (LayerNorm: batch-size independent, for per-sample MLPs
    that may train at batch 1) or ``"none"``.
    """
    if kind == "layer":
        return nn.LayerNorm(c)
    if kind == "batch":
        return _BatchNormLast(c)
    if kind == "none":
        return nn.Identity()
    raise ValueError(f"unknown norm {kind!r}: use batch, layer or none")


class MLP(nn.Module):
    """Shared MLP on the last axis: Linear -> norm -> ReLU per layer; the last layer is plain linear
    unless ``last_act`` (then it has norm and ReLU too). Batch norms are folded into the linear layers in
    eval mode (same result, about a third less time on CPU)."""

    def __init__(self, in_ch: int, widths: Sequence[int], *, norm: str = "batch", last_act: bool = True):
        super().__init__()
        self.linears, self.norms = nn.ModuleList(), nn.ModuleList()
        c = in_ch
        for i, w in enumerate(widths):
            self.linears.append(nn.Linear(c, w))
            self.norms.append(make_norm(norm if (i < len(widths) - 1 or last_act) else "none", w))
            c = w
        self.last_act = last_act
        self.out_channels = c

    def affine(self, i: int) -> tuple[torch.Tensor, torch.Tensor, nn.Module | None]:
        """Layer i's effective (weight, bias, norm still to apply): a batch norm in eval mode is folded
        into the weights (norm None)."""
        lin, nrm = self.linears[i], self.norms[i]
        if isinstance(nrm, _BatchNormLast) and not self.training and nrm.track_running_stats:
            scale = nrm.weight * torch.rsqrt(nrm.running_var + nrm.eps)
            return lin.weight * scale[:, None], (lin.bias - nrm.running_mean) * scale + nrm.bias, None
        return lin.weight, lin.bias, nrm

    def finish(self, i: int, x: torch.Tensor, norm: nn.Module | None) -> torch.Tensor:
        """Layer i after its affine part: the norm (unless folded) and the ReLU."""
        if norm is not None:
            x = norm(x)
        return torch.relu_(x) if (i < len(self.linears) - 1 or self.last_act) else x

    def forward(self, x: torch.Tensor, *, start: int = 0) -> torch.Tensor:
        """Applies layers ``start..`` (``start`` > 0 when the caller computed the first ones itself)."""
        for i in range(start, len(self.linears)):
            w, b, nrm = self.affine(i)
            x = self.finish(i, nn.functional.linear(x, w, b), nrm)
        return x


# ---- sampling and grouping ---------------------------------------------------------------------------
def gather_points(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, N, C), idx (B, ...) long -> (B, ..., C)."""
    b = torch.arange(x.shape[0], device=x.device).view((-1,) + (1,) * (idx.dim() - 1))
    return x[b, idx]


def _fps_start(xyz: torch.Tensor) -> torch.Tensor:
    """(B, N, 3) -> (B,) index of the point farthest from the centroid: an order-free FPS start."""
    d = ((xyz - xyz.mean(dim=1, keepdim=True)) ** 2).sum(-1)
    return d.argmax(dim=1)


def _fps_torch(xyz: torch.Tensor, npoint: int, start: torch.Tensor) -> torch.Tensor:
    B, N, _ = xyz.shape
    idx = torch.empty(B, npoint, dtype=torch.long, device=xyz.device)
    dist = torch.full((B, N), float("inf"), device=xyz.device, dtype=xyz.dtype)
    far = start
    ar = torch.arange(B, device=xyz.device)
    for i in range(npoint):
        idx[:, i] = far
        d = ((xyz - xyz[ar, far][:, None, :]) ** 2).sum(-1)
        dist = torch.minimum(dist, d)
        far = dist.argmax(dim=1)
    return idx


def farthest_point_sample(xyz: torch.Tensor, npoint: int, *, backend: str = "auto") -> torch.Tensor:
    """Exact farthest point sampling of ``npoint`` indices from each cloud, starting at the point farthest
    from the centroid.

    Args:
      xyz: (B, N, 3) points (only read; no gradient).
      npoint: number of samples; if >= N all N indices are returned (in FPS order).
      backend: "auto" (fpsample on CPU, torch elsewhere), "fpsample" or "torch".

    Returns:
      (B, min(npoint, N)) int64 indices.
    """
    xyz = xyz.detach()
    B, N, _ = xyz.shape
    npoint = min(npoint, N)
    start = _fps_start(xyz)
    if backend == "auto":
        backend = "fpsample" if xyz.device.type == "cpu" else "torch"
    if backend == "torch":
        return _fps_torch(xyz.float(), npoint, start)
    if backend != "fpsample":
        raise ValueError(f"unknown FPS backend {backend!r}")
    pts = xyz.cpu().float().numpy()
    out = np.empty((B, npoint), dtype=np.int64)
    for b in range(B):
        out[b] = fpsample.fps_sampling(pts[b], npoint, start_idx=int(start[b]))
    return torch.from_numpy(out).to(xyz.device)


def ball_query(xyz: torch.Tensor, centers: torch.Tensor, radius: float, nsample: int, *,
               backend: str = "auto") -> torch.Tensor:
    """Order-free ball query: the ``nsample`` nearest points of ``xyz`` within ``radius`` of each centre.

    Slots for which fewer than ``nsample`` points lie inside the ball repeat the nearest point (for centres
    taken from ``xyz``, the centre itself).

    Args:
      xyz: (B, N, 3), centers: (B, S, 3), radius in the units of xyz (m).
      backend: "auto" (numpy argpartition on CPU, torch.topk elsewhere), "numpy" (CPU only) or "torch".

    Returns:
      (B, S, min(nsample, N)) int64 indices into xyz.
    """
    k = min(nsample, xyz.shape[1])
    with torch.no_grad():
        d2 = torch.cdist(centers.detach().float(), xyz.detach().float()).square_()
        if backend == "auto":
            backend = "numpy" if d2.device.type == "cpu" else "torch"
        if backend not in ("numpy", "torch"):
            raise ValueError(f"unknown ball-query backend {backend!r}")
        if backend == "numpy" and k < d2.shape[-1]:
            # np.argpartition is ~3x faster than torch.topk on CPU; the neighbour *set* is the same.
            d2n = d2.cpu().numpy()
            idx_np = np.argpartition(d2n, k - 1, axis=-1)[..., :k]
            idx = torch.from_numpy(idx_np).to(d2.device)
            d2k = torch.from_numpy(np.take_along_axis(d2n, idx_np, axis=-1)).to(d2.device)
        else:
            d2k, idx = torch.topk(d2, k, dim=-1, largest=False, sorted=False)
        nearest = torch.gather(idx, -1, d2k.argmin(dim=-1, keepdim=True))
        idx = torch.where(d2k > radius * radius, nearest.expand_as(idx), idx)
    return idx


# ---- PointNet++ layers -------------------------------------------------------------------------------
class SetAbstraction(nn.Module):
    """One set-abstraction level: FPS -> ball query -> shared MLP on [relative xyz / radius, feats] -> max.

    With ``npoint=None`` it is the "group all" level: the MLP sees [xyz / coord_scale, feats] of every point
    and the output is one vector per cloud, at the origin.

    The MLP's first (affine) layer is evaluated per input point and per centroid rather than per grouped
    point: W [(p_j - c) / r, f_j] + b = (W_x p_j / r + W_f f_j) - (W_x c / r - b), exact, and K times fewer
    products for that layer.
    """

    def __init__(self, npoint: int | None, radius: float | None, nsample: int | None, in_ch: int,
                 widths: Sequence[int], *, norm: str = "batch", coord_scale: float = 0.1):
        super().__init__()
        self.npoint, self.radius, self.nsample = npoint, radius, nsample
        self.coord_scale = coord_scale
        self.mlp = MLP(in_ch + 3, widths, norm=norm)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), feats (B, N, C) or None -> (new_xyz (B, S, 3), new_feats (B, S, C'))."""
        if self.npoint is None:
            x = xyz / self.coord_scale
            if feats is not None:
                x = torch.cat([x, feats], dim=-1)
            out = self.mlp(x).amax(dim=1, keepdim=True)
            return xyz.new_zeros(xyz.shape[0], 1, 3), out
        idx = farthest_point_sample(xyz, self.npoint)
        new_xyz = gather_points(xyz, idx)  # (B, S, 3)
        nbr = ball_query(xyz, new_xyz, self.radius, self.nsample)  # (B, S, K)
        w, b, nrm = self.mlp.affine(0)
        w_xyz = w[:, :3].t() / self.radius
        per_point = xyz @ w_xyz
        if feats is not None:
            per_point = per_point + feats @ w[:, 3:].t()
        per_center = new_xyz @ w_xyz - b
        h = self.mlp.finish(0, gather_points(per_point, nbr) - per_center[:, :, None, :], nrm)
        return new_xyz, self.mlp(h, start=1).amax(dim=2)


class FeaturePropagation(nn.Module):
    """Inverse-distance interpolation of coarse features onto finer points (3 nearest neighbours, weights
    1 / d), concatenated with the finer level's skip features, then a shared MLP."""

    def __init__(self, in_ch: int, widths: Sequence[int], *, norm: str = "batch", k: int = 3):
        super().__init__()
        self.k = k
        self.mlp = MLP(in_ch, widths, norm=norm)
        self.out_channels = self.mlp.out_channels

    def forward(self, xyz_fine: torch.Tensor, xyz_coarse: torch.Tensor, feats_fine: torch.Tensor | None,
                feats_coarse: torch.Tensor) -> torch.Tensor:
        S = xyz_coarse.shape[1]
        if S == 1:
            interp = feats_coarse.expand(-1, xyz_fine.shape[1], -1)
        else:
            k = min(self.k, S)
            d = torch.cdist(xyz_fine, xyz_coarse)  # (B, N, S)
            dk, idx = torch.topk(d, k, dim=-1, largest=False)
            w = 1.0 / (dk + 1e-8)
            w = w / w.sum(-1, keepdim=True)
            interp = (gather_points(feats_coarse, idx) * w[..., None]).sum(dim=2)
        x = interp if feats_fine is None else torch.cat([interp, feats_fine], dim=-1)
        return self.mlp(x)


def _sa_levels(in_ch: int, sa: Sequence[Sequence], norm: str, coord_scale: float) -> nn.ModuleList:
    layers, c = nn.ModuleList(), in_ch
    for npoint, radius, nsample, widths in sa:
        layer = SetAbstraction(int(npoint), float(radius), int(nsample), c, widths, norm=norm,
                               coord_scale=coord_scale)
        layers.append(layer)
        c = layer.out_channels
    return layers


DEFAULT_SA = ((256, 0.04, 32, (32, 32, 64)), (64, 0.10, 32, (64, 64, 128)))
"""Default SA levels for 1024-point object clouds: (npoint, radius m, nsample, MLP widths)."""
DEFAULT_GLOBAL = (128, 256)


class PointNet2Encoder(nn.Module):
    """SA levels + a group-all level: a cloud -> a global feature vector (point-order invariant).

    Args:
      in_channels: C of the per-point features (0 for xyz only).
      sa: per level (npoint, radius (m), nsample, MLP widths).
      global_widths: MLP widths of the group-all level; the output has ``global_widths[-1]`` channels.
      norm: see `make_norm` (point-wise MLPs).
      coord_scale: metres per unit for absolute coordinates fed to the group-all MLP (0.1 m: an object-sized
        cloud in O spans about +-1).
    """

    def __init__(self, in_channels: int, *, sa: Sequence[Sequence] = DEFAULT_SA,
                 global_widths: Sequence[int] = DEFAULT_GLOBAL, norm: str = "batch", coord_scale: float = 0.1):
        super().__init__()
        self.sa = _sa_levels(in_channels, sa, norm, coord_scale)
        c = self.sa[-1].out_channels if len(self.sa) else in_channels
        self.token_channels = c
        self.glob = SetAbstraction(None, None, None, c, global_widths, norm=norm, coord_scale=coord_scale)
        self.out_channels = self.glob.out_channels

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None, *, return_levels: bool = False):
        """xyz (B, N, 3) m, feats (B, N, C) -> (B, out_channels); with ``return_levels`` also the list of
        (xyz, feats) per level, input first, last SA level last (its features are the attention tokens)."""
        levels = [(xyz, feats)]
        for layer in self.sa:
            xyz, feats = layer(xyz, feats)
            levels.append((xyz, feats))
        g = self.glob(xyz, feats)[1][:, 0]
        return (g, levels) if return_levels else g


class PointNet2Segmenter(nn.Module):
    """Encoder + feature propagation back to every input point: (B, N, 3), (B, N, C) -> (B, N, C_out).

    Propagation runs global -> last SA level -> ... -> input points; ``fp_widths[i]`` are the MLP widths of
    the i-th propagation step (coarse to fine). Output is point-order equivariant.
    """

    def __init__(self, in_channels: int, *, sa: Sequence[Sequence] = DEFAULT_SA,
                 global_widths: Sequence[int] = DEFAULT_GLOBAL,
                 fp_widths: Sequence[Sequence[int]] = ((128, 128), (128, 64), (64, 64)),
                 norm: str = "batch", coord_scale: float = 0.1):
        super().__init__()
        self.encoder = PointNet2Encoder(in_channels, sa=sa, global_widths=global_widths, norm=norm,
                                        coord_scale=coord_scale)
        if len(fp_widths) != len(sa) + 1:
            raise ValueError(f"need one feature-propagation MLP per SA level plus one: {len(sa) + 1}, "
                             f"got {len(fp_widths)}")
        level_ch = [in_channels] + [layer.out_channels for layer in self.encoder.sa]
        self.fp = nn.ModuleList()
        c = self.encoder.out_channels
        for i, widths in enumerate(fp_widths):
            skip = level_ch[len(level_ch) - 1 - i]
            self.fp.append(FeaturePropagation(c + skip + (3 if i == len(fp_widths) - 1 else 0), widths,
                                              norm=norm))
            c = self.fp[-1].out_channels
        self.coord_scale = coord_scale
        self.out_channels = c

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor | None) -> torch.Tensor:
        g, levels = self.encoder(xyz, feats, return_levels=True)
        coarse_xyz, coarse = levels[-1][0].new_zeros(xyz.shape[0], 1, 3), g[:, None, :]
        for i, fp in enumerate(self.fp):
            fine_xyz, fine = levels[len(levels) - 1 - i]
            if i == len(self.fp) - 1:  # input points: their absolute position is a feature too
                pos = fine_xyz / self.coord_scale
                fine = pos if fine is None else torch.cat([fine, pos], dim=-1)
            coarse = fp(fine_xyz, coarse_xyz, fine, coarse)
            coarse_xyz = fine_xyz
        return coarse
