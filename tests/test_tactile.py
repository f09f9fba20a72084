"""Tests of the tactile pads (TactileSensor), the P_vt mapper and the hand point cloud.

The pressing tests build a plant with the hand and a box welded to the world, pose the hand with one pad
just touching the box top, command PD targets that press further, simulate 0.3 s and check that only the
pressed pad reads force, under both hydroelastic (with fallback) and point contact.
"""

from __future__ import annotations

import numpy as np
import pytest
from pydrake.geometry import AddContactMaterial, AddRigidHydroelasticProperties, Box, ProximityProperties
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction, MultibodyPlantConfig
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.tactile import TactileConfig, load_tactile_config
from adadex_drake.hand.model import AddShadowHand, ApplyHandCollisionFilters
from adadex_drake.hand.spec import NUM_PADS, Capsule
from adadex_drake.hand.state import HandState
from adadex_drake.systems.hand_point_cloud import (
    PART_IDS,
    HandPointCloud,
    hand_points_at_state,
    primitive_area,
    sample_hand_surface,
)
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud
from adadex_drake.systems.tactile_mapper import P_VT_DIM, TactilePointCloudMapper, map_tactile
from adadex_drake.systems.tactile_sensor import (
    TactileSensor,
    in_contact_from_force,
    intensity_from_force,
    pad_geometry_map,
    read_tactile,
)

CONTACT_MODELS = ("hydroelastic_with_fallback", "point")
FF, PALM = 1, 6
J = {"FFJ3": 1, "MFJ3": 5, "RFJ3": 9, "LFJ3": 14}  # 22-DoF indices used below

# Palm down: R_WP = Rx(90 deg) turns the palm normal -y_P onto -z_W; the fingers point along -y_W.
R_WP_DOWN = RotationMatrix.MakeXRotation(np.pi / 2)
PALM_HEIGHT = 0.2  # m, palm origin above the world origin; only relative positions matter


def _plant_config(contact_model: str) -> MultibodyPlantConfig:
    return MultibodyPlantConfig(time_step=0.005, discrete_contact_approximation="lagged",
                                contact_model=contact_model)


def _build(contact_model: str = "hydroelastic_with_fallback", box: tuple | None = None, *,
           sampled: bool = True, config: TactileConfig | None = None):
    """Diagram: plant + hand [+ a box welded to the world] + TactileSensor + HandPointCloud.

    box: (p_WBo centre, size) of a rigid-hydroelastic box with friction 1.0.
    """
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(_plant_config(contact_model), builder)
    hand = AddShadowHand(plant)
    ApplyHandCollisionFilters(hand, scene_graph)
    if box is not None:
        center, size = box
        props = ProximityProperties()
        # Rigid box; resolution is irrelevant for a box (its rigid mesh is exact).
        AddRigidHydroelasticProperties(0.01, props)
        # Point stiffness 100x the skin's 1e4 N/m so the skin sets the combined stiffness; dissipation
        # equal to the skin's; friction 1.0 like rubber on a hard surface.
        AddContactMaterial(dissipation=10.0, point_stiffness=1e6, friction=CoulombFriction(1.0, 1.0),
                           properties=props)
        plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(center), Box(*size), "box", props)
    if not sampled:
        plant.SetUseSampledOutputPorts(False)
    plant.Finalize()
    sensor = builder.AddSystem(TactileSensor(plant, hand, config or TactileConfig()))
    builder.Connect(plant.get_contact_results_output_port(), sensor.get_contact_results_input_port())
    cloud = builder.AddSystem(HandPointCloud(hand))
    builder.Connect(plant.get_body_poses_output_port(), cloud.get_body_poses_input_port())
    diagram = builder.Build()
    return diagram, plant, scene_graph, hand, sensor, cloud


def _command(hand, plant_context, target: HandState) -> None:
    """Fixes the hand's PD targets to `target` with zero desired velocity."""
    coords = hand.hand_coordinates_from_state(target, hand.root_chart(plant_context))
    desired = np.concatenate([coords[hand.actuator_joint_order()], np.zeros(len(coords))])
    hand.plant.get_desired_state_input_port(hand.instance).FixValue(plant_context, desired)


@pytest.fixture(scope="module")
def probe():
    """A hand-only diagram used for geometry (box placement, hand cloud checks)."""
    diagram, plant, scene_graph, hand, sensor, cloud = _build()
    context = diagram.CreateDefaultContext()
    return dict(diagram=diagram, plant=plant, scene_graph=scene_graph, hand=hand, cloud=cloud, context=context)


# ---- pressing scenes -------------------------------------------------------------------------------------
def _fingertip_scene(probe):
    """Index finger flexed 0.5 rad at the MCP below a flat, palm-down hand; box top 0.5 mm into its tip.

    The other fingers stay straight (their lowest points are ~4 cm higher), the thumb ~3 cm higher.
    Press: the MCP target goes 0.15 rad further (4 Nm/rad x 0.15 rad over the ~8 cm lever: ~7 N).
    """
    j = np.zeros(22)
    j[J["FFJ3"]] = 0.5
    s = HandState.from_pose(RigidTransform(R_WP_DOWN, [0, 0, PALM_HEIGHT]), j)
    hand, plant_context = probe["hand"], probe["plant"].GetMyContextFromRoot(probe["context"])
    hand.set_hand_state(plant_context, s)
    (tip,) = hand.spec.link(hand.spec.pad(FF).link).geometry
    assert isinstance(tip, Capsule)
    # Lowest point of the distal capsule: the tip sphere's centre minus its radius, straight down.
    p_W_tip = hand.pad_body(FF).EvalPoseInWorld(plant_context).multiply(
        np.asarray(tip.xyz) + [0, 0, tip.length / 2])
    top = p_W_tip[2] - tip.radius + 0.0005
    size = (0.06, 0.06, 0.05)
    box = ([p_W_tip[0], p_W_tip[1], top - size[2] / 2], size)
    j_press = j.copy()
    j_press[J["FFJ3"]] += 0.15
    return s, HandState(s.p, s.q, j_press), box


def _palm_scene(probe):
    """Flat palm-down hand, fingers hyperextended (J3 = -0.26 rad) out of the way; a 3 x 3 cm box under
    the palm pad, its top 0.3 mm into the palm face, clear of the thumb (>= 19 mm) and knuckles.
    Press: the root target goes 3 mm down (5000 N/m root PD: up to 15 N).
    """
    j = np.zeros(22)
    for name in ("FFJ3", "MFJ3", "RFJ3", "LFJ3"):
        j[J[name]] = -0.26
    s = HandState.from_pose(RigidTransform(R_WP_DOWN, [0, 0, PALM_HEIGHT]), j)
    hand, plant_context = probe["hand"], probe["plant"].GetMyContextFromRoot(probe["context"])
    hand.set_hand_state(plant_context, s)
    p_WF = hand.pad_frame(PALM).CalcPoseInWorld(plant_context).translation()  # on the palm face
    size = (0.03, 0.03, 0.05)
    top = p_WF[2] + 0.0003
    # Shift 1 cm towards the little finger (-x) and 5 mm towards the wrist: away from the thumb's base.
    box = ([p_WF[0] - 0.01, p_WF[1] - 0.005, top - size[2] / 2], size)
    return s, HandState(s.p + [0, 0, -0.003], s.q, j), box


SCENES = {"fingertip": (_fingertip_scene, FF), "palm": (_palm_scene, PALM)}


@pytest.mark.parametrize("contact_model", CONTACT_MODELS)
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_press_reads_only_the_pressed_pad(probe, contact_model, scene):
    make_scene, pad = SCENES[scene]
    s0, target, box = make_scene(probe)
    config = TactileConfig()
    diagram, plant, _, hand, sensor, _ = _build(contact_model, box, config=config)
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyContextFromRoot(context)
    hand.set_hand_state(plant_context, s0)
    _command(hand, plant_context, target)
    simulator = Simulator(diagram, context)
    simulator.AdvanceTo(0.3)
    simulator.AdvanceTo(0.302)  # handles the t = 0.30 sample, then holds it until 0.31
    sensor_context = sensor.GetMyContextFromRoot(context)
    force = sensor.get_force_output_port().Eval(sensor_context)
    intensity = sensor.get_intensity_output_port().Eval(sensor_context)
    in_contact = sensor.get_in_contact_output_port().Eval(sensor_context)
    points = sensor.get_contact_points_output_port().Eval(sensor_context).reshape(NUM_PADS, 3)
    patch = sensor.get_patch_output_port().Eval(sensor_context).reshape(NUM_PADS, 2)
    print(f"\n{scene} press, {contact_model}: pad forces {np.round(force, 3)} N, patch {patch[pad - 1]}")

    k = pad - 1
    others = np.arange(NUM_PADS) != k
    assert force[k] > 0.5, f"pad {pad} reads {force[k]:.3f} N under {contact_model}"
    assert np.all(force[others] < config.contact_threshold), f"other pads read {force}"
    np.testing.assert_array_equal(in_contact, (np.arange(NUM_PADS) == k).astype(float))
    np.testing.assert_allclose(intensity, np.clip(force / config.saturation_force, 0, 1))
    # The contact point lies on the box top (within the skin's few-mm sink) above the box footprint.
    center, size = box
    top = center[2] + size[2] / 2
    assert abs(points[k, 2] - top) < 0.003, points[k]
    assert np.all(np.abs(points[k, :2] - center[:2]) <= np.asarray(size[:2]) / 2 + 1e-6), points[k]
    np.testing.assert_array_equal(points[others], 0.0)
    if contact_model == "point":
        np.testing.assert_array_equal(patch, 0.0)
    else:
        area, peak = patch[k]
        # The surface can exceed the box's top face slightly: where the box sinks into the skin, the
        # surface follows the box's sides down too.
        assert 1e-6 < area <= 1.1 * size[0] * size[1] and peak > 0.0, patch[k]
        # Mean pressure over the patch cannot exceed the peak.
        assert force[k] / area <= peak * 1.05
        np.testing.assert_array_equal(patch[others], 0.0)

    # Sampled at the configured rate, not every physics step; zero-order hold: no sample between 0.30
    # and 0.31 although the plant kept stepping.
    attribute = sensor.GetUniquePeriodicDiscreteUpdateAttribute()
    assert attribute.period_sec() == config.period and attribute.offset_sec() == 0.0
    simulator.AdvanceTo(0.308)
    np.testing.assert_array_equal(sensor.get_force_output_port().Eval(sensor_context), force)
    # The held sample matches a fresh reading of the (settled) contact: the sensor is read_tactile.
    fresh = sensor.read(sensor_context)
    np.testing.assert_allclose(fresh.force, force, rtol=0.05, atol=1e-3)


def test_hand_self_contact_is_ignored():
    """Thumb tip and middle overlapping the index tip: real contact forces, but all pads read zero."""
    j = np.zeros(22)
    j[1:4] = [0.957, 1.109, 1.08]  # FFJ3..FFJ1
    j[17:22] = [0.694, 1.145, 0.093, 0.019, 1.106]  # THJ5..THJ1: ~0.7 mm into the index tip
    s = HandState.from_pose(RigidTransform(), j)
    for contact_model in CONTACT_MODELS:
        diagram, plant, _, hand, sensor, _ = _build(contact_model, sampled=False)
        context = diagram.CreateDefaultContext()
        plant_context = plant.GetMyContextFromRoot(context)
        hand.set_hand_state(plant_context, s)
        _command(hand, plant_context, s)
        results = plant.get_contact_results_output_port().Eval(plant_context)
        forces = [np.linalg.norm(results.hydroelastic_contact_info(i).F_Ac_W().translational())
                  for i in range(results.num_hydroelastic_contacts())]
        forces += [np.linalg.norm(results.point_pair_contact_info(i).contact_force())
                   for i in range(results.num_point_pair_contacts())]
        assert max(forces, default=0.0) > 0.05, f"{contact_model}: the pose no longer makes self contact"
        reading = sensor.read(sensor.GetMyContextFromRoot(context))
        np.testing.assert_array_equal(reading.force, 0.0)
        assert not reading.in_contact.any()


def test_pad_geometry_map_covers_the_hand(probe):
    plant, hand = probe["plant"], probe["hand"]
    pads = pad_geometry_map(plant, hand)
    n_geometries = sum(len(link.geometry) for link in hand.spec.links)
    assert len(pads) == n_geometries
    for pad in hand.spec.pads:
        ids = plant.GetCollisionGeometriesForBody(hand.pad_body(pad.pad_id))
        assert ids and all(pads[g] == pad.pad_id for g in ids)
    # Proximal/middle phalanges and the metacarpal are hand geometry but no pad.
    for name in ("ffproximal", "thmiddle", "lfmetacarpal"):
        (g,) = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(name, hand.instance))
        assert pads[g] == 0
    # No contact at all: a zero reading.
    diagram, plant2, _, hand2, sensor, _ = _build(sampled=False)
    context = diagram.CreateDefaultContext()
    empty = read_tactile(plant2, sensor.pads_by_geometry,
                         plant2.get_contact_results_output_port().Eval(plant2.GetMyContextFromRoot(context)),
                         sensor.config)
    np.testing.assert_array_equal(empty.force, 0.0)
    assert empty.patch.shape == (NUM_PADS, 2)


# ---- intensity / threshold / config ------------------------------------------------------------------
def test_intensity_and_threshold():
    config = TactileConfig(contact_threshold=0.01, saturation_force=10.0)
    force = np.array([0.0, 0.005, 0.01, 0.0100001, 5.0, 25.0])
    np.testing.assert_allclose(intensity_from_force(force, config), [0.0, 0.0005, 0.001, 0.00100001, 0.5, 1.0])
    # Strictly above the threshold, like the paper's "exceeds".
    np.testing.assert_array_equal(in_contact_from_force(force, config), [False, False, False, True, True, True])


def test_config_validation_and_yaml():
    config = TactileConfig()
    assert (config.contact_threshold, config.saturation_force, config.mapping_radius, config.period) == (
        0.01, 10.0, 0.012, 0.01)
    for bad in (dict(period=0.0), dict(mapping_radius=-1.0), dict(saturation_force=0.005),
                dict(contact_threshold=-0.1), dict(period=float("nan"))):
        with pytest.raises(ValueError, match="TactileConfig"):
            TactileConfig(**bad)
    loaded = load_tactile_config(data="tactile:\n  saturation_force: 5.0\n  period: 0.02\n", child_name="tactile")
    assert loaded.saturation_force == 5.0 and loaded.period == 0.02 and loaded.mapping_radius == 0.012
    with pytest.raises(ValueError, match="period"):
        load_tactile_config(data="period: -1.0\n")


# ---- mapper ------------------------------------------------------------------------------------------
def _reference_labels(xyz, active, points, radius):
    """Brute-force k: for each point, the nearest active pad within the radius (ties: lower id)."""
    k = np.zeros(len(xyz), dtype=int)
    for i, p in enumerate(xyz):
        best = None
        for pad in range(NUM_PADS):
            if not active[pad]:
                continue
            d = np.linalg.norm(p - points[pad])
            if d <= radius and (best is None or d < best[0]):
                best = (d, pad + 1)
        k[i] = 0 if best is None else best[1]
    return k


def test_mapper_labels_exactly_the_points_near_contacts():
    radius = 0.012
    g = np.arange(-0.05, 0.0501, 0.005)
    xyz = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    xyz = np.c_[xyz, np.zeros(len(xyz))]
    rgb = np.tile([0.2, 0.4, 0.6], (len(xyz), 1))
    active = np.array([1, 0, 0, 0, 1, 1], dtype=float)  # ff, th, palm
    points = np.zeros((NUM_PADS, 3))
    points[0] = [0.0, 0.0, 0.0]  # ff
    points[5] = [0.016, 0.0, 0.0]  # palm, 16 mm away: the two discs overlap
    points[4] = [0.5, 0.5, 0.5]  # th active but far from every point
    points[1] = [-0.03, -0.03, 0.0]  # mf inactive, although points lie around it
    intensity = np.array([0.3, 0.9, 0.0, 0.0, 0.2, 0.6])
    out = map_tactile(xyz, rgb, active, intensity, points, radius)
    assert out.shape == (len(xyz), P_VT_DIM) and out.dtype == np.float32
    np.testing.assert_allclose(out[:, :3], xyz, atol=1e-7)
    np.testing.assert_allclose(out[:, 3:6], rgb, atol=1e-7)
    k = out[:, 6].astype(int)
    np.testing.assert_array_equal(k, _reference_labels(xyz, active > 0.5, points, radius))
    # Explicit counts: on the 5 mm grid, 21 nodes lie within 12 mm of a node (i^2 + j^2 <= 5.76 grid
    # units^2: 1 + 4 + 4 + 4 + 8). The overlap of the ff and palm discs (x in [4, 12] mm) is split at
    # x = 8 mm, the nearer pad winning.
    d_ff = np.linalg.norm(xyz - points[0], axis=1)
    d_palm = np.linalg.norm(xyz - points[5], axis=1)
    np.testing.assert_array_equal(k == 1, (d_ff <= radius) & ((d_ff <= d_palm) | (d_palm > radius)))
    np.testing.assert_array_equal(k == 6, (d_palm <= radius) & ((d_palm < d_ff) | (d_ff > radius)))
    assert (d_ff <= radius).sum() == 21 and (k == 1).sum() > 0 and (k == 6).sum() > 0
    assert not np.isin(k, [2, 3, 4, 5]).any()
    # c: the intensity vector on touched points, zeros elsewhere.
    np.testing.assert_allclose(out[k > 0, 7:], np.tile(intensity, ((k > 0).sum(), 1)), atol=1e-7)
    np.testing.assert_array_equal(out[k == 0, 7:], 0.0)


def test_mapper_ties_go_to_the_nearest_then_lower_id():
    # Dyadic coordinates so the distances are exact in floating point.
    points = np.zeros((NUM_PADS, 3))
    points[1] = [0.0, 0.0, 0.0]  # mf
    points[3] = [2.0**-6, 0.0, 0.0]  # lf, 15.6 mm away
    xyz = np.array([[2.0**-7, 0.0, 0.0],  # exactly midway: tie -> lower id (mf, 2)
                    [2.0**-7 + 2.0**-10, 0.0, 0.0],  # 1 mm past midway: lf is nearer
                    [2.0**-7 - 2.0**-10, 0.0, 0.0],  # 1 mm before: mf
                    [0.0, 0.0125, 0.0]])  # 12.5 mm from mf: outside the 12 mm radius
    active = np.array([0, 1, 0, 1, 0, 0])
    out = map_tactile(xyz, np.zeros((4, 3), dtype=np.uint8), active, np.full(6, 0.5), points.reshape(-1), 0.012)
    np.testing.assert_array_equal(out[:, 6], [2, 4, 2, 0])


def test_mapper_rejects_bad_input():
    ok = dict(rgb=np.zeros((2, 3)), in_contact=np.ones(6), intensity=np.zeros(6),
              contact_points_W=np.zeros(18), radius=0.01)
    with pytest.raises(ValueError, match="empty"):
        map_tactile(np.zeros((0, 3)), **{**ok, "rgb": np.zeros((0, 3))})
    with pytest.raises(ValueError, match="not finite"):
        map_tactile(np.array([[0, 0, 0], [np.nan, 0, 0]]), **ok)
    with pytest.raises(ValueError, match="contact points"):
        bad = np.zeros(18)
        bad[3] = np.nan
        map_tactile(np.zeros((2, 3)), **{**ok, "contact_points_W": bad})
    with pytest.raises(ValueError, match="intensity"):
        map_tactile(np.zeros((2, 3)), **{**ok, "intensity": np.full(6, 1.5)})
    with pytest.raises(ValueError, match="in_contact"):
        map_tactile(np.zeros((2, 3)), **{**ok, "in_contact": np.ones(5)})
    # An inactive pad's contact point may be anything, NaN included.
    nan_inactive = np.zeros(18)
    nan_inactive[3:6] = np.nan
    out = map_tactile(np.zeros((2, 3)), **{**ok, "in_contact": [1, 0, 0, 0, 0, 0], "contact_points_W": nan_inactive})
    np.testing.assert_array_equal(out[:, 6], 1)


def test_mapper_system_matches_the_function():
    mapper = TactilePointCloudMapper(TactileConfig(mapping_radius=0.012))
    rng = np.random.default_rng(3)
    xyz = rng.uniform(-0.04, 0.04, (300, 3))
    rgb = rng.integers(0, 256, (300, 3)).astype(np.uint8)
    in_contact = np.array([1, 0, 1, 0, 0, 1], dtype=float)
    intensity = np.array([0.4, 0.0, 0.7, 0.0, 0.0, 0.2])
    points = rng.uniform(-0.02, 0.02, (6, 3))
    context = mapper.CreateDefaultContext()
    mapper.get_point_cloud_input_port().FixValue(context, numpy_to_point_cloud(xyz, rgb))
    mapper.get_in_contact_input_port().FixValue(context, in_contact)
    mapper.get_intensity_input_port().FixValue(context, intensity)
    mapper.get_contact_points_input_port().FixValue(context, points.reshape(-1))
    out = mapper.get_mapped_cloud_output_port().Eval(context)
    expected = map_tactile(xyz.astype(np.float32), rgb, in_contact, intensity, points, 0.012)
    np.testing.assert_array_equal(out, expected)
    assert (out[:, 6] > 0).any() and set(np.unique(out[:, 6])) <= {0.0, 1.0, 3.0, 6.0}
    # An empty cloud is an error, not an empty P_vt.
    mapper.get_point_cloud_input_port().FixValue(context, numpy_to_point_cloud(np.zeros((0, 3)), np.zeros((0, 3))))
    with pytest.raises(ValueError, match="empty"):
        mapper.get_mapped_cloud_output_port().Eval(context)


# ---- hand point cloud --------------------------------------------------------------------------------
def _random_state(rng, hand, p) -> HandState:
    j = rng.uniform(hand.spec.lower_limits(), hand.spec.upper_limits())
    R = RotationMatrix(RollPitchYaw(rng.uniform(-0.5, 0.5, 3)))
    return HandState.from_pose(RigidTransform(R, p), j)


def test_hand_cloud_moves_with_the_hand(probe):
    hand, plant, cloud = probe["hand"], probe["plant"], probe["cloud"]
    context = probe["context"]
    plant_context = plant.GetMyContextFromRoot(context)
    cloud_context = cloud.GetMyContextFromRoot(context)
    s = _random_state(np.random.default_rng(1), hand, [0.1, -0.05, 0.3])
    hand.set_hand_state(plant_context, s)
    a = cloud.get_point_cloud_output_port().Eval(cloud_context).copy()
    hand.set_hand_state(plant_context, HandState(s.p + [0.1, 0.0, 0.0], s.q, s.j))
    b = cloud.get_point_cloud_output_port().Eval(cloud_context).copy()
    assert a.shape == (512, 4) and a.dtype == np.float32
    np.testing.assert_allclose(b[:, :3] - a[:, :3], np.tile([0.1, 0.0, 0.0], (512, 1)), atol=1e-6)
    np.testing.assert_array_equal(a[:, 3], b[:, 3])
    # Labels: all six parts, matching the links' parts.
    assert set(np.unique(a[:, 3]).astype(int)) == {1, 2, 3, 4, 5, 6}
    samples = cloud.samples
    for li, sl in samples.link_slices():
        assert np.all(samples.part_id[sl] == PART_IDS[hand.spec.links[li].part])
    # The diagram-free function gives the same cloud.
    np.testing.assert_array_equal(hand_points_at_state(hand, plant_context, samples), b)
    np.testing.assert_allclose(hand_points_at_state(hand, plant_context, samples, s), a, atol=1e-7)


def test_hand_cloud_points_lie_on_collision_surfaces(probe):
    hand, plant, scene_graph, cloud = probe["hand"], probe["plant"], probe["scene_graph"], probe["cloud"]
    context = probe["context"]
    plant_context = plant.GetMyContextFromRoot(context)
    hand.set_hand_state(plant_context, _random_state(np.random.default_rng(2), hand, [0.0, 0.0, 0.2]))
    points = cloud.get_point_cloud_output_port().Eval(cloud.GetMyContextFromRoot(context))
    query = scene_graph.get_query_output_port().Eval(scene_graph.GetMyContextFromRoot(context))
    body_of_link = [plant.GetBodyByName(n, hand.instance).index() for n in cloud.samples.link_names]
    inspector = query.inspector()
    worst = 0.0
    for row, li in zip(points, cloud.samples.link_index):
        # Distance to the point's own link geometry: 0 on its surface (float32 output: ~1e-7 m).
        d = [r.distance for r in query.ComputeSignedDistanceToPoint(row[:3].astype(float), 0.01)
             if plant.GetBodyFromFrameId(inspector.GetFrameId(r.id_G)).index() == body_of_link[li]]
        assert d, f"no geometry of link {cloud.samples.link_names[li]} within 1 cm of its point"
        worst = max(worst, min(abs(x) for x in d))
    print(f"\nworst distance of a hand-cloud point to its link surface: {worst:.2e} m")
    assert worst < 1e-5, worst


def test_hand_surface_sampling_is_deterministic_and_area_uniform(probe):
    spec = probe["hand"].spec
    a, b = sample_hand_surface(spec, 512, seed=7), sample_hand_surface(spec, 512, seed=7)
    np.testing.assert_array_equal(a.p_LQ, b.p_LQ)
    assert not np.array_equal(a.p_LQ, sample_hand_surface(spec, 512, seed=8).p_LQ)
    # Area-proportional counts per link (exact up to rounding: the split is apportioned, not drawn).
    areas = {link.name: sum(primitive_area(g) for g in link.geometry) for link in spec.links}
    total = sum(areas.values())
    big = sample_hand_surface(spec, 20000, seed=0)
    for li, sl in big.link_slices():
        share = (sl.stop - sl.start) / big.num_points
        assert abs(share - areas[big.link_names[li]] / total) < 1e-3
    # Within a capsule, the cylinder/caps split follows their areas too.
    li = big.link_names.index("ffproximal")
    (cap,) = spec.links[li].geometry
    p_G = big.p_LQ[big.link_index == li] - np.asarray(cap.xyz)
    on_cylinder = np.mean(np.abs(p_G[:, 2]) < cap.length / 2)
    cyl_area = 2 * np.pi * cap.radius * cap.length
    assert abs(on_cylinder - cyl_area / primitive_area(cap)) < 0.05
    with pytest.raises(ValueError):
        sample_hand_surface(spec, 0)

