"""Imports a user's mesh file (.obj, .stl, .ply) as an `ObjectModel`, repairing what can be repaired.

The file's +z is taken as "up" and its units as metres times ``scale``; the mesh is then set down on
the table as the file has it and turned onto the hull face it comes to rest on (`resting_face`: a
slab on its edge or a scan on a corner falls over before the hand arrives, so the cameras would see a
pose that does not last; a file that stands as given is only levelled onto its bottom face, usually by
0 deg), and re-centred so the object frame O's origin is its centre of mass. ``rest=False`` keeps the
file's axes. A file holding several meshes (a scene) is concatenated into one body.

Repairs (`mesh_repair.repair_mesh`, what scans arrive with): weld duplicate vertices, drop degenerate
and duplicate faces, make the winding consistent and outward, fill small holes, and close the rest and
remove non-manifold parts with MeshFix, as long as the scanned surface stays within max(1 mm, 1% of the
object's size) and the patches cover at most 5% of it; `ObjectModel.repair` says what was done. Rejected
with a `MeshImportError` naming the file and the problem: no faces (a point cloud), non-finite vertices,
a flat sheet, a size outside `SIZE_RANGE_M` (wrong units), or a mesh that cannot be closed faithfully.
"""

from __future__ import annotations

import dataclasses
import re
from pathlib import Path

import numpy as np
import trimesh

from adadex_drake.errors import AdadexError
from adadex_drake.objects.mesh_repair import MeshRepairError, repair_mesh
from adadex_drake.objects.object_model import DEFAULT_FRICTION, DEFAULT_MAX_COLLISION_FACES, ObjectModel
from adadex_drake.objects.resting_face import resting_turn

SUPPORTED_EXTENSIONS: tuple[str, ...] = (".obj", ".stl", ".ply")

SIZE_RANGE_M: tuple[float, float] = (0.01, 0.5)
"""Accepted largest extent (m) after scaling: below 1 cm the hand cannot grasp it and above 50 cm it
does not fit the scene; both usually mean the file is in other units (millimetres, centimetres)."""

USER_RGB = (0.62, 0.62, 0.66)
"""Display colour of imported objects (neutral grey)."""

# Relative flatness: a mesh whose thinnest principal extent is below this fraction of its largest is a
# sheet (zero volume), not a solid.
_FLAT_RATIO = 1e-6


class MeshImportError(AdadexError, ValueError):
    """A mesh file cannot be turned into a simulatable object; the message says which file and why."""

    def __init__(self, path: str | Path, problem: str) -> None:
        self.path = Path(path)
        self.problem = problem
        super().__init__(f"cannot import mesh {str(path)!r}: {problem}")


def load_user_mesh(
    path: str | Path,
    *,
    scale: float = 1.0,
    mass: float | None = None,
    density: float = 500.0,
    name: str | None = None,
    max_collision_faces: int = DEFAULT_MAX_COLLISION_FACES,
    friction: float = DEFAULT_FRICTION,
    rest: bool = True,
) -> ObjectModel:
    """Loads, repairs and validates a mesh file; returns a ``split="user"`` `ObjectModel`.

    Args:
        path: A ``.obj``, ``.stl`` or ``.ply`` file.
        scale: Factor from file units to metres (e.g. 0.001 for millimetres), > 0.
        mass: Object mass (kg); when given, the density becomes ``mass / volume``.
        density: Uniform density (kg/m^3) used when ``mass`` is None. The 500 kg/m^3 default is the
            value grasp-synthesis benchmarks (DexGraspNet) assume for household objects.
        name: Model name; default the file stem with unsafe characters replaced by ``_``.
        max_collision_faces: Face bound stored for `ObjectModel.write_drake_model`.
        friction: Coulomb friction coefficient.
        rest: Turn the mesh onto the hull face it rests on (`resting_face.resting_turn`; recorded in
            `ObjectModel.resting`); False keeps the file's axes.

    Raises:
        MeshImportError: missing or unreadable file, unsupported extension, no faces, non-finite
            vertices, a flat or zero-volume mesh, an open mesh that could not be closed faithfully, or a size
            outside `SIZE_RANGE_M` after scaling (the message suggests a ``--scale``).
        ValueError: a non-positive ``scale``, ``mass`` or ``density``.
    """
    path = Path(path).expanduser()
    if not np.isfinite(scale) or scale <= 0:
        raise ValueError(f"scale must be a positive number, got {scale!r}")
    if mass is not None and not (np.isfinite(mass) and mass > 0):
        raise ValueError(f"mass must be a positive number of kg, got {mass!r}")
    if not (np.isfinite(density) and density > 0):
        raise ValueError(f"density must be a positive number of kg/m^3, got {density!r}")

    mesh = _read_mesh(path)
    vertices = np.asarray(mesh.vertices, dtype=float)
    if not np.all(np.isfinite(vertices)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(vertices), axis=1)))
        raise MeshImportError(path, f"{bad} vertices have NaN or infinite coordinates")
    mesh = trimesh.Trimesh(vertices * float(scale), np.asarray(mesh.faces), process=False)
    _check_size(path, mesh, scale)
    _check_not_flat(path, mesh)
    try:
        mesh, repair = repair_mesh(mesh)
    except MeshRepairError as err:
        raise MeshImportError(
            path, f"{err}; close it in a mesh editor (e.g. Blender's 3D-print toolbox) and try again") from err

    volume = float(mesh.volume)
    if not volume > 0:
        raise MeshImportError(path, f"the repaired mesh encloses no volume ({volume:.3g} m^3)")
    turn = resting_turn(mesh) if rest else None
    if turn is not None:
        mesh = turn.turn(mesh)
    model = ObjectModel.from_mesh(
        mesh,
        name=name if name is not None else _safe_name(path.stem),
        category="user",
        split="user",
        density=float(mass) / volume if mass is not None else float(density),
        rgb=USER_RGB,
        friction=friction,
        seed=0,
        max_collision_faces=max_collision_faces,
    )
    return dataclasses.replace(model, repair=repair, resting=turn)


def _read_mesh(path: Path) -> trimesh.Trimesh:
    """Reads the file into one unprocessed triangle mesh (scenes are concatenated)."""
    if not path.exists():
        raise MeshImportError(path, "file not found")
    if not path.is_file():
        raise MeshImportError(path, "not a regular file")
    extension = path.suffix.lower()
    if extension not in SUPPORTED_EXTENSIONS:
        raise MeshImportError(
            path, f"unsupported extension {path.suffix!r}; supported: {', '.join(SUPPORTED_EXTENSIONS)}"
        )
    if path.stat().st_size == 0:
        raise MeshImportError(path, "the file is empty (no faces)")
    try:
        loaded = trimesh.load(str(path), file_type=extension[1:], process=False)
    except Exception as err:  # trimesh's loaders raise many types; all mean "unreadable"
        raise MeshImportError(path, f"the file could not be read as {extension}: {err}") from err
    if isinstance(loaded, trimesh.Scene):
        meshes = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces) > 0]
        loaded = trimesh.util.concatenate(meshes) if meshes else None
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise MeshImportError(path, "the file contains no triangle faces (a point cloud or an empty mesh)")
    return loaded


def _check_size(path: Path, mesh: trimesh.Trimesh, scale: float) -> None:
    points = np.asarray(mesh.vertices)[np.unique(mesh.faces)]  # stray unreferenced vertices do not count
    size = float(np.max(points.max(axis=0) - points.min(axis=0)))
    lo, hi = SIZE_RANGE_M
    if lo <= size <= hi:
        return
    if not size > 0.0:  # every face on one point (degenerate triangles): no scale helps
        raise MeshImportError(path, "every face is degenerate: its vertices all lie on one point")
    suggestion = 0.1 / size * scale  # the scale that would make the object 10 cm across
    hint = f"try --scale {suggestion:.3g} (makes it 10 cm)"
    if size > hi:
        hint += "; a file in millimetres needs --scale 0.001, in centimetres --scale 0.01"
    raise MeshImportError(
        path,
        f"its largest extent is {size:.4g} m after scale {scale:g}, outside the graspable "
        f"{lo:g}-{hi:g} m; {hint}",
    )


def _check_not_flat(path: Path, mesh: trimesh.Trimesh) -> None:
    points = np.asarray(mesh.vertices)[np.unique(mesh.faces)]
    singular = np.linalg.svd(points - points.mean(axis=0), compute_uv=False)
    if len(singular) < 3 or singular[2] <= _FLAT_RATIO * singular[0]:
        raise MeshImportError(path, "the mesh is flat (all vertices lie in one plane), so it has zero volume")


def _safe_name(stem: str) -> str:
    name = re.sub(r"[^A-Za-z0-9_.-]", "_", stem).lstrip(".-")
    return name or "user_mesh"
