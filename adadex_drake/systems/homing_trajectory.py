"""A smooth move of the hand from where it is to a start pose (the hardware episode's homing).

On hardware the hand cannot be teleported to the grasp's start pose as the simulation's episode does;
this source moves it there at a bounded speed: from the measured state at initialization to `goal`,
interpolated with smoothstep in time (zero velocity at both ends), slerp in orientation.

Input ports:
  hand.state_estimated (29): the measured state (read at initialization).
Output ports:
  hand.desired_state (29): the interpolated command at the context time.
"""

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from adadex_drake.hand.state import STATE_DIM, HandState, quat_geodesic_angle
from adadex_drake.planning.interpolation import interpolate, smoothstep

__all__ = ["HomingTrajectory", "homing_duration"]


def homing_duration(start: HandState, goal: HandState, *, max_root_speed: float, max_angular_speed: float,
                    max_joint_speed: float, min_duration: float = 0.5) -> float:
    """Seconds for a smoothstep move whose peak speeds (1.5 x the mean) stay at half the given limits."""
    t = [min_duration,
         3.0 * float(np.linalg.norm(goal.p - start.p)) / max_root_speed,
         3.0 * quat_geodesic_angle(start.q, goal.q) / max_angular_speed,
         3.0 * float(np.max(np.abs(goal.j - start.j))) / max_joint_speed]
    return max(t)


class HomingTrajectory(LeafSystem):
    """Moves the hand smoothly from its measured state to `goal` in `duration` s (see the module docstring).

    .. pydrake_system::

        name: HomingTrajectory
        input_ports:
        - hand.state_estimated
        output_ports:
        - hand.desired_state
    """

    def __init__(self, goal: HandState, duration: float):
        super().__init__()
        if not duration > 0:
            raise ValueError(f"HomingTrajectory: duration must be > 0, got {duration}")
        self.goal = goal
        self.duration = float(duration)
        self._measured = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)
        # [start state (29), start time]
        self._state = self.DeclareDiscreteState(BasicVector(np.r_[goal.to_vector(), 0.0]))
        self._output = self.DeclareVectorOutputPort("hand.desired_state", STATE_DIM, self._calc)
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)

    def get_measured_state_input_port(self):
        return self._measured

    def get_desired_state_output_port(self):
        return self._output

    def _initialize(self, context, discrete_state):
        s = self._measured.Eval(context)
        if not np.all(np.isfinite(s)):
            raise RuntimeError("HomingTrajectory: no measured state at initialization (wait for the robot first)")
        discrete_state.set_value(self._state, np.r_[s, context.get_time()])

    def _calc(self, context, output):
        x = context.get_discrete_state(self._state).get_value()
        u = smoothstep((context.get_time() - x[STATE_DIM]) / self.duration)
        output.SetFromVector(interpolate(HandState.from_vector(x[:STATE_DIM]), self.goal, u).to_vector())
