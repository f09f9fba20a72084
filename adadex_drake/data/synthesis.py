"""Batched differentiable grasp synthesis: the data engine's candidate generator and the "analytic
synthesis" baseline.

In the spirit of Liu et al. 2021 ("Synthesizing diverse and physically stable grasps with arbitrary hand
structures using differentiable force closure estimator", DFC) and DexGraspNet (Wang et al. 2023): many
hand states are optimised at once by annealed, noisy, RMSProp-scaled gradient steps with a Metropolis
accept/reject per candidate, on an energy

    E = w_dis  E_dis    sum over the candidate's contact pads of |gap(pad link, object)|           (m)
      + w_fc   E_fc     net-wrench residual of inward normal forces at the contact pads            (-)
      + w_nrm  E_nrm    sum over contact pads of (1 + n_pad . n_obj) / 2, pads facing the surface  (-)
      + w_pen  E_pen    sum over collision spheres of relu(r - sdf(centre))                        (m)
      + w_opt  E_opt    sum over object surface points of their depth inside the hand's spheres    (m)
      + w_spen E_spen   sum over non-adjacent sphere pairs of relu(r_a + r_b - |c_a - c_b|)        (m)
      + w_jnt  E_jnt    sum of joint-limit violations                                              (rad)
      + w_tbl  E_tbl    sum over the hand's support points of relu(table_z + clearance - lowest)   (m)

Frames and units: everything is in the object frame O (origin at the centre of mass, z up with the object
resting on the table), metres and radians. States follow `adadex_drake.hand.state.HandState`:
[p_OP (3), q_OP (4, w x y z), j (22)], the palm (root link) pose in O and the joint angles.

Contacts. Each candidate gets a random set of pads that must touch the object: always the thumb, each of
the four fingers with probability `finger_probability` (at least one), the palm with probability
`palm_probability`. Pads are the hand's tactile sensors and the contact-map classes, so contacts are on
pads (not DexGraspNet's free contact points): the states are the poses where the chosen pads just touch
the surface, ready for a closing motion along the pad normals. A pad's distance is the gap between its
link's collision geometry (the distal phalanx, or the palm box) and the object, since all of that link's
geometry reports to the pad (`adadex_drake.hand.spec.PadSpec`); `E_nrm` turns the pad side of the link
towards the surface. The force-closure proxy is a net-wrench residual (`wrench_residual`) rather than
DFC's || G c ||, which with unit forces penalises a thumb opposing several fingers.

The object is seen through a signed-distance grid (`ObjectSDF`, sampled trilinearly with
`torch.nn.functional.grid_sample`, normals from the grid's gradient), plus a few hundred surface samples
that catch thin features the grid blurs. The reported figures (`SynthesisResult.penetration`,
`contact_distance`) are recomputed with exact mesh distances, not with the grid.
"""

# No `from __future__ import annotations` here: SynthesisConfig is loaded with pydrake's yaml_load_typed,
# which reads the dataclass field types at run time and does not resolve string annotations.
import math
import time
from dataclasses import dataclass
from typing import Dict, Optional, Tuple

import numpy as np
import torch
import torch.nn.functional as F
import trimesh
from scipy.spatial.transform import Rotation

from adadex_drake.hand.spec import NUM_JOINTS, NUM_PADS, HandSpec, shadow_hand_spec
from adadex_drake.hand.torch_kinematics import STATE_DIM, TorchHandKinematics

__all__ = [
    "GraspEnergy",
    "anneal",
    "wrench_residual",
    "GraspSynthesizer",
    "ObjectSDF",
    "PRESHAPE",
    "SynthesisConfig",
    "SynthesisResult",
    "joint_angle_entropy",
]

TERM_NAMES = ("distance", "force_closure", "normal_alignment", "penetration", "object_points",
              "self_penetration", "joint_limits", "table")

#: Mean joint angles (rad) of the initial pre-shape: an open thumb-opposition hand. The fingers are
#: slightly curled and the thumb is rotated under the palm so that its pad faces the index and middle pads
#: ~8.5 cm away (normals within ~20 deg of opposed): an object up to that wide fits between them at the
#: start, and closing onto it is the optimisation's job. Unlisted joints start at 0.
PRESHAPE = {"FFJ3": 0.4, "FFJ2": 0.3, "FFJ1": 0.2, "MFJ3": 0.4, "MFJ2": 0.3, "MFJ1": 0.2,
            "RFJ3": 0.4, "RFJ2": 0.3, "RFJ1": 0.2, "LFJ5": 0.1, "LFJ3": 0.4, "LFJ2": 0.3, "LFJ1": 0.2,
            "THJ5": 0.8, "THJ4": 0.5, "THJ2": -0.5, "THJ1": 0.1}

_PALM_PAD = NUM_PADS - 1  # index of the palm pad (id 6)
_THUMB_PAD = 4  # index of the thumb pad (id 5)


@dataclass
class SynthesisConfig:
    """Parameters of `GraspSynthesizer`. Units: metres, radians; energies are dimensionless sums of the
    weighted terms (a weight of 100 per metre makes 1 cm worth 1 energy unit)."""

    # ---- optimisation ---------------------------------------------------------------------------------
    #: Annealing steps (one energy + gradient evaluation each). 300 reach sub-centimetre pad distances on
    #: household objects; DexGraspNet's 6000 buy diversity and force closure we get from the initial
    #: spread and the later simulation filter instead.
    num_steps: int = 300
    #: RMSProp-normalised step of the palm position at the first and last step, m (geometric decay). A
    #: normalised gradient moves every coordinate by about one step, so 5 mm crosses a 5 cm gap in ~10
    #: steps while the final 0.3 mm leaves sub-millimetre jitter around the touching pose.
    step_size: float = 0.005
    step_size_final: float = 0.0003
    #: Step of a quaternion component and of a joint angle per unit `step_size`: a 0.1 m lever turns a
    #: joint step of 10 x 5 mm = 0.05 rad into ~5 mm at the fingertip, matching the translation step; a
    #: quaternion component of 3 x 5 mm = 0.015 is ~0.03 rad of palm rotation (~4 mm at the fingertips).
    rotation_step_scale: float = 3.0
    joint_step_scale: float = 10.0
    #: RMSProp averaging of the squared gradient (DexGraspNet's 0.98).
    rmsprop_decay: float = 0.98
    #: Langevin jitter: Gaussian noise with a standard deviation of this many steps on every coordinate,
    #: decaying with the step size. Exploration early, negligible at the end.
    noise_scale: float = 0.3
    #: Metropolis temperature (energy units) at the first and last step, geometric in between. At 1.0 an
    #: energy rise of 1 (a centimetre of pad distance) is accepted with probability 1/e; at 0.01 only
    #: millimetre rises are, so the end of the run is a noisy descent.
    temperature: float = 1.0
    temperature_final: float = 0.01

    # ---- energy weights -------------------------------------------------------------------------------
    #: per metre of pad-to-surface gap (100: 1 cm = 1).
    w_distance: float = 100.0
    #: per unit of the wrench residual (`wrench_residual`, 0 balanced .. 1 all forces one way): 3 makes
    #: balancing the contacts worth moving a pad by 3 cm.
    w_force_closure: float = 3.0
    #: per contact pad facing the surface edge-on (half the weight of a pad facing away): pads should
    #: touch with their pad side, since the closing motion pushes along the pad normals. 2.0 against 0.5:
    #: 44 vs 33 of 70 lifts in the station (hydroelastic), the 10 lowest-energy valid candidates of 32 on
    #: each of box_00/01, mug_00/01, cylinder_00/01, fruit_00.
    w_normal_alignment: float = 2.0
    #: per metre of sphere penetration into the object (300: 1 mm of one sphere = 0.3, three times the
    #: price of a millimetre of distance, so pads settle on the surface rather than inside).
    w_penetration: float = 300.0
    #: per metre of object surface points inside hand spheres.
    w_object_points: float = 100.0
    #: per metre of sphere overlap between non-adjacent hand links (DexGraspNet's self-penetration weight
    #: is 10 against its distance weight of 100; ours is as strict as the distance, since fingers passing
    #: through each other would be caught by the simulation's allowed self-collision pairs).
    w_self_penetration: float = 100.0
    #: per radian outside the joint limits (joints are also projected onto the limits after every step).
    w_joint_limits: float = 10.0
    #: per metre below the table plane plus clearance.
    w_table: float = 300.0

    # ---- contacts -------------------------------------------------------------------------------------
    #: lever (m) that weighs a torque like a unit force in the wrench residual: 5 cm, about the radius of
    #: a hand-sized object.
    fc_torque_length: float = 0.05
    #: share of the total contact force spread evenly over the chosen pads in the residual, so that no
    #: chosen pad can be left idle (0: any balancing subset suffices; 1: DFC's equal forces).
    fc_min_share: float = 0.2
    #: probability that each of ff, mf, rf, lf must touch (at least one always does; the thumb always does).
    finger_probability: float = 0.6
    #: probability that the palm pad must touch.
    palm_probability: float = 0.2

    # ---- initialisation -------------------------------------------------------------------------------
    #: gap between the palm's surface and the object's convex hull along the approach direction, m
    #: (uniform). The pre-shaped fingers and thumb straddle the object below the palm, so a gap of
    #: 1-4 cm starts most candidates open around the object without touching it.
    init_distance_min: float = 0.01
    init_distance_max: float = 0.04
    #: gap (m, uniform from 0) for candidates whose palm must touch; their finger flexion starts at
    #: `init_palm_flexion` times the pre-shape's.
    init_palm_gap: float = 0.01
    init_palm_flexion: float = 0.3
    #: standard deviation of the offset between the pre-shape's grasp centre and the object's centre in
    #: the palm plane, m: spreads the contacts over the object.
    init_lateral_std: float = 0.015
    #: the roll of the hand about the approach direction is the narrowest of this many random rolls
    #: (width of the object along the thumb-finger axis): 1 is uniform, more favours rolls that fit
    #: the object between thumb and fingers.
    init_roll_tries: int = 3
    #: standard deviation of a random rotation applied to the palm after facing the object, rad.
    init_rotation_jitter: float = 0.2
    #: standard deviation of the joints around `PRESHAPE`, rad (then clipped to the limits).
    init_joint_std: float = 0.1
    #: minimum height of the approach point above the table, m: directions from below are redrawn.
    init_min_height: float = 0.03

    # ---- object representation ------------------------------------------------------------------------
    #: SDF grid spacing, m. Trilinear interpolation is exact on flat faces; 3 mm keeps curved surfaces
    #: within ~0.1 mm (edges within ~1 mm) and takes 0.2-0.5 s to build for a 12 cm object.
    sdf_resolution: float = 0.003
    #: grid margin around the object's bounding box, m; beyond it the distance is extrapolated.
    sdf_margin: float = 0.04
    #: object surface points tested against the hand's spheres (catches walls thinner than the grid).
    num_object_points: int = 256

    # ---- table and filters ----------------------------------------------------------------------------
    #: clearance the hand keeps above the table plane, m.
    table_clearance: float = 0.005
    #: a candidate is `valid` when its mean contact-pad distance and penetration are below these, m.
    valid_contact_distance: float = 0.01
    valid_penetration: float = 0.005

    def validate(self) -> None:
        """Raises ValueError naming the first bad field."""
        if int(self.num_steps) < 1:
            raise ValueError(f"SynthesisConfig.num_steps must be >= 1, got {self.num_steps}")
        positive = ("step_size", "step_size_final", "rotation_step_scale", "joint_step_scale",
                    "fc_torque_length", "temperature", "temperature_final", "sdf_resolution", "sdf_margin")
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"SynthesisConfig.{name} must be positive and finite, got {v}")
        non_negative = ("noise_scale", "w_distance", "w_force_closure", "w_normal_alignment", "w_penetration",
                        "w_object_points", "w_self_penetration", "w_joint_limits", "w_table",
                        "init_distance_min", "init_palm_gap", "init_palm_flexion", "init_lateral_std",
                        "init_rotation_jitter", "init_joint_std", "table_clearance", "valid_contact_distance",
                        "valid_penetration")
        for name in non_negative:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"SynthesisConfig.{name} must be >= 0 and finite, got {v}")
        if not 0.0 <= self.rmsprop_decay < 1.0:
            raise ValueError(f"SynthesisConfig.rmsprop_decay must be in [0, 1), got {self.rmsprop_decay}")
        for name in ("finger_probability", "palm_probability", "fc_min_share"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise ValueError(f"SynthesisConfig.{name} must be a probability, got {getattr(self, name)}")
        if self.init_distance_max < self.init_distance_min:
            raise ValueError("SynthesisConfig.init_distance_max must be >= init_distance_min")
        if int(self.init_roll_tries) < 1:
            raise ValueError("SynthesisConfig.init_roll_tries must be >= 1")
        if int(self.num_object_points) < 0:
            raise ValueError("SynthesisConfig.num_object_points must be >= 0")


@dataclass
class SynthesisResult:
    """Candidates of one `GraspSynthesizer.synthesize` call; every pose is in the object frame O.

    Attributes:
      states: (num, 29) float64 [p_OP (m), q_OP (w x y z, unit, w >= 0), j (rad, within the limits)].
      energy: (num,) total weighted energy at the final states (grid SDF).
      terms: term name -> (num,) unweighted term values at the final states (see the module docstring
        for units: `TERM_NAMES`).
      penetration: (num,) deepest penetration of the hand's collision spheres into the object, m, >= 0,
        from exact mesh distances (also counting object surface points inside the spheres).
      contact_distance: (num,) mean |distance| of the chosen pads to the object surface, m (exact).
      pad_distance: (num, 6) signed gap between each pad's link geometry (its collision spheres) and the
        object, m (exact; negative when penetrating), for all six pads, chosen or not.
      contact_pads: (num, 6) bool, the pads (ids 1..6 at 0..5) each candidate had to bring into contact.
      energy_history: (num_steps,) mean energy over the candidates after each step.
      table_clearance: (num,) lowest point of the hand above the table plane, m (inf without a table).
      valid: (num,) bool, contact_distance and penetration under the config's thresholds and the hand
        above the table.
      seed: the seed the candidates were drawn with.
      wall_time: seconds spent in `synthesize` (SDF build included).
    """

    states: np.ndarray
    energy: np.ndarray
    terms: Dict[str, np.ndarray]
    penetration: np.ndarray
    contact_distance: np.ndarray
    pad_distance: np.ndarray
    contact_pads: np.ndarray
    energy_history: np.ndarray
    table_clearance: np.ndarray
    valid: np.ndarray
    seed: int = 0
    wall_time: float = 0.0

    def __len__(self) -> int:
        return int(self.states.shape[0])


# ------------------------------------------------------------------------------------------------------
# The object's signed distance
# ------------------------------------------------------------------------------------------------------
def _check_mesh(mesh) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"grasp synthesis needs a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise ValueError("grasp synthesis: the object mesh is empty (no faces)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("grasp synthesis: the object mesh has non-finite vertices")
    if not mesh.is_watertight:
        raise ValueError("grasp synthesis: the object mesh is not watertight, so its signed distance (inside "
                         "vs outside) is undefined; repair it first (adadex_drake.objects.mesh_import)")
    if not mesh.volume > 0:
        raise ValueError(f"grasp synthesis: the object mesh encloses no volume ({mesh.volume:.3g} m^3); "
                         "is it inside out?")
    return mesh


class _ExactDistance:
    """Exact signed distance to a closed mesh (negative inside, m): Open3D ray casting if available,
    else trimesh's closest-point query."""

    def __init__(self, mesh: trimesh.Trimesh):
        self._mesh = mesh
        try:
            import open3d as o3d

            self._scene = o3d.t.geometry.RaycastingScene()
            self._scene.add_triangles(o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
                                      o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
            self._o3d = o3d
        except ImportError:  # open3d is a declared dependency; this keeps the module usable without it
            self._scene = None

    def __call__(self, points: np.ndarray) -> np.ndarray:
        points = np.asarray(points, dtype=float).reshape(-1, 3)
        if len(points) == 0:
            return np.zeros(0)
        if self._scene is not None:
            t = self._o3d.core.Tensor(points.astype(np.float32))
            return self._scene.compute_signed_distance(t).numpy().astype(float)
        return -trimesh.proximity.signed_distance(self._mesh, points)  # trimesh: positive inside


class ObjectSDF:
    """A signed-distance grid of a closed mesh in its frame O, queried differentiably in torch.

    Values are metres, negative inside. Channel 0 of the grid is the distance, channels 1-3 its unit
    gradient (the outward normal of the nearest surface). Points outside the grid get the distance at the
    nearest grid point plus the distance to the grid box (an upper bound that keeps pulling them in).

    Args:
      mesh: closed, consistently wound triangle mesh (m).
      resolution: grid spacing (m); coarsened if the grid would exceed `MAX_GRID_POINTS` (the spacing
        used is the attribute `resolution`).
      margin: space around the mesh's bounding box covered by the grid (m).
      dtype: torch dtype of the grid and of the query results.
    Raises:
      ValueError: empty, non-finite or non-watertight mesh, or a mesh with no volume.
    """

    #: Largest number of grid points; beyond it the spacing grows (see `resolution`).
    MAX_GRID_POINTS = 4_000_000

    def __init__(self, mesh: trimesh.Trimesh, resolution: float = 0.003, margin: float = 0.04,
                 dtype: torch.dtype = torch.float32):
        mesh = _check_mesh(mesh)
        if not (resolution > 0 and margin >= 0):
            raise ValueError(f"ObjectSDF: resolution must be > 0 and margin >= 0, got {resolution}, {margin}")
        self.exact = _ExactDistance(mesh)
        lo = np.asarray(mesh.bounds[0], dtype=float) - margin
        hi = np.asarray(mesh.bounds[1], dtype=float) + margin
        # Cap the grid (4 channels of float32: 64 MB at the cap) by coarsening it for very large meshes;
        # a hand-sized object (<= 25 cm) at 3 mm needs ~1.5 M points.
        resolution = max(float(resolution), float(np.prod(hi - lo) / self.MAX_GRID_POINTS) ** (1.0 / 3.0))
        n = np.maximum(np.ceil((hi - lo) / resolution).astype(int) + 1, 2)
        hi = lo + (n - 1) * resolution  # exact spacing
        axes = [lo[k] + resolution * np.arange(n[k]) for k in range(3)]
        # Grid indexed [iz, iy, ix], so that grid_sample's (x, y, z) sample coordinates are ours.
        zz, yy, xx = np.meshgrid(axes[2], axes[1], axes[0], indexing="ij")
        pts = np.stack([xx, yy, zz], axis=-1).reshape(-1, 3)
        d = self.exact(pts).reshape(n[2], n[1], n[0])
        gz, gy, gx = np.gradient(d, resolution)
        g = np.stack([gx, gy, gz], axis=0)
        g /= np.maximum(np.linalg.norm(g, axis=0, keepdims=True), 1e-9)
        self.grid = torch.as_tensor(np.concatenate([d[None], g], axis=0)[None], dtype=dtype)  # (1, 4, Z, Y, X)
        self.lo = torch.as_tensor(lo, dtype=dtype)
        self.hi = torch.as_tensor(hi, dtype=dtype)
        self.resolution = float(resolution)
        self.shape = tuple(int(v) for v in n)  # (nx, ny, nz)

    def query(self, points: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (..., ) in m and outward unit normal (..., 3) at points (..., 3) in O."""
        shape = points.shape[:-1]
        p = points.reshape(-1, 3)
        clamped = torch.minimum(torch.maximum(p, self.lo), self.hi)
        u = 2.0 * (clamped - self.lo) / (self.hi - self.lo) - 1.0
        out = F.grid_sample(self.grid, u.view(1, -1, 1, 1, 3), mode="bilinear", padding_mode="border",
                            align_corners=True)  # (1, 4, P, 1, 1)
        out = out.view(4, -1)
        outside = (p - clamped).norm(dim=-1)
        sdf = out[0] + outside
        normal = out[1:].T
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        return sdf.view(shape), normal.reshape(*shape, 3)


# ------------------------------------------------------------------------------------------------------
# The energy
# ------------------------------------------------------------------------------------------------------
def wrench_residual(points: torch.Tensor, normals: torch.Tensor, mask: torch.Tensor,
                    torque_length: float = 0.05, min_share: float = 0.2, iterations: int = 30) -> torch.Tensor:
    """Force-closure proxy: the smallest net wrench that inward normal forces at the contacts can make.

    With contact i pushing with force f_i >= 0 along the inward normal n_i at x_i (frame O, about the
    origin = centre of mass), the net wrench is W f, W's columns w_i = [n_i; (x_i x n_i) / torque_length].
    The residual is

        min over f on the simplex (sum f_i = 1 over the contacts) of || W f_mix ||,
        f_mix = min_share * uniform + (1 - min_share) * f,

    0 when the normal forces can balance (every contact pushing at least `min_share` of an equal share),
    1 when all contacts push the same way. Unlike DFC's || G c || (Liu et al. 2021), which fixes all forces
    to 1, it does not penalise a thumb opposing several fingers (a unit-force thumb against three
    unit-force fingers leaves a net force of 2 in DFC). The inner minimum is solved without gradients by
    exponentiated-gradient steps; by Danskin's theorem the gradient w.r.t. the contacts is that of
    || W f_mix || at the minimiser.

    Args:
      points, normals: (B, P, 3) contact points (m) and inward unit normals.
      mask: (B, P) bool, the contacts that take part (at least one per row).
      torque_length: m; torques are divided by it (5 cm: a lever of that size weighs like a force).
      min_share: share of the total force spread uniformly over the contacts.
    Returns:
      (B,) residual, dimensionless, in [0, ~1].
    """
    m = mask.to(points.dtype)
    W = torch.cat([normals, torch.linalg.cross(points, normals, dim=-1) / torque_length], dim=-1)  # (B, P, 6)
    uniform = m / m.sum(-1, keepdim=True).clamp_min(1.0)
    with torch.no_grad():
        Wd = W.detach()
        H = Wd @ Wd.transpose(1, 2)  # (B, P, P) Gram matrix: ||W f||^2 = f^T H f
        f = uniform.clone()
        # Step 1 / max |H|: the exponent changes by at most ~2 per step.
        eta = 1.0 / H.abs().amax(dim=(1, 2), keepdim=True)[..., 0].clamp_min(1e-6)
        for _ in range(iterations):
            mix = min_share * uniform + (1.0 - min_share) * f
            g = 2.0 * (H @ mix[..., None])[..., 0]
            f = f * torch.exp(-eta * (g - g.amin(-1, keepdim=True)))
            f = f * m
            f = f / f.sum(-1, keepdim=True).clamp_min(1e-12)
        mix = min_share * uniform + (1.0 - min_share) * f
    return (W * mix[..., None]).sum(1).norm(dim=-1)


class GraspEnergy:
    """The synthesis energy of hand states against one object (frame O), batched and differentiable.

    Args:
      kinematics: the hand's `TorchHandKinematics`.
      sdf: the object's `ObjectSDF` (or anything with its `query` and `resolution`, e.g. a `CloudSDF`).
      config: weights and the table clearance.
      object_points: (N, 3) tensor of object surface points in O, or None.
      table_z: table plane height in O (m), or None for no table.
      pad_targets: (6, 3) tensor, for fitting to a contact map (`planning.contact_fit`): where each contact
        pad's frame should be (its region's centroid); adds the terms "map" (sum over the contact pads of
        |p_pad - target|, m, weight `w_map`) and "free" (sum over the other pads of relu(free_clearance -
        gap), m, weight `w_free`). None: neither term (the synthesizer).
    """

    def __init__(self, kinematics: TorchHandKinematics, sdf: ObjectSDF, config: SynthesisConfig,
                 object_points: Optional[torch.Tensor] = None, table_z: Optional[float] = None, *,
                 pad_targets: Optional[torch.Tensor] = None, w_map: float = 0.0, w_free: float = 0.0,
                 free_clearance: float = 0.0):
        self.kin = kinematics
        self.sdf = sdf
        self.cfg = config
        self.object_points = object_points
        self.table_z = table_z
        dtype = kinematics.dtype
        # Overlap threshold r_i + r_j of sphere pairs (i < j) on non-adjacent links, -1 (never) elsewhere.
        # A dense (B, S, S) test without gradients was the fastest active-set search we tried on one CPU
        # thread (a link-level broad phase halves the pairs but its indexing costs more than it saves).
        r = kinematics.sphere_radius
        self._pair_threshold = torch.where(kinematics.self_collision_mask(), r[:, None] + r[None, :],
                                           torch.full((), -1.0, dtype=dtype))
        self._lower = torch.as_tensor(kinematics.spec.lower_limits(), dtype=dtype)
        self._upper = torch.as_tensor(kinematics.spec.upper_limits(), dtype=dtype)
        self._pad_sph, self._pad_valid = kinematics.pad_sphere_table()
        self._cull = math.sqrt(3.0) * sdf.resolution
        self.weights = torch.as_tensor([getattr(config, f"w_{name}") for name in TERM_NAMES], dtype=dtype)
        self.pad_targets = pad_targets
        self.w_map, self.w_free, self.free_clearance = float(w_map), float(w_free), float(free_clearance)

    def __call__(self, state: torch.Tensor, contact_mask: torch.Tensor
                 ) -> Tuple[torch.Tensor, Dict[str, torch.Tensor], torch.Tensor]:
        """Energy of `state` (B, 29) with contact pads `contact_mask` (B, 6) bool.

        Returns:
          energy (B,), the unweighted terms (name -> (B,)), and the hand's lowest height above the
          table plane (B,) in m (+inf without a table).
        """
        kin = self.kin
        poses = kin.link_poses(state)
        pad_p, pad_n = kin.pad_poses(state, poses=poses)
        centres, radii, _ = kin.collision_spheres(state, poses=poses)
        B, S = centres.shape[0], centres.shape[1]
        d_sph, n_sph = self.sdf.query(centres)  # (B, S), (B, S, 3)
        m = contact_mask.to(state.dtype)
        # A pad's distance is the gap between its link's collision geometry and the object (what the
        # tactile sensor and the contact engine see), i.e. the smallest sdf(centre) - r over the link's
        # spheres; measuring at the pad frame's origin instead would keep a fingertip that meets the
        # surface tip-first a few millimetres off, since penetration forbids closing that gap.
        gap = (d_sph - radii).index_select(1, self._pad_sph.reshape(-1)).view(B, NUM_PADS, -1)
        gap = torch.where(self._pad_valid, gap, torch.full((), math.inf, dtype=gap.dtype))
        d_pad, k = gap.min(dim=-1)  # (B, 6)
        closest = self._pad_sph[torch.arange(NUM_PADS)[None], k]  # (B, 6) sphere index
        c_pad = centres.gather(1, closest[..., None].expand(-1, -1, 3))
        n_obj = n_sph.gather(1, closest[..., None].expand(-1, -1, 3))
        sdf_c = d_sph.gather(1, closest)

        terms = {}
        terms["distance"] = (d_pad.abs() * m).sum(-1)
        x = c_pad - sdf_c[..., None] * n_obj  # contact points: surface points nearest the pads' spheres
        terms["force_closure"] = wrench_residual(x, -n_obj, contact_mask, self.cfg.fc_torque_length,
                                                 self.cfg.fc_min_share)
        terms["normal_alignment"] = (0.5 * (1.0 + (pad_n * n_obj).sum(-1)) * m).sum(-1)
        terms["penetration"] = torch.relu(radii - d_sph).sum(-1)
        flat = centres.reshape(B * S, 3)
        zeros = torch.zeros(B, dtype=state.dtype, device=state.device)
        # The two pairwise terms are sparse: an active set (pairs that overlap) is found without gradients,
        # then only those pairs enter the graph. Dense (B, N, S) tensors with gradients cost ~3x the rest
        # of the energy on one CPU thread; the active set loses nothing, the relu is zero off it.
        if self.object_points is not None and len(self.object_points) > 0:
            with torch.no_grad():
                # Only spheres near the surface can hold surface points: sdf(centre) < r, plus the most
                # trilinear interpolation of a 1-Lipschitz distance can overestimate it (the cell diagonal,
                # sqrt(3) x 3 mm), so walls thinner than the grid are not missed. At the end of a run that
                # is a handful of spheres per candidate.
                b, sph = torch.nonzero(d_sph.detach() < radii + self._cull, as_tuple=True)
                near = flat.detach().index_select(0, b * S + sph)
                n, k = torch.nonzero(torch.cdist(self.object_points, near) < radii.index_select(0, sph),
                                     as_tuple=True)
                b, sph = b.index_select(0, k), sph.index_select(0, k)
            gap = (self.object_points.index_select(0, n) - flat.index_select(0, b * S + sph)).norm(dim=-1)
            # Depth of object points inside hand spheres (summed over the (point, sphere) pairs).
            terms["object_points"] = zeros.index_add(0, b, torch.relu(radii.index_select(0, sph) - gap))
        else:
            terms["object_points"] = zeros
        with torch.no_grad():
            c = centres.detach()
            b, i, j = torch.nonzero(torch.cdist(c, c) < self._pair_threshold, as_tuple=True)
        gap = (flat.index_select(0, b * S + i) - flat.index_select(0, b * S + j)).norm(dim=-1)
        terms["self_penetration"] = zeros.index_add(0, b, torch.relu(radii.index_select(0, i)
                                                                     + radii.index_select(0, j) - gap))
        j = state[:, 7:]
        terms["joint_limits"] = (torch.relu(j - self._upper) + torch.relu(self._lower - j)).sum(-1)
        if self.table_z is not None:
            sup, sup_r = kin.support_points(state, poses=poses)
            height = (sup[..., 2] - sup_r).amin(-1) - self.table_z
            terms["table"] = torch.relu(self.cfg.table_clearance - (sup[..., 2] - sup_r) + self.table_z).sum(-1)
        else:
            height = torch.full((B,), math.inf, dtype=state.dtype)
            terms["table"] = torch.zeros(B, dtype=state.dtype)
        stacked = torch.stack([terms[name] for name in TERM_NAMES], dim=-1)
        energy = stacked @ self.weights
        if self.pad_targets is not None:
            terms["map"] = ((pad_p - self.pad_targets).norm(dim=-1) * m).sum(-1)
            terms["free"] = (torch.relu(self.free_clearance - d_pad) * (1.0 - m)).sum(-1)
            energy = energy + self.w_map * terms["map"] + self.w_free * terms["free"]
        return energy, terms, height


# ------------------------------------------------------------------------------------------------------
# The optimiser
# ------------------------------------------------------------------------------------------------------
def anneal(state: torch.Tensor, energy_fn, cfg, spec: HandSpec, gen: torch.Generator, *,
           keep_above_table: bool = False) -> Tuple[torch.Tensor, np.ndarray]:
    """Annealed, noisy, RMSProp-scaled gradient descent with a Metropolis accept per candidate.

    Args:
      state: (B, 29) initial hand states.
      energy_fn: state (B, 29) -> (energy (B,), terms, lowest height above the table (B,)), differentiable.
      cfg: the step schedule: num_steps, step_size, step_size_final, rotation_step_scale, joint_step_scale,
        rmsprop_decay, noise_scale, temperature, temperature_final (`SynthesisConfig`'s fields).
      spec: the hand, whose joint limits clamp every proposal.
      gen: the generator of the noise and the Metropolis draws.
      keep_above_table: never accept a state whose hand dips below the table plane (height < 0).
    Returns:
      (final states (B, 29), mean energy per step (num_steps,)).
    """
    dtype = state.dtype
    num = state.shape[0]
    lower = torch.as_tensor(spec.lower_limits(), dtype=dtype)
    upper = torch.as_tensor(spec.upper_limits(), dtype=dtype)
    scale = torch.cat([torch.ones(3), torch.full((4,), cfg.rotation_step_scale),
                       torch.full((NUM_JOINTS,), cfg.joint_step_scale)]).to(dtype)

    def evaluate(s: torch.Tensor):
        s = s.detach().requires_grad_(True)
        e, _, height = energy_fn(s)
        (grad,) = torch.autograd.grad(e.sum(), s)
        return e.detach(), grad, height.detach()

    energy, grad, _ = evaluate(state)
    ms = grad * grad
    steps = int(cfg.num_steps)
    history = np.zeros(steps)
    decay = (cfg.step_size_final / cfg.step_size) ** (1.0 / max(steps - 1, 1))
    cool = (cfg.temperature_final / cfg.temperature) ** (1.0 / max(steps - 1, 1))
    for t in range(steps):
        step = cfg.step_size * decay**t
        temperature = cfg.temperature * cool**t
        ms = cfg.rmsprop_decay * ms + (1.0 - cfg.rmsprop_decay) * grad * grad
        # RMSProp direction, clipped so a sudden gradient spike cannot throw a candidate away.
        direction = (grad / (ms.sqrt() + 1e-8)).clamp(-3.0, 3.0)
        noise = torch.randn(state.shape, generator=gen, dtype=dtype)
        proposal = state - step * scale * (direction + cfg.noise_scale * noise)
        proposal = torch.cat([proposal[:, :3],
                              proposal[:, 3:7] / proposal[:, 3:7].norm(dim=1, keepdim=True).clamp_min(1e-9),
                              torch.minimum(torch.maximum(proposal[:, 7:], lower), upper)], dim=1)
        e_new, g_new, h_new = evaluate(proposal)
        u = torch.rand(num, generator=gen, dtype=dtype)
        accept = (e_new <= energy) | (u < torch.exp((energy - e_new) / temperature))
        if keep_above_table:
            accept &= h_new >= 0.0  # hard filter: never accept a hand below the table plane
        accept &= torch.isfinite(e_new)
        a = accept[:, None]
        state = torch.where(a, proposal, state)
        grad = torch.where(a, g_new, grad)
        energy = torch.where(accept, e_new, energy)
        history[t] = float(energy.mean())
    return state, history


# ------------------------------------------------------------------------------------------------------
# The synthesizer
# ------------------------------------------------------------------------------------------------------
def _quat_wxyz_from_matrix(R: np.ndarray) -> np.ndarray:
    q = Rotation.from_matrix(R).as_quat()  # x y z w
    q = np.concatenate([q[..., 3:], q[..., :3]], axis=-1)
    return np.where(q[..., :1] < 0, -q, q)


class GraspSynthesizer:
    """Optimises batches of grasp candidates on an object mesh.

    Args:
      spec: the hand (default: the project's ShadowHand).
      config: `SynthesisConfig` (default values if None); validated here.
    """

    def __init__(self, spec: Optional[HandSpec] = None, config: Optional[SynthesisConfig] = None):
        self.spec = spec or shadow_hand_spec()
        self.config = config if config is not None else SynthesisConfig()
        self.config.validate()
        self.dtype = torch.float32
        self.kin = TorchHandKinematics(self.spec, dtype=self.dtype)
        names = self.spec.joint_names()
        self._preshape = np.zeros(NUM_JOINTS)
        for name, value in PRESHAPE.items():
            if name in names:
                self._preshape[names.index(name)] = value
        self._lower = self.spec.lower_limits()
        self._upper = self.spec.upper_limits()
        # The pre-shape's grasp centre and thumb-to-fingers axis in the palm frame P: midpoint and unit
        # direction from the thumb pad to the mean of the index and middle pads.
        with torch.no_grad():
            kin64 = TorchHandKinematics(self.spec, dtype=torch.float64)
            pre = torch.as_tensor(np.concatenate([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], self._preshape]))[None]
            pads = kin64.pad_poses(pre)[0][0].numpy()
        fingers, thumb = pads[:2].mean(axis=0), pads[_THUMB_PAD]
        self._grasp_centre = 0.5 * (fingers + thumb)
        self._grasp_axis = (fingers - thumb) / np.linalg.norm(fingers - thumb)
        # Finger flexion (J3, J2, J1 of ff, mf, rf, lf) scaled for power-grasp starts; the thumb keeps its
        # opposition pre-shape.
        flexion = np.array([n[:2] in ("FF", "MF", "RF", "LF") and n[2:] in ("J3", "J2", "J1") for n in names])
        self._power_scale = np.where(flexion, self.config.init_palm_flexion, 1.0)
        # Palm surface: the palm pad lies on it, its offset along -y_P is the palm's half thickness.
        self._palm_half_thickness = -float(self.spec.pad(NUM_PADS).xyz[1])

    # ---- set-up -----------------------------------------------------------------------------------------
    def _contact_masks(self, num: int, gen: torch.Generator) -> torch.Tensor:
        cfg = self.config
        fingers = torch.rand(num, 4, generator=gen) < cfg.finger_probability
        forced = torch.randint(0, 4, (num,), generator=gen)
        none = ~fingers.any(dim=1)
        fingers[none, forced[none]] = True
        palm = torch.rand(num, generator=gen) < cfg.palm_probability
        return torch.cat([fingers, torch.ones(num, 1, dtype=torch.bool), palm[:, None]], dim=1)

    def _initial_states(self, mesh: trimesh.Trimesh, num: int, gen: torch.Generator,
                        table_z: Optional[float], palm: np.ndarray) -> np.ndarray:
        """Open pre-shaped hands facing the object from random directions (frame O).

        For a direction d (uniform on the sphere, redrawn while the approach point is below the table):
        the palm normal -y_P points along -d, the palm's surface lies `gap` outside the object's convex
        hull along d, the pre-shape's grasp centre (between thumb and index/middle pads) lies over the
        object's centre up to a lateral offset, and the roll about d is the narrowest of
        `init_roll_tries` random rolls, measured along the thumb-finger axis.
        """
        cfg = self.config
        hull = np.asarray(mesh.convex_hull.vertices, dtype=float)
        centre = 0.5 * (hull.min(axis=0) + hull.max(axis=0))  # bounding-box centre in O

        def rand(*shape):
            return torch.rand(*shape, generator=gen, dtype=torch.float64).numpy()

        def randn(*shape):
            return torch.randn(*shape, generator=gen, dtype=torch.float64).numpy()

        def support(d):  # h(d) = max_v (v - centre) . d, the hull's extent along unit vectors d (..., 3)
            return ((hull - centre) @ d.reshape(-1, 3).T).max(axis=0).reshape(d.shape[:-1])

        dirs = np.zeros((num, 3))
        filled = np.zeros(num, dtype=bool)
        for _ in range(64):  # rejection sampling of approach directions from above the table
            d = randn(num, 3)
            d /= np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
            if table_z is None:
                ok = np.ones(num, dtype=bool)
            else:
                ok = (centre + d * support(d)[:, None])[:, 2] >= table_z + cfg.init_min_height
            take = ok & ~filled
            dirs[take] = d[take]
            filled |= take
            if filled.all():
                break
        dirs[~filled] = [0.0, 0.0, 1.0]  # a very flat object on the table: approach from straight above
        gap = cfg.init_distance_min + (cfg.init_distance_max - cfg.init_distance_min) * rand(num)
        # Palm contacts are power grasps: start with the palm almost on the object and the fingers open,
        # so they wrap around it as they close (curled fingers would land on the face under the palm).
        gap = np.where(palm, cfg.init_palm_gap * rand(num), gap)

        # Rolls: z_P random about d; keep the roll whose thumb-finger axis sees the narrowest object.
        tries = int(cfg.init_roll_tries)
        u = randn(num, tries, 3)
        z = u - (u * dirs[:, None]).sum(-1, keepdims=True) * dirs[:, None]
        z /= np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-12)
        x = np.cross(dirs[:, None], z)
        R_try = np.stack([x, np.broadcast_to(dirs[:, None], x.shape), z], axis=-1)  # (num, tries, 3, 3)
        axis = R_try @ self._grasp_axis
        width = support(axis) + support(-axis)
        R = R_try[np.arange(num), np.argmin(width, axis=1)]
        jitter = cfg.init_rotation_jitter * randn(num, 3)
        R = Rotation.from_rotvec(jitter).as_matrix() @ R
        # Palm plane (y_P = 0) at h(d) + gap + palm half-thickness from the centre along d; the grasp
        # centre's palm-plane coordinates (x_P, z_P) over the object's centre, plus a lateral offset.
        depth = support(dirs) + gap + self._palm_half_thickness
        lateral = cfg.init_lateral_std * randn(num, 2)
        g = self._grasp_centre
        offset_P = np.stack([g[0] + lateral[:, 0], np.zeros(num), g[2] + lateral[:, 1]], axis=1)
        p = centre + dirs * depth[:, None] - np.einsum("bij,bj->bi", R, offset_P)
        pre = np.where(palm[:, None], self._preshape * self._power_scale, self._preshape)
        j = np.clip(pre + cfg.init_joint_std * randn(num, NUM_JOINTS), self._lower, self._upper)
        states = np.concatenate([p, _quat_wxyz_from_matrix(R), j], axis=1)
        if table_z is not None:
            # Lift any start whose hand dips below the table plane (fingers pointing down near the table):
            # the optimisation then never has to cross the table, and the Metropolis filter keeps it above.
            with torch.no_grad():
                sup, sup_r = self.kin.support_points(torch.as_tensor(states, dtype=self.dtype))
                lowest = (sup[..., 2] - sup_r).amin(-1).double().numpy()
            states[:, 2] += np.maximum(0.0, table_z + 2.0 * cfg.table_clearance - lowest)
        return states

    # ---- the optimisation ---------------------------------------------------------------------------------
    def synthesize(self, mesh: trimesh.Trimesh, num: int, seed: int,
                   table_z: Optional[float] = None) -> SynthesisResult:
        """Optimises `num` grasp candidates on `mesh`.

        Args:
          mesh: closed triangle mesh in the object frame O (m): origin at the centre of mass, z up.
          num: number of candidates (> 0).
          seed: seeds every random draw (torch.Generator); same seed, same result.
          table_z: height of the table plane in O (m), e.g. `ObjectModel.bottom_z`; the hand keeps
            `config.table_clearance` above it. None: no table.
        Returns:
          A `SynthesisResult` with states in O.
        Raises:
          ValueError: num <= 0, an empty / non-watertight mesh, or a table plane above the object.
        """
        t_start = time.perf_counter()
        if int(num) != num or num <= 0:
            raise ValueError(f"GraspSynthesizer.synthesize: num must be a positive integer, got {num}")
        num = int(num)
        mesh = _check_mesh(mesh)
        if table_z is not None:
            table_z = float(table_z)
            if not math.isfinite(table_z):
                raise ValueError(f"GraspSynthesizer.synthesize: table_z must be finite, got {table_z}")
            if table_z >= float(mesh.bounds[1, 2]):
                raise ValueError(f"GraspSynthesizer.synthesize: the table plane z = {table_z:.3f} m is above the "
                                 f"object (top at z = {mesh.bounds[1, 2]:.3f} m in frame O)")
        cfg = self.config
        gen = torch.Generator().manual_seed(int(seed))
        sdf = ObjectSDF(mesh, cfg.sdf_resolution, cfg.sdf_margin, dtype=self.dtype)
        obj_pts = None
        if cfg.num_object_points > 0:
            obj_seed = int(torch.randint(0, 2**31 - 1, (1,), generator=gen))
            pts, _ = trimesh.sample.sample_surface(mesh, int(cfg.num_object_points), seed=obj_seed)
            obj_pts = torch.as_tensor(pts, dtype=self.dtype)
        energy_fn = GraspEnergy(self.kin, sdf, cfg, obj_pts, table_z)
        mask = self._contact_masks(num, gen)
        state = torch.as_tensor(self._initial_states(mesh, num, gen, table_z, mask[:, _PALM_PAD].numpy()),
                                dtype=self.dtype)

        state, history = anneal(state, lambda s: energy_fn(s, mask), cfg, self.kin.spec, gen,
                                keep_above_table=table_z is not None)
        return self._result(state, mask, energy_fn, sdf, obj_pts, table_z, history, int(seed), t_start)

    def _result(self, state, mask, energy_fn, sdf, obj_pts, table_z, history, seed, t_start) -> SynthesisResult:
        cfg = self.config
        s = state.detach().double().numpy()
        q = s[:, 3:7] / np.linalg.norm(s[:, 3:7], axis=1, keepdims=True)
        q = np.where(q[:, :1] < 0, -q, q)
        states = np.concatenate([s[:, :3], q, np.clip(s[:, 7:], self._lower, self._upper)], axis=1)
        st = torch.as_tensor(states, dtype=self.dtype)
        with torch.no_grad():
            energy, terms, height = energy_fn(st, mask)
            centres, radii, _ = self.kin.collision_spheres(st)
        num = len(states)
        # Exact distances for the reported figures.
        c = centres.double().numpy()
        r = radii.double().numpy()
        gap = sdf.exact(c.reshape(-1, 3)).reshape(num, -1) - r[None]  # (num, S)
        pad_sph, pad_valid = (t.numpy() for t in self.kin.pad_sphere_table())
        d_pad = np.where(pad_valid[None], gap[:, pad_sph], np.inf).min(axis=-1)  # (num, 6)
        m = mask.numpy()
        contact_distance = (np.abs(d_pad) * m).sum(1) / m.sum(1)
        depth = np.maximum(-gap, 0.0).max(1)
        if obj_pts is not None and len(obj_pts) > 0:
            o = obj_pts.double().numpy()
            for i in range(num):  # one (N, S) distance table at a time keeps memory at N x S
                dist = np.linalg.norm(o[:, None, :] - c[i][None, :, :], axis=-1)
                depth[i] = max(depth[i], float(np.maximum(r[None] - dist, 0.0).max()))
        clearance = height.double().numpy()
        valid = ((contact_distance <= cfg.valid_contact_distance) & (depth <= cfg.valid_penetration)
                 & (clearance >= 0.0))
        return SynthesisResult(
            states=states,
            energy=energy.double().numpy(),
            terms={k: v.double().numpy() for k, v in terms.items()},
            penetration=depth,
            contact_distance=contact_distance,
            pad_distance=d_pad,
            contact_pads=m.astype(bool),
            energy_history=history,
            table_clearance=clearance,
            valid=valid,
            seed=seed,
            wall_time=time.perf_counter() - t_start,
        )


# ------------------------------------------------------------------------------------------------------
# Diversity
# ------------------------------------------------------------------------------------------------------
def joint_angle_entropy(joints: np.ndarray, spec: Optional[HandSpec] = None, bins: int = 100) -> float:
    """Mean per-joint Shannon entropy of a set of grasps' joint angles, in nats (natural log).

    For each of the 22 joints the values are histogrammed into `bins` equal bins over the joint's range
    [lower, upper] (values outside are counted in the edge bins) and H = -sum p log p over the non-empty
    bins; the result is the mean over the joints. Uniform over the bins gives log(bins) (log 100 = 4.61),
    a constant joint gives 0. It is the per-joint histogram entropy that grasp-synthesis work (DexGraspNet
    and its successors) reports as a diversity measure.

    Args:
      joints: (N, 22) joint angles (rad), N >= 1, or (N, 29) hand states (the joints are the last 22).
      spec: the hand, for the joint ranges (default: the project's ShadowHand).
    """
    spec = spec or shadow_hand_spec()
    a = np.asarray(joints, dtype=float)
    if a.ndim != 2 or a.shape[1] not in (NUM_JOINTS, STATE_DIM) or a.shape[0] < 1:
        raise ValueError(f"joint_angle_entropy: need an (N, {NUM_JOINTS}) array of joint angles "
                         f"(or (N, {STATE_DIM}) states) with N >= 1, got shape {a.shape}")
    a = a[:, -NUM_JOINTS:]
    if not np.all(np.isfinite(a)):
        raise ValueError("joint_angle_entropy: joint angles must be finite")
    lower, upper = spec.lower_limits(), spec.upper_limits()
    total = 0.0
    for k in range(NUM_JOINTS):
        frac = (a[:, k] - lower[k]) / (upper[k] - lower[k])
        idx = np.clip(np.floor(frac * bins).astype(int), 0, bins - 1)
        p = np.bincount(idx, minlength=bins) / len(idx)
        p = p[p > 0]
        total += float(-(p * np.log(p)).sum())
    return total / NUM_JOINTS
