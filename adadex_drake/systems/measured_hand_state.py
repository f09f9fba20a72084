"""The measured hand state on hardware: assembled from the LCM status, posed on a kinematic-only plant.

:class:`MeasuredHandState` joins the root (arm) status and the joint status into the station's
`hand.state_estimated` / `hand.velocity_estimated` (the same layout as the simulated
`HandStateEstimator`). :class:`MeasuredHandKinematics` poses a kinematic-only copy of the hand (no
contact properties, no dynamics: `planning.hand_kinematics.AddKinematicHand`) at that state; its
body poses feed `HandPointCloud` (the refinement's `hand.point_cloud`) and, as a FramePoseVector,
a SceneGraph for MeshCat, so MeshCat shows the *measured* hand on hardware.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import FramePoseVector
from pydrake.math import RigidTransform
from pydrake.multibody.tree import BodyIndex
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.model import HandModel
from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.hand.state import STATE_DIM, HandState

__all__ = ["MeasuredHandKinematics", "MeasuredHandState"]


class MeasuredHandState(LeafSystem):
    """Root status + joint status -> the hand state and velocity.

    .. pydrake_system::

        name: MeasuredHandState
        input_ports:
        - root.status
        - hand.joint_position_measured
        - hand.joint_velocity_estimated
        output_ports:
        - hand.state_estimated
        - hand.velocity_estimated

    Input ports:
      root.status (13): p_WP (m), q_WP (wxyz), w_WP (rad/s), v_WP (m/s), world frame.
      hand.joint_position_measured (22, rad), hand.joint_velocity_estimated (22, rad/s).
    Output ports:
      hand.state_estimated (29): [p_WP, q_WP, j]; NaN until both statuses have arrived.
      hand.velocity_estimated (28): [w_WP, v_WP, j_dot].
    """

    def __init__(self):
        super().__init__()
        self._root = self.DeclareVectorInputPort("root.status", 13)
        self._j = self.DeclareVectorInputPort("hand.joint_position_measured", NUM_JOINTS)
        self._jdot = self.DeclareVectorInputPort("hand.joint_velocity_estimated", NUM_JOINTS)
        self._state = self.DeclareVectorOutputPort("hand.state_estimated", STATE_DIM, self._calc_state)
        self._velocity = self.DeclareVectorOutputPort("hand.velocity_estimated", 6 + NUM_JOINTS, self._calc_velocity)

    def get_root_status_input_port(self):
        return self._root

    def get_joint_position_input_port(self):
        return self._j

    def get_joint_velocity_input_port(self):
        return self._jdot

    def get_state_output_port(self):
        return self._state

    def get_velocity_output_port(self):
        return self._velocity

    def _calc_state(self, context, output):
        root = self._root.Eval(context)
        s = np.concatenate([root[:7], self._j.Eval(context)])
        if np.all(np.isfinite(s)):
            s[3:7] /= np.linalg.norm(s[3:7])
        else:
            s[:] = np.nan
        output.SetFromVector(s)

    def _calc_velocity(self, context, output):
        root = self._root.Eval(context)
        output.SetFromVector(np.concatenate([root[7:13], self._jdot.Eval(context)]))


class MeasuredHandKinematics(LeafSystem):
    """Poses a kinematic-only hand plant at the measured state.

    .. pydrake_system::

        name: MeasuredHandKinematics
        input_ports:
        - hand.state_estimated
        output_ports:
        - body_poses
        - geometry_pose

    Input ports:
      hand.state_estimated (29).
    Output ports:
      body_poses: list of RigidTransform X_WB by BodyIndex of `hand.plant` (the layout of
        `MultibodyPlant.get_body_poses_output_port`, so `HandPointCloud` takes it unchanged). Before the
        first status (a non-finite state) the hand sits at the plant's default pose.
      geometry_pose: FramePoseVector of the plant's bodies, for `SceneGraph.get_source_pose_port`
        (valid only if the plant was registered with that SceneGraph).

    The plant is not a subsystem (it has no dynamics to simulate); this system keeps its own scratch
    context of it and mutates it only inside its output calculations.
    """

    def __init__(self, hand: HandModel):
        super().__init__()
        if not hand.plant.is_finalized():
            raise ValueError("MeasuredHandKinematics: finalize the hand's plant first")
        self._hand = hand
        self._plant = hand.plant
        self._plant_context = self._plant.CreateDefaultContext()
        self._bodies = [self._plant.get_body(BodyIndex(i)) for i in range(self._plant.num_bodies())]
        self._frame_ids = []
        if self._plant.geometry_source_is_registered():
            for body in self._bodies:
                fid = self._plant.GetBodyFrameIdIfExists(body.index())
                if fid is not None:
                    self._frame_ids.append((int(body.index()), fid))
        self._input = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)
        self._poses = self.DeclareAbstractOutputPort(
            "body_poses", lambda: AbstractValue.Make([RigidTransform()]), self._calc_poses)
        self._geometry = self.DeclareAbstractOutputPort(
            "geometry_pose", lambda: AbstractValue.Make(FramePoseVector()), self._calc_geometry)

    def get_state_input_port(self):
        return self._input

    def get_body_poses_output_port(self):
        return self._poses

    def get_geometry_pose_output_port(self):
        return self._geometry

    def _calc_poses(self, context, output):
        s = self._input.Eval(context)
        if np.all(np.isfinite(s)):
            self._hand.set_hand_state(self._plant_context, HandState.from_vector(s))
        output.set_value([b.EvalPoseInWorld(self._plant_context) for b in self._bodies])

    def _calc_geometry(self, context, output):
        poses = self._poses.Eval(context)
        value = FramePoseVector()
        for index, fid in self._frame_ids:
            value.set_value(fid, poses[index])
        output.set_value(value)
