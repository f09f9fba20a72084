"""Converters between the chart-free hand state s (29) and the plant's 28 root + joint coordinates.

The station's controllers speak HandState vectors s = [p_WP (3), q_WP (4, wxyz), j (22)] only; these two
systems hide the root chart (see `adadex_drake.hand.model`) so the same controllers drive the LCM
hardware interface, whose root is an arm's end-effector pose.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.math import SpatialVelocity
from pydrake.systems.framework import BasicVector, LeafSystem

from adadex_drake.hand.model import HandModel, root_positions_from_pose
from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.hand.state import STATE_DIM, HandState


def _chart_vector(X_WR: RigidTransform) -> np.ndarray:
    q = X_WR.rotation().ToQuaternion()
    return np.array([*X_WR.translation(), q.w(), q.x(), q.y(), q.z()])


def _chart_from_vector(v: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(Quaternion(v[3:7] / np.linalg.norm(v[3:7]))), v[:3])


class HandDesiredStateToPlant(LeafSystem):
    """Turns a commanded hand state into the plant's PD targets for the hand's actuators.

    .. pydrake_system::

        name: HandDesiredStateToPlant
        input_ports:
        - hand.desired_state
        output_ports:
        - plant_desired_state

    Input ports:
      hand.desired_state: s_d (29) = [p_WP, q_WP (wxyz), j], world frame, metres/radians.
    Output ports:
      plant_desired_state: [q_d (28), v_d (28)] in the plant's actuator order for the hand instance;
        v_d = 0 (the PD damps towards rest; the sequencer's trajectories are slow, see its docs).
    Parameters:
      the root chart X_WR (7: p, q wxyz); keep it equal to the plant's chart with `set_chart`.
    """

    def __init__(self, hand: HandModel):
        super().__init__()
        self._order = np.array(hand.actuator_joint_order())
        self._chart_index = self.DeclareNumericParameter(BasicVector(_chart_vector(RigidTransform())))
        self._input = self.DeclareVectorInputPort("hand.desired_state", STATE_DIM)
        # Recomputed only when the command or the chart changes (the plant reads it at every 5 ms step; the
        # sequencer commands at 10 ms), not at every step's time advance.
        self._output = self.DeclareVectorOutputPort(
            "plant_desired_state", 56, self._calc,
            prerequisites_of_calc={self._input.ticket(), self.all_parameters_ticket()})

    def get_desired_state_input_port(self):
        return self._input

    def get_plant_desired_state_output_port(self):
        return self._output

    def set_chart(self, context, X_WR: RigidTransform) -> None:
        context.get_mutable_numeric_parameter(self._chart_index).SetFromVector(_chart_vector(X_WR))

    def _calc(self, context, output):
        s = HandState.from_vector(self._input.Eval(context))
        X_WR = _chart_from_vector(context.get_numeric_parameter(self._chart_index).get_value())
        coords = np.concatenate([root_positions_from_pose(s.X_AP(), X_WR), s.j])
        output.SetFromVector(np.concatenate([coords[self._order], np.zeros(28)]))


class HandStateEstimator(LeafSystem):
    """Reads the simulated hand's state as a HandState (the hardware interface exports the same ports).

    .. pydrake_system::

        name: HandStateEstimator
        input_ports:
        - body_poses
        - body_spatial_velocities
        - hand_state
        output_ports:
        - hand.state_estimated
        - hand.velocity_estimated

    Input ports:
      body_poses: the plant's body poses (AbstractValue list of RigidTransform, by BodyIndex).
      body_spatial_velocities: the plant's spatial velocities in world, by BodyIndex.
      hand_state: the hand instance's [q, v] from `plant.get_state_output_port(hand.instance)`.
    Output ports:
      hand.state_estimated: s (29) = [p_WP, q_WP (wxyz), j (22)].
      hand.velocity_estimated: (28) = [w_WP (3, rad/s), v_WP (3, m/s), j_dot (22, rad/s)].
    """

    def __init__(self, hand: HandModel):
        super().__init__()
        plant = hand.plant
        self._palm = hand.palm_body.index()
        # Local (instance) indices of the 22 joints in the instance's [q, v] vector.
        instance_q = sorted(j.position_start() for j in hand.root_joints + hand.joints)
        instance_v = sorted(j.velocity_start() for j in hand.root_joints + hand.joints)
        self._nq = len(instance_q)
        self._jq = np.array([instance_q.index(j.position_start()) for j in hand.joints])
        self._jv = np.array([instance_v.index(j.velocity_start()) for j in hand.joints])
        self._poses = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._velocities = self.DeclareAbstractInputPort(
            "body_spatial_velocities", AbstractValue.Make([SpatialVelocity()]))
        self._state = self.DeclareVectorInputPort("hand_state", plant.num_positions(hand.instance)
                                                  + plant.num_velocities(hand.instance))
        self._s_out = self.DeclareVectorOutputPort("hand.state_estimated", STATE_DIM, self._calc_state)
        self._v_out = self.DeclareVectorOutputPort("hand.velocity_estimated", 6 + NUM_JOINTS, self._calc_velocity)

    def get_state_output_port(self):
        return self._s_out

    def get_velocity_output_port(self):
        return self._v_out

    def _calc_state(self, context, output):
        X_WP = self._poses.Eval(context)[self._palm]
        x = self._state.Eval(context)
        output.SetFromVector(HandState.from_pose(X_WP, x[self._jq]).to_vector())

    def _calc_velocity(self, context, output):
        V = self._velocities.Eval(context)[self._palm]
        x = self._state.Eval(context)
        output.SetFromVector(np.concatenate([V.rotational(), V.translational(), x[self._nq + self._jv]]))
