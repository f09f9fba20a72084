"""The grasp-conditioned contact map as a system: a diagram with a fixed cloud and grasp, a missing grasp,
and the learned proposer exporting the chosen grasp's predicted map (shipped weights)."""

import numpy as np
import pytest
import torch
import trimesh
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.models.contact_map import ContactMapModel
from adadex_drake.models.pretrained import load_grasp_contact_map, load_models
from adadex_drake.objects import get_object
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer
from adadex_drake.planning.map_grasp import MapGraspConfig
from adadex_drake.systems.grasp_contact_map import GraspContactMapSystem
from adadex_drake.systems.grasp_pose_generator import LearnedGraspProposer
from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, state_to_C
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scene():
    """A box's surface cloud on the table (W, m; no underside) and the heuristic's grasp on it."""
    mesh = get_object("box_01").mesh
    pts, _ = trimesh.sample.sample_surface_even(mesh, 1024, seed=0)
    pts = pts[pts[:, 2] > mesh.bounds[0, 2] + 1e-3] - [0.0, 0.0, mesh.bounds[0, 2]]
    return pts, HeuristicGraspProposer(table_top_z=0.0).propose(pts)


@pytest.fixture(scope="module")
def shipped():
    return load_models(names=("cmap", "pose"))


def _diagram(system):
    builder = DiagramBuilder()
    builder.AddSystem(system)
    return builder.Build()


def _context(diagram, system, cloud, grasp):
    """A new context of the diagram with the system's inputs fixed."""
    ctx = system.GetMyContextFromRoot(diagram.CreateDefaultContext())
    system.get_point_cloud_input_port().FixValue(ctx, cloud)
    system.get_grasp_input_port().FixValue(ctx, grasp)
    return ctx


def test_the_system_predicts_the_touch_of_the_grasp_in_the_cloud_frame(scene):
    """Fixed cloud and grasp: the labels are the model's on the cloud and grasp in frame C (the cloud's
    centroid), the shipped model labels a thumb-opposition grasp's thumb and a finger on the box, and a
    missing grasp gives an unlabelled map with the reason."""
    pts, grasp = scene
    model = load_grasp_contact_map()
    system = GraspContactMapSystem(model)
    diagram = _diagram(system)
    cloud = numpy_to_point_cloud(pts)
    ctx = _context(diagram, system, cloud, grasp.to_vector())
    labels = system.get_labels_output_port().Eval(ctx)
    probs = system.get_probabilities_output_port().Eval(ctx)
    assert system.get_error_output_port().Eval(ctx) == ""
    assert labels.shape == (len(pts),) and probs.shape == (len(pts), 7)
    xyz, rgb = point_cloud_to_numpy(cloud)
    rgb = np.full_like(xyz, 0.5) if rgb is None else rgb
    p_WC = cloud_frame(xyz)
    p_obj = torch.as_tensor(np.concatenate([cloud_to_C(xyz, p_WC), rgb], 1), dtype=torch.float32)[None]
    s_C = torch.as_tensor(state_to_C(grasp, p_WC).to_vector(), dtype=torch.float32)[None]
    np.testing.assert_array_equal(labels, model.predict(p_obj, s_C)[0][0].numpy())
    touched = set(np.unique(labels[labels > 0]).tolist())
    assert 5 in touched and touched & {1, 2, 3}, touched  # the thumb against a finger
    # Another context: the box and the hand moved 10 cm together: the same map; the first context keeps its.
    moved = _context(diagram, system, numpy_to_point_cloud(pts + [0.1, 0.0, 0.0]),
                     state_to_C(grasp, -np.array([0.1, 0.0, 0.0])).to_vector())
    assert np.mean(system.get_labels_output_port().Eval(moved) == labels) > 0.99
    np.testing.assert_array_equal(system.get_labels_output_port().Eval(ctx), labels)
    nan = _context(diagram, system, cloud, np.full(29, np.nan))
    assert np.all(system.get_labels_output_port().Eval(nan) == 0)
    assert len(system.get_labels_output_port().Eval(nan)) == len(pts)
    assert "no grasp" in system.get_error_output_port().Eval(nan)
    with pytest.raises(ValueError, match="grasp-conditioned"):
        GraspContactMapSystem(ContactMapModel())


def test_the_learned_proposer_exports_the_chosen_grasps_predicted_map(scene, shipped):
    """With the grasp-conditioned model the proposer's contact_map.labels is that model's map at the chosen
    grasp (target_grasp); the grasp itself is the decoder's, with or without it."""
    pts, _ = scene
    gcm = load_grasp_contact_map()
    cfg = MapGraspConfig()
    outputs = []
    for extra in (None, gcm):
        proposer = LearnedGraspProposer(shipped.contact_map, shipped.pose, decoder=cfg, table_top_z=0.0,
                                        grasp_contact_map_model=extra)
        ctx = proposer.CreateDefaultContext()
        proposer.GetInputPort("object.point_cloud").FixValue(ctx, numpy_to_point_cloud(pts))
        outputs.append((proposer.GetOutputPort("target_grasp").Eval(ctx).copy(),
                        proposer.GetOutputPort("contact_map.labels").Eval(ctx).copy()))
    (target0, labels0), (target1, labels1) = outputs
    np.testing.assert_array_equal(target0, target1)
    alone = GraspContactMapSystem(gcm)
    xyz, rgb = point_cloud_to_numpy(numpy_to_point_cloud(pts))
    expected, _ = alone.predict(xyz, np.full_like(xyz, 0.5) if rgb is None else rgb, target1)
    np.testing.assert_array_equal(labels1, expected)
    assert labels0.shape == labels1.shape == (len(pts),)
