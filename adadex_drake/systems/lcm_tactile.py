"""LCM codec of the six tactile pads (force, intensity, contact point, patch).

Layout (`lcmt_drake_signal`, 48 = 6 pads x 8; pads in the pad-id order ff, mf, rf, lf, th, palm of
`adadex_drake.hand.spec`, pad id k at block k - 1). Per pad `<pad>`:

  <pad>.force          compressive normal force, N (>= 0)
  <pad>.intensity      clip(force / saturation_force, 0, 1)
  <pad>.in_contact     1 if force > contact_threshold else 0
  <pad>.p_WC.x/.y/.z   centre of pressure in the world frame W, m (0 when not in contact)
  <pad>.area           contact patch area, m^2 (0 if the sensor cannot measure it)
  <pad>.peak_pressure  peak pressure, Pa (0 if the sensor cannot measure it)

A real sensor's bridge fills what it measures and computes intensity / in_contact with the scenario's
`tactile` thresholds (`adadex_drake.systems.tactile_sensor.intensity_from_force`). Contact points must
be in W: the bridge composes the pad's sensor-frame point with the measured hand pose.

Systems:
  TactileEncoder: tactile.force (6), tactile.intensity (6), tactile.in_contact (6),
    tactile.contact_points_W (18), tactile.patch (12: area, peak pressure per pad) -> lcm_message
  TactileDecoder: lcm_message -> the same five ports (NaN before the first message) and tactile.time (s)
"""

import numpy as np
from drake import lcmt_drake_signal
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.spec import NUM_PADS, shadow_hand_spec
from adadex_drake.systems.lcm_serializer import MessageLayoutError
from adadex_drake.systems.lcm_signal import SignalLayout

__all__ = ["TACTILE_LAYOUT", "TactileDecoder", "TactileEncoder", "check_tactile", "pack_tactile", "unpack_tactile"]

_PER_PAD = ("force", "intensity", "in_contact", "p_WC.x", "p_WC.y", "p_WC.z", "area", "peak_pressure")
TACTILE_LAYOUT = SignalLayout(
    "tactile status", tuple(f"{pad}.{c}" for pad in shadow_hand_spec().pad_names() for c in _PER_PAD))

# (port name, width per pad, columns of the per-pad block)
_PORTS = (("tactile.force", 1, [0]), ("tactile.intensity", 1, [1]), ("tactile.in_contact", 1, [2]),
          ("tactile.contact_points_W", 3, [3, 4, 5]), ("tactile.patch", 2, [6, 7]))


def pack_tactile(force, intensity, in_contact, contact_points_W, patch) -> np.ndarray:
    """The 48 values of the layout from the five port vectors (6, 6, 6, 18, 12)."""
    block = np.zeros((NUM_PADS, len(_PER_PAD)))
    for (name, width, cols), v in zip(_PORTS, (force, intensity, in_contact, contact_points_W, patch)):
        v = np.asarray(v, dtype=float).reshape(-1)
        if v.shape != (NUM_PADS * width,):
            raise ValueError(f"{name}: expected {NUM_PADS * width} values, got {v.shape[0]}")
        block[:, cols] = v.reshape(NUM_PADS, width)
    return block.reshape(-1)


def unpack_tactile(values) -> dict:
    """Port name -> vector, the inverse of `pack_tactile`."""
    block = np.asarray(values, dtype=float).reshape(NUM_PADS, len(_PER_PAD))
    return {name: block[:, cols].reshape(-1).copy() for name, _, cols in _PORTS}


def check_tactile(msg) -> None:
    """Layout check plus physical sanity: force >= 0, intensity in [0, 1], in_contact 0 or 1."""
    TACTILE_LAYOUT.check(msg)
    ports = unpack_tactile(msg.val)
    if np.any(ports["tactile.force"] < 0):
        raise MessageLayoutError("tactile status: negative pad force")
    if np.any((ports["tactile.intensity"] < 0) | (ports["tactile.intensity"] > 1)):
        raise MessageLayoutError("tactile status: intensity outside [0, 1]")
    if not np.all(np.isin(ports["tactile.in_contact"], (0.0, 1.0))):
        raise MessageLayoutError("tactile status: in_contact must be 0 or 1")


class TactileEncoder(LeafSystem):
    """The station's five tactile ports -> one lcmt_drake_signal (layout TACTILE_LAYOUT).

    .. pydrake_system::

        name: TactileEncoder
        input_ports:
        - tactile.force
        - tactile.intensity
        - tactile.in_contact
        - tactile.contact_points_W
        - tactile.patch
        output_ports:
        - lcm_message

    Input ports: tactile.force (6, N), tactile.intensity (6), tactile.in_contact (6, 0/1),
      tactile.contact_points_W (18, m, W), tactile.patch (12: m^2, Pa).
    Output ports: lcm_message (timestamp = context time, microseconds).
    """

    def __init__(self):
        super().__init__()
        self._inputs = {name: self.DeclareVectorInputPort(name, NUM_PADS * width) for name, width, _ in _PORTS}
        self._output = self.DeclareAbstractOutputPort(
            "lcm_message", lambda: AbstractValue.Make(lcmt_drake_signal()), self._calc)

    def get_message_output_port(self):
        return self._output

    def _calc(self, context, output):
        values = pack_tactile(*(self._inputs[name].Eval(context) for name, _, _ in _PORTS))
        output.set_value(TACTILE_LAYOUT.make(values, round(context.get_time() * 1e6)))


class TactileDecoder(LeafSystem):
    """One lcmt_drake_signal (layout TACTILE_LAYOUT) -> the station's five tactile ports.

    .. pydrake_system::

        name: TactileDecoder
        input_ports:
        - lcm_message
        output_ports:
        - tactile.force
        - tactile.intensity
        - tactile.in_contact
        - tactile.contact_points_W
        - tactile.patch
        - tactile.time

    Input ports: lcm_message.
    Output ports: tactile.force (6), tactile.intensity (6), tactile.in_contact (6),
      tactile.contact_points_W (18), tactile.patch (12) -- NaN before the first message -- and
      tactile.time (1, s, the sender's stamp).
    """

    def __init__(self):
        super().__init__()
        self._input = self.DeclareAbstractInputPort("lcm_message", AbstractValue.Make(lcmt_drake_signal()))
        for name, width, _ in _PORTS:
            self.DeclareVectorOutputPort(name, NUM_PADS * width, lambda c, o, n=name: self._calc(c, o, n))
        self.DeclareVectorOutputPort("tactile.time", 1, self._calc_time)

    def get_message_input_port(self):
        return self._input

    def _calc(self, context, output, name):
        msg = self._input.Eval(context)
        values = TACTILE_LAYOUT.values(msg)
        if np.all(np.isnan(values)):
            output.SetFromVector(np.full(output.size(), np.nan))
            return
        check_tactile(msg)
        output.SetFromVector(unpack_tactile(values)[name])

    def _calc_time(self, context, output):
        msg = self._input.Eval(context)
        output.SetAtIndex(0, np.nan if (msg.dim == 0 and not msg.val) else msg.timestamp * 1e-6)
