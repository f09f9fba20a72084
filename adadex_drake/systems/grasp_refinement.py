"""The closed loop of AdaDexGrasp (paper Sec. 3.6, "Closed-Loop Grasp Optimization") as a discrete system.

At every pre-lift moment of the `GraspSequencer` the refinement judges the grasp and decides:

    y_k = f_theta(P_vt^k, s_k)
    y_k > tau  or  k == K   ->  LIFT
    otherwise               ->  REGRASP at s_{k+1} = s_k (+) g_phi(P_vt^k, s_k),  k <- k + 1

with tau = 0.5 and K = 5 corrections at most (the paper's supplementary).

With ``lift_check`` (not in the paper) the refinement also watches the pads while the object comes up:
when fewer than ``lift_check_min_pads`` press (intensity >= ``lift_check_min_intensity``) during the
lift, the grasp is losing the object; the decision turns to REGRASP, the sequencer aborts the lift (back
down to the pre-lift pose, release, retreat) and the corrector's next grasp, proposed from the touch at
the pre-lift moment, is a correction like any other (counted in k; none once K are made). The classifier
judges the touch before the lift; most failures on real meshes are drops during the lift whose pre-lift
touch looks like a success's (`docs/closed_loop.md`). A lift the pads carry is not changed at all.
A drop moves the object (2-13 cm and up to half a turn on the development meshes), so the cloud latched
at rest no longer shows it. With ``lift_check_regrasp`` "look_propose" or "look_correct" the alarm decides
LOOK_AGAIN instead: the sequencer sets the object down, takes the hand out of the cameras' view and waits
in REOBSERVE; there the refinement latches the cloud it sees now (the frame C of every later judgement)
and decides PROPOSE (the proposer's first grasp on that cloud) or REGRASP at the corrector's proposal from
the pre-lift touch, placed in the new cloud's frame C. Either counts in k. With ``propose_when_turned_over``
"look_correct" proposes instead when the new cloud is lower than the old one by more than
``turned_over_height_change`` (the drop turned the object over: a bottle lying on its side).

With ``switch_after_rejections`` = n (needs a look-again ``lift_check_regrasp`` and a `HypothesisSource`)
the loop stops correcting a grasp the classifier has rejected n times: it re-grasps at the next contact
hypothesis of the deployed order (the first grasp is hypothesis 0) on the cloud latched at rest, as the
corrections are planned. From then on the pads judge: each hypothesis is lifted whatever the classifier
says (y is still logged), and a drop the lift check sees looks again and takes the hypothesis after it on
the cloud seen then. On the real meshes the classifier rejects the adapter's corrections of a failing grasp
as it rejects the grasp (y ~0.1, five times), while another hypothesis lifts most such scenes and the pads
see a dropped one (`docs/closed_loop.md`). Every switch counts in k. ``switch_after_drops`` = m does the
same after the m-th drop the lift check sees: the look after it takes the next hypothesis on the cloud seen
then instead of the adapter's correction (an object the drop turned over still gets the proposer's grasp
under ``propose_when_turned_over``).

With ``hold_release_time`` = T (and ``lift_check_hold``) the hold is also lost when a pad that pressed as
the hold began has read below ``hold_release_intensity`` for T seconds on end while others still press: a
tool turning about the pinch or a box sliding out lets go of one finger first (the pads the lift check
counts stay above one until the object is gone). The alarm is the lift check's (a drop: looked at again
and re-grasped as above).

With ``final_grasp: best`` the
loop does not lift the K-th correction when an earlier grasp was judged better: it re-grasps once more at
the commanded grasp of the highest y_i and lifts that (a correction that made the grasp worse in the
classifier's eyes is undone; ``last``, the paper's rule, lifts whatever the K-th correction gave). The judge and the
corrector are
small protocols (`Judge`, `Corrector`) so the baselines reuse this loop: the default wraps the learned
classifier (`ClassifierJudge`) and adapter (`AdapterCorrector`); a "resample on failure" baseline passes a
corrector that draws a fresh grasp, the "intuitive closed loop" one that moves the hand closer when a pad
feels nothing.

Timing. The refinement and the sequencer are two discrete systems with periodic unrestricted updates;
Drake evaluates every unrestricted update of one time from the same pre-update state. With equal periods:

    t0       sequencer: SETTLE -> PRE_LIFT               refinement: sees SETTLE, decision WAIT
    t0 + h   sequencer: in PRE_LIFT, reads WAIT, waits   refinement: sees PRE_LIFT (new entry): judges,
                                                                     decision := LIFT | REGRASP
    t0 + 2h  sequencer: reads the decision, leaves       refinement: sees the same entry: holds it
    t0 + 3h  sequencer: RELEASE (ignores the decision)   refinement: sees RELEASE: decision := WAIT

A pre-lift *entry* is identified by the sequencer's status (number of re-grasps and of "pre_lift" stages
in its timeline), not by guessing the update order, so the refinement judges exactly once per entry and a
decision is never applied twice, for any ratio of the two periods. The decision is a zero-order-held
state output (no direct feedthrough, so the sequencer <-> refinement loop is not algebraic).

Frame. All models work in frame C (`adadex_drake.systems.object_frame`). C and P_vt are computed from the
object cloud *at rest*, like the training records: with ``latch_cloud`` (default) the refinement keeps the
cloud it reads while the sequencer is IDLE (the same cloud the grasp proposer reads) and uses it at every
pre-lift; the decision's s_new is converted back to the world frame.
"""

# No `from __future__ import annotations` here: yaml_load_typed reads RefinementConfig's field types at
# run time and does not resolve string annotations.
import copy
import dataclasses
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from pydrake.common.value import AbstractValue

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import CORRECTION_DIM, STATE_DIM, HandState
from adadex_drake.systems.grasp_adapter_system import CORRECTION_TARGETS, as_corrector
from adadex_drake.systems.grasp_classifier_system import VisuoTactileInputs, as_judge
from adadex_drake.systems.grasp_sequencer import Decision, Mode, SequencerStatus
from adadex_drake.systems.object_frame import cloud_frame, state_from_C, state_to_C

__all__ = ["Corrector", "GraspRefinement", "HypothesisSource", "Judge", "RefinementConfig", "RefinementMemory",
           "prelift_entry"]


@runtime_checkable
class Judge(Protocol):
    """Predicts whether the grasp now will hold when lifted. All arguments in frame C."""

    def probability(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState) -> float:
        """P_vt (N, 13) float32, hand cloud (M, 4) float32, measured state -> P(success) in [0, 1]."""
        ...


@runtime_checkable
class HypothesisSource(Protocol):
    """The contact hypotheses of the deployed order on an object cloud, frame C."""

    def nth_hypothesis(self, xyz_C: np.ndarray, n: int) -> "HandState | None":
        """Cloud (N, 3) in C, n >= 0 -> the n-th reachable hypothesis's grasp (C), or None if there is none."""
        ...


@runtime_checkable
class Corrector(Protocol):
    """Proposes the next grasp target after a predicted failure. All arguments and the result in frame C."""

    def propose(self, p_vt_C: np.ndarray, hand_cloud_C: np.ndarray, state_C: HandState,
                target_C: HandState, *, iteration: int = 0) -> HandState:
        """P_vt (N, 13), hand cloud (M, 4), measured state, current target -> new target (HandState or (29,)).
        `iteration`: how many corrections this episode made before this one (0 for the first; the loop's
        count, kept in its context)."""
        ...


FINAL_GRASPS = ("last", "best")
LIFT_CHECK_REGRASPS = ("correct", "look_propose", "look_correct")


@dataclass
class RefinementConfig:
    """Closed-loop settings (paper supplementary: tau_succ = 0.5, K = 5)."""

    tau: float = 0.5  # lift when the predicted success probability exceeds this
    max_iterations: int = 5  # K: corrections at most; the (K+1)-th judgement lifts whatever it says
    period: float = 0.01  # s, update rate: the sequencer's 100 Hz, so a pre-lift waits 2 periods
    # "target": the adapter's Δs corrects the commanded grasp (what the models are trained on); "state":
    # it corrects the measured hand state.
    correction_target: str = "target"
    # "last" (paper): after K corrections lift the grasp at hand; "best": return to the commanded grasp
    # with the highest y_i first (one more re-grasp), when it is not the grasp at hand.
    final_grasp: str = "last"
    seed: int = 0  # seed of the adapter's sampling (each correction's noise is derived from it and its inputs)
    latch_cloud: bool = True  # keep the object cloud read while the sequencer is IDLE (the cloud at rest)
    # Watch the pads during the lift; re-grasp when fewer than `lift_check_min_pads` press with at least
    # `lift_check_min_intensity` (see the module docstring). Off: the paper's loop.
    lift_check: bool = False
    lift_check_min_pads: int = 1  # 1: the alarm is that no pad presses any more
    lift_check_min_intensity: float = 0.05  # 0.5 N at the default 10 N saturation
    # What the alarm re-grasps at: "correct", the corrector's proposal from the pre-lift touch on the cloud
    # latched at rest; "look_propose" / "look_correct": look again first (see the module docstring), then
    # the proposer's grasp on the new cloud / the correction placed in the new cloud's frame.
    lift_check_regrasp: str = "correct"
    # Watch the hold too (the object carried at the top for SequencerConfig.hold_time): objects that slide
    # out after the lift has stopped. Off: the lift only.
    lift_check_hold: bool = False
    # With "look_correct": when the cloud seen after the drop is lower than the cloud the touch was judged on
    # by more than `turned_over_height_change` (a fraction of that height) and by at least
    # `turned_over_min_height_change` (m: a flat tool tilting on its handle is not turned over), the drop turned
    # the object over, and a correction from the touch of the object as it stood means nothing: the re-grasp is the
    # proposer's grasp on the new cloud (PROPOSE). Off: the correction whatever the new cloud looks like.
    propose_when_turned_over: bool = False
    turned_over_height_change: float = 0.25
    turned_over_min_height_change: float = 0.02
    # After this many predicted failures (y <= tau) in an episode, look again and re-grasp at the next contact
    # hypothesis on the cloud seen then; every later grasp is lifted for the pads to judge, and a drop takes
    # the hypothesis after it (see the module docstring). 0: off (the classifier and the corrector to the end).
    switch_after_rejections: int = 0
    # After this many drops the lift check saw, the look after the drop takes the next contact hypothesis on
    # the new cloud (and switches, as above) instead of the correction. 0: off.
    switch_after_drops: int = 0
    # With lift_check_hold: the hold is also lost when a pad that pressed (>= lift_check_min_intensity) as
    # the hold began reads below `hold_release_intensity` for `hold_release_time` (s) on end: the object
    # turning or sliding out of the grasp while other pads still carry it. 0: off (the alarm is only that
    # fewer than lift_check_min_pads press).
    hold_release_time: float = 0.0
    hold_release_intensity: float = 0.02

    def __post_init__(self):
        self.validate()

    @property
    def switches(self) -> bool:
        """Whether the loop can switch to the next contact hypothesis (it then needs a `HypothesisSource`)."""
        return bool(self.switch_after_rejections or self.switch_after_drops)

    def validate(self) -> None:
        """Raises ValueError naming a bad field (yaml_load_typed bypasses __post_init__: call this)."""
        if not 0.0 <= self.tau <= 1.0:
            raise ValueError(f"RefinementConfig.tau must lie in [0, 1], got {self.tau}")
        if self.max_iterations < 0:
            raise ValueError(f"RefinementConfig.max_iterations must be >= 0, got {self.max_iterations}")
        if not self.period > 0:
            raise ValueError(f"RefinementConfig.period must be > 0, got {self.period}")
        if self.final_grasp not in FINAL_GRASPS:
            raise ValueError(f"RefinementConfig.final_grasp must be one of {FINAL_GRASPS}, got {self.final_grasp!r}")
        if self.lift_check_min_pads < 1:
            raise ValueError(f"RefinementConfig.lift_check_min_pads must be >= 1, got {self.lift_check_min_pads}")
        if not 0.0 < self.lift_check_min_intensity <= 1.0:
            raise ValueError(f"RefinementConfig.lift_check_min_intensity must lie in (0, 1], got "
                             f"{self.lift_check_min_intensity}")
        if self.lift_check_regrasp not in LIFT_CHECK_REGRASPS:
            raise ValueError(f"RefinementConfig.lift_check_regrasp must be one of {LIFT_CHECK_REGRASPS}, got "
                             f"{self.lift_check_regrasp!r}")
        if not self.turned_over_min_height_change >= 0.0:
            raise ValueError(f"RefinementConfig.turned_over_min_height_change must be >= 0, got "
                             f"{self.turned_over_min_height_change}")
        if not 0.0 < self.turned_over_height_change < 1.0:
            raise ValueError(f"RefinementConfig.turned_over_height_change must lie in (0, 1), got "
                             f"{self.turned_over_height_change}")
        if self.switch_after_rejections < 0:
            raise ValueError(f"RefinementConfig.switch_after_rejections must be >= 0, got "
                             f"{self.switch_after_rejections}")
        if self.switch_after_drops < 0:
            raise ValueError(f"RefinementConfig.switch_after_drops must be >= 0, got {self.switch_after_drops}")
        if self.switches and (self.lift_check_regrasp == "correct" or not self.lift_check):
            raise ValueError("RefinementConfig: switching hypotheses (switch_after_rejections, switch_after_drops) "
                             "needs a look again: set lift_check and lift_check_regrasp 'look_correct' or "
                             "'look_propose'")
        if not self.hold_release_time >= 0.0:
            raise ValueError(f"RefinementConfig.hold_release_time must be >= 0 s, got {self.hold_release_time}")
        if self.hold_release_time > 0.0:
            if not (self.lift_check and self.lift_check_hold):
                raise ValueError("RefinementConfig.hold_release_time watches the hold: set lift_check and "
                                 "lift_check_hold")
            if not 0.0 < self.hold_release_intensity < self.lift_check_min_intensity:
                raise ValueError(f"RefinementConfig.hold_release_intensity must lie in (0, lift_check_min_intensity "
                                 f"= {self.lift_check_min_intensity}), got {self.hold_release_intensity}")
        if self.correction_target not in CORRECTION_TARGETS:
            raise ValueError(f"RefinementConfig.correction_target must be one of {CORRECTION_TARGETS}, "
                             f"got {self.correction_target!r}")


@dataclass
class RefinementMemory:
    """The refinement's abstract state."""

    judged_entry: tuple | None = None  # the pre-lift entry last judged (see `prelift_entry`)
    checked_entry: tuple | None = None  # (mode, entry): the lift or hold in which the pads last lost the object
    observed_entry: tuple | None = None  # the REOBSERVE stay last decided on
    prelift: "_Shared | None" = None  # the last judged pre-lift observation (VisuoTactileObservation)
    iteration: int = 0  # k: re-grasps decided so far (corrections, and proposals after a look)
    probabilities: list = field(default_factory=list)  # y_0, y_1, ...
    corrections: list = field(default_factory=list)  # (28,) Δs of the commanded grasp, in C, per re-grasp
    log: list = field(default_factory=list)  # one dict per judgement
    grasps_W: list = field(default_factory=list)  # (29,) commanded grasp (world) of each judged grasp
    returned: bool = False  # the final re-grasp back to the best-judged grasp was commanded
    cloud: tuple | None = None  # latched (xyz_W (N, 3), rgb (N, 3))
    rejections: int = 0  # judgements with y <= tau so far
    drops: int = 0  # lift-check alarms so far
    switching: bool = False  # switch_after_rejections reached: hypotheses judged by the pads from now on
    hypothesis: int = 0  # the contact hypothesis of the grasp at hand, once switching (0: the first grasp)
    errors: list = field(default_factory=list)  # one dict per failed step: component, iteration, time, error
    # hold_release_time: ((mode, entry) of the hold, (6,) pads pressing as it began, (6,) s since when each of
    # them reads released, nan while it presses); tuples, shared by the clones
    hold_pads: tuple | None = None

    def __deepcopy__(self, memo):
        # Drake clones the abstract state at every update (100 Hz). An entry, once appended, is never changed
        # (each update appends new ones to its own copy), so new lists that share the entries are a deep copy.
        return dataclasses.replace(self, probabilities=list(self.probabilities), corrections=list(self.corrections),
                                   log=list(self.log), grasps_W=list(self.grasps_W), errors=list(self.errors))


def height_change(xyz_before: np.ndarray, xyz_after: np.ndarray) -> tuple[float, float]:
    """How a cloud's vertical extent (max z - min z, W) changed: (after / before - 1, after - before in m). A
    bottle that fell on its side: about (-0.6, -0.1 m); an object that slid or turned about the vertical: 0."""
    h0 = float(np.ptp(np.asarray(xyz_before)[:, 2]))
    h1 = float(np.ptp(np.asarray(xyz_after)[:, 2]))
    return h1 / max(h0, 1e-6) - 1.0, h1 - h0


class _SharedCloud(tuple):
    """(xyz_W (N, 3), rgb (N, 3)) latched at rest, read-only: the memory's clones (Drake deep-copies the
    abstract state at every update, 100 times a second) share it instead of copying 1024 x 6 floats."""

    def __new__(cls, cloud):
        arrays = tuple(np.array(a) for a in cloud)
        for a in arrays:
            a.setflags(write=False)
        return super().__new__(cls, arrays)

    def __deepcopy__(self, memo):
        return self


class _Shared:
    """A read-only value the memory's clones share (never changed once stored)."""

    def __init__(self, value):
        self.value = value

    def __deepcopy__(self, memo):
        return self


def prelift_entry(status: SequencerStatus, mode: Mode = Mode.PRE_LIFT) -> tuple:
    """Identifies one stay of the sequencer in PRE_LIFT (or in `mode`, e.g. LIFT): (re-grasps so far, stages
    of that mode in the timeline)."""
    entries = sum(1 for name, *_ in status.timeline if name == mode.name.lower())
    return (int(status.regrasps), entries)


def _decision_vector(code: Decision, s_new_W: np.ndarray | None = None) -> np.ndarray:
    d = np.full(1 + STATE_DIM, np.nan)
    d[0] = float(code)
    if s_new_W is not None:
        d[1:] = s_new_W
    return d


def _error_entry(component: str, iteration: int, time: float, error: str) -> dict:
    """One record of `refinement.errors`: which part failed ("judge", "corrector", "cloud"), at which
    iteration k and simulated time (s), and the error text."""
    return {"component": component, "iteration": int(iteration), "time": float(time), "error": error}


def _lifting(memory: RefinementMemory, entry: dict, code: Decision, action: str = "lift"):
    """The loop's fallback for one log `entry`: a function (reason, component="", error=None) that marks the
    entry's `action` (a lift), records a failed part's error in ``memory.errors`` and returns the decision
    `code`."""

    def lift(reason: str, component: str = "", error: Exception | None = None) -> np.ndarray:
        entry.update(action=action, reason=reason)
        if error is not None:
            entry["error"] = f"{component}: {type(error).__name__}: {error}"
            memory.errors.append(_error_entry(component, entry["iteration"], entry["time"],
                                              f"{type(error).__name__}: {error}"))
        return _decision_vector(code)

    return lift


def _as_state(s) -> HandState:
    return s if isinstance(s, HandState) else HandState.from_vector(np.asarray(s, dtype=np.float64))


class GraspRefinement(VisuoTactileInputs):
    """Judges each pre-lift grasp and lifts or re-grasps, K times at most.

    .. pydrake_system::

        name: GraspRefinement
        input_ports:
        - object.point_cloud
        - tactile.in_contact
        - tactile.intensity
        - tactile.contact_points_W
        - hand.point_cloud
        - hand.state_estimated
        - sequencer.mode
        - sequencer.status
        output_ports:
        - decision
        - refinement.iteration
        - refinement.probabilities
        - refinement.corrections
        - refinement.log
        - refinement.errors

    Input ports:
      sequencer.mode: (1) the sequencer's Mode as a float.
      sequencer.status: AbstractValue SequencerStatus (its ``target``: the grasp being executed, world;
        ``regrasps`` and ``timeline`` identify each pre-lift entry).
      object.point_cloud, tactile.in_contact, tactile.intensity, tactile.contact_points_W, hand.point_cloud,
        hand.state_estimated: the visuo-tactile observation, world frame (`VisuoTactileInputs`).
    Output ports (zero-order held, updated every ``config.period``):
      decision: (30) [code, s_new (29, world)] for the sequencer's ``decision`` input: code 0 wait, 1 lift,
        2 re-grasp at s_new (NaN unless re-grasping), 3 look again (abort a lift the pads found losing the
        object, ``lift_check`` with a look), 4 propose (in REOBSERVE: the proposer's grasp on the cloud seen
        now). WAIT whenever the sequencer is not in PRE_LIFT or REOBSERVE, but for an abort during a lift
        (or a hold, ``lift_check_hold``).
      refinement.iteration: (1) k, re-grasps decided so far (0 .. K): corrections, and proposals after a look.
      refinement.probabilities: AbstractValue list of y_k (floats), one per judgement.
      refinement.corrections: AbstractValue list of (28,) Δs per re-grasp: the change of the commanded
        grasp in C (``target_C.correction_to(new_target_C)``; what the adapter sampled, up to clamping).
      refinement.log: AbstractValue list of dicts, one per judgement: time, iteration k, y, action ("lift" |
        "regrasp" | "return": back to the best-judged grasp, ``final_grasp: best``), reason, and new_target_W /
        correction (re-grasps) or error (a failed judgement or correction, which lifts: the loop falls back
        to the open-loop grasp rather than stopping). A lift check that found the pads losing the object
        (``lift_check``) logs an entry with check "lift", stage ("lift", or "hold" with ``lift_check_hold``),
        y NaN and pads_pressing (action "regrasp", or "look_again"); the decision after a look logs check
        "look" (action "regrasp" or "propose").
      refinement.errors: AbstractValue list of dicts, one per failure of a part of the loop: component
        ("judge", "corrector", "hypotheses" (the switch's source), or "cloud" when no cloud could be latched
        at rest or after a drop), iteration
        k, time (s), error text. The episode copies them into the trial record: an error is never only a "lift".
    """

    def __init__(self, classifier, adapter, config: RefinementConfig | None = None, *,
                 mapping_radius: float = TactileConfig().mapping_radius, hypotheses: HypothesisSource | None = None):
        """
        Args:
          classifier: a `Judge`, or a `GraspClassifier` (wrapped in `ClassifierJudge`).
          adapter: a `Corrector`, or a `GraspAdapter` (wrapped in `AdapterCorrector` with the config's seed and
            correction_target).
          config: thresholds and rate (default `RefinementConfig()`), validated here.
          mapping_radius: m, P_vt's mapping radius: the scenario's ``tactile.mapping_radius`` (the data's).
          hypotheses: a `HypothesisSource` (e.g. `planning.next_hypothesis.NextHypothesisCorrector` with the
            proposer's `MapGraspConfig`); needed by ``switch_after_rejections`` and ``switch_after_drops``.
        """
        super().__init__(mapping_radius)
        self.config = config or RefinementConfig()
        self.config.validate()
        if self.config.switches and not isinstance(hypotheses, HypothesisSource):
            raise ValueError("GraspRefinement: switching hypotheses needs a HypothesisSource (hypotheses=), got "
                             f"{type(hypotheses).__name__}")
        self.hypotheses = hypotheses
        self._pad_names = tuple(shadow_hand_spec().pad_names())  # the intensity input's order
        self.judge = as_judge(classifier)
        self.corrector = as_corrector(adapter, seed=self.config.seed,
                                      correction_target=self.config.correction_target)
        self._mode = self.DeclareVectorInputPort("sequencer.mode", 1)
        self._status = self.DeclareAbstractInputPort("sequencer.status", AbstractValue.Make(SequencerStatus()))
        self._decision_index = self.DeclareDiscreteState(_decision_vector(Decision.WAIT))
        self._iteration_index = self.DeclareDiscreteState(np.zeros(1))
        self._memory_index = self.DeclareAbstractState(AbstractValue.Make(RefinementMemory()))
        self._decision_out = self.DeclareStateOutputPort("decision", self._decision_index)
        self._iteration_out = self.DeclareStateOutputPort("refinement.iteration", self._iteration_index)
        memory_only = {self.abstract_state_ticket(self._memory_index)}
        self._probabilities_out = self.DeclareAbstractOutputPort(
            "refinement.probabilities", lambda: AbstractValue.Make([]),
            lambda context, out: out.set_value(list(self._memory(context).probabilities)), memory_only)
        self._corrections_out = self.DeclareAbstractOutputPort(
            "refinement.corrections", lambda: AbstractValue.Make([]),
            lambda context, out: out.set_value([c.copy() for c in self._memory(context).corrections]),
            memory_only)
        self._log_out = self.DeclareAbstractOutputPort(
            "refinement.log", lambda: AbstractValue.Make([]),
            lambda context, out: out.set_value(copy.deepcopy(self._memory(context).log)), memory_only)
        self._errors_out = self.DeclareAbstractOutputPort(
            "refinement.errors", lambda: AbstractValue.Make([]),
            lambda context, out: out.set_value(copy.deepcopy(self._memory(context).errors)), memory_only)
        self.DeclarePeriodicUnrestrictedUpdateEvent(self.config.period, 0.0, self._update)

    # ---- port getters -------------------------------------------------------------------------------
    def get_mode_input_port(self):
        return self._mode

    def get_status_input_port(self):
        return self._status

    def get_decision_output_port(self):
        return self._decision_out

    def get_iteration_output_port(self):
        return self._iteration_out

    def get_probabilities_output_port(self):
        return self._probabilities_out

    def get_corrections_output_port(self):
        return self._corrections_out

    def get_log_output_port(self):
        return self._log_out

    def get_errors_output_port(self):
        return self._errors_out

    # ---- update -------------------------------------------------------------------------------------
    def _memory(self, context) -> RefinementMemory:
        return context.get_abstract_state(self._memory_index).get_value()

    def _update(self, context, state):
        memory: RefinementMemory = copy.deepcopy(self._memory(context))
        decision = context.get_discrete_state(self._decision_index).get_value().copy()
        mode = Mode(int(round(self._mode.Eval(context)[0])))
        if self.config.latch_cloud and memory.cloud is None and mode == Mode.IDLE:
            try:
                memory.cloud = _SharedCloud(self.read_object_cloud(context))
            except ValueError as e:  # tried again at the pre-lift moment, with the cloud then
                if not any(err["component"] == "cloud" for err in memory.errors):
                    memory.errors.append(_error_entry("cloud", memory.iteration, context.get_time(),
                                                      f"no object cloud to latch at rest: {e}"))
        watched = (Mode.LIFT, Mode.HOLD) if self.config.lift_check_hold else (Mode.LIFT,)
        if mode in (Mode.PRE_LIFT, Mode.REOBSERVE) or (mode in watched and self.config.lift_check):
            if not self._status.HasValue(context):
                raise RuntimeError("GraspRefinement: input port sequencer.status is not connected")
            status = self._status.Eval(context)
            entry = prelift_entry(status, mode)
            if mode == Mode.PRE_LIFT and entry != memory.judged_entry:
                memory.judged_entry = entry
                decision = self._judge(context, status, memory)
            elif mode in watched and (mode, entry) != memory.checked_entry:
                decision = self._watch_lift(context, status, memory, (mode, entry))
            elif mode == Mode.REOBSERVE and entry != memory.observed_entry:
                memory.observed_entry = entry
                decision = self._after_look(context, status, memory)
            # else: the decision of this entry is held until the sequencer has read it
        else:
            decision = _decision_vector(Decision.WAIT)
        state.get_mutable_discrete_state(self._decision_index).SetFromVector(decision)
        state.get_mutable_discrete_state(self._iteration_index).SetFromVector([float(memory.iteration)])
        state.get_mutable_abstract_state(self._memory_index).set_value(memory)

    def _judge(self, context, status: SequencerStatus, memory: RefinementMemory) -> np.ndarray:
        """One closed-loop step at a new pre-lift entry: logs it, updates ``memory``, returns the decision."""
        cfg = self.config
        k = memory.iteration
        entry = {"time": float(context.get_time()), "iteration": k, "y": float("nan")}
        memory.log.append(entry)

        lift = _lifting(memory, entry, Decision.LIFT)
        try:
            cloud = memory.cloud if memory.cloud is not None else self.read_object_cloud(context)
            obs = self.observation(context, cloud)
            y = float(self.judge.probability(obs.p_vt, obs.hand_cloud, obs.state))
            if not 0.0 <= y <= 1.0:
                raise ValueError(f"the judge returned {y}, not a probability")
        except Exception as e:  # any fault of the judge: recorded in refinement.errors, and the grasp lifted
            return lift("cannot judge the grasp: lifting it as it is", "judge", e)
        entry["y"] = y
        memory.probabilities.append(y)
        memory.prelift = _Shared(obs)
        if memory.returned:
            return lift(f"back at the best-judged grasp (predicted success now {y:.3f})")
        commanded_W = status.target if status.target is not None else state_from_C(obs.state, obs.p_WC)
        memory.grasps_W.append(commanded_W.to_vector())
        if memory.switching:
            return lift(f"contact hypothesis {memory.hypothesis}: lifted for the pads to judge (predicted success "
                        f"{y:.3f})")
        if y > cfg.tau:
            return lift(f"predicted success {y:.3f} > tau {cfg.tau}")
        memory.rejections += 1
        if k >= cfg.max_iterations:
            best = int(np.argmax(memory.probabilities))
            if cfg.final_grasp == "best" and memory.probabilities[best] > y:
                memory.returned = True
                entry.update(action="return", reason=f"predicted success {y:.3f} <= tau {cfg.tau} after K = "
                             f"{cfg.max_iterations} corrections: back to grasp {best} "
                             f"(y {memory.probabilities[best]:.3f})", new_target_W=memory.grasps_W[best].copy())
                return _decision_vector(Decision.REGRASP, memory.grasps_W[best])
            return lift(f"predicted success {y:.3f} <= tau {cfg.tau} after K = {cfg.max_iterations} corrections")
        if cfg.switch_after_rejections and memory.rejections >= cfg.switch_after_rejections:
            switched = self._switch(memory, entry, cloud[0], f"predicted success {y:.3f} <= tau {cfg.tau}, "
                                    f"rejection {memory.rejections}: contact hypothesis {memory.hypothesis + 1}")
            if switched is not None:
                return switched  # else (no further hypothesis, or its source failed) the correction
        return self._correct(memory, entry, obs, commanded_W, f"predicted success {y:.3f} <= tau {cfg.tau}", lift)

    def _correct(self, memory: RefinementMemory, entry: dict, obs, commanded_W: HandState, reason: str,
                 lift, p_WC_new: np.ndarray | None = None) -> np.ndarray:
        """The corrector's next grasp from `obs` (frame C) and the commanded grasp: a REGRASP decision (or
        `lift` on the corrector's error), recorded in ``memory`` and ``entry``. With `p_WC_new` (m, world:
        the centroid of a cloud seen after a drop) the new grasp is placed in that frame C instead of obs's."""
        k = memory.iteration
        try:
            target_C = state_to_C(commanded_W, obs.p_WC)
            new_C = _as_state(self.corrector.propose(obs.p_vt, obs.hand_cloud, obs.state, target_C, iteration=k))
            new_W = state_from_C(new_C, obs.p_WC if p_WC_new is None else p_WC_new).to_vector()
            delta = target_C.correction_to(new_C)
        except Exception as e:  # likewise for the corrector
            return lift("cannot correct the grasp: lifting it as it is", "corrector", e)
        assert delta.shape == (CORRECTION_DIM,)
        memory.corrections.append(delta)
        memory.iteration = k + 1
        entry.update(action="regrasp", reason=reason, new_target_W=new_W, correction=delta)
        return _decision_vector(Decision.REGRASP, new_W)

    def _watch_lift(self, context, status: SequencerStatus, memory: RefinementMemory, lift_entry: tuple) -> np.ndarray:
        """During a lift, or a hold with ``lift_check_hold`` (`lift_entry`: (mode, entry)): WAIT while enough
        pads press (or no correction is left), else a re-grasp (a correction from the pre-lift observation)
        or LOOK_AGAIN, once per lift or hold."""
        cfg = self.config
        k = memory.iteration
        intensity = np.asarray(self.get_intensity_input_port().Eval(context), dtype=float)
        pressing = int(np.sum(intensity >= cfg.lift_check_min_intensity))
        released = self._released_pads(memory, lift_entry, intensity, float(context.get_time()))
        if (pressing >= cfg.lift_check_min_pads and not released) or k >= cfg.max_iterations:
            return _decision_vector(Decision.WAIT)
        memory.checked_entry = lift_entry
        stage = lift_entry[0].name.lower()
        entry = {"time": float(context.get_time()), "iteration": k, "y": float("nan"), "check": "lift",
                 "stage": stage, "pads_pressing": pressing}
        memory.log.append(entry)

        keep_lifting = _lifting(memory, entry, Decision.WAIT)  # WAIT: the sequencer's lift goes on
        if pressing >= cfg.lift_check_min_pads:
            names = [self._pad_names[i] for i in released]
            entry["released"] = names
            what = (f"hold check: pad(s) {', '.join(names)} pressed as the hold began and read < "
                    f"{cfg.hold_release_intensity:g} for {cfg.hold_release_time:g} s")
        else:
            what = (f"lift check: {pressing} pad(s) press >= {cfg.lift_check_min_intensity:g} during the {stage} "
                    f"(need {cfg.lift_check_min_pads})")
        if memory.prelift is None or status.target is None:
            return keep_lifting(f"{what}, but no pre-lift observation to correct from")
        memory.drops += 1
        if cfg.lift_check_regrasp != "correct":
            entry.update(action="look_again", reason=f"{what}: set it down and look again")
            return _decision_vector(Decision.LOOK_AGAIN)
        return self._correct(memory, entry, memory.prelift.value, status.target, what, keep_lifting)

    def _released_pads(self, memory: RefinementMemory, lift_entry: tuple, intensity: np.ndarray, t: float) -> list:
        """With ``hold_release_time`` during a hold: the pads (indices) that pressed as the hold began and have
        read below ``hold_release_intensity`` for ``hold_release_time`` s (t, s); updates ``memory.hold_pads``."""
        cfg = self.config
        if cfg.hold_release_time <= 0.0 or lift_entry[0] != Mode.HOLD:
            return []
        if memory.hold_pads is None or memory.hold_pads[0] != lift_entry:  # the hold's first watched update
            memory.hold_pads = (lift_entry, tuple(bool(x) for x in intensity >= cfg.lift_check_min_intensity),
                                (float("nan"),) * len(intensity))
            return []
        _, pressed, since = memory.hold_pads
        since = tuple((s if np.isfinite(s) else t) if p and x < cfg.hold_release_intensity else float("nan")
                      for p, x, s in zip(pressed, intensity, since))
        memory.hold_pads = (lift_entry, pressed, since)
        return [i for i, s in enumerate(since) if np.isfinite(s) and t - s >= cfg.hold_release_time - 1e-9]

    def _after_look(self, context, status: SequencerStatus, memory: RefinementMemory) -> np.ndarray:
        """In REOBSERVE (after LOOK_AGAIN): latches the cloud seen now and decides the re-grasp (PROPOSE, or
        REGRASP at the correction from the pre-lift touch placed in the new cloud's frame C)."""
        k = memory.iteration
        entry = {"time": float(context.get_time()), "iteration": k, "y": float("nan"), "check": "look"}
        memory.log.append(entry)
        before = memory.cloud
        try:
            memory.cloud = _SharedCloud(self.read_object_cloud(context))
        except ValueError as e:  # the sequencer's planning on that cloud fails too, and records why
            memory.errors.append(_error_entry("cloud", k, entry["time"], f"no object cloud after the drop: {e}"))
            memory.iteration = k + 1
            entry.update(action="propose", reason="no cloud after the drop")
            return _decision_vector(Decision.PROPOSE)
        fallback = _lifting(memory, entry, Decision.PROPOSE, action="propose")
        cfg = self.config
        if memory.switching:
            switched = self._switch(memory, entry, memory.cloud[0],
                                    f"looked again: contact hypothesis {memory.hypothesis + 1} on the new cloud")
            if switched is not None:
                return switched
            memory.iteration = k + 1
            return fallback(f"no contact hypothesis {memory.hypothesis + 1} on the new cloud: the proposer's grasp")
        if cfg.lift_check_regrasp == "look_propose":
            memory.iteration = k + 1
            return fallback("looked again after the drop: the proposer's grasp on the new cloud")
        if cfg.propose_when_turned_over and before is not None:
            change, metres = height_change(before[0], memory.cloud[0])
            entry["height_change"] = change
            if change < -cfg.turned_over_height_change and metres <= -cfg.turned_over_min_height_change:
                memory.iteration = k + 1
                return fallback(f"looked again after the drop: the cloud's height changed by {change:+.0%} "
                                f"({100 * metres:+.1f} cm), the object turned over: the proposer's grasp on the "
                                "new cloud")
        if cfg.switch_after_drops and memory.drops >= cfg.switch_after_drops:
            switched = self._switch(memory, entry, memory.cloud[0],
                                    f"looked again after drop {memory.drops}: contact hypothesis "
                                    f"{memory.hypothesis + 1} on the new cloud")
            if switched is not None:
                return switched  # else (no further hypothesis, or its source failed) the correction
        # status.target is still the grasp whose lift was dropped: the look's queue plans no new grasp.
        decision = self._correct(memory, entry, memory.prelift.value, status.target,
                                 "looked again after the drop: the correction in the new cloud's frame", fallback,
                                 p_WC_new=cloud_frame(memory.cloud[0]))
        memory.iteration = k + 1  # also when the corrector failed and the proposer's grasp is taken
        return decision

    def _switch(self, memory: RefinementMemory, entry: dict, xyz_W: np.ndarray, reason: str) -> np.ndarray | None:
        """REGRASP at the next contact hypothesis on the object cloud `xyz_W` (N, 3), in its frame C, and from
        now on switching (counts in k); None when there is none, or the source failed (recorded in
        ``memory.errors``, component "hypotheses")."""
        n = memory.hypothesis + 1
        xyz_W = np.asarray(xyz_W, dtype=float)
        try:
            p_WC = cloud_frame(xyz_W)
            grasp_C = self.hypotheses.nth_hypothesis(xyz_W - p_WC, n)
        except Exception as e:  # recorded; the caller falls back
            memory.errors.append(_error_entry("hypotheses", memory.iteration, entry["time"],
                                              f"{type(e).__name__}: {e}"))
            entry["error"] = f"hypotheses: {type(e).__name__}: {e}"
            return None
        if grasp_C is None:
            entry["no_hypothesis"] = n
            return None
        memory.switching, memory.hypothesis = True, n
        memory.iteration += 1
        new_W = state_from_C(_as_state(grasp_C), p_WC).to_vector()
        entry.update(action="regrasp", reason=reason, new_target_W=new_W, hypothesis=n)
        return _decision_vector(Decision.REGRASP, new_W)
