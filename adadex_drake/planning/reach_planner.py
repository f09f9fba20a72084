"""Collision-free pre-grasp by Drake InverseKinematics against the *perceived* object.

The planner never sees the true object: it plans against the convex hull of the object point cloud (what a
real robot has) plus the table top, so the same code runs on hardware. The pre-grasp is the grasp's palm
pose backed off along the palm normal with the fingers opened; IK keeps every hand collision primitive at
least `clearance` from the hull and the table, staying close to that nominal pose. The approach from the
pre-grasp to the grasp is a straight palm motion, checked for clearance at waypoints except its last
`contact_zone` metres, where the fingers are meant to reach the surface.
"""


from dataclasses import dataclass

import numpy as np
import trimesh
from pydrake.common import MemoryFile
from pydrake.geometry import (
    Box,
    CollisionFilterDeclaration,
    Convex,
    GeometrySet,
    InMemoryMesh,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.inverse_kinematics import InverseKinematics
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.solvers import SnoptSolver, Solve
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.sequencer import ReachConfig
from adadex_drake.errors import AdadexError
from adadex_drake.hand.model import hand_collision_geometries
from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.planning.hand_kinematics import AddKinematicHand, PadKinematics
from adadex_drake.planning.interpolation import interpolate


@dataclass
class ReachPlan:
    """Waypoints of a reach, all world-frame hand states."""

    pregrasp: HandState
    grasp_open: HandState  # the grasp's palm pose with the pre-shaped (open) fingers
    min_clearance: float  # m, hand-to-environment distance at the pre-grasp
    approach_clearance: float  # m, smallest distance along the approach before the contact zone
    backoff: float  # m, the back-off actually used


class PlanningError(AdadexError, RuntimeError):
    """No collision-free pre-grasp was found."""


def _hull_shape(points_W: np.ndarray) -> Convex:
    hull = trimesh.convex.convex_hull(np.asarray(points_W, dtype=float))
    lines = [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in hull.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in hull.faces]
    return Convex(InMemoryMesh(mesh_file=MemoryFile("\n".join(lines) + "\n", ".obj", "object_hull")))


class ReachPlanner:
    """Plans pre-grasps for one perceived object. Build one per object cloud; `plan` per grasp target."""

    def __init__(self, object_points_W: np.ndarray, table_top_z: float, *, config: ReachConfig | None = None,
                 spec: HandSpec | None = None):
        pts = np.asarray(object_points_W, dtype=float)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4 or not np.all(np.isfinite(pts)):
            raise ValueError(f"ReachPlanner needs a finite (N>=4, 3) object cloud, got shape {pts.shape}")
        self.config = config or ReachConfig()
        self.spec = spec or shadow_hand_spec()
        self.kinematics = PadKinematics(self.spec)
        builder = DiagramBuilder()
        plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
        # Planning needs shapes and distances only: no hydroelastic meshes (they cost time to build).
        self.hand = AddKinematicHand(plant, self.spec)
        world = plant.world_body()
        plant.RegisterCollisionGeometry(world, RigidTransform(), _hull_shape(pts), "object_hull",
                                        ProximityProperties())
        plant.RegisterCollisionGeometry(world, RigidTransform([0, 0, table_top_z - 0.05]), Box(2.0, 2.0, 0.1),
                                        "table", ProximityProperties())
        geoms = hand_collision_geometries(self.hand)
        # Self-collision is the grasp generator's business; planning checks the hand against the scene only.
        scene_graph.collision_filter_manager().Apply(
            CollisionFilterDeclaration().ExcludeWithin(GeometrySet([g for ids in geoms.values() for g in ids])))
        plant.Finalize()
        self.plant = plant
        self.scene_graph = scene_graph
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.plant_context = plant.GetMyMutableContextFromRoot(self.context)
        self._sg_context = scene_graph.GetMyContextFromRoot(self.context)
        self._snopt = SnoptSolver()
        self._plans: dict[bytes, ReachPlan] = {}  # memo: the data engine plans each target twice (start + run)

    # ---- queries ------------------------------------------------------------------------------------
    def clearance(self, s: HandState) -> float:
        """Smallest distance (m) between the hand at s and the hull or table (negative: penetration)."""
        self.hand.set_hand_state(self.plant_context, s)
        query = self.scene_graph.get_query_output_port().Eval(self._sg_context)
        pairs = query.ComputeSignedDistancePairwiseClosestPoints(0.5)
        return min((p.distance for p in pairs), default=np.inf)

    # ---- planning -----------------------------------------------------------------------------------
    def _solve_pregrasp(self, nominal: HandState) -> HandState | None:
        cfg = self.config
        self.hand.set_hand_state(self.plant_context, nominal)  # chart centred on the nominal pose
        ik = InverseKinematics(self.plant, self.plant_context, with_joint_limits=True)
        prog = ik.get_mutable_prog()
        ik.AddMinimumDistanceLowerBoundConstraint(cfg.clearance, 0.01)
        palm = self.hand.palm_body.body_frame()
        # Palm orientation within 10 deg of the grasp's: the approach is a translation along the normal.
        ik.AddOrientationConstraint(self.plant.world_frame(), nominal.X_AP().rotation(), palm,
                                    RotationMatrix(), np.deg2rad(10.0))
        q0 = self.plant.GetPositions(self.plant_context)
        # Stay near the nominal pose: 1/m^2 weights on the root translation, 1/rad^2 on joints.
        w = np.ones(len(q0))
        w[self.hand.root_q_indices()[:3]] = 400.0
        w[self.hand.root_q_indices()[3:]] = 10.0
        prog.AddQuadraticErrorCost(np.diag(w), q0, ik.q())
        prog.SetInitialGuess(ik.q(), q0)
        result = self._snopt.Solve(prog, q0) if self._snopt.available() else Solve(prog)
        q = result.GetSolution(ik.q())
        # SNOPT often ends with "cannot be improved" (info 41) at a feasible point of the non-smooth
        # distance constraint; accept any solution that satisfies every constraint.
        feasible = result.is_success() or all(
            c.evaluator().CheckSatisfied(result.GetSolution(c.variables()), 1e-4) for c in prog.GetAllConstraints())
        if not feasible:
            return None
        self.plant.SetPositions(self.plant_context, q)
        return self.hand.get_hand_state(self.plant_context)

    def plan(self, grasp: HandState) -> ReachPlan:
        """A collision-free pre-grasp and approach for the grasp target `grasp` (world frame).

        Plans are memoised per target (IK is deterministic for a given target, so this only saves time).
        """
        key = np.asarray(grasp.to_vector(), dtype=np.float64).tobytes()
        if key in self._plans:
            return self._plans[key]
        plan = self._plan(grasp)
        if len(self._plans) > 256:
            self._plans.clear()
        self._plans[key] = plan
        return plan

    def _plan(self, grasp: HandState) -> ReachPlan:
        cfg = self.config
        grasp_open = self.kinematics.squeeze_target(grasp, -cfg.open_distance)
        j_open = grasp_open.j
        # Palm normal n_W: the palm faces -y of the palm frame, so backing off moves along +y_P.
        away_W = grasp.X_AP().rotation().matrix()[:, 1]
        backoff = cfg.backoff
        while backoff <= cfg.max_backoff + 1e-9:
            nominal = HandState(grasp.p + backoff * away_W, grasp.q, j_open)
            pre = self._solve_pregrasp(nominal)
            if pre is not None:
                clearance = self.clearance(pre)
                approach = self._approach_clearance(pre, grasp_open)
                return ReachPlan(pre, grasp_open, clearance, approach, backoff)
            backoff += 0.03
        raise PlanningError(
            f"no pre-grasp with {cfg.clearance * 1000:.0f} mm clearance within {cfg.max_backoff:.2f} m of the grasp")

    def _approach_clearance(self, pre: HandState, grasp_open: HandState) -> float:
        cfg = self.config
        length = float(np.linalg.norm(grasp_open.p - pre.p))
        if length <= cfg.contact_zone:
            return np.inf
        u_end = 1.0 - cfg.contact_zone / length
        us = np.linspace(0.0, u_end, cfg.approach_waypoints)
        return min(self.clearance(interpolate(pre, grasp_open, u)) for u in us)

