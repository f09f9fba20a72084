"""MakeGraspStation: the simulated tactile ShadowHand world with the ports a controller talks to.

In the style of RussTedrake/manipulation's `MakeHardwareStation`: one function builds the station from a
scenario. Its sibling `diagrams.hardware_station.MakeHardwareStation` builds the LCM interface to a real
hand exporting the same ports (the contract: `diagrams.station_interface`).

Exported ports (the shared ones are the same in simulation and on hardware):
  inputs:
    hand.desired_state: s_d (29) = [p_WP, q_WP (wxyz), j (22)], PD targets of the root and the joints.
  outputs:
    hand.state_estimated (29), hand.velocity_estimated (28: w_WP, v_WP, j_dot)
    tactile.force (6, N), tactile.intensity (6, [0,1]), tactile.in_contact (6, 0/1),
    tactile.contact_points_W (18, m), tactile.patch (12: area m^2, peak pressure Pa per pad)
    object.point_cloud (PointCloud, xyz + rgb, world frame; rendered on demand, ~0.1 s)
    camera_<name>.rgb_image, camera_<name>.depth_image
  simulation only (ground truth and disturbances, for evaluation and data collection):
    input plant.applied_spatial_force (list of ExternallyAppliedSpatialForce)
    hand.point_cloud ((M, 4) x y z part, world), plant.contact_results, plant.body_poses, plant.state
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
from pydrake.geometry import (
    AddContactMaterial,
    AddRigidHydroelasticProperties,
    Box,
    Meshcat,
    ProximityProperties,
)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, CoulombFriction
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.config.perception import default_cameras
from adadex_drake.config.scenario import Scenario
from adadex_drake.diagrams.cameras import AddObjectCameras
from adadex_drake.diagrams.station_interface import TACTILE_PORTS, StationBase
from adadex_drake.hand.model import (
    AddPadSpheres,
    AddShadowHand,
    ApplyHandCollisionFilters,
    UseHandPointContact,
    pad_link_names,
)
from adadex_drake.objects.drake_export import ConvexDecompositionError, body_name
from adadex_drake.objects.object_model import ObjectModel
from adadex_drake.objects.registry import cache_dir, resolve_object
from adadex_drake.systems.hand_point_cloud import HandPointCloud
from adadex_drake.systems.hand_state_io import HandDesiredStateToPlant, HandStateEstimator
from adadex_drake.systems.tactile_sensor import TactileSensor

# An object whose volume is at least this fraction of its convex hull's is convex enough for one hull (the
# registry's boxes, cylinders and fruit are 1.0; bottles 0.94-0.96, L-blocks 0.65-0.90, mugs 0.25-0.33).
CONVEX_VOLUME_FRACTION = 0.99


def object_collision_mode(scenario: Scenario, model: ObjectModel) -> str:
    """The object's collision geometry: the scenario's, or under "auto" one hull for a convex object and
    CoACD's convex decomposition otherwise (compliant hydroelastic geometry must be convex)."""
    if scenario.object_collision != "auto":
        return scenario.object_collision
    hull_volume = float(model.mesh.convex_hull.volume)
    if model.volume >= CONVEX_VOLUME_FRACTION * hull_volume:
        return "convex_hull"
    return "convex_decomposition"


def object_hydroelastic_mode(collision: str) -> str:
    """Compliant convex pieces; a "mesh" collision shape can only be rigid."""
    return "rigid" if collision == "mesh" else "compliant"


class GraspStation(StationBase):
    """The simulated station diagram plus handles for set-up code (the ports are the controllers' interface):
    the scene graph, the object's model and body, the command converter; and the simulation-only set-up
    below (placing the object, re-centring the hand's root chart).

    .. pydrake_system::

        name: GraspStation
        input_ports:
        - hand.desired_state
        - plant.applied_spatial_force
        output_ports:
        - hand.state_estimated
        - hand.velocity_estimated
        - tactile.force
        - tactile.intensity
        - tactile.in_contact
        - tactile.contact_points_W
        - tactile.patch
        - object.point_cloud
        - camera_front_left.rgb_image
        - camera_front_left.depth_image
        - camera_front_right.rgb_image
        - camera_front_right.depth_image
        - camera_overhead.rgb_image
        - camera_overhead.depth_image
        - hand.point_cloud
        - plant.contact_results
        - plant.body_poses
        - plant.state
    """

    def __init__(self):
        super().__init__()
        self.scene_graph = None
        self.object_model: ObjectModel | None = None
        self.object_body = None
        self.desired_to_plant: HandDesiredStateToPlant | None = None

    def set_root_chart(self, station_context, X_WR: RigidTransform) -> None:
        """Re-centres the hand's root chart (plant and command converter together), keeping the pose."""
        self.hand.set_root_chart(self.plant_context(station_context), X_WR)
        self.desired_to_plant.set_chart(self.GetMutableSubsystemContext(self.desired_to_plant, station_context), X_WR)

    def place_object(self, station_context, rng: np.random.Generator) -> RigidTransform:
        """Puts the object upright on the table at a random xy (disc of `xy_jitter`) and yaw; returns X_WO."""
        pl = self.scenario.placement
        r = pl.xy_jitter * np.sqrt(rng.uniform())
        a = rng.uniform(0, 2 * np.pi)
        xy = np.asarray(pl.center_xy, dtype=float) + r * np.array([np.cos(a), np.sin(a)])
        yaw = rng.uniform(-pl.yaw_range, pl.yaw_range)
        # 0.5 mm above the table so the first contact step does not start in penetration.
        z = self.scenario.table.top_z - self.object_model.bottom_z + 5e-4
        X_WO = RigidTransform(RotationMatrix.MakeZRotation(yaw), [xy[0], xy[1], z])
        self.plant.SetFreeBodyPose(self.plant_context(station_context), self.object_body, X_WO)
        return X_WO

    def object_pose(self, station_context) -> RigidTransform:
        return self.object_body.EvalPoseInWorld(self.plant_context(station_context))

    def object_velocity(self, station_context):
        """V_WO: the object's spatial velocity in world (rad/s, m/s)."""
        return self.object_body.EvalSpatialVelocityInWorld(self.plant_context(station_context))


def _add_table(plant, table) -> None:
    size = np.asarray(table.size, dtype=float)
    X_WT = RigidTransform([0.0, 0.0, table.top_z - size[2] / 2])
    props = ProximityProperties()
    # Rigid hydroelastic: the compliant object (and under hydroelastic contact the hand's skin) makes
    # hydroelastic contact with it.
    AddRigidHydroelasticProperties(0.01, props)
    AddContactMaterial(friction=CoulombFriction(table.friction, table.friction), properties=props)
    shape = Box(*size)
    plant.RegisterCollisionGeometry(plant.world_body(), X_WT, shape, "table_collision", props)
    plant.RegisterVisualGeometry(plant.world_body(), X_WT, shape, "table_visual", [0.76, 0.70, 0.60, 1.0])


def write_object_model(scenario: Scenario) -> tuple[ObjectModel, Path]:
    """The scenario's object and its Drake model file (.sdf), written under ``cache_dir() / "objects"`` or
    reused from there: the collision geometry of `object_collision_mode` (a convex decomposition can take
    minutes for a fine real mesh; `evaluate` writes each object's once before its trials)."""
    model = resolve_object(scenario.object, scale=scenario.object_scale)
    collision = object_collision_mode(scenario, model)
    try:
        sdf = model.write_drake_model(cache_dir() / "objects", collision=collision,
                                      hydroelastic=object_hydroelastic_mode(collision))
    except ConvexDecompositionError as err:
        if scenario.object_collision != "auto":
            raise
        # A mesh CoACD cannot decompose still gets a body: its hull (its cavities and holes close).
        warnings.warn(f"{model.name}: {err}; using its convex hull as collision geometry", RuntimeWarning,
                      stacklevel=3)
        sdf = model.write_drake_model(cache_dir() / "objects", collision="convex_hull",
                                      hydroelastic=object_hydroelastic_mode("convex_hull"))
    return model, sdf


def MakeGraspStation(scenario: Scenario, meshcat: Meshcat | None = None) -> GraspStation:
    """Builds the simulated grasp station for `scenario` (for a real hand: `MakeHardwareStation`).

    Args:
      scenario: a validated Scenario (see `adadex_drake.config.scenario.load_scenario`).
      meshcat: if given, the station publishes its geometry and contact forces there.
    Returns:
      A GraspStation diagram with the ports listed in this module's docstring.
    """
    scenario.validate()
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(scenario.plant, builder)
    plant.set_name("plant")

    _add_table(plant, scenario.table)
    hand = AddShadowHand(plant)
    model, sdf = write_object_model(scenario)
    Parser(plant, "object").AddModels(str(sdf))
    if scenario.contact == "point" and scenario.point_pad_spheres:  # compliant pads make patches instead
        AddPadSpheres(hand, scene_graph, scenario.point_pad_spheres)
    ApplyHandCollisionFilters(hand, scene_graph)
    if scenario.contact == "point":
        UseHandPointContact(hand, scene_graph)
    elif scenario.hand_skin == "pads":
        UseHandPointContact(hand, scene_graph, keep_links=pad_link_names(hand))
    plant.Finalize()

    desired = builder.AddNamedSystem("hand_desired_to_plant", HandDesiredStateToPlant(hand))
    builder.Connect(desired.get_plant_desired_state_output_port(), plant.get_desired_state_input_port(hand.instance))
    estimator = builder.AddNamedSystem("hand_state_estimator", HandStateEstimator(hand))
    builder.Connect(plant.get_body_poses_output_port(), estimator.GetInputPort("body_poses"))
    builder.Connect(plant.get_body_spatial_velocities_output_port(), estimator.GetInputPort("body_spatial_velocities"))
    builder.Connect(plant.get_state_output_port(hand.instance), estimator.GetInputPort("hand_state"))

    tactile = builder.AddNamedSystem("tactile_sensor", TactileSensor(plant, hand, scenario.tactile))
    builder.Connect(plant.get_contact_results_output_port(), tactile.get_contact_results_input_port())

    hand_cloud = builder.AddNamedSystem("hand_point_cloud", HandPointCloud(hand))
    builder.Connect(plant.get_body_poses_output_port(), hand_cloud.GetInputPort("body_poses"))

    cloud_cfg = scenario.point_cloud
    cloud_cfg.table_top_z = scenario.table.top_z
    target = [*scenario.placement.center_xy, scenario.table.top_z + 0.06]
    cameras = list(scenario.cameras) or default_cameras(scenario.table.top_z, target)
    extractor, sensors = AddObjectCameras(builder, plant=plant, scene_graph=scene_graph, cameras=cameras,
                                          config=cloud_cfg)

    builder.ExportInput(desired.get_desired_state_input_port(), "hand.desired_state")
    builder.ExportOutput(estimator.get_state_output_port(), "hand.state_estimated")
    builder.ExportOutput(estimator.get_velocity_output_port(), "hand.velocity_estimated")
    for port in TACTILE_PORTS:
        builder.ExportOutput(tactile.GetOutputPort(f"tactile.{port}"), f"tactile.{port}")
    builder.ExportOutput(extractor.get_point_cloud_output_port(), "object.point_cloud")
    for name, sensor in sensors.items():
        builder.ExportOutput(sensor.color_image_output_port(), f"camera_{name}.rgb_image")
        builder.ExportOutput(sensor.depth_image_32F_output_port(), f"camera_{name}.depth_image")
    builder.ExportOutput(hand_cloud.GetOutputPort("hand.point_cloud"), "hand.point_cloud")
    # Simulation-only disturbance input (push tests); unconnected means no external force.
    builder.ExportInput(plant.get_applied_spatial_force_input_port(), "plant.applied_spatial_force")
    builder.ExportOutput(plant.get_contact_results_output_port(), "plant.contact_results")
    builder.ExportOutput(plant.get_body_poses_output_port(), "plant.body_poses")
    builder.ExportOutput(plant.get_state_output_port(), "plant.state")

    if meshcat is not None:
        from pydrake.lcm import DrakeLcm
        from pydrake.systems.lcm import LcmBuses
        from pydrake.visualization import ApplyVisualizationConfig, VisualizationConfig

        # MeshCat only: the null LCM URL keeps Drake from opening a UDP multicast socket for LCM viewers.
        ApplyVisualizationConfig(VisualizationConfig(publish_contacts=True), builder, plant=plant,
                                 scene_graph=scene_graph, meshcat=meshcat,
                                 lcm=DrakeLcm(LcmBuses.kLcmUrlMemqNull))

    station = GraspStation()
    builder.BuildInto(station)
    station.set_name("grasp_station")
    station.scenario = scenario
    station.plant = plant
    station.scene_graph = scene_graph
    station.hand = hand
    station.object_model = model
    station.object_body = plant.GetBodyByName(body_name(model.name))
    station.desired_to_plant = desired
    station.meshcat = meshcat
    return station
