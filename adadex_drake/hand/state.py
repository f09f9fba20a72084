"""The hand state s = [p (3), q (4, w x y z), j (22)] and SO(3)-correct corrections.

`p` and `q` are the palm frame P's position and orientation in some frame A (the world W in the station,
the object frame O in datasets): `p = p_AP`, `q = q_AP`. `j` are the 22 joint angles (rad) in the order of
`adadex_drake.hand.spec`. A correction Δs = [Δp (3), Δω (3, rotation vector in A), Δj (22)] applies as
p + Δp, exp(Δω) · q, clamp(j + Δj): quaternions are never added component-wise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform, RotationMatrix

from adadex_drake.hand.spec import NUM_JOINTS, HandSpec, shadow_hand_spec

STATE_DIM = 3 + 4 + NUM_JOINTS  # 29
CORRECTION_DIM = 3 + 3 + NUM_JOINTS  # 28


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion (w x y z) with w >= 0 (one representative of the double cover)."""
    q = np.asarray(q, dtype=float)
    n = math.sqrt(float(q.dot(q)))  # np.linalg.norm's rounding, without its overhead (called every period)
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"quaternion {q} has no direction (norm {n})")
    q = q / n
    return -q if q[0] < 0 else q


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b (w x y z)."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return np.array([
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ])


def quat_from_rotvec(w: np.ndarray) -> np.ndarray:
    """exp map: rotation vector (rad, axis * angle) -> unit quaternion."""
    w = np.asarray(w, dtype=float)
    angle = np.linalg.norm(w)
    if angle < 1e-12:
        return quat_normalize(np.array([1.0, *(0.5 * w)]))
    axis = w / angle
    return np.array([np.cos(angle / 2), *(np.sin(angle / 2) * axis)])


def rotvec_from_quat(q: np.ndarray) -> np.ndarray:
    """log map: unit quaternion -> rotation vector with angle in [0, pi]."""
    q = quat_normalize(q)
    s = np.linalg.norm(q[1:])
    if s < 1e-12:
        return 2.0 * q[1:]
    angle = 2.0 * np.arctan2(s, q[0])
    return q[1:] / s * angle


def quat_geodesic_angle(a: np.ndarray, b: np.ndarray) -> float:
    """Geodesic distance (rad, in [0, pi]) between two orientations."""
    d = abs(float(np.dot(quat_normalize(a), quat_normalize(b))))
    return 2.0 * float(np.arccos(min(1.0, d)))


@dataclass(frozen=True)
class HandState:
    """s = [p (3, m), q (4, w x y z), j (22, rad)], palm pose in frame A and joint angles."""

    p: np.ndarray
    q: np.ndarray
    j: np.ndarray

    def __post_init__(self):
        # Copies, then read-only: a HandState never changes, so the systems' abstract states that hold one
        # (Drake clones them with copy.deepcopy at every unrestricted update) can share it (`__deepcopy__`).
        # Built at every control period: the checks below are scalar (one sum finds any NaN or inf).
        p = np.array(self.p, dtype=float).reshape(-1)
        q = np.array(self.q, dtype=float).reshape(-1)
        j = np.array(self.j, dtype=float).reshape(-1)
        if p.shape != (3,) or q.shape != (4,) or j.shape != (NUM_JOINTS,):
            raise ValueError(f"HandState needs p (3), q (4), j ({NUM_JOINTS}); got {p.shape}, {q.shape}, {j.shape}")
        if not math.isfinite(float(p.sum()) + float(q.dot(q)) + float(j.sum())):
            raise ValueError("HandState has non-finite entries")
        q = quat_normalize(q)
        p.flags.writeable = False
        q.flags.writeable = False
        j.flags.writeable = False
        object.__setattr__(self, "p", p)
        object.__setattr__(self, "q", q)
        object.__setattr__(self, "j", j)

    def __copy__(self) -> "HandState":
        return self

    def __deepcopy__(self, memo) -> "HandState":
        return self  # immutable: sharing is copying

    # ---- vector form -------------------------------------------------------------------------------
    @classmethod
    def from_vector(cls, s: np.ndarray) -> "HandState":
        s = np.asarray(s, dtype=float).reshape(-1)
        if s.shape != (STATE_DIM,):
            raise ValueError(f"a hand state vector has {STATE_DIM} entries, got {s.shape[0]}")
        return cls(s[:3], s[3:7], s[7:])

    def to_vector(self) -> np.ndarray:
        return np.concatenate([self.p, self.q, self.j])

    # ---- poses ---------------------------------------------------------------------------------------
    @classmethod
    def from_pose(cls, X_AP: RigidTransform, j: np.ndarray) -> "HandState":
        q = X_AP.rotation().ToQuaternion()
        return cls(X_AP.translation(), [q.w(), q.x(), q.y(), q.z()], j)

    def X_AP(self) -> RigidTransform:
        """Palm pose in the state's frame A."""
        return RigidTransform(RotationMatrix(Quaternion(self.q)), self.p)

    def expressed_in(self, X_BA: RigidTransform) -> "HandState":
        """The same physical state expressed in frame B, given A's pose in B (e.g. world -> object)."""
        return HandState.from_pose(X_BA @ self.X_AP(), self.j)

    # ---- limits and corrections ----------------------------------------------------------------------
    def clamped(self, spec: HandSpec | None = None) -> "HandState":
        spec = spec or shadow_hand_spec()
        return HandState(self.p, self.q, np.clip(self.j, spec.lower_limits(), spec.upper_limits()))

    def apply_correction(self, ds: np.ndarray, spec: HandSpec | None = None) -> "HandState":
        """s (+) Δs = (p + Δp, exp(Δω) q, clamp(j + Δj)); Δω is a rotation vector in frame A."""
        ds = np.asarray(ds, dtype=float).reshape(-1)
        if ds.shape != (CORRECTION_DIM,):
            raise ValueError(f"a correction has {CORRECTION_DIM} entries (dp 3, dw 3, dj 22), got {ds.shape[0]}")
        q = quat_multiply(quat_from_rotvec(ds[3:6]), self.q)
        return HandState(self.p + ds[:3], q, self.j + ds[6:]).clamped(spec)

    def correction_to(self, target: "HandState") -> np.ndarray:
        """Δs with self (+) Δs == target (before clamping): the log map of the rotation difference."""
        dq = quat_multiply(target.q, self.q * np.array([1, -1, -1, -1]))
        return np.concatenate([target.p - self.p, rotvec_from_quat(dq), target.j - self.j])


def state_distance(a: HandState, b: HandState, *, mode: str = "combined") -> float:
    """The paper's pair distance d(s, s') = 10 sqrt(|p - p'|^2 + theta(q, q')^2) + |j - j'|.

    `mode` selects the supplementary ablations: "se3" (first term only) or "joints" (second only).
    """
    se3 = 10.0 * np.sqrt(np.sum((a.p - b.p) ** 2) + quat_geodesic_angle(a.q, b.q) ** 2)
    joints = float(np.linalg.norm(a.j - b.j))
    if mode == "combined":
        return se3 + joints
    if mode == "se3":
        return se3
    if mode == "joints":
        return joints
    raise ValueError(f"unknown distance mode {mode!r}: use combined, se3 or joints")
