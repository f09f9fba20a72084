"""The decoder that fits the hand to a contact map: the point-cloud distance it sees the object through, and
the fit itself on a map made from a known grasp."""

import dataclasses

import numpy as np
import pytest
import torch
import trimesh

from adadex_drake.data.synthesis import GraspSynthesizer, SynthesisConfig
from adadex_drake.hand.state import HandState
from adadex_drake.objects import get_object
from adadex_drake.planning.cloud_sdf import CloudSDF
from adadex_drake.planning.contact_fit import ContactFitConfig, ContactMapFitter

torch.set_num_threads(1)


def test_cloud_sdf_of_a_sampled_sphere_matches_the_sphere():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.04)
    pts, _ = trimesh.sample.sample_surface_even(sphere, 1024, seed=0)
    sdf = CloudSDF(pts)
    rng = np.random.default_rng(0)
    dirs = rng.normal(size=(500, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    r = rng.uniform(0.025, 0.06, 500)
    q = dirs * r[:, None]
    d, n = sdf.query(torch.as_tensor(q, dtype=torch.float32))
    true = r - 0.04
    near = np.abs(true) < 0.01
    assert np.abs(d.numpy()[near] - true[near]).max() < 1.5e-3  # the point-set surface is the sphere's
    off = np.abs(true) > 1e-3  # (within a millimetre the tangent planes cut the curved surface)
    assert np.all(np.sign(d.numpy()[off]) == np.sign(true[off]))  # inside is negative
    assert np.all((n.numpy() * dirs).sum(axis=1) > 0.95)  # outward normals
    with pytest.raises(ValueError, match="N >= 16"):
        CloudSDF(pts[:5])
    with pytest.raises(ValueError, match="NaN"):
        CloudSDF(np.vstack([pts, [np.nan, 0, 0]]))


def test_hull_sdf_is_exact_inside_and_on_the_faces_and_fills_a_mugs_cavity():
    from adadex_drake.planning.cloud_sdf import HullSDF
    box = trimesh.creation.box((0.06, 0.04, 0.10))
    pts, _ = trimesh.sample.sample_surface_even(box, 1024, seed=0)
    hull = HullSDF(pts)
    q = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.06], [0.02, 0.0, 0.0], [0.05, 0.0, 0.0]])
    d, n = hull.query(q)
    np.testing.assert_allclose(d.numpy(), [-0.02, 0.01, -0.01, 0.02], atol=1e-3)
    np.testing.assert_allclose(n.numpy()[1], [0, 0, 1], atol=1e-6)
    mug = get_object("mug_00").mesh
    inside_cup = mug.bounds.mean(axis=0) + [0, 0, 0.2 * (mug.bounds[1, 2] - mug.bounds[0, 2])]
    assert float(HullSDF(mug.vertices).query(torch.as_tensor(inside_cup[None], dtype=torch.float32))[0]) < 0
    with pytest.raises(ValueError, match="flat"):
        HullSDF(np.c_[np.random.default_rng(0).uniform(size=(100, 2)), np.zeros(100)])


@pytest.fixture(scope="module")
def known_grasp():
    """A box's cloud, a synthesized grasp on it, and the contact map that grasp's pads leave (points
    within 1 cm of a touching pad get its id)."""
    mesh = get_object("box_00").mesh
    synth = GraspSynthesizer(config=SynthesisConfig(num_steps=150)).synthesize(mesh, 8, seed=0,
                                                                               table_z=float(mesh.bounds[0, 2]))
    best = int(np.argmin(np.where(synth.valid, synth.energy, np.inf)))
    state = synth.states[best]
    cloud, _ = trimesh.sample.sample_surface_even(mesh, 1024, seed=1)
    fitter = ContactMapFitter(config=ContactFitConfig(synthesis=SynthesisConfig(
        num_steps=120, step_size=0.003, step_size_final=0.0003, temperature=0.3, temperature_final=0.01,
        noise_scale=0.2), particles_per_guess=4))
    pads, _ = fitter.kin.pad_poses(torch.as_tensor(state[None], dtype=torch.float32))
    pads = pads[0].numpy()
    labels = np.zeros(len(cloud), dtype=np.int64)
    for k in np.flatnonzero(synth.contact_pads[best]) + 1:
        labels[np.linalg.norm(cloud - pads[k - 1], axis=1) < 0.01] = k
    return mesh, cloud, labels, state, fitter


def test_the_fit_draws_the_pads_to_their_regions_from_a_perturbed_start(known_grasp):
    mesh, cloud, labels, state, fitter = known_grasp
    table_z = float(mesh.bounds[0, 2])
    s = HandState.from_vector(state)
    start = HandState(s.p + np.array([0.02, -0.015, 0.01]), s.q, s.j + 0.1).clamped()
    fit = fitter.fit(cloud, labels, start.to_vector()[None], table_z=table_z, seed=3)
    pads = np.flatnonzero(fit.pads)
    assert set(pads + 1) == set(np.unique(labels[labels > 0]))
    assert fit.states.shape == (4, 29) and np.all(np.diff(fit.energy) >= 0)  # ranked, best first
    p, _ = fitter.kin.pad_poses(torch.as_tensor(fit.states[:1], dtype=torch.float32))
    err = np.linalg.norm(p[0].numpy()[pads] - fit.centroids[pads], axis=1)
    assert err.max() < 0.01, err  # every touching pad within 1 cm of its region's centre
    p0, _ = fitter.kin.pad_poses(torch.as_tensor(start.to_vector()[None], dtype=torch.float32))
    err0 = np.linalg.norm(p0[0].numpy()[pads] - fit.centroids[pads], axis=1)
    assert err.mean() < 0.5 * err0.mean()
    assert fit.terms["penetration"][0] < 0.005 and fit.terms["table"][0] == 0.0
    # Same inputs and seed, same grasps.
    again = fitter.fit(cloud, labels, start.to_vector()[None], table_z=table_z, seed=3)
    np.testing.assert_array_equal(again.states, fit.states)


def test_the_fit_refuses_an_empty_or_mismatched_map(known_grasp):
    _, cloud, labels, state, fitter = known_grasp
    with pytest.raises(ValueError, match="labels no pad region"):
        fitter.fit(cloud, np.zeros(len(cloud), dtype=int), state[None])
    with pytest.raises(ValueError, match="5 labels for 1024 cloud points"):
        fitter.fit(cloud, labels[:5], state[None])
    with pytest.raises(ValueError, match="particles_per_guess"):
        dataclasses.replace(ContactFitConfig(), particles_per_guess=0).validate()
