"""A labelled point cloud of the hand's surface, posed at the current link poses.

The classifier's hand branch (paper Sec. 3.6, the dual-encoder's hand input) needs the hand as points.
We sample a fixed set of points once, uniformly by area on the union of the hand's collision primitives
(the capsules and boxes of `adadex_drake.hand.spec`, the same shapes the contact engine sees), and at run
time move each point with its link:

    p_WQ = X_WL p_LQ

where L is the link frame of the point's link (points are stored in link frames), W the world frame.

Each point carries a part id: 1..5 for every link of the ff, mf, rf, lf, th finger (the little finger's
metacarpal counts as lf) and 6 for the palm, the same ids as the tactile pads and P_vt's k. The link
index (into ``spec.links``) is kept too, in :class:`HandSurfaceSamples`.

Points on primitives that overlap (a proximal capsule's base inside the palm box) are kept: they are on
*a* collision surface, and dropping them would make the sampling depend on the hand's pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.framework import LeafSystem

from adadex_drake.hand.model import HandModel
from adadex_drake.hand.spec import Box, Capsule, HandSpec, shadow_hand_spec
from adadex_drake.hand.state import HandState

__all__ = [
    "PART_IDS",
    "HandPointCloud",
    "HandSurfaceSamples",
    "hand_points_at_state",
    "hand_points_in_world",
    "primitive_area",
    "sample_hand_surface",
]

#: Part label of each `LinkSpec.part`, the pad / contact-map ids (0 is "no contact" and never a part).
PART_IDS = {"ff": 1, "mf": 2, "rf": 3, "lf": 4, "th": 5, "palm": 6}

# 512 points: the classifier's hand-branch input size; the primitives' ~0.066 m^2 of surface give one point
# per ~1.3 cm^2 (~11 mm spacing), a ring of several points around every phalanx.
DEFAULT_NUM_POINTS = 512


def primitive_area(g) -> float:
    """Surface area of a spec primitive, m^2."""
    if isinstance(g, Capsule):
        return 2.0 * np.pi * g.radius * g.length + 4.0 * np.pi * g.radius**2
    if isinstance(g, Box):
        a, b, c = g.size
        return 2.0 * (a * b + b * c + a * c)
    raise TypeError(f"unsupported hand primitive {type(g).__name__}")


def _sample_capsule(g: Capsule, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform on a capsule's surface, in the capsule's frame G (axis +z, centred)."""
    r, half = g.radius, g.length / 2.0
    cylinder = 2.0 * np.pi * r * g.length
    on_cylinder = rng.random(n) < cylinder / (cylinder + 4.0 * np.pi * r * r)
    p = np.empty((n, 3))
    m = int(on_cylinder.sum())
    theta = rng.uniform(0.0, 2.0 * np.pi, m)
    p[on_cylinder] = np.stack([r * np.cos(theta), r * np.sin(theta), rng.uniform(-half, half, m)], axis=1)
    # Caps: a uniform direction on the sphere, shifted to the end its z sign points at. The two
    # hemispheres together are one sphere of area 4 pi r^2, so this is area-uniform.
    d = rng.standard_normal((n - m, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    p[~on_cylinder] = r * d + np.outer(np.where(d[:, 2] >= 0.0, half, -half), [0.0, 0.0, 1.0])
    return p


def _sample_box(g: Box, n: int, rng: np.random.Generator) -> np.ndarray:
    """n points uniform on a box's surface, in the box's frame G (centred, axis-aligned)."""
    size = np.asarray(g.size, dtype=float)
    half = size / 2.0
    # Face pairs by their normal axis: the faces normal to axis i have area of the other two sides.
    pair_area = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    axis = rng.choice(3, size=n, p=pair_area / pair_area.sum())
    p = rng.uniform(-half, half, (n, 3))
    sign = np.where(rng.random(n) < 0.5, -1.0, 1.0)
    p[np.arange(n), axis] = sign * half[axis]
    return p


def _apportion(weights: np.ndarray, total: int) -> np.ndarray:
    """Integer counts summing to `total`, proportional to `weights` (largest remainder)."""
    quota = weights / weights.sum() * total
    counts = np.floor(quota).astype(int)
    rest = total - counts.sum()
    counts[np.argsort(-(quota - counts), kind="stable")[:rest]] += 1
    return counts


@dataclass(frozen=True)
class HandSurfaceSamples:
    """Points fixed on the hand's collision surfaces, each in its own link frame.

    Attributes:
      p_LQ: (M, 3) point positions in their link's frame L, m; sorted by link.
      part_id: (M,) int, 1..5 = ff, mf, rf, lf, th, 6 = palm (:data:`PART_IDS`).
      link_index: (M,) int, index into ``link_names`` (= ``spec.links`` order).
      link_names: names of the spec's links, for ``link_index``.
      primitive_index: (M,) int, index of the point's primitive within its link's ``geometry``.
    """

    p_LQ: np.ndarray
    part_id: np.ndarray
    link_index: np.ndarray
    link_names: tuple[str, ...]
    primitive_index: np.ndarray

    @property
    def num_points(self) -> int:
        return int(self.p_LQ.shape[0])

    def link_slices(self) -> list[tuple[int, slice]]:
        """(link index, slice of the points on that link) for each link that has points."""
        out = []
        starts = np.flatnonzero(np.r_[True, np.diff(self.link_index) != 0])
        ends = np.r_[starts[1:], self.num_points]
        for s, e in zip(starts, ends):
            out.append((int(self.link_index[s]), slice(int(s), int(e))))
        return out


def sample_hand_surface(spec: HandSpec | None = None, num_points: int = DEFAULT_NUM_POINTS,
                        seed: int = 0) -> HandSurfaceSamples:
    """Samples ``num_points`` points uniformly by area on the hand's collision primitives.

    Deterministic for a given (spec, num_points, seed). Each primitive gets a point count proportional to
    its area (largest-remainder rounding, so the split is exact rather than random), then its points are
    i.i.d. uniform on its surface.
    """
    spec = spec or shadow_hand_spec()
    if num_points < 1:
        raise ValueError(f"sample_hand_surface: num_points must be >= 1, got {num_points}")
    prims = []  # (link index, primitive index, primitive)
    for li, link in enumerate(spec.links):
        if link.part not in PART_IDS:
            raise ValueError(f"link {link.name!r} has part {link.part!r}; expected one of {list(PART_IDS)}")
        for gi, g in enumerate(link.geometry):
            prims.append((li, gi, g))
    if not prims:
        raise ValueError("sample_hand_surface: the hand spec has no collision primitives")
    counts = _apportion(np.array([primitive_area(g) for _, _, g in prims]), num_points)
    rng = np.random.default_rng(seed)
    p_parts, part, link_idx, prim_idx = [], [], [], []
    for (li, gi, g), n in zip(prims, counts):
        if n == 0:
            continue
        p_G = _sample_capsule(g, n, rng) if isinstance(g, Capsule) else _sample_box(g, n, rng)
        X_LG = RigidTransform(RollPitchYaw(g.rpy), np.asarray(g.xyz, dtype=float))
        p_parts.append((X_LG.rotation().matrix() @ p_G.T).T + X_LG.translation())
        part += [PART_IDS[spec.links[li].part]] * n
        link_idx += [li] * n
        prim_idx += [gi] * n
    return HandSurfaceSamples(
        p_LQ=np.concatenate(p_parts), part_id=np.asarray(part, dtype=int),
        link_index=np.asarray(link_idx, dtype=int), link_names=tuple(link.name for link in spec.links),
        primitive_index=np.asarray(prim_idx, dtype=int))


def hand_points_in_world(samples: HandSurfaceSamples, X_WL_by_link: dict) -> np.ndarray:
    """Poses the samples: (M, 4) float32 [x, y, z in W (m), part_id].

    Args:
      samples: from :func:`sample_hand_surface`.
      X_WL_by_link: link index (into ``samples.link_names``) -> RigidTransform X_WL; must cover every
        link that has points.
    """
    out = np.empty((samples.num_points, 4), dtype=np.float32)
    for li, sl in samples.link_slices():
        try:
            X_WL = X_WL_by_link[li]
        except KeyError:
            raise KeyError(f"hand_points_in_world: no pose for link {samples.link_names[li]!r}") from None
        out[sl, :3] = samples.p_LQ[sl] @ X_WL.rotation().matrix().T + X_WL.translation()
    out[:, 3] = samples.part_id
    return out


def _link_bodies(hand: HandModel, samples: HandSurfaceSamples) -> dict:
    """Link index -> Body of the hand, for every link that has points."""
    bodies = {}
    for li, _ in samples.link_slices():
        name = samples.link_names[li]
        if not hand.plant.HasBodyNamed(name, hand.instance):
            raise ValueError(f"the hand model has no link {name!r}; were the samples made from another spec?")
        bodies[li] = hand.plant.GetBodyByName(name, hand.instance)
    return bodies


def hand_points_at_state(hand: HandModel, plant_context, samples: HandSurfaceSamples,
                         s: HandState | None = None) -> np.ndarray:
    """The hand cloud (M, 4) float32 [x y z in W, part_id] without a diagram.

    Args:
      hand: the hand (its plant must be finalized).
      plant_context: a context of ``hand.plant``. If ``s`` is given the hand is first posed at ``s``
        in this context (``hand.set_hand_state``: it MUTATES the context); otherwise the context's
        current configuration is used.
      samples: from :func:`sample_hand_surface` (with the hand's spec).
      s: optional hand state in the world frame.
    """
    if s is not None:
        hand.set_hand_state(plant_context, s)
    poses = {li: body.EvalPoseInWorld(plant_context) for li, body in _link_bodies(hand, samples).items()}
    return hand_points_in_world(samples, poses)


class HandPointCloud(LeafSystem):
    """The hand's surface as a labelled point cloud in the world frame.

    .. pydrake_system::

        name: HandPointCloud
        input_ports:
        - body_poses
        output_ports:
        - hand.point_cloud

    Ports:

    - ``body_poses``: AbstractValue list of RigidTransform X_WB indexed by BodyIndex; wire from
      ``plant.get_body_poses_output_port()``.
    - ``hand.point_cloud``: AbstractValue holding a numpy float32 array (M, 4): x y z in the world
      frame (m) and the part id (1..5 = ff, mf, rf, lf, th, 6 = palm). Row i is always the same point
      of the hand (``samples`` row i), so rows can be tracked over time.

    The points are sampled once at construction (:func:`sample_hand_surface`); the output is
    pull-based and cheap (one matrix product per link).
    """

    def __init__(self, hand: HandModel, samples: HandSurfaceSamples | None = None, *,
                 num_points: int = DEFAULT_NUM_POINTS, seed: int = 0):
        """
        Args:
          hand: the hand, in a plant (finalized or not; the body poses come through the input port).
          samples: precomputed samples; default ``sample_hand_surface(hand.spec, num_points, seed)``.
          num_points, seed: used only when ``samples`` is None.
        """
        super().__init__()
        self._samples = samples if samples is not None else sample_hand_surface(hand.spec, num_points, seed)
        self._body_index = {li: body.index() for li, body in _link_bodies(hand, self._samples).items()}
        self._body_poses_port = self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self._cloud_port = self.DeclareAbstractOutputPort(
            "hand.point_cloud",
            lambda: AbstractValue.Make(np.zeros((0, 4), dtype=np.float32)),
            self._calc_cloud,
        )

    @property
    def samples(self) -> HandSurfaceSamples:
        """The fixed samples (link-frame points, part ids, link indices)."""
        return self._samples

    def get_body_poses_input_port(self):
        """The ``body_poses`` input port (list of X_WB by BodyIndex)."""
        return self._body_poses_port

    def get_point_cloud_output_port(self):
        """The ``hand.point_cloud`` output port: numpy float32 (M, 4) [x y z (W, m), part_id]."""
        return self._cloud_port

    def _calc_cloud(self, context, output) -> None:
        if not self._body_poses_port.HasValue(context):
            raise RuntimeError("HandPointCloud: input port 'body_poses' is not connected; wire it from "
                               "plant.get_body_poses_output_port()")
        poses = self._body_poses_port.Eval(context)
        X_WL = {}
        for li, body_index in self._body_index.items():
            if int(body_index) >= len(poses):
                raise ValueError(f"HandPointCloud: body_poses has {len(poses)} entries, no BodyIndex "
                                 f"{int(body_index)}; is it wired from the hand's plant?")
            X_WL[li] = poses[int(body_index)]
        output.set_value(hand_points_in_world(self._samples, X_WL))
