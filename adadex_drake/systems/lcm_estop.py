"""LCM codec of the emergency stop.

Layout (`lcmt_drake_signal`, 1 value): `estop` = 1 engages the stop. Anyone may publish it (a
hardware e-stop button's bridge, an operator console). The controller latches it: once received,
the fingers and the root hold the measured position they had at that moment until the controller is
restarted (see `adadex_drake.systems.hardware_safety`). A value of 0 is a heartbeat and changes nothing.

Systems:
  EStopEncoder: estop (1) -> lcm_message
  EStopDecoder: lcm_message -> estop (1; NaN before any message), estop.time (1, s)
"""

from adadex_drake.systems.lcm_signal import LcmSignalToVector, SignalLayout, VectorToLcmSignal

__all__ = ["ESTOP_LAYOUT", "EStopDecoder", "EStopEncoder", "estop_message"]

ESTOP_LAYOUT = SignalLayout("e-stop", ("estop",))


def estop_message(engaged: bool = True, utime: int = 0):
    """The e-stop message (engaged: value 1)."""
    return ESTOP_LAYOUT.make([1.0 if engaged else 0.0], utime)


class EStopEncoder(VectorToLcmSignal):
    """estop (1) -> lcm_message.

    .. pydrake_system::

        name: EStopEncoder
        input_ports:
        - estop
        output_ports:
        - lcm_message
    """

    def __init__(self):
        super().__init__(ESTOP_LAYOUT, "estop")


class EStopDecoder(LcmSignalToVector):
    """lcm_message -> estop (1), estop.time (s); NaN before the first message.

    .. pydrake_system::

        name: EStopDecoder
        input_ports:
        - lcm_message
        output_ports:
        - estop
        - estop.time
    """

    def __init__(self):
        super().__init__(ESTOP_LAYOUT, "estop")
