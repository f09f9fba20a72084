"""Adds the ShadowHand with its 6-DoF root to a MultibodyPlant and converts HandState <-> plant.

The root. The paper moves the hand by setting the root pose directly; we track the commanded root pose with
stiff implicit PD (SAP) on six single-DoF joints: prismatic x, y, z then revolute z, y, x, expressed in a
root *chart* frame R. The chain's orientation is R_RP = Rz(yaw) Ry(pitch) Rx(roll), which is singular at
pitch = +-90 deg. To reach any orientation without passing near that singularity, R is a context
parameter (a `FixedOffsetFrame` on the world) that `HandModel.set_root_chart` re-centres on the
commanded orientation: within an episode the hand then turns by far less than 90 deg relative to R. The
physical pose is kept exactly when the chart moves. The chart pitch joint is limited to +-80 deg as a guard.

Gravity is disabled on the hand: the real hand hangs on an arm whose controller compensates gravity, and
the paper's root is kinematic. Objects and the table keep gravity.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.geometry import (
    AddContactMaterial,
    Capsule,
    CollisionFilterDeclaration,
    GeometrySet,
    ProximityProperties,
    RoleAssign,
    SceneGraph,
    Sphere,
)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.multibody.tree import (
    FixedOffsetFrame,
    ModelInstanceIndex,
    PdControllerGains,
    PrismaticJoint,
    RevoluteJoint,
    SpatialInertia,
    UnitInertia,
)

from adadex_drake.hand.sdf import shipped_sdf_path
from adadex_drake.hand.spec import NUM_JOINTS, HandSpec, shadow_hand_spec
from adadex_drake.hand.state import HandState

ROOT_JOINT_NAMES = ("root_x", "root_y", "root_z", "root_yaw", "root_pitch", "root_roll")

# Root PD: the hand (~0.6 kg) tracks the commanded pose like a stiff arm. 5000 N/m leaves ~1 mm of error
# under a 5 N grasp reaction; 150 Ns/m is about critical damping for the hand's mass. Rotation: 200 Nm/rad
# with ~3e-3 kg m^2 of hand inertia, damping 2 Nm s/rad is about critical. Effort limits are an arm's
# wrist capacity, far above what a grasp needs.
ROOT_TRANSLATION_GAINS = dict(kp=5000.0, kd=150.0, effort=300.0)
ROOT_ROTATION_GAINS = dict(kp=200.0, kd=2.0, effort=50.0)
_PITCH_GUARD = np.deg2rad(80.0)
# The five intermediate root bodies carry a token mass so the articulated inertia stays well conditioned.
_ROOT_LINK_MASS = 1e-3


@dataclass
class HandModel:
    """Handles into a plant that holds the hand. Built by `AddShadowHand`; valid after `Finalize()`.

    Index arrays address the full plant position vector q (size plant.num_positions()) and velocity v.
    """

    plant: MultibodyPlant
    spec: HandSpec
    instance: ModelInstanceIndex
    chart_frame: FixedOffsetFrame
    palm_body: object
    root_joints: list = field(default_factory=list)
    joints: list = field(default_factory=list)  # 22, in the state order

    # ---- index maps (after Finalize) ----------------------------------------------------------------
    def root_q_indices(self) -> np.ndarray:
        return np.array([j.position_start() for j in self.root_joints])

    def joint_q_indices(self) -> np.ndarray:
        return np.array([j.position_start() for j in self.joints])

    def root_v_indices(self) -> np.ndarray:
        return np.array([j.velocity_start() for j in self.root_joints])

    def joint_v_indices(self) -> np.ndarray:
        return np.array([j.velocity_start() for j in self.joints])

    def actuator_joint_order(self) -> list[int]:
        """For each actuator of the hand instance (in the plant's actuator order), its index into
        the 28 hand coordinates [root 6, joints 22]."""
        coord_of = {j.index(): k for k, j in enumerate(self.root_joints + self.joints)}
        order = []
        for a in self.plant.GetJointActuatorIndices(self.instance):
            order.append(coord_of[self.plant.get_joint_actuator(a).joint().index()])
        return order

    def pad_frame(self, pad_id: int):
        return self.plant.GetFrameByName(f"pad_{self.spec.pad(pad_id).name}", self.instance)

    def pad_body(self, pad_id: int):
        return self.plant.GetBodyByName(self.spec.pad(pad_id).link, self.instance)

    # ---- chart --------------------------------------------------------------------------------------
    def root_chart(self, context) -> RigidTransform:
        """X_WR: the root chart frame's pose in world (a context parameter)."""
        return self.chart_frame.GetPoseInParentFrame(context)

    def set_root_chart(self, context, X_WR: RigidTransform) -> None:
        """Moves the root chart to X_WR keeping the hand's physical pose and velocity unchanged."""
        plant_context = context
        X_WP = self.palm_body.EvalPoseInWorld(plant_context)
        V_WP = self.palm_body.EvalSpatialVelocityInWorld(plant_context)
        self.chart_frame.SetPoseInParentFrame(plant_context, X_WR)
        q = self.plant.GetPositions(plant_context)
        v = self.plant.GetVelocities(plant_context)
        q[self.root_q_indices()] = root_positions_from_pose(X_WP, X_WR)
        v[self.root_v_indices()] = _root_rates(q[self.root_q_indices()], X_WR, V_WP)
        self.plant.SetPositions(plant_context, q)
        self.plant.SetVelocities(plant_context, v)

    # ---- HandState <-> plant ------------------------------------------------------------------------
    def get_hand_state(self, plant_context) -> HandState:
        """s of the palm in world from the plant's state."""
        X_WP = self.palm_body.EvalPoseInWorld(plant_context)
        q = self.plant.GetPositions(plant_context)
        return HandState.from_pose(X_WP, q[self.joint_q_indices()])

    def set_hand_state(self, plant_context, s: HandState, *, recentre_chart: bool = True) -> None:
        """Poses the hand at s (world frame) with zero velocity; by default the chart is centred on s."""
        if recentre_chart:
            self.chart_frame.SetPoseInParentFrame(plant_context, chart_centred_on(s))
        X_WR = self.root_chart(plant_context)
        q = self.plant.GetPositions(plant_context)
        v = self.plant.GetVelocities(plant_context)
        q[self.root_q_indices()] = root_positions_from_pose(s.X_AP(), X_WR)
        q[self.joint_q_indices()] = s.j
        v[self.root_v_indices()] = 0.0
        v[self.joint_v_indices()] = 0.0
        self.plant.SetPositions(plant_context, q)
        self.plant.SetVelocities(plant_context, v)

    def hand_coordinates_from_state(self, s: HandState, X_WR: RigidTransform) -> np.ndarray:
        """The 28 hand coordinates [root 6 in chart R, joints 22] that put the hand at s."""
        return np.concatenate([root_positions_from_pose(s.X_AP(), X_WR), s.j])


def chart_centred_on(s: HandState) -> RigidTransform:
    """A root chart whose origin and axes are the palm pose of s: the root joints read zero there."""
    return s.X_AP()


#: orientations checked along a turn by `chart_covers` / `chart_along` (every ~10 deg of a half turn)
_TURN_SAMPLES = 19


def chart_covers(X_WR: RigidTransform, R_WA, R_WB, *, max_pitch: float = np.deg2rad(60.0)) -> bool:
    """Whether chart X_WR reads every palm orientation on the geodesic from R_WA to R_WB (RotationMatrix)
    with |pitch| <= max_pitch (rad) and no jump of the yaw or roll angle across +-pi."""
    return _path_pitch(X_WR.rotation(), R_WA, R_WB) <= max_pitch


def chart_along(R_WA, R_WB, p_WO) -> RigidTransform:
    """A root chart (origin p_WO, metres) in which the palm can turn from orientation R_WA to R_WB
    (RotationMatrix) along their geodesic without leaving it: the chart centred on the geodesic's midpoint,
    or the one whose yaw axis is the rotation axis (there the pitch stays at asin of the axis's palm-x
    component), whichever keeps the smaller |pitch| along the way. A half turn of the palm about any axis
    is covered, where a chart centred on either end leaves it at 80 deg of pitch."""
    R_AB = R_WA.inverse() @ R_WB
    aa = R_AB.ToAngleAxis()
    R_mid = R_WA @ RotationMatrix(AngleAxis(0.5 * aa.angle(), aa.axis()))
    n = aa.axis()  # the rotation axis, in A's frame and the midpoint's (both rotate about it)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, n)
    x /= np.linalg.norm(x)
    C = RotationMatrix(np.column_stack([x, np.cross(n, x), n]))  # C e_z = n
    yaw0 = RollPitchYaw(C.inverse()).yaw_angle()
    C = C @ RotationMatrix.MakeZRotation(yaw0)  # the chart reads yaw 0 at the midpoint
    candidates = [R_mid, R_mid @ C]
    best = min(candidates, key=lambda R_WR: _path_pitch(R_WR, R_WA, R_WB))
    return RigidTransform(best, np.asarray(p_WO, dtype=float))


def _path_pitch(R_WR, R_WA, R_WB) -> float:
    """The largest |pitch| (rad) chart R_WR reads along the geodesic from R_WA to R_WB; inf when its yaw or
    roll jumps across +-pi on the way (the command would wrap around)."""
    R_AB = R_WA.inverse() @ R_WB
    aa = R_AB.ToAngleAxis()
    worst, last = 0.0, None
    for u in np.linspace(0.0, 1.0, _TURN_SAMPLES):
        R_RP = R_WR.inverse() @ R_WA @ RotationMatrix(AngleAxis(u * aa.angle(), aa.axis()))
        rpy = RollPitchYaw(R_RP)
        angles = np.array([rpy.yaw_angle(), rpy.roll_angle()])
        if last is not None and np.any(np.abs(angles - last) > np.pi / 2):
            return np.inf
        last = angles
        worst = max(worst, abs(rpy.pitch_angle()))
    return worst


def root_positions_from_pose(X_WP: RigidTransform, X_WR: RigidTransform) -> np.ndarray:
    """[x, y, z, yaw, pitch, roll] of the root chain that places the palm at X_WP, in chart R."""
    X_RP = X_WR.inverse() @ X_WP
    rpy = RollPitchYaw(X_RP.rotation())
    if abs(rpy.pitch_angle()) > _PITCH_GUARD:
        raise ValueError(
            f"palm orientation is {np.rad2deg(rpy.pitch_angle()):.0f} deg of chart pitch away; re-centre the "
            "root chart (HandModel.set_root_chart) before commanding it"
        )
    return np.array([*X_RP.translation(), rpy.yaw_angle(), rpy.pitch_angle(), rpy.roll_angle()])


def pose_from_root_positions(q_root: np.ndarray, X_WR: RigidTransform) -> RigidTransform:
    x, y, z, yaw, pitch, roll = q_root
    return X_WR @ RigidTransform(RollPitchYaw(roll, pitch, yaw), [x, y, z])


def _root_rates(q_root: np.ndarray, X_WR: RigidTransform, V_WP) -> np.ndarray:
    R_RW = X_WR.rotation().inverse()
    w_R = R_RW @ V_WP.rotational()
    v_R = R_RW @ V_WP.translational()
    rpy = RollPitchYaw(q_root[5], q_root[4], q_root[3])
    rpy_dot = rpy.CalcRpyDtFromAngularVelocityInParent(w_R)  # [roll, pitch, yaw] rates
    return np.array([*v_R, rpy_dot[2], rpy_dot[1], rpy_dot[0]])


def _add_root_chain(plant: MultibodyPlant, instance, palm) -> tuple[FixedOffsetFrame, list]:
    chart = plant.AddFrame(FixedOffsetFrame("hand_root_chart", plant.world_frame(), RigidTransform(), instance))
    inertia = SpatialInertia(_ROOT_LINK_MASS, np.zeros(3), UnitInertia.SolidSphere(0.01))
    bodies = [plant.AddRigidBody(f"root_link_{k}", instance, inertia) for k in range(5)]
    frames = [chart] + [b.body_frame() for b in bodies] + [palm.body_frame()]
    joints = []
    axes = [(1, 0, 0), (0, 1, 0), (0, 0, 1), (0, 0, 1), (0, 1, 0), (1, 0, 0)]
    for k, (name, axis) in enumerate(zip(ROOT_JOINT_NAMES, axes)):
        if k < 3:
            joint = PrismaticJoint(name, frames[k], frames[k + 1], axis, damping=0.0)
        else:
            joint = RevoluteJoint(name, frames[k], frames[k + 1], axis, damping=0.0)
        joint = plant.AddJoint(joint)
        if name == "root_pitch":
            joint.set_position_limits([-_PITCH_GUARD - 0.05], [_PITCH_GUARD + 0.05])
        gains = ROOT_TRANSLATION_GAINS if k < 3 else ROOT_ROTATION_GAINS
        actuator = plant.AddJointActuator(f"{name}_actuator", joint, gains["effort"])
        actuator.set_controller_gains(PdControllerGains(p=gains["kp"], d=gains["kd"]))
        joints.append(joint)
    return chart, joints


def AddShadowHand(plant: MultibodyPlant, *, spec: HandSpec | None = None, sdf_path=None,
                  model_name: str = "hand") -> HandModel:
    """Parses the hand SDFormat into `plant` (before Finalize) and adds its 6-DoF root chain.

    Args:
      plant: a discrete MultibodyPlant (SAP-family solver: implicit PD needs it).
      spec: the hand spec the SDF was generated from (default: the shipped ShadowHand).
      sdf_path: SDFormat file (default: the shipped `assets/hand/shadow_hand.sdf`).
      model_name: model instance name; ports and frames are scoped by it.
    Returns:
      A HandModel; call `ApplyHandCollisionFilters` once the plant is registered with a SceneGraph.
    """
    spec = spec or shadow_hand_spec()
    parser = Parser(plant, model_name)
    (instance,) = parser.AddModels(str(sdf_path or shipped_sdf_path()))
    palm = plant.GetBodyByName(spec.root_link, instance)
    chart, root_joints = _add_root_chain(plant, instance, palm)
    joints = [plant.GetJointByName(name, instance) for name in spec.joint_names()]
    if len(joints) != NUM_JOINTS:
        raise ValueError(f"hand model has {len(joints)} joints, expected {NUM_JOINTS}")
    plant.set_gravity_enabled(instance, False)
    return HandModel(plant=plant, spec=spec, instance=instance, chart_frame=chart, palm_body=palm,
                     root_joints=root_joints, joints=joints)


def hand_collision_geometries(hand: HandModel) -> dict[str, list]:
    """Collision geometry ids of each hand link, by link name."""
    return {link.name: list(hand.plant.GetCollisionGeometriesForBody(
        hand.plant.GetBodyByName(link.name, hand.instance))) for link in hand.spec.links}


def pad_link_names(hand: HandModel) -> set[str]:
    """Names of the links that carry a tactile pad (the five distal links and the palm)."""
    return {pad.link for pad in hand.spec.pads}


def ApplyHandCollisionFilters(hand: HandModel, scene_graph: SceneGraph) -> None:
    """Filters every collision inside the hand except `spec.collision_pairs`."""
    geoms = hand_collision_geometries(hand)
    everything = GeometrySet([g for ids in geoms.values() for g in ids])
    decl = CollisionFilterDeclaration().ExcludeWithin(everything)
    for a, b in hand.spec.collision_pairs:
        decl.AllowBetween(GeometrySet(geoms[a]), GeometrySet(geoms[b]))
    scene_graph.collision_filter_manager().Apply(decl)


def AddPadSpheres(hand: HandModel, scene_graph: SceneGraph, count: int) -> None:
    """Adds `count` (>= 2) spheres to each capsule pad (the fingertips; the palm's box is left as it is): of the
    capsule's radius, on its axis from one end-cap centre to the other, each with the capsule's point-contact
    stiffness / (count + 1), the capsule keeping the same share (call before `ApplyHandCollisionFilters` and
    `UseHandPointContact`).

    Drake's point contact makes one contact point per geometry pair, so a capsule pad pressing a flat face
    resists no twist about the face normal (an off-centre tool turns about the pinch in the hold). With the
    spheres, a pad lying along a face presses it at up to count + 1 points along the finger, a lever against
    that twist; the total stiffness of a pad lying flat is the capsule's, as before.
    """
    if count < 2:
        raise ValueError(f"AddPadSpheres: count must be >= 2, got {count}")
    plant, inspector = hand.plant, scene_graph.model_inspector()
    source_id = plant.get_source_id()
    for pad in hand.spec.pads:
        body = plant.GetBodyByName(pad.link, hand.instance)
        capsules = [g for g in plant.GetCollisionGeometriesForBody(body) if isinstance(inspector.GetShape(g), Capsule)]
        for geometry_id in capsules:
            capsule = inspector.GetShape(geometry_id)
            X_BG = inspector.GetPoseInFrame(geometry_id)
            old = inspector.GetProximityProperties(geometry_id)
            share = old.GetProperty("material", "point_contact_stiffness") / (count + 1)
            props = ProximityProperties(old)
            props.UpdateProperty("material", "point_contact_stiffness", share)
            scene_graph.AssignRole(source_id, geometry_id, props, RoleAssign.kReplace)
            sphere_props = ProximityProperties()
            AddContactMaterial(dissipation=old.GetProperty("material", "hunt_crossley_dissipation"),
                               point_stiffness=share, friction=old.GetProperty("material", "coulomb_friction"),
                               properties=sphere_props)
            for i, z in enumerate(np.linspace(-0.5 * capsule.length(), 0.5 * capsule.length(), count)):
                plant.RegisterCollisionGeometry(body, X_BG @ RigidTransform([0.0, 0.0, float(z)]),
                                                Sphere(capsule.radius()), f"{pad.link}_pad_sphere_{i}", sphere_props)


def UseHandPointContact(hand: HandModel, scene_graph: SceneGraph, *, keep_links=()) -> None:
    """Strips the hydroelastic properties of the hand's links but `keep_links` (names; call before the
    plant's context exists).

    A stripped geometry keeps its friction, point-contact stiffness and Hunt-Crossley dissipation, so under
    ``hydroelastic_with_fallback`` it touches everything through point contact while compliant objects still
    rest on the rigid table through hydroelastic patches (the station's ``contact: point``, and under
    ``contact: hydroelastic`` the links without a tactile pad).
    """
    inspector = scene_graph.model_inspector()
    source_id = hand.plant.get_source_id()
    for link, ids in hand_collision_geometries(hand).items():
        if link in keep_links:
            continue
        for geometry_id in ids:
            old = inspector.GetProximityProperties(geometry_id)
            props = ProximityProperties()
            AddContactMaterial(
                dissipation=old.GetProperty("material", "hunt_crossley_dissipation"),
                point_stiffness=old.GetProperty("material", "point_contact_stiffness"),
                friction=old.GetProperty("material", "coulomb_friction"),
                properties=props,
            )
            scene_graph.AssignRole(source_id, geometry_id, props, RoleAssign.kReplace)
