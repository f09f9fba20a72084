"""Knowing before the hold ends that a data-engine attempt's lift has failed.

During an attempt's lift and hold the hand only rises or stays (the sequencer's open-loop stages; nothing
decides again). Once both of these hold, no later step can lift the object, so the label "not lifted" is
already fixed and the rest of the attempt (up to ~1 s of the data engine's ~2 s) need not be simulated:

  (a) the object cannot reach the hand: every hand collision primitive (the capsules and boxes of
      `adadex_drake.hand.spec`, the shapes the contact engine sees) is above the object's highest point
      plus the height its kinetic energy could still buy, and
  (b) the object cannot reach the success criterion's rise on its own: its centre of mass's rise now,
      plus that same height, is below the required rise.

The height kinetic energy buys is bounded by (|v_WO| + |w_WO| r)^2 / (2 g), r the object's largest
distance from its centre of mass (the translational and rotational energy both turned into height; the
table only takes energy away). Both tests keep `margin` (m) of slack for the hand's PD tracking.

Frames: W world (z up); O the object's frame (origin at its centre of mass). Units: metres, seconds.
"""

from __future__ import annotations

import numpy as np
from pydrake.math import RigidTransform, RollPitchYaw

from adadex_drake.hand.model import HandModel
from adadex_drake.hand.spec import Box, Capsule, HandSpec

__all__ = ["GRAVITY", "LiftForesight", "hand_extreme_points"]

GRAVITY = 9.81  # m/s^2


def hand_extreme_points(spec: HandSpec) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Points whose lowest sphere bounds every hand primitive from below.

    Returns (link names, link index (K,), p_LQ (K, 3) m in the link frame, radius (K,) m): a capsule gives
    its two axis end points with its radius, a box its eight corners with radius 0, so the lowest point of
    the hand's collision geometry is min_k (z_WQk - radius_k) exactly.
    """
    names, link_index, points, radii = [], [], [], []
    for link in spec.links:
        if not link.geometry:
            continue
        li = len(names)
        names.append(link.name)
        for g in link.geometry:
            X_LG = RigidTransform(RollPitchYaw(g.rpy), np.asarray(g.xyz, dtype=float))
            if isinstance(g, Capsule):
                p_G = np.array([[0.0, 0.0, -g.length / 2.0], [0.0, 0.0, g.length / 2.0]])
                r = g.radius
            elif isinstance(g, Box):
                half = np.asarray(g.size, dtype=float) / 2.0
                p_G = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
                r = 0.0
            else:
                raise TypeError(f"unsupported hand primitive {type(g).__name__} on link {link.name!r}")
            points.append(p_G @ X_LG.rotation().matrix().T + X_LG.translation())
            link_index += [li] * len(p_G)
            radii += [r] * len(p_G)
    if not points:
        raise ValueError("hand_extreme_points: the hand spec has no collision primitives")
    return names, np.asarray(link_index), np.concatenate(points), np.asarray(radii, dtype=float)


class LiftForesight:
    """Says when an attempt's lift can no longer succeed (see the module docstring).

    Args:
      hand: the hand in the station's plant (finalized).
      object_body: the object's free body in the same plant.
      object_vertices_O: (N, 3) points whose convex hull holds the object's collision geometry, in O (m).
      required_rise: the rise of the centre of mass that counts as lifted (m; the success criterion's
        `min_rise_fraction * lift_height`).
      margin: slack of both tests (m).
    """

    def __init__(self, hand: HandModel, object_body, object_vertices_O: np.ndarray, required_rise: float,
                 margin: float = 0.005):
        vertices = np.asarray(object_vertices_O, dtype=float).reshape(-1, 3)
        if len(vertices) == 0 or not np.all(np.isfinite(vertices)):
            raise ValueError("LiftForesight needs the object's (finite) vertices")
        if not required_rise > 0:
            raise ValueError(f"LiftForesight: required_rise must be > 0, got {required_rise}")
        names, self._link_index, p_LQ, self._radius = hand_extreme_points(hand.spec)
        self._p_LQ = np.hstack([p_LQ, np.ones((len(p_LQ), 1))])  # homogeneous, for X_WL's z row
        self._bodies = [hand.plant.GetBodyByName(name, hand.instance) for name in names]
        self._object_body = object_body
        self._vertices_O = vertices
        self._r_object = float(np.max(np.linalg.norm(vertices, axis=1)))
        self.required_rise = float(required_rise)
        self.margin = float(margin)

    def hand_bottom_z(self, plant_context) -> float:
        """The lowest point of the hand's collision geometry, z in W (m)."""
        z_rows = np.array([body.EvalPoseInWorld(plant_context).GetAsMatrix34()[2] for body in self._bodies])
        z = np.einsum("kj,kj->k", self._p_LQ, z_rows[self._link_index]) - self._radius
        return float(z.min())

    def energy_height(self, plant_context) -> float:
        """The most the object's centre of mass could still rise on its kinetic energy alone (m)."""
        V = self._object_body.EvalSpatialVelocityInWorld(plant_context)
        speed = float(np.linalg.norm(V.translational())) + float(np.linalg.norm(V.rotational())) * self._r_object
        return speed * speed / (2.0 * GRAVITY)

    def failed(self, plant_context, rest_z: float) -> str:
        """"" while the lift may still succeed, else why it cannot. `rest_z`: the centre of mass's z at rest (m)."""
        X_WO = self._object_body.EvalPoseInWorld(plant_context)
        h = self.energy_height(plant_context)
        rise = float(X_WO.translation()[2]) - rest_z
        if rise + h >= self.required_rise - self.margin:
            return ""
        top = float(np.max(self._vertices_O @ X_WO.rotation().matrix()[2])) + float(X_WO.translation()[2])
        bottom = self.hand_bottom_z(plant_context)
        if top + h >= bottom - self.margin:
            return ""
        return (f"the hand ({bottom:.3f} m) is clear above the object ({top:.3f} m) and the object cannot "
                f"rise {self.required_rise:.3f} m on its own (at most {rise + h:.3f} m)")
