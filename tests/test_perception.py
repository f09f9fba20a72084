"""Tests of the perception path: cameras -> segmented object point cloud.

The diagram tests render a 6 x 6 x 10 cm red box on a grey table with the three
``default_cameras`` (RenderEngineVtk, headless); the pure-function tests use
synthetic clouds. The whole file runs in ~10 s on 2 cores.
"""

import dataclasses

import numpy as np
import pytest
from pydrake.common.yaml import yaml_dump_typed
from pydrake.geometry import Box
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph, CoulombFriction
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.perception import PointCloudConfig, default_cameras, load_point_cloud_config
from adadex_drake.diagrams.cameras import AddObjectCameras, CameraPoseLookAt
from adadex_drake.systems.object_point_cloud import ObjectPointCloudExtractor, extract_object_cloud
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy

TABLE_TOP_Z = 0.0
BOX_SIZE = np.array([0.06, 0.06, 0.10])
BOX_RGBA = np.array([0.8, 0.1, 0.1, 1.0])
# Box resting on the table, slightly off-centre and yawed so that no face is
# aligned with a camera or the world axes.
X_WBox = RigidTransform(RollPitchYaw(0.0, 0.0, 0.3), [0.01, -0.005, TABLE_TOP_Z + BOX_SIZE[2] / 2])
TARGET_W = [0.0, 0.0, TABLE_TOP_Z + 0.05]


# ----------------------------------------------------------------------------
# Helpers
# ----------------------------------------------------------------------------

def box_signed_distance(p_WQ: np.ndarray, X_WB: RigidTransform, size: np.ndarray) -> np.ndarray:
    """Signed distance (m) from points in W to the box surface (< 0 inside)."""
    p_BQ = (X_WB.inverse().GetAsMatrix4() @ np.c_[p_WQ, np.ones(len(p_WQ))].T)[:3].T
    q = np.abs(p_BQ) - size / 2
    outside = np.linalg.norm(np.maximum(q, 0.0), axis=1)
    inside = np.minimum(q.max(axis=1), 0.0)
    return outside + inside


def box_face_counts(p_WQ: np.ndarray, X_WB: RigidTransform, size: np.ndarray) -> dict:
    """Points per box face ("+x", "-x", "+y", "-y", "+z", "-z"), by nearest face."""
    p_BQ = (X_WB.inverse().GetAsMatrix4() @ np.c_[p_WQ, np.ones(len(p_WQ))].T)[:3].T
    gap = np.abs(p_BQ) - size / 2  # ~0 on the face a point lies on.
    axis = np.argmax(gap, axis=1)
    sign = np.sign(p_BQ[np.arange(len(p_BQ)), axis])
    counts = {}
    for a, name in enumerate("xyz"):
        counts[f"+{name}"] = int(np.sum((axis == a) & (sign > 0)))
        counts[f"-{name}"] = int(np.sum((axis == a) & (sign < 0)))
    return counts


def build_scene(config: PointCloudConfig, with_box: bool = True):
    """Table (top at TABLE_TOP_Z) + optional free box + default cameras."""
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.005)
    table_size = [0.6, 0.6, 0.05]
    X_WTable = RigidTransform([0.0, 0.0, TABLE_TOP_Z - table_size[2] / 2])
    friction = CoulombFriction(0.8, 0.6)
    plant.RegisterVisualGeometry(plant.world_body(), X_WTable, Box(*table_size), "table_visual",
                                 np.array([0.5, 0.5, 0.5, 1.0]))
    plant.RegisterCollisionGeometry(plant.world_body(), X_WTable, Box(*table_size), "table_collision",
                                    friction)
    box = None
    if with_box:
        box = plant.AddRigidBody("box", SpatialInertia.SolidBoxWithMass(0.1, *BOX_SIZE))
        plant.RegisterVisualGeometry(box, RigidTransform(), Box(*BOX_SIZE), "box_visual", BOX_RGBA)
        plant.RegisterCollisionGeometry(box, RigidTransform(), Box(*BOX_SIZE), "box_collision", friction)
    plant.Finalize()
    cameras = default_cameras(TABLE_TOP_Z, TARGET_W)
    extractor, sensors = AddObjectCameras(builder, plant=plant, scene_graph=scene_graph,
                                          cameras=cameras, config=config)
    diagram = builder.Build()
    return diagram, plant, box, extractor, sensors


def evaluate_cloud(scene, time: float = 0.0):
    """Evaluates ``object.point_cloud`` in a fresh context; returns numpy arrays."""
    diagram, plant, box, extractor, _ = scene
    context = diagram.CreateDefaultContext()
    context.SetTime(time)
    if box is not None:
        plant.SetFreeBodyPose(plant.GetMyMutableContextFromRoot(context), box, X_WBox)
    pc = extractor.get_point_cloud_output_port().Eval(extractor.GetMyContextFromRoot(context))
    return point_cloud_to_numpy(pc)


@pytest.fixture(scope="module")
def box_scene():
    return build_scene(PointCloudConfig(table_top_z=TABLE_TOP_Z))


@pytest.fixture(scope="module")
def noisy_box_scene():
    return build_scene(PointCloudConfig(table_top_z=TABLE_TOP_Z, depth_noise_std=0.001, seed=7))


# ----------------------------------------------------------------------------
# Config and helpers
# ----------------------------------------------------------------------------

def test_config_loads_from_yaml_and_validates():
    config = load_point_cloud_config(data="num_points: 512\ncrop_max: [0.2, 0.2, 0.3]\n")
    assert config.num_points == 512
    assert config.crop_max == [0.2, 0.2, 0.3]
    assert config.voxel_size == PointCloudConfig().voxel_size
    assert load_point_cloud_config(data=yaml_dump_typed(config)) == config
    with pytest.raises(ValueError, match="num_points"):
        load_point_cloud_config(data="num_points: 0")
    with pytest.raises(ValueError, match="crop_min"):
        PointCloudConfig(crop_min=[0.0, 0.0, 0.5], crop_max=[0.1, 0.1, 0.4])
    with pytest.raises(ValueError, match="outlier_method"):
        PointCloudConfig(outlier_method="median")
    with pytest.raises(ValueError, match="plane_margin"):
        PointCloudConfig(table_top_z=0.35)
    # Bad values assigned after construction are caught where the config is used.
    config = PointCloudConfig()
    config.voxel_size = -1.0
    with pytest.raises(ValueError, match="voxel_size"):
        extract_object_cloud([], config)


def test_camera_pose_look_at_follows_drake_convention():
    eye, target = np.array([-0.5, 0.3, 0.4]), np.array([0.0, 0.0, 0.05])
    X_WC = CameraPoseLookAt(eye, target)
    R = X_WC.rotation().matrix()
    np.testing.assert_allclose(X_WC.translation(), eye)
    np.testing.assert_allclose(R[:, 2], (target - eye) / np.linalg.norm(target - eye), atol=1e-12)
    assert abs(R[2, 0]) < 1e-12  # Image +x is horizontal...
    assert R[2, 1] < 0  # ...and image +y (down the image) points down in W.
    with pytest.raises(ValueError, match="parallel"):
        CameraPoseLookAt([0, 0, 1], [0, 0, 0])


def test_default_cameras_look_at_target():
    cameras = default_cameras(TABLE_TOP_Z, TARGET_W)
    assert [c.name for c in cameras] == ["front_left", "front_right", "overhead"]
    for camera in cameras:
        assert (camera.width, camera.height) == (320, 240)
        assert camera.renderer_class == "RenderEngineVtk" and camera.rgb and camera.depth
        assert camera.X_PB.base_frame == "world"
        X_WC = camera.X_PB.GetDeterministicValue()
        to_target = np.asarray(TARGET_W) - X_WC.translation()
        cos = X_WC.rotation().matrix()[:, 2] @ to_target / np.linalg.norm(to_target)
        assert cos == pytest.approx(1.0)
        assert X_WC.translation()[2] > TABLE_TOP_Z


def test_point_cloud_numpy_round_trip():
    rng = np.random.default_rng(0)
    xyz, rgb = rng.uniform(-1, 1, (50, 3)), rng.uniform(0, 1, (50, 3))
    xyz_out, rgb_out = point_cloud_to_numpy(numpy_to_point_cloud(xyz, rgb))
    np.testing.assert_allclose(xyz_out, xyz, atol=1e-6)  # Drake stores float32.
    np.testing.assert_allclose(rgb_out, rgb, atol=0.5 / 255 + 1e-9)  # ... and uint8.
    assert point_cloud_to_numpy(numpy_to_point_cloud(xyz))[1] is None
    with pytest.raises(ValueError, match="shape"):
        numpy_to_point_cloud(xyz, rgb[:10])


# ----------------------------------------------------------------------------
# The pure function on synthetic data
# ----------------------------------------------------------------------------

SPHERE_CENTER = np.array([0.02, -0.01, 0.06])
SPHERE_RADIUS = 0.04


def sphere_points(rng, n, center=SPHERE_CENTER, radius=SPHERE_RADIUS):
    d = rng.standard_normal((n, 3))
    return center + radius * d / np.linalg.norm(d, axis=1, keepdims=True)


def synthetic_scene(rng):
    """Sphere on a table plane, far outliers and a small speck cluster."""
    sphere = sphere_points(rng, 30000)
    sphere = sphere[sphere[:, 2] > TABLE_TOP_Z]
    g = np.linspace(-0.3, 0.3, 241)  # 2.5 mm table grid, with 0.5 mm noise.
    table = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    table = np.c_[table, TABLE_TOP_Z + 0.0005 * rng.standard_normal(len(table))]
    outliers = np.array([[0.2, 0.2, 0.2], [-0.2, 0.1, 0.1], [0.1, -0.2, 0.3], [2.0, 0.0, 0.5],
                         [0.0, 0.0, 5.0]])
    speck = np.array([-0.15, 0.15, 0.02]) + 0.002 * rng.standard_normal((20, 3))
    invalid = np.full((10, 3), np.nan)
    xyz = np.concatenate([sphere, table, outliers, speck, invalid])
    rgb = np.zeros_like(xyz)
    rgb[: len(sphere)] = [0.1, 0.8, 0.1]
    rgb[len(sphere):] = [0.5, 0.5, 0.5]
    # Split into two "cameras"; the second one's colours as uint8.
    half = len(xyz) // 2
    return [(xyz[:half], rgb[:half]), (xyz[half:], (rgb[half:] * 255).round().astype(np.uint8))]


def test_pure_function_keeps_only_the_sphere():
    config = PointCloudConfig(table_top_z=TABLE_TOP_Z, num_points=1024)
    xyz, rgb = extract_object_cloud(synthetic_scene(np.random.default_rng(1)), config)
    assert xyz.shape == (1024, 3) and rgb.shape == (1024, 3)
    # Voxel averaging on a 4 cm sphere pulls points inward by well under 1 mm.
    radial = np.linalg.norm(xyz - SPHERE_CENTER, axis=1) - SPHERE_RADIUS
    assert np.abs(radial).max() < 0.002
    assert xyz[:, 2].min() >= TABLE_TOP_Z + config.plane_margin
    np.testing.assert_allclose(rgb, np.tile([0.1, 0.8, 0.1], (1024, 1)), atol=1e-6)
    # FPS spreads the samples: no duplicates, and they cover the sphere's extent.
    assert len(np.unique(xyz, axis=0)) == 1024
    assert np.ptp(xyz[:, 0]) > 1.8 * SPHERE_RADIUS


def test_pure_function_is_deterministic():
    config = PointCloudConfig(table_top_z=TABLE_TOP_Z, depth_noise_std=0.001, seed=3)
    clouds = synthetic_scene(np.random.default_rng(2))
    a = extract_object_cloud(clouds, config)
    b = extract_object_cloud(clouds, config)
    c = extract_object_cloud(clouds, dataclasses.replace(config, seed=4))
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert not np.array_equal(a[0], c[0])


def test_pure_function_cluster_selection():
    rng = np.random.default_rng(3)
    near = sphere_points(rng, 5000, center=[0.0, 0.0, 0.05], radius=0.02)
    far = sphere_points(rng, 20000, center=[0.15, 0.15, 0.07], radius=0.05)
    clouds = [(np.concatenate([near, far]), np.zeros((25000, 3)))]
    nearest, _ = extract_object_cloud(clouds, PointCloudConfig(num_points=256))
    largest, _ = extract_object_cloud(clouds, PointCloudConfig(num_points=256, cluster_selection="largest"))
    assert np.linalg.norm(nearest.mean(axis=0)[:2]) < 0.01
    assert np.linalg.norm(largest.mean(axis=0)[:2] - 0.15) < 0.01


def test_pure_function_pads_small_objects_and_empties_tiny_ones():
    rng = np.random.default_rng(4)
    # A 1 cm sphere gives a few hundred voxels: fewer than num_points.
    small = sphere_points(rng, 20000, center=[0.0, 0.0, 0.03], radius=0.01)
    config = PointCloudConfig(num_points=1024, min_cluster_points=20)
    xyz, _ = extract_object_cloud([(small, np.zeros_like(small))], config)
    unique = np.unique(xyz, axis=0)
    assert xyz.shape == (1024, 3) and config.min_output_points <= len(unique) < 1024
    # Too small to be an object: an empty cloud, not an error. A 3 mm sphere
    # (~45 voxels) is below min_cluster_points (50); a 2 mm one (~25 voxels)
    # is below min_output_points (32) even when any cluster size is accepted.
    for radius, min_cluster_points in ((0.003, 50), (0.002, 5)):
        tiny = sphere_points(rng, 500, center=[0.0, 0.0, 0.03], radius=radius)
        config = PointCloudConfig(min_cluster_points=min_cluster_points)
        xyz, rgb = extract_object_cloud([(tiny, np.zeros_like(tiny))], config)
        assert xyz.shape == (0, 3) and rgb.shape == (0, 3)


def test_pure_function_table_only_and_no_input_are_empty():
    rng = np.random.default_rng(5)
    clouds = synthetic_scene(rng)
    table_only = [(xyz[rgb[:, 1] < 0.7 * (255 if rgb.dtype == np.uint8 else 1)],
                   rgb[rgb[:, 1] < 0.7 * (255 if rgb.dtype == np.uint8 else 1)]) for xyz, rgb in clouds]
    for clouds in (table_only, [], [(np.full((5, 3), np.nan), np.zeros((5, 3)))]):
        xyz, rgb = extract_object_cloud(clouds, PointCloudConfig())
        assert xyz.shape == (0, 3) and rgb.shape == (0, 3)


def test_depth_noise_moves_points_along_camera_rays():
    from adadex_drake.systems.object_point_cloud import add_depth_noise

    X_WC = CameraPoseLookAt([-0.5, 0.2, 0.4], [0.0, 0.0, 0.05])
    rng = np.random.default_rng(6)
    p_WQ = rng.uniform([-0.05, -0.05, 0.0], [0.05, 0.05, 0.1], (2000, 3))
    noisy = add_depth_noise(p_WQ, X_WC, 0.002, np.random.default_rng(0))
    ray, moved = p_WQ - X_WC.translation(), noisy - X_WC.translation()
    # Same ray (parallel to the original), and the depth error has the asked std.
    np.testing.assert_allclose(np.cross(ray, moved), 0.0, atol=1e-12)
    z_C = X_WC.rotation().matrix()[:, 2]
    assert np.std(moved @ z_C - ray @ z_C) == pytest.approx(0.002, rel=0.1)
    # Without a pose: isotropic world-frame noise of the same std per axis.
    noisy = add_depth_noise(p_WQ, None, 0.002, np.random.default_rng(0))
    np.testing.assert_allclose(np.std(noisy - p_WQ, axis=0), 0.002, rtol=0.1)


def test_pure_function_rejects_bad_shapes():
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        extract_object_cloud([(np.zeros((4, 2)), np.zeros((4, 2)))], PointCloudConfig())
    with pytest.raises(ValueError, match="rgb"):
        extract_object_cloud([(np.zeros((4, 3)), np.zeros((3, 3)))], PointCloudConfig())


# ----------------------------------------------------------------------------
# The diagram: rendered box on a table
# ----------------------------------------------------------------------------

def test_diagram_ports_and_names(box_scene):
    diagram, _, _, extractor, sensors = box_scene
    assert list(sensors) == ["front_left", "front_right", "overhead"]
    assert extractor.get_point_cloud_output_port().get_name() == "object.point_cloud"
    for name in sensors:
        assert extractor.get_camera_point_cloud_input_port(name).get_name() == f"camera_{name}.point_cloud"
        assert extractor.get_camera_pose_input_port(name).get_name() == f"camera_{name}.camera_pose"
        assert diagram.HasSubsystemNamed(f"depth_to_point_cloud_{name}")
        assert diagram.HasSubsystemNamed(f"rgbd_sensor_{name}")
    # LCM is opted out of: no publisher (and no UDP traffic) is added.
    assert not any("lcm" in system.get_name().lower() for system in diagram.GetSystems())
    with pytest.raises(KeyError, match="no camera"):
        extractor.get_camera_point_cloud_input_port("wrist")


def test_box_cloud_lies_on_the_box(box_scene):
    config = box_scene[3].config
    xyz, rgb = evaluate_cloud(box_scene)
    assert xyz.shape == (config.num_points, 3)
    distance = np.abs(box_signed_distance(xyz, X_WBox, BOX_SIZE))
    assert distance.max() < 0.01
    assert np.median(distance) < 0.002
    # Nothing on the table.
    assert xyz[:, 2].min() >= TABLE_TOP_Z + config.plane_margin
    # The three cameras see all five exposed faces; require at least four with
    # a real share of the points (the bottom is on the table).
    faces = box_face_counts(xyz, X_WBox, BOX_SIZE)
    seen = [f for f in ("+x", "-x", "+y", "-y", "+z") if faces[f] >= 0.03 * len(xyz)]
    assert len(seen) >= 4, faces
    assert "+z" in seen
    # Colours are the box's red, shaded by the lights (the face away from the
    # light is dark red). A few pixels on the box's edges blend with the grey
    # behind it (2 of 1024 here), so ask for "red-dominated" on 98%.
    reddish = rgb[:, 0] > 2 * np.maximum(rgb[:, 1], rgb[:, 2])
    assert reddish.mean() > 0.98
    hue = rgb.mean(axis=0) / rgb.mean(axis=0).max()
    np.testing.assert_allclose(hue, BOX_RGBA[:3] / BOX_RGBA[:3].max(), atol=0.1)


def test_box_cloud_with_depth_noise(noisy_box_scene):
    config = noisy_box_scene[3].config
    xyz, _ = evaluate_cloud(noisy_box_scene)
    assert xyz.shape == (config.num_points, 3)
    distance = np.abs(box_signed_distance(xyz, X_WBox, BOX_SIZE))
    assert distance.max() < 0.01
    assert np.median(distance) < 0.003
    assert xyz[:, 2].min() >= TABLE_TOP_Z + config.plane_margin


def test_diagram_is_deterministic(box_scene, noisy_box_scene):
    for scene in (box_scene, noisy_box_scene):
        a, b = evaluate_cloud(scene), evaluate_cloud(scene)
        np.testing.assert_array_equal(a[0], b[0])
        np.testing.assert_array_equal(a[1], b[1])
    # With noise, a later time draws fresh noise (seed is keyed on time).
    later = evaluate_cloud(noisy_box_scene, time=0.5)
    assert not np.array_equal(later[0], evaluate_cloud(noisy_box_scene)[0])


def test_empty_scene_gives_empty_cloud():
    scene = build_scene(PointCloudConfig(table_top_z=TABLE_TOP_Z), with_box=False)
    xyz, rgb = evaluate_cloud(scene)
    assert xyz.shape == (0, 3) and rgb.shape == (0, 3)


def test_add_object_cameras_rejects_unusable_cameras():
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlantSceneGraph(builder, time_step=0.005)
    plant.Finalize()
    cameras = default_cameras(TABLE_TOP_Z, TARGET_W)
    config = PointCloudConfig()
    gl = cameras[0]
    gl.renderer_class = "RenderEngineGl"
    with pytest.raises(ValueError, match="RenderEngineVtk"):
        AddObjectCameras(builder, plant=plant, scene_graph=scene_graph, cameras=[gl], config=config)
    with pytest.raises(ValueError, match="unique"):
        AddObjectCameras(builder, plant=plant, scene_graph=scene_graph,
                         cameras=[cameras[1], cameras[1]], config=config)
    no_depth = cameras[2]
    no_depth.depth = False
    with pytest.raises(ValueError, match="depth=True"):
        AddObjectCameras(builder, plant=plant, scene_graph=scene_graph, cameras=[no_depth], config=config)
    with pytest.raises(ValueError, match="at least one"):
        ObjectPointCloudExtractor([], config)
