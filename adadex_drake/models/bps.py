"""Basis Point Set (BPS) encoding of an object cloud, and the tactile vector of the DexDiffuser baselines.

BPS (Prokudin et al. 2019, the object encoding of DexDiffuser): a fixed set of K basis points b_k, drawn once
uniformly in a ball of radius r around the origin of frame C (the perceived cloud's centroid, see
`adadex_drake.systems.object_frame`), and the feature

    f_k = min_i || b_k - x_i ||     (m), k = 1..K,

the distance from each basis point to its nearest cloud point. The feature has a fixed size whatever the
number of points, does not depend on their order, and is a *global* shape descriptor (the paper's point on
DexDiffuser: no local, per-point features such as the contact map or the touch mapped onto the cloud).

The basis is a pure function of (K, r, seed) (`basis_points`), so a model stores the three numbers in its
config (and the points in a buffer) and every caller encodes with the same basis.

Tactile vector (`tactile_features`, 30 floats, `TACTILE_COLUMNS`), the touch the ``diffuser-vt`` evaluator
concatenates with the BPS input, recovered from P_vt (columns x y z r g b k c1..c6, frame C) because P_vt is
what the closed loop hands a `Judge`:

    c1..c6          the pads' intensities in [0, 1] (every contact-labelled point carries the full vector);
    in1..in6        1 where the pad reads contact (a point labelled with it, or its intensity > 0 on a
                    labelled point: `adadex_drake.eval.baselines.pads_in_contact`), else 0;
    p1x..p6z        the centroid (C, m) of the cloud points labelled with each pad: the pad's contact location
                    as the object cloud sees it; 0 for a pad with no labelled point.

Training derives the vector from the stored P_vt with the same function, so the judge reads at run time
exactly what the evaluator was trained on.
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["DEFAULT_BPS_RADIUS", "DEFAULT_BPS_SEED", "DEFAULT_NUM_BASIS", "TACTILE_COLUMNS", "TACTILE_DIM",
           "basis_points", "bps_encode", "bps_encode_numpy", "tactile_features"]

DEFAULT_NUM_BASIS = 256
DEFAULT_BPS_RADIUS = 0.15  # m: the largest objects of the registry fit (clouds span < 0.3 m)
DEFAULT_BPS_SEED = 0

_NUM_PADS = 6
TACTILE_COLUMNS = (tuple(f"c{i}" for i in range(1, 7)) + tuple(f"in{i}" for i in range(1, 7))
                   + tuple(f"p{i}{a}" for i in range(1, 7) for a in "xyz"))
TACTILE_DIM = len(TACTILE_COLUMNS)  # 30


def basis_points(num_basis: int = DEFAULT_NUM_BASIS, radius: float = DEFAULT_BPS_RADIUS,
                 seed: int = DEFAULT_BPS_SEED) -> np.ndarray:
    """(K, 3) float32 points uniform in the ball of `radius` (m) centred on C's origin; same for the same args."""
    if int(num_basis) < 1:
        raise ValueError(f"basis_points: num_basis must be >= 1, got {num_basis}")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"basis_points: radius must be a positive length (m), got {radius}")
    rng = np.random.default_rng(int(seed))
    d = rng.standard_normal((int(num_basis), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True).clip(1e-12)
    r = float(radius) * rng.uniform(0.0, 1.0, (int(num_basis), 1)) ** (1.0 / 3.0)
    return (d * r).astype(np.float32)


def _check_cloud(xyz, who: str):
    if xyz.shape[-1] != 3 or xyz.dim() not in (2, 3):
        raise ValueError(f"{who}: the cloud must be (N, 3) or (B, N, 3) x y z in C (m), got {tuple(xyz.shape)}")
    if xyz.shape[-2] == 0:
        raise ValueError(f"{who}: the object cloud is empty: there is no shape to encode")
    if not bool(torch.isfinite(xyz).all()):
        raise ValueError(f"{who}: the object cloud has non-finite (NaN/inf) points")


def bps_encode(xyz: torch.Tensor, basis: torch.Tensor, *, chunk: int = 256) -> torch.Tensor:
    """BPS features: (B, N, 3) or (N, 3) cloud in C (m), (K, 3) basis -> (B, K) or (K,) distances (m).

    Vectorised (`torch.cdist`), processed `chunk` clouds at a time to bound memory. Differentiable in xyz.

    Raises:
      ValueError: an empty cloud, non-finite points, or bad shapes.
    """
    xyz = torch.as_tensor(xyz)
    _check_cloud(xyz, "bps_encode")
    single = xyz.dim() == 2
    x = xyz[None] if single else xyz
    b = torch.as_tensor(basis).to(x)
    if b.dim() != 2 or b.shape[1] != 3:
        raise ValueError(f"bps_encode: the basis must be (K, 3), got {tuple(b.shape)}")
    out = [torch.cdist(b.expand(len(part), -1, -1), part).amin(-1) for part in x.split(max(1, int(chunk)))]
    f = torch.cat(out)
    return f[0] if single else f


def bps_encode_numpy(xyz: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """The same features for one (N, 3) numpy cloud with a k-d tree (scipy): (K,) float32, m."""
    from scipy.spatial import cKDTree
    xyz = np.asarray(xyz, dtype=np.float64)
    _check_cloud(torch.from_numpy(xyz), "bps_encode_numpy")
    d, _ = cKDTree(xyz).query(np.asarray(basis, dtype=np.float64), k=1)
    return d.astype(np.float32)


def tactile_features(p_vt: torch.Tensor) -> torch.Tensor:
    """The 30-D tactile vector (`TACTILE_COLUMNS`, module docstring) of P_vt (N, 13) or (B, N, 13), frame C.

    Returns (30,) or (B, 30), the dtype of p_vt.
    """
    p = torch.as_tensor(p_vt)
    if p.dim() not in (2, 3) or p.shape[-1] != 13:
        raise ValueError(f"tactile_features: P_vt must be (N, 13) or (B, N, 13) [x y z r g b k c1..c6], "
                         f"got {tuple(p.shape)}")
    if not bool(torch.isfinite(p).all()):
        raise ValueError("tactile_features: P_vt has non-finite entries")
    single = p.dim() == 2
    p = p[None] if single else p
    k = p[..., 6].round().long()
    labelled = (k > 0).to(p)  # (B, N)
    intensity = (p[..., 7:13] * labelled[..., None]).amax(dim=1).clamp(0.0, 1.0)  # (B, 6); zeros off contact
    onehot = torch.stack([(k == pad).to(p) for pad in range(1, _NUM_PADS + 1)], dim=-1)  # (B, N, 6)
    count = onehot.sum(dim=1)  # (B, 6)
    in_contact = ((count > 0) | (intensity > 0)).to(p)
    centroid = torch.einsum("bnk,bnd->bkd", onehot, p[..., :3]) / count.clamp_min(1.0)[..., None]  # (B, 6, 3)
    f = torch.cat([intensity, in_contact, centroid.flatten(1)], dim=-1)
    return f[0] if single else f
