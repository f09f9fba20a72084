"""Conversions between Drake ``PointCloud`` and numpy arrays.

Drake stores a cloud column-wise: ``xyzs()`` is (3, N) float32 in metres and
``rgbs()`` is (3, N) uint8. The rest of the project uses row-wise numpy arrays:
``xyz`` (N, 3) float64 metres and ``rgb`` (N, 3) float in [0, 1]. The frame of
the points is whatever frame the cloud is expressed in; these helpers do not
transform anything.
"""

from typing import Optional

import numpy as np
from pydrake.perception import BaseField, Fields, PointCloud

__all__ = ["XYZ_RGB_FIELDS", "numpy_to_point_cloud", "point_cloud_to_numpy", "rgb_to_uint8"]

#: The fields of every cloud the perception path produces.
XYZ_RGB_FIELDS = Fields(BaseField.kXYZs | BaseField.kRGBs)


def point_cloud_to_numpy(pc: PointCloud) -> tuple[np.ndarray, Optional[np.ndarray]]:
    """Copies a Drake cloud into numpy arrays.

    Returns:
        ``(xyz, rgb)``: ``xyz`` (N, 3) float64 in the cloud's frame, metres,
        non-finite rows included as Drake has them; ``rgb`` (N, 3) float64 in
        [0, 1], or ``None`` if the cloud has no RGB field.

    Raises:
        ValueError: if the cloud has no XYZ field.
    """
    if not pc.has_xyzs():
        raise ValueError("point_cloud_to_numpy: the PointCloud has no XYZ field")
    xyz = np.array(pc.xyzs(), dtype=np.float64).T
    rgb = np.array(pc.rgbs(), dtype=np.float64).T / 255.0 if pc.has_rgbs() else None
    return xyz, rgb


def rgb_to_uint8(rgb) -> np.ndarray:
    """(N, 3) colours as uint8: uint8 input is kept, floats in [0, 1] are scaled.

    Float values outside [0, 1] are clipped (rendered colours never are; noisy
    or user colours may be).
    """
    rgb = np.asarray(rgb)
    if rgb.dtype == np.uint8:
        return rgb
    return np.round(np.clip(rgb.astype(np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def numpy_to_point_cloud(xyz, rgb=None) -> PointCloud:
    """Builds a Drake cloud from row-wise arrays.

    Args:
        xyz: (N, 3) positions, metres (stored as float32, as Drake does).
        rgb: (N, 3) colours, floats in [0, 1] or uint8; ``None`` gives an
            XYZ-only cloud.

    Returns:
        A ``PointCloud`` with fields kXYZs (| kRGBs when ``rgb`` is given).

    Raises:
        ValueError: on shapes that are not (N, 3) or that disagree.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"numpy_to_point_cloud: xyz must be (N, 3), got {xyz.shape}")
    if rgb is None:
        pc = PointCloud(new_size=xyz.shape[0], fields=Fields(BaseField.kXYZs))
    else:
        rgb = np.asarray(rgb)
        if rgb.shape != xyz.shape:
            raise ValueError(
                f"numpy_to_point_cloud: rgb shape {rgb.shape} must equal xyz shape {xyz.shape}"
            )
        pc = PointCloud(new_size=xyz.shape[0], fields=XYZ_RGB_FIELDS)
        pc.mutable_rgbs()[:] = rgb_to_uint8(rgb).T
    pc.mutable_xyzs()[:] = xyz.T
    return pc
