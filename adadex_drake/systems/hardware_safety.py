"""The controller-side safety filter between the grasp pipeline and a real hand: limits, watchdog, e-stop.

Every command the hardware station sends passes through :class:`HardwareSafetyFilter`, at the command
rate. In order of precedence, each update:

1. E-stop. An `estop` input > 0.5 latches the ESTOP fault: the command becomes the *measured* state at
   that moment (fingers and root stop where they are) and stays there until the controller restarts.
2. Status watchdog. The robot stamps each hand status with its clock (`hand.status.time`). If the
   stamp has not changed for longer than `status_timeout` (with `hardware.watchdog_clock: wall`, on
   both the wall clock and the context clock; with `sim`, on the context clock only, for unpaced
   tests), the STATUS_TIMEOUT fault latches and the last safe command is held:
   a controller that cannot see the hand must not keep moving it. Before the first status ever
   arrives the fault reads NO_STATUS and the command is held (start-up; not latched).
3. Bad command. A non-finite desired state is ignored (INVALID_COMMAND, not latched; the last safe
   command is held until a finite one arrives).
4. Otherwise the desired state is made safe: joints clamped to the hand's limits
   (`adadex_drake.hand.spec`), the palm origin clamped to the workspace box, and the step from the
   previous safe command rate-limited (joint speed, palm speed, palm angular speed).

Ports:
  inputs:
    hand.desired_state (29): s_d = [p_WP (m), q_WP (wxyz), j (22, rad)] from the pipeline.
    hand.state_estimated (29): the measured state (NaN before the first status).
    hand.status.time (1): the robot's stamp of the latest hand status, s (NaN before the first).
    estop (1): > 0.5 engages the e-stop (NaN or 0: not engaged).
  outputs:
    hardware.command (29): the safe command, zero-order held at `period`.
    hardware.fault (1): the FaultCode as a float (0 = OK).
    hardware.fault_reason (str): a sentence describing the current fault ("" when OK).

Initialization (a discrete-update initialization event) sets the command to the measured state; it
raises HardwareStartupError if no status has been received (call the station's `wait_for_robot`
before `Simulator.Initialize`).
"""

import enum
import logging
import time

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem

from adadex_drake.config.hardware import HardwareConfig
from adadex_drake.errors import RobotError
from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import STATE_DIM, quat_normalize
from adadex_drake.planning.interpolation import slerp

__all__ = ["FaultCode", "HardwareSafetyFilter", "HardwareStartupError", "make_command_safe"]

_log = logging.getLogger(__name__)


class HardwareStartupError(RobotError, RuntimeError):
    """The robot did not answer at start-up (no status within the timeout)."""


class FaultCode(enum.IntEnum):
    OK = 0
    NO_STATUS = 1  # no hand status received yet (start-up); command held
    STATUS_TIMEOUT = 2  # status stopped; last safe command held (latched)
    ESTOP = 3  # e-stop received; measured position held (latched)
    INVALID_COMMAND = 4  # non-finite desired state; last safe command held


_LATCHED = (FaultCode.STATUS_TIMEOUT, FaultCode.ESTOP)


def make_command_safe(desired: np.ndarray, previous: np.ndarray, dt: float, config: HardwareConfig,
                      lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    """The desired state (29) clamped to the joint limits and workspace and rate-limited from `previous`.

    Pure function of its arguments (the filter's update and tests use it). Units: m, rad, s.
    """
    desired = np.asarray(desired, dtype=float)
    previous = np.asarray(previous, dtype=float)
    p = np.clip(desired[:3], config.workspace_min, config.workspace_max)
    step = p - previous[:3]
    max_step = config.max_root_speed * dt
    norm = float(np.linalg.norm(step))
    if norm > max_step:
        p = previous[:3] + step * (max_step / norm)
    q_prev = quat_normalize(previous[3:7])
    q = quat_normalize(desired[3:7])
    angle = 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q_prev, q))))))
    max_angle = config.max_root_angular_speed * dt
    if angle > max_angle:
        q = slerp(q_prev, q, max_angle / angle)
    j = np.clip(desired[7:], lower, upper)
    j = previous[7:] + np.clip(j - previous[7:], -config.max_joint_speed * dt, config.max_joint_speed * dt)
    return np.concatenate([p, quat_normalize(q), j])


class HardwareSafetyFilter(LeafSystem):
    """Clamps, rate-limits and guards the commands to the hand (see the module docstring for the rules).

    .. pydrake_system::

        name: HardwareSafetyFilter
        input_ports:
        - hand.desired_state
        - hand.state_estimated
        - hand.status.time
        - estop
        output_ports:
        - hardware.command
        - hardware.fault
        - hardware.fault_reason
    """

    def __init__(self, config: HardwareConfig, spec: HandSpec | None = None):
        super().__init__()
        config.validate()
        self.config = config
        spec = spec or shadow_hand_spec()
        self._lower, self._upper = spec.lower_limits(), spec.upper_limits()
        self._period = config.command_period
        self._desired = self.DeclareVectorInputPort("hand.desired_state", STATE_DIM)
        self._measured = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)
        self._status_time = self.DeclareVectorInputPort("hand.status.time", 1)
        self._estop = self.DeclareVectorInputPort("estop", 1)
        self._command_index = self.DeclareDiscreteState(STATE_DIM)
        self._wall_clock = config.watchdog_clock == "wall"
        # [last status stamp (s), context time and wall time it was first seen (s), fault code]
        self._monitor_index = self.DeclareDiscreteState(BasicVector([np.nan, 0.0, 0.0, float(FaultCode.NO_STATUS)]))
        self._command_out = self.DeclareStateOutputPort("hardware.command", self._command_index)
        self._fault_out = self.DeclareVectorOutputPort("hardware.fault", 1, self._calc_fault,
                                                       {self.discrete_state_ticket(self._monitor_index)})
        self._reason_out = self.DeclareAbstractOutputPort(
            "hardware.fault_reason", lambda: AbstractValue.Make(""), self._calc_reason,
            {self.discrete_state_ticket(self._monitor_index)})
        self.DeclareInitializationDiscreteUpdateEvent(self._initialize)
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update)

    # ---- port getters -------------------------------------------------------------------------------
    def get_desired_state_input_port(self):
        return self._desired

    def get_measured_state_input_port(self):
        return self._measured

    def get_status_time_input_port(self):
        return self._status_time

    def get_estop_input_port(self):
        return self._estop

    def get_command_output_port(self):
        return self._command_out

    def get_fault_output_port(self):
        return self._fault_out

    def get_fault_reason_output_port(self):
        return self._reason_out

    # ---- outputs ------------------------------------------------------------------------------------
    def _monitor(self, context) -> np.ndarray:
        return context.get_discrete_state(self._monitor_index).get_value()

    def _calc_fault(self, context, output):
        output.SetAtIndex(0, self._monitor(context)[3])

    def fault_reason(self, code: FaultCode) -> str:
        c = self.config
        return {
            FaultCode.OK: "",
            FaultCode.NO_STATUS: "no hand status received yet; holding",
            FaultCode.STATUS_TIMEOUT: (f"hand status stopped for more than {c.status_timeout:.3f} s; holding the "
                                       "last safe command (restart the controller to clear)"),
            FaultCode.ESTOP: "e-stop received; holding the measured position (restart the controller to clear)",
            FaultCode.INVALID_COMMAND: "the pipeline sent a non-finite desired state; holding the last safe command",
        }[FaultCode(int(code))]

    def _calc_reason(self, context, output):
        output.set_value(self.fault_reason(FaultCode(int(self._monitor(context)[3]))))

    # ---- events -------------------------------------------------------------------------------------
    def _initialize(self, context, discrete_state):
        measured = self._measured.Eval(context)
        stamp = float(self._status_time.Eval(context)[0])
        if not (np.all(np.isfinite(measured)) and np.isfinite(stamp)):
            raise HardwareStartupError(
                "HardwareSafetyFilter: no hand status at initialization; the station must receive the "
                "robot's first status before Simulator.Initialize (GraspStation.wait_for_robot does that)")
        command = np.concatenate([measured[:3], quat_normalize(measured[3:7]),
                                  np.clip(measured[7:], self._lower, self._upper)])
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._monitor_index, [stamp, context.get_time(), time.monotonic(),
                                                       float(FaultCode.OK)])

    def _status_age(self, context, seen_at: float, seen_at_wall: float) -> float:
        """How long the status has been silent, s. With the wall clock: the smaller of the wall-clock and
        the context-time ages, so neither a controller stall inside a step (the wall clock runs, the
        context time does not) nor the catch-up after it (the reverse) reads as a silent robot."""
        age = context.get_time() - seen_at
        return min(age, time.monotonic() - seen_at_wall) if self._wall_clock else age

    def _update(self, context, discrete_state):
        t = context.get_time()
        command = context.get_discrete_state(self._command_index).get_value().copy()
        last_stamp, seen_at, seen_at_wall, code = self._monitor(context)
        code = FaultCode(int(code))
        stamp = float(self._status_time.Eval(context)[0])
        if np.isfinite(stamp) and stamp != last_stamp:
            last_stamp, seen_at, seen_at_wall = stamp, t, time.monotonic()
        new_code = code
        if code not in _LATCHED:
            estop = float(self._estop.Eval(context)[0]) if self._estop.HasValue(context) else np.nan
            measured = self._measured.Eval(context)
            if np.isfinite(estop) and estop > 0.5:
                new_code = FaultCode.ESTOP
                if np.all(np.isfinite(measured)):
                    command = np.concatenate([measured[:3], quat_normalize(measured[3:7]), measured[7:]])
            elif not np.isfinite(last_stamp):
                new_code = FaultCode.NO_STATUS
            elif self._status_age(context, seen_at, seen_at_wall) > self.config.status_timeout + 1e-9:
                new_code = FaultCode.STATUS_TIMEOUT
            else:
                desired = self._desired.Eval(context)
                if not np.all(np.isfinite(desired)) or np.linalg.norm(desired[3:7]) < 1e-9:
                    new_code = FaultCode.INVALID_COMMAND
                else:
                    new_code = FaultCode.OK
                    command = make_command_safe(desired, command, self._period, self.config, self._lower,
                                                self._upper)
        if new_code != code:
            if new_code == FaultCode.OK:
                _log.info("hardware: fault %s cleared at t = %.3f s", code.name, t)
            else:
                _log.error("hardware fault %s at t = %.3f s: %s", new_code.name, t, self.fault_reason(new_code))
        discrete_state.set_value(self._command_index, command)
        discrete_state.set_value(self._monitor_index, [last_stamp, seen_at, seen_at_wall, float(new_code)])
