"""The grasp success criterion, shared by episodes, the data engine and the evaluation.

Success (the paper's criterion, made exact):
  - lifted: at the end of the hold the object's centre has risen at least `min_rise_fraction` (80%) of the
    commanded lift height above where it rested;
  - held without slipping: from the start to the end of the hold after lift-off, the object's pose in the
    palm frame moves by less than `max_slip` (2 cm) and turns by less than `max_slip_angle` (15 deg).
Both must hold. The failure reason names the first that does not.

An episode also ends as a failure, as soon as it happens, when the object's origin drops below the
underside of the table slab (`off_table_reason`): with point contact a hard squeeze against the table
can push a thin object through it (tunnelling), or the hand can knock it off. After either it falls
without end, and the free body's quaternion drifts until the simulation produces NaN (Drake does not
renormalize it, drake#14800).
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform

from adadex_drake.hand.state import quat_geodesic_angle


@dataclass
class SuccessCriteria:
    min_rise_fraction: float = 0.8
    max_slip: float = 0.02  # m
    max_slip_angle: float = float(np.deg2rad(15.0))  # rad
    push_duration: float = 0.5  # s per direction
    push_rest: float = 0.2  # s between pushes
    push_max_displacement: float = 0.05  # m
    push_max_angle: float = float(np.deg2rad(15.0))  # rad


def off_table_reason(p_WO: np.ndarray, table_size, table_top_z: float, t: float) -> str:
    """"" while the object's origin p_WO (m, world; the table top centred on the world origin) is above the
    table slab's underside, else the failure reason: pushed through the table (above the slab's footprint)
    or fell off it. No resting or grasped object has its origin there."""
    bottom = table_top_z - float(table_size[2])
    z = float(p_WO[2])
    if z >= bottom:
        return ""
    if abs(float(p_WO[0])) <= 0.5 * float(table_size[0]) and abs(float(p_WO[1])) <= 0.5 * float(table_size[1]):
        return (f"object pushed through the table at {t:.2f} s (its origin at z = {z:.3f} m, below the slab's "
                f"underside at {bottom:.3f} m; a point-contact tunnelling artefact)")
    return f"object fell off the table at {t:.2f} s"


#: Speeds no grasp, lift or drop reaches (an object dropped from the 0.2 m lift lands at ~2 m/s): past them
#: the contact solution has blown up, and the next steps turn the free body's state to NaN.
EJECTED_SPEED = 5.0  # m/s
EJECTED_SPIN = 200.0  # rad/s


def ejected_reason(V_WO, t: float) -> str:
    """"" while the object's spatial velocity V_WO (world; rad/s and m/s) is physical, else the failure
    reason: the object was ejected (a contact blow-up), so the run stops before its state turns to NaN."""
    w, v = V_WO.rotational(), V_WO.translational()
    w2, v2 = float(w.dot(w)), float(v.dot(v))  # squared: checked after every step of an attempt
    if v2 <= EJECTED_SPEED**2 and w2 <= EJECTED_SPIN**2:  # False for NaN too
        return ""
    w, v = np.sqrt(w2), np.sqrt(v2)
    return (f"object ejected at {t:.2f} s ({v:.1f} m/s, {w:.0f} rad/s: the contact solution blew up; "
            f"limits {EJECTED_SPEED:g} m/s, {EJECTED_SPIN:g} rad/s)")


def object_lost_reason(p_WO: np.ndarray, V_WO, table_size, table_top_z: float, t: float) -> str:
    """"" while the object is on or above the table and moving physically, else why the run stops: the
    reason of `off_table_reason` (position p_WO, m) or of `ejected_reason` (spatial velocity V_WO)."""
    return off_table_reason(p_WO, table_size, table_top_z, t) or ejected_reason(V_WO, t)


def pose_change(X0: RigidTransform, X1: RigidTransform) -> tuple[float, float]:
    """(distance m, angle rad) between two poses of the same frame."""
    moved = float(np.linalg.norm(X1.translation() - X0.translation()))
    turned = quat_geodesic_angle(X0.rotation().ToQuaternion().wxyz(), X1.rotation().ToQuaternion().wxyz())
    return moved, float(turned)


def lift_failure_reason(rise: float, lift_height: float, slip: float, slip_angle: float,
                        criteria: SuccessCriteria) -> str:
    """"" if the lift succeeded, else why not. `rise` and `slip` in m, `slip_angle` in rad."""
    if rise < criteria.min_rise_fraction * lift_height:
        return f"object not lifted (rose {rise:.3f} m of {lift_height:.3f} m)"
    if slip > criteria.max_slip or slip_angle > criteria.max_slip_angle:
        return (f"object slipped in the hand during the hold ({slip * 100:.1f} cm, "
                f"{np.rad2deg(slip_angle):.0f} deg)")
    return ""
