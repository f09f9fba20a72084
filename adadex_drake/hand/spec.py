"""The ShadowHand (E-series, right hand) as a Python specification.

Kinematics are transcribed from `shared/reference/shadowhand_kinematics.tsv` (MuJoCo Menagerie
`shadow_hand/right_hand.xml` frames, cross-checked against Shadow's `sr_common`). The two wrist joints
are not part of the hand: the palm gets a free 6-DoF root instead (see `adadex_drake.hand.root`).

Frames (all link frames follow the Menagerie convention):
  - palm `P`: origin at the wrist end of the palm, +z from the wrist towards the fingers, +x towards the
    thumb/index side, -y is the palm normal (the side the fingers flex towards).
  - every finger link: +z along the link, flexion joints rotate about +x, so flexion curls +z towards -y.
  - pad frames `F`: origin on the pad surface, +z the outward pad normal.

Units: metres, radians, kilograms, newton-metres.

The 22-DoF order (index 0..21) is the common grasping convention:
FFJ4 FFJ3 FFJ2 FFJ1, MFJ4 MFJ3 MFJ2 MFJ1, RFJ4 RFJ3 RFJ2 RFJ1, LFJ5 LFJ4 LFJ3 LFJ2 LFJ1,
THJ5 THJ4 THJ3 THJ2 THJ1.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

HAND_ID = "shadowhand_e_right_v1"
"""Identifier written into checkpoints and datasets; bump it when the kinematics or pads change."""

NUM_JOINTS = 22
NUM_PADS = 6


@dataclass(frozen=True)
class Capsule:
    """A capsule whose axis is the z axis of `pose`; `length` is the cylinder part (caps excluded)."""

    radius: float
    length: float
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Box:
    """An axis-aligned box (full side lengths) at `xyz` in the link frame."""

    size: tuple[float, float, float]
    xyz: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class LinkSpec:
    name: str
    part: str  # "palm", "ff", "mf", "rf", "lf", "th": colour and hand-cloud label
    mass: float  # kg
    geometry: tuple = ()  # Capsule / Box primitives, used for both collision and visual
    resolution_hint: float = 0.005  # m, hydroelastic tetrahedralisation of compliant primitives


@dataclass(frozen=True)
class JointSpec:
    name: str
    parent: str
    child: str
    xyz: tuple[float, float, float]  # origin of the child frame in the parent frame (m)
    quat_wxyz: tuple[float, float, float, float]  # orientation of the child frame in the parent frame
    axis: tuple[float, float, float]  # in the child (= joint) frame
    lower: float  # rad
    upper: float  # rad
    kp: float  # Nm/rad, implicit PD stiffness (SAP)
    kd: float  # Nm s/rad
    effort: float  # Nm, actuator effort limit (clamps the PD output)
    index: int  # position in the 22-DoF state vector


@dataclass(frozen=True)
class PadSpec:
    """A tactile pad: all collision geometry of `link` reports to this pad."""

    pad_id: int  # 1..6 (0 = no contact), the contact-map class and the k of P_vt
    name: str
    link: str
    xyz: tuple[float, float, float]  # pad frame origin in the link frame, on the pad surface
    rpy: tuple[float, float, float]  # pad frame orientation; +z is the outward pad normal


@dataclass(frozen=True)
class HandSpec:
    hand_id: str
    root_link: str
    links: tuple[LinkSpec, ...]
    joints: tuple[JointSpec, ...]
    pads: tuple[PadSpec, ...]
    collision_pairs: tuple[tuple[str, str], ...]  # link pairs that may touch; all others filtered
    # Contact material of the hand's skin, see the comments in `shadow_hand_spec()`.
    hydroelastic_modulus: float = 1.0e6
    hunt_crossley_dissipation: float = 10.0
    friction: float = 1.0
    point_contact_stiffness: float = 1.0e4

    def joint_names(self) -> list[str]:
        """Joint names in the 22-DoF state order."""
        return [j.name for j in sorted(self.joints, key=lambda j: j.index)]

    def joints_in_order(self) -> list[JointSpec]:
        return sorted(self.joints, key=lambda j: j.index)

    def lower_limits(self) -> np.ndarray:
        return np.array([j.lower for j in self.joints_in_order()])

    def upper_limits(self) -> np.ndarray:
        return np.array([j.upper for j in self.joints_in_order()])

    def link(self, name: str) -> LinkSpec:
        for link in self.links:
            if link.name == name:
                return link
        raise KeyError(f"hand {self.hand_id} has no link {name!r}")

    def pad(self, pad_id: int) -> PadSpec:
        return self.pads[pad_id - 1]

    def pad_names(self) -> list[str]:
        return [p.name for p in self.pads]


# Finger geometry (m). Proximal 45 mm and middle 25 mm come from the joint offsets of the table; the
# distal tip sits 26 mm beyond the distal joint (27.5 mm on the thumb). Radii approximate the real
# ShadowHand's ~19-20 mm finger width.
_PROX_R, _MID_R, _DIST_R = 0.0095, 0.009, 0.0085
_TIP = 0.026
_TH_PROX_R, _TH_MID_R, _TH_DIST_R = 0.011, 0.010, 0.009
_TH_TIP = 0.0275

# Hydroelastic resolution hints: 4 mm on the parts that touch objects most (distal, middle), 5 mm on the
# rest. Finer than 4 mm gave no visible change in the tactile force but cost contact time.
_HINT_TIP, _HINT_BODY = 0.004, 0.005

# Joint gains. Implicit PD under SAP is unconditionally stable, so the stiffness is chosen for grip, not
# stability: a flexion target 0.3 rad past contact gives ~0.9-1.2 Nm, i.e. ~10-15 N at the fingertip
# (about a real ShadowHand's rated fingertip force). Damping is a little above critical for the ~1e-5 kg m^2
# link inertias. Effort limits clamp the PD output like the motor's torque limit.
_ABD = dict(kp=2.0, kd=0.02, effort=1.0)  # J4 ab/adduction, LFJ4
_MCP = dict(kp=4.0, kd=0.03, effort=2.0)  # J3 metacarpo-phalangeal flexion
_PIP = dict(kp=3.0, kd=0.02, effort=1.5)  # J2, J1 (tendon-coupled on the real hand, independent here)
_LF5 = dict(kp=3.0, kd=0.02, effort=1.5)  # little-finger metacarpal cupping
_TH5 = dict(kp=4.0, kd=0.03, effort=2.0)  # thumb base rotation
_TH4 = dict(kp=4.0, kd=0.03, effort=2.0)  # thumb proximal abduction
_TH3 = dict(kp=2.0, kd=0.02, effort=1.0)  # thumb hub
_TH2 = dict(kp=3.0, kd=0.02, effort=1.5)
_TH1 = dict(kp=3.0, kd=0.02, effort=1.5)

_IDENT = (1.0, 0.0, 0.0, 0.0)
_PAD_RPY = (np.pi / 2, 0.0, 0.0)  # rotates link +z onto -y: the pad normal faces the palm side


def _finger(prefix: str, part: str, knuckle_xyz, abd_axis, first_index: int) -> tuple[list, list]:
    """Links and joints of one of the four-joint fingers (FF, MF, RF)."""
    links = [
        LinkSpec(f"{prefix}knuckle", part, 0.008),
        LinkSpec(f"{prefix}proximal", part, 0.030,
                 (Capsule(_PROX_R, 0.045, (0, 0, 0.0225)),), _HINT_BODY),
        LinkSpec(f"{prefix}middle", part, 0.017,
                 (Capsule(_MID_R, 0.025, (0, 0, 0.0125)),), _HINT_TIP),
        LinkSpec(f"{prefix}distal", part, 0.012,
                 (Capsule(_DIST_R, _TIP - _DIST_R, (0, 0, (_TIP - _DIST_R) / 2)),), _HINT_TIP),
    ]
    up = prefix.upper()
    joints = [
        JointSpec(f"{up}J4", "palm", f"{prefix}knuckle", knuckle_xyz, _IDENT, abd_axis,
                  -0.349066, 0.349066, index=first_index, **_ABD),
        JointSpec(f"{up}J3", f"{prefix}knuckle", f"{prefix}proximal", (0, 0, 0), _IDENT, (1, 0, 0),
                  -0.261799, 1.5708, index=first_index + 1, **_MCP),
        JointSpec(f"{up}J2", f"{prefix}proximal", f"{prefix}middle", (0, 0, 0.045), _IDENT, (1, 0, 0),
                  0.0, 1.5708, index=first_index + 2, **_PIP),
        JointSpec(f"{up}J1", f"{prefix}middle", f"{prefix}distal", (0, 0, 0.025), _IDENT, (1, 0, 0),
                  0.0, 1.5708, index=first_index + 3, **_PIP),
    ]
    return links, joints


def shadow_hand_spec() -> HandSpec:
    """The project's ShadowHand: 22 revolute joints, six tactile pads, compliant capsule skin."""
    links: list[LinkSpec] = [
        # Palm: one box for the four-finger part of the palm, 22 mm thick; the little-finger side of the
        # palm is the LF metacarpal link, which cups with LFJ5.
        LinkSpec("palm", "palm", 0.25, (Box((0.066, 0.022, 0.088), (0.010, 0.0, 0.047)),), _HINT_BODY),
    ]
    joints: list[JointSpec] = []
    for prefix, part, xyz, axis, first in (
        ("ff", "ff", (0.033, 0.0, 0.095), (0, -1, 0), 0),
        ("mf", "mf", (0.011, 0.0, 0.099), (0, -1, 0), 4),
        ("rf", "rf", (-0.011, 0.0, 0.095), (0, 1, 0), 8),
    ):
        finger_links, finger_joints = _finger(prefix, part, xyz, axis, first)
        links += finger_links
        joints += finger_joints

    # Little finger: metacarpal (palm cupping) + the usual four joints.
    links += [
        LinkSpec("lfmetacarpal", "lf", 0.030, (Box((0.020, 0.022, 0.060), (0.0, 0.0, 0.033)),), _HINT_BODY),
        LinkSpec("lfknuckle", "lf", 0.008),
        LinkSpec("lfproximal", "lf", 0.030, (Capsule(_PROX_R, 0.045, (0, 0, 0.0225)),), _HINT_BODY),
        LinkSpec("lfmiddle", "lf", 0.017, (Capsule(_MID_R, 0.025, (0, 0, 0.0125)),), _HINT_TIP),
        LinkSpec("lfdistal", "lf", 0.012,
                 (Capsule(_DIST_R, _TIP - _DIST_R, (0, 0, (_TIP - _DIST_R) / 2)),), _HINT_TIP),
    ]
    joints += [
        JointSpec("LFJ5", "palm", "lfmetacarpal", (-0.033, 0.0, 0.02071), _IDENT, (0.573576, 0, 0.819152),
                  0.0, 0.785398, index=12, **_LF5),
        JointSpec("LFJ4", "lfmetacarpal", "lfknuckle", (0, 0, 0.06579), _IDENT, (0, 1, 0),
                  -0.349066, 0.349066, index=13, **_ABD),
        JointSpec("LFJ3", "lfknuckle", "lfproximal", (0, 0, 0), _IDENT, (1, 0, 0),
                  -0.261799, 1.5708, index=14, **_MCP),
        JointSpec("LFJ2", "lfproximal", "lfmiddle", (0, 0, 0.045), _IDENT, (1, 0, 0),
                  0.0, 1.5708, index=15, **_PIP),
        JointSpec("LFJ1", "lfmiddle", "lfdistal", (0, 0, 0.025), _IDENT, (1, 0, 0),
                  0.0, 1.5708, index=16, **_PIP),
    ]

    # Thumb: base rotation (THJ5), proximal (THJ4), hub (THJ3), middle (THJ2), distal (THJ1).
    links += [
        LinkSpec("thbase", "th", 0.010),
        LinkSpec("thproximal", "th", 0.040, (Capsule(_TH_PROX_R, 0.038, (0, 0, 0.019)),), _HINT_BODY),
        LinkSpec("thhub", "th", 0.005),
        LinkSpec("thmiddle", "th", 0.020, (Capsule(_TH_MID_R, 0.032, (0, 0, 0.016)),), _HINT_TIP),
        LinkSpec("thdistal", "th", 0.016,
                 (Capsule(_TH_DIST_R, _TH_TIP - _TH_DIST_R, (0, 0, (_TH_TIP - _TH_DIST_R) / 2)),), _HINT_TIP),
    ]
    joints += [
        JointSpec("THJ5", "palm", "thbase", (0.034, -0.00858, 0.029), (0.92388, 0, 0.382683, 0), (0, 0, -1),
                  -1.0472, 1.0472, index=17, **_TH5),
        JointSpec("THJ4", "thbase", "thproximal", (0, 0, 0), _IDENT, (1, 0, 0),
                  0.0, 1.22173, index=18, **_TH4),
        JointSpec("THJ3", "thproximal", "thhub", (0, 0, 0.038), _IDENT, (1, 0, 0),
                  -0.20944, 0.20944, index=19, **_TH3),
        JointSpec("THJ2", "thhub", "thmiddle", (0, 0, 0), _IDENT, (0, -1, 0),
                  -0.698132, 0.698132, index=20, **_TH2),
        JointSpec("THJ1", "thmiddle", "thdistal", (0, 0, 0.032), (0.707107, 0, 0, -0.707107), (1, 0, 0),
                  -0.261799, 1.5708, index=21, **_TH1),
    ]

    pads = (
        PadSpec(1, "ff", "ffdistal", (0, -_DIST_R, 0.012), _PAD_RPY),
        PadSpec(2, "mf", "mfdistal", (0, -_DIST_R, 0.012), _PAD_RPY),
        PadSpec(3, "rf", "rfdistal", (0, -_DIST_R, 0.012), _PAD_RPY),
        PadSpec(4, "lf", "lfdistal", (0, -_DIST_R, 0.012), _PAD_RPY),
        PadSpec(5, "th", "thdistal", (0, -_TH_DIST_R, 0.013), _PAD_RPY),
        # Palm pad: centre of the palm face (y = -11 mm), normal -y.
        PadSpec(6, "palm", "palm", (0.010, -0.011, 0.050), _PAD_RPY),
    )

    # Pairs that can meet in a real grasp and so keep their collision: the thumb's middle and distal
    # against every finger's middle and distal, fingertips folding into the palm, and neighbouring
    # fingers side by side. Everything else inside the hand (e.g. proximal links overlapping the palm
    # at the knuckles, links joined by zero-length knuckle bodies) is filtered; filtering was the single
    # biggest speed-up in our contact prototypes (~5x).
    fingers = ("ff", "mf", "rf", "lf")
    pairs: list[tuple[str, str]] = []
    for f in fingers:
        for th in ("thmiddle", "thdistal"):
            for seg in ("middle", "distal"):
                pairs.append((th, f"{f}{seg}"))
        pairs.append(("palm", f"{f}distal"))
    pairs.append(("palm", "thdistal"))
    for a, b in zip(fingers[:-1], fingers[1:]):
        for seg_a in ("proximal", "middle", "distal"):
            for seg_b in ("proximal", "middle", "distal"):
                pairs.append((f"{a}{seg_a}", f"{b}{seg_b}"))

    return HandSpec(
        hand_id=HAND_ID,
        root_link="palm",
        links=tuple(links),
        joints=tuple(joints),
        pads=pads,
        collision_pairs=tuple(pairs),
        # Skin: a silicone-like fingertip. Hydroelastic modulus 1 MPa makes a 5 N press on a ~1 cm^2 patch
        # sink ~0.4 mm into a 9 mm-radius capsule, about what a real padded fingertip does.
        hydroelastic_modulus=1.0e6,
        # Hunt-Crossley dissipation 10 s/m: contact damps within a few steps without sticky rebounds.
        hunt_crossley_dissipation=10.0,
        # Rubber on plastic/cardboard: mu ~ 1.0. Drake combines it with the object's mu as 2ab/(a+b).
        friction=1.0,
        # Point contact fallback: 1e4 N/m gives ~0.5 mm penetration at 5 N, matching the hydroelastic skin.
        point_contact_stiffness=1.0e4,
    )


def replace(spec: HandSpec, **changes) -> HandSpec:
    """A copy of `spec` with fields replaced (for experiments with other gains or materials)."""
    return dataclasses.replace(spec, **changes)
