"""LCM codec of the hand's joint command: Drake's `lcmt_allegro_command` sized to the 22 ShadowHand joints.

`lcmt_allegro_command` is a generic joint-array message (Drake's Allegro hand example uses it for 16
joints). Layout here:

  utime            sender's clock, microseconds
  num_joints       22
  joint_position   22 position targets, rad, in the 22-DoF order of `adadex_drake.hand.spec`
                   (FFJ4..FFJ1, MFJ4..MFJ1, RFJ4..RFJ1, LFJ5..LFJ1, THJ5..THJ1)
  num_torques      0 (position control; a receiver must reject a non-zero count it cannot honour)
  joint_torque     empty

Systems:
  HandCommandEncoder: hand.joint_position_commanded (22) -> lcm_message
  HandCommandDecoder: lcm_message -> hand.joint_position_commanded (22; NaN before the first message),
    hand.joint_position_commanded.time (1, s)
"""

import numpy as np
from drake import lcmt_allegro_command
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.systems.lcm_serializer import MessageLayoutError

__all__ = ["HandCommandDecoder", "HandCommandEncoder", "check_hand_command", "hand_command_message"]


def hand_command_message(j, utime: int) -> lcmt_allegro_command:
    """The command message for joint targets `j` (22, rad)."""
    j = np.asarray(j, dtype=float).reshape(-1)
    if j.shape != (NUM_JOINTS,):
        raise ValueError(f"hand command: expected {NUM_JOINTS} joint targets, got {j.shape[0]}")
    msg = lcmt_allegro_command()
    msg.utime = int(utime)
    msg.num_joints = NUM_JOINTS
    msg.joint_position = [float(v) for v in j]
    msg.num_torques = 0
    msg.joint_torque = []
    return msg


def check_hand_command(msg) -> None:
    """Raises MessageLayoutError unless `msg` is a 22-joint position command with finite targets."""
    if msg.num_joints != NUM_JOINTS or len(msg.joint_position) != NUM_JOINTS:
        raise MessageLayoutError(f"hand command: expected {NUM_JOINTS} joints, got num_joints {msg.num_joints} "
                                 f"with {len(msg.joint_position)} positions")
    if msg.num_torques != 0 or len(msg.joint_torque) != 0:
        raise MessageLayoutError(f"hand command: torque commands are not supported (num_torques {msg.num_torques})")
    if not np.all(np.isfinite(msg.joint_position)):
        raise MessageLayoutError("hand command: non-finite joint targets")


class HandCommandEncoder(LeafSystem):
    """Joint targets -> lcmt_allegro_command.

    .. pydrake_system::

        name: HandCommandEncoder
        input_ports:
        - hand.joint_position_commanded
        output_ports:
        - lcm_message

    Input ports: hand.joint_position_commanded (22, rad).
    Output ports: lcm_message (utime = context time, microseconds).
    """

    def __init__(self):
        super().__init__()
        self._input = self.DeclareVectorInputPort("hand.joint_position_commanded", NUM_JOINTS)
        self._output = self.DeclareAbstractOutputPort(
            "lcm_message", lambda: AbstractValue.Make(lcmt_allegro_command()), self._calc)

    def get_command_input_port(self):
        return self._input

    def get_message_output_port(self):
        return self._output

    def _calc(self, context, output):
        output.set_value(hand_command_message(self._input.Eval(context), round(context.get_time() * 1e6)))


class HandCommandDecoder(LeafSystem):
    """lcmt_allegro_command -> joint targets.

    .. pydrake_system::

        name: HandCommandDecoder
        input_ports:
        - lcm_message
        output_ports:
        - hand.joint_position_commanded
        - hand.joint_position_commanded.time

    Input ports: lcm_message.
    Output ports: hand.joint_position_commanded (22, rad; NaN before the first message),
      hand.joint_position_commanded.time (1, s).
    """

    def __init__(self):
        super().__init__()
        self._input = self.DeclareAbstractInputPort("lcm_message", AbstractValue.Make(lcmt_allegro_command()))
        self._output = self.DeclareVectorOutputPort("hand.joint_position_commanded", NUM_JOINTS, self._calc)
        self._time = self.DeclareVectorOutputPort("hand.joint_position_commanded.time", 1, self._calc_time)

    def get_message_input_port(self):
        return self._input

    def get_command_output_port(self):
        return self._output

    def get_time_output_port(self):
        return self._time

    @staticmethod
    def _empty(msg) -> bool:
        return msg.num_joints == 0 and not msg.joint_position

    def _calc(self, context, output):
        msg = self._input.Eval(context)
        if self._empty(msg):
            output.SetFromVector(np.full(NUM_JOINTS, np.nan))
            return
        check_hand_command(msg)
        output.SetFromVector(np.asarray(msg.joint_position, dtype=float))

    def _calc_time(self, context, output):
        msg = self._input.Eval(context)
        output.SetAtIndex(0, np.nan if self._empty(msg) else msg.utime * 1e-6)
