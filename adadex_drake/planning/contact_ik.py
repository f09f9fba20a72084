"""The hand placed on chosen contact points by inverse kinematics: the decoder from contacts to a grasp.

`ContactIK.solve` puts the origin of each requested pad frame on its target point (world frame W, m; a box
of half-width `pad_tolerance`), keeps the palm within `orientation_tolerance` (rad) of a template rotation
R_WP, and otherwise stays as close as it can to a nominal set of the 22 joints (quadratic cost, 1 per
rad^2; the 6-DoF root is free, or with `root_position_weight` its position is pulled towards the start's,
that weight per m^2). Drake's `InverseKinematics` on the kinematic hand, solved by SNOPT.

The result is the grasp state where the pads meet the surface; the sequencer adds the squeeze. Both the
heuristic proposer (its contacts: the cloud's extreme points) and the contact-map proposer (its contacts:
the regions of a contact map) decode their contacts with this one solver.
"""

from dataclasses import dataclass

import numpy as np
from pydrake.math import RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.solvers import SnoptSolver

from adadex_drake.errors import AdadexError
from adadex_drake.hand.spec import HandSpec
from adadex_drake.hand.state import HandState
from adadex_drake.planning.hand_kinematics import PadKinematics

__all__ = ["ContactIK", "ContactIKConfig", "ContactIKError"]


class ContactIKError(AdadexError, RuntimeError):
    """No hand configuration reaches the requested contacts within the tolerances."""


@dataclass
class ContactIKConfig:
    """Tolerances of `ContactIK` (m, rad) and the feasibility check's tolerance on a non-converged solve."""

    pad_tolerance: float = 0.004
    orientation_tolerance: float = float(np.deg2rad(25.0))
    constraint_tolerance: float = 1e-3

    def validate(self) -> "ContactIKConfig":
        for name in ("pad_tolerance", "orientation_tolerance", "constraint_tolerance"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ContactIKConfig.{name} must be finite and > 0, got {v}")
        return self


class ContactIK:
    """Drake IK that places pads on target points; see the module docstring.

    Args:
      spec: the hand (default ShadowHand).
      config: `ContactIKConfig` (defaults if None).
    """

    def __init__(self, spec: HandSpec | None = None, config: ContactIKConfig | None = None):
        self.kin = PadKinematics(spec)
        self.spec = self.kin.spec
        self.config = (config or ContactIKConfig()).validate()

    def solve(self, targets_W: dict[int, np.ndarray], R_WP: RotationMatrix, initial: HandState, *,
              root_position_weight: float = 0.0, normals_W: dict[int, np.ndarray] | None = None,
              normal_tolerance: float = np.pi / 2) -> HandState:
        """The hand state (W) with pad k's frame origin at `targets_W[k]` for each key k (pad ids 1..6).

        R_WP: the palm's template rotation; initial: the start of the solve, whose 22 joints are also the
        nominal the cost pulls towards; root_position_weight (per m^2, >= 0): the pull of the palm's position
        towards the start's (0: free); normals_W: pad id -> the surface's outward unit normal at its target
        (W): that pad's outward normal (+z of F) is kept within `normal_tolerance` (rad) of its opposite, so
        the pad faces the surface. Raises ContactIKError if the constraints are not met, ValueError for
        an unknown pad id or a non-finite target or normal.
        """
        cfg = self.config
        kin = self.kin
        for pad, p in targets_W.items():
            if not 1 <= int(pad) <= 6:
                raise ValueError(f"ContactIK: unknown pad id {pad}")
            if not np.all(np.isfinite(p)):
                raise ValueError(f"ContactIK: the target of pad {pad} is not finite: {p}")
        normals_W = normals_W or {}
        for pad, n in normals_W.items():
            if pad not in targets_W:
                raise ValueError(f"ContactIK: a normal for pad {pad}, which has no target")
            if not (np.all(np.isfinite(n)) and np.linalg.norm(n) > 1e-9):
                raise ValueError(f"ContactIK: the surface normal of pad {pad} is not a finite non-zero vector: {n}")
        if not 0.0 < normal_tolerance <= np.pi:
            raise ValueError(f"ContactIK: normal_tolerance must lie in (0, pi], got {normal_tolerance}")
        if not (np.isfinite(root_position_weight) and root_position_weight >= 0):
            raise ValueError(f"ContactIK: root_position_weight must be finite and >= 0, got {root_position_weight}")
        kin.set_state(initial)
        ik = InverseKinematics(kin.plant, kin.context, with_joint_limits=True)
        prog = ik.get_mutable_prog()
        world = kin.plant.world_frame()
        tol = np.full(3, cfg.pad_tolerance)
        for pad, p in targets_W.items():
            p = np.asarray(p, dtype=float)
            ik.AddPositionConstraint(kin.hand.pad_frame(int(pad)), np.zeros(3), world, p - tol, p + tol)
        for pad, n in normals_W.items():
            n = np.asarray(n, dtype=float)
            ik.AddAngleBetweenVectorsConstraint(world, -n / np.linalg.norm(n), kin.hand.pad_frame(int(pad)),
                                                np.array([0.0, 0.0, 1.0]), 0.0, normal_tolerance)
        ik.AddOrientationConstraint(world, R_WP, kin.hand.palm_body.body_frame(), RotationMatrix(),
                                    cfg.orientation_tolerance)
        q0 = kin.plant.GetPositions(kin.context)
        w = np.full(len(q0), 1.0)
        root = kin.hand.root_q_indices()
        w[root] = 0.0
        w[root[:3]] = root_position_weight  # root_x, root_y, root_z: the palm origin in the root chart
        prog.AddQuadraticErrorCost(np.diag(w), q0, ik.q())
        result = SnoptSolver().Solve(prog, q0)
        q = result.GetSolution(ik.q())
        ok = result.is_success() or all(
            c.evaluator().CheckSatisfied(result.GetSolution(c.variables()), cfg.constraint_tolerance)
            for c in prog.GetAllConstraints())
        if not ok:
            raise ContactIKError(f"no hand configuration reaches the contacts of pads {sorted(targets_W)}")
        kin.plant.SetPositions(kin.context, q)
        return kin.hand.get_hand_state(kin.context).clamped(kin.spec)
