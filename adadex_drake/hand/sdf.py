"""Generates the ShadowHand SDFormat model from `adadex_drake.hand.spec`.

The shipped file `assets/hand/shadow_hand.sdf` is this generator's output; a test checks they are
identical. Regenerate after changing the spec with:

    python -m adadex_drake.hand.sdf --write
"""

from __future__ import annotations

import argparse
from importlib import resources
from pathlib import Path
from xml.sax.saxutils import escape

import numpy as np

from adadex_drake.hand.spec import Capsule, HandSpec, LinkSpec, shadow_hand_spec

PART_COLOURS = {
    # One colour per hand part, so a screenshot shows which finger touched what.
    "palm": (0.35, 0.35, 0.38, 1.0),
    "ff": (0.85, 0.33, 0.24, 1.0),
    "mf": (0.93, 0.69, 0.13, 1.0),
    "rf": (0.30, 0.69, 0.29, 1.0),
    "lf": (0.20, 0.47, 0.80, 1.0),
    "th": (0.58, 0.40, 0.74, 1.0),
}

# Links without geometry (knuckles, thumb base and hub) still need a positive-definite inertia.
_POINT_MASS_RADIUS = 0.005


def shipped_sdf_path() -> Path:
    """Path of the SDFormat file shipped as package data."""
    return Path(str(resources.files("adadex_drake") / "assets" / "hand" / "shadow_hand.sdf"))


def _f(x: float) -> str:
    return f"{float(x):.6g}"


def _vec(v) -> str:
    return " ".join(_f(x) for x in v)


def _quat_to_rpy(q) -> tuple[float, float, float]:
    w, x, y, z = q
    n = np.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return float(roll), float(pitch), float(yaw)


def _primitive_volume(g) -> float:
    if isinstance(g, Capsule):
        return np.pi * g.radius**2 * g.length + 4.0 / 3.0 * np.pi * g.radius**3
    return float(np.prod(g.size))


def _primitive_inertia(g, mass: float) -> np.ndarray:
    """Inertia (kg m^2) of a solid primitive about its own centre, in its own frame."""
    if isinstance(g, Capsule):
        r, L = g.radius, g.length
        vc = np.pi * r * r * L
        vs = 4.0 / 3.0 * np.pi * r**3
        mc, ms = mass * vc / (vc + vs), mass * vs / (vc + vs)
        i_perp = mc * (L * L / 12 + r * r / 4) + ms * (2 * r * r / 5 + L * L / 4 + 3 * L * r / 8)
        i_axis = mc * r * r / 2 + ms * 2 * r * r / 5
        return np.diag([i_perp, i_perp, i_axis])
    a, b, c = g.size
    return mass / 12.0 * np.diag([b * b + c * c, a * a + c * c, a * a + b * b])


def _rpy_matrix(rpy) -> np.ndarray:
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def link_inertial(link: LinkSpec) -> tuple[np.ndarray, np.ndarray]:
    """Centre of mass (m, link frame) and inertia about it (kg m^2), mass spread by primitive volume."""
    if not link.geometry:
        i = 2.0 / 5.0 * link.mass * _POINT_MASS_RADIUS**2
        return np.zeros(3), np.diag([i, i, i])
    vols = np.array([_primitive_volume(g) for g in link.geometry])
    masses = link.mass * vols / vols.sum()
    centres = np.array([g.xyz for g in link.geometry], dtype=float)
    com = (masses[:, None] * centres).sum(axis=0) / link.mass
    inertia = np.zeros((3, 3))
    for g, m, c in zip(link.geometry, masses, centres):
        R = _rpy_matrix(g.rpy)
        d = c - com
        inertia += R @ _primitive_inertia(g, m) @ R.T + m * (d @ d * np.eye(3) - np.outer(d, d))
    return com, inertia


def _geometry_xml(g) -> str:
    if isinstance(g, Capsule):
        return f"<capsule><radius>{_f(g.radius)}</radius><length>{_f(g.length)}</length></capsule>"
    return f"<box><size>{_vec(g.size)}</size></box>"


def _link_xml(spec: HandSpec, link: LinkSpec, link_pose: str) -> str:
    com, inertia = link_inertial(link)
    lines = [
        f'    <link name="{link.name}">',
        f"      <pose{link_pose}</pose>",
        "      <inertial>",
        f"        <pose>{_vec(com)} 0 0 0</pose>",
        f"        <mass>{_f(link.mass)}</mass>",
        "        <inertia>",
        f"          <ixx>{_f(inertia[0, 0])}</ixx><ixy>{_f(inertia[0, 1])}</ixy><ixz>{_f(inertia[0, 2])}</ixz>",
        f"          <iyy>{_f(inertia[1, 1])}</iyy><iyz>{_f(inertia[1, 2])}</iyz><izz>{_f(inertia[2, 2])}</izz>",
        "        </inertia>",
        "      </inertial>",
    ]
    colour = _vec(PART_COLOURS[link.part])
    for k, g in enumerate(link.geometry):
        pose = f"{_vec(g.xyz)} {_vec(g.rpy)}"
        lines += [
            f'      <visual name="{link.name}_visual_{k}">',
            f"        <pose>{pose}</pose>",
            f"        <geometry>{_geometry_xml(g)}</geometry>",
            f"        <material><diffuse>{colour}</diffuse></material>",
            "      </visual>",
            f'      <collision name="{link.name}_collision_{k}">',
            f"        <pose>{pose}</pose>",
            f"        <geometry>{_geometry_xml(g)}</geometry>",
            "        <drake:proximity_properties>",
            "          <drake:compliant_hydroelastic/>",
            f"          <drake:hydroelastic_modulus>{_f(spec.hydroelastic_modulus)}</drake:hydroelastic_modulus>",
            f"          <drake:mesh_resolution_hint>{_f(link.resolution_hint)}</drake:mesh_resolution_hint>",
            f"          <drake:hunt_crossley_dissipation>{_f(spec.hunt_crossley_dissipation)}"
            "</drake:hunt_crossley_dissipation>",
            f"          <drake:mu_dynamic>{_f(spec.friction)}</drake:mu_dynamic>",
            f"          <drake:mu_static>{_f(spec.friction)}</drake:mu_static>",
            f"          <drake:point_contact_stiffness>{_f(spec.point_contact_stiffness)}"
            "</drake:point_contact_stiffness>",
            "        </drake:proximity_properties>",
            "      </collision>",
        ]
    lines.append("    </link>")
    return "\n".join(lines)


def generate_hand_sdf(spec: HandSpec | None = None) -> str:
    """SDFormat 1.9 text of the hand: links, 22 actuated revolute joints, pad frames, collision filters."""
    spec = spec or shadow_hand_spec()
    out = [
        '<?xml version="1.0"?>',
        "<!-- Generated by adadex_drake.hand.sdf from adadex_drake/hand/spec.py. Do not edit by hand:",
        "     run `python -m adadex_drake.hand.sdf --write` after changing the spec. -->",
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">',
        '  <model name="shadow_hand">',
        f"    <!-- hand_id: {escape(spec.hand_id)} -->",
    ]
    parent_of = {j.child: j for j in spec.joints}
    for link in spec.links:
        joint = parent_of.get(link.name)
        if joint is None:
            pose = ">0 0 0 0 0 0"
        else:
            # Child link pose relative to its parent link = the joint origin (joint frame = child frame).
            pose = f' relative_to="{joint.parent}">{_vec(joint.xyz)} {_vec(_quat_to_rpy(joint.quat_wxyz))}'
        out.append(_link_xml(spec, link, pose))
    for j in spec.joints_in_order():
        axis = np.asarray(j.axis, dtype=float)
        axis = axis / np.linalg.norm(axis)
        out += [
            f'    <joint name="{j.name}" type="revolute">',
            f"      <!-- 22-DoF index {j.index} -->",
            f"      <parent>{j.parent}</parent>",
            f"      <child>{j.child}</child>",
            "      <axis>",
            f"        <xyz>{_vec(axis)}</xyz>",
            f"        <limit><lower>{_f(j.lower)}</lower><upper>{_f(j.upper)}</upper>"
            f"<effort>{_f(j.effort)}</effort></limit>",
            "      </axis>",
            f'      <drake:controller_gains p="{_f(j.kp)}" d="{_f(j.kd)}"/>',
            "    </joint>",
        ]
    for pad in spec.pads:
        out += [
            f'    <frame name="pad_{pad.name}" attached_to="{pad.link}">',
            f'      <pose relative_to="{pad.link}">{_vec(pad.xyz)} {_vec(pad.rpy)}</pose>',
            "    </frame>",
        ]
    # Collision filtering: Drake's collision filter groups exclude whole groups from each other; we put
    # every link with geometry in one group that ignores itself, and give the allowed pairs their own
    # groups that do not ignore each other. That is not expressible with groups alone, so the filter is
    # applied programmatically by `adadex_drake.hand.model.ApplyHandCollisionFilters`; the SDF only
    # documents the allowed pairs.
    out.append("    <!-- allowed self-collision pairs: " + ", ".join(f"{a}/{b}" for a, b in spec.collision_pairs)
               + " -->")
    out += ["  </model>", "</sdf>", ""]
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="overwrite the shipped SDFormat file")
    parser.add_argument("--out", type=Path, help="write to this path instead")
    args = parser.parse_args(argv)
    text = generate_hand_sdf()
    if args.write or args.out:
        path = args.out or shipped_sdf_path()
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
        print(f"wrote {path}")
    else:
        print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
