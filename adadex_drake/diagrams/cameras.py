"""Simulated RGB-D cameras and the object point-cloud pipeline, added to a builder.

:func:`AddObjectCameras` wires, for each camera::

    SceneGraph ──> RgbdSensor "rgbd_sensor_<name>" ──depth_image_32f──┐
                    │   (ApplyCameraConfig)          ──color_image─────┤
                    │                                ──body_pose_in_world (X_WC)
                    │                                                  v
                    │                   DepthImageToPointCloud "depth_to_point_cloud_<name>"
                    │                                  │ point_cloud (world frame)
                    └── X_WC ─────────────┐            v
                                ObjectPointCloudExtractor "object_point_cloud_extractor"
                                          └──> object.point_cloud

It exports no diagram port itself: the station builder exports
``object.point_cloud`` (the extractor's :meth:`get_point_cloud_output_port`) and,
per camera, ``camera_<name>.rgb_image`` / ``camera_<name>.depth_image`` from the
returned sensors' ``color_image_output_port()`` / ``depth_image_32F_output_port()``.
"""

from typing import Sequence

from pydrake.geometry import RenderEngineGlParams, SceneGraph
from pydrake.lcm import DrakeLcm
from pydrake.multibody.plant import MultibodyPlant
from pydrake.perception import BaseField, DepthImageToPointCloud
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmBuses
from pydrake.systems.sensors import ApplyCameraConfig, CameraConfig, PixelType, RgbdSensor

# Re-exported: the helper is pure pose math and lives with default_cameras() in
# the (leaf) config module so that config loading needs no diagram code.
from adadex_drake.config.perception import CameraPoseLookAt, PointCloudConfig
from adadex_drake.systems.object_point_cloud import ObjectPointCloudExtractor

__all__ = ["AddObjectCameras", "CameraPoseLookAt"]

#: Substring of SceneGraph.GetRendererTypeName() for Drake's VTK engine.
_VTK_TYPE_NAME = "RenderEngineVtk"


def _check_camera_config(camera: CameraConfig) -> None:
    """Rejects camera configs the point-cloud path cannot use, with the reason."""
    where = f"AddObjectCameras: camera {camera.name!r}"
    if not (camera.rgb and camera.depth):
        raise ValueError(f"{where} needs rgb=True and depth=True (the cloud is coloured)")
    renderer_class = camera.renderer_class
    if isinstance(renderer_class, RenderEngineGlParams) or renderer_class == "RenderEngineGl":
        # RenderEngineGl needs an X display, which the project's machines lack.
        raise ValueError(f"{where}: renderer_class must be RenderEngineVtk (or empty), not RenderEngineGl")
    if camera.output_delay != 0.0:
        raise ValueError(
            f"{where}: output_delay must be 0 (an RgbdSensorAsync has no on-demand "
            "rendering; the point cloud is pulled when a grasp is planned)")
    for field_name in ("X_BC", "X_BD"):
        X = getattr(camera, field_name).GetDeterministicValue()
        if not X.IsExactlyIdentity():
            # DepthImageToPointCloud's camera_pose is the sensor body pose X_WB;
            # it equals X_WD only when the depth (and registered colour) sensor
            # frames coincide with the body frame.
            raise ValueError(f"{where}: {field_name} must be the identity, got {X}")


def AddObjectCameras(
    builder: DiagramBuilder,
    *,
    plant: MultibodyPlant,
    scene_graph: SceneGraph,
    cameras: Sequence[CameraConfig],
    config: PointCloudConfig,
) -> tuple[ObjectPointCloudExtractor, dict[str, RgbdSensor]]:
    """Adds RGB-D cameras and the object point-cloud extractor to ``builder``.

    Each camera is added with Drake's ``ApplyCameraConfig``, which also
    registers the config's render engine with ``scene_graph`` on the first use
    of its ``renderer_name`` (the rest share it). Cameras sharing a name must
    agree on ``renderer_class``; the engine must turn out to be a
    RenderEngineVtk (checked). LCM image publishing is opted out of (no LCM bus,
    no UDP traffic): images are read from the sensors' ports.

    Args:
        builder: the diagram builder holding ``plant`` and ``scene_graph``.
        plant: the MultibodyPlant (before or after Finalize; the cameras'
            ``X_PB.base_frame`` must name one of its frames, e.g. "world").
        scene_graph: the plant's SceneGraph.
        cameras: camera configs, e.g. ``default_cameras(...)``; unique names,
            rgb and depth on, ``output_delay == 0``, identity ``X_BC``/``X_BD``.
        config: the point-cloud pipeline parameters.

    Returns:
        ``(extractor, sensors)``: the ``ObjectPointCloudExtractor`` (named
        "object_point_cloud_extractor"), and ``{camera name: RgbdSensor}`` in
        the order given. The converters are named
        ``depth_to_point_cloud_<name>``.

    Raises:
        ValueError: on an unusable camera list or config.
    """
    cameras = list(cameras)
    names = [camera.name for camera in cameras]
    if not cameras:
        raise ValueError("AddObjectCameras: no cameras given")
    if len(set(names)) != len(names):
        raise ValueError(f"AddObjectCameras: camera names must be unique, got {names}")
    for camera in cameras:
        _check_camera_config(camera)

    extractor = builder.AddNamedSystem(
        "object_point_cloud_extractor", ObjectPointCloudExtractor(names, config))
    # kLcmUrlMemqNull makes ApplyCameraConfig skip its LCM publishers. (With
    # lcm_buses=None alone it would create a default UDP-multicast DrakeLcm.)
    no_lcm = DrakeLcm(LcmBuses.kLcmUrlMemqNull)
    sensors: dict[str, RgbdSensor] = {}
    for camera in cameras:
        ApplyCameraConfig(config=camera, builder=builder, lcm_buses=None, plant=plant,
                          scene_graph=scene_graph, lcm=no_lcm)
        renderer_type = scene_graph.GetRendererTypeName(camera.renderer_name)
        if _VTK_TYPE_NAME not in renderer_type:
            raise ValueError(
                f"AddObjectCameras: camera {camera.name!r} renders with {renderer_type!r} "
                f"(renderer_name {camera.renderer_name!r}); only RenderEngineVtk renders headless here")
        sensor = builder.GetSubsystemByName(f"rgbd_sensor_{camera.name}")
        if not isinstance(sensor, RgbdSensor):
            raise TypeError(
                f"AddObjectCameras: expected an RgbdSensor for {camera.name!r}, got {type(sensor)}")
        sensors[camera.name] = sensor

        to_cloud = builder.AddNamedSystem(
            f"depth_to_point_cloud_{camera.name}",
            DepthImageToPointCloud(
                camera_info=sensor.default_depth_render_camera().core().intrinsics(),
                pixel_type=PixelType.kDepth32F,
                scale=1.0,
                fields=BaseField.kXYZs | BaseField.kRGBs,
            ),
        )
        builder.Connect(sensor.depth_image_32F_output_port(), to_cloud.depth_image_input_port())
        builder.Connect(sensor.color_image_output_port(), to_cloud.color_image_input_port())
        # X_WC: with the pose connected the converter emits world-frame points.
        builder.Connect(sensor.body_pose_in_world_output_port(), to_cloud.camera_pose_input_port())
        builder.Connect(to_cloud.point_cloud_output_port(),
                        extractor.get_camera_point_cloud_input_port(camera.name))
        builder.Connect(sensor.body_pose_in_world_output_port(),
                        extractor.get_camera_pose_input_port(camera.name))
    return extractor, sensors
