"""Executes grasp candidates in the simulated station and records each attempt at the pre-lift moment.

One `AttemptExecutor` is built per (scenario, object): a diagram of the grasp station and the
`GraspSequencer` whose grasp target and object cloud are fixed inputs, so the cameras render only when
`observe` asks for a cloud and the attempts themselves cost physics alone.

An attempt (`run`):
  1. plans the pre-grasp for the target by IK against the perceived cloud (the same `ReachPlanner` the
     sequencer uses; an unreachable target is reported, not simulated),
  2. puts the hand at that pre-grasp (the paper sets the root directly; the reach from afar is the station
     episode's business, not the data's), then runs approach -> close -> settle -> pre-lift -> lift -> hold,
  3. snapshots touch, hand state and hand cloud at the pre-lift moment (a simulator monitor, so the
     snapshot is the exact step the sequencer enters PRE_LIFT), and
  4. labels y with the shared success criterion of `adadex_drake.eval.success`; with
     `stop_decided_failures` (the default) an attempt whose lift can no longer succeed stops there
     (`data.lift_foresight`: the hand clear above an object that cannot rise on its own), labelled
     "not lifted" as the full run would be, its rise and sim_time those of the moment it stopped.

Frames: W world; C the *object-centric frame* of the records: origin at the centroid of the object cloud
as perceived at rest, axes parallel to W (z up). C is what a real robot can compute from its camera cloud,
so a model trained in C runs unchanged on hardware. X_WC and the true object pose X_CO are recorded too.
"""

import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.math import RigidTransform
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus

from adadex_drake.config.scenario import Scenario
from adadex_drake.data.lift_foresight import LiftForesight
from adadex_drake.diagrams.station import MakeGraspStation
from adadex_drake.eval.episode import PARK_POSITION_W
from adadex_drake.eval.success import SuccessCriteria, lift_failure_reason, object_lost_reason, pose_change
from adadex_drake.hand.model import chart_centred_on
from adadex_drake.hand.state import HandState
from adadex_drake.planning.reach_planner import PlanningError
from adadex_drake.systems.grasp_sequencer import GraspSequencer, Mode
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy
from adadex_drake.systems.tactile_mapper import map_tactile

# Failure codes stored with every attempt (the free-text reason is kept too; an object pushed through the
# table or knocked off it is "not_lifted", its reason says which).
OUTCOME_CODES = {"success": 0, "not_lifted": 1, "slipped": 2, "timeout": 3, "sequencer": 4}


@dataclass
class Observation:
    """The object as the cameras saw it at rest, with the hand parked out of view."""

    X_WO: RigidTransform  # true object pose at rest (simulation only)
    xyz_W: np.ndarray  # (N, 3) m
    rgb: np.ndarray  # (N, 3) in [0, 1]
    p_WC: np.ndarray  # (3,) centroid of xyz_W: the origin of the record frame C

    @property
    def X_WC(self) -> RigidTransform:
        return RigidTransform(self.p_WC)

    @property
    def xyz_C(self) -> np.ndarray:
        return self.xyz_W - self.p_WC


@dataclass
class AttemptRecord:
    """One executed attempt. Arrays in frame C unless named otherwise; see `adadex_drake.data.schema`."""

    success: bool
    outcome: int  # OUTCOME_CODES
    reason: str
    target: np.ndarray  # (29,) commanded grasp s_g in C
    state: np.ndarray  # (29,) measured hand state at the pre-lift moment, in C
    object_cloud: np.ndarray  # (N, 6) xyz (C) + rgb in [0, 1]
    p_vt: np.ndarray  # (N, 13) tactile-mapped cloud (C): touch now, mapped on the cloud seen at rest
    contact_map: np.ndarray  # (N,) uint8 pad id per point, contacts carried back with the object (see _record)
    hand_cloud: np.ndarray  # (M, 4) xyz (C) + part id
    force: np.ndarray  # (6,) N
    intensity: np.ndarray  # (6,) in [0, 1]
    in_contact: np.ndarray  # (6,) 0/1
    contact_points: np.ndarray  # (6, 3) C, NaN for pads without contact
    X_CO_prelift: np.ndarray  # (7,) true object pose in C at pre-lift [p, q wxyz]
    object_rise: float  # m
    slip: float  # m
    slip_angle: float  # rad
    sim_time: float  # s simulated
    wall_time: float  # s
    timeline: list = field(default_factory=list)


class Unreachable(RuntimeError):
    """The target has no collision-free pre-grasp (nothing was simulated)."""


def pose_vector(X: RigidTransform) -> np.ndarray:
    return np.concatenate([X.translation(), X.rotation().ToQuaternion().wxyz()])


class AttemptExecutor:
    """Runs grasp attempts on one object. Build once per worker and object; call `observe`, then `run`."""

    #: How often (s, simulated) the lift's outcome is foreseen during the lift and the hold.
    FORESIGHT_PERIOD = 0.02

    def __init__(self, scenario: Scenario, criteria: SuccessCriteria | None = None, max_sim_time: float = 10.0,
                 stop_decided_failures: bool = True):
        self.scenario = scenario
        self.criteria = criteria or SuccessCriteria()
        self.max_sim_time = max_sim_time
        self.stop_decided_failures = stop_decided_failures
        builder = DiagramBuilder()
        self.station = builder.AddNamedSystem("station", MakeGraspStation(scenario))
        self.sequencer = builder.AddNamedSystem(
            "sequencer", GraspSequencer(table_top_z=scenario.table.top_z, config=scenario.sequencer))
        builder.Connect(self.station.GetOutputPort("hand.state_estimated"),
                        self.sequencer.get_measured_state_input_port())
        builder.Connect(self.sequencer.get_desired_state_output_port(), self.station.GetInputPort("hand.desired_state"))
        builder.ExportInput(self.sequencer.get_target_input_port(), "collect.target_grasp")
        builder.ExportInput(self.sequencer.get_point_cloud_input_port(), "collect.object_cloud")
        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.context = self.simulator.get_mutable_context()
        self._rest_context = None
        self._observation: Observation | None = None
        self._foresight = LiftForesight(
            self.station.hand, self.station.object_body, self.station.object_model.mesh.convex_hull.vertices,
            self.criteria.min_rise_fraction * scenario.sequencer.lift_height)

    # ---- contexts -----------------------------------------------------------------------------------
    @property
    def station_context(self):
        return self.station.GetMyMutableContextFromRoot(self.context)

    @property
    def plant_context(self):
        return self.station.plant_context(self.station_context)

    def _X_PO(self) -> RigidTransform:
        pc = self.plant_context
        return self.station.hand.palm_body.EvalPoseInWorld(pc).inverse() @ self.station.object_body.EvalPoseInWorld(pc)

    # ---- observe ------------------------------------------------------------------------------------
    def observe(self, rng: np.random.Generator) -> Observation:
        """Places the object at a random rest pose, parks the hand and takes the camera cloud.

        Raises ValueError if the cameras see no object (an empty cloud)."""
        self.context.SetTime(0.0)
        st = self.station_context
        X_WO = self.station.place_object(st, rng)
        park = HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22))
        self.station.hand.set_hand_state(self.plant_context, park)
        xyz, rgb = point_cloud_to_numpy(self.station.GetOutputPort("object.point_cloud").Eval(st))
        if len(xyz) < 16:
            raise ValueError(f"the cameras see only {len(xyz)} object points; cannot record attempts "
                             f"on {self.station.object_model.name}")
        rgb = np.full_like(xyz, 0.5) if rgb is None else np.asarray(rgb, dtype=np.float64)
        if rgb.max() > 1.0:
            rgb = rgb / 255.0
        self._observation = Observation(X_WO=X_WO, xyz_W=xyz, rgb=rgb, p_WC=xyz.mean(axis=0))
        # One reach planner per observation, for the checks here and every attempt's episode (a context
        # parameter of the sequencer, copied with the rest state).
        self._planner = self.sequencer.planner_for_cloud(xyz)
        self.sequencer.provide_planner(self.sequencer.GetMyMutableContextFromRoot(self.context), xyz, self._planner)
        self._rest_context = self.context.Clone()
        return self._observation

    # ---- run ----------------------------------------------------------------------------------------
    def run(self, target_W: HandState) -> AttemptRecord:
        """Executes one grasp target (world frame) from its pre-grasp. Raises Unreachable if it has none."""
        obs = self._observation
        if obs is None:
            raise RuntimeError("AttemptExecutor.run: call observe() first")
        wall0 = time.perf_counter()
        target_W = target_W.clamped(self.station.hand.spec)
        try:
            plan = self._planner.plan(target_W)
        except PlanningError as e:
            raise Unreachable(str(e)) from e

        self.context.SetTimeStateAndParametersFrom(self._rest_context)
        st = self.station_context
        # The root chart is centred on the pre-grasp, within 10 deg of the target's orientation (see
        # hand.model: the chart keeps the root's Euler chain far from its singularity).
        self.station.hand.set_hand_state(self.plant_context, plan.pregrasp)
        self.station.set_root_chart(st, chart_centred_on(plan.pregrasp))  # the command converter's chart too
        self.diagram.GetInputPort("collect.target_grasp").FixValue(self.context, target_W.to_vector())
        self.diagram.GetInputPort("collect.object_cloud").FixValue(
            self.context, numpy_to_point_cloud(obs.xyz_W, obs.rgb))

        seq_ctx = self.sequencer.GetMyContextFromRoot(self.context)
        mode_port = self.sequencer.get_mode_output_port()
        snap: dict = {}

        table = self.scenario.table
        rest_z = float(obs.X_WO.translation()[2])
        lifting = (Mode.LIFT, Mode.HOLD)
        next_foresight = [0.0]  # simulated time of the next foresight check (s)

        # Called after every 5 ms step: the contexts and the object's body are looked up once per run.
        plant_context = self.plant_context
        body = self.station.object_body

        def monitor(root_context):
            t = root_context.get_time()
            off = object_lost_reason(body.EvalPoseInWorld(plant_context).translation(),
                                     body.EvalSpatialVelocityInWorld(plant_context), table.size, table.top_z, t)
            if off:  # through the table, off it or ejected: stop before the body's state drifts to NaN
                snap["off_table"] = off
                return EventStatus.ReachedTermination(None, "object left the table")
            mode = Mode(int(mode_port.Eval(seq_ctx)[0]))
            if mode == Mode.PRE_LIFT and "prelift" not in snap:
                snap["prelift"] = self._snapshot()
            elif mode == Mode.HOLD and "hold" not in snap:
                snap["hold"] = self._X_PO()
            if mode in (Mode.DONE, Mode.FAILED):
                return EventStatus.ReachedTermination(None, "attempt finished")
            if self.stop_decided_failures and mode in lifting and t >= next_foresight[0]:
                next_foresight[0] = t + self.FORESIGHT_PERIOD
                why = self._foresight.failed(plant_context, rest_z)
                if why:
                    snap["decided"] = f"decided at {t:.2f} s: {why}"
                    return EventStatus.ReachedTermination(None, "the lift cannot succeed")
            return EventStatus.Succeeded()

        self.simulator.set_monitor(monitor)
        try:
            self.simulator.Initialize()
            self.simulator.AdvanceTo(self.max_sim_time)
        finally:
            self.simulator.clear_monitor()
        status = self.sequencer.get_status_output_port().Eval(seq_ctx)
        return self._record(target_W, snap, status, wall0)

    def _snapshot(self) -> dict:
        st = self.station_context
        port = self.station.GetOutputPort
        return {
            "state": port("hand.state_estimated").Eval(st).copy(),
            "force": port("tactile.force").Eval(st).copy(),
            "intensity": port("tactile.intensity").Eval(st).copy(),
            "in_contact": port("tactile.in_contact").Eval(st).copy(),
            "contact_points_W": port("tactile.contact_points_W").Eval(st).reshape(6, 3).copy(),
            "hand_cloud_W": np.asarray(port("hand.point_cloud").Eval(st), dtype=np.float64).copy(),
            "X_WO": self.station.object_pose(st),
        }

    def _record(self, target_W: HandState, snap: dict, status, wall0: float) -> AttemptRecord:
        obs = self._observation
        X_CW = obs.X_WC.inverse()
        rise, slip, slip_angle = 0.0, np.inf, np.inf
        X_WO_end = self.station.object_pose(self.station_context)
        rise = float(X_WO_end.translation()[2] - obs.X_WO.translation()[2])
        if "hold" in snap:
            slip, slip_angle = pose_change(snap["hold"], self._X_PO())
        if "off_table" in snap:
            reason, outcome = snap["off_table"], OUTCOME_CODES["not_lifted"]
        elif "decided" in snap or status.mode == Mode.DONE:
            # A decided failure is judged by the same criterion at the moment it stopped ("not lifted").
            reason = lift_failure_reason(rise, self.scenario.sequencer.lift_height, slip, slip_angle, self.criteria)
            if "decided" in snap:
                reason = f"{reason} ({snap['decided']})"
            outcome = OUTCOME_CODES["success"] if not reason else (
                OUTCOME_CODES["not_lifted"] if reason.startswith("object not lifted") else OUTCOME_CODES["slipped"])
        elif status.mode == Mode.FAILED:
            reason, outcome = status.failure or "sequencer failed", OUTCOME_CODES["sequencer"]
        else:
            reason = f"timeout: still in {status.mode.name.lower()} at {self.context.get_time():.1f} s"
            outcome = OUTCOME_CODES["timeout"]
        if "prelift" not in snap:
            # The attempt never reached the pre-lift moment (timeout or failure before it): record the
            # final state so the attempt is still a labelled failure with touch as it ended.
            snap["prelift"] = self._snapshot()
        pre = snap["prelift"]
        xyz_C = obs.xyz_C
        active = pre["in_contact"] > 0.5
        points_C = pre["contact_points_W"] - obs.p_WC
        points_C[~active] = np.nan
        # P_vt as the robot computes it at run time: this moment's touch on the cloud seen at rest.
        p_vt = map_tactile(xyz_C, obs.rgb, pre["in_contact"], pre["intensity"], points_C,
                           self.scenario.tactile.mapping_radius)
        # The contact-map label M is *where on the object* each pad touched: the contact points are carried
        # with the object from its pose now back to its rest pose (the closing may push it by a centimetre),
        # so labels land on the surface the cameras saw.
        X_C_rest_W = obs.X_WC.inverse() @ obs.X_WO @ pre["X_WO"].inverse()
        points_rest_C = (X_C_rest_W.rotation().matrix() @ pre["contact_points_W"].T).T + X_C_rest_W.translation()
        points_rest_C[~active] = np.nan
        contact_map = map_tactile(xyz_C, obs.rgb, pre["in_contact"], pre["intensity"], points_rest_C,
                                  self.scenario.tactile.mapping_radius)[:, 6].astype(np.uint8)
        hand_cloud = pre["hand_cloud_W"].copy()
        hand_cloud[:, :3] -= obs.p_WC
        return AttemptRecord(
            success=not reason, outcome=outcome, reason=reason,
            target=target_W.expressed_in(X_CW).to_vector(),
            state=HandState.from_vector(pre["state"]).expressed_in(X_CW).to_vector(),
            object_cloud=np.concatenate([xyz_C, obs.rgb], axis=1).astype(np.float32),
            p_vt=p_vt, contact_map=contact_map, hand_cloud=hand_cloud.astype(np.float32),
            force=pre["force"], intensity=pre["intensity"], in_contact=pre["in_contact"],
            contact_points=points_C, X_CO_prelift=pose_vector(X_CW @ pre["X_WO"]),
            object_rise=rise, slip=float(slip), slip_angle=float(slip_angle),
            sim_time=self.context.get_time(), wall_time=time.perf_counter() - wall0,
            timeline=list(status.timeline))
