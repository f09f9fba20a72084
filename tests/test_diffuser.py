"""The DexDiffuser baselines: BPS encoding, tactile vector, diffuser and evaluator models, the proposer system,
the VT judge / corrector, the training config and the methods built from the shipped weights."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource

from adadex_drake.eval.baselines import pads_in_contact
from adadex_drake.eval.diffuser_baseline import DiffuserGraspProposer, EvaluatorGradientCorrector, EvaluatorJudge
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.models.bps import TACTILE_DIM, basis_points, bps_encode, bps_encode_numpy, tactile_features
from adadex_drake.models.checkpoints import CheckpointError, load_checkpoint, save_checkpoint
from adadex_drake.models.diffuser import BPSGraspDiffuser, BPSGraspEvaluator
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS

torch.set_num_threads(1)
SPEC = shadow_hand_spec()
TINY_DIFFUSER = dict(num_basis=32, cond_dim=32, cond_widths=[32], hidden=32, num_blocks=1, time_dim=16)
TINY_EVALUATOR = dict(num_basis=32, widths=[32])


def _box_cloud(n=300, half=(0.03, 0.02, 0.05), seed=0):
    """Points on the surface of a box centred on C's origin (m)."""
    rng = np.random.default_rng(seed)
    p = rng.uniform(-1, 1, (n, 3)) * np.asarray(half)
    axis = rng.integers(0, 3, n)
    p[np.arange(n), axis] = np.sign(rng.uniform(-1, 1, n)) * np.asarray(half)[axis]
    return p.astype(np.float32)


def _grasp(rng):
    q = rng.normal(size=4)
    j = rng.uniform(SPEC.lower_limits(), SPEC.upper_limits())
    return HandState(rng.normal(0, 0.05, 3), q, j).to_vector().astype(np.float32)


# ---- BPS and the tactile vector -------------------------------------------------------------------------
def test_bps_shape_order_invariance_and_hand_computed_distances():
    basis = basis_points(256, 0.15, 0)
    assert basis.shape == (256, 3) and np.all(np.linalg.norm(basis, axis=1) <= 0.15 + 1e-6)
    np.testing.assert_array_equal(basis, basis_points(256, 0.15, 0))  # seeded: the same basis every time
    cloud = torch.from_numpy(_box_cloud())
    f = bps_encode(cloud[None], torch.from_numpy(basis))
    assert f.shape == (1, 256)
    perm = torch.randperm(len(cloud), generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(bps_encode(cloud[perm][None], torch.from_numpy(basis)), f)
    np.testing.assert_allclose(bps_encode_numpy(cloud.numpy(), basis), f[0].numpy(), atol=1e-6)
    # Two basis points, three cloud points: distances by hand.
    b = torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    x = torch.tensor([[0.03, 0.04, 0.0], [0.1, 0.0, 0.02], [-0.2, 0.0, 0.0]])
    torch.testing.assert_close(bps_encode(x, b), torch.tensor([0.05, 0.02]))


def test_bps_rejects_empty_and_nan_clouds():
    basis = torch.from_numpy(basis_points(8))
    with pytest.raises(ValueError, match="empty"):
        bps_encode(torch.zeros(0, 3), basis)
    bad = torch.zeros(5, 3)
    bad[2, 1] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        bps_encode(bad, basis)


def test_tactile_features_recover_intensity_contact_and_location_from_p_vt():
    p = np.zeros((6, 13), dtype=np.float32)
    p[:, :3] = [[0.01, 0, 0], [0.03, 0, 0], [0, 0.02, 0], [0, 0, 0.05], [0.1, 0.1, 0.1], [0, 0, 0]]
    c = np.array([0.5, 0.0, 0.0, 0.0, 0.8, 0.0], dtype=np.float32)
    p[[0, 1], 6] = 1  # FF on two points
    p[2, 6] = 5  # thumb on one
    p[[0, 1, 2], 7:13] = c
    f = tactile_features(torch.from_numpy(p)).numpy()
    assert f.shape == (TACTILE_DIM,)
    np.testing.assert_allclose(f[:6], c)
    np.testing.assert_array_equal(f[6:12], pads_in_contact(p).astype(np.float32))
    np.testing.assert_array_equal(f[6:12], [1, 0, 0, 0, 1, 0])
    pts = f[12:].reshape(6, 3)
    np.testing.assert_allclose(pts[0], [0.02, 0, 0], atol=1e-7)  # centroid of the FF points
    np.testing.assert_allclose(pts[4], [0, 0.02, 0], atol=1e-7)
    assert np.all(pts[[1, 2, 3, 5]] == 0)


# ---- models -----------------------------------------------------------------------------------------------
def test_diffuser_overfits_a_tiny_batch_and_seeded_sampling_is_deterministic():
    torch.manual_seed(0)
    rng = np.random.default_rng(0)
    clouds = torch.stack([torch.from_numpy(_box_cloud(200, half, seed=i)) for i, half in
                          enumerate([(0.02, 0.02, 0.02), (0.06, 0.01, 0.01), (0.01, 0.05, 0.03)])])
    targets = torch.from_numpy(np.stack([_grasp(rng) for _ in range(3)]))
    model = BPSGraspDiffuser(**TINY_DIFFUSER)
    model.set_position_stats(targets[:, :3].mean(0), targets[:, :3].std(0))
    bps = model.encode_cloud(clouds)
    batch = {"bps": bps.repeat(16, 1), "target": targets.repeat(16, 1)}
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    first = None
    for _ in range(400):
        loss, _ = model.loss(batch)
        first = float(loss.detach()) if first is None else first
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    assert float(model.loss(batch)[0].detach()) < 0.2 * first
    s = model.sample(bps, 4, generator=torch.Generator().manual_seed(3))
    assert s.shape == (3, 4, 29)
    torch.testing.assert_close(s, model.sample(bps, 4, generator=torch.Generator().manual_seed(3)))
    assert not torch.allclose(s, model.sample(bps, 4, generator=torch.Generator().manual_seed(4)))
    torch.testing.assert_close(s[..., 3:7].norm(dim=-1), torch.ones(3, 4))
    # Each cloud's samples land on its own grasp (much nearer than the other clouds' grasps).
    x, goal = model.grasp_to_x(s), model.grasp_to_x(targets)
    d = (x[:, :, None] - goal[None, None]).norm(dim=-1).mean(1)  # (cloud, target)
    assert torch.all(d.diagonal() < 0.5 * d.masked_fill(torch.eye(3, dtype=bool), float("inf")).amin(1))


def test_evaluator_save_load_gives_identical_outputs_and_a_mismatched_checkpoint_is_rejected(tmp_path):
    torch.manual_seed(0)
    model = BPSGraspEvaluator(tactile=True, state_input="state", **TINY_EVALUATOR).eval()
    model.set_position_stats([0.01, 0.0, 0.02], [0.05, 0.06, 0.07])
    rng = np.random.default_rng(1)
    bps = model.encode_cloud(torch.from_numpy(_box_cloud())[None]).expand(4, -1)
    s = torch.from_numpy(np.stack([_grasp(rng) for _ in range(4)]))
    touch = torch.rand(4, TACTILE_DIM, generator=torch.Generator().manual_seed(0))
    path = save_checkpoint(model, tmp_path / "ev")
    loaded = load_checkpoint(path, expected_kind="diffuser_evaluator", num_points=1024)
    torch.testing.assert_close(loaded(bps, s, touch), model(bps, s, touch), rtol=0, atol=0)
    assert loaded.config["state_input"] == "state" and loaded.tactile
    with pytest.raises(CheckpointError, match="expected 'diffuser'"):
        load_checkpoint(path, expected_kind="diffuser")
    meta = json.loads(path.read_text())
    meta["model_config"]["tactile"] = False  # a JSON that does not describe these weights
    meta["feature_layout"].pop("tactile")
    path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(path, expected_kind="diffuser_evaluator")
    with pytest.raises(ValueError, match="reads touch"):
        model(bps, s)


# ---- the proposer system, judge and corrector -------------------------------------------------------------
def _tiny_models():
    torch.manual_seed(0)
    diffuser = BPSGraspDiffuser(**TINY_DIFFUSER)
    diffuser.set_position_stats([0.0, 0.0, 0.08], [0.05, 0.05, 0.05])
    evaluator = BPSGraspEvaluator(**TINY_EVALUATOR)
    vt = BPSGraspEvaluator(tactile=True, state_input="state", **TINY_EVALUATOR)
    return diffuser.eval(), evaluator.eval(), vt.eval()


def _point_cloud(xyz_W: np.ndarray) -> PointCloud:
    pc = PointCloud(len(xyz_W), XYZ_RGB_FIELDS)
    pc.mutable_xyzs()[:] = xyz_W.T
    pc.mutable_rgbs()[:] = 128
    return pc


def test_proposer_in_a_diagram_outputs_a_valid_world_grasp():
    diffuser, evaluator, _ = _tiny_models()
    offset = np.array([0.4, -0.1, 0.75])
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantValueSource(AbstractValue.Make(_point_cloud(_box_cloud() + offset))))
    proposer = builder.AddNamedSystem("proposer", DiffuserGraspProposer(diffuser, evaluator, num_samples=8, seed=2))
    builder.Connect(source.get_output_port(), proposer.get_point_cloud_input_port())
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    pc = proposer.GetMyContextFromRoot(context)
    s = proposer.get_target_output_port().Eval(pc)
    cands = proposer.get_candidates_output_port().Eval(pc)
    scores = proposer.get_scores_output_port().Eval(pc)
    assert proposer.get_error_output_port().Eval(pc) == "" and s.shape == (29,) and np.all(np.isfinite(s))
    assert np.linalg.norm(s[3:7]) == pytest.approx(1.0, abs=1e-6)
    assert np.all(s[7:] >= SPEC.lower_limits() - 1e-9) and np.all(s[7:] <= SPEC.upper_limits() + 1e-9)
    assert cands.shape == (8, 29) and scores.shape == (8,)
    np.testing.assert_array_equal(s, cands[int(np.argmax(scores))])
    # The grasp is proposed in C (the cloud's centroid) and returned in W: near the object, not the origin.
    assert np.linalg.norm(s[:3] - offset) < np.linalg.norm(s[:3])
    # The same cloud and seed in a fresh system give the same grasp.
    again = DiffuserGraspProposer(diffuser, evaluator, num_samples=8, seed=2)
    cands2, _, best2 = again.propose(_box_cloud().astype(np.float64) + offset)
    np.testing.assert_allclose(cands2[best2], s, atol=1e-5)  # (the Drake cloud stores float32 points)


def test_proposer_reports_an_empty_cloud_and_refuses_a_tactile_evaluator():
    diffuser, evaluator, vt = _tiny_models()
    proposer = DiffuserGraspProposer(diffuser, evaluator, num_samples=2)
    context = proposer.CreateDefaultContext()
    proposer.get_point_cloud_input_port().FixValue(context, PointCloud(0, XYZ_RGB_FIELDS))
    assert np.all(np.isnan(proposer.get_target_output_port().Eval(context)))
    assert "points" in proposer.get_error_output_port().Eval(context)
    with pytest.raises(ValueError, match="vision-only"):
        DiffuserGraspProposer(diffuser, vt)


def _p_vt(n=300):
    p = np.zeros((n, 13), dtype=np.float32)
    p[:, :3] = _box_cloud(n)
    p[:, 3:6] = 0.5
    p[:20, 6] = 5
    p[:20, 7:13] = [0, 0, 0, 0, 0.6, 0]
    return p


def test_vt_judge_and_gradient_corrector():
    _, evaluator, vt = _tiny_models()
    rng = np.random.default_rng(3)
    state = HandState.from_vector(_grasp(rng))
    target = HandState.from_vector(_grasp(rng))
    p_vt = _p_vt()
    judge = EvaluatorJudge(vt)
    y = judge.probability(p_vt, np.zeros((4, 4), np.float32), state)
    assert 0.0 <= y <= 1.0
    corrector = EvaluatorGradientCorrector(vt, steps=4, position_step=0.005, rotation_step=0.05, joint_step=0.05)
    new = corrector.propose(p_vt, np.zeros((4, 4), np.float32), state, target)
    ds, log_p = corrector.ascend(p_vt, state, target)
    assert log_p[-1] > log_p[0]  # the ascent raised the evaluator's log-probability of the measured grasp
    assert np.linalg.norm(ds[:3]) <= 4 * 0.005 + 1e-6 and np.linalg.norm(ds[3:6]) <= 4 * 0.05 + 1e-6
    assert np.all(new.j >= SPEC.lower_limits()) and np.all(new.j <= SPEC.upper_limits())
    np.testing.assert_allclose(new.p, target.p + ds[:3])  # the step moves the commanded grasp
    with pytest.raises(ValueError, match="visuo-tactile"):
        EvaluatorJudge(evaluator)
    with pytest.raises(ValueError, match="P_vt"):
        judge.probability(p_vt[:, :6], np.zeros((4, 4), np.float32), state)


# ---- training config and methods ----------------------------------------------------------------------------
def test_diffuser_train_config_defaults_and_errors(tmp_path):
    from adadex_drake.train import _parser
    from adadex_drake.training.diffuser_tasks import DiffuserTrainConfig
    from adadex_drake.training.errors import TrainingError
    from adadex_drake.training.tasks import TASKS
    cfg = DiffuserTrainConfig(model="diffuser_evaluator_vt", data="x", out=str(tmp_path), model_config="tiny")
    assert cfg.epochs > 0 and cfg.model_config["diffuser_evaluator"]["widths"] == [32]
    assert {"diffuser", "diffuser_evaluator", "diffuser_evaluator_vt"} <= set(TASKS)
    assert _parser().parse_args(["diffuser", "--data", "x", "--out", "y"]).model == "diffuser"
    with pytest.raises(TrainingError, match="ablations do not apply"):
        DiffuserTrainConfig(model="diffuser", data="x", out="y", ablation="no_tactile")
    with pytest.raises(TrainingError, match="must map"):
        DiffuserTrainConfig(model="diffuser", data="x", out="y", model_config={"pose": {}})


def test_methods_build_with_the_shipped_weights_and_missing_weights_name_the_command(tmp_path):
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.eval.methods import MethodContext, MethodError, build_method, check_method
    from adadex_drake.systems.grasp_refinement import GraspRefinement
    scenario = load_scenario()
    ctx = MethodContext(seed=3, tau=0.6, max_iterations=2, diffuser_samples=4)
    check_method("diffuser-vt", ctx)
    plain = build_method("diffuser", ctx, scenario)
    assert isinstance(plain.proposer, DiffuserGraspProposer) and plain.refinement is None
    assert plain.proposer.num_samples == 4 and plain.proposer.GetOutputPort("target_grasp").size() == 29
    vt = build_method("diffuser-vt", ctx, scenario)
    assert isinstance(vt.refinement, GraspRefinement)
    assert isinstance(vt.refinement.judge, EvaluatorJudge)
    assert isinstance(vt.refinement.corrector, EvaluatorGradientCorrector)
    assert (vt.refinement.config.tau, vt.refinement.config.max_iterations) == (0.6, 2)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MethodError, match=r"python -m adadex_drake\.train diffuser "):
        check_method("diffuser", MethodContext(weights=str(empty)))
