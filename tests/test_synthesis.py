"""Differentiable grasp synthesis: energy descent, candidate quality, determinism, limits, bad input."""

import math

import numpy as np
import pytest
import torch
import trimesh
from pydrake.common.yaml import yaml_load_typed

from adadex_drake.data.synthesis import (
    TERM_NAMES,
    GraspSynthesizer,
    ObjectSDF,
    SynthesisConfig,
    joint_angle_entropy,
    wrench_residual,
)
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.torch_kinematics import TorchHandKinematics
from adadex_drake.objects.procedural import make_object
from adadex_drake.systems.hand_point_cloud import sample_hand_surface

torch.set_num_threads(1)

NUM = 16


@pytest.fixture(scope="module")
def box():
    # A 6 x 5 x 8 cm box: hand-sized, like the data engine's box category.
    return make_object("box", 0, size=(0.06, 0.05, 0.08))


@pytest.fixture(scope="module")
def result(box):
    return GraspSynthesizer().synthesize(box.mesh, NUM, seed=3, table_z=box.bottom_z)


def test_result_layout(result):
    assert result.states.shape == (NUM, 29) and result.states.dtype == np.float64
    for name in ("energy", "penetration", "contact_distance", "table_clearance", "valid"):
        assert getattr(result, name).shape == (NUM,), name
    assert result.contact_pads.shape == (NUM, 6) and result.contact_pads.dtype == bool
    assert result.energy_history.shape == (SynthesisConfig().num_steps,)
    assert set(result.terms) == set(TERM_NAMES)
    assert all(v.shape == (NUM,) for v in result.terms.values())
    # The filter's verdict is its thresholds applied to the reported measures.
    cfg = SynthesisConfig()
    np.testing.assert_array_equal(result.valid, (result.contact_distance <= cfg.valid_contact_distance)
                                  & (result.penetration <= cfg.valid_penetration) & (result.table_clearance >= 0.0))
    # Contacts: the thumb always, at least one finger.
    assert np.all(result.contact_pads[:, 4])
    assert np.all(result.contact_pads[:, :4].any(axis=1))


def test_energy_decreases_and_candidates_touch_without_penetrating(result):
    h = result.energy_history
    assert h[-1] < 0.5 * h[0]
    assert np.all(np.isfinite(h))
    touching = (result.contact_distance < 0.01) & (result.penetration < 0.005)
    assert touching.mean() >= 0.6, (result.contact_distance, result.penetration)
    assert np.median(result.contact_distance) < 0.005


def test_chosen_pads_touch_the_mesh(result, box):
    """Independent of the synthesizer's own distances: dense hand samples on the pad's link against
    trimesh's exact closest-point distance."""
    spec = shadow_hand_spec()
    kin = TorchHandKinematics(spec, dtype=torch.float64)
    samples = sample_hand_surface(spec, 4000, seed=0)
    pts, _ = kin.surface_points(torch.as_tensor(result.states), samples)
    assert result.pad_distance.shape == (NUM, 6)
    m = result.contact_pads
    np.testing.assert_allclose(result.contact_distance, (np.abs(result.pad_distance) * m).sum(1) / m.sum(1))
    touching = (np.abs(result.pad_distance) < 0.003) & m
    assert touching.sum() >= 2 * NUM
    for i, pad in zip(*np.nonzero(touching)):
        on_link = samples.link_index == kin.link_index(spec.pads[pad].link)
        _, d, _ = trimesh.proximity.closest_point(box.mesh, pts[i][on_link].numpy())
        # 4000 samples leave ~3-4 mm between neighbouring points on a fingertip.
        assert d.min() < 0.003 + 0.004, (i, pad, d.min())


def test_states_respect_joint_limits_quaternions_and_the_table(result, box):
    spec = shadow_hand_spec()
    j = result.states[:, 7:]
    assert np.all(j >= spec.lower_limits()) and np.all(j <= spec.upper_limits())
    q = result.states[:, 3:7]
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    assert np.all(q[:, 0] >= 0.0)
    kin = TorchHandKinematics(spec, dtype=torch.float64)
    sup, r = kin.support_points(torch.as_tensor(result.states))
    lowest = (sup[..., 2] - r).amin(-1).numpy()
    # The support points are the primitives' exact extremes: the whole hand is above the table plane.
    assert np.all(lowest >= box.bottom_z - 1e-6)
    np.testing.assert_allclose(result.table_clearance, lowest - box.bottom_z, atol=1e-5)
    # The clearance term keeps most candidates ~5 mm above it.
    assert np.median(lowest - box.bottom_z) >= 0.004


def test_deterministic_for_a_seed(box):
    cfg = SynthesisConfig(num_steps=25)
    a = GraspSynthesizer(config=cfg).synthesize(box.mesh, 4, seed=11, table_z=box.bottom_z)
    b = GraspSynthesizer(config=cfg).synthesize(box.mesh, 4, seed=11, table_z=box.bottom_z)
    c = GraspSynthesizer(config=cfg).synthesize(box.mesh, 4, seed=12, table_z=box.bottom_z)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.energy_history, b.energy_history)
    np.testing.assert_array_equal(a.contact_pads, b.contact_pads)
    assert not np.allclose(a.states, c.states)


def test_without_a_table(box):
    r = GraspSynthesizer(config=SynthesisConfig(num_steps=10)).synthesize(box.mesh, 3, seed=0)
    assert np.all(np.isinf(r.table_clearance)) and np.all(r.terms["table"] == 0.0)


def test_sdf_matches_exact_distances(box):
    sdf = ObjectSDF(box.mesh, resolution=0.003, margin=0.04, dtype=torch.float64)
    rng = np.random.default_rng(0)
    surface, face = trimesh.sample.sample_surface(box.mesh, 200, seed=1)
    offsets = rng.uniform(-0.01, 0.03, (200, 1))
    pts = surface + offsets * box.mesh.face_normals[face]
    d, n = sdf.query(torch.as_tensor(pts))
    exact = sdf.exact(pts)
    # Trilinear interpolation is exact on flat faces; near edges and corners it rounds off by < 1 mm.
    assert np.percentile(np.abs(d.numpy() - exact), 90) < 2e-4
    assert np.abs(d.numpy() - exact).max() < 2e-3
    assert np.all(np.sign(exact[np.abs(exact) > 0.002]) == np.sign(d.numpy()[np.abs(exact) > 0.002]))
    # The normal is the outward face normal away from edges.
    far = np.abs(offsets[:, 0]) > 0.002
    cos = (n.numpy()[far] * box.mesh.face_normals[face][far]).sum(axis=1)
    assert np.median(cos) > 0.99
    # Outside the grid the distance keeps growing.
    out, _ = sdf.query(torch.tensor([[0.5, 0.0, 0.0], [0.6, 0.0, 0.0]], dtype=torch.float64))
    assert out[1] - out[0] == pytest.approx(0.1, abs=1e-9)


def test_wrench_residual_hand_cases():
    x = torch.tensor([[[0.03, 0.0, 0.01], [-0.03, 0.0, 0.0], [0.03, 0.0, -0.01]]])
    n_in = torch.tensor([[[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]]])
    # A thumb against two fingers balances (DFC's ||Gc|| with unit forces would give 1); a finger pair
    # off the thumb's line of action leaves a torque.
    assert float(wrench_residual(x, n_in, torch.tensor([[True, True, False]]))) > 0.05
    assert float(wrench_residual(x, n_in, torch.tensor([[True, True, True]]))) < 1e-3
    pair = torch.tensor([[[0.03, 0.0, 0.0], [-0.03, 0.0, 0.0]]])
    assert float(wrench_residual(pair, n_in[:, :2], torch.tensor([[True, True]]))) < 1e-6
    same = torch.tensor([[[-1.0, 0.0, 0.0]] * 3])
    assert float(wrench_residual(x, same, torch.tensor([[True, True, True]]))) == pytest.approx(1.0, abs=1e-3)
    # Differentiable w.r.t. the contacts (the inner force allocation is held at its minimiser).
    xs = x.clone().requires_grad_(True)
    (g,) = torch.autograd.grad(wrench_residual(xs, n_in, torch.tensor([[True, True, False]])).sum(), xs)
    assert torch.all(torch.isfinite(g)) and float(g.abs().sum()) > 0


def test_joint_angle_entropy_hand_computed_cases():
    spec = shadow_hand_spec()
    lo, hi = spec.lower_limits(), spec.upper_limits()
    centres = (np.arange(100) + 0.5) / 100.0
    uniform = lo + centres[:, None] * (hi - lo)  # one sample in each of the 100 bins of every joint
    assert joint_angle_entropy(uniform, spec) == pytest.approx(math.log(100.0))
    constant = np.tile(0.5 * (lo + hi), (50, 1))
    assert joint_angle_entropy(constant, spec) == pytest.approx(0.0)
    two = np.concatenate([np.tile(lo, (10, 1)), np.tile(hi, (10, 1))])  # edges land in the edge bins
    assert joint_angle_entropy(two, spec) == pytest.approx(math.log(2.0))
    states = np.concatenate([np.zeros((100, 7)), uniform], axis=1)
    assert joint_angle_entropy(states, spec) == pytest.approx(math.log(100.0))
    with pytest.raises(ValueError, match="joint angles"):
        joint_angle_entropy(np.zeros((5, 21)), spec)
    with pytest.raises(ValueError):
        joint_angle_entropy(np.zeros((0, 22)), spec)


def test_bad_input_is_rejected(box):
    synth = GraspSynthesizer(config=SynthesisConfig(num_steps=2))
    with pytest.raises(ValueError, match="empty"):
        synth.synthesize(trimesh.Trimesh(), 4, seed=0)
    open_box = trimesh.creation.box(extents=(0.05, 0.05, 0.05))
    open_box.update_faces(np.arange(len(open_box.faces)) != 0)  # drop one triangle
    with pytest.raises(ValueError, match="watertight"):
        synth.synthesize(open_box, 4, seed=0)
    with pytest.raises(ValueError, match="watertight"):
        ObjectSDF(open_box)
    for num in (0, -3):
        with pytest.raises(ValueError, match="num"):
            synth.synthesize(box.mesh, num, seed=0)
    with pytest.raises(ValueError, match="table"):
        synth.synthesize(box.mesh, 2, seed=0, table_z=1.0)
    with pytest.raises(ValueError, match="num_steps"):
        GraspSynthesizer(config=SynthesisConfig(num_steps=0))


def test_config_loads_from_yaml():
    cfg = yaml_load_typed(schema=SynthesisConfig, data="num_steps: 50\nw_distance: 80.0\ninit_roll_tries: 2\n",
                          defaults=SynthesisConfig())
    assert cfg.num_steps == 50 and cfg.w_distance == 80.0 and cfg.init_roll_tries == 2
    assert cfg.step_size == SynthesisConfig().step_size
    cfg.validate()
