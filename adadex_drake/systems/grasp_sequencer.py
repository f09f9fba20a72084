"""The staged grasp executor: reach -> approach -> close -> settle -> [pre-lift] -> lift -> hold.

The sequencer turns one grasp target into PD targets for the station's `hand.desired_state`. It plans the
reach on its first update from the object point cloud (see `adadex_drake.planning.reach_planner`), then
plays a queue of timed segments, each interpolating the commanded hand state (smoothstep in time, slerp in
orientation) from where the previous segment ended. At the pre-lift moment it waits for a decision:

  decision (30) = [code, s_new (29)]; code 0: wait, 1: lift, 2: re-grasp at s_new.

If the decision port is not connected it lifts at once (open loop). A re-grasp opens the fingers, retreats
along the palm normal, moves to the new target's IK-checked pre-grasp and approaches again, so the hand
never sweeps through the object.

During the lift and the hold the decision is read too: a re-grasp there (a refinement that watches the
pads while the object is carried, `RefinementConfig.lift_check`) aborts the lift: the hand goes back down
to the pre-lift pose, still closed, so an object still in the hand is set down, then it releases and
re-grasps as above. LOOK_AGAIN aborts the lift the same way, but after the retreat the hand goes to
``SequencerConfig.look_position`` (out of the cameras' view of the object), waits ``look_time`` for the
dropped object to come to rest and enters REOBSERVE, where it waits for a decision on the cloud seen now:
REGRASP at s_new, or PROPOSE (the `target_grasp` input, which the proposer recomputes from that cloud).
Either is planned with a new reach planner built on that cloud. Unconnected, REOBSERVE proposes. With
``SequencerConfig.regain_rest_height`` the lifts after a look go farther by as much as that cloud's
centroid rests lower than the first cloud's (a bottle that fell on its side: 3.5 cm;
``SequencerStatus.lift_extension``).
"""


import copy
import dataclasses
import enum
from dataclasses import dataclass, field

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.hand.spec import HandSpec, shadow_hand_spec
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.planning.hand_kinematics import PadKinematics
from adadex_drake.planning.interpolation import interpolate, smoothstep
from adadex_drake.planning.reach_planner import PlanningError, ReachPlanner


class Mode(enum.IntEnum):
    IDLE = 0
    REACH = 1
    APPROACH = 2
    CLOSE = 3
    SETTLE = 4
    PRE_LIFT = 5
    RELEASE = 6  # opening for a re-grasp
    RETREAT = 7
    LIFT = 8
    HOLD = 9
    DONE = 10
    FAILED = 11
    REOBSERVE = 12  # after a dropped lift: the hand out of view, waiting for a grasp on the cloud seen now


class Decision(enum.IntEnum):
    WAIT = 0
    LIFT = 1
    REGRASP = 2  # at s_new (PRE_LIFT; LIFT or HOLD: abort first; REOBSERVE)
    LOOK_AGAIN = 3  # LIFT or HOLD: abort, set down, go out of view and enter REOBSERVE
    PROPOSE = 4  # REOBSERVE only: re-grasp at the proposer's grasp for the cloud seen now


@dataclass(frozen=True)
class _Segment:
    mode: Mode
    duration: float
    end: HandState | None  # None: hold the start state

    def __deepcopy__(self, memo):
        return self  # immutable (and so is its HandState)


@dataclass
class SequencerStatus:
    """What the sequencer did: the stage timeline [(mode name, t_start)] and a failure reason."""

    mode: Mode = Mode.IDLE
    timeline: list = field(default_factory=list)
    failure: str = ""
    target: HandState | None = None
    pregrasp: HandState | None = None
    closed: HandState | None = None
    regrasps: int = 0
    #: m: how much farther than `lift_height` the lifts go (`SequencerConfig.regain_rest_height`; 0 until a look)
    lift_extension: float = 0.0

    def __deepcopy__(self, memo):
        # The timeline's entries are (str, float) tuples and the HandStates are immutable: a new list is
        # a deep copy (Drake clones this at every update; copy.deepcopy of the fields cost ~10x more).
        return dataclasses.replace(self, timeline=list(self.timeline))


@dataclass
class _Memory:
    status: SequencerStatus = field(default_factory=SequencerStatus)
    queue: list = field(default_factory=list)
    segment: _Segment | None = None
    segment_start_time: float = 0.0
    segment_start_state: HandState | None = None
    planner: ReachPlanner | None = None  # the episode's planner, for re-grasps (shared by copies: a memo only)
    rest_height: float | None = None  # m, W: the height of the centroid of the cloud the first grasp was planned on

    def __deepcopy__(self, memo):
        return _Memory(status=copy.deepcopy(self.status, memo), queue=list(self.queue), segment=self.segment,
                       segment_start_time=self.segment_start_time, segment_start_state=self.segment_start_state,
                       planner=self.planner, rest_height=self.rest_height)


@dataclass(frozen=True)
class _ProvidedPlanner:
    """A planner built outside for one cloud (`GraspSequencer.provide_planner`): key = the cloud's digest."""

    planner: ReachPlanner | None = None
    key: int | None = None

    def __deepcopy__(self, memo):
        return self  # frozen, and the planner is a memo of plans for one cloud: clones share it


def _cloud_key(xyz_W: np.ndarray) -> int:
    return hash(np.ascontiguousarray(xyz_W, dtype=np.float64).tobytes())


class GraspSequencer(LeafSystem):
    """Executes a grasp in stages and reports the pre-lift moment.

    .. pydrake_system::

        name: GraspSequencer
        input_ports:
        - target_grasp
        - hand.state_estimated
        - object.point_cloud
        - decision
        output_ports:
        - hand.desired_state
        - sequencer.mode
        - sequencer.status

    Input ports:
      target_grasp: s_g (29), world frame: the palm pose and the joints where the fingers meet the object.
      hand.state_estimated: s (29), the measured hand state.
      object.point_cloud: PointCloud (world frame), used to plan the reach against the perceived object.
      decision: (30) [code, s_new]; optional (unconnected = lift right after settling). Read in PRE_LIFT
        (wait, lift or re-grasp), during LIFT and HOLD (re-grasp or look again abort the lift; other codes
        are ignored) and in REOBSERVE (wait, re-grasp at s_new, or propose).
    Output ports:
      hand.desired_state: s_d (29), the PD target; zero-order held at `period`.
      sequencer.mode: (1) the Mode as a float.
      sequencer.status: SequencerStatus (timeline, failure reason, planned states).
    """

    def __init__(self, *, table_top_z: float, config: SequencerConfig | None = None, spec: HandSpec | None = None):
        super().__init__()
        self.config = config or SequencerConfig()
        self.spec = spec or shadow_hand_spec()
        self._table_top_z = table_top_z
        self._kinematics = PadKinematics(self.spec)  # for the squeeze (closing) targets
        self._target = self.DeclareVectorInputPort("target_grasp", STATE_DIM)
        self._measured = self.DeclareVectorInputPort("hand.state_estimated", STATE_DIM)
        self._cloud = self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
        self._decision = self.DeclareVectorInputPort("decision", 1 + STATE_DIM)
        self._desired_index = self.DeclareDiscreteState(STATE_DIM)
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(_Memory()))
        self._provided_index = self.DeclareAbstractParameter(AbstractValue.Make(_ProvidedPlanner()))
        self._desired_out = self.DeclareStateOutputPort("hand.desired_state", self._desired_index)
        self._mode_out = self.DeclareVectorOutputPort("sequencer.mode", 1, self._calc_mode)
        self._status_out = self.DeclareAbstractOutputPort(
            "sequencer.status", lambda: AbstractValue.Make(SequencerStatus()), self._calc_status)
        self.DeclareInitializationUnrestrictedUpdateEvent(self._initialize)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.config.period, 0.0, self._update)

    # ---- port getters -------------------------------------------------------------------------------
    def get_target_input_port(self):
        return self._target

    def get_measured_state_input_port(self):
        return self._measured

    def get_point_cloud_input_port(self):
        return self._cloud

    def get_decision_input_port(self):
        return self._decision

    def get_desired_state_output_port(self):
        return self._desired_out

    def get_mode_output_port(self):
        return self._mode_out

    def get_status_output_port(self):
        return self._status_out

    # ---- outputs ------------------------------------------------------------------------------------
    def _memory(self, context) -> _Memory:
        return context.get_abstract_state(self._memory_index).get_value()

    def _calc_mode(self, context, output):
        output.SetAtIndex(0, float(self._memory(context).status.mode))

    def _calc_status(self, context, output):
        output.set_value(copy.deepcopy(self._memory(context).status))

    def planner_for_cloud(self, xyz_W: np.ndarray) -> ReachPlanner:
        """A new reach planner (~0.4 s to build) for an object cloud (N, 3), world frame, with this
        sequencer's settings. Raises ValueError for a cloud with fewer than 4 finite points."""
        xyz_W = np.ascontiguousarray(xyz_W, dtype=np.float64)
        if len(xyz_W) < 4 or not np.all(np.isfinite(xyz_W)):
            raise ValueError(f"object point cloud has {len(xyz_W)} usable points")
        return ReachPlanner(xyz_W, self._table_top_z, config=self.config.reach, spec=self.spec)

    def provide_planner(self, context, xyz_W: np.ndarray, planner: ReachPlanner) -> None:
        """Lets this context's episodes use `planner` (built by `planner_for_cloud(xyz_W)`) when the cloud
        they read is `xyz_W`, instead of building their own (the data engine runs many attempts on one
        cloud). Stored as a parameter of the context."""
        context.get_mutable_abstract_parameter(self._provided_index).set_value(
            _ProvidedPlanner(planner, _cloud_key(xyz_W)))

    def _planner_for(self, context, xyz_W: np.ndarray) -> ReachPlanner:
        provided = context.get_abstract_parameter(self._provided_index).get_value()
        if provided.planner is not None and provided.key == _cloud_key(xyz_W):
            return provided.planner
        return self.planner_for_cloud(xyz_W)

    # ---- updates ------------------------------------------------------------------------------------
    def _initialize(self, context, state):
        s = self._measured.Eval(context)
        state.get_mutable_discrete_state(self._desired_index).SetFromVector(s)
        state.get_mutable_abstract_state(self._memory_index).set_value(_Memory())

    def _enter(self, memory: _Memory, mode: Mode, t: float):
        memory.status.mode = mode
        memory.status.timeline.append((mode.name.lower(), round(t, 4)))

    def _fail(self, memory: _Memory, t: float, reason: str):
        memory.queue = []
        memory.segment = None
        memory.status.failure = reason
        self._enter(memory, Mode.FAILED, t)

    def _start_queue(self, memory: _Memory, t: float, start: HandState, segments: list[_Segment]):
        memory.queue = list(segments)
        memory.segment = None
        memory.segment_start_state = start
        self._next_segment(memory, t)

    def _next_segment(self, memory: _Memory, t: float):
        if memory.segment is not None and memory.segment.end is not None:
            memory.segment_start_state = memory.segment.end
        memory.segment = memory.queue.pop(0) if memory.queue else None
        memory.segment_start_time = t
        if memory.segment is not None:
            self._enter(memory, memory.segment.mode, t)

    def _grasp_segments(self, planner: ReachPlanner, start: HandState, target: HandState,
                        memory: _Memory) -> list[_Segment]:
        cfg = self.config
        plan = planner.plan(target)
        closed = self._kinematics.squeeze_target(target, cfg.squeeze_depth)
        memory.status.target, memory.status.pregrasp, memory.status.closed = target, plan.pregrasp, closed
        reach_time = max(cfg.min_reach_time, float(np.linalg.norm(plan.pregrasp.p - start.p)) / cfg.reach_speed)
        return [
            _Segment(Mode.REACH, reach_time, plan.pregrasp),
            _Segment(Mode.APPROACH, cfg.approach_time, plan.grasp_open),
            _Segment(Mode.CLOSE, cfg.close_time, closed),
            _Segment(Mode.SETTLE, cfg.settle_time, None),
        ]

    def _update(self, context, state):
        t = context.get_time()
        memory: _Memory = copy.deepcopy(self._memory(context))
        desired = HandState.from_vector(context.get_discrete_state(self._desired_index).get_value())
        mode = memory.status.mode
        abort = self._abort_requested(context) if mode in (Mode.LIFT, Mode.HOLD) else None

        if mode == Mode.IDLE:
            start = HandState.from_vector(self._measured.Eval(context))
            try:
                target_vector = self._target.Eval(context)
                if not np.all(np.isfinite(target_vector)):
                    raise ValueError("no grasp target (the proposer found none)")
                target = HandState.from_vector(target_vector).clamped(self.spec)
                xyz_W = self._cloud.Eval(context).xyzs().T
                memory.planner = self._planner_for(context, xyz_W)
                memory.rest_height = float(np.mean(xyz_W[:, 2]))
                self._start_queue(memory, t, start, self._grasp_segments(memory.planner, start, target, memory))
            except (PlanningError, ValueError) as e:
                self._fail(memory, t, f"planning: {e}")
        elif abort == Decision.REGRASP:
            self._regrasp(context, memory, t, desired, lowered_from=self._prelift_pose(memory, desired))
        elif abort == Decision.LOOK_AGAIN:
            self._look_again(memory, t, desired, lowered_from=self._prelift_pose(memory, desired))
        elif memory.segment is not None:
            seg = memory.segment
            u = (t - memory.segment_start_time) / seg.duration
            if seg.end is not None:
                desired = interpolate(memory.segment_start_state, seg.end, smoothstep(u))
            if u >= 1.0 - 1e-9:
                self._next_segment(memory, t)
                if memory.segment is None:
                    self._segments_done(memory, t, desired)
        elif mode == Mode.PRE_LIFT:
            self._decide(context, memory, t, desired)
        elif mode == Mode.REOBSERVE:
            self._decide_after_look(context, memory, t, desired)

        state.get_mutable_discrete_state(self._desired_index).SetFromVector(desired.to_vector())
        state.get_mutable_abstract_state(self._memory_index).set_value(memory)

    def _segments_done(self, memory: _Memory, t: float, desired: HandState):
        last = memory.status.timeline[-1][0] if memory.status.timeline else ""
        if last == Mode.SETTLE.name.lower():
            self._enter(memory, Mode.PRE_LIFT, t)
        elif last == Mode.HOLD.name.lower():
            self._enter(memory, Mode.DONE, t)
        elif last == Mode.RETREAT.name.lower():  # only a look-again queue ends retreated
            self._enter(memory, Mode.REOBSERVE, t)

    def _read_decision(self, context, unconnected: Decision) -> tuple[np.ndarray | None, int]:
        """(the decision vector, its code); (None, `unconnected`) when the decision port is not connected."""
        if not self._decision.HasValue(context):
            return None, unconnected
        d = self._decision.Eval(context)
        return d, int(round(d[0]))

    def _decide(self, context, memory: _Memory, t: float, desired: HandState):
        cfg = self.config
        _, code = self._read_decision(context, Decision.LIFT)
        if code == Decision.WAIT:
            return
        if code == Decision.LIFT:
            lift = cfg.lift_height + memory.status.lift_extension
            lifted = HandState(desired.p + np.array([0.0, 0.0, lift]), desired.q, desired.j)
            self._start_queue(memory, t, desired, [_Segment(Mode.LIFT, cfg.lift_time, lifted),
                                                   _Segment(Mode.HOLD, cfg.hold_time, None)])
            return
        if code == Decision.REGRASP:
            self._regrasp(context, memory, t, desired)
            return
        self._fail(memory, t, f"unknown decision code {code}")

    def _abort_requested(self, context) -> Decision | None:
        """REGRASP or LOOK_AGAIN when the decision asks to abort the lift, else None."""
        _, code = self._read_decision(context, Decision.WAIT)
        return Decision(code) if code in (Decision.REGRASP, Decision.LOOK_AGAIN) else None

    def _prelift_pose(self, memory: _Memory, desired: HandState) -> HandState:
        """The pre-lift pose of the lift or hold in progress: the LIFT segment's start, or the hold's pose
        `lift_height` (+ the lift extension) lower (the lift only raises the palm)."""
        if memory.status.mode == Mode.LIFT:
            return memory.segment_start_state
        lift = self.config.lift_height + memory.status.lift_extension
        return HandState(desired.p - np.array([0.0, 0.0, lift]), desired.q, desired.j)

    def _release_segments(self, desired: HandState, lowered_from: HandState | None) -> tuple[list, HandState]:
        """Release and retreat from the commanded grasp `desired`: (segments, the retreated state). With
        `lowered_from` (the pre-lift pose of an aborted lift) the hand first goes back down there, still closed."""
        cfg = self.config
        segments = []
        if lowered_from is not None:
            drop = float(desired.p[2] - lowered_from.p[2])
            lowered = HandState(lowered_from.p, desired.q, desired.j)
            segments.append(_Segment(Mode.RELEASE, max(cfg.release_time, cfg.lift_time * drop / max(
                cfg.lift_height, 1e-9)), lowered))
            desired = lowered
        released = self._kinematics.squeeze_target(desired, -cfg.reach.open_distance)
        away_W = desired.X_AP().rotation().matrix()[:, 1]
        retreated = HandState(desired.p + cfg.reach.backoff * away_W, desired.q, released.j)
        segments += [_Segment(Mode.RELEASE, cfg.release_time, released),
                     _Segment(Mode.RETREAT, cfg.approach_time, retreated)]
        return segments, retreated

    def _regrasp(self, context, memory: _Memory, t: float, desired: HandState, lowered_from: HandState | None = None):
        """Queues release, retreat and the grasp segments for the decision's target (see `_release_segments`)."""
        try:
            target = HandState.from_vector(self._decision.Eval(context)[1:]).clamped(self.spec)
            segments, retreated = self._release_segments(desired, lowered_from)
            segments += self._grasp_segments(memory.planner, retreated, target, memory)
            memory.status.regrasps += 1
            self._start_queue(memory, t, desired, segments)
        except (PlanningError, ValueError) as e:
            self._fail(memory, t, f"re-grasp planning: {e}")

    def _look_again(self, memory: _Memory, t: float, desired: HandState, lowered_from: HandState):
        """Queues release and retreat, the move to the look position (fingers open, the palm's orientation
        kept) and the wait there; the queue's end enters REOBSERVE."""
        cfg = self.config
        segments, retreated = self._release_segments(desired, lowered_from)
        away = HandState(np.asarray(cfg.look_position, dtype=float), retreated.q, retreated.j)
        travel = float(np.linalg.norm(away.p - retreated.p))
        segments += [_Segment(Mode.RETREAT, max(cfg.min_reach_time, travel / cfg.reach_speed), away),
                     _Segment(Mode.RETREAT, cfg.look_time, None)]
        self._start_queue(memory, t, desired, segments)

    def _decide_after_look(self, context, memory: _Memory, t: float, desired: HandState):
        """In REOBSERVE: plans the decided grasp (s_new, or the proposer's) with a planner built on the cloud
        seen now; waits on WAIT."""
        d, code = self._read_decision(context, Decision.PROPOSE)
        if code == Decision.WAIT:
            return
        if code not in (Decision.REGRASP, Decision.PROPOSE):
            self._fail(memory, t, f"decision code {code} in reobserve (need re-grasp or propose)")
            return
        try:
            vector = d[1:] if code == Decision.REGRASP else self._target.Eval(context)
            if not np.all(np.isfinite(vector)):
                raise ValueError("no grasp target for the cloud seen after the drop")
            target = HandState.from_vector(vector).clamped(self.spec)
            xyz_W = self._cloud.Eval(context).xyzs().T
            memory.planner = self._planner_for(context, xyz_W)
            if self.config.regain_rest_height and memory.rest_height is not None:  # the planner refused < 4 points
                sunk = memory.rest_height - float(np.mean(xyz_W[:, 2]))
                extension = min(sunk, self.config.max_lift_extension) if sunk >= self.config.min_lift_extension else 0.0
                memory.status.lift_extension = float(extension)
            segments = self._grasp_segments(memory.planner, desired, target, memory)
            memory.status.regrasps += 1
            self._start_queue(memory, t, desired, segments)
        except (PlanningError, ValueError) as e:
            self._fail(memory, t, f"re-grasp planning after the drop: {e}")
