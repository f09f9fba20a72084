"""LCM codecs of the hand's root (palm) pose: the command an arm controller tracks, and its status.

The root is the palm frame P (`adadex_drake.hand.spec`): on hardware an arm holds the hand and its
controller makes the palm track X_WP; the arm's own kinematics (flange-to-palm offset included) are
the arm driver's business. Layouts (`lcmt_drake_signal`, see `adadex_drake.systems.lcm_signal`):

  root command (7):  p_WP.x p_WP.y p_WP.z (m, world)  q_WP.w q_WP.x q_WP.y q_WP.z (unit quaternion)
  root status (13):  the same 7 (measured), then w_WP.x w_WP.y w_WP.z (rad/s, palm angular velocity
                     in W) and v_WP.x v_WP.y v_WP.z (m/s, palm origin velocity in W)

Systems:
  RootPoseCommandEncoder: root.pose_commanded (7) -> lcm_message
  RootPoseCommandDecoder: lcm_message -> root.pose_commanded (7), root.pose_commanded.time (1, s)
  RootStatusEncoder: root.status (13) -> lcm_message
  RootStatusDecoder: lcm_message -> root.status (13), root.status.time (1, s)
"""

from adadex_drake.systems.lcm_signal import LcmSignalToVector, SignalLayout, VectorToLcmSignal, pose_coords

__all__ = ["ROOT_COMMAND_LAYOUT", "ROOT_STATUS_LAYOUT", "RootPoseCommandDecoder", "RootPoseCommandEncoder",
           "RootStatusDecoder", "RootStatusEncoder"]

ROOT_COMMAND_LAYOUT = SignalLayout("root pose command", pose_coords("WP"), quaternion_at=3)
ROOT_STATUS_LAYOUT = SignalLayout(
    "root status", pose_coords("WP") + tuple(f"{v}_WP.{a}" for v in "wv" for a in "xyz"), quaternion_at=3)


class RootPoseCommandEncoder(VectorToLcmSignal):
    """root.pose_commanded (7: p_WP m, q_WP wxyz) -> lcm_message (lcmt_drake_signal).

    .. pydrake_system::

        name: RootPoseCommandEncoder
        input_ports:
        - root.pose_commanded
        output_ports:
        - lcm_message
    """

    def __init__(self):
        super().__init__(ROOT_COMMAND_LAYOUT, "root.pose_commanded")


class RootPoseCommandDecoder(LcmSignalToVector):
    """lcm_message -> root.pose_commanded (7) and root.pose_commanded.time (s); NaN before the first.

    .. pydrake_system::

        name: RootPoseCommandDecoder
        input_ports:
        - lcm_message
        output_ports:
        - root.pose_commanded
        - root.pose_commanded.time
    """

    def __init__(self):
        super().__init__(ROOT_COMMAND_LAYOUT, "root.pose_commanded")


class RootStatusEncoder(VectorToLcmSignal):
    """root.status (13: p_WP, q_WP, w_WP, v_WP) -> lcm_message (lcmt_drake_signal).

    .. pydrake_system::

        name: RootStatusEncoder
        input_ports:
        - root.status
        output_ports:
        - lcm_message
    """

    def __init__(self):
        super().__init__(ROOT_STATUS_LAYOUT, "root.status")


class RootStatusDecoder(LcmSignalToVector):
    """lcm_message -> root.status (13) and root.status.time (s); NaN before the first message.

    .. pydrake_system::

        name: RootStatusDecoder
        input_ports:
        - lcm_message
        output_ports:
        - root.status
        - root.status.time
    """

    def __init__(self):
        super().__init__(ROOT_STATUS_LAYOUT, "root.status")
