"""Hand states, rotations and corrections in torch, batched and differentiable.

Conventions are those of `adadex_drake.hand.state` (numpy): s = [p (3, m), q (4, w x y z), j (22, rad)],
Δs = [Δp (3, m), Δω (3, rotation vector, rad), Δj (22, rad)], applied as
p + Δp, exp(Δω) · q (left multiplication: Δω is expressed in the state's frame A), clamp(j + Δj).
All functions take leading batch dimensions ``(..., D)``.

The 6D rotation representation (Zhou et al. 2019, "On the continuity of rotation representations") is the
first two columns of the rotation matrix, stored as ``[R00, R10, R20, R01, R11, R21]``.
"""

from __future__ import annotations

import torch

from adadex_drake.hand.torch_kinematics import quat_to_matrix  # noqa: F401 (one definition, re-exported)

STATE_DIM = 29
CORRECTION_DIM = 28
NUM_JOINTS = 22
_EPS = 1e-12


def quat_normalize(q: torch.Tensor) -> torch.Tensor:
    """Unit quaternion (w x y z) with w >= 0, like `hand.state.quat_normalize`."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    return torch.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b (w x y z)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ], dim=-1)


def quat_conjugate(q: torch.Tensor) -> torch.Tensor:
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_from_rotvec(w: torch.Tensor) -> torch.Tensor:
    """exp map: rotation vector (axis * angle, rad) -> unit quaternion; smooth (and differentiable) at 0."""
    theta2 = (w * w).sum(-1, keepdim=True)
    theta = theta2.clamp_min(_EPS).sqrt()
    small = theta2 < 1e-8
    # sin(theta/2)/theta, with its Taylor series 1/2 - theta^2/48 near 0.
    k = torch.where(small, 0.5 - theta2 / 48.0, torch.sin(0.5 * theta) / theta)
    c = torch.where(small, 1.0 - theta2 / 8.0, torch.cos(0.5 * theta))
    return torch.cat([c, k * w], dim=-1)


def rotvec_from_quat(q: torch.Tensor) -> torch.Tensor:
    """log map: unit quaternion -> rotation vector with angle in [0, pi]."""
    q = quat_normalize(q)
    s2 = (q[..., 1:] ** 2).sum(-1, keepdim=True)
    s = s2.clamp_min(_EPS).sqrt()
    angle = 2.0 * torch.atan2(s, q[..., :1])
    scale = torch.where(s2 < 1e-12, 2.0 / q[..., :1].clamp_min(1e-9), angle / s)
    return q[..., 1:] * scale


def matrix_to_quat(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) rotation matrix -> (..., 4) unit quaternion w x y z with w >= 0.

    Shepperd's method without branches: all four candidate quaternions are computed and the best
    conditioned one (largest |component|) is selected, so it is stable and differentiable everywhere.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    sq = torch.stack([1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22,
                      1 - m00 - m11 + m22], dim=-1)
    r = sq.clamp_min(1e-12).sqrt()  # 2|w|, 2|x|, 2|y|, 2|z|
    cand = torch.stack([
        torch.stack([r[..., 0] ** 2, m21 - m12, m02 - m20, m10 - m01], dim=-1),
        torch.stack([m21 - m12, r[..., 1] ** 2, m10 + m01, m02 + m20], dim=-1),
        torch.stack([m02 - m20, m10 + m01, r[..., 2] ** 2, m12 + m21], dim=-1),
        torch.stack([m10 - m01, m20 + m02, m21 + m12, r[..., 3] ** 2], dim=-1),
    ], dim=-2) / (2.0 * r[..., :, None])
    best = sq.argmax(dim=-1)
    q = torch.gather(cand, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    return quat_normalize(q)


def rot6d_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """(..., 6) [first column, second column] -> (..., 3, 3) by Gram-Schmidt (Zhou et al. 2019)."""
    a1, a2 = d6[..., :3], d6[..., 3:]
    b1 = a1 / a1.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    a2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    b2 = a2 / a2.norm(dim=-1, keepdim=True).clamp_min(1e-8)
    b3 = torch.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


def matrix_to_rot6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the first two columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def apply_correction_torch(state: torch.Tensor, delta: torch.Tensor, lower: torch.Tensor,
                           upper: torch.Tensor) -> torch.Tensor:
    """s (+) Δs = [p + Δp, exp(Δω) q, clamp(j + Δj, lower, upper)], matching `HandState.apply_correction`.

    Args:
      state: (..., 29) hand states [p, q (w x y z), j].
      delta: (..., 28) corrections [Δp, Δω (rotation vector in the state's frame), Δj].
      lower, upper: (22,) joint limits, rad.

    Returns:
      (..., 29) corrected states; q is unit with w >= 0. Differentiable in state and delta (the clamp's
      gradient is zero for joints pushed past a limit).
    """
    if state.shape[-1] != STATE_DIM or delta.shape[-1] != CORRECTION_DIM:
        raise ValueError(f"apply_correction_torch: state (..., {STATE_DIM}) and delta (..., {CORRECTION_DIM}) "
                         f"expected, got {tuple(state.shape)} and {tuple(delta.shape)}")
    p = state[..., :3] + delta[..., :3]
    q = quat_normalize(quat_multiply(quat_from_rotvec(delta[..., 3:6]), quat_normalize(state[..., 3:7])))
    j = state[..., 7:] + delta[..., 6:]
    j = torch.maximum(torch.minimum(j, upper.to(j)), lower.to(j))
    return torch.cat([p, q, j], dim=-1)


def correction_between_torch(state_a: torch.Tensor, state_b: torch.Tensor) -> torch.Tensor:
    """Δs with a (+) Δs == b before clamping, like `HandState.correction_to`: (..., 29) x2 -> (..., 28)."""
    dq = quat_multiply(quat_normalize(state_b[..., 3:7]), quat_conjugate(quat_normalize(state_a[..., 3:7])))
    return torch.cat([state_b[..., :3] - state_a[..., :3], rotvec_from_quat(dq),
                      state_b[..., 7:] - state_a[..., 7:]], dim=-1)
