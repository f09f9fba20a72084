"""Tactile-mapped object point cloud P_vt (paper Sec. 3.6): object points labelled with the touching pad.

Each point of the object cloud becomes a row of 13 floats, the P_vt columns of the architecture notes::

    x y z  r g b  k  c1 c2 c3 c4 c5 c6

- ``x y z``: the point, in the frame of the input cloud. :class:`TactilePointCloudMapper` works in the
  world frame W (the station's ``object.point_cloud`` and ``tactile.contact_points_W`` are both in W);
  the data engine transforms P_vt to the object frame O itself (rotate/translate the xyz columns only).
- ``r g b``: colour in [0, 1].
- ``k``: the contact label, 1..6 = ff, mf, rf, lf, th, palm: the id of the *nearest* active pad whose
  contact point lies within ``mapping_radius`` of the point; 0 when no active pad is that close. A point
  near two active pads takes the nearer one (exactly equal distances go to the lower pad id).
- ``c1..c6``: the paper's tactile intensity vector c_i in [0, 1]^6 (pads 1..6). Points with k > 0 carry
  the full 6-vector of the current intensities (the paper attaches c to the contact-labelled points);
  points with k = 0 carry zeros, so a point's c is non-zero only where the hand touches and the
  classifier cannot read the hand's tactile state off points far from any contact.

A pad is "active" where ``in_contact`` > 0.5 (the sensor's 0/1 output), i.e. its force exceeds the
paper's 0.01 N threshold.
"""

from __future__ import annotations

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.systems.point_cloud_utils import XYZ_RGB_FIELDS, point_cloud_to_numpy

__all__ = ["P_VT_COLUMNS", "P_VT_DIM", "TactilePointCloudMapper", "map_tactile"]

#: Column names of P_vt, in order.
P_VT_COLUMNS = ("x", "y", "z", "r", "g", "b", "k", "c1", "c2", "c3", "c4", "c5", "c6")
P_VT_DIM = len(P_VT_COLUMNS)  # 13


def _pad_vector(name: str, value, width: int = 1) -> np.ndarray:
    a = np.asarray(value, dtype=np.float64)
    if a.size != NUM_PADS * width:
        shape = f"({NUM_PADS},)" if width == 1 else f"({NUM_PADS}, {width}) or ({NUM_PADS * width},)"
        raise ValueError(f"map_tactile: {name} must have shape {shape}, got {a.shape}")
    return a.reshape(NUM_PADS, width) if width > 1 else a.reshape(NUM_PADS)


def map_tactile(xyz, rgb, in_contact, intensity, contact_points_W, radius: float) -> np.ndarray:
    """Labels an object cloud with the active pads' contacts: the P_vt array.

    Args:
      xyz: (N, 3) points, m, in the same frame as ``contact_points_W`` (world for the station).
      rgb: (N, 3) colours, uint8 or floats in [0, 1].
      in_contact: (6,) pad activity, truthy (> 0.5) where active; bool or the sensor's 0/1 floats.
      intensity: (6,) pad intensities in [0, 1].
      contact_points_W: (6, 3) or (18,) pad contact points, m; read only for active pads (so inactive
        rows may be zeros or NaN).
      radius: mapping radius, m (``TactileConfig.mapping_radius``).

    Returns:
      (N, 13) float32: x y z r g b k c1..c6, see the module docstring.

    Raises:
      ValueError: on an empty cloud, non-finite points or colours, bad shapes, intensities outside [0, 1],
        a non-finite contact point of an active pad, or a non-positive radius.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"map_tactile: xyz must be (N, 3), got {xyz.shape}")
    if xyz.shape[0] == 0:
        raise ValueError("map_tactile: the object point cloud is empty; there is nothing to map touch onto "
                         "(was the object segmented out of the camera clouds?)")
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if bad.any():
        raise ValueError(f"map_tactile: {int(bad.sum())} of {len(xyz)} points are not finite (NaN/inf); "
                         "drop pixels without depth before mapping")
    rgb = np.asarray(rgb)
    if rgb.shape != xyz.shape:
        raise ValueError(f"map_tactile: rgb must be (N, 3) like xyz {xyz.shape}, got {rgb.shape}")
    if rgb.dtype == np.uint8:
        rgb = rgb.astype(np.float64) / 255.0
    else:
        rgb = rgb.astype(np.float64)
        if not np.all(np.isfinite(rgb)):
            raise ValueError("map_tactile: rgb has non-finite entries")
        if rgb.min() < 0.0 or rgb.max() > 1.0:
            raise ValueError(f"map_tactile: float rgb must lie in [0, 1], got [{rgb.min()}, {rgb.max()}]")
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"map_tactile: radius must be > 0 m, got {radius}")
    active = _pad_vector("in_contact", in_contact) > 0.5
    c = _pad_vector("intensity", intensity)
    if not np.all(np.isfinite(c)) or c.min() < 0.0 or c.max() > 1.0:
        raise ValueError(f"map_tactile: intensity must lie in [0, 1], got {c}")
    points = _pad_vector("contact_points_W", contact_points_W, width=3)
    if not np.all(np.isfinite(points[active])):
        raise ValueError(f"map_tactile: active pads {list(np.flatnonzero(active) + 1)} need finite contact "
                         f"points, got {points[active].tolist()}")

    n = xyz.shape[0]
    out = np.zeros((n, P_VT_DIM), dtype=np.float32)
    out[:, 0:3] = xyz
    out[:, 3:6] = rgb
    if active.any():
        pads = np.flatnonzero(active)  # ascending: argmin's first-index rule gives ties to the lower id
        dist = np.linalg.norm(xyz[:, None, :] - points[None, pads, :], axis=2)  # (N, active)
        nearest = np.argmin(dist, axis=1)
        touched = dist[np.arange(n), nearest] <= radius
        out[touched, 6] = pads[nearest[touched]] + 1
        out[touched, 7:13] = c
    return out


class TactilePointCloudMapper(LeafSystem):
    """Fuses the object point cloud with the pads' contacts into the tactile-mapped cloud P_vt.

    .. pydrake_system::

        name: TactilePointCloudMapper
        input_ports:
        - object.point_cloud
        - tactile.in_contact
        - tactile.intensity
        - tactile.contact_points_W
        output_ports:
        - tactile.mapped_cloud

    Ports (all positions in the world frame W):

    - ``object.point_cloud``: AbstractValue ``PointCloud`` with kXYZs and kRGBs (e.g. the station's
      ``object.point_cloud``). Empty or non-finite clouds are errors.
    - ``tactile.in_contact``: (6,) 0/1 per pad (``TactileSensor``).
    - ``tactile.intensity``: (6,) in [0, 1].
    - ``tactile.contact_points_W``: (18,) pad-major contact points, m.
    - ``tactile.mapped_cloud``: AbstractValue holding a numpy float32 array (N, 13), columns
      ``x y z r g b k c1..c6`` (see :func:`map_tactile` and the module docstring).

    The output is pull-based (evaluated when asked, cached on its inputs): the mapping is vectorized
    numpy, cheap enough to run whenever the refinement stage wants a fresh P_vt.
    """

    def __init__(self, config: TactileConfig | None = None):
        """
        Args:
          config: only ``mapping_radius`` (m) is used here (validated).
        """
        super().__init__()
        config = config or TactileConfig()
        config.validate()
        self._config = config
        self._cloud_port = self.DeclareAbstractInputPort(
            "object.point_cloud", AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._in_contact_port = self.DeclareVectorInputPort("tactile.in_contact", NUM_PADS)
        self._intensity_port = self.DeclareVectorInputPort("tactile.intensity", NUM_PADS)
        self._points_port = self.DeclareVectorInputPort("tactile.contact_points_W", 3 * NUM_PADS)
        self._mapped_port = self.DeclareAbstractOutputPort(
            "tactile.mapped_cloud",
            lambda: AbstractValue.Make(np.zeros((0, P_VT_DIM), dtype=np.float32)),
            self._calc_mapped_cloud,
        )

    @property
    def config(self) -> TactileConfig:
        return self._config

    def get_point_cloud_input_port(self):
        """The ``object.point_cloud`` input port (AbstractValue PointCloud, world frame)."""
        return self._cloud_port

    def get_in_contact_input_port(self):
        """The ``tactile.in_contact`` input port, (6,) 0/1."""
        return self._in_contact_port

    def get_intensity_input_port(self):
        """The ``tactile.intensity`` input port, (6,)."""
        return self._intensity_port

    def get_contact_points_input_port(self):
        """The ``tactile.contact_points_W`` input port, (18,) m in world."""
        return self._points_port

    def get_mapped_cloud_output_port(self):
        """The ``tactile.mapped_cloud`` output port: numpy float32 (N, 13)."""
        return self._mapped_port

    def _calc_mapped_cloud(self, context, output) -> None:
        for port in (self._cloud_port, self._in_contact_port, self._intensity_port, self._points_port):
            if not port.HasValue(context):
                raise RuntimeError(f"TactilePointCloudMapper: input port '{port.get_name()}' is not connected")
        xyz, rgb = point_cloud_to_numpy(self._cloud_port.Eval(context))
        if rgb is None:
            raise ValueError("TactilePointCloudMapper: 'object.point_cloud' has no RGB field; P_vt needs "
                             "colour (build the cloud with BaseField.kXYZs | BaseField.kRGBs)")
        mapped = map_tactile(xyz, rgb, self._in_contact_port.Eval(context), self._intensity_port.Eval(context),
                             self._points_port.Eval(context), self._config.mapping_radius)
        output.set_value(mapped)
