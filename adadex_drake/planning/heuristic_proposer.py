"""A non-learned grasp proposer: a top-down thumb-opposition grasp across the object's narrow side.

From the object point cloud alone (world frame):
  1. the grasp axis `a` is the cloud's narrowest horizontal principal direction; its width w along `a`;
  2. the palm faces down (-y_P = -z_W) with the fingers pointing along +a (z_P = a), so the index, middle
     and ring pads press the far side and the opposed thumb the near side;
  3. contact points are the cloud's extreme points along +-a at a grasp height 40% of the way down from
     the top (the upper part of the object, where a top-down hand reaches without touching the table);
  4. IK (`planning.contact_ik.ContactIK`: Drake InverseKinematics on a kinematic hand) places the four pads
     on those points, the palm orientation within 25 deg of the template and the joints near a
     thumb-opposition pre-shape.
The result is the grasp state where the pads meet the surface; the sequencer adds the squeeze.

Pre-shaping by size comes from the IK: wider objects open the fingers and thumb more.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from adadex_drake.errors import AdadexError
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.planning.contact_ik import ContactIK, ContactIKConfig, ContactIKError

# Thumb-opposition pre-shape (rad) found by searching the thumb's range for the pose whose pad faces the
# index/middle pads ~6 cm away: THJ5 0.78, THJ4 0.81, THJ2 -0.69.
OPPOSITION_PRESHAPE = {"THJ5": 0.78, "THJ4": 0.81, "THJ2": -0.69, "THJ1": 0.0,
                       "FFJ3": 0.6, "FFJ2": 0.5, "FFJ1": 0.3, "MFJ3": 0.6, "MFJ2": 0.5, "MFJ1": 0.3,
                       "RFJ3": 0.6, "RFJ2": 0.5, "RFJ1": 0.3, "LFJ3": 0.8, "LFJ2": 0.8, "LFJ1": 0.5}


@dataclass
class HeuristicConfig:
    grasp_height_fraction: float = 0.4  # grasp height below the top, as a fraction of the object height
    min_table_clearance: float = 0.02  # m, grasp points stay at least this far above the table
    pad_tolerance: float = 0.004  # m, IK box tolerance on each pad position
    orientation_tolerance: float = np.deg2rad(25.0)
    finger_spacing: float = 0.02  # m, spacing of the finger contacts along x_P (the knuckles are 22 mm apart)
    min_opening: float = 0.025  # m, the shortest empty stretch along the grasp line that a thumb can go into
    #: where the grasp line crosses the object (`grasp_centre`): "mean", the cloud's mean point, or
    #: "column volume", the centroid of the cloud's height map above the table (its mass centre if it is
    #: solid and uniform: a hammer's heavy head pulls it, which the head's few seen points do not).
    centre: str = "mean"
    centre_cell: float = 0.005  # m, the height map's cell for "column volume"
    #: m; "column volume" keeps the mean unless the centroid is at least this far from it in xy (a
    #: symmetric object's difference, up to 8 mm on the registry's clouds, is the cloud's noise, not its mass).
    centre_min_shift: float = 0.01

    def validate(self) -> "HeuristicConfig":
        if self.centre not in GRASP_CENTRES:
            raise ValueError(f"HeuristicConfig.centre must be one of {GRASP_CENTRES}, got {self.centre!r}")
        if not (self.centre_cell > 0 and self.centre_min_shift >= 0):
            raise ValueError(f"HeuristicConfig: centre_cell must be > 0 and centre_min_shift >= 0, got "
                             f"{self.centre_cell}, {self.centre_min_shift}")
        return self


GRASP_CENTRES = ("mean", "column volume")


def grasp_centre(points_W: np.ndarray, table_top_z: float, method: str = "mean", cell: float = 0.005,
                 min_shift: float = 0.0) -> np.ndarray:
    """The point (W, m) the grasp line goes through, for a cloud (N, 3) in W.

    "mean": the cloud's mean. "column volume": x, y the centroid of the cloud's height map (each occupied
    `cell` x `cell` column weighted by its highest point's height above the table, i.e. the volume under the
    seen top surface), z the mean's, unless that is less than `min_shift` (m) from the mean in xy, where the
    mean is kept. Cameras see a surface, so a long thin part (a handle) holds more of the
    cloud's points than its share of the mass; the columns weigh by volume instead.
    """
    pts = np.asarray(points_W, dtype=float)
    c = pts.mean(axis=0)
    if method == "mean":
        return c
    if method != "column volume":
        raise ValueError(f"grasp_centre: method must be one of {GRASP_CENTRES}, got {method!r}")
    cells = np.floor(pts[:, :2] / cell).astype(np.int64)
    keys, inverse = np.unique(cells, axis=0, return_inverse=True)
    top = np.full(len(keys), -np.inf)
    np.maximum.at(top, inverse.ravel(), pts[:, 2])
    height = np.clip(top - table_top_z, 0.0, None)
    if height.sum() <= 0:
        return c
    xy = ((keys + 0.5) * cell * height[:, None]).sum(axis=0) / height.sum()
    if np.linalg.norm(xy - c[:2]) < min_shift:
        return c
    return np.array([xy[0], xy[1], c[2]])


class GraspProposalError(AdadexError, RuntimeError):
    pass


class HeuristicGraspProposer:
    """Proposes a grasp HandState (world frame) from an object point cloud."""

    def __init__(self, *, table_top_z: float, config: HeuristicConfig | None = None, ik: ContactIK | None = None):
        """ik: a `ContactIK` to share (its tolerances then rule); default one built from the config's."""
        self.config = (config or HeuristicConfig()).validate()
        self.table_top_z = table_top_z
        self.ik = ik or ContactIK(shadow_hand_spec(), ContactIKConfig(
            pad_tolerance=self.config.pad_tolerance, orientation_tolerance=self.config.orientation_tolerance))
        self.j_nominal = opposition_preshape(self.ik.spec)

    def propose(self, points_W: np.ndarray) -> HandState:
        """The grasp across the cloud's narrowest horizontal direction (the first of `hypotheses`)."""
        return self.solve(self.hypotheses(points_W, yaw_offsets=(0.0,), height_fractions=(None,))[0])

    def hypotheses(self, points_W: np.ndarray, *, yaw_offsets=(0.0,), height_fractions=(None,),
                   both_sides: bool = False, outer_wall: bool = False) -> list["ContactHypothesis"]:
        """Thumb-opposition contact hypotheses on the cloud, before IK.

        For each yaw offset (rad, about +z_W from the narrowest horizontal direction) and grasp height
        fraction (None: the config's), the index / middle / ring pads go on the cloud's far extreme and the
        thumb on the near one; `both_sides` adds the mirrored hypothesis (thumb on the far side). The first
        hypothesis with offset 0 and the config's height is the heuristic's grasp.

        `outer_wall`: the thumb goes instead on the inner side of the outermost wall along the grasp line,
        a pinch of a bowl's rim or a ring's tube: going inwards from the far extreme, the first empty
        stretch of at least `min_opening` in the cloud, if nothing of the cloud lies above its middle (an
        opening; a solid object's top face would). Where there is no such opening the hypothesis is the
        whole-object one, and its label says "whole".
        """
        pts = np.asarray(points_W, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 16:
            raise GraspProposalError(f"need at least 16 object points, got {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise GraspProposalError("object point cloud has non-finite points")
        cfg = self.config
        mean = pts.mean(axis=0)
        xy = pts[:, :2] - mean[:2]
        evals, evecs = np.linalg.eigh(xy.T @ xy / len(xy))
        c = grasp_centre(pts, self.table_top_z, cfg.centre, cfg.centre_cell, cfg.centre_min_shift)
        a0 = np.array([*evecs[:, 0], 0.0])  # narrowest horizontal direction
        # Point the fingers away from the cameras' side (+x world) when ambiguous, for a consistent choice.
        if a0[0] < 0:
            a0 = -a0
        top, bottom = pts[:, 2].max(), pts[:, 2].min()
        out = []
        for fraction in height_fractions:
            f = cfg.grasp_height_fraction if fraction is None else float(fraction)
            z_g = max(top - f * (top - bottom), self.table_top_z + cfg.min_table_clearance)
            slab = pts[np.abs(pts[:, 2] - z_g) < 0.01]
            if len(slab) < 8:
                slab = pts
            for yaw in yaw_offsets:
                cy, sy = np.cos(yaw), np.sin(yaw)
                a_yaw = np.array([cy * a0[0] - sy * a0[1], sy * a0[0] + cy * a0[1], 0.0])
                for a in ((a_yaw, -a_yaw) if both_sides else (a_yaw,)):
                    label = f"yaw {np.rad2deg(yaw):+.0f} deg, height {f:.2f}" + (", mirrored" if a is not a_yaw else "")
                    out.append(self._hypothesis(slab, c, a, z_g, label, pts if outer_wall else None))
        return out

    def _hypothesis(self, slab, c, a, z_g, label, cloud=None) -> "ContactHypothesis":
        """cloud: the whole cloud, to look for an outer wall (None: the whole-object hypothesis)."""
        cfg = self.config
        x_axis = np.cross([0.0, 0.0, 1.0], a)  # x_P = y_P x z_P with y_P = +z_W, z_P = a
        proj = (slab - c) @ a
        lateral = (slab - c) @ x_axis
        far = self._extreme(slab, proj, lateral, +1)
        near = self._extreme(slab, proj, lateral, -1)
        if cloud is not None:
            inner = self._outer_wall_inside(cloud, slab, c, a, z_g, proj, lateral)
            label += ", whole" if inner is None else ", outer wall"
            near = near if inner is None else inner
        R_WP, initial = top_down_start(a, 0.5 * (far + near), z_g, self.j_nominal)
        targets = {1: far + cfg.finger_spacing * x_axis, 2: far, 3: far - cfg.finger_spacing * x_axis, 5: near}
        return ContactHypothesis(targets=targets, R_WP=R_WP, initial=initial, label=label)

    def _outer_wall_inside(self, cloud, slab, c, a, z_g, proj, lateral):
        """The innermost cloud point of the outermost wall along +a, None without an opening behind it."""
        central = np.abs(lateral) < 0.015
        sel, p = (slab[central], proj[central]) if central.sum() >= 3 else (slab, proj)
        order = np.argsort(-p)
        gaps = -np.diff(p[order])
        cut = np.flatnonzero(gaps >= self.config.min_opening)
        if len(cut) == 0:
            return None
        i = order[cut[0]]
        mid = c[:2] + a[:2] * (p[i] - 0.5 * gaps[cut[0]])
        above = (np.linalg.norm(cloud[:, :2] - mid, axis=1) < 0.01) & (cloud[:, 2] > z_g + 0.005)
        return None if above.sum() >= 3 else sel[i]

    @staticmethod
    def _extreme(slab, proj, lateral, sign):
        central = np.abs(lateral) < 0.015
        sel = slab[central] if central.sum() >= 3 else slab
        p = proj[central] if central.sum() >= 3 else proj
        return sel[np.argmax(sign * p)]

    def solve(self, h: "ContactHypothesis") -> HandState:
        """The hypothesis's grasp by IK (`ContactIK`); GraspProposalError if no configuration reaches it."""
        try:
            return self.ik.solve(h.targets, h.R_WP, h.initial)
        except ContactIKError:
            width = np.linalg.norm(h.targets[2] - h.targets[5])
            raise GraspProposalError(f"no thumb-opposition grasp reaches width {width:.3f} m") from None


def opposition_preshape(spec) -> np.ndarray:
    """The 22 joints (rad) of `OPPOSITION_PRESHAPE` for `spec` (unlisted joints 0)."""
    names = spec.joint_names()
    j = np.zeros(len(names))
    for name, value in OPPOSITION_PRESHAPE.items():
        j[names.index(name)] = value
    return j


def top_down_start(a: np.ndarray, middle: np.ndarray, z_g: float, j: np.ndarray) -> tuple[RotationMatrix, HandState]:
    """The thumb-opposition template across the horizontal unit direction `a` (W, z up): R_WP with the palm
    facing down (y_P = +z_W) and the fingers along +a (z_P = a), and the IK's start, the palm above the grasp
    points (`middle`, m, at height `z_g`) with the thumb-side knuckles over the near side, joints `j`."""
    x_axis = np.cross([0.0, 0.0, 1.0], a)
    R_WP = RotationMatrix(np.column_stack([x_axis, [0.0, 0.0, 1.0], a]))
    p0 = np.array([*np.asarray(middle)[:2], z_g]) + np.array([0, 0, 0.07]) - 0.07 * np.asarray(a)
    return R_WP, HandState.from_pose(RigidTransform(R_WP, p0), j)


@dataclass(frozen=True)
class ContactHypothesis:
    """Where the pads should touch (pad id -> point, W, m), the palm's template rotation R_WP, and the IK's
    start (its joints the nominal pre-shape); `label` says how it was made."""

    targets: dict
    R_WP: RotationMatrix
    initial: HandState
    label: str = ""
