"""The learned-model systems and the closed-loop refinement, tested in small diagrams.

- Frame C helpers (`systems/object_frame.py`).
- ContactMapGenerator, GraspPoseGeneratorSystem, GraspClassifierSystem, GraspAdapterSystem with tiny,
  randomly initialised models (ports, shapes, frames, caching, bad inputs -> NaN + an error port).
- GraspRefinement against a scripted sequencer (a LeafSystem with the GraspSequencer's decision contract)
  with deterministic judges / correctors, and once against the real GraspSequencer (kinematic: the
  measured state is the commanded one, no physics).
"""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass, field

import numpy as np
import pytest
import torch
from pydrake.common.value import AbstractValue
from pydrake.common.yaml import yaml_load_typed
from pydrake.perception import PointCloud
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource, LogVectorOutput

from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.models.adapter import GraspAdapter
from adadex_drake.models.classifier import GraspClassifier
from adadex_drake.models.contact_map import ContactMapModel
from adadex_drake.models.pose_generator import GraspPoseGenerator
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer
from adadex_drake.systems.contact_map_generator import ContactMapGenerator
from adadex_drake.systems.grasp_adapter_system import AdapterCorrector, GraspAdapterSystem
from adadex_drake.systems.grasp_classifier_system import GraspClassifierSystem
from adadex_drake.systems.grasp_pose_generator import GraspPoseGeneratorSystem, LearnedGraspProposer
from adadex_drake.systems.grasp_refinement import Corrector, GraspRefinement, Judge, RefinementConfig, prelift_entry
from adadex_drake.systems.grasp_sequencer import Decision, GraspSequencer, Mode, SequencerStatus
from adadex_drake.systems.heuristic_proposer_system import HeuristicGraspProposerSystem
from adadex_drake.systems.object_frame import (
    cloud_frame,
    contact_points_to_C,
    hand_cloud_to_C,
    state_from_C,
    state_to_C,
    visuo_tactile_in_C,
)
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy
from adadex_drake.systems.tactile_mapper import map_tactile

torch.set_num_threads(1)

N, M = 128, 64
SA = ((32, 0.03, 8, (16, 16)), (8, 0.08, 8, (32, 32)))
HAND_SA = ((16, 0.05, 8, (16, 16)), (8, 0.1, 8, (32, 32)))
GLOBAL = (32, 64)
SPEC = shadow_hand_spec()
RADIUS = 0.012
P_OBJECT_W = np.array([0.05, -0.03, 0.05])  # box centre, 6 x 6 x 10 cm standing on a table at z = 0


def tiny_contact_map():
    torch.manual_seed(0)
    return ContactMapModel(num_points=N, sa=SA, global_widths=GLOBAL, fp_widths=((32,), (32,), (32,)),
                           head_widths=(32,))


def tiny_pose_generator(**kw):
    torch.manual_seed(1)
    return GraspPoseGenerator(num_points=N, sa=SA, global_widths=GLOBAL, head_widths=(64, 64), **kw)


def tiny_classifier():
    torch.manual_seed(2)
    return GraspClassifier(num_points=N, hand_points=M, obj_sa=SA, hand_sa=HAND_SA, global_widths=GLOBAL,
                           d_model=32, heads=2, state_widths=(32,), head_widths=(64,))


def tiny_adapter():
    torch.manual_seed(3)
    return GraspAdapter(num_points=N, sa=SA, global_widths=GLOBAL, state_widths=(32,), cond_dim=64, hidden=64,
                        num_blocks=2, time_dim=16, num_inference_steps=3)


def box_cloud(n: int = N, seed: int = 0, centre=P_OBJECT_W, size=(0.06, 0.06, 0.10)):
    """(xyz_W (n, 3), rgb (n, 3)) on the surface of a box (its bottom face lies on the table)."""
    rng = np.random.default_rng(seed)
    size = np.asarray(size)
    pts = rng.uniform(-0.5, 0.5, (n, 3)) * size
    axis = rng.choice(3, n, p=[0.4, 0.4, 0.2])
    pts[np.arange(n), axis] = np.where(axis == 2, 0.5, rng.choice([-0.5, 0.5], n)) * size[axis]
    rgb = np.round(rng.uniform(0.2, 0.8, (n, 3)) * 255) / 255  # exactly representable as uint8
    xyz = pts + np.asarray(centre)
    return point_cloud_to_numpy(numpy_to_point_cloud(xyz, rgb))  # float32 round trip, as the station's


def touch(xyz_W):
    """Tactile vectors with FF and TH touching two cloud points; the other pads' points are junk."""
    in_contact = np.array([1, 0, 0, 0, 1, 0], dtype=float)
    intensity = np.array([0.3, 0, 0, 0, 0.6, 0])
    points = np.full((6, 3), 7.0)  # inactive pads: must be ignored
    points[0], points[4] = xyz_W[3] + 0.002, xyz_W[10] - 0.001
    return in_contact, intensity, points.reshape(-1)


def hand_cloud(seed: int = 0):
    rng = np.random.default_rng(seed)
    return np.c_[P_OBJECT_W + rng.normal(scale=0.05, size=(M, 3)), rng.integers(1, 7, M)].astype(np.float32)


def measured_state():
    return HandState(P_OBJECT_W + [0.0, 0.0, 0.12], [0.5, 0.5, -0.5, 0.5], np.full(22, 0.3)).clamped()


def assert_valid_state(s: np.ndarray):
    assert s.shape == (STATE_DIM,) and np.all(np.isfinite(s))
    assert abs(np.linalg.norm(s[3:7]) - 1.0) < 1e-9
    assert np.all(s[7:] >= SPEC.lower_limits() - 1e-12) and np.all(s[7:] <= SPEC.upper_limits() + 1e-12)


def fix_visuo_tactile(system, context, xyz, rgb, *, state=None, hand=None):
    in_contact, intensity, points = touch(xyz)
    system.get_point_cloud_input_port().FixValue(context, numpy_to_point_cloud(xyz, rgb))
    system.get_in_contact_input_port().FixValue(context, in_contact)
    system.get_intensity_input_port().FixValue(context, intensity)
    system.get_contact_points_input_port().FixValue(context, points)
    system.get_hand_point_cloud_input_port().FixValue(context, AbstractValue.Make(
        hand_cloud() if hand is None else hand))
    system.get_measured_state_input_port().FixValue(context, (state or measured_state()).to_vector())


# ---- frame C --------------------------------------------------------------------------------------------
def test_frame_c_is_the_cloud_centroid_with_world_axes():
    xyz, _ = box_cloud()
    p_WC = cloud_frame(xyz)
    np.testing.assert_allclose(p_WC, xyz.mean(axis=0))
    s = measured_state()
    s_C = state_to_C(s, p_WC)
    np.testing.assert_allclose(s_C.p, s.p - p_WC, atol=1e-12)
    np.testing.assert_allclose(s_C.q, s.q, atol=1e-12)
    np.testing.assert_allclose(state_from_C(s_C.to_vector(), p_WC).to_vector(), s.to_vector(), atol=1e-12)
    in_contact, _, points = touch(xyz)
    pts_C = contact_points_to_C(points, in_contact, p_WC)
    assert np.all(np.isnan(pts_C[[1, 2, 3, 5]])) and np.allclose(pts_C[0], points[:3] - p_WC)
    h = hand_cloud()
    np.testing.assert_allclose(hand_cloud_to_C(h, p_WC)[:, :3], h[:, :3] - p_WC, atol=1e-6)
    with pytest.raises(ValueError, match="non-empty"):
        cloud_frame(np.zeros((0, 3)))


# ---- contact map and pose generator ---------------------------------------------------------------------
def test_contact_map_generator_runs_the_model_in_frame_c_and_caches():
    model = tiny_contact_map()
    passes, predict = [], model.predict
    model.predict = lambda *a: (passes.append(1), predict(*a))[1]  # the count lives in the test, not the System
    cmap = ContactMapGenerator(model)
    ctx = cmap.CreateDefaultContext()
    xyz, rgb = box_cloud()
    cmap.get_point_cloud_input_port().FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    labels = cmap.GetOutputPort("contact_map.labels").Eval(ctx)
    probs = cmap.GetOutputPort("contact_map.probabilities").Eval(ctx)
    assert labels.shape == (N,) and labels.dtype == np.int64 and labels.min() >= 0 and labels.max() <= 6
    assert probs.shape == (N, 7)
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(labels, probs.argmax(axis=1))
    with torch.no_grad():
        p_obj = torch.as_tensor(np.c_[xyz - xyz.mean(axis=0), rgb], dtype=torch.float32)[None]
        _, expected = model.predict(p_obj)
    np.testing.assert_allclose(probs, expected[0].numpy(), atol=1e-6)
    passes.clear()  # (the reference pass above)
    cmap.GetOutputPort("contact_map.labels").Eval(ctx)
    cmap.GetOutputPort("contact_map.probabilities").Eval(ctx)
    assert passes == []  # the cached prediction: no forward pass for the same cloud
    other = cmap.CreateDefaultContext()  # another context has its own cache
    cmap.get_point_cloud_input_port().FixValue(other, numpy_to_point_cloud(xyz + 0.01, rgb))
    cmap.GetOutputPort("contact_map.labels").Eval(other)
    assert len(passes) == 1
    np.testing.assert_array_equal(cmap.GetOutputPort("contact_map.labels").Eval(ctx), labels)

    cmap.get_point_cloud_input_port().FixValue(ctx, PointCloud(0))
    with pytest.raises(ValueError, match="ContactMapGenerator: the object point cloud has 0 points"):
        cmap.GetOutputPort("contact_map.labels").Eval(ctx)


def test_pose_generator_outputs_a_valid_world_frame_grasp():
    model = tiny_pose_generator()
    diagram = LearnedGraspProposer(tiny_contact_map(), model)  # the heuristic proposer's ports
    cmap = diagram.contact_map
    ctx = diagram.CreateDefaultContext()
    xyz, rgb = box_cloud()
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    s_W = diagram.GetOutputPort("target_grasp").Eval(ctx).copy()
    assert_valid_state(s_W)
    assert diagram.GetOutputPort("grasp_candidates").Eval(ctx).shape == (1, STATE_DIM)
    # C -> W: the model's own output on the centred cloud, moved by p_WC.
    p_WC = xyz.mean(axis=0)
    labels = cmap.get_labels_output_port().Eval(cmap.GetMyContextFromRoot(ctx))
    with torch.no_grad():
        s_C = model(torch.as_tensor(np.c_[xyz - p_WC, rgb], dtype=torch.float32)[None],
                    torch.as_tensor(labels)[None])[0].double().numpy()
    np.testing.assert_allclose(s_W[:3], s_C[:3] + p_WC, atol=1e-6)
    np.testing.assert_allclose(s_W[7:], s_C[7:], atol=1e-6)
    # Moving the object moves the grasp with it (the models see the same cloud in C).
    shift = np.array([0.1, -0.2, 0.0])
    xyz2, rgb2 = point_cloud_to_numpy(numpy_to_point_cloud(xyz + shift, rgb))
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz2, rgb2))
    s2 = diagram.GetOutputPort("target_grasp").Eval(ctx)
    np.testing.assert_allclose(s2[:3], s_W[:3] + shift, atol=2e-5)
    np.testing.assert_allclose(s2[3:], s_W[3:], atol=1e-4)


def test_pose_generator_candidates_are_seeded():
    def candidates(seed):
        diagram = LearnedGraspProposer(tiny_contact_map(), model, num_candidates=4, seed=seed)
        ctx = diagram.CreateDefaultContext()
        diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(*box_cloud()))
        c = diagram.GetOutputPort("grasp_candidates").Eval(ctx).copy()
        np.testing.assert_array_equal(diagram.GetOutputPort("target_grasp").Eval(ctx), c[0])
        return c

    model = tiny_pose_generator(latent_dim=4)
    a, b, c = candidates(0), candidates(0), candidates(1)
    assert a.shape == (4, STATE_DIM)
    for s in a:
        assert_valid_state(s)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    with pytest.raises(ValueError, match="stochastic"):
        GraspPoseGeneratorSystem(tiny_pose_generator(), num_candidates=3)


def test_pose_generator_bad_cloud_gives_nan_and_a_reason():
    diagram = LearnedGraspProposer(tiny_contact_map(), tiny_pose_generator())
    ctx = diagram.CreateDefaultContext()
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, PointCloud(0))
    error = diagram.GetOutputPort("proposal.error")
    assert np.all(np.isnan(diagram.GetOutputPort("target_grasp").Eval(ctx)))
    assert "0 points" in error.Eval(ctx) and error.Eval(ctx).startswith("GraspPoseGeneratorSystem: ")
    assert diagram.GetOutputPort("grasp_candidates").Eval(ctx).shape == (0, STATE_DIM)
    xyz, rgb = box_cloud()
    xyz[5] = np.nan
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    assert np.all(np.isnan(diagram.GetOutputPort("target_grasp").Eval(ctx)))
    assert "non-finite" in error.Eval(ctx)
    # A contact map of another cloud.
    solo = GraspPoseGeneratorSystem(tiny_pose_generator())
    c = solo.CreateDefaultContext()
    solo.get_point_cloud_input_port().FixValue(c, numpy_to_point_cloud(*box_cloud()))
    solo.get_contact_map_input_port().FixValue(c, AbstractValue.Make(np.zeros(5, dtype=np.int64)))
    assert np.all(np.isnan(solo.get_target_output_port().Eval(c)))
    assert "5 labels" in solo.get_error_output_port().Eval(c)
    # Recovers on a good cloud.
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(*box_cloud()))
    assert_valid_state(diagram.GetOutputPort("target_grasp").Eval(ctx))
    assert error.Eval(ctx) == ""


def test_two_contexts_of_one_proposer_interleaved_get_what_separate_runs_get():
    """Every result lives in its Context (Drake cache entries), none on the System: two contexts with
    different clouds, evaluated in turn, give what each gets alone in a fresh system."""
    from adadex_drake.systems.heuristic_proposer_system import HeuristicGraspProposerSystem

    clouds = [box_cloud(seed=0), box_cloud(seed=1, centre=P_OBJECT_W + [0.03, 0.02, 0.0], size=(0.05, 0.07, 0.1))]
    makers = {"learned (regressed)": lambda: LearnedGraspProposer(tiny_contact_map(), tiny_pose_generator()),
              "heuristic": lambda: HeuristicGraspProposerSystem(table_top_z=0.0)}
    for name, make in makers.items():
        alone = []
        for xyz, rgb in clouds:
            system = make()
            ctx = system.CreateDefaultContext()
            system.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
            alone.append(system.GetOutputPort("target_grasp").Eval(ctx).copy())
        assert not np.allclose(alone[0], alone[1]), name
        system = make()
        contexts = [system.CreateDefaultContext() for _ in clouds]
        for ctx, (xyz, rgb) in zip(contexts, clouds):
            system.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
        for _ in range(2):
            for ctx, expected in zip(contexts, alone):
                np.testing.assert_array_equal(system.GetOutputPort("target_grasp").Eval(ctx), expected, err_msg=name)
                assert system.GetOutputPort("proposal.error").Eval(ctx) == "", name
        bad = system.CreateDefaultContext()  # a third context's failure touches neither of the others
        system.GetInputPort("object.point_cloud").FixValue(bad, PointCloud(0))
        assert np.all(np.isnan(system.GetOutputPort("target_grasp").Eval(bad)))
        assert system.GetOutputPort("proposal.error").Eval(bad) != ""
        np.testing.assert_array_equal(system.GetOutputPort("target_grasp").Eval(contexts[0]), alone[0])
        assert system.GetOutputPort("proposal.error").Eval(contexts[0]) == ""


# ---- classifier and adapter systems ----------------------------------------------------------------------
class RecordingJudge:
    """Returns a fixed probability (or one per call from a list) and records what it saw."""

    def __init__(self, y=0.9):
        self.y = y
        self.calls = []

    def probability(self, p_vt_C, hand_cloud_C, state_C):
        self.calls.append((p_vt_C.copy(), hand_cloud_C.copy(), state_C))
        y = self.y
        return y[min(len(self.calls), len(y)) - 1] if isinstance(y, (list, tuple)) else y


class ShiftCorrector:
    """Moves the current target by a fixed step in C (and records the calls)."""

    def __init__(self, step=(0.0, 0.0, 0.005)):
        self.step = np.asarray(step)
        self.calls = []
        self.iterations = []

    def propose(self, p_vt_C, hand_cloud_C, state_C, target_C, *, iteration=0):
        self.calls.append((state_C, target_C))
        self.iterations.append(iteration)
        return HandState(target_C.p + self.step, target_C.q, target_C.j)


def test_judge_and_corrector_fixtures_satisfy_the_protocols():
    assert isinstance(RecordingJudge(), Judge) and isinstance(ShiftCorrector(), Corrector)


def test_classifier_system_builds_p_vt_like_the_data_engine():
    judge = RecordingJudge(0.7)
    system = GraspClassifierSystem(judge, mapping_radius=RADIUS)
    ctx = system.CreateDefaultContext()
    xyz, rgb = box_cloud()
    fix_visuo_tactile(system, ctx, xyz, rgb)
    assert system.get_probability_output_port().Eval(ctx)[0] == pytest.approx(0.7)
    p_vt, hand_C, state_C = judge.calls[-1]
    # As data/executor.py: everything minus the cloud centroid, inactive pads' points NaN.
    p_WC = xyz.mean(axis=0)
    in_contact, intensity, points = touch(xyz)
    points_C = points.reshape(6, 3) - p_WC
    points_C[in_contact < 0.5] = np.nan
    expected = map_tactile(xyz - p_WC, rgb, in_contact, intensity, points_C, RADIUS)
    np.testing.assert_array_equal(p_vt, expected)
    assert set(np.unique(p_vt[:, 6])) == {0, 1, 5}  # FF and TH mapped
    h = hand_cloud()
    np.testing.assert_allclose(hand_C[:, :3], h[:, :3] - p_WC, atol=1e-6)
    np.testing.assert_array_equal(hand_C[:, 3], h[:, 3])
    np.testing.assert_allclose(state_C.p, measured_state().p - p_WC, atol=1e-12)
    np.testing.assert_allclose(state_C.q, measured_state().q, atol=1e-12)
    np.testing.assert_array_equal(state_C.j, measured_state().j)
    system.get_probability_output_port().Eval(ctx)
    assert len(judge.calls) == 1  # cached on the inputs

    # The real (tiny) classifier: a probability.
    real = GraspClassifierSystem(tiny_classifier(), mapping_radius=RADIUS)
    rctx = real.CreateDefaultContext()
    fix_visuo_tactile(real, rctx, xyz, rgb)
    y = real.get_probability_output_port().Eval(rctx)
    assert y.shape == (1,) and 0.0 <= y[0] <= 1.0 and real.get_error_output_port().Eval(rctx) == ""
    # Bad input: NaN and a reason, no crash.
    real.get_point_cloud_input_port().FixValue(rctx, PointCloud(0))
    assert np.isnan(real.get_probability_output_port().Eval(rctx)[0])
    assert "0 points" in real.get_error_output_port().Eval(rctx)


@pytest.mark.parametrize("correction_target", ["target", "state"])
def test_adapter_system_applies_the_correction_in_frame_c(correction_target):
    system = GraspAdapterSystem(tiny_adapter(), mapping_radius=RADIUS, seed=7,
                                correction_target=correction_target)
    xyz, rgb = box_cloud()
    target_W = HandState(P_OBJECT_W + [0.0, 0.0, 0.1], [0.5, 0.5, -0.5, 0.5], np.full(22, 0.4)).clamped()

    def new_target():
        ctx = system.CreateDefaultContext()
        fix_visuo_tactile(system, ctx, xyz, rgb)
        system.get_current_target_input_port().FixValue(ctx, target_W.to_vector())
        obs = system.observation(ctx)
        delta = system.corrector.correction(obs.p_vt, obs.state, state_to_C(target_W, obs.p_WC))
        return system.get_new_target_output_port().Eval(ctx).copy(), delta

    (a, delta), (b, _) = new_target(), new_target()
    assert_valid_state(a)
    np.testing.assert_array_equal(a, b)  # deterministic for the same context
    p_WC = xyz.mean(axis=0)
    base_W = target_W if correction_target == "target" else measured_state()
    expected = state_from_C(state_to_C(base_W, p_WC).apply_correction(delta), p_WC).to_vector()
    np.testing.assert_allclose(a, expected, atol=1e-9)
    assert isinstance(system.corrector, AdapterCorrector)


# ---- the closed loop ---------------------------------------------------------------------------------
@dataclass
class _ScriptMemory:
    status: SequencerStatus = field(default_factory=SequencerStatus)
    countdown: int = 0
    consumed: list = field(default_factory=list)  # (time, code, s_new) of every non-wait decision read


class ScriptedSequencer(LeafSystem):
    """The GraspSequencer's decision contract without planning: IDLE -> SETTLE (n updates) -> PRE_LIFT; in
    PRE_LIFT it reads `decision` every update: WAIT stays, LIFT -> LIFT -> DONE, REGRASP (leaves at once)
    -> RELEASE -> SETTLE -> PRE_LIFT with the new target (status.regrasps += 1)."""

    def __init__(self, target_W: HandState, *, period: float = 0.01, settle_updates: int = 3):
        super().__init__()
        self._target0 = target_W
        self._settle = settle_updates
        self._decision = self.DeclareVectorInputPort("decision", 1 + STATE_DIM)
        self._memory = self.DeclareAbstractState(AbstractValue.Make(_ScriptMemory()))
        state_only = {self.abstract_state_ticket(self._memory)}
        self.DeclareVectorOutputPort("sequencer.mode", 1, self._calc_mode, state_only)
        self.DeclareAbstractOutputPort("sequencer.status", lambda: AbstractValue.Make(SequencerStatus()),
                                       self._calc_status, state_only)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)

    def memory(self, context) -> _ScriptMemory:
        return context.get_abstract_state(self._memory).get_value()

    def _calc_mode(self, context, out):
        out.SetAtIndex(0, float(self.memory(context).status.mode))

    def _calc_status(self, context, out):
        out.set_value(copy.deepcopy(self.memory(context).status))

    def _enter(self, m, mode, t, countdown=0):
        m.status.mode = mode
        m.status.timeline.append((mode.name.lower(), round(t, 4)))
        m.countdown = countdown

    def _update(self, context, state):
        m = copy.deepcopy(self.memory(context))
        t = context.get_time()
        mode = m.status.mode
        if mode == Mode.IDLE:
            m.status.target = self._target0
            self._enter(m, Mode.SETTLE, t, self._settle)
        elif mode in (Mode.SETTLE, Mode.RELEASE, Mode.LIFT):
            m.countdown -= 1
            if m.countdown <= 0:
                nxt = {Mode.SETTLE: Mode.PRE_LIFT, Mode.RELEASE: Mode.SETTLE, Mode.LIFT: Mode.DONE}[mode]
                self._enter(m, nxt, t, self._settle)
        elif mode == Mode.PRE_LIFT:
            d = self._decision.Eval(context)
            code = int(round(d[0]))
            if code == Decision.LIFT:
                m.consumed.append((t, code, None))
                self._enter(m, Mode.LIFT, t, 2)
            elif code == Decision.REGRASP:
                m.consumed.append((t, code, d[1:].copy()))
                m.status.target = HandState.from_vector(d[1:])
                m.status.regrasps += 1
                self._enter(m, Mode.RELEASE, t, 2)
        state.get_mutable_abstract_state(self._memory).set_value(m)


def _tactile_sources(builder, refinement, xyz, *, hand=None, state=None, export_intensity=False):
    """Constant touch (`touch(xyz)`), hand cloud and measured state; with `export_intensity` the pads'
    intensity is the diagram's input "tactile.intensity" instead."""
    in_contact, intensity, points = touch(xyz)
    if export_intensity:
        builder.ExportInput(refinement.get_intensity_input_port(), "tactile.intensity")
    for port, value in ((refinement.get_in_contact_input_port(), in_contact),
                        (refinement.get_intensity_input_port(), None if export_intensity else intensity),
                        (refinement.get_contact_points_input_port(), points)):
        if value is not None:
            builder.Connect(builder.AddSystem(ConstantVectorSource(value)).get_output_port(), port)
    builder.Connect(builder.AddSystem(ConstantValueSource(AbstractValue.Make(
        hand_cloud() if hand is None else hand))).get_output_port(), refinement.get_hand_point_cloud_input_port())
    if state is not False:
        builder.Connect(builder.AddSystem(ConstantVectorSource((state or measured_state()).to_vector()))
                        .get_output_port(), refinement.get_measured_state_input_port())


def run_scripted_loop(judge, corrector, *, config=None, sequencer_period=0.01, t_end=1.5, cloud=None):
    """Refinement + scripted sequencer; returns (sequencer memory, refinement outputs, iteration log)."""
    xyz, rgb = cloud or box_cloud()
    target_W = HandState(P_OBJECT_W + [0.0, 0.0, 0.1], [0.5, 0.5, -0.5, 0.5], np.full(22, 0.4)).clamped()
    builder = DiagramBuilder()
    seq = builder.AddSystem(ScriptedSequencer(target_W, period=sequencer_period))
    ref = builder.AddSystem(GraspRefinement(judge, corrector, config or RefinementConfig(),
                                            mapping_radius=RADIUS))
    builder.Connect(seq.GetOutputPort("sequencer.mode"), ref.get_mode_input_port())
    builder.Connect(seq.GetOutputPort("sequencer.status"), ref.get_status_input_port())
    builder.Connect(ref.get_decision_output_port(), seq.GetInputPort("decision"))
    builder.ExportInput(ref.get_point_cloud_input_port(), "object.point_cloud")
    _tactile_sources(builder, ref, xyz)
    iteration_log = LogVectorOutput(ref.get_iteration_output_port(), builder, 0.01)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    diagram.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    sim.AdvanceTo(t_end)
    rctx = ref.GetMyContextFromRoot(ctx)
    outputs = {name: ref.GetOutputPort(name).Eval(rctx) for name in
               ("refinement.probabilities", "refinement.corrections", "refinement.log", "refinement.errors")}
    outputs["decision"] = ref.get_decision_output_port().Eval(rctx)
    iterations = iteration_log.FindLog(ctx).data()[0]
    return seq.memory(seq.GetMyContextFromRoot(ctx)), outputs, iterations, target_W


def test_success_predicted_lifts_at_the_first_pre_lift():
    judge = RecordingJudge(0.9)
    seq, out, iterations, _ = run_scripted_loop(judge, ShiftCorrector(), t_end=0.5)
    assert [c for _, c, _ in seq.consumed] == [Decision.LIFT]
    assert seq.status.mode == Mode.DONE
    assert len(judge.calls) == 1
    assert out["refinement.probabilities"] == [0.9] and out["refinement.corrections"] == []
    (entry,) = out["refinement.log"]
    assert entry["action"] == "lift" and entry["iteration"] == 0 and entry["y"] == 0.9
    assert np.all(iterations == 0)
    assert out["decision"][0] == Decision.WAIT  # back to WAIT once the sequencer left PRE_LIFT


def test_predicted_failures_regrasp_K_times_then_lift():
    judge, corrector = RecordingJudge(0.1), ShiftCorrector(step=(0.004, 0.0, -0.002))
    config = RefinementConfig(max_iterations=5)
    seq, out, iterations, target_W = run_scripted_loop(judge, corrector, config=config, t_end=2.0)
    codes = [c for _, c, _ in seq.consumed]
    assert codes == [Decision.REGRASP] * 5 + [Decision.LIFT]
    # Once per pre-lift entry although the refinement updates every period.
    assert len(judge.calls) == 6 and len(corrector.calls) == 5
    assert corrector.iterations == [0, 1, 2, 3, 4]  # the loop tells the corrector how many came before
    assert [name for name, _ in seq.status.timeline].count("pre_lift") == 6
    # Each re-grasp corrects the target being executed (world frame), so the steps add up.
    for i, (_, _, s_new) in enumerate(seq.consumed[:5]):
        np.testing.assert_allclose(s_new[:3], target_W.p + (i + 1) * corrector.step, atol=1e-9)
        np.testing.assert_allclose(s_new[3:], target_W.to_vector()[3:], atol=1e-9)
    # The corrector saw the target in C.
    p_WC = box_cloud()[0].mean(axis=0)
    np.testing.assert_allclose(corrector.calls[0][1].p, target_W.p - p_WC, atol=1e-12)
    assert out["refinement.probabilities"] == [0.1] * 6
    assert len(out["refinement.corrections"]) == 5
    for delta in out["refinement.corrections"]:
        np.testing.assert_allclose(delta[:3], corrector.step, atol=1e-12)
        np.testing.assert_allclose(delta[3:], 0.0, atol=1e-9)
    actions = [e["action"] for e in out["refinement.log"]]
    assert actions == ["regrasp"] * 5 + ["lift"] and "K = 5" in out["refinement.log"][-1]["reason"]
    assert [e["iteration"] for e in out["refinement.log"]] == [0, 1, 2, 3, 4, 5]
    # The iteration output counts 1..K, one step per correction, never back.
    values = [int(v) for v in iterations]
    assert sorted(set(values)) == [0, 1, 2, 3, 4, 5] and values == sorted(values)
    assert seq.status.mode == Mode.DONE


def test_success_after_two_corrections():
    judge = RecordingJudge([0.2, 0.4, 0.8])
    seq, out, _, _ = run_scripted_loop(judge, ShiftCorrector(), t_end=1.0)
    assert [c for _, c, _ in seq.consumed] == [Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    assert out["refinement.probabilities"] == [0.2, 0.4, 0.8]


def test_keep_best_returns_to_the_best_judged_grasp_after_K_corrections():
    # y falls after the first correction: with final_grasp "best" the loop goes back to the grasp judged
    # 0.4 (the first one) once its K = 2 corrections are spent, and lifts it without correcting again.
    judge, corrector = RecordingJudge([0.4, 0.1, 0.2, 0.3]), ShiftCorrector(step=(0.004, 0.0, 0.0))
    config = RefinementConfig(max_iterations=2, final_grasp="best")
    seq, out, iterations, target_W = run_scripted_loop(judge, corrector, config=config, t_end=2.0)
    codes = [c for _, c, _ in seq.consumed]
    assert codes == [Decision.REGRASP, Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    np.testing.assert_allclose(seq.consumed[2][2], target_W.to_vector(), atol=1e-9)  # back to grasp 0
    assert [e["action"] for e in out["refinement.log"]] == ["regrasp", "regrasp", "return", "lift"]
    assert "back to grasp 0" in out["refinement.log"][2]["reason"]
    assert len(corrector.calls) == 2 and len(out["refinement.corrections"]) == 2
    assert int(iterations[-1]) == 2 and seq.status.mode == Mode.DONE
    # With the paper's rule ("last") the same run lifts the K-th correction.
    seq, out, _, _ = run_scripted_loop(RecordingJudge([0.4, 0.1, 0.2, 0.3]), ShiftCorrector(),
                                       config=RefinementConfig(max_iterations=2), t_end=2.0)
    assert [c for _, c, _ in seq.consumed] == [Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    # When the last grasp is the best one there is nothing to return to.
    seq, out, _, _ = run_scripted_loop(RecordingJudge([0.1, 0.2, 0.3]), ShiftCorrector(),
                                       config=RefinementConfig(max_iterations=2, final_grasp="best"), t_end=2.0)
    assert [c for _, c, _ in seq.consumed] == [Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    with pytest.raises(ValueError, match="final_grasp"):
        RefinementConfig(final_grasp="first")


def test_one_decision_per_entry_with_a_slower_sequencer():
    # The sequencer updates every 30 ms, the refinement every 10 ms: it sees each pre-lift entry for
    # several updates, and the decision must stay until the sequencer reads it, once.
    judge = RecordingJudge(0.1)
    seq, out, _, _ = run_scripted_loop(judge, ShiftCorrector(), config=RefinementConfig(max_iterations=2),
                                       sequencer_period=0.03, t_end=2.0)
    assert [c for _, c, _ in seq.consumed] == [Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    assert len(judge.calls) == 3 and len(out["refinement.log"]) == 3


def test_a_failing_judge_lifts_and_logs_the_error():
    class Broken:
        def probability(self, *args):
            raise RuntimeError("model exploded")

    seq, out, _, _ = run_scripted_loop(Broken(), ShiftCorrector(), t_end=0.5)
    assert [c for _, c, _ in seq.consumed] == [Decision.LIFT]
    (entry,) = out["refinement.log"]
    assert entry["action"] == "lift" and "model exploded" in entry["error"] and np.isnan(entry["y"])
    (error,) = out["refinement.errors"]
    assert error == {"component": "judge", "iteration": 0, "time": entry["time"],
                     "error": "RuntimeError: model exploded"}


def test_a_failing_corrector_lifts_and_records_the_error_with_its_iteration():
    class Broken:
        def propose(self, *args, **kwargs):
            raise IndexError("index 7 is out of bounds")  # not only ValueError / RuntimeError are caught

    seq, out, _, _ = run_scripted_loop(RecordingJudge(0.1), Broken(), t_end=0.5)
    assert [c for _, c, _ in seq.consumed] == [Decision.LIFT]
    (error,) = out["refinement.errors"]
    assert error["component"] == "corrector" and error["iteration"] == 0
    assert error["error"] == "IndexError: index 7 is out of bounds"
    assert out["refinement.log"][0]["y"] == pytest.approx(0.1)


def test_a_working_loop_records_no_errors():
    _, out, _, _ = run_scripted_loop(RecordingJudge(0.9), ShiftCorrector(), t_end=0.5)
    assert out["refinement.errors"] == [] and out["refinement.log"][0]["action"] == "lift"


def test_refinement_latches_the_cloud_at_rest():
    # The cloud changes after the first (IDLE) update, as if the hand occluded the object: frame C and
    # P_vt still come from the cloud at rest.
    judge = RecordingJudge(0.9)
    xyz, rgb = box_cloud()
    target_W = measured_state()
    builder = DiagramBuilder()
    seq = builder.AddSystem(ScriptedSequencer(target_W))
    ref = builder.AddSystem(GraspRefinement(judge, ShiftCorrector(), mapping_radius=RADIUS))
    builder.Connect(seq.GetOutputPort("sequencer.mode"), ref.get_mode_input_port())
    builder.Connect(seq.GetOutputPort("sequencer.status"), ref.get_status_input_port())
    builder.Connect(ref.get_decision_output_port(), seq.GetInputPort("decision"))
    builder.ExportInput(ref.get_point_cloud_input_port(), "object.point_cloud")
    _tactile_sources(builder, ref, xyz)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    port = diagram.GetInputPort("object.point_cloud")
    port.FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    sim.AdvanceTo(0.005)
    port.FixValue(ctx, numpy_to_point_cloud(xyz[: N // 2] + 0.01, rgb[: N // 2]))
    sim.AdvanceTo(0.3)
    (p_vt, _, state_C), = judge.calls
    np.testing.assert_allclose(p_vt[:, :3], xyz - xyz.mean(axis=0), atol=1e-6)
    np.testing.assert_allclose(state_C.p, measured_state().p - xyz.mean(axis=0), atol=1e-12)


def test_refinement_with_the_learned_models():
    config = RefinementConfig(tau=1.0, max_iterations=2, seed=3)  # tau 1: the tiny classifier never passes
    seq, out, _, target_W = run_scripted_loop(tiny_classifier(), tiny_adapter(), config=config, t_end=1.0)
    assert [c for _, c, _ in seq.consumed] == [Decision.REGRASP, Decision.REGRASP, Decision.LIFT]
    for _, _, s_new in seq.consumed[:2]:
        assert_valid_state(s_new)
    assert all(0.0 <= y <= 1.0 for y in out["refinement.probabilities"])
    assert len(out["refinement.corrections"]) == 2
    # Reproducible: the same seed and inputs give the same re-grasps.
    seq2, _, _, _ = run_scripted_loop(tiny_classifier(), tiny_adapter(), config=config, t_end=1.0)
    for (_, _, a), (_, _, b) in zip(seq.consumed[:2], seq2.consumed[:2]):
        np.testing.assert_allclose(a, b, atol=1e-6)


FAST_SEQUENCER = SequencerConfig(min_reach_time=0.1, approach_time=0.1, close_time=0.1, settle_time=0.05,
                                 release_time=0.05, lift_time=0.1, hold_time=0.1)


def run_real_loop(judge, corrector, config: RefinementConfig, t_end: float, *, moved: tuple | None = None,
                  pads_lost: tuple | None = None, sequencer: SequencerConfig = FAST_SEQUENCER, hypotheses=None,
                  touch_changes: tuple = ()):
    """GraspRefinement <-> GraspSequencer (IK planning against a box cloud), without physics: the measured
    state is held at the start pose (the sequencer reads it only to start) and the touch is `touch`'s (two
    pads pressing); the heuristic proposer's grasp on the cloud is the target. `moved` (t, f): from time t
    the object's cloud is f(xyz, rgb) -> (xyz, rgb), as after a drop. `pads_lost` (t0, t1): no pad presses
    from t0 to t1. `touch_changes` ((t, (6,) intensity), ...): the pads' intensity from time t on.
    `sequencer`: the sequencer's settings; `hypotheses`: the refinement's HypothesisSource.
    Returns (sequencer status, refinement log, commanded hand state at t_end, first target)."""
    xyz, rgb = box_cloud(n=256, seed=1, centre=[0.0, 0.0, 0.05])
    target = HeuristicGraspProposer(table_top_z=0.0).propose(xyz)
    builder = DiagramBuilder()
    seq = builder.AddSystem(GraspSequencer(table_top_z=0.0, config=sequencer))
    ref = builder.AddSystem(GraspRefinement(judge, corrector, config, mapping_radius=RADIUS, hypotheses=hypotheses))
    proposer = builder.AddSystem(HeuristicGraspProposerSystem(table_top_z=0.0))
    builder.Connect(proposer.get_target_output_port(), seq.get_target_input_port())
    cloud_in = builder.ExportInput(seq.get_point_cloud_input_port(), "object.point_cloud")
    builder.ConnectInput(cloud_in, ref.get_point_cloud_input_port())
    builder.ConnectInput(cloud_in, proposer.get_point_cloud_input_port())
    start = HandState(target.p + [0.0, 0.0, 0.2], target.q, np.zeros(22))
    measured = builder.AddSystem(ConstantVectorSource(start.to_vector()))
    builder.Connect(measured.get_output_port(), seq.get_measured_state_input_port())
    builder.Connect(measured.get_output_port(), ref.get_measured_state_input_port())
    builder.Connect(seq.get_mode_output_port(), ref.get_mode_input_port())
    builder.Connect(seq.get_status_output_port(), ref.get_status_input_port())
    builder.Connect(ref.get_decision_output_port(), seq.get_decision_input_port())
    _tactile_sources(builder, ref, xyz, state=False, export_intensity=True)
    diagram = builder.Build()
    sim = Simulator(diagram)
    ctx = sim.get_mutable_context()
    cloud, intensity = diagram.GetInputPort("object.point_cloud"), diagram.GetInputPort("tactile.intensity")
    cloud.FixValue(ctx, numpy_to_point_cloud(xyz, rgb))
    intensity.FixValue(ctx, touch(xyz)[1])
    changes = []
    if moved is not None:
        changes.append((moved[0], lambda: cloud.FixValue(ctx, numpy_to_point_cloud(*moved[1](xyz, rgb)))))
    if pads_lost is not None:
        changes += [(pads_lost[0], lambda: intensity.FixValue(ctx, np.zeros(6))),
                    (pads_lost[1], lambda: intensity.FixValue(ctx, touch(xyz)[1]))]
    changes += [(t, lambda v=np.asarray(v, dtype=float): intensity.FixValue(ctx, v)) for t, v in touch_changes]
    for t, change in sorted(changes, key=lambda c: c[0]):
        sim.AdvanceTo(t)
        change()
    sim.AdvanceTo(t_end)
    sctx = seq.GetMyContextFromRoot(ctx)
    status = seq.get_status_output_port().Eval(sctx)
    log = ref.get_log_output_port().Eval(ref.GetMyContextFromRoot(ctx))
    return status, log, HandState.from_vector(seq.get_desired_state_output_port().Eval(sctx)), target


def test_refinement_drives_the_real_sequencer():
    judge, corrector = RecordingJudge(0.1), ShiftCorrector(step=(0.0, 0.0, 0.004))
    status, log, _, target = run_real_loop(judge, corrector, RefinementConfig(max_iterations=3), 4.0)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    stages = [name for name, _ in status.timeline]
    assert stages.count("pre_lift") == 4 and stages.count("release") == 3 and stages[-3:] == ["lift", "hold", "done"]
    assert status.regrasps == 3 and len(judge.calls) == 4
    np.testing.assert_allclose(status.target.p, target.p + 3 * corrector.step, atol=1e-9)
    assert [e["action"] for e in log] == ["regrasp"] * 3 + ["lift"]
    # Each judgement comes one period after the sequencer entered PRE_LIFT.
    entered = [t for name, t in status.timeline if name == "pre_lift"]
    np.testing.assert_allclose([e["time"] for e in log], np.asarray(entered) + 0.01, atol=1e-9)


def test_lift_check_lets_a_lift_the_pads_carry_go_on_unchanged():
    judge, corrector = RecordingJudge(0.9), ShiftCorrector()
    status, log, desired, _ = run_real_loop(judge, corrector, RefinementConfig(lift_check=True), 3.0)
    plain, plain_log, plain_desired, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), RefinementConfig(), 3.0)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    assert status.timeline == plain.timeline and [e["action"] for e in log] == ["lift"]
    assert corrector.calls == [] and status.regrasps == 0
    np.testing.assert_array_equal(desired.to_vector(), plain_desired.to_vector())
    np.testing.assert_allclose(desired.p - status.closed.p, [0.0, 0.0, FAST_SEQUENCER.lift_height], atol=1e-9)


def test_lift_check_aborts_a_lift_the_pads_lose_and_counts_the_corrections():
    judge, corrector = RecordingJudge(0.9), ShiftCorrector(step=(0.0, 0.0, 0.004))
    config = RefinementConfig(lift_check=True, lift_check_min_pads=3, max_iterations=2)  # the touch has 2
    status, log, desired, target = run_real_loop(judge, corrector, config, 5.0)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    stages = [name for name, _ in status.timeline]
    # Each alarm aborts the lift one period after it starts: back down (a release segment), open, retreat,
    # re-grasp; after K corrections the lift goes on whatever the pads feel.
    lifts = [i for i, name in enumerate(stages) if name == "lift"]
    assert len(lifts) == 3 and all(stages[i + 1:i + 3] == ["release", "release"] for i in lifts[:2])
    assert stages.count("pre_lift") == 3 and stages[-4:] == ["pre_lift", "lift", "hold", "done"]
    assert [e["action"] for e in log] == ["lift", "regrasp", "lift", "regrasp", "lift"]
    checks = [e for e in log if e.get("check") == "lift"]
    assert len(checks) == 2 and all(e["pads_pressing"] == 2 and "lift check: 2 pad(s)" in e["reason"] for e in checks)
    assert corrector.iterations == [0, 1] and status.regrasps == 2 and len(judge.calls) == 3
    np.testing.assert_allclose(status.target.p, target.p + 2 * corrector.step, atol=1e-9)
    np.testing.assert_allclose(desired.p - status.closed.p, [0.0, 0.0, FAST_SEQUENCER.lift_height], atol=1e-9)


MOVED_AT = 1.2  # s


@pytest.mark.parametrize("regrasp,turned_over_check", [("look_propose", False), ("look_correct", False),
                                                        ("look_correct", True)])
def test_lift_check_looks_again_after_a_drop_and_regrasps_where_the_object_is_now(regrasp, turned_over_check):
    judge, corrector = RecordingJudge(0.9), ShiftCorrector(step=(0.0, 0.0, 0.004))
    config = RefinementConfig(lift_check=True, lift_check_min_pads=3, max_iterations=1, lift_check_regrasp=regrasp,
                              propose_when_turned_over=turned_over_check)  # a slide: the check lets it correct
    offset = np.array([0.03, -0.02, 0.0])  # where the "drop" left the object
    status, log, desired, target = run_real_loop(judge, corrector, config, 5.0,
                                                 moved=(MOVED_AT, lambda xyz, rgb: (xyz + offset, rgb)))
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    stages = [name for name, _ in status.timeline]
    # Abort: down, open, retreat, to the look position, wait; then REOBSERVE and a grasp planned on the new cloud.
    i = stages.index("lift")
    assert stages[i + 1:i + 7] == ["release", "release", "retreat", "retreat", "retreat", "reobserve"], stages
    assert stages[i + 7] == "reach" and stages[-3:] == ["lift", "hold", "done"] and status.regrasps == 1
    assert status.timeline[i][1] < MOVED_AT < status.timeline[i + 6][1]  # moved while the hand was away
    actions = [(e.get("check"), e["action"]) for e in log]
    second = "propose" if regrasp == "look_propose" else "regrasp"
    assert actions == [(None, "lift"), ("lift", "look_again"), ("look", second), (None, "lift")], actions
    # Frame C follows the new cloud: the re-grasp sits where the object is now (the proposer's grasp on the moved
    # cloud, or the correction placed in the moved cloud's frame).
    expected = target.p + offset + (corrector.step if regrasp == "look_correct" else 0.0)
    np.testing.assert_allclose(status.target.p, expected, atol=1e-6)
    # The judgement after the look reads the cloud seen after the drop: frame C at its centroid.
    xyz = box_cloud(n=256, seed=1, centre=[0.0, 0.0, 0.05])[0]
    start_p = target.p + [0.0, 0.0, 0.2]  # the measured state run_real_loop holds
    np.testing.assert_allclose(judge.calls[0][2].p, start_p - xyz.mean(axis=0), atol=1e-9)
    np.testing.assert_allclose(judge.calls[1][2].p, start_p - xyz.mean(axis=0) - offset, atol=1e-9)
    assert len(judge.calls) == 2


def _fallen_over(xyz, rgb):
    """The test box (6 x 6 x 10 cm, standing on the table) fallen on its side: its long axis along -y, resting
    on the table 2 cm further along +x."""
    rel = np.asarray(xyz, dtype=float) - [0.0, 0.0, 0.05]
    return np.column_stack([rel[:, 0] + 0.02, -rel[:, 2], rel[:, 1] + 0.03]), rgb


@pytest.mark.parametrize("turned_over_check,min_change", [(False, 0.02), (True, 0.05), (True, 0.02)])
def test_a_drop_that_turns_the_object_over_is_regrasped_by_the_proposer_and_lifted_back_up(turned_over_check,
                                                                                          min_change):
    judge, corrector = RecordingJudge(0.9), ShiftCorrector(step=(0.0, 0.0, 0.004))
    config = RefinementConfig(lift_check=True, lift_check_min_pads=3, max_iterations=1,
                              lift_check_regrasp="look_correct", propose_when_turned_over=turned_over_check,
                              turned_over_min_height_change=min_change)
    sequencer = dataclasses.replace(FAST_SEQUENCER, regain_rest_height=True)
    status, log, desired, _ = run_real_loop(judge, corrector, config, 5.0, moved=(MOVED_AT, _fallen_over),
                                            sequencer=sequencer)
    look = [e for e in log if e.get("check") == "look"]
    assert len(look) == 1
    if not turned_over_check:  # the correction from the touch of the standing box, whatever the new cloud shows
        assert look[0]["action"] == "regrasp" and "height_change" not in look[0]
        return
    if min_change > 0.04:  # 10 cm tall -> 6 cm is -40%, but only 4 cm: below this bound, not turned over
        assert look[0]["action"] == "regrasp" and look[0]["height_change"] == pytest.approx(-0.4, abs=0.02)
        return
    xyz, rgb = box_cloud(n=256, seed=1, centre=[0.0, 0.0, 0.05])
    assert look[0]["action"] == "propose" and "turned over" in look[0]["reason"], look[0]
    assert look[0]["height_change"] == pytest.approx(0.6 / 1.0 - 1.0, abs=0.02)  # 10 cm tall -> 6 cm
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    # The proposer's grasp on the fallen box, lifted farther by how much lower the box's cloud now rests.
    fallen = point_cloud_to_numpy(numpy_to_point_cloud(*_fallen_over(xyz, rgb)))[0]  # as the ports carry it
    np.testing.assert_allclose(status.target.p, HeuristicGraspProposer(table_top_z=0.0).propose(fallen).p, atol=1e-6)
    sunk = float(xyz[:, 2].mean() - fallen[:, 2].mean())
    assert 0.01 < sunk < sequencer.max_lift_extension
    assert status.lift_extension == pytest.approx(sunk, abs=1e-6)
    np.testing.assert_allclose(desired.p - status.closed.p, [0.0, 0.0, sequencer.lift_height + sunk], atol=1e-6)


def test_the_lift_extension_is_capped_and_off_by_default():
    judge = RecordingJudge(0.9)
    config = RefinementConfig(lift_check=True, lift_check_min_pads=3, max_iterations=1,
                              lift_check_regrasp="look_propose")
    capped = dataclasses.replace(FAST_SEQUENCER, regain_rest_height=True, min_lift_extension=0.0,
                                 max_lift_extension=0.005)
    status, _, desired, _ = run_real_loop(judge, ShiftCorrector(), config, 5.0, moved=(MOVED_AT, _fallen_over),
                                          sequencer=capped)
    assert status.mode == Mode.DONE and status.lift_extension == pytest.approx(0.005)
    np.testing.assert_allclose(desired.p - status.closed.p, [0.0, 0.0, capped.lift_height + 0.005], atol=1e-9)
    plain, _, desired, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), config, 5.0,
                                         moved=(MOVED_AT, _fallen_over))
    assert plain.mode == Mode.DONE and plain.lift_extension == 0.0
    np.testing.assert_allclose(desired.p - plain.closed.p, [0.0, 0.0, FAST_SEQUENCER.lift_height], atol=1e-9)
    with pytest.raises(ValueError, match="max_lift_extension"):
        SequencerConfig(max_lift_extension=-0.01)
    # A sink below min_lift_extension is the clouds' noise: the lift stays lift_height.
    deadband = dataclasses.replace(FAST_SEQUENCER, regain_rest_height=True, min_lift_extension=0.05)
    status, _, desired, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), config, 5.0,
                                          moved=(MOVED_AT, _fallen_over), sequencer=deadband)
    assert status.mode == Mode.DONE and status.lift_extension == 0.0
    with pytest.raises(ValueError, match="turned_over_height_change"):
        RefinementConfig(turned_over_height_change=1.5)


def test_lift_check_hold_watches_the_hold_too():
    # The pads press through the lift and let go 30 ms into the hold (FAST_SEQUENCER: hold from 0.73 s).
    lost = (0.76, 1.3)
    config = RefinementConfig(lift_check=True, lift_check_regrasp="look_correct", lift_check_hold=True)
    status, log, desired, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), config, 6.0, pads_lost=lost)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    stages = [name for name, _ in status.timeline]
    i = stages.index("hold")
    assert stages[i - 1] == "lift" and stages[i + 1:i + 7] == ["release", "release", "retreat", "retreat", "retreat",
                                                                "reobserve"], stages
    assert status.timeline[i][1] < lost[0] < status.timeline[i + 1][1] and status.timeline[i + 6][1] > lost[1]
    checks = [e for e in log if e.get("check") == "lift"]
    assert [(e["stage"], e["action"]) for e in checks] == [("hold", "look_again")], checks
    assert "during the hold" in checks[0]["reason"] and status.regrasps == 1 and stages[-3:] == ["lift", "hold", "done"]
    # Set down from the hold: the first release goes back to the pre-lift pose, lift_height lower.
    np.testing.assert_allclose(desired.p - status.closed.p, [0.0, 0.0, FAST_SEQUENCER.lift_height], atol=1e-9)
    # Without lift_check_hold the same touch changes nothing: the hold is not watched.
    plain, _, _, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), dataclasses.replace(
        config, lift_check_hold=False), 6.0, pads_lost=lost)
    assert [name for name, _ in plain.timeline][-3:] == ["lift", "hold", "done"] and plain.regrasps == 0


def test_a_pad_that_lets_go_in_the_hold_while_another_presses_is_a_drop_with_hold_release_time():
    # touch(): ff 0.3 and th 0.6 press; FAST_SEQUENCER holds from 0.73 to 0.83 s. From 0.75 s ff reads 0.01
    # (below hold_release_intensity) while the thumb still presses: the lift check alone sees a carried object.
    pressing = touch(np.zeros((16, 3)))[1]
    ff_gone = pressing.copy()
    ff_gone[0] = 0.01
    changes = ((0.75, ff_gone), (1.5, pressing))
    config = RefinementConfig(lift_check=True, lift_check_regrasp="look_correct", lift_check_hold=True,
                              hold_release_time=0.05)
    status, log, _, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), config, 6.0, touch_changes=changes)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    checks = [e for e in log if e.get("check") == "lift"]
    assert [(e["stage"], e["action"], e["released"]) for e in checks] == [("hold", "look_again", ["ff"])], checks
    assert "pad(s) ff pressed as the hold began" in checks[0]["reason"]
    # The alarm comes hold_release_time after the pad let go (100 Hz updates), then the set-down.
    assert 0.80 - 1e-9 <= checks[0]["time"] <= 0.82, checks[0]["time"]
    stages = [name for name, _ in status.timeline]
    i = stages.index("hold")
    assert stages[i + 1:i + 7] == ["release", "release", "retreat", "retreat", "retreat", "reobserve"], stages
    assert status.regrasps == 1 and stages[-3:] == ["lift", "hold", "done"]
    # Off (the default), or a flicker shorter than hold_release_time, changes nothing.
    for cfg, touch_changes in ((dataclasses.replace(config, hold_release_time=0.0), changes),
                               (config, ((0.75, ff_gone), (0.78, pressing)))):
        plain, plain_log, _, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), cfg, 6.0,
                                               touch_changes=touch_changes)
        assert [name for name, _ in plain.timeline][-3:] == ["lift", "hold", "done"] and plain.regrasps == 0
        assert not [e for e in plain_log if e.get("check") == "lift"]


def test_the_hold_release_check_needs_the_hold_watched_and_a_release_below_pressing():
    with pytest.raises(ValueError, match="hold_release_time watches the hold"):
        RefinementConfig(lift_check=True, hold_release_time=0.05)
    with pytest.raises(ValueError, match="hold_release_intensity must lie in"):
        RefinementConfig(lift_check=True, lift_check_hold=True, hold_release_time=0.05, hold_release_intensity=0.05)
    # Off, the release threshold is not checked against a low pressing threshold.
    assert RefinementConfig(lift_check_min_intensity=0.01).hold_release_time == 0.0
    with pytest.raises(ValueError, match="hold_release_time must be >= 0"):
        RefinementConfig(hold_release_time=-1.0)


def test_no_cloud_after_a_drop_fails_the_regrasp_with_its_reason():
    config = RefinementConfig(lift_check=True, lift_check_min_pads=3, lift_check_regrasp="look_correct")
    status, log, _, _ = run_real_loop(RecordingJudge(0.9), ShiftCorrector(), config, 3.0,
                                      moved=(MOVED_AT, lambda xyz, rgb: (xyz[:0], rgb[:0])))
    assert status.mode == Mode.FAILED and "re-grasp planning after the drop" in status.failure, status.failure
    assert [e["action"] for e in log][-2:] == ["look_again", "propose"]  # no frame to place a correction in
    assert log[-1]["reason"] == "no cloud after the drop"


class SteppedHypotheses:
    """A `HypothesisSource`: hypothesis n is the heuristic's grasp on the cloud (C) raised by n * `step`; records
    each call's n and cloud centroid (C, so ~0)."""

    def __init__(self, step=0.003, count=10):
        self.step, self.count, self.calls = step, count, []

    def nth_hypothesis(self, xyz_C, n):
        self.calls.append((n, np.asarray(xyz_C).mean(axis=0)))
        if n >= self.count:
            return None
        g = HeuristicGraspProposer(table_top_z=float(np.min(xyz_C[:, 2]))).propose(xyz_C)
        return HandState(g.p + [0.0, 0.0, n * self.step], g.q, g.j)


def _switch_config(**kw):
    return RefinementConfig(lift_check=True, lift_check_regrasp="look_correct", switch_after_rejections=2, **kw)


def test_two_rejections_switch_to_the_next_hypothesis_lifted_for_the_pads_to_judge():
    judge, corrector, source = RecordingJudge(0.1), ShiftCorrector(step=(0.0, 0.0, 0.004)), SteppedHypotheses()
    status, log, _, target = run_real_loop(judge, corrector, _switch_config(), 4.0, hypotheses=source)
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    # y 0.1: the adapter's correction, then (the second rejection) hypothesis 1, lifted whatever y says.
    assert [e["action"] for e in log] == ["regrasp", "regrasp", "lift"], log
    assert log[1]["hypothesis"] == 1 and "rejection 2" in log[1]["reason"]
    assert "contact hypothesis 1: lifted for the pads to judge" in log[2]["reason"]
    assert len(corrector.calls) == 1 and [n for n, _ in source.calls] == [1] and len(judge.calls) == 3
    np.testing.assert_allclose(source.calls[0][1], 0.0, atol=1e-9)  # the hypotheses are asked in frame C
    stages = [name for name, _ in status.timeline]
    assert "reobserve" not in stages and stages[-3:] == ["lift", "hold", "done"] and status.regrasps == 2
    # Hypothesis 1 on the cloud latched at rest (as the corrections are planned): the heuristic's grasp, one step up.
    np.testing.assert_allclose(status.target.p, target.p + [0.0, 0.0, source.step], atol=1e-6)


def test_after_the_switch_a_drop_looks_again_and_takes_the_next_hypothesis_until_k_runs_out():
    judge, source = RecordingJudge(0.1), SteppedHypotheses()
    config = _switch_config(lift_check_min_pads=3, max_iterations=4)  # the touch has 2 pads: every lift drops
    offset = np.array([0.02, 0.01, 0.0])  # the cloud the looks see (moved after the one latched at rest)
    status, log, _, target = run_real_loop(judge, ShiftCorrector(), config, 12.0, hypotheses=source,
                                           moved=(0.05, lambda xyz, rgb: (xyz + offset, rgb)))
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    looks = [e for e in log if e.get("check") == "look"]
    assert [e["hypothesis"] for e in looks] == [2, 3] and [n for n, _ in source.calls] == [1, 2, 3]
    lifts = [e for e in log if e.get("check") is None and e["action"] == "lift"]
    assert len(lifts) == 3 and all("contact hypothesis" in e["reason"] for e in lifts)
    # k: the correction, then three switches = K; the last hypothesis's lift goes on whatever the pads feel.
    assert status.regrasps == 4 and [name for name, _ in status.timeline][-3:] == ["lift", "hold", "done"]
    xyz, rgb = box_cloud(n=256, seed=1, centre=[0.0, 0.0, 0.05])
    moved = point_cloud_to_numpy(numpy_to_point_cloud(xyz + offset, rgb))[0]
    expected = HeuristicGraspProposer(table_top_z=0.0).propose(moved).p + [0.0, 0.0, 3 * source.step]
    np.testing.assert_allclose(status.target.p, expected, atol=1e-6)  # hypothesis 3 where the look saw the object
    # No further hypothesis: at the pre-lift moment the adapter's correction, after a drop the proposer's grasp.
    _, log, _, _ = run_real_loop(RecordingJudge(0.1), ShiftCorrector(), _switch_config(max_iterations=3), 4.0,
                                 hypotheses=SteppedHypotheses(count=1))
    assert [e["action"] for e in log] == ["regrasp"] * 3 + ["lift"] and log[1]["no_hypothesis"] == 1
    _, log, _, _ = run_real_loop(RecordingJudge([0.1, 0.1, 0.9]), ShiftCorrector(), _switch_config(
        lift_check_min_pads=3, max_iterations=3), 8.0, hypotheses=SteppedHypotheses(count=2))
    look = [e for e in log if e.get("check") == "look"]
    assert look[0]["action"] == "propose" and "no contact hypothesis 2" in look[0]["reason"], look


def test_a_drop_switches_to_the_next_hypothesis_on_the_cloud_seen_after_it():
    """switch_after_drops = 1: a grasp the classifier accepted is dropped in the lift; the look after it takes
    hypothesis 1 on the new cloud (no correction), and the drops after that the hypotheses after it."""
    judge, corrector, source = RecordingJudge(0.9), ShiftCorrector(), SteppedHypotheses()
    config = RefinementConfig(lift_check=True, lift_check_regrasp="look_correct", switch_after_drops=1,
                              lift_check_min_pads=3, max_iterations=3)  # the touch has 2 pads: every lift drops
    offset = np.array([0.02, 0.01, 0.0])
    status, log, _, _ = run_real_loop(judge, corrector, config, 12.0, hypotheses=source,
                                      moved=(0.05, lambda xyz, rgb: (xyz + offset, rgb)))
    assert status.failure == "" and status.mode == Mode.DONE, status.timeline
    looks = [e for e in log if e.get("check") == "look"]
    assert [e["hypothesis"] for e in looks] == [1, 2, 3] and "after drop 1" in looks[0]["reason"], looks
    assert corrector.calls == [] and [n for n, _ in source.calls] == [1, 2, 3]
    assert status.regrasps == 3  # K = 3 switches; the last hypothesis's lift goes on
    xyz, rgb = box_cloud(n=256, seed=1, centre=[0.0, 0.0, 0.05])
    moved = point_cloud_to_numpy(numpy_to_point_cloud(xyz + offset, rgb))[0]
    expected = HeuristicGraspProposer(table_top_z=0.0).propose(moved).p + [0.0, 0.0, 3 * source.step]
    np.testing.assert_allclose(status.target.p, expected, atol=1e-6)
    with pytest.raises(ValueError, match="switch_after_drops must be >= 0"):
        RefinementConfig(switch_after_drops=-1)
    with pytest.raises(ValueError, match="needs a look again"):
        RefinementConfig(switch_after_drops=1)
    with pytest.raises(ValueError, match="needs a HypothesisSource"):
        GraspRefinement(RecordingJudge(), ShiftCorrector(), config, mapping_radius=RADIUS)


def test_the_switch_needs_a_look_and_a_hypothesis_source():
    with pytest.raises(ValueError, match="needs a look again"):
        RefinementConfig(switch_after_rejections=2, lift_check=True)
    with pytest.raises(ValueError, match="switch_after_rejections must be >= 0"):
        RefinementConfig(switch_after_rejections=-1)
    with pytest.raises(ValueError, match="needs a HypothesisSource"):
        GraspRefinement(RecordingJudge(), ShiftCorrector(), _switch_config(), mapping_radius=RADIUS)
    # Off (the default), a rejected grasp is corrected to the end: the paper's loop.
    _, log, _, _ = run_real_loop(RecordingJudge(0.1), ShiftCorrector(), RefinementConfig(max_iterations=3), 4.0)
    assert [e["action"] for e in log] == ["regrasp"] * 3 + ["lift"]


def test_prelift_entry_and_config():
    s = SequencerStatus(timeline=[("settle", 0.1), ("pre_lift", 0.2)], regrasps=0)
    assert prelift_entry(s) == (0, 1)
    cfg = yaml_load_typed(schema=RefinementConfig, data="tau: 0.6\nmax_iterations: 3\ncorrection_target: state\n")
    assert cfg.tau == 0.6 and cfg.max_iterations == 3 and cfg.correction_target == "state"
    for bad in (dict(tau=1.5), dict(max_iterations=-1), dict(period=0.0), dict(correction_target="x"),
                dict(lift_check_min_pads=0), dict(lift_check_min_intensity=0.0), dict(lift_check_regrasp="look")):
        with pytest.raises(ValueError):
            RefinementConfig(**bad)
    for bad in (dict(look_time=0.0), dict(look_position=[0.0, 0.45])):
        with pytest.raises(ValueError, match="look_"):
            SequencerConfig(**bad)
    from adadex_drake.eval.episode import PARK_POSITION_W
    np.testing.assert_array_equal(SequencerConfig().look_position, PARK_POSITION_W)  # out of the cameras' view
    s = SequencerStatus(timeline=[("pre_lift", 0.2), ("lift", 0.21), ("release", 0.6)], regrasps=1)
    assert prelift_entry(s, Mode.LIFT) == (1, 1)
    with pytest.raises(TypeError, match="neither a Judge"):
        GraspRefinement(object(), ShiftCorrector())


def test_visuo_tactile_in_c_matches_the_system():
    xyz, rgb = box_cloud()
    system = GraspClassifierSystem(RecordingJudge(), mapping_radius=RADIUS)
    ctx = system.CreateDefaultContext()
    fix_visuo_tactile(system, ctx, xyz, rgb)
    obs = system.observation(ctx)
    in_contact, intensity, points = touch(xyz)
    direct = visuo_tactile_in_C(xyz, rgb, in_contact, intensity, points, hand_cloud(), measured_state(), RADIUS)
    np.testing.assert_array_equal(obs.p_vt, direct.p_vt)
    np.testing.assert_array_equal(obs.hand_cloud, direct.hand_cloud)


def test_learned_proposer_plugs_into_the_pipeline():
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import PARK_POSITION_W

    proposer = LearnedGraspProposer(tiny_contact_map(), tiny_pose_generator())
    pipeline = MakeGraspPipeline(load_scenario(), proposer=proposer)
    ctx = pipeline.diagram.CreateDefaultContext()
    st = pipeline.station_context(ctx)
    pipeline.station.place_object(st, np.random.default_rng(0))
    pipeline.station.hand.set_hand_state(pipeline.station.plant_context(st),
                                         HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22)))
    s = proposer.GetOutputPort("target_grasp").Eval(proposer.GetMyContextFromRoot(ctx))
    assert_valid_state(s)
    xyz, _ = point_cloud_to_numpy(pipeline.station.GetOutputPort("object.point_cloud").Eval(st))
    assert len(xyz) > 100 and proposer.GetOutputPort("proposal.error").Eval(proposer.GetMyContextFromRoot(ctx)) == ""


def test_abstract_state_clones_are_independent_and_share_only_what_never_changes():
    """Drake deep-copies the refinement's and the sequencer's memory at every update; the copies share the
    immutable parts (HandStates, the latched cloud, appended entries) and nothing that an update changes."""
    import copy

    from adadex_drake.systems.grasp_refinement import RefinementMemory, _SharedCloud
    from adadex_drake.systems.grasp_sequencer import SequencerStatus, _Memory
    s = measured_state()
    assert copy.deepcopy(s) is s and not s.j.flags.writeable  # immutable, so shared
    with pytest.raises(ValueError):
        s.j[0] = 1.0
    status = SequencerStatus(timeline=[("reach", 0.0)], target=s)
    memory = _Memory(status=status, queue=[])
    clone = copy.deepcopy(memory)
    clone.status.timeline.append(("approach", 1.0))
    clone.status.regrasps = 3
    clone.queue.append("segment")
    assert status.timeline == [("reach", 0.0)] and status.regrasps == 0 and memory.queue == []
    assert clone.status.target is s
    xyz, rgb = box_cloud()
    mem = RefinementMemory(probabilities=[0.2], log=[{"y": 0.2}], cloud=_SharedCloud((xyz, rgb)))
    twin = copy.deepcopy(mem)
    twin.probabilities.append(0.9)
    twin.log.append({"y": 0.9})
    twin.iteration = 1
    assert mem.probabilities == [0.2] and len(mem.log) == 1 and mem.iteration == 0
    assert twin.cloud is mem.cloud and not mem.cloud[0].flags.writeable
    np.testing.assert_array_equal(mem.cloud[0], xyz)
