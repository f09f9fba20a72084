"""Procedural object categories: seeded, hand-graspable household shapes built with trimesh.

Each ``make_<category>(rng, ...)`` draws its dimensions from ``rng`` and returns a closed, consistently
wound mesh in the object frame O (metres): origin at the centre of mass, z up, resting on its base,
whose lowest points lie on the plane ``z = mesh.bounds[0, 2]``. Booleans use trimesh's ``manifold``
engine (manifold3d), revolved solids ``trimesh.creation.revolve``.

Sizes suit a ShadowHand (a human-sized hand): overall 4-25 cm, and the width the hand closes across is
mostly 4-10 cm. `make_object` wraps a mesh into an `ObjectModel` with the category's density, colour
and friction. Mass = density x volume is clamped into `MASS_RANGE` (30-600 g, what the hand can lift
and what grasp benchmarks use) by rescaling the density; the clamped density is `ObjectModel.density`.

Categories (see `CATEGORIES`): box, cylinder, bottle, mug, bowl, fruit, tool, torus, lblock.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import trimesh

from adadex_drake.objects.object_model import DEFAULT_FRICTION, ObjectModel

MASS_RANGE: tuple[float, float] = (0.03, 0.6)
"""Allowed object mass (kg); `make_object` rescales the density to clamp into it."""

# Angular resolution of round shapes: 48 sections keep a 4 cm radius within 0.4 mm of a true circle.
_SECTIONS = 48


# --------------------------------------------------------------------------------------------------
# Helpers
# --------------------------------------------------------------------------------------------------
def _u(rng: np.random.Generator, low: float, high: float) -> float:
    return float(rng.uniform(low, high))


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> trimesh.Trimesh:
    """Axis-aligned box spanning corners ``lo`` to ``hi`` (m)."""
    lo_a, hi_a = np.asarray(lo, dtype=float), np.asarray(hi, dtype=float)
    box = trimesh.creation.box(extents=hi_a - lo_a)
    box.apply_translation(0.5 * (lo_a + hi_a))
    return box


def _cylinder_z(radius: float, z0: float, z1: float, *, sections: int = _SECTIONS) -> trimesh.Trimesh:
    """Solid cylinder about the z axis from height ``z0`` to ``z1`` (m)."""
    cyl = trimesh.creation.cylinder(radius=radius, height=z1 - z0, sections=sections)
    cyl.apply_translation([0.0, 0.0, 0.5 * (z0 + z1)])
    return cyl


def _revolve(profile: list[tuple[float, float]], *, sections: int = _SECTIONS) -> trimesh.Trimesh:
    """Solid of revolution about z of a closed (r, z) profile that starts and ends on the axis."""
    points = np.asarray(profile, dtype=float)
    if points[0, 0] != 0.0 or points[-1, 0] != 0.0:
        raise ValueError("a revolved profile must start and end on the axis (r = 0) to enclose a solid")
    return trimesh.creation.revolve(points, sections=sections)


def _union(meshes: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(meshes, engine="manifold")


def _finish(mesh: trimesh.Trimesh, category: str) -> trimesh.Trimesh:
    """Cleans a built solid and moves its centre of mass to the origin (orientation unchanged)."""
    mesh = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:
        mesh.invert()
    if not (mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0):
        raise RuntimeError(f"procedural {category}: built mesh is not a closed solid (generator bug)")
    mesh.apply_translation(-np.asarray(mesh.center_mass))
    return mesh


# --------------------------------------------------------------------------------------------------
# Categories
# --------------------------------------------------------------------------------------------------
def make_box(rng: np.random.Generator, *, size: tuple[float, float, float] | None = None) -> trimesh.Trimesh:
    """Rectangular box (tea box, small carton): 5-9 x 4-7 cm footprint, 5-15 cm tall.

    Args:
        size: Optional fixed ``(dx, dy, dz)`` in metres, overriding the random draw.
    """
    drawn = (_u(rng, 0.05, 0.09), _u(rng, 0.04, 0.07), _u(rng, 0.05, 0.15))
    dx, dy, dz = drawn if size is None else size
    return _finish(_box((-dx / 2, -dy / 2, 0.0), (dx / 2, dy / 2, dz)), "box")


def make_cylinder(
    rng: np.random.Generator, *, radius: float | None = None, height: float | None = None
) -> trimesh.Trimesh:
    """Can: radius 2.5-4 cm, height 7-15 cm, standing on its flat base.

    Args:
        radius, height: Optional fixed dimensions (m), overriding the random draw.
    """
    r_drawn, h_drawn = _u(rng, 0.025, 0.04), _u(rng, 0.07, 0.15)
    r = r_drawn if radius is None else radius
    h = h_drawn if height is None else height
    return _finish(_cylinder_z(r, 0.0, h), "cylinder")


def make_bottle(rng: np.random.Generator) -> trimesh.Trimesh:
    """Bottle: revolved profile with a chamfered base, body, smooth shoulder, neck and rounded lip.

    Body radius 2.8-3.8 cm, overall height about 13-21 cm, neck radius 1.1-1.5 cm.
    """
    r_body = _u(rng, 0.028, 0.038)
    h_body = _u(rng, 0.09, 0.14)
    h_shoulder = _u(rng, 0.02, 0.035)
    r_neck = _u(rng, 0.011, 0.015)
    h_neck = _u(rng, 0.015, 0.03)
    chamfer = 0.003  # a 3 mm base chamfer: real bottles stand on a slightly smaller ring
    lip = 0.002
    profile = [(0.0, 0.0), (r_body - chamfer, 0.0), (r_body, chamfer), (r_body, h_body)]
    # Shoulder: cosine blend from the body radius down to the neck radius.
    for t in np.linspace(0.0, 1.0, 9)[1:]:
        r = r_neck + (r_body - r_neck) * 0.5 * (1.0 + np.cos(np.pi * t))
        profile.append((float(r), h_body + h_shoulder * float(t)))
    top = h_body + h_shoulder + h_neck
    profile += [(r_neck, top - lip), (r_neck - lip, top), (0.0, top)]
    return _finish(_revolve(profile), "bottle")


def make_mug(rng: np.random.Generator) -> trimesh.Trimesh:
    """Mug: open cylindrical shell with a thick bottom and a torus-ring handle, opening up.

    Outer radius 3.5-4.5 cm, height 8-10.5 cm, wall 4-6 mm, bottom 6-9 mm; the handle loop (tube radius
    5-7.5 mm) leaves a 1.3-2.5 cm finger hole.
    """
    r_out = _u(rng, 0.035, 0.045)
    height = _u(rng, 0.08, 0.105)
    wall = _u(rng, 0.004, 0.006)
    bottom = _u(rng, 0.006, 0.009)
    tube = _u(rng, 0.005, 0.0075)
    # The ring must fit between the bottom and the rim with ~8 mm to spare at each end.
    ring = min(_u(rng, 0.022, 0.03), 0.5 * height - tube - 0.008)
    handle = trimesh.creation.torus(ring, tube, major_sections=32, minor_sections=12)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))  # ring in xz
    # Centred on the wall: the inner half merges into the wall, the cavity cut removes what pokes inside.
    handle.apply_translation([r_out, 0.0, 0.5 * height])
    body = _union([_cylinder_z(r_out, 0.0, height), handle])
    cavity = _cylinder_z(r_out - wall, bottom, height + 0.01)
    mug = trimesh.boolean.difference([body, cavity], engine="manifold")
    return _finish(mug, "mug")


def make_bowl(rng: np.random.Generator) -> trimesh.Trimesh:
    """Bowl: revolved thick shell, rim radius 5.5-7 cm, height 4.5-7 cm, wall 4-6 mm, flat foot."""
    r_rim = _u(rng, 0.055, 0.07)
    height = _u(rng, 0.045, 0.07)
    r_foot = _u(rng, 0.45, 0.6) * r_rim
    wall = _u(rng, 0.004, 0.006)
    floor = _u(rng, 0.005, 0.008)
    power = _u(rng, 0.6, 0.85)  # < 1: the wall flares quickly above the foot, like a real bowl

    def r_outer(z: float) -> float:
        return r_foot + (r_rim - r_foot) * (z / height) ** power

    outer = [(r_outer(float(z)), float(z)) for z in np.linspace(0.0, height, 11)[1:]]
    inner = [(r_outer(float(z)) - wall, float(z)) for z in np.linspace(height, floor, 11)]
    profile = [(0.0, 0.0), (r_foot, 0.0), *outer, *inner, (0.0, floor)]
    return _finish(_revolve(profile), "bowl")


def make_fruit(rng: np.random.Generator) -> trimesh.Trimesh:
    """Fruit: bumpy ellipsoid (semi-axes 3-4.5 cm) with a small flat base so it does not roll.

    A subdivided icosphere is displaced radially by four random low-frequency plane waves on the unit
    sphere (a cheap stand-in for low-order spherical harmonics; total amplitude <= 8 %, so the surface
    stays star-shaped and free of self-intersections), then scaled into an ellipsoid.
    """
    axes = np.array([_u(rng, 0.032, 0.045), _u(rng, 0.032, 0.045), _u(rng, 0.03, 0.045)])
    sphere = trimesh.creation.icosphere(subdivisions=3)  # 1280 faces
    u = np.asarray(sphere.vertices, dtype=float)
    radius = np.ones(len(u))
    for _ in range(4):
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        frequency, phase, amplitude = _u(rng, 1.0, 2.5), _u(rng, 0.0, 2 * np.pi), _u(rng, 0.008, 0.02)
        radius += amplitude * np.cos(frequency * (u @ direction) + phase)
    vertices = u * radius[:, None] * axes
    # Flatten the lowest 3 mm onto a plane: the bottom cap is a graph over xy, so this cannot fold.
    z_floor = vertices[:, 2].min() + 0.003
    vertices[:, 2] = np.maximum(vertices[:, 2], z_floor)
    return _finish(trimesh.Trimesh(vertices, sphere.faces, process=False), "fruit")


def make_tool(rng: np.random.Generator) -> trimesh.Trimesh:
    """Tool lying on the table: a hammer (cylinder handle + box head) or a spatula (handle + flat blade).

    The handle lies along +x with its underside on the table; hammer: handle 16-21 cm long, 2.4-3.2 cm
    thick, head 7-10 cm across; spatula: handle 12-16 cm, 1.6-2.2 cm thick, blade 6-9 x 5-8 cm, 3-5 mm.
    """
    if rng.random() < 0.5:
        length, r = _u(rng, 0.16, 0.21), _u(rng, 0.012, 0.016)
        head_len, head_w = _u(rng, 0.07, 0.10), _u(rng, 0.022, 0.03)
        head_h = max(2 * r, _u(rng, 0.025, 0.032))
        handle = trimesh.creation.cylinder(radius=r, height=length, sections=32)
        handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0.0, 1.0, 0.0]))
        handle.apply_translation([length / 2, 0.0, r])  # underside on z = 0, like the head
        head = _box((length - head_w, -head_len / 2, 0.0), (length, head_len / 2, head_h))
        return _finish(_union([handle, head]), "tool")
    length, r = _u(rng, 0.12, 0.16), _u(rng, 0.008, 0.011)
    blade_len, blade_w, blade_t = _u(rng, 0.06, 0.09), _u(rng, 0.05, 0.08), _u(rng, 0.003, 0.005)
    handle = trimesh.creation.cylinder(radius=r, height=length, sections=32)
    handle.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [0.0, 1.0, 0.0]))
    handle.apply_translation([length / 2, 0.0, r])
    overlap = 0.015  # the handle runs 1.5 cm over the blade so the union is one solid
    blade = _box((length - overlap, -blade_w / 2, 0.0), (length - overlap + blade_len, blade_w / 2, blade_t))
    return _finish(_union([handle, blade]), "tool")


def make_torus(rng: np.random.Generator) -> trimesh.Trimesh:
    """Ring lying flat: centre-line radius 3-4.5 cm, tube radius 0.9-1.4 cm (outer diameter 8-12 cm)."""
    ring, tube = _u(rng, 0.03, 0.045), _u(rng, 0.009, 0.014)
    torus = trimesh.creation.torus(ring, tube, major_sections=_SECTIONS, minor_sections=16)
    return _finish(torus, "torus")


def make_lblock(rng: np.random.Generator) -> trimesh.Trimesh:
    """L-shaped block (wooden toy piece): a base bar with an upright at one end, and with probability
    1/2 a side arm at the other end (an irregular three-box union). Bars 2.5-6 cm thick, <= 13 cm long."""
    lx, ly, lz = _u(rng, 0.08, 0.13), _u(rng, 0.035, 0.06), _u(rng, 0.025, 0.04)
    ux, uz = _u(rng, 0.025, 0.04), _u(rng, 0.05, 0.09)
    parts = [
        _box((0.0, 0.0, 0.0), (lx, ly, lz)),
        _box((0.0, 0.0, 0.0), (ux, ly, uz)),  # upright, sharing the base's footprint at x = 0
    ]
    if rng.random() < 0.5:
        ax, ay = _u(rng, 0.025, 0.04), _u(rng, 0.03, 0.05)
        parts.append(_box((lx - ax, 0.0, 0.0), (lx, ly + ay, lz)))  # side arm along +y at the far end
    return _finish(_union(parts), "lblock")


# --------------------------------------------------------------------------------------------------
# Category table and the ObjectModel factory
# --------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class CategorySpec:
    """A procedural category: its mesh generator and physical defaults. Calling it builds a mesh.

    Attributes:
        make: ``make(rng, **params) -> Trimesh`` generator.
        density: Nominal density (kg/m^3) before the mass clamp; the comment in `CATEGORIES` says why.
        rgb: Display colour in [0, 1].
        friction: Coulomb friction coefficient.
    """

    make: Callable[..., trimesh.Trimesh]
    density: float
    rgb: tuple[float, float, float]
    friction: float = DEFAULT_FRICTION

    def __call__(self, rng: np.random.Generator, **params: float) -> trimesh.Trimesh:
        return self.make(rng, **params)


CATEGORIES: dict[str, CategorySpec] = {
    # Solid objects use the bulk density of a filled household item (300-800 kg/m^3); shells use the
    # density of their material, since their mass is all in the wall.
    "box": CategorySpec(make_box, 400.0, (0.80, 0.62, 0.38)),  # cardboard box with dry contents
    "cylinder": CategorySpec(make_cylinder, 600.0, (0.75, 0.15, 0.15)),  # partly filled can
    "bottle": CategorySpec(make_bottle, 450.0, (0.25, 0.55, 0.80), friction=0.6),  # half-full PET bottle
    "mug": CategorySpec(make_mug, 2000.0, (0.92, 0.90, 0.85), friction=0.6),  # glazed stoneware shell
    "bowl": CategorySpec(make_bowl, 1500.0, (0.35, 0.65, 0.55)),  # melamine shell
    "fruit": CategorySpec(make_fruit, 750.0, (0.85, 0.45, 0.10), friction=0.8),  # apple-like flesh
    "tool": CategorySpec(make_tool, 1100.0, (0.45, 0.45, 0.50)),  # nylon / wood-and-steel average
    "torus": CategorySpec(make_torus, 900.0, (0.60, 0.30, 0.65), friction=0.8),  # rubbery plastic ring
    "lblock": CategorySpec(make_lblock, 500.0, (0.85, 0.75, 0.30)),  # pine wood block
}


def lay_down(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """The solid turned 90 deg about x (its z axis along y), centre of mass kept at the origin: a can or
    bottle on its side, a box on its long face. Returns a new mesh."""
    out = mesh.copy()
    out.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1.0, 0.0, 0.0]))
    out.apply_translation(-np.asarray(out.center_mass))
    return out


def make_object(
    category: str,
    seed: int,
    *,
    name: str | None = None,
    split: str = "user",
    lying: bool = False,
    **params: float,
) -> ObjectModel:
    """Builds the `ObjectModel` of ``category`` from ``seed`` (same seed, same object, bit for bit).

    Args:
        category: A key of `CATEGORIES`.
        seed: Non-negative integer seeding ``numpy.random.default_rng``.
        name: Model name; default ``"<category>_s<seed>"``.
        split: The split the object belongs to (see `object_model.SPLIT_NAMES`).
        lying: Turn the built solid onto its side (`lay_down`): the other stable pose of a can or a box.
        **params: Fixed dimensions passed to the generator (e.g. ``size=`` for a box).

    Raises:
        KeyError: unknown category.
    """
    if category not in CATEGORIES:
        raise KeyError(f"unknown object category {category!r}; known: {sorted(CATEGORIES)}")
    if int(seed) < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed}")
    spec = CATEGORIES[category]
    mesh = spec(np.random.default_rng(int(seed)), **params)
    if lying:
        mesh = lay_down(mesh)
    lo, hi = MASS_RANGE
    nominal_mass = spec.density * float(mesh.volume)
    density = float(np.clip(nominal_mass, lo, hi)) / float(mesh.volume)
    return ObjectModel.from_mesh(
        mesh,
        name=name if name is not None else f"{category}_s{int(seed)}",
        category=category,
        split=split,
        density=density,
        rgb=spec.rgb,
        friction=spec.friction,
        seed=int(seed),
    )
