"""The policy's observation: hand proprioception, its command, the target grasp, touch, object features.

Everything a real robot has: the measured hand state, the policy's own command (the PD target it
increments), the goal grasp from the grasp proposer, the six pads' touch, and a fixed encoding of the
object cloud the cameras saw at reset. No ground-truth object pose.

Frame: C, the object-centred record frame of `adadex_drake.data.executor` (origin at the centroid of the
perceived cloud at reset, axes parallel to the world W, z up). Orientations enter as the first two columns
of the rotation matrix R_CP (continuous, unlike a quaternion); differences as rotation vectors in C.
Every block is divided by a typical magnitude so entries are O(1); the vector is clipped to
[-OBS_CLIP, OBS_CLIP].

Layout (`OBS_LAYOUT`, 196 floats):

    block               size  content (unit before scaling)                       scale
    hand_p                3   p_CP measured palm position (m)                      0.1 m
    hand_R                6   R_CP[:, 0], R_CP[:, 1]                               1
    hand_j               22   measured joints (rad)                                1 rad
    hand_v                3   v_WP palm translational velocity (m/s)               0.5 m/s
    command_minus_hand   28   command (-) measured: dp (m), dw (rad), dj (rad)     max step sizes
    target_p              3   p_CG target palm position (m)                        0.1 m
    target_R              6   R_CG[:, 0], R_CG[:, 1]                               1
    target_j             22   target joints (rad)                                  1 rad
    target_minus_command 28   target (-) command: dp, dw, dj                       0.05 m, 0.3 rad, 0.3 rad
    squeeze_j            22   joints of the closing target minus target joints     0.3 rad
    intensity             6   pad intensities c in [0, 1], pads 1..6               1
    in_contact            6   pad contact flags 0/1                                1
    object_extent         3   cloud extent along x, y, z of C (m)                  0.1 m
    object_z              2   lowest and highest cloud z in C (m)                  0.1 m
    object_axis           2   cos 2a, sin 2a of the cloud's long horizontal axis   1
    object_bps           32   basis-point distances to the cloud (m)              0.05 m
    palm_rise             1   palm height above its height at reset (m)            0.2 m
    phase                 1   t / episode_time                                     1
"""

import numpy as np

from adadex_drake.hand.state import HandState

OBS_CLIP = 10.0

ACTION_DIM = 28  # [dp (3), dw (3), dj (22)] in [-1, 1]


def obs_layout(bps_points: int = 32) -> list[tuple[str, int]]:
    return [("hand_p", 3), ("hand_R", 6), ("hand_j", 22), ("hand_v", 3), ("command_minus_hand", 28),
            ("target_p", 3), ("target_R", 6), ("target_j", 22), ("target_minus_command", 28),
            ("squeeze_j", 22), ("intensity", 6), ("in_contact", 6), ("object_extent", 3), ("object_z", 2),
            ("object_axis", 2), ("object_bps", bps_points), ("palm_rise", 1), ("phase", 1)]


OBS_LAYOUT = obs_layout()

# Scales of the goal blocks: target_minus_command (m, rad, rad) and squeeze_j (rad).
TARGET_MINUS_COMMAND_SCALES = (0.05, 0.3, 0.3)
SQUEEZE_SCALE = 0.3


def obs_slices(bps_points: int = 32) -> dict[str, slice]:
    """Block name -> its slice of the observation vector."""
    out, i = {}, 0
    for name, n in obs_layout(bps_points):
        out[name] = slice(i, i + n)
        i += n
    return out


def obs_dim(bps_points: int = 32) -> int:
    return sum(n for _, n in obs_layout(bps_points))


def basis_points(n: int, radius: float) -> np.ndarray:
    """n fixed points (m) on a Fibonacci sphere of `radius` about C's origin: the Basis Point Set."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return radius * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def object_features(xyz_C: np.ndarray, bps: np.ndarray) -> np.ndarray:
    """The object block (39 floats with 32 basis points, scaled): extents, z range, long axis, BPS.

    Computed once per episode from the perceived cloud `xyz_C` (N, 3), m, frame C."""
    xyz_C = np.asarray(xyz_C, dtype=np.float64)
    lo, hi = xyz_C.min(axis=0), xyz_C.max(axis=0)
    xy = xyz_C[:, :2] - xyz_C[:, :2].mean(axis=0)
    _, evecs = np.linalg.eigh(xy.T @ xy / len(xy))
    a = np.arctan2(evecs[1, 1], evecs[0, 1])  # the long horizontal axis; 2a removes its sign ambiguity
    d = np.sqrt(((bps[:, None, :] - xyz_C[None, :, :]) ** 2).sum(axis=2)).min(axis=1)
    return np.concatenate([(hi - lo) / 0.1, [lo[2] / 0.1, hi[2] / 0.1], [np.cos(2 * a), np.sin(2 * a)], d / 0.05])


def _R6(s: HandState) -> np.ndarray:
    R = s.X_AP().rotation().matrix()
    return np.concatenate([R[:, 0], R[:, 1]])


def state_difference(a: HandState, b: HandState, scales) -> np.ndarray:
    """b (-) a as [dp, dw, dj] (the correction from a to b), divided by (position, rotation, joint) scales."""
    d = a.correction_to(b)
    return np.concatenate([d[:3] / scales[0], d[3:6] / scales[1], d[6:] / scales[2]])


def build_observation(*, hand_C: HandState, v_WP: np.ndarray, command_C: HandState, target_C: HandState,
                      closed_j: np.ndarray, intensity: np.ndarray, in_contact: np.ndarray,
                      object_block: np.ndarray, palm_rise: float, phase: float, step_scales) -> np.ndarray:
    """The observation vector (float32) in the order of `obs_layout`.

    Args:
      hand_C, command_C, target_C: measured, commanded and target hand states in C.
      v_WP: (3,) palm velocity, m/s (world axes = C axes).
      closed_j: (22,) joints of the closing (squeeze) target, rad.
      intensity, in_contact: (6,) pad touch.
      object_block: `object_features` of the reset cloud.
      palm_rise: m; phase: t / episode_time.
      step_scales: (max_position_step, max_rotation_step, max_joint_step) of the action.
    """
    parts = [
        hand_C.p / 0.1, _R6(hand_C), hand_C.j, np.asarray(v_WP) / 0.5,
        state_difference(hand_C, command_C, step_scales),
        target_C.p / 0.1, _R6(target_C), target_C.j,
        state_difference(command_C, target_C, TARGET_MINUS_COMMAND_SCALES),
        (np.asarray(closed_j) - target_C.j) / SQUEEZE_SCALE,
        np.asarray(intensity, dtype=float), np.asarray(in_contact, dtype=float),
        object_block, [palm_rise / 0.2], [phase],
    ]
    obs = np.concatenate([np.asarray(p, dtype=np.float64).reshape(-1) for p in parts])
    return np.clip(np.nan_to_num(obs, nan=0.0, posinf=OBS_CLIP, neginf=-OBS_CLIP), -OBS_CLIP, OBS_CLIP).astype(
        np.float32)
