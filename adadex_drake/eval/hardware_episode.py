"""One grasp episode on the hardware (LCM) station: the controller side of `simulate --hardware`.

The same pipeline as `eval.episode.run_episode` (`MakeGraspPipeline(scenario, station=MakeHardwareStation(
scenario))`), run paced at real time against a robot (or `python -m
adadex_drake.hardware_sim`). What differs is only what cannot be done to a real robot:

1. Start-up: wait for the robot's first status and a point cloud from every camera
   (`HardwareGraspStation.wait_for_robot`, clear error on timeout).
2. Look: the proposer sees the first cloud (the robot parks the hand out of view), as in simulation.
3. Homing: the simulation turns the parked hand to the grasp's orientation by setting its state; here a
   second hardware station, driven by a `HomingTrajectory`, moves the hand there (park position, grasp
   orientation, open fingers) through the same safety filter, and waits until it has settled.
4. Grasp: the pipeline runs from t = 0 with the hand at rest at that start pose, so its stage timeline
   is comparable with the in-process episode's.
5. Judge: with the stand-in's ground truth (`object.pose_ground_truth`) the in-process criteria
   (`eval.success`: rise and slip in the palm frame); on a real robot, which has none, the touch proxy:
   the sequencer finished and at least two pads still touch the object at the end of the hold.

A hardware fault (status timeout, e-stop) ends the episode with the fault as the failure reason.
"""

import time

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.geometry import Meshcat
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.scenario import Scenario
from adadex_drake.diagrams.hardware_station import HardwareGraspStation, MakeHardwareStation
from adadex_drake.diagrams.pipeline import GraspPipeline
from adadex_drake.errors import RobotError
from adadex_drake.eval.episode import (
    PARK_POSITION_W,
    EpisodeResult,
    draw_cloud,
    mark_stage,
    proposer_failure,
    refinement_extras,
    save_replay,
)
from adadex_drake.eval.success import SuccessCriteria, lift_failure_reason, pose_change
from adadex_drake.hand.state import HandState
from adadex_drake.systems.grasp_sequencer import Mode
from adadex_drake.systems.hardware_safety import FaultCode
from adadex_drake.systems.homing_trajectory import HomingTrajectory, homing_duration

__all__ = ["HardwareEpisodeError", "home_hand", "run_hardware_episode"]

# Homing is done when the measured palm is within these of the goal (and the joints within 0.02 rad).
_HOME_POSITION_TOL = 2e-3  # m
_HOME_ANGLE_TOL = np.deg2rad(1.0)  # rad
_HOME_JOINT_TOL = 0.02  # rad
_MIN_TOUCH_PADS = 2


class HardwareEpisodeError(RobotError, RuntimeError):
    """The episode could not run on the robot (a fault during homing, no settling)."""


def _pose(v: np.ndarray) -> RigidTransform:
    return RigidTransform(RotationMatrix(Quaternion(v[3:7] / np.linalg.norm(v[3:7]))), v[:3])


def _fault_check(station: HardwareGraspStation, st_ctx, what: str) -> None:
    code, reason = station.fault(st_ctx)
    if code in (FaultCode.STATUS_TIMEOUT, FaultCode.ESTOP):
        raise HardwareEpisodeError(f"hardware fault {code.name} during {what}: {reason}")


def home_hand(scenario: Scenario, lcm, goal: HandState, *, settle_timeout: float = 3.0, log=print) -> HandState:
    """Moves the robot's hand to `goal` through a fresh hardware station; returns the measured state."""
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeHardwareStation(scenario, lcm=lcm))
    probe = station.CreateDefaultContext()
    station.wait_for_robot(probe, require_point_cloud=False)
    start = HandState.from_vector(station.GetOutputPort("hand.state_estimated").Eval(probe))
    hw = scenario.hardware
    duration = homing_duration(start, goal, max_root_speed=hw.max_root_speed,
                               max_angular_speed=hw.max_root_angular_speed, max_joint_speed=hw.max_joint_speed)
    homing = builder.AddNamedSystem("homing", HomingTrajectory(goal, duration))
    builder.Connect(station.GetOutputPort("hand.state_estimated"), homing.get_measured_state_input_port())
    builder.Connect(homing.get_desired_state_output_port(), station.GetInputPort("hand.desired_state"))
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.set_target_realtime_rate(1.0)
    ctx = simulator.get_mutable_context()
    st_ctx = station.GetMyMutableContextFromRoot(ctx)
    station.wait_for_robot(st_ctx, require_point_cloud=False)
    simulator.Initialize()
    log(f"homing: {duration:.2f} s to the start pose")
    t_end = duration + settle_timeout
    while ctx.get_time() < t_end:
        simulator.AdvanceTo(ctx.get_time() + 0.05)
        _fault_check(station, st_ctx, "homing")
        if ctx.get_time() < duration:
            continue
        s = HandState.from_vector(station.GetOutputPort("hand.state_estimated").Eval(st_ctx))
        X = s.X_AP().inverse() @ goal.X_AP()
        if (np.linalg.norm(X.translation()) < _HOME_POSITION_TOL
                and X.rotation().ToAngleAxis().angle() < _HOME_ANGLE_TOL
                and np.max(np.abs(s.j - goal.j)) < _HOME_JOINT_TOL):
            return s
    raise HardwareEpisodeError(f"homing: the hand did not settle at the start pose within {settle_timeout:.1f} s "
                               "after the move")


def run_hardware_episode(scenario: Scenario, *, pipeline: GraspPipeline, meshcat: Meshcat | None = None,
                         record: str | None = None, criteria: SuccessCriteria | None = None,
                         max_sim_time: float = 20.0, log=print) -> EpisodeResult:
    """Runs one grasp on the robot behind `pipeline.station` (a HardwareGraspStation); see the module doc."""
    criteria = criteria or SuccessCriteria()
    station = pipeline.station
    if not isinstance(station, HardwareGraspStation):
        raise TypeError("run_hardware_episode needs a pipeline built on MakeHardwareStation(...)")
    wall0 = time.perf_counter()
    lcm = station.lcm

    # 1-2. Start-up and the first look (the proposer in a context of its own, fed the received cloud).
    probe = station.CreateDefaultContext()
    station.wait_for_robot(probe)
    cloud = station.GetOutputPort("object.point_cloud").Eval(probe)
    truth0 = station.GetOutputPort("object.pose_ground_truth").Eval(probe).copy()
    proposer_ctx = pipeline.proposer.CreateDefaultContext()
    pipeline.proposer.GetInputPort("object.point_cloud").FixValue(proposer_ctx, cloud)
    target_vec = pipeline.proposer.GetOutputPort("target_grasp").Eval(proposer_ctx)
    target = HandState.from_vector(target_vec) if np.all(np.isfinite(target_vec)) else None

    # 3. Homing to the start pose (park position, the grasp's orientation, open fingers).
    if target is not None:
        home_hand(scenario, lcm, HandState(PARK_POSITION_W, target.q, np.zeros(22)), log=log)
    build_time = time.perf_counter() - wall0

    # 4. The grasp, paced at real time.
    simulator = Simulator(pipeline.diagram)
    simulator.set_target_realtime_rate(1.0)
    ctx = simulator.get_mutable_context()
    st_ctx = pipeline.station_context(ctx)
    station.wait_for_robot(st_ctx)
    if meshcat is not None:
        meshcat.SetCameraPose([-0.45, 0.35, 0.45], [0.0, 0.0, 0.12])
        draw_cloud(meshcat, station, st_ctx)
        if record:
            meshcat.StartRecording(set_visualizations_while_recording=False)
    seq_ctx = pipeline.sequencer.GetMyContextFromRoot(ctx)
    status_port = pipeline.sequencer.get_status_output_port()
    truth_port = station.GetOutputPort("object.pose_ground_truth")
    simulator.Initialize()
    sim_wall0 = time.perf_counter()
    marks: dict = {}
    tactile = (np.zeros(6), np.zeros(6))
    fault = ""

    def X_PO():
        s = HandState.from_vector(station.GetOutputPort("hand.state_estimated").Eval(st_ctx))
        return s.X_AP().inverse() @ _pose(truth_port.Eval(st_ctx))

    has_truth = bool(np.all(np.isfinite(truth0)))
    while ctx.get_time() < max_sim_time:
        simulator.AdvanceTo(ctx.get_time() + 0.05)
        code, reason = station.fault(st_ctx)
        if code in (FaultCode.STATUS_TIMEOUT, FaultCode.ESTOP):
            fault = f"hardware fault {code.name}: {reason}"
            break
        mode = status_port.Eval(seq_ctx).mode
        touch = mark_stage(marks, mode, ctx.get_time(), lambda: X_PO() if has_truth else None, station, st_ctx)
        tactile = touch if touch is not None else tactile
        if mode in (Mode.DONE, Mode.FAILED):
            break
    status = status_port.Eval(seq_ctx)
    sim_wall = time.perf_counter() - sim_wall0
    if meshcat is not None and record:
        save_replay(meshcat, record, log)

    # 5. Judge.
    rise, slip, slip_angle = np.nan, np.inf, np.inf
    if has_truth:
        rise = float(truth_port.Eval(st_ctx)[2] - truth0[2])
        if "hold" in marks:
            slip, slip_angle = pose_change(marks["hold"][1], X_PO())
    lift = scenario.sequencer.lift_height
    if fault:
        reason = fault
    elif status.mode == Mode.FAILED:
        reason = ": ".join(r for r in (status.failure, proposer_failure(pipeline.proposer, target, ctx)) if r)
    elif status.mode != Mode.DONE:
        reason = f"timeout: still in {status.mode.name.lower()} at {ctx.get_time():.1f} s"
    elif has_truth:
        reason = lift_failure_reason(rise, lift, slip, slip_angle, criteria)
    else:
        touching = int(np.sum(station.GetOutputPort("tactile.in_contact").Eval(st_ctx) > 0.5))
        reason = "" if touching >= _MIN_TOUCH_PADS else (
            f"touch: only {touching} pad(s) in contact at the end of the hold (object dropped?)")
    return EpisodeResult(success=not reason, reason=reason, timeline=list(status.timeline),
                         tactile_force=tactile[0], tactile_intensity=tactile[1],
                         object_rise=rise if np.isfinite(rise) else 0.0, slip=slip,
                         sim_time=ctx.get_time(), wall_time=time.perf_counter() - wall0, target=target,
                         extras={"build_time": build_time, "sim_wall_time": sim_wall,
                                 "judged_by": "ground truth" if has_truth else "touch",
                                 **refinement_extras(pipeline, ctx)})
