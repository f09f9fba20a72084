"""Frame C, the object-centric frame of every learned model's inputs and outputs, in one place.

C has its origin at the centroid of the *perceived* object point cloud and axes parallel to the world W
(z up): X_WC = [I, p_WC]. It is what a robot computes from its own camera cloud, so a model trained in C
(all the records of `adadex_drake.data.executor` are in C) runs unchanged in the closed loop and on
hardware. The training data take the cloud *at rest* (before the hand reaches the object); a closed loop
that wants the same frame at the pre-lift moment must keep that cloud (`GraspRefinement` does), not
re-render an occluded one.

Everything here is a pure function of numpy arrays and `HandState`s:

- `object_cloud_arrays(PointCloud) -> (xyz_W, rgb)`: validated row arrays (the executor's conventions:
  rgb in [0, 1], 0.5 grey when the cloud has no colour);
- `cloud_frame(xyz_W) -> p_WC`, `X_WC(p_WC)`;
- `cloud_to_C` / `cloud_from_C`, `hand_cloud_to_C`, `contact_points_to_C`, `state_to_C` / `state_from_C`;
- `visuo_tactile_in_C(...) -> VisuoTactileObservation`: P_vt, hand cloud and hand state in C exactly as
  `AttemptExecutor._record` builds them for the data (the classifier and the adapter see at run time what
  they saw in training);
- `content_digest(*arrays)`: a stable 64-bit hash of array contents, for the model systems' caches and
  per-evaluation seeds (Python's `hash()` of bytes is salted per process, so it cannot seed).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud

from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.systems.point_cloud_utils import point_cloud_to_numpy
from adadex_drake.systems.tactile_mapper import map_tactile

__all__ = [
    "VisuoTactileObservation",
    "X_WC",
    "cloud_frame",
    "cloud_from_C",
    "cloud_to_C",
    "contact_points_to_C",
    "content_digest",
    "hand_cloud_to_C",
    "object_cloud_arrays",
    "state_from_C",
    "state_to_C",
    "visuo_tactile_in_C",
]


def content_digest(*arrays) -> int:
    """A stable 64-bit digest of the arrays' dtypes, shapes and bytes (same on every run and machine)."""
    h = hashlib.blake2b(digest_size=8)
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return int.from_bytes(h.digest(), "little")


def object_cloud_arrays(cloud: PointCloud, *, min_points: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """The object cloud as row arrays, checked: ``xyz_W`` (N, 3) float64 m, ``rgb`` (N, 3) float64 in [0, 1].

    A cloud without colour gets 0.5 grey (as the data engine records it).

    Raises:
      ValueError: fewer than ``min_points`` points (an empty cloud: the cameras did not see the object), or
        non-finite points.
    """
    xyz, rgb = point_cloud_to_numpy(cloud)
    if len(xyz) < max(1, min_points):
        raise ValueError(f"the object point cloud has {len(xyz)} points (need >= {max(1, min_points)}): "
                         "the cameras do not see the object, or it was segmented away")
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if bad.any():
        raise ValueError(f"the object point cloud has {int(bad.sum())} of {len(xyz)} non-finite (NaN/inf) "
                         "points; the perception path must drop pixels without depth")
    rgb = np.full_like(xyz, 0.5) if rgb is None else np.asarray(rgb, dtype=np.float64)
    return xyz, rgb


def cloud_frame(xyz_W: np.ndarray) -> np.ndarray:
    """p_WC (3,): the origin of frame C, the centroid of the object cloud (N, 3) in W.

    Raises ValueError for an empty or non-finite cloud.
    """
    xyz_W = np.asarray(xyz_W, dtype=np.float64)
    if xyz_W.ndim != 2 or xyz_W.shape[1] != 3 or len(xyz_W) == 0:
        raise ValueError(f"cloud_frame: need a non-empty (N, 3) cloud, got shape {xyz_W.shape}")
    if not np.all(np.isfinite(xyz_W)):
        raise ValueError("cloud_frame: the cloud has non-finite points")
    return xyz_W.mean(axis=0)


def X_WC(p_WC: np.ndarray) -> RigidTransform:
    """The pose of C in W: a pure translation (C's axes are W's)."""
    return RigidTransform(np.asarray(p_WC, dtype=np.float64).reshape(3))


def cloud_to_C(xyz_W: np.ndarray, p_WC: np.ndarray) -> np.ndarray:
    """Points (N, 3) in W -> C (float64)."""
    return np.asarray(xyz_W, dtype=np.float64) - np.asarray(p_WC, dtype=np.float64).reshape(1, 3)


def cloud_from_C(xyz_C: np.ndarray, p_WC: np.ndarray) -> np.ndarray:
    """Points (N, 3) in C -> W (float64)."""
    return np.asarray(xyz_C, dtype=np.float64) + np.asarray(p_WC, dtype=np.float64).reshape(1, 3)


def hand_cloud_to_C(hand_cloud_W: np.ndarray, p_WC: np.ndarray) -> np.ndarray:
    """The hand cloud (M, 4) [x y z in W, part id] -> (M, 4) float32 [x y z in C, part id]."""
    h = np.array(hand_cloud_W, dtype=np.float64, copy=True)
    if h.ndim != 2 or h.shape[1] != 4 or len(h) == 0:
        raise ValueError(f"the hand point cloud must be a non-empty (M, 4) array [x y z part], got {h.shape}")
    if not np.all(np.isfinite(h)):
        raise ValueError("the hand point cloud has non-finite entries")
    h[:, :3] -= np.asarray(p_WC, dtype=np.float64).reshape(1, 3)
    return h.astype(np.float32)


def contact_points_to_C(contact_points_W: np.ndarray, in_contact: np.ndarray, p_WC: np.ndarray) -> np.ndarray:
    """Pad contact points (18,) or (6, 3) in W -> (6, 3) in C, NaN for pads not in contact (> 0.5)."""
    pts = np.asarray(contact_points_W, dtype=np.float64)
    if pts.size != 3 * NUM_PADS:
        raise ValueError(f"contact points must be ({3 * NUM_PADS},) or ({NUM_PADS}, 3), got {pts.shape}")
    active = np.asarray(in_contact, dtype=np.float64).reshape(NUM_PADS) > 0.5
    pts = pts.reshape(NUM_PADS, 3) - np.asarray(p_WC, dtype=np.float64).reshape(1, 3)
    pts[~active] = np.nan
    return pts


def _as_state(s) -> HandState:
    if isinstance(s, HandState):
        return s
    v = np.asarray(s, dtype=np.float64).reshape(-1)
    if v.shape != (STATE_DIM,):
        raise ValueError(f"a hand state has {STATE_DIM} entries, got {v.shape[0]}")
    if not np.all(np.isfinite(v)):
        raise ValueError("the hand state has non-finite entries")
    return HandState.from_vector(v)


def state_to_C(s_W, p_WC: np.ndarray) -> HandState:
    """A hand state (HandState or (29,)) in W -> the same state in C."""
    return _as_state(s_W).expressed_in(X_WC(p_WC).inverse())


def state_from_C(s_C, p_WC: np.ndarray) -> HandState:
    """A hand state (HandState or (29,)) in C -> the same state in W."""
    return _as_state(s_C).expressed_in(X_WC(p_WC))


@dataclass(frozen=True)
class VisuoTactileObservation:
    """What the classifier and the adapter read, all in frame C.

    Attributes:
      p_WC: (3,) origin of C in W.
      p_vt: (N, 13) float32 P_vt (x y z r g b k c1..c6), the touch now mapped on the object cloud.
      hand_cloud: (M, 4) float32 hand surface points [x y z, part id].
      state: the measured hand state in C.
    """

    p_WC: np.ndarray
    p_vt: np.ndarray
    hand_cloud: np.ndarray
    state: HandState


def visuo_tactile_in_C(xyz_W: np.ndarray, rgb: np.ndarray, in_contact: np.ndarray, intensity: np.ndarray,
                       contact_points_W: np.ndarray, hand_cloud_W: np.ndarray, state_W,
                       mapping_radius: float) -> VisuoTactileObservation:
    """Builds P_vt, the hand cloud and the hand state in C like `AttemptExecutor._record` does.

    Args:
      xyz_W, rgb: the object cloud (N, 3) in W and its colours in [0, 1]; C is its centroid.
      in_contact, intensity: (6,) the pads' 0/1 activity and intensity in [0, 1].
      contact_points_W: (18,) or (6, 3) pad contact points in W (read for active pads only).
      hand_cloud_W: (M, 4) [x y z in W, part id].
      state_W: the measured hand state in W (HandState or (29,)).
      mapping_radius: m, the radius of `map_tactile` (the scenario's ``tactile.mapping_radius``).

    Raises:
      ValueError: on any malformed input (see `map_tactile`, `hand_cloud_to_C`).
    """
    p_WC = cloud_frame(xyz_W)
    points_C = contact_points_to_C(contact_points_W, in_contact, p_WC)
    p_vt = map_tactile(cloud_to_C(xyz_W, p_WC), rgb, in_contact, intensity, points_C, mapping_radius)
    return VisuoTactileObservation(p_WC=p_WC, p_vt=p_vt, hand_cloud=hand_cloud_to_C(hand_cloud_W, p_WC),
                                   state=state_to_C(state_W, p_WC))
