"""LCM codec of the simulated stand-in robot's ground truth: the object's true pose.

Only `python -m adadex_drake.hardware_sim` publishes it (a real robot has no ground truth; the channel
then stays silent and the controller's `object.pose_ground_truth` output stays NaN). It lets the
controller judge an LCM episode with the same success criteria as the in-process simulation.

Layout (`lcmt_drake_signal`, 7): p_WO.x p_WO.y p_WO.z (m), q_WO.w q_WO.x q_WO.y q_WO.z; O is the
object's body frame.

Systems:
  ObjectPoseEncoder: object.pose (7) -> lcm_message
  ObjectPoseDecoder: lcm_message -> object.pose_ground_truth (7), object.pose_ground_truth.time (s)
"""

from adadex_drake.systems.lcm_signal import LcmSignalToVector, SignalLayout, VectorToLcmSignal, pose_coords

__all__ = ["OBJECT_POSE_LAYOUT", "ObjectPoseDecoder", "ObjectPoseEncoder"]

OBJECT_POSE_LAYOUT = SignalLayout("object ground-truth pose", pose_coords("WO"), quaternion_at=3)


class ObjectPoseEncoder(VectorToLcmSignal):
    """object.pose (7: p_WO m, q_WO wxyz) -> lcm_message.

    .. pydrake_system::

        name: ObjectPoseEncoder
        input_ports:
        - object.pose
        output_ports:
        - lcm_message
    """

    def __init__(self):
        super().__init__(OBJECT_POSE_LAYOUT, "object.pose")


class ObjectPoseDecoder(LcmSignalToVector):
    """lcm_message -> object.pose_ground_truth (7) and its time (s); NaN before the first message.

    .. pydrake_system::

        name: ObjectPoseDecoder
        input_ports:
        - lcm_message
        output_ports:
        - object.pose_ground_truth
        - object.pose_ground_truth.time
    """

    def __init__(self):
        super().__init__(OBJECT_POSE_LAYOUT, "object.pose_ground_truth")
