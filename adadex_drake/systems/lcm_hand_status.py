"""LCM codec of the hand's joint status: Drake's `lcmt_allegro_status` sized to the 22 ShadowHand joints.

Layout (every array has 22 entries, in the 22-DoF order of `adadex_drake.hand.spec`):

  utime                     the robot's clock, microseconds; it must advance with every new sample
                            (the controller's status watchdog watches it)
  num_joints                22
  joint_position_measured   rad
  joint_velocity_estimated  rad/s
  joint_position_commanded  rad, the target the robot is tracking (echo of the last command it took)
  joint_torque_commanded    N m (zeros if the driver does not report it)

Systems:
  HandStatusEncoder: hand.joint_position_measured, hand.joint_velocity_estimated,
    hand.joint_position_commanded, hand.joint_torque_commanded (optional, zeros if unconnected)
    -> lcm_message
  HandStatusDecoder: lcm_message -> the same four (22 each; NaN before the first message) and
    hand.status.time (1, s)
"""

import numpy as np
from drake import lcmt_allegro_status
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.systems.lcm_serializer import MessageLayoutError

__all__ = ["HandStatusDecoder", "HandStatusEncoder", "check_hand_status", "hand_status_message"]

_FIELDS = (("hand.joint_position_measured", "joint_position_measured"),
           ("hand.joint_velocity_estimated", "joint_velocity_estimated"),
           ("hand.joint_position_commanded", "joint_position_commanded"),
           ("hand.joint_torque_commanded", "joint_torque_commanded"))


def hand_status_message(position, velocity, commanded, torque=None, *, utime: int) -> lcmt_allegro_status:
    """The status message from four 22-vectors (torque defaults to zeros)."""
    msg = lcmt_allegro_status()
    msg.utime = int(utime)
    msg.num_joints = NUM_JOINTS
    for (port, field), v in zip(_FIELDS, (position, velocity, commanded,
                                          np.zeros(NUM_JOINTS) if torque is None else torque)):
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape != (NUM_JOINTS,):
            raise ValueError(f"hand status {port}: expected {NUM_JOINTS} values, got {v.shape[0]}")
        setattr(msg, field, [float(x) for x in v])
    return msg


def check_hand_status(msg) -> None:
    """Raises MessageLayoutError unless every array has 22 finite entries."""
    if msg.num_joints != NUM_JOINTS:
        raise MessageLayoutError(f"hand status: expected num_joints {NUM_JOINTS}, got {msg.num_joints}")
    for _, field in _FIELDS:
        v = getattr(msg, field)
        if len(v) != NUM_JOINTS:
            raise MessageLayoutError(f"hand status: {field} has {len(v)} entries, expected {NUM_JOINTS}")
        if not np.all(np.isfinite(v)):
            raise MessageLayoutError(f"hand status: {field} has non-finite entries")


class HandStatusEncoder(LeafSystem):
    """The robot's joint readings -> lcmt_allegro_status.

    .. pydrake_system::

        name: HandStatusEncoder
        input_ports:
        - hand.joint_position_measured
        - hand.joint_velocity_estimated
        - hand.joint_position_commanded
        - hand.joint_torque_commanded
        output_ports:
        - lcm_message

    Input ports (22 each): hand.joint_position_measured (rad), hand.joint_velocity_estimated (rad/s),
      hand.joint_position_commanded (rad), hand.joint_torque_commanded (N m; optional).
    Output ports: lcm_message (utime = context time, microseconds).
    """

    def __init__(self):
        super().__init__()
        self._inputs = [self.DeclareVectorInputPort(port, NUM_JOINTS) for port, _ in _FIELDS]
        self._output = self.DeclareAbstractOutputPort(
            "lcm_message", lambda: AbstractValue.Make(lcmt_allegro_status()), self._calc)

    def get_message_output_port(self):
        return self._output

    def _calc(self, context, output):
        values = [p.Eval(context) if p.HasValue(context) else np.zeros(NUM_JOINTS) for p in self._inputs]
        output.set_value(hand_status_message(*values, utime=round(context.get_time() * 1e6)))


class HandStatusDecoder(LeafSystem):
    """lcmt_allegro_status -> the robot's joint readings.

    .. pydrake_system::

        name: HandStatusDecoder
        input_ports:
        - lcm_message
        output_ports:
        - hand.joint_position_measured
        - hand.joint_velocity_estimated
        - hand.joint_position_commanded
        - hand.joint_torque_commanded
        - hand.status.time

    Input ports: lcm_message.
    Output ports (22 each, NaN before the first message): hand.joint_position_measured,
      hand.joint_velocity_estimated, hand.joint_position_commanded, hand.joint_torque_commanded;
      hand.status.time (1, s, the robot's stamp).
    """

    def __init__(self):
        super().__init__()
        self._input = self.DeclareAbstractInputPort("lcm_message", AbstractValue.Make(lcmt_allegro_status()))
        self._outputs = {port: self.DeclareVectorOutputPort(
            port, NUM_JOINTS, lambda c, o, f=field: self._calc(c, o, f)) for port, field in _FIELDS}
        self._time = self.DeclareVectorOutputPort("hand.status.time", 1, self._calc_time)

    def get_message_input_port(self):
        return self._input

    def get_position_output_port(self):
        return self._outputs["hand.joint_position_measured"]

    def get_velocity_output_port(self):
        return self._outputs["hand.joint_velocity_estimated"]

    def get_time_output_port(self):
        return self._time

    @staticmethod
    def _empty(msg) -> bool:
        return msg.num_joints == 0 and not msg.joint_position_measured

    def _calc(self, context, output, field):
        msg = self._input.Eval(context)
        if self._empty(msg):
            output.SetFromVector(np.full(NUM_JOINTS, np.nan))
            return
        check_hand_status(msg)
        output.SetFromVector(np.asarray(getattr(msg, field), dtype=float))

    def _calc_time(self, context, output):
        msg = self._input.Eval(context)
        output.SetAtIndex(0, np.nan if self._empty(msg) else msg.utime * 1e-6)
