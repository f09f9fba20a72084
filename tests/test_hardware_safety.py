"""Safety of the hardware station, diagram-based over in-process LCM (memq://) with a scripted fake robot.

The fake robot publishes hand and root status each 10 ms step; the station under test is
`MakeHardwareStation(scenario)`. The watchdog runs on the context clock
(`hardware.watchdog_clock: sim`) so these unpaced tests are deterministic.
"""

import numpy as np
import pytest
from drake import lcmt_allegro_command
from pydrake.lcm import DrakeLcm
from pydrake.systems.analysis import Simulator

from adadex_drake.config.scenario import load_scenario
from adadex_drake.diagrams.hardware_station import MakeHardwareStation
from adadex_drake.hand.spec import NUM_JOINTS, shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.systems.hardware_safety import FaultCode, HardwareStartupError
from adadex_drake.systems.lcm_estop import estop_message
from adadex_drake.systems.lcm_hand_status import hand_status_message
from adadex_drake.systems.lcm_root_pose import ROOT_STATUS_LAYOUT

DT = 0.01
SCENARIO = """
contact: point
hardware:
  watchdog_clock: sim
  startup_timeout: 0.3
  status_timeout: 0.1
"""


class FakeRobot:
    """Publishes status for a hand whose joints sit at `j` and palm at `s.p, s.q`; records commands."""

    def __init__(self, lcm, hw, s: HandState):
        self.lcm, self.hw, self.s = lcm, hw, s
        self.commands = []
        lcm.Subscribe(hw.hand_command_channel,
                      lambda b: self.commands.append(np.array(lcmt_allegro_command.decode(b).joint_position)))

    def publish(self, t: float):
        utime = round(t * 1e6)
        j = self.s.j
        status = hand_status_message(j, np.zeros(NUM_JOINTS), j, utime=utime)
        self.lcm.Publish(self.hw.hand_status_channel, status.encode())
        self.lcm.Publish(self.hw.root_status_channel,
                         ROOT_STATUS_LAYOUT.make(np.r_[self.s.p, self.s.q, np.zeros(6)], utime).encode())


@pytest.fixture
def rig():
    scenario = load_scenario(data=SCENARIO)
    lcm = DrakeLcm("memq://")
    station = MakeHardwareStation(scenario, lcm=lcm)
    s0 = HandState([0.0, 0.3, 0.4], [1, 0, 0, 0], np.full(NUM_JOINTS, 0.2)).clamped()
    robot = FakeRobot(lcm, scenario.hardware, s0)
    simulator = Simulator(station)
    ctx = simulator.get_mutable_context()
    station.GetInputPort("hand.desired_state").FixValue(ctx, s0.to_vector())
    robot.publish(0.0)
    station.wait_for_robot(ctx, require_point_cloud=False)
    simulator.Initialize()
    return station, simulator, ctx, robot, s0


def _step(simulator, ctx, robot, *, alive=True):
    if alive:
        robot.publish(ctx.get_time())
    simulator.AdvanceTo(ctx.get_time() + DT)


def test_startup_without_a_robot_fails_with_a_clear_message():
    station = MakeHardwareStation(load_scenario(data=SCENARIO), lcm=DrakeLcm("memq://"))
    with pytest.raises(HardwareStartupError, match=r"within 0.3 s .*ADADEX_HAND_STATUS.*hardware_sim"):
        station.wait_for_robot(station.CreateDefaultContext())
    # And initializing without waiting is refused too, instead of commanding an unknown pose.
    with pytest.raises(Exception, match="no hand status at initialization"):
        Simulator(station).Initialize()


def test_commands_are_clamped_to_joint_limits_and_rate_limited(rig):
    station, simulator, ctx, robot, s0 = rig
    hw = station.scenario.hardware
    upper = shadow_hand_spec().upper_limits()
    far = HandState(s0.p + [0.5, 0.0, 0.0], s0.q, upper + 1.0)  # past every limit and 0.5 m away
    station.GetInputPort("hand.desired_state").FixValue(ctx, far.to_vector())
    previous = station.GetOutputPort("hardware.command").Eval(ctx).copy()
    for _ in range(5):
        _step(simulator, ctx, robot)
        cmd = station.GetOutputPort("hardware.command").Eval(ctx).copy()
        assert np.all(np.abs(cmd[7:] - previous[7:]) <= hw.max_joint_speed * DT + 1e-12)
        assert np.linalg.norm(cmd[:3] - previous[:3]) <= hw.max_root_speed * DT + 1e-12
        previous = cmd
    for _ in range(100):
        _step(simulator, ctx, robot)
    cmd = station.GetOutputPort("hardware.command").Eval(ctx)
    np.testing.assert_allclose(cmd[7:], upper)  # clamped, never past the limit
    np.testing.assert_allclose(cmd[:3], far.p, atol=1e-9)
    np.testing.assert_allclose(robot.commands[-1], upper)  # what went out on the wire
    assert station.fault(ctx)[0] == FaultCode.OK


def test_status_stopping_mid_motion_holds_the_last_safe_command_and_faults(rig):
    station, simulator, ctx, robot, s0 = rig
    moving = lambda t: HandState(s0.p, s0.q, s0.j + 0.5 * t).clamped()  # noqa: E731
    for _ in range(20):
        station.GetInputPort("hand.desired_state").FixValue(ctx, moving(ctx.get_time()).to_vector())
        _step(simulator, ctx, robot)
    assert station.fault(ctx)[0] == FaultCode.OK
    before = station.GetOutputPort("hardware.command").Eval(ctx).copy()
    assert not np.allclose(before[7:], s0.j)  # it was moving
    t_silent = ctx.get_time()
    sent_before = len(robot.commands)
    for _ in range(30):  # the robot goes silent; the pipeline keeps asking for motion
        station.GetInputPort("hand.desired_state").FixValue(ctx, moving(ctx.get_time()).to_vector())
        _step(simulator, ctx, robot, alive=False)
    code, reason = station.fault(ctx)
    assert code == FaultCode.STATUS_TIMEOUT and "stopped" in reason
    held = station.GetOutputPort("hardware.command").Eval(ctx)
    # At most the timeout's worth of motion after the last status, then nothing.
    assert np.max(np.abs(held[7:] - before[7:])) <= 8.0 * (0.1 + 2 * DT)
    tail = robot.commands[sent_before + 15:]
    assert tail and all(np.array_equal(c, tail[0]) for c in tail)
    # Latched: status coming back does not resume motion.
    for _ in range(10):
        _step(simulator, ctx, robot)
    assert station.fault(ctx)[0] == FaultCode.STATUS_TIMEOUT
    np.testing.assert_array_equal(station.GetOutputPort("hardware.command").Eval(ctx), held)
    assert ctx.get_time() > t_silent + 0.1


def test_estop_stops_the_fingers_at_the_measured_position(rig):
    station, simulator, ctx, robot, s0 = rig
    target = HandState(s0.p, s0.q, s0.j + 0.6).clamped()
    station.GetInputPort("hand.desired_state").FixValue(ctx, target.to_vector())
    for _ in range(5):
        _step(simulator, ctx, robot)
    # The fake hand lags its commands; it reports where it is.
    robot.s = HandState(s0.p, s0.q, s0.j + 0.1)
    robot.lcm.Publish(station.scenario.hardware.estop_channel, estop_message(True, 1).encode())
    for _ in range(10):
        _step(simulator, ctx, robot)
    code, reason = station.fault(ctx)
    assert code == FaultCode.ESTOP and "e-stop" in reason
    cmd = station.GetOutputPort("hardware.command").Eval(ctx)
    np.testing.assert_allclose(cmd[7:], s0.j + 0.1)  # the measured position, not the target
    np.testing.assert_allclose(robot.commands[-1], s0.j + 0.1)


def test_a_wrong_size_status_is_ignored_and_the_station_keeps_running(rig, caplog):
    station, simulator, ctx, robot, s0 = rig
    bad = hand_status_message(np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS), np.zeros(NUM_JOINTS), utime=1)
    bad.num_joints, bad.joint_position_measured = 16, [9.0] * 16
    robot.lcm.Publish(station.scenario.hardware.hand_status_channel, bad.encode())
    simulator.AdvanceTo(ctx.get_time() + DT)
    for _ in range(5):
        _step(simulator, ctx, robot)
    assert "expected num_joints 22, got 16" in caplog.text
    assert station.serializers["hand_status"].num_rejected == 1
    assert station.fault(ctx)[0] == FaultCode.OK
    np.testing.assert_allclose(station.GetOutputPort("hand.state_estimated").Eval(ctx)[7:], s0.j)
