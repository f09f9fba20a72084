"""Configuration of the perception path: RGB-D cameras -> object point cloud.

Two pieces live here, both plain data that YAML scenarios can carry:

- :class:`PointCloudConfig`, the parameters of the segmentation / downsampling
  pipeline run by :func:`adadex_drake.systems.object_point_cloud.extract_object_cloud`
  (and its diagram wrapper ``ObjectPointCloudExtractor``). It loads with
  ``pydrake.common.yaml.yaml_load_typed(schema=PointCloudConfig, data=...)``
  and validates itself on construction.
- :func:`default_cameras`, three Drake ``CameraConfig`` s around the table
  looking at the object, for :func:`adadex_drake.diagrams.cameras.AddObjectCameras`.

Frames: ``W`` is the world frame (z up, the table top is the plane
``z = table_top_z``); ``C`` is a camera frame in Drake's convention (+z along the
optical axis, +x to the right of the image, +y down the image). All lengths are
metres.

This module is a leaf of the package (it imports only pydrake and numpy) so that
configuration can be loaded without pulling in open3d or building a diagram.
"""

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from pydrake.common.schema import Transform
from pydrake.common.yaml import yaml_load_typed
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraConfig

__all__ = [
    "CLUSTER_SELECTIONS",
    "OUTLIER_METHODS",
    "CameraPoseLookAt",
    "PointCloudConfig",
    "default_cameras",
    "load_point_cloud_config",
]

#: Accepted values of :attr:`PointCloudConfig.outlier_method`.
OUTLIER_METHODS = ("statistical", "radius", "none")
#: Accepted values of :attr:`PointCloudConfig.cluster_selection`.
CLUSTER_SELECTIONS = ("nearest", "largest")


def _check_vec3(name: str, value: Sequence[float]) -> None:
    if len(value) != 3:
        raise ValueError(f"PointCloudConfig.{name} must have 3 entries (x, y, z), got {list(value)}")
    if not all(math.isfinite(float(v)) for v in value):
        raise ValueError(f"PointCloudConfig.{name} must be finite, got {list(value)}")


@dataclass
class PointCloudConfig:
    """Parameters of the object point-cloud pipeline (world frame W, metres).

    The pipeline, in order (see ``extract_object_cloud``): drop non-finite
    points; add depth noise; crop to the AABB ``[crop_min, crop_max]``; drop the
    table (points with ``z < table_top_z + plane_margin``); voxel downsample;
    remove outliers; DBSCAN, keep one cluster (the object); farthest point
    sampling to ``num_points``.
    """

    #: Points in the output cloud (the grasp networks' input size). Fewer may
    #: come out only if fewer survive segmentation; see ``min_output_points``.
    num_points: int = 1024

    #: World-frame axis-aligned box of the workspace above the table, metres.
    #: The defaults are a 50 x 50 cm patch centred on the world origin, up to
    #: 35 cm above a table at z = 0 (taller than any object the hand grasps).
    crop_min: list[float] = field(default_factory=lambda: [-0.25, -0.25, -0.01])
    crop_max: list[float] = field(default_factory=lambda: [0.25, 0.25, 0.35])

    #: World z of the table surface, metres.
    table_top_z: float = 0.0

    #: Points less than this above the table top are treated as table and
    #: dropped, metres. 4 mm is two voxels (``voxel_size``): a voxel straddling
    #: the table/object seam averages table and object points, so one voxel of
    #: margin is not enough; and it is > 3 sigma of the 1 mm depth noise the
    #: noisy tests use, so noisy table points do not leak into the object
    #: cluster. Losing the object's bottom 4 mm is harmless for grasping: no
    #: fingertip can get that close to the table.
    plane_margin: float = 0.004

    #: Voxel-grid edge for downsampling, metres. 2 mm is about one pixel's
    #: footprint at 0.6 m with the default 320x240, 45 deg cameras (0.5 m / 240),
    #: so it merges the three cameras' overlapping samples without losing detail.
    voxel_size: float = 0.002

    #: Outlier removal after downsampling: "statistical" (open3d
    #: ``remove_statistical_outlier``), "radius" (``remove_radius_outlier``) or
    #: "none".
    outlier_method: str = "statistical"
    #: statistical: neighbours used for the mean distance; radius: minimum
    #: neighbours inside ``outlier_radius``. 20 is open3d's usual choice.
    outlier_neighbors: int = 20
    #: statistical: points whose mean neighbour distance is more than this many
    #: standard deviations above the cloud's mean are dropped.
    outlier_std_ratio: float = 2.0
    #: radius: neighbourhood radius, metres (5 voxels).
    outlier_radius: float = 0.01

    #: DBSCAN neighbourhood radius, metres. Must exceed the voxel spacing's
    #: diagonal (2.8 mm at 2 mm voxels) so a surface is connected; objects
    #: more than 6 mm apart stay in separate clusters.
    cluster_eps: float = 0.006
    #: DBSCAN density: neighbours within ``cluster_eps`` that make a core point.
    #: A 2 mm sampled surface has ~28 points in a 6 mm disc; 10 tolerates edges
    #: and thin parts.
    cluster_min_neighbors: int = 10
    #: Clusters smaller than this are never the object (specks, cables, noise).
    min_cluster_points: int = 50
    #: Which surviving cluster is the object: "nearest" (centroid nearest, in
    #: xy, the centre of the crop box; ties go to the larger) or "largest".
    cluster_selection: str = "nearest"

    #: If fewer points than this survive segmentation the output is an EMPTY
    #: cloud (nothing was seen, callers decide how to fail). Between this and
    #: ``num_points`` the survivors are repeated cyclically to ``num_points``.
    #: 32 points are too few to say anything about an object's shape.
    min_output_points: int = 32

    #: Standard deviation of zero-mean Gaussian noise on depth, metres. Applied
    #: along the camera ray when the camera pose is known, else isotropically
    #: in the world frame. 0 disables it.
    depth_noise_std: float = 0.0
    #: Seed of the depth noise (the rest of the pipeline is deterministic).
    seed: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> "PointCloudConfig":
        """Checks every field; raises ValueError naming the bad one.

        Runs on construction. ``yaml_load_typed`` builds the default object and
        then *assigns* the loaded fields, so it bypasses ``__post_init__``: use
        :func:`load_point_cloud_config`, or call this after loading. The
        pipeline entry points call it too.
        """
        # yaml_load_typed gives lists; Python callers may pass tuples/arrays.
        self.crop_min = [float(v) for v in self.crop_min]
        self.crop_max = [float(v) for v in self.crop_max]
        _check_vec3("crop_min", self.crop_min)
        _check_vec3("crop_max", self.crop_max)
        if not all(lo < hi for lo, hi in zip(self.crop_min, self.crop_max)):
            raise ValueError(
                f"PointCloudConfig.crop_min {self.crop_min} must be < crop_max "
                f"{self.crop_max} on every axis"
            )
        for name in ("table_top_z", "plane_margin", "voxel_size", "outlier_std_ratio",
                     "outlier_radius", "cluster_eps", "depth_noise_std"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"PointCloudConfig.{name} must be finite, got {getattr(self, name)}")
        if self.table_top_z + self.plane_margin >= self.crop_max[2]:
            raise ValueError(
                f"PointCloudConfig: table_top_z + plane_margin = "
                f"{self.table_top_z + self.plane_margin} m is not below crop_max[2] = "
                f"{self.crop_max[2]} m; nothing above the table could survive the crop"
            )
        positive = {
            "num_points": self.num_points,
            "voxel_size": self.voxel_size,
            "outlier_neighbors": self.outlier_neighbors,
            "outlier_std_ratio": self.outlier_std_ratio,
            "outlier_radius": self.outlier_radius,
            "cluster_eps": self.cluster_eps,
            "cluster_min_neighbors": self.cluster_min_neighbors,
            "min_cluster_points": self.min_cluster_points,
            "min_output_points": self.min_output_points,
        }
        for name, value in positive.items():
            if not value > 0:
                raise ValueError(f"PointCloudConfig.{name} must be > 0, got {value}")
        for name in ("plane_margin", "depth_noise_std", "seed"):
            if getattr(self, name) < 0:
                raise ValueError(f"PointCloudConfig.{name} must be >= 0, got {getattr(self, name)}")
        if self.min_output_points > self.num_points:
            raise ValueError(
                f"PointCloudConfig.min_output_points ({self.min_output_points}) must be <= "
                f"num_points ({self.num_points})"
            )
        if self.outlier_method not in OUTLIER_METHODS:
            raise ValueError(
                f"PointCloudConfig.outlier_method must be one of {OUTLIER_METHODS}, "
                f"got {self.outlier_method!r}"
            )
        if self.cluster_selection not in CLUSTER_SELECTIONS:
            raise ValueError(
                f"PointCloudConfig.cluster_selection must be one of {CLUSTER_SELECTIONS}, "
                f"got {self.cluster_selection!r}"
            )
        return self

    @property

    def crop_center_W(self) -> np.ndarray:
        """Centre of the crop box in the world frame, shape (3,), metres."""
        return 0.5 * (np.asarray(self.crop_min) + np.asarray(self.crop_max))


def load_point_cloud_config(*, data: str | None = None, filename: str | None = None,
                            child_name: str | None = None) -> PointCloudConfig:
    """Loads a :class:`PointCloudConfig` from YAML text or a file, validated.

    Fields missing from the YAML keep their defaults; unknown fields are errors
    (``yaml_load_typed``'s behaviour). ``child_name`` selects a sub-mapping,
    e.g. ``"point_cloud"`` inside a scenario file.
    """
    config = yaml_load_typed(schema=PointCloudConfig, data=data, filename=filename,
                             child_name=child_name)
    config.validate()
    return config


def CameraPoseLookAt(eye_W, target_W, up_W=(0.0, 0.0, 1.0)) -> RigidTransform:
    """Pose ``X_WC`` of a camera at ``eye_W`` looking at ``target_W``.

    Uses Drake's camera convention: +z_C points from the eye to the target
    (optical axis), +x_C to the right of the image and +y_C down the image, so
    that ``up_W`` (default world +z) appears up in the image.

    Args:
        eye_W: camera position in world, metres, shape (3,).
        target_W: point the optical axis passes through, world, metres.
        up_W: world direction to show as "up"; must not be parallel to the
            viewing direction.

    Raises:
        ValueError: if eye and target coincide or the view is parallel to up.
    """
    p_WE = np.asarray(eye_W, dtype=float).reshape(3)
    p_WT = np.asarray(target_W, dtype=float).reshape(3)
    up = np.asarray(up_W, dtype=float).reshape(3)
    forward = p_WT - p_WE
    distance = np.linalg.norm(forward)
    if distance < 1e-9:
        raise ValueError(f"CameraPoseLookAt: eye {p_WE} and target {p_WT} coincide")
    z_C = forward / distance
    right = np.cross(z_C, up)
    if np.linalg.norm(right) < 1e-6 * max(np.linalg.norm(up), 1e-12):
        raise ValueError(
            f"CameraPoseLookAt: viewing direction {z_C} is parallel to up_W {up}; "
            "pass another up_W"
        )
    x_C = right / np.linalg.norm(right)
    y_C = np.cross(z_C, x_C)  # Right-handed: z x x = y, pointing "down" the image.
    R_WC = RotationMatrix(np.column_stack([x_C, y_C, z_C]))
    return RigidTransform(R_WC, p_WE)


def default_cameras(
    table_top_z: float,
    target_p_W,
    *,
    distance: float = 0.6,
    width: int = 320,
    height: int = 240,
    fov_y_degrees: float = 45.0,
    renderer_name: str = "object_cameras_vtk",
) -> list[CameraConfig]:
    """Three RGB-D cameras around the table, all looking at ``target_p_W``.

    "Front" is the -x side of the target (a viewer there faces +x):

    - ``front_left``: azimuth 135 deg (at -x, +y), 30 deg above the target;
      sees the -x and +y faces and the top.
    - ``front_right``: azimuth -135 deg (at -x, -y), 30 deg above; sees -x, -y.
    - ``overhead``: behind (+x), 65 deg above; sees the top and the +x face.

    Together they see every face of a box on the table except its bottom. The
    intrinsics (320x240, 45 deg vertical field of view) give ~2 mm pixels at
    0.6 m, matching :attr:`PointCloudConfig.voxel_size`. With VTK on a CPU
    each render takes a few ms once the engine is warm (the first ~1 s); the
    point processing (~60 ms) dominates a cloud evaluation.

    Args:
        table_top_z: world z of the table surface, metres. Cameras are never
            placed below ``table_top_z + 0.05``.
        target_p_W: point the cameras look at, world, metres (e.g. the object's
            expected centre).
        distance: eye-to-target distance, metres.
        width, height: image size, pixels.
        fov_y_degrees: vertical field of view, degrees.
        renderer_name: the shared RenderEngineVtk's name (one engine renders
            all three cameras, which is cheaper than three engines).

    Returns:
        Drake ``CameraConfig`` s with ``X_PB`` relative to ``"world"``, RGB and
        depth on, label off, ``renderer_class="RenderEngineVtk"``.
    """
    p_WT = np.asarray(target_p_W, dtype=float).reshape(3)
    if not np.all(np.isfinite(p_WT)):
        raise ValueError(f"default_cameras: target_p_W must be finite, got {p_WT}")
    if not distance > 0:
        raise ValueError(f"default_cameras: distance must be > 0, got {distance}")
    # (name, azimuth about world z from +x, elevation above the target), degrees.
    placements = (
        ("front_left", 135.0, 30.0),
        ("front_right", -135.0, 30.0),
        ("overhead", 0.0, 65.0),
    )
    cameras = []
    for name, azimuth_deg, elevation_deg in placements:
        az, el = math.radians(azimuth_deg), math.radians(elevation_deg)
        offset = distance * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        p_WE = p_WT + offset
        # Keep the eye clear of the table even for a target near its surface.
        p_WE[2] = max(p_WE[2], table_top_z + 0.05)
        X_PB = Transform(CameraPoseLookAt(p_WE, p_WT))
        X_PB.base_frame = "world"
        cameras.append(
            CameraConfig(
                name=name,
                width=width,
                height=height,
                focal=CameraConfig.FovDegrees(y=fov_y_degrees),
                X_PB=X_PB,
                renderer_name=renderer_name,
                renderer_class="RenderEngineVtk",
                rgb=True,
                depth=True,
                label=False,
                # The depth range must lie inside the clipping range. 0.1 m is
                # closer than any sensible mount; 2.0 m is past the table's far
                # edge from `distance` = 0.6 m, so nothing useful is clipped.
                clipping_near=0.05,
                clipping_far=3.0,
                z_near=0.1,
                z_far=2.0,
            )
        )
    return cameras
