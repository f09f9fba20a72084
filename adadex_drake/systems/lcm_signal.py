"""Fixed-layout vectors carried by Drake's `lcmt_drake_signal` (root pose, tactile, e-stop, ground truth).

`lcmt_drake_signal` is a generic named vector: `dim`, `val[dim]` (double), `coord[dim]` (string) and
`timestamp` (int64). We give each channel a fixed :class:`SignalLayout`: the exact coordinate names in
order. A receiver checks `dim` *and* every name, so a message from a sender with another layout (a
different pad order, an older protocol) is rejected instead of silently misread. `timestamp` is the
sender's clock in microseconds (the robot's clock on status channels).

Systems (the encoding/decoding half; LCM publishing/subscribing is Drake's `LcmPublisherSystem` /
`LcmSubscriberSystem`, with a `CheckedSerializer(lcmt_drake_signal, layout.check)` on receive):
  VectorToLcmSignal: vector (layout.size) -> lcmt_drake_signal, stamped with the context time.
  LcmSignalToVector: lcmt_drake_signal -> vector (layout.size) and its timestamp (s); NaN until the
    first message arrives (the subscriber's default message is empty).
"""

from dataclasses import dataclass

import numpy as np
from drake import lcmt_drake_signal
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from adadex_drake.systems.lcm_serializer import MessageLayoutError

__all__ = ["SignalLayout", "VectorToLcmSignal", "LcmSignalToVector", "pose_coords"]


def pose_coords(name: str) -> tuple[str, ...]:
    """Coordinate names of a pose X_AB stored as position and unit quaternion (w x y z), e.g. "p_WP.x"."""
    p, q = f"p_{name}", f"q_{name}"
    return (f"{p}.x", f"{p}.y", f"{p}.z", f"{q}.w", f"{q}.x", f"{q}.y", f"{q}.z")


@dataclass(frozen=True)
class SignalLayout:
    """The exact layout of one channel's `lcmt_drake_signal`.

    Attributes:
      name: what the channel carries, for error messages.
      coords: the coordinate names in order; `dim` must equal `len(coords)`.
    """

    name: str
    coords: tuple[str, ...]
    #: Start index of a unit quaternion (w x y z) in the vector, checked to have norm 1 within 1e-3.
    quaternion_at: int | None = None

    @property
    def size(self) -> int:
        return len(self.coords)

    def make(self, values, utime: int) -> lcmt_drake_signal:
        """The message carrying `values` (size `self.size`), stamped `utime` (microseconds)."""
        values = np.asarray(values, dtype=float).reshape(-1)
        if values.shape != (self.size,):
            raise ValueError(f"{self.name}: expected {self.size} values, got {values.shape[0]}")
        msg = lcmt_drake_signal()
        msg.dim = self.size
        msg.val = [float(v) for v in values]
        msg.coord = list(self.coords)
        msg.timestamp = int(utime)
        return msg

    def check(self, msg) -> None:
        """Raises MessageLayoutError unless `msg` has exactly this layout and finite values."""
        if msg.dim != self.size or len(msg.val) != self.size or len(msg.coord) != self.size:
            raise MessageLayoutError(f"{self.name}: expected dim {self.size}, got dim {msg.dim} with "
                                     f"{len(msg.val)} values and {len(msg.coord)} names")
        if tuple(msg.coord) != self.coords:
            bad = next(i for i, (a, b) in enumerate(zip(msg.coord, self.coords)) if a != b)
            raise MessageLayoutError(f"{self.name}: coordinate {bad} is {msg.coord[bad]!r}, expected "
                                     f"{self.coords[bad]!r} (layout {list(self.coords)})")
        if not np.all(np.isfinite(msg.val)):
            raise MessageLayoutError(f"{self.name}: non-finite values")
        if self.quaternion_at is not None:
            n = float(np.linalg.norm(msg.val[self.quaternion_at:self.quaternion_at + 4]))
            if abs(n - 1.0) > 1e-3:
                names = list(self.coords[self.quaternion_at:self.quaternion_at + 4])
                raise MessageLayoutError(f"{self.name}: the quaternion {names} "
                                         f"has norm {n:.4f}, not 1")

    def values(self, msg) -> np.ndarray:
        """The checked values of `msg`, or NaN if it is the empty default (no message received yet)."""
        if msg.dim == 0 and not msg.val:
            return np.full(self.size, np.nan)
        self.check(msg)
        return np.asarray(msg.val, dtype=float)


class VectorToLcmSignal(LeafSystem):
    """Encodes a vector as an `lcmt_drake_signal` with a fixed layout.

    .. pydrake_system::

        name: VectorToLcmSignal
        input_ports:
        - <input_name> (the constructor's)
        output_ports:
        - message

    Input ports:
      <input_name>: (layout.size) the values, in the layout's units.
    Output ports:
      lcm_message: lcmt_drake_signal, `timestamp` = context time in microseconds.
    """

    def __init__(self, layout: SignalLayout, input_name: str):
        super().__init__()
        self.layout = layout
        self._input = self.DeclareVectorInputPort(input_name, layout.size)
        self._output = self.DeclareAbstractOutputPort(
            "lcm_message", lambda: AbstractValue.Make(lcmt_drake_signal()), self._calc)

    def get_input_port_values(self):
        return self._input

    def get_message_output_port(self):
        return self._output

    def _calc(self, context, output):
        output.set_value(self.layout.make(self._input.Eval(context), round(context.get_time() * 1e6)))


class LcmSignalToVector(LeafSystem):
    """Decodes an `lcmt_drake_signal` of a fixed layout.

    .. pydrake_system::

        name: LcmSignalToVector
        input_ports:
        - message
        output_ports:
        - <output_name> (the constructor's)

    Input ports:
      lcm_message: lcmt_drake_signal (from a subscriber).
    Output ports:
      <output_name>: (layout.size) the values; NaN until the first message.
      <output_name>.time: (1) the message's timestamp, s; NaN until the first message.
    A message with another layout raises MessageLayoutError naming the difference (messages from LCM
    are checked on receipt by `CheckedSerializer`, so this only fires for a hand-fixed input).
    """

    def __init__(self, layout: SignalLayout, output_name: str):
        super().__init__()
        self.layout = layout
        self._input = self.DeclareAbstractInputPort("lcm_message", AbstractValue.Make(lcmt_drake_signal()))
        self._values = self.DeclareVectorOutputPort(output_name, layout.size, self._calc_values)
        self._time = self.DeclareVectorOutputPort(f"{output_name}.time", 1, self._calc_time)

    def get_message_input_port(self):
        return self._input

    def get_values_output_port(self):
        return self._values

    def get_time_output_port(self):
        return self._time

    def _calc_values(self, context, output):
        output.SetFromVector(self.layout.values(self._input.Eval(context)))

    def _calc_time(self, context, output):
        msg = self._input.Eval(context)
        output.SetAtIndex(0, np.nan if (msg.dim == 0 and not msg.val) else msg.timestamp * 1e-6)
