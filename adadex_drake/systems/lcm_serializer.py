"""An LCM serializer that rejects malformed messages before they reach a diagram.

`LcmSubscriberSystem` keeps the latest message it deserialized. With a `CheckedSerializer` a message
that fails to decode, or fails its layout check (wrong joint count, wrong signal size or coordinate
names, inconsistent point-cloud buffer), is dropped with a logged error: the subscriber keeps the last
*valid* message, so a corrupt or mis-sized packet can neither crash the controller nor feed it
garbage. Decoders downstream may therefore assume a valid layout (they still check and raise a clear
error when a wrong message is fixed on their input by hand).

Usage:
    sub = LcmSubscriberSystem(channel, CheckedSerializer(lcmt_allegro_status, check_hand_status), lcm)
"""

import logging
import threading
from typing import Callable

from pydrake.common.value import AbstractValue
from pydrake.systems.lcm import SerializerInterface

from adadex_drake.errors import AdadexError

__all__ = ["CheckedSerializer", "MessageLayoutError"]

_log = logging.getLogger(__name__)


class MessageLayoutError(AdadexError, ValueError):
    """A message whose fields do not match the documented layout of its channel."""


class CheckedSerializer(SerializerInterface):
    """`PySerializer`-like serializer for a Python LCM type, with a layout check on receive.

    Args:
      lcm_type: the Python class of the message (e.g. `drake.lcmt_allegro_status`).
      check: called with each decoded message; raises `MessageLayoutError` (or ValueError) to reject it.
      channel: used in the log message only.
    Attributes:
      num_rejected: messages dropped so far; last_error: the reason of the latest one.
    """

    def __init__(self, lcm_type, check: Callable | None = None, channel: str = ""):
        SerializerInterface.__init__(self)
        self._lcm_type = lcm_type
        self._check = check
        self._channel = channel
        self._lock = threading.Lock()
        self.num_rejected = 0
        self.last_error = ""

    def CreateDefaultValue(self):
        return AbstractValue.Make(self._lcm_type())

    def Deserialize(self, buffer, abstract_value):
        try:
            message = self._lcm_type.decode(bytes(buffer))
            if self._check is not None:
                self._check(message)
        except Exception as e:  # noqa: BLE001 - any bad packet is rejected, never raised into LCM's loop
            with self._lock:
                self.num_rejected += 1
                self.last_error = f"{type(e).__name__}: {e}"
            _log.error("LCM channel %r: rejected a %s message (%s); keeping the last valid one",
                       self._channel, self._lcm_type.__name__, self.last_error)
            return
        abstract_value.set_value(message)

    def Serialize(self, abstract_value):
        return abstract_value.get_value().encode()
