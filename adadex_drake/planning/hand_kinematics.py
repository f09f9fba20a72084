"""Pad kinematics on a hand-only MultibodyPlant: pad poses and Jacobians at a HandState.

Used by the heuristic proposer and by the squeeze (closing) computation. The plant has no contact geometry
(kinematics only), so building it costs a few milliseconds.
"""

import re
import tempfile
from pathlib import Path

import numpy as np
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import JacobianWrtVariable
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.hand.model import AddShadowHand, HandModel
from adadex_drake.hand.sdf import generate_hand_sdf
from adadex_drake.hand.spec import NUM_PADS, HandSpec, shadow_hand_spec
from adadex_drake.hand.state import HandState

FINGER_JOINT_PREFIX = {1: "FF", 2: "MF", 3: "RF", 4: "LF", 5: "TH"}


def kinematic_hand_sdf(spec: HandSpec) -> str:
    """The hand's SDFormat without contact properties (shapes only)."""
    return re.sub(r"<drake:proximity_properties>.*?</drake:proximity_properties>", "",
                  generate_hand_sdf(spec), flags=re.S)


def AddKinematicHand(plant, spec: HandSpec) -> HandModel:
    """Adds the hand (shapes only, no contact properties) and its root chain to `plant`."""
    with tempfile.TemporaryDirectory(prefix="adadex_kin_") as tmp:
        sdf = Path(tmp) / "hand_kinematic.sdf"
        sdf.write_text(kinematic_hand_sdf(spec))
        return AddShadowHand(plant, spec=spec, sdf_path=sdf)


class PadKinematics:
    """Pad frames' world poses and translational Jacobians w.r.t. the 22 joints, at a hand state."""

    def __init__(self, spec: HandSpec | None = None):
        self.spec = spec or shadow_hand_spec()
        builder = DiagramBuilder()
        plant, _ = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.0), builder)
        self.hand = AddKinematicHand(plant, self.spec)
        plant.Finalize()
        self.plant = plant
        self.context = plant.CreateDefaultContext()
        self._v_joint = self.hand.joint_v_indices()
        names = self.spec.joint_names()
        self.finger_joints = {k: np.array([i for i, n in enumerate(names) if n.startswith(p)])
                              for k, p in FINGER_JOINT_PREFIX.items()}

    def set_state(self, s: HandState) -> None:
        self.hand.set_hand_state(self.context, s)

    def pad_pose(self, pad_id: int):
        """X_WF of pad `pad_id` at the last set state."""
        return self.hand.pad_frame(pad_id).CalcPoseInWorld(self.context)

    def pad_positions(self) -> np.ndarray:
        return np.array([self.pad_pose(k).translation() for k in range(1, NUM_PADS + 1)])

    def pad_normals(self) -> np.ndarray:
        """Outward pad normals (+z of each pad frame) in world, (6, 3)."""
        return np.array([self.pad_pose(k).rotation().matrix()[:, 2] for k in range(1, NUM_PADS + 1)])

    def pad_jacobian(self, pad_id: int) -> np.ndarray:
        """d p_WF / d j (3 x 22) with the root held fixed."""
        frame = self.hand.pad_frame(pad_id)
        J = self.plant.CalcJacobianTranslationalVelocity(
            self.context, JacobianWrtVariable.kQDot, frame, np.zeros(3), self.plant.world_frame(),
            self.plant.world_frame())
        return J[:, self.hand.joint_q_indices()]

    def squeeze_target(self, s: HandState, depth: float, *, steps: int = 3) -> HandState:
        """Joints that push every finger pad `depth` metres along its outward normal (palm fixed).

        A negative depth draws the pads back: the open pre-shape of a grasp.

        This is the closing target: commanded past the surface, the PD presses each pad into the object with
        a force that grows with depth. Solved by a few damped least-squares steps per finger.
        """
        j = s.j.copy()
        lower, upper = self.spec.lower_limits(), self.spec.upper_limits()
        self.set_state(s)
        goals = {k: self.pad_pose(k).translation() + depth * self.pad_pose(k).rotation().matrix()[:, 2]
                 for k in self.finger_joints}
        for _ in range(steps):
            current = HandState(s.p, s.q, j)
            self.set_state(current)
            for k, idx in self.finger_joints.items():
                err = goals[k] - self.pad_pose(k).translation()
                J = self.pad_jacobian(k)[:, idx]
                # Damped least squares (lambda = 1e-3 m): stable near the finger's singular straight pose.
                dj = J.T @ np.linalg.solve(J @ J.T + 1e-6 * np.eye(3), err)
                j[idx] = np.clip(j[idx] + dj, lower[idx], upper[idx])
        return HandState(s.p, s.q, j)
