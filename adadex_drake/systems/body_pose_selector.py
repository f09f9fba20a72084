"""Selects one body's pose from a plant's body poses, as a 7-vector [p_WB (m), q_WB (wxyz)].

Used by the simulated stand-in robot to publish the object's ground-truth pose.

Input ports:
  body_poses: list of RigidTransform X_WB by BodyIndex (`MultibodyPlant.get_body_poses_output_port`).
Output ports:
  <output_name> (7): p_WB, q_WB of the selected body.
"""

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem

__all__ = ["BodyPoseSelector"]


class BodyPoseSelector(LeafSystem):
    """One body's pose [p_WB, q_WB] from the plant's body poses (see the module docstring).

    .. pydrake_system::

        name: BodyPoseSelector
        input_ports:
        - body_poses
        output_ports:
        - <output_name> (default body.pose)
    """

    def __init__(self, body_index, output_name: str = "body.pose"):
        super().__init__()
        self._index = int(body_index)
        self._input = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._output = self.DeclareVectorOutputPort(output_name, 7, self._calc)

    def get_body_poses_input_port(self):
        return self._input

    def get_pose_output_port(self):
        return self._output

    def _calc(self, context, output):
        poses = self._input.Eval(context)
        if self._index >= len(poses):
            raise ValueError(f"BodyPoseSelector: body index {self._index} but only {len(poses)} poses")
        X = poses[self._index]
        q = X.rotation().ToQuaternion()
        output.SetFromVector(np.array([*X.translation(), q.w(), q.x(), q.y(), q.z()]))
