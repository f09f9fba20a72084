"""Segment the grasp target out of merged RGB-D point clouds.

:func:`extract_object_cloud` is the whole pipeline as a pure function of numpy
arrays (testable and reusable offline, e.g. for dataset generation);
:class:`ObjectPointCloudExtractor` wraps it as a Drake ``LeafSystem`` that merges
one world-frame cloud per camera into ``object.point_cloud``.

All positions are in the world frame W, metres. Colours are floats in [0, 1] in
numpy and uint8 in Drake ``PointCloud`` s (as Drake stores them).
"""

import logging
from typing import Optional, Sequence

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.perception import PointCloudConfig
from adadex_drake.systems.point_cloud_utils import (
    XYZ_RGB_FIELDS,
    numpy_to_point_cloud,
    point_cloud_to_numpy,
)

__all__ = ["ObjectPointCloudExtractor", "extract_object_cloud"]

_log = logging.getLogger(__name__)


def _import_open3d():
    """Imports open3d lazily, with an actionable message when it cannot load.

    Lazy so that importing this module (e.g. to build a diagram or read its
    docs) does not need open3d's native libraries. The Linux wheel links
    ``libusb-1.0.so.0``, which minimal Debian images lack.
    """
    try:
        import open3d
    except ImportError as e:
        raise ImportError(
            f"extract_object_cloud needs open3d, which failed to import ({e}). "
            "If a shared library such as libusb-1.0.so.0 is missing, install it "
            "(Debian/Ubuntu: apt-get install libusb-1.0-0)."
        ) from e
    return open3d


def _empty() -> tuple[np.ndarray, np.ndarray]:
    return np.zeros((0, 3)), np.zeros((0, 3))


def _as_rgb_float(rgb, n: int, index: int) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.shape != (n, 3):
        raise ValueError(f"extract_object_cloud: cloud {index} rgb has shape {rgb.shape}, expected ({n}, 3)")
    if rgb.dtype == np.uint8:
        return rgb.astype(np.float64) / 255.0
    return rgb.astype(np.float64)


def add_depth_noise(p_WQ: np.ndarray, X_WC: Optional[RigidTransform], std: float,
                     rng: np.random.Generator) -> np.ndarray:
    """Perturbs points by Gaussian depth noise of standard deviation ``std`` (m).

    With the camera pose ``X_WC``, each point's camera-frame depth z (along the
    optical axis +z_C) becomes z + e, e ~ N(0, std^2), and the point slides
    along its pixel's ray: p' = p_WC + (p - p_WC) (1 + e / z). That is what a
    depth sensor's error does. Without a pose, isotropic N(0, std^2 I) noise is
    added in W: the same magnitude per axis, but it also blurs surfaces
    sideways; documented as the fallback.
    """
    if X_WC is None:
        return p_WQ + std * rng.standard_normal(p_WQ.shape)
    noise = rng.standard_normal(p_WQ.shape[0])
    p_WC = X_WC.translation()
    z_C = X_WC.rotation().matrix()[:, 2]
    p_CQ_W = p_WQ - p_WC
    depth = p_CQ_W @ z_C
    # Points behind or at the camera cannot come from a depth image; leave them.
    scale = np.where(depth > 1e-6, 1.0 + std * noise / np.maximum(depth, 1e-6), 1.0)
    return p_WC + p_CQ_W * scale[:, None]


def _select_cluster(xyz: np.ndarray, labels: np.ndarray, config: PointCloudConfig) -> np.ndarray:
    """Boolean mask of the object cluster (all False if none qualifies)."""
    best_label, best_key = None, None
    center_xy = config.crop_center_W[:2]
    for label in np.unique(labels):
        if label < 0:  # DBSCAN noise.
            continue
        members = labels == label
        count = int(members.sum())
        if count < config.min_cluster_points:
            continue
        if config.cluster_selection == "largest":
            key = (-count,)
        else:  # "nearest": xy distance of the centroid, then size.
            key = (float(np.linalg.norm(xyz[members, :2].mean(axis=0) - center_xy)), -count)
        if best_key is None or key < best_key:
            best_label, best_key = label, key
    if best_label is None:
        return np.zeros(len(xyz), dtype=bool)
    return labels == best_label


def extract_object_cloud(
    clouds_xyz_rgb: Sequence[tuple],
    config: PointCloudConfig,
    rng: Optional[np.random.Generator] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Merges camera clouds and returns the object's downsampled cloud.

    Args:
        clouds_xyz_rgb: one entry per camera, ``(p_WQ, rgb)`` or
            ``(p_WQ, rgb, X_WC)``: ``p_WQ`` (N, 3) points in the world frame,
            metres (non-finite rows, i.e. pixels without depth, are allowed and
            dropped); ``rgb`` (N, 3) floats in [0, 1] or uint8; ``X_WC`` the
            depth camera's pose in world (``RigidTransform``), used to put depth
            noise along the camera rays.
        config: pipeline parameters (validated here).
        rng: source of the depth noise; ``None`` means
            ``np.random.default_rng(config.seed)``. Unused when
            ``config.depth_noise_std == 0``.

    Returns:
        ``(xyz, rgb)``: (num_points, 3) float64 world-frame points and
        (num_points, 3) float64 colours in [0, 1]; or two (0, 3) arrays when
        fewer than ``config.min_output_points`` points survive segmentation
        (e.g. no object in view). Never raises for an empty scene: callers that
        need an object check ``len(xyz) == 0`` and fail their own way.

    Steps: drop non-finite points; depth noise; crop to the AABB; drop points
    below ``table_top_z + plane_margin``; voxel downsample (open3d, colours
    averaged); outlier removal (open3d); DBSCAN (open3d), keep the cluster
    selected by ``cluster_selection``; farthest point sampling (fpsample) to
    ``num_points``, started at the point farthest from the cluster centroid. If
    fewer than ``num_points`` but at least ``min_output_points`` remain, all of
    them are kept and repeated cyclically to ``num_points`` (duplicates, not new
    samples). Deterministic for a fixed input and rng state: the voxel output
    is sorted before any order-dependent step.
    """
    config.validate()
    if rng is None:
        rng = np.random.default_rng(config.seed)

    # 1-2. Validate, drop non-finite rows, add depth noise, merge.
    xyz_parts, rgb_parts = [], []
    for index, entry in enumerate(clouds_xyz_rgb):
        if len(entry) not in (2, 3):
            raise ValueError(
                f"extract_object_cloud: cloud {index} must be (xyz, rgb) or (xyz, rgb, X_WC), "
                f"got a tuple of {len(entry)}"
            )
        xyz = np.asarray(entry[0], dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise ValueError(f"extract_object_cloud: cloud {index} xyz must be (N, 3), got {xyz.shape}")
        rgb = _as_rgb_float(entry[1], xyz.shape[0], index)
        X_WC = entry[2] if len(entry) == 3 else None
        finite = np.all(np.isfinite(xyz), axis=1)
        xyz, rgb = xyz[finite], rgb[finite]
        if config.depth_noise_std > 0 and len(xyz):
            xyz = add_depth_noise(xyz, X_WC, config.depth_noise_std, rng)
        xyz_parts.append(xyz)
        rgb_parts.append(rgb)
    if not xyz_parts:
        return _empty()
    xyz, rgb = np.concatenate(xyz_parts), np.concatenate(rgb_parts)
    counts = {"finite": len(xyz)}

    # 3-4. Workspace crop and table removal.
    keep = np.all((xyz >= config.crop_min) & (xyz <= config.crop_max), axis=1)
    keep &= xyz[:, 2] >= config.table_top_z + config.plane_margin
    xyz, rgb = xyz[keep], rgb[keep]
    counts["cropped"] = len(xyz)
    if len(xyz) < config.min_output_points:
        _log.debug("extract_object_cloud: too few points after crop: %s", counts)
        return _empty()

    # 5. Voxel downsample, then a canonical (lexicographic) order so that the
    # order-dependent steps below never depend on open3d's hash-map order.
    o3d = _import_open3d()
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    pcd.colors = o3d.utility.Vector3dVector(rgb)
    pcd = pcd.voxel_down_sample(config.voxel_size)
    xyz, rgb = np.asarray(pcd.points), np.asarray(pcd.colors)
    order = np.lexsort((xyz[:, 2], xyz[:, 1], xyz[:, 0]))
    xyz, rgb = xyz[order], rgb[order]
    counts["voxelized"] = len(xyz)

    # 6. Outlier removal.
    if config.outlier_method != "none" and len(xyz) > config.outlier_neighbors:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
        if config.outlier_method == "statistical":
            _, inliers = pcd.remove_statistical_outlier(
                nb_neighbors=config.outlier_neighbors, std_ratio=config.outlier_std_ratio)
        else:
            _, inliers = pcd.remove_radius_outlier(
                nb_points=config.outlier_neighbors, radius=config.outlier_radius)
        inliers = np.sort(np.asarray(inliers, dtype=np.int64))
        xyz, rgb = xyz[inliers], rgb[inliers]
    counts["inliers"] = len(xyz)
    if len(xyz) < config.min_output_points:
        _log.debug("extract_object_cloud: too few points after outlier removal: %s", counts)
        return _empty()

    # 7. DBSCAN; keep the object cluster.
    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz))
    labels = np.asarray(
        pcd.cluster_dbscan(eps=config.cluster_eps, min_points=config.cluster_min_neighbors,
                           print_progress=False))
    members = _select_cluster(xyz, labels, config)
    xyz, rgb = xyz[members], rgb[members]
    counts["cluster"] = len(xyz)
    if len(xyz) < config.min_output_points:
        _log.debug("extract_object_cloud: no object cluster: %s", counts)
        return _empty()

    # 8. Farthest point sampling (or cyclic padding) to exactly num_points.
    n = config.num_points
    if len(xyz) >= n:
        import fpsample  # Local like open3d: only the pipeline needs it.

        start = int(np.argmax(np.linalg.norm(xyz - xyz.mean(axis=0), axis=1)))
        # Vanilla FPS is exact and ~20 ms for 8k points, a third of the pipeline.
        index = np.asarray(fpsample.fps_sampling(xyz, n, start_idx=start), dtype=np.int64)
    else:
        index = np.resize(np.arange(len(xyz)), n)
    _log.debug("extract_object_cloud: %s -> %d", counts, n)
    return xyz[index], np.clip(rgb[index], 0.0, 1.0)


class ObjectPointCloudExtractor(LeafSystem):
    """Merges per-camera world-frame clouds into the object's point cloud.

    .. pydrake_system::

        name: ObjectPointCloudExtractor
        input_ports:
        - camera_<name>.point_cloud (one per camera)
        - camera_<name>.camera_pose (one per camera, optional)
        output_ports:
        - object.point_cloud

    Ports:
        ``camera_<name>.point_cloud``: AbstractValue ``PointCloud`` with kXYZs
        and kRGBs, points in the WORLD frame (e.g. a
        ``DepthImageToPointCloud`` whose ``camera_pose`` input is connected).
        Must be connected.

        ``camera_<name>.camera_pose``: AbstractValue ``RigidTransform``
        ``X_WC`` of that depth camera. Optional: when connected, depth noise is
        applied along the camera's rays, else isotropically in W.

        ``object.point_cloud``: AbstractValue ``PointCloud`` (kXYZs | kRGBs,
        rgb uint8) of exactly ``config.num_points`` world-frame points on the
        object, or an EMPTY cloud when fewer than ``config.min_output_points``
        survive (no object in view). Callers that need an object raise on
        ``size() == 0``.

    The output is pull-based and expensive: evaluating it renders every camera
    and runs :func:`extract_object_cloud`; with three 320x240 VTK cameras on a
    2-core CPU that is ~0.1 s (a few ms per render, the rest point processing),
    and ~1 s for the first evaluation in a process (render engine start-up).
    Evaluate it when a grasp is planned, not every physics step. It is a pure
    function of the context: the depth noise is seeded from ``(config.seed,
    time in microseconds)``, so re-evaluating the same context gives the same
    cloud (Drake's cache stays valid) while different times give fresh noise.
    """

    def __init__(self, camera_names: Sequence[str], config: PointCloudConfig):
        """
        Args:
            camera_names: camera names, one pair of input ports each; unique,
                non-empty.
            config: pipeline parameters (validated here).
        """
        super().__init__()
        names = list(camera_names)
        if not names:
            raise ValueError("ObjectPointCloudExtractor needs at least one camera name")
        if len(set(names)) != len(names) or not all(names):
            raise ValueError(
                f"ObjectPointCloudExtractor: camera names must be unique and non-empty, got {names}")
        config.validate()
        self._config = config
        self._camera_names = names
        self._cloud_ports = {}
        self._pose_ports = {}
        for name in names:
            self._cloud_ports[name] = self.DeclareAbstractInputPort(
                f"camera_{name}.point_cloud", AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
            self._pose_ports[name] = self.DeclareAbstractInputPort(
                f"camera_{name}.camera_pose", AbstractValue.Make(RigidTransform()))
        self._output_port = self.DeclareAbstractOutputPort(
            "object.point_cloud",
            lambda: AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)),
            self._calc_object_point_cloud,
        )

    @property
    def config(self) -> PointCloudConfig:
        return self._config

    @property
    def camera_names(self) -> list[str]:
        return list(self._camera_names)

    def get_camera_point_cloud_input_port(self, camera_name: str):
        """The ``camera_<camera_name>.point_cloud`` input port."""
        return self._cloud_ports[self._check_name(camera_name)]

    def get_camera_pose_input_port(self, camera_name: str):
        """The ``camera_<camera_name>.camera_pose`` input port (X_WC)."""
        return self._pose_ports[self._check_name(camera_name)]

    def get_point_cloud_output_port(self):
        """The ``object.point_cloud`` output port."""
        return self._output_port

    def _check_name(self, camera_name: str) -> str:
        if camera_name not in self._cloud_ports:
            raise KeyError(
                f"ObjectPointCloudExtractor has no camera {camera_name!r}; cameras: {self._camera_names}")
        return camera_name

    def _calc_object_point_cloud(self, context, output) -> None:
        clouds = []
        for name in self._camera_names:
            cloud_port = self._cloud_ports[name]
            if not cloud_port.HasValue(context):
                raise RuntimeError(
                    f"ObjectPointCloudExtractor: input port '{cloud_port.get_name()}' is not connected")
            xyz, rgb = point_cloud_to_numpy(cloud_port.Eval(context))
            if rgb is None:
                raise RuntimeError(
                    f"ObjectPointCloudExtractor: '{cloud_port.get_name()}' has no RGB field; "
                    "build the cloud with BaseField.kXYZs | BaseField.kRGBs")
            pose_port = self._pose_ports[name]
            if pose_port.HasValue(context):
                clouds.append((xyz, rgb, pose_port.Eval(context)))
            else:
                clouds.append((xyz, rgb))
        # Time-keyed seed: the output stays a pure function of the context.
        time_us = int(round(context.get_time() * 1e6)) & 0xFFFFFFFFFFFFFFFF
        rng = np.random.default_rng(np.random.SeedSequence([self._config.seed, time_us]))
        xyz, rgb = extract_object_cloud(clouds, self._config, rng)
        output.set_value(numpy_to_point_cloud(xyz, rgb))
