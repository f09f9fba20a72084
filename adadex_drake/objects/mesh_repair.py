"""Repairs the defects a scanned mesh usually arrives with, and measures how far the repair moved it.

Scans are almost never watertight: a few boundary edges (small holes, cracks where vertices were not
welded), duplicate or zero-area faces, flipped windings, now and then an edge shared by three faces. A
simulated rigid body needs a closed, consistently wound surface. `repair_mesh` tries, in order, and stops at
the first step that gives one:

1. clean-up (trimesh): weld duplicate vertices, drop zero-area and duplicate faces, make the winding
   consistent and outward;
2. fill holes of one triangle or one quad (`trimesh.repair.fill_holes`);
3. piece by piece (the connected shells: a mug's body and handle, a brick's studs): keep the closed ones,
   close each other one by filling its small holes or with MeshFix (M. Attene's, through `pymeshfix`:
   closes holes, removes non-manifold and self-intersecting parts), drop loose pieces that enclose
   nothing (stray triangles) up to `LOOSE_AREA_FRACTION` of the area, and merge the pieces into one solid
   with manifold3d's union.

Fidelity. Whenever step 2 or 3 ran, points sampled on the input surface are projected on the repaired one
(the scan must be *kept*: every sample within the tolerance, max(1 mm, 1% of the object's largest extent))
and samples of the repaired surface on the input (what was *added*: the patches over the holes, reported as
an area). Holes of one triangle or quad are closed whatever their size (a coarse CAD mesh missing a face);
a MeshFix closure that patches more than `MAX_ADDED_FRACTION` of the surface is refused: that is a missing
side or a one-sided shell (a bowl scanned as a sheet), not a hole. The result says what was done and the
deviations (`MeshRepair`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import trimesh

from adadex_drake.errors import AdadexError

__all__ = ["LOOSE_AREA_FRACTION", "MAX_ADDED_FRACTION", "MeshRepair", "MeshRepairError", "edge_defects", "repair_mesh"]

ABS_TOLERANCE_M = 1e-3
REL_TOLERANCE = 0.01
MAX_ADDED_FRACTION = 0.2  # of the repaired surface's area, for MeshFix's closures
LOOSE_AREA_FRACTION = 0.01  # loose pieces enclosing nothing (stray triangles) dropped up to this share of the area
_FIDELITY_SAMPLES = 4000


class MeshRepairError(AdadexError, ValueError):
    """The mesh cannot be made a closed solid faithfully; the message says why."""


@dataclass(frozen=True)
class MeshRepair:
    """What `repair_mesh` did to a mesh.

    steps: the changes made, in order ("welded 12 duplicate vertices", "MeshFix closed 4 boundary edges", ...);
      empty when the mesh was already a closed, consistently wound solid.
    open_edges, nonmanifold_edges: boundary edges and edges shared by more than two faces of the input
      (after welding).
    max_kept_deviation: m, the largest distance from a sample of the input surface to the repaired one
      (NaN when no hole was filled: the clean-up moves nothing).
    max_added_deviation: m, the largest distance from a sample of the repaired surface to the input (the
      patches' reach; NaN likewise).
    added_area: m^2, the area of repaired surface farther than the tolerance from the input (0 likewise).
    tolerance: m, max(1 mm, 1% of the largest extent).
    """

    steps: tuple[str, ...]
    open_edges: int
    nonmanifold_edges: int
    max_kept_deviation: float
    max_added_deviation: float
    added_area: float
    tolerance: float

    @property
    def changed(self) -> bool:
        return bool(self.steps)

    def summary(self) -> str:
        """One line for a user: what was repaired and how far it moved the surface."""
        if not self.steps:
            return "closed and consistently wound: no repair needed"
        text = "; ".join(self.steps)
        if np.isfinite(self.max_kept_deviation):
            text += (f"; the scanned surface moved at most {self.max_kept_deviation * 1e3:.2f} mm "
                     f"(tolerance {self.tolerance * 1e3:.1f} mm), {self.added_area * 1e4:.2f} cm^2 of patches added")
        return text


def edge_defects(mesh: trimesh.Trimesh) -> tuple[int, int]:
    """(boundary edges, edges shared by more than two faces) of a triangle mesh."""
    edges = np.sort(mesh.edges, axis=1)
    if len(edges) == 0:
        return 0, 0
    _, counts = np.unique(edges, axis=0, return_counts=True)
    return int(np.count_nonzero(counts == 1)), int(np.count_nonzero(counts > 2))


def _count(n: int, one: str, many: str, verb: str = "") -> str:
    return f"{verb + ' ' if verb else ''}{n} {one if n == 1 else many}"


def _is_solid(mesh: trimesh.Trimesh) -> bool:
    return bool(mesh.is_watertight and mesh.is_winding_consistent)


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    trimesh.repair.fix_normals(mesh)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _clean(mesh: trimesh.Trimesh, steps: list[str]) -> trimesh.Trimesh:
    """Step 1: weld, drop degenerate and duplicate faces and unreferenced vertices, orient outward."""
    n_vertices = len(np.unique(mesh.faces))
    out = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # welds duplicate vertices
    welded = n_vertices - len(out.vertices)
    if welded > 0:
        steps.append(_count(welded, "duplicate vertex", "duplicate vertices", "welded"))
    n = len(out.faces)
    out.update_faces(out.nondegenerate_faces())
    if n - len(out.faces):
        steps.append(_count(n - len(out.faces), "zero-area face", "zero-area faces", "removed"))
    n = len(out.faces)
    out.update_faces(out.unique_faces())
    if n - len(out.faces):
        steps.append(_count(n - len(out.faces), "duplicate face", "duplicate faces", "removed"))
    out.remove_unreferenced_vertices()
    if len(out.faces) == 0:
        raise MeshRepairError("every face is degenerate (zero area)")
    consistent = out.is_winding_consistent
    before = out.face_normals.copy()
    _outward(out)
    if not consistent and len(out.faces) == len(before):
        flipped = int(np.count_nonzero(np.einsum("ij,ij->i", before, out.face_normals) < 0))
        if flipped:
            steps.append(_count(flipped, "inconsistently wound face", "inconsistently wound faces", "flipped"))
    return out


def _meshfix(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """Step 3: MeshFix's default repair, every component kept (a scene's parts are not debris)."""
    import pymeshfix
    fix = pymeshfix.MeshFix(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32))
    fix.repair(joincomp=False, remove_smallest_components=False)
    points, faces = np.asarray(fix.points), np.asarray(fix.faces)
    if len(faces) == 0:
        raise MeshRepairError("MeshFix removed every face (nothing of the mesh is a surface of a solid)")
    return _outward(trimesh.Trimesh(points, faces, process=True))


def _fidelity(original: trimesh.Trimesh, repaired: trimesh.Trimesh, tolerance: float) -> tuple[float, float, float]:
    """(max kept deviation, max added deviation, added area) in m, m, m^2, from seeded surface samples."""
    kept_pts, _ = trimesh.sample.sample_surface(original, _FIDELITY_SAMPLES, seed=0)
    added_pts, _ = trimesh.sample.sample_surface(repaired, _FIDELITY_SAMPLES, seed=1)
    kept = trimesh.proximity.closest_point(repaired, kept_pts)[1]
    added = trimesh.proximity.closest_point(original, added_pts)[1]
    added_area = float(np.mean(added > tolerance) * repaired.area)
    return float(kept.max()), float(added.max()), added_area


def _close_component(part: trimesh.Trimesh) -> tuple[trimesh.Trimesh | None, str]:
    """One connected piece closed: (solid, how) or (None, "") when neither small-hole filling nor MeshFix
    closes it into a solid with volume."""
    with np.errstate(invalid="ignore", divide="ignore"):  # zero-volume pieces: no centre of mass
        return _close_piece(part)


def _close_piece(part: trimesh.Trimesh) -> tuple[trimesh.Trimesh | None, str]:
    if _is_solid(part) and part.volume > 0:
        return part, ""
    filled = part.copy()
    if edge_defects(filled)[1] == 0:
        trimesh.repair.fill_holes(filled)
        _outward(filled)
        if _is_solid(filled) and filled.volume > 0:
            return filled, "fill"
    try:
        fixed = _meshfix(part)
    except MeshRepairError:
        return None, ""
    if _is_solid(fixed) and fixed.volume > 0:
        return fixed, "meshfix"
    return None, ""


def repair_mesh(mesh: trimesh.Trimesh) -> tuple[trimesh.Trimesh, MeshRepair]:
    """Returns (a closed, consistently and outward wound copy of `mesh`, what was done); see the module doc.

    Raises:
      MeshRepairError: no step closes it, or closing it would move the scanned surface by more than the
        tolerance or patch more than `MAX_ADDED_FRACTION` of it.
    """
    steps: list[str] = []
    extent = float(np.max(mesh.bounds[1] - mesh.bounds[0])) if len(mesh.vertices) else 0.0
    tolerance = max(ABS_TOLERANCE_M, REL_TOLERANCE * extent)
    cleaned = _clean(mesh, steps)
    open_edges, nonmanifold = edge_defects(cleaned)
    nan = float("nan")
    if _is_solid(cleaned):
        return cleaned, MeshRepair(tuple(steps), open_edges, nonmanifold, nan, nan, 0.0, tolerance)

    filled = cleaned.copy()
    if nonmanifold == 0:
        trimesh.repair.fill_holes(filled)
        _outward(filled)
    if _is_solid(filled):  # holes of one triangle or quad: closed whatever their size
        steps.append(f"filled small holes ({open_edges} boundary edges)")
        return filled, _measured(cleaned, filled, steps, open_edges, nonmanifold, tolerance, limit_patches=False)

    # Piece by piece: a scan's parts (a mug's body and its handle, a brick's studs) are often separate
    # shells, each closed or nearly; closed ones are kept as they are, the others closed on their own.
    pieces = cleaned.split(only_watertight=False)
    closed, loose, how = [], [], {"fill": 0, "meshfix": 0}
    for piece in pieces:
        solid, used = _close_component(piece)
        if solid is None:
            loose.append(piece)
        else:
            closed.append(solid)
            if used:
                how[used] += 1
    total_area = float(cleaned.area)
    loose_area = float(sum(p.area for p in loose))
    if not closed or loose_area > LOOSE_AREA_FRACTION * total_area:
        raise MeshRepairError(
            f"the mesh is not a closed solid ({open_edges} boundary edges, {nonmanifold} edges shared by more than "
            f"two faces) and neither filling small holes nor MeshFix closed {len(loose)} of its {len(pieces)} pieces "
            f"({100 * loose_area / max(total_area, 1e-30):.0f}% of the surface)")
    what = ", ".join(x for x in (f"{open_edges} boundary edges" if open_edges else "",
                                 f"{nonmanifold} non-manifold edges" if nonmanifold else "") if x)
    steps.append(f"the mesh had {what or 'self-intersections'} in {len(pieces)} piece(s)")
    if how["fill"]:
        steps.append(_count(how["fill"], "piece's small holes", "pieces' small holes", "filled"))
    if how["meshfix"]:
        steps.append("MeshFix closed " + _count(how["meshfix"], "piece", "pieces"))
    if loose:
        steps.append(_count(len(loose), "loose piece", "loose pieces", "dropped")
                     + f" that enclose nothing ({100 * loose_area / total_area:.2f}% of the surface)")
    kept_surface = cleaned if not loose else trimesh.util.concatenate(
        [p for p in pieces if not any(p is q for q in loose)])
    parts = trimesh.util.concatenate(closed) if len(closed) > 1 else closed[0]
    report = _measured(kept_surface, parts, steps, open_edges, nonmanifold, tolerance, limit_patches=True)
    if len(closed) == 1:
        return closed[0], report
    try:  # overlapping pieces into one solid (interior faces go, the volume counts once)
        merged = _outward(trimesh.boolean.union(closed, engine="manifold"))
    except Exception as err:  # manifold3d refuses what it cannot take as volumes
        raise MeshRepairError(f"its {len(closed)} closed pieces could not be merged into one solid: {err}") from err
    if not _is_solid(merged) or not merged.volume > 0:
        raise MeshRepairError(f"merging its {len(closed)} closed pieces did not give a closed solid")
    report = dataclasses.replace(report, steps=(*report.steps, f"merged {len(closed)} pieces into one solid"))
    return merged, report


def _measured(original: trimesh.Trimesh, repaired: trimesh.Trimesh, steps: list[str], open_edges: int,
              nonmanifold: int, tolerance: float, *, limit_patches: bool) -> MeshRepair:
    """The report of a repair, after the fidelity checks (raises MeshRepairError when they fail)."""
    kept, added, added_area = _fidelity(original, repaired, tolerance)
    if kept > tolerance:
        raise MeshRepairError(
            f"closing it would move the scanned surface by up to {kept * 1e3:.1f} mm, more than the "
            f"{tolerance * 1e3:.1f} mm tolerance (max(1 mm, 1% of its size)): parts of it are not a closed solid")
    if limit_patches and added_area > MAX_ADDED_FRACTION * repaired.area:
        raise MeshRepairError(
            f"the mesh is open ({open_edges} boundary edges) and its holes are too large to close faithfully: "
            f"the patches would be {added_area * 1e4:.1f} cm^2, "
            f"{100 * added_area / repaired.area:.0f}% of the surface (at most {100 * MAX_ADDED_FRACTION:.0f}%)")
    return MeshRepair(tuple(steps), open_edges, nonmanifold, kept, added, added_area, tolerance)
