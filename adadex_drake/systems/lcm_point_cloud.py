"""LCM codec of an RGB-D camera's point cloud: Drake's `lcmt_point_cloud`.

`lcmt_point_cloud` is self-describing (like ROS `sensor_msgs/PointCloud2`): `fields` name each
per-point value with its byte offset, type and count; `data` holds `width * height` points of
`point_step` bytes. What the encoder writes (an unorganized cloud, `height` 1):

  frame_name  "world" (points p_WQ) or the camera frame's name (points p_CQ; the receiver turns them
              into W with the calibrated X_WC of `HardwareCameraConfig`)
  fields      x, y, z: FLOAT32 at bytes 0, 4, 8 (m);  rgb: 3 x UINT8 at byte 12;  point_step 16
  flags       IS_STRICTLY_FINITE when every point is finite; little-endian (IS_BIGENDIAN unset)

What the decoder accepts (so a bridge can forward a driver's buffer unchanged): x, y, z as FLOAT32 or
FLOAT64 at any offsets; rgb optional, either 3 or 4 UINT8 (r, g, b[, a]) or one packed FLOAT32/UINT32
(0x00RRGGBB, the ROS/PCL convention); either byte order (IS_BIGENDIAN); organized or not; non-finite
points (pixels without depth) are dropped. Units metres.

Systems:
  PointCloudEncoder: point_cloud (PointCloud, xyz [+ rgb]) -> lcm_message
  LcmToPointCloud: lcm_message -> point_cloud (PointCloud kXYZs | kRGBs, WORLD frame; empty before
    the first message)
"""

import numpy as np
from drake import lcmt_point_cloud, lcmt_point_cloud_field
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.perception import PointCloud
from pydrake.systems.framework import LeafSystem

from adadex_drake.systems.lcm_serializer import MessageLayoutError
from adadex_drake.systems.point_cloud_utils import (
    XYZ_RGB_FIELDS,
    numpy_to_point_cloud,
    point_cloud_to_numpy,
    rgb_to_uint8,
)

__all__ = ["LcmToPointCloud", "PointCloudEncoder", "check_point_cloud", "decode_point_cloud",
           "point_cloud_message"]

_F = lcmt_point_cloud_field
_NUMPY_TYPE = {_F.INT8: "i1", _F.UINT8: "u1", _F.INT16: "i2", _F.UINT16: "u2", _F.INT32: "i4", _F.UINT32: "u4",
               _F.FLOAT32: "f4", _F.FLOAT64: "f8"}
_SIZE = {_F.INT8: 1, _F.UINT8: 1, _F.INT16: 2, _F.UINT16: 2, _F.INT32: 4, _F.UINT32: 4, _F.FLOAT32: 4,
         _F.FLOAT64: 8}
# Grey for clouds without colour: the segmentation needs an rgb field.
_GREY = 128


def _field(name: str, offset: int, datatype: int, count: int):
    f = lcmt_point_cloud_field()
    f.name, f.byte_offset, f.datatype, f.count = name, offset, datatype, count
    return f


def point_cloud_message(xyz, rgb=None, *, frame_name: str, utime: int) -> lcmt_point_cloud:
    """An unorganized cloud message: xyz (N, 3) m in `frame_name`; rgb (N, 3) uint8 or floats in [0, 1]."""
    xyz = np.asarray(xyz, dtype=np.float64).reshape(-1, 3)
    n = len(xyz)
    points = np.zeros(n, dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3), ("pad", "u1")])
    points["xyz"] = xyz
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.shape != (n, 3):
            raise ValueError(f"point cloud: rgb has shape {rgb.shape}, expected ({n}, 3)")
        points["rgb"] = rgb_to_uint8(rgb)
    msg = lcmt_point_cloud()
    msg.utime = int(utime)
    msg.frame_name = frame_name
    msg.width, msg.height = n, 1
    msg.fields = [_field("x", 0, _F.FLOAT32, 1), _field("y", 4, _F.FLOAT32, 1), _field("z", 8, _F.FLOAT32, 1)]
    if rgb is not None:
        msg.fields.append(_field("rgb", 12, _F.UINT8, 3))
    msg.num_fields = len(msg.fields)
    msg.flags = lcmt_point_cloud.IS_STRICTLY_FINITE if np.all(np.isfinite(xyz)) else 0
    msg.point_step = 16
    msg.row_step = 16 * n
    msg.filler_size, msg.filler = 0, []
    msg.data = points.tobytes()
    msg.data_size = len(msg.data)
    return msg


def _fields_by_name(msg) -> dict:
    return {f.name: f for f in msg.fields}


def check_point_cloud(msg, expected_frame: str | None = None) -> None:
    """Raises MessageLayoutError unless the buffer is consistent and x, y, z are readable."""
    if expected_frame is not None and msg.frame_name != expected_frame:
        raise MessageLayoutError(f"point cloud: frame_name is {msg.frame_name!r}, expected {expected_frame!r}")
    if msg.num_fields != len(msg.fields):
        raise MessageLayoutError(f"point cloud: num_fields {msg.num_fields} but {len(msg.fields)} fields")
    if msg.width < 0 or msg.height < 0 or msg.point_step <= 0:
        raise MessageLayoutError(f"point cloud: bad size width {msg.width}, height {msg.height}, "
                                 f"point_step {msg.point_step}")
    expected = msg.width * msg.height * msg.point_step
    if msg.data_size != len(msg.data) or len(msg.data) != expected:
        raise MessageLayoutError(f"point cloud: data has {len(msg.data)} bytes (data_size {msg.data_size}); "
                                 f"width x height x point_step = {expected}")
    if msg.height > 1 and msg.row_step != msg.width * msg.point_step:
        raise MessageLayoutError(f"point cloud: row_step {msg.row_step} != width x point_step")
    fields = _fields_by_name(msg)
    for f in msg.fields:
        if f.datatype not in _SIZE or f.count < 1:
            raise MessageLayoutError(f"point cloud: field {f.name!r} has datatype {f.datatype}, count {f.count}")
        if f.byte_offset < 0 or f.byte_offset + _SIZE[f.datatype] * f.count > msg.point_step:
            raise MessageLayoutError(f"point cloud: field {f.name!r} runs past point_step {msg.point_step}")
    for name in "xyz":
        f = fields.get(name)
        if f is None or f.datatype not in (_F.FLOAT32, _F.FLOAT64) or f.count != 1:
            raise MessageLayoutError(f"point cloud: needs a float field {name!r} (count 1); fields: "
                                     f"{[(g.name, g.datatype, g.count) for g in msg.fields]}")
    rgb = fields.get("rgb")
    if rgb is not None and not ((rgb.datatype == _F.UINT8 and rgb.count in (3, 4))
                                or (rgb.datatype in (_F.FLOAT32, _F.UINT32) and rgb.count == 1)):
        raise MessageLayoutError(f"point cloud: rgb must be 3-4 x UINT8 or one packed FLOAT32/UINT32, got "
                                 f"datatype {rgb.datatype}, count {rgb.count}")


def decode_point_cloud(msg) -> tuple[np.ndarray, np.ndarray | None]:
    """(xyz (N, 3) float64 in msg.frame_name, rgb (N, 3) uint8 or None) of the finite points."""
    check_point_cloud(msg)
    n = msg.width * msg.height
    order = ">" if msg.flags & lcmt_point_cloud.IS_BIGENDIAN else "<"
    if n:
        raw = np.frombuffer(msg.data, dtype=np.uint8).reshape(n, msg.point_step)
    else:
        raw = np.zeros((0, msg.point_step), np.uint8)
    fields = _fields_by_name(msg)

    def column(f, count=1):
        size = _SIZE[f.datatype]
        chunk = np.ascontiguousarray(raw[:, f.byte_offset:f.byte_offset + size * count])
        return chunk.view(order + _NUMPY_TYPE[f.datatype]).reshape(n, count)

    xyz = np.concatenate([column(fields[a]).astype(np.float64) for a in "xyz"], axis=1)
    rgb = None
    if "rgb" in fields:
        f = fields["rgb"]
        if f.datatype == _F.UINT8:
            rgb = column(f, f.count)[:, :3].astype(np.uint8)
        else:  # packed 0x00RRGGBB in a 32-bit word
            word = np.ascontiguousarray(raw[:, f.byte_offset:f.byte_offset + 4]).view(order + "u4").reshape(n)
            rgb = np.stack([(word >> 16) & 0xFF, (word >> 8) & 0xFF, word & 0xFF], axis=1).astype(np.uint8)
    finite = np.all(np.isfinite(xyz), axis=1)
    return xyz[finite], None if rgb is None else rgb[finite]


class PointCloudEncoder(LeafSystem):
    """A Drake PointCloud -> lcmt_point_cloud.

    .. pydrake_system::

        name: PointCloudEncoder
        input_ports:
        - point_cloud
        output_ports:
        - lcm_message

    Input ports: point_cloud (PointCloud with kXYZs, optionally kRGBs; points in `frame_name`).
    Output ports: lcm_message (utime = context time, microseconds).
    """

    def __init__(self, frame_name: str = "world"):
        super().__init__()
        self._frame = frame_name
        self._input = self.DeclareAbstractInputPort("point_cloud", AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)))
        self._output = self.DeclareAbstractOutputPort(
            "lcm_message", lambda: AbstractValue.Make(lcmt_point_cloud()), self._calc)

    def get_point_cloud_input_port(self):
        return self._input

    def get_message_output_port(self):
        return self._output

    def _calc(self, context, output):
        xyz, rgb = point_cloud_to_numpy(self._input.Eval(context))
        output.set_value(point_cloud_message(xyz, rgb, frame_name=self._frame,
                                             utime=round(context.get_time() * 1e6)))


class LcmToPointCloud(LeafSystem):
    """lcmt_point_cloud -> a world-frame Drake PointCloud (the input of ObjectPointCloudExtractor).

    .. pydrake_system::

        name: LcmToPointCloud
        input_ports:
        - lcm_message
        output_ports:
        - point_cloud

    Input ports: lcm_message.
    Output ports: point_cloud (PointCloud kXYZs | kRGBs, world frame W, finite points only; grey if the
      message has no colour; EMPTY before the first message).
    Args:
      frame: the frame the messages must be in: "world", or a camera frame name with `X_WC`.
      X_WC: the camera's pose in world (extrinsic calibration); required unless frame is "world".
    """

    def __init__(self, frame: str = "world", X_WC: RigidTransform | None = None):
        super().__init__()
        if frame != "world" and X_WC is None:
            raise ValueError(f"LcmToPointCloud: frame {frame!r} is a camera frame; give its calibration X_WC")
        self._frame = frame
        self._X_WC = RigidTransform() if frame == "world" else X_WC
        self._input = self.DeclareAbstractInputPort("lcm_message", AbstractValue.Make(lcmt_point_cloud()))
        self._output = self.DeclareAbstractOutputPort(
            "point_cloud", lambda: AbstractValue.Make(PointCloud(0, XYZ_RGB_FIELDS)), self._calc)

    def get_message_input_port(self):
        return self._input

    def get_point_cloud_output_port(self):
        return self._output

    def _calc(self, context, output):
        msg = self._input.Eval(context)
        if msg.width * msg.height == 0 and not msg.data:
            output.set_value(PointCloud(0, XYZ_RGB_FIELDS))
            return
        check_point_cloud(msg, self._frame)
        xyz, rgb = decode_point_cloud(msg)
        if rgb is None:
            rgb = np.full(xyz.shape, _GREY, dtype=np.uint8)
        if self._frame != "world":
            xyz = xyz @ self._X_WC.rotation().matrix().T + self._X_WC.translation()
        output.set_value(numpy_to_point_cloud(xyz, rgb))
