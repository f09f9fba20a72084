"""The robot side's command input: the last complete command, or hold where the hand is.

Used by the simulated stand-in robot (`python -m adadex_drake.hardware_sim`) between its LCM command
decoders and the simulated station, as a real hand/arm driver does: until a complete command (root
pose *and* joints) has arrived, and whenever the decoded command is not finite, it keeps the previous
one; the first one is the hand's measured state at initialization, so a robot with no controller
holds still.

Input ports:
  root.pose_commanded (7): p_WP (m), q_WP (wxyz), NaN before the first message.
  hand.joint_position_commanded (22, rad), NaN before the first message.
  hand.state_estimated (29): the robot's measured state (read at initialization only).
Output ports:
  hand.desired_state (29): the command to track, zero-order held at `period`.
"""

import numpy as np
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.hand.state import STATE_DIM

__all__ = ["RobotCommandHold"]


class RobotCommandHold(LeafSystem):
    """Holds the last complete, finite command (see the module docstring).

    .. pydrake_system::

        name: RobotCommandHold
        input_ports:
        - root.pose_commanded
        - hand.joint_position_commanded
        - hand.state_estimated
        output_ports:
        - hand.desired_state
    """

    def __init__(self, period: float):
        super().__init__()
        if not period > 0:
            raise ValueError(f"RobotCommandHold: period must be > 0, got {period}")
        self._root = self.DeclareVectorInputPort("root.pose_commanded", 7)
        self._joints = self.DeclareVectorInputPort("hand.joint_position_commanded", NUM_JOINTS)
        self._measured = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)
        self._state = self.DeclareDiscreteState(STATE_DIM)
        self._output = self.DeclareStateOutputPort("hand.desired_state", self._state)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(period, 0.0, self._update)

    def get_root_command_input_port(self):
        return self._root

    def get_joint_command_input_port(self):
        return self._joints

    def get_measured_state_input_port(self):
        return self._measured

    def get_desired_state_output_port(self):
        return self._output

    def _initialize(self, context, discrete_state):
        discrete_state.set_value(self._state, self._measured.Eval(context))
        self._update(context, discrete_state)

    def _update(self, context, discrete_state):
        command = np.concatenate([self._root.Eval(context), self._joints.Eval(context)])
        if np.all(np.isfinite(command)) and np.linalg.norm(command[3:7]) > 1e-9:
            discrete_state.set_value(self._state, command)
