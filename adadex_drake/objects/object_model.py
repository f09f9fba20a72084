"""`ObjectModel`: one graspable rigid object (geometry, mass properties, colour, friction).

Frames and units
----------------
Everything is SI (metres, kilograms, seconds). The object frame O has its ORIGIN AT THE CENTRE OF MASS
and its z axis up, with the object in its canonical resting pose: placed with O at
``z = table_top - model.bottom_z`` and identity orientation, the object rests on a horizontal table
(its lowest point, usually a flat base, touches the table top). The mesh, the inertia and every file
written by `ObjectModel.write_drake_model` are expressed in O.

Objects come from `adadex_drake.objects.procedural` (seeded categories), from
`adadex_drake.objects.mesh_import` (a user's mesh file) or, by name, from
`adadex_drake.objects.registry` (the seen / unseen splits).
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from adadex_drake.objects.drake_export import CollisionMode, write_drake_model
from adadex_drake.objects.mesh_repair import MeshRepair
from adadex_drake.objects.resting_face import RestingTurn

TRAIN_EXTRA_SPLIT = "train_extra"
"""Split of the registry's training-only objects (`registry.list_training_extras`; not an evaluation split)."""

SPLIT_NAMES: tuple[str, ...] = ("seen", "unseen_objects", "unseen_categories", TRAIN_EXTRA_SPLIT, "user")
"""Valid values of `ObjectModel.split`: the three evaluation splits of the paper, the training-only extras,
or a user's object."""


DEFAULT_FRICTION = 0.7
"""Coulomb friction coefficient (static = dynamic) used unless a category overrides it.

Household materials against the rubber-like skin of a robot hand measure roughly 0.5-1.0; 0.7 is in
the middle and matches the 0.6-0.8 range grasping benchmarks use (e.g. DexGraspBench uses 0.6).
Drake combines the two geometries' coefficients as 2 mu_a mu_b / (mu_a + mu_b).
"""

DEFAULT_MAX_COLLISION_FACES = 800
"""Default bound on the triangle count of a "mesh" collision shape. A rigid hydroelastic mesh costs
time in proportion to its faces (a 2.7k-face object ran ~6x slower than a primitive in the project's
prototype), and 800 faces keeps a 10 cm object's geometric error at about a millimetre."""

_NAME_PATTERN = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]*$")

# The COM of a re-centred mesh is at the origin to round-off; 1 micrometre is far below anything physical.
_COM_TOLERANCE_M = 1e-6


@dataclass(frozen=True, eq=False)
class ObjectModel:
    """A rigid object ready to be simulated, sampled into point clouds, or written out for Drake.

    Attributes:
        name: Unique, file-name-safe identifier (letters, digits, ``_ . -``), e.g. ``"box_00"``. Also the
            SDFormat model name.
        category: Shape category, e.g. ``"mug"``; ``"user"`` for imported meshes.
        split: One of `SPLIT_NAMES`.
        mesh: Closed (watertight), consistently wound triangle mesh in the object frame O (metres),
            origin at the centre of mass, z up in the canonical resting pose. Treat it as read-only: the
            mass properties were computed from it and the export cache is keyed by its content.
        mass: Mass (kg), > 0.
        inertia: 3x3 rotational inertia (kg m^2) about the centre of mass, expressed in O. Symmetric
            positive definite; off-diagonal entries are the tensor's entries (``I_xy = -sum m x y``), the
            convention both trimesh and SDFormat ``<ixy>`` use.
        rgb: Display colour, three floats in [0, 1].
        friction: Coulomb friction coefficient, used as both static and dynamic (see `DEFAULT_FRICTION`).
        seed: Seed the object was generated from (0 for imported meshes).
        max_collision_faces: Default face bound for `write_drake_model`'s decimated collision mesh.
        repair: For imported meshes, what the importer repaired and how far it moved the surface
            (`mesh_repair.MeshRepair`); None for the procedural objects.
        resting: For imported meshes, how the importer turned the file's orientation onto the hull face
            the object rests on (`resting_face.RestingTurn`); None for the procedural objects and for
            meshes imported with their axes kept.

    Equality is identity (``eq=False``): the fields hold arrays, so value comparison is not meaningful.
    """

    name: str
    category: str
    split: str
    mesh: trimesh.Trimesh
    mass: float
    inertia: np.ndarray
    rgb: tuple[float, float, float]
    friction: float = DEFAULT_FRICTION
    seed: int = 0
    max_collision_faces: int = DEFAULT_MAX_COLLISION_FACES
    repair: MeshRepair | None = None
    resting: RestingTurn | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME_PATTERN.match(self.name):
            raise ValueError(
                f"ObjectModel name {self.name!r} is not file-name safe: use letters, digits, '_', '.' or '-',"
                " not starting with '.' or '-'"
            )
        if self.split not in SPLIT_NAMES:
            raise ValueError(f"ObjectModel {self.name}: split {self.split!r} is not one of {SPLIT_NAMES}")
        if not isinstance(self.mesh, trimesh.Trimesh):
            raise TypeError(f"ObjectModel {self.name}: mesh must be a trimesh.Trimesh, got {type(self.mesh)}")
        if len(self.mesh.faces) == 0 or not self.mesh.is_watertight or not self.mesh.is_winding_consistent:
            raise ValueError(
                f"ObjectModel {self.name}: mesh must be closed (watertight) and consistently wound"
            )
        if not self.mesh.volume > 0:
            raise ValueError(
                f"ObjectModel {self.name}: mesh volume {self.mesh.volume:.3g} m^3 is not positive"
            )
        com = np.asarray(self.mesh.center_mass)
        if np.linalg.norm(com) > _COM_TOLERANCE_M:
            raise ValueError(
                f"ObjectModel {self.name}: mesh centre of mass {com} m is not at the origin of O;"
                " build it with ObjectModel.from_mesh, which re-centres it"
            )
        mass = float(self.mass)
        if not (np.isfinite(mass) and mass > 0):
            raise ValueError(f"ObjectModel {self.name}: mass {self.mass!r} kg must be positive and finite")
        object.__setattr__(self, "mass", mass)
        object.__setattr__(self, "inertia", _checked_inertia(self.inertia, self.name))
        rgb = tuple(float(c) for c in self.rgb)
        if len(rgb) != 3 or not all(0.0 <= c <= 1.0 for c in rgb):
            raise ValueError(f"ObjectModel {self.name}: rgb {self.rgb!r} must be three floats in [0, 1]")
        object.__setattr__(self, "rgb", rgb)
        friction = float(self.friction)
        if not (np.isfinite(friction) and friction > 0):
            raise ValueError(f"ObjectModel {self.name}: friction {self.friction!r} must be positive")
        object.__setattr__(self, "friction", friction)
        object.__setattr__(self, "seed", int(self.seed))
        if int(self.max_collision_faces) < 4:
            raise ValueError(f"ObjectModel {self.name}: max_collision_faces must be >= 4 (a tetrahedron)")
        object.__setattr__(self, "max_collision_faces", int(self.max_collision_faces))

    # ----------------------------------------------------------------------------------------------
    # Construction helpers
    # ----------------------------------------------------------------------------------------------
    @classmethod
    def from_mesh(
        cls,
        mesh: trimesh.Trimesh,
        *,
        name: str,
        category: str,
        split: str,
        density: float,
        rgb: tuple[float, float, float],
        friction: float = DEFAULT_FRICTION,
        seed: int = 0,
        max_collision_faces: int = DEFAULT_MAX_COLLISION_FACES,
    ) -> ObjectModel:
        """Builds a model of uniform ``density`` (kg/m^3) from a closed mesh in any frame with z up.

        The mesh is copied and translated so its centre of mass is the origin (orientation unchanged);
        mass = density * volume, inertia from trimesh's volume integrals scaled by the density.
        """
        if not (np.isfinite(density) and density > 0):
            raise ValueError(f"{name}: density {density!r} kg/m^3 must be positive and finite")
        centred = mesh.copy()
        centred.apply_translation(-np.asarray(centred.center_mass))
        # trimesh integrates with its own `density` attribute (1 unless set): rescale to ours.
        inertia = np.asarray(centred.moment_inertia, dtype=float) * (density / float(centred.density))
        return cls(
            name=name,
            category=category,
            split=split,
            mesh=centred,
            mass=density * float(centred.volume),
            inertia=inertia,
            rgb=rgb,
            friction=friction,
            seed=seed,
            max_collision_faces=max_collision_faces,
        )

    def scaled(self, factor: float) -> ObjectModel:
        """A copy scaled uniformly by ``factor`` about the COM at the same density.

        Mass scales by ``factor**3`` and inertia by ``factor**5``.
        """
        factor = float(factor)
        if not (np.isfinite(factor) and factor > 0):
            raise ValueError(f"{self.name}: scale factor {factor!r} must be positive and finite")
        if factor == 1.0:
            return self
        mesh = self.mesh.copy()
        mesh.apply_scale(factor)
        # What the importer did (repair, resting turn) stays true of the scaled copy.
        resting = None if self.resting is None else self.resting.scaled(factor)
        return dataclasses.replace(self, mesh=mesh, mass=self.mass * factor**3, inertia=self.inertia * factor**5,
                                   resting=resting)

    # ----------------------------------------------------------------------------------------------
    # Derived quantities
    # ----------------------------------------------------------------------------------------------
    @property
    def extents(self) -> np.ndarray:
        """Size (m) of the axis-aligned bounding box in O: ``[dx, dy, dz]``."""
        return np.asarray(self.mesh.extents, dtype=float)

    @property
    def bottom_z(self) -> float:
        """Lowest z (m) of the mesh in O; negative. Rest the object on a table with O at
        ``z = table_top - bottom_z``."""
        return float(self.mesh.bounds[0, 2])

    @property
    def max_dimension(self) -> float:
        """Largest axis-aligned extent (m)."""
        return float(np.max(self.extents))

    @property
    def volume(self) -> float:
        """Enclosed volume (m^3)."""
        return float(self.mesh.volume)

    @property
    def density(self) -> float:
        """Uniform density (kg/m^3) implied by the mass and the volume."""
        return self.mass / self.volume

    # ----------------------------------------------------------------------------------------------
    # Drake export
    # ----------------------------------------------------------------------------------------------
    def write_drake_model(
        self,
        directory: str | Path,
        *,
        collision: CollisionMode = "mesh",
        max_collision_faces: int | None = None,
        hydroelastic: bool | str = "rigid",
    ) -> Path:
        """Writes OBJ meshes and an SDFormat 1.9 model of this object; returns the ``.sdf`` path.

        The files go to ``directory/<name>-<collision>-<hash>/``, where the hash covers everything the
        output depends on, so an existing folder is reused as is (writing is deterministic and atomic).
        Load the result with ``Parser(plant).AddModels(path)``; the model is named `name` and holds one
        body, `body_name` (name), whose frame is O.

        Args:
            directory: Cache folder (created if missing), e.g. ``registry.cache_dir() / "objects"``.
            collision: ``"mesh"``: the mesh decimated to at most ``max_collision_faces`` triangles.
                Exact under hydroelastic contact, but under POINT contact Drake replaces a non-convex
                mesh by its convex hull. ``"convex_hull"``: one convex shape (right for convex objects).
                ``"convex_decomposition"``: convex pieces from CoACD; use it for point contact on
                non-convex objects (mug, bowl, torus, L-block, tools). Needs the ``coacd`` package.
            max_collision_faces: Triangle bound of the "mesh" collision shape and of the convex hull;
                None uses `ObjectModel.max_collision_faces`.
            hydroelastic: ``"rigid"`` (or True): ``<drake:rigid_hydroelastic/>``, hydroelastic contact
                with compliant geometry only (the hand's pads). ``"compliant"``: compliant convex pieces
                (`drake_export.CompliantObjectProperties`), hydroelastic contact with the rigid table
                too, so the object rests on a patch instead of one point; needs a convex ``collision``.
                ``"none"`` (or False): point contact only.

        Raises:
            ValueError: unknown ``collision`` or ``hydroelastic`` mode, compliant with "mesh", or a bad
                face bound.
            adadex_drake.objects.drake_export.MissingDependencyError: ``"convex_decomposition"``
                without ``coacd`` installed.
        """
        if max_collision_faces is None:
            max_collision_faces = self.max_collision_faces
        return write_drake_model(
            self,
            directory,
            collision=collision,
            max_collision_faces=max_collision_faces,
            hydroelastic=hydroelastic,
        )


def _checked_inertia(inertia: np.ndarray, name: str) -> np.ndarray:
    """Validates a rotational inertia (kg m^2) and returns a read-only float copy."""
    matrix = np.array(inertia, dtype=float)
    if matrix.shape != (3, 3) or not np.all(np.isfinite(matrix)):
        raise ValueError(f"ObjectModel {name}: inertia must be a finite 3x3 matrix, got shape {matrix.shape}")
    scale = float(np.max(np.abs(matrix)))
    if scale <= 0 or not np.allclose(matrix, matrix.T, rtol=0.0, atol=1e-9 * scale):
        raise ValueError(f"ObjectModel {name}: inertia must be symmetric and non-zero, got\n{matrix}")
    matrix = 0.5 * (matrix + matrix.T)
    moments = np.linalg.eigvalsh(matrix)
    # Principal moments of a real body are positive and obey the triangle inequality (equality only for
    # a body with no thickness); the tolerance absorbs round-off on very thin parts.
    tol = 1e-9 * scale
    if moments[0] <= 0 or moments[0] + moments[1] < moments[2] - tol:
        raise ValueError(
            f"ObjectModel {name}: inertia principal moments {moments} kg m^2 are not physical"
            " (must be positive and satisfy the triangle inequality)"
        )
    matrix.setflags(write=False)
    return matrix
