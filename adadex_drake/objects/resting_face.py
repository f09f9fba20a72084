"""The face a solid comes to rest on when set down on a table, found by quasi-static toppling.

A mesh file's orientation is not always one the object can stand in: a thin slab on its edge or a lumpy
scan on a corner falls over in the first second, after the cameras saw it standing, so a grasp planned on
that cloud meets a different object. `resting_turn` sets the solid down as the file has it (on the face
of its convex hull that points most nearly down), then follows the toppling rule of Goldberg et al.
("Part pose statistics", ICRA 1999; trimesh's `poses.compute_stable_poses` builds the same graph for
random drops): while the centre of mass projects outside the face it stands on (a face: the coplanar
triangles of the hull together), the solid rolls over the edge that projection lies beyond onto the
neighbouring face. A face counts as a rest only with a margin: tilting the solid by `MIN_TIP_ANGLE`
must not carry the centre of mass over any of its edges. Without the margin a slab stands on a bevel
of its edge 0.4 mm inside it and falls flat in Drake within a second (and in a hand's first touch);
measured on 31 pybullet_data meshes (`tests/test_objects.py` keeps two of them), every face the walk
rejected had a tipping angle of at most 3.7 deg, every face it kept at least 10 deg but two (2.0, 3.4).
The returned rotation turns the solid so that face is down (the -z direction of the table frame) by the
smallest rotation, keeping the file's heading otherwise.

Frames: the mesh is in its file frame F (metres, any origin); the returned ``R_NF`` maps F to the new
canonical frame N, z up. The centre of mass is the mesh's own (uniform density).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

MIN_TIP_ANGLE = np.radians(5.0)
"""rad: a face is a rest when tilting the solid this far about any of its edges does not tip it over."""


@dataclass(frozen=True, eq=False)
class RestingTurn:
    """How a solid was turned to rest on a stable face.

    R_NF: 3x3 rotation from the file frame F to the resting frame N (z up).
    angle: rad, the rotation's angle (0 when the file's bottom face is already flat down and a rest).
    topples: how many hull edges it rolled over from the face it was set down on (0: that face is a rest).
    tip_angle: rad, the tilt that tips the solid over the nearest edge of the face it rests on.
    mesh_F: the solid in the file's axes, re-centred at its centre of mass (metres), bit for bit what the
      importer made of the file before it turned it: `R_NF` turns it into the object's mesh (to round-off).
      The convex decomposition runs on it, since CoACD's result and run time change with any perturbation
      of its input (`drake_export`).

    Equality is identity (``eq=False``): the fields hold arrays and a mesh.
    """

    R_NF: np.ndarray
    angle: float
    topples: int
    tip_angle: float
    mesh_F: trimesh.Trimesh

    def scaled(self, factor: float) -> RestingTurn:
        """The same turn of the solid scaled by ``factor`` about its centre of mass."""
        mesh_F = self.mesh_F.copy()
        mesh_F.apply_scale(float(factor))
        return RestingTurn(R_NF=self.R_NF, angle=self.angle, topples=self.topples, tip_angle=self.tip_angle,
                           mesh_F=mesh_F)

    def turn(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """A copy of ``mesh`` (in the file frame F, about its origin) turned by `R_NF` into N."""
        X_NF = np.eye(4)
        X_NF[:3, :3] = self.R_NF
        out = mesh.copy()
        out.apply_transform(X_NF)
        return out

    @property
    def toppled(self) -> bool:
        """True when the file's orientation is not a rest (the solid rolls onto another face)."""
        return self.topples > 0

    def summary(self) -> str:
        """One line for a log: what was done, in degrees."""
        if self.toppled:
            return (f"turned {np.degrees(self.angle):.0f} deg onto a face it rests on: the file's orientation "
                    f"tips over (rolled over {self.topples} hull edge(s))")
        return f"tilted {np.degrees(self.angle):.1f} deg to sit flat on the hull face it rests on"


def resting_turn(mesh: trimesh.Trimesh, min_tip_angle: float = MIN_TIP_ANGLE) -> RestingTurn:
    """The rotation that sets ``mesh`` (closed, in its file frame F) on the hull face it comes to rest on
    from its file orientation. See the module docstring for the rule."""
    com = np.asarray(mesh.center_mass, dtype=float)
    hull = mesh.convex_hull
    faces = np.asarray(hull.faces)
    normals = np.asarray(hull.face_normals, dtype=float)
    vertices = np.asarray(hull.vertices, dtype=float)
    group_of = np.arange(len(faces))  # each hull triangle's face (coplanar group) id
    for g, members in enumerate(hull.facets):
        group_of[members] = len(faces) + g
    edge_faces: dict[tuple[int, int], list[int]] = {}
    for f, tri in enumerate(faces):
        for u, v in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
            edge_faces.setdefault((min(u, v), max(u, v)), []).append(f)

    face = int(np.argmin(normals[:, 2]))  # the triangle pointing most nearly down in F: it is set down there
    visited: dict[int, tuple[float, int]] = {}  # group -> (tip angle, a triangle of it)
    topples = 0
    while True:
        group = int(group_of[face])
        members = np.flatnonzero(group_of == group)
        n = normals[face]
        height = float(np.max((vertices - com) @ n))  # the centre of mass above the face's plane
        # The face's boundary edges (those of one member triangle only), outward in the plane.
        boundary = []
        for f in members:
            tri = faces[f]
            for u, v in ((tri[0], tri[1]), (tri[1], tri[2]), (tri[2], tri[0])):
                key = (min(u, v), max(u, v))
                if all(group_of[g] == group for g in edge_faces[key]):
                    continue
                boundary.append((u, v, next(g for g in edge_faces[key] if group_of[g] != group)))
        centroid = vertices[np.unique(faces[members])].mean(axis=0)
        p = com - float(n @ (com - centroid)) * n  # the centre of mass projected on the face's plane
        beyond, across = -np.inf, face
        for u, v, other in boundary:
            a, b = vertices[u], vertices[v]
            out = np.cross(b - a, n)
            out /= np.linalg.norm(out)
            if out @ (centroid - a) > 0:
                out = -out
            d = float(out @ (p - a))  # > 0: p is beyond this edge
            if d > beyond:
                beyond, across = d, other
        tip = float(np.arctan2(-beyond, height))
        if tip >= min_tip_angle:
            break
        if group in visited:  # rolled back to a face already left: rest on the best one seen
            tip, face = max(visited.values())
            break
        visited[group] = (tip, face)
        face = int(across)
        topples += 1
    R_NF = _rotation_taking(normals[face], np.array([0.0, 0.0, -1.0]))
    angle = float(np.arccos(np.clip((np.trace(R_NF) - 1.0) / 2.0, -1.0, 1.0)))
    mesh_F = mesh.copy()
    mesh_F.apply_translation(-np.asarray(mesh_F.center_mass))  # as `ObjectModel.from_mesh` centres a mesh
    return RestingTurn(R_NF=R_NF, angle=angle, topples=topples, tip_angle=tip, mesh_F=mesh_F)


def _rotation_taking(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector ``a`` to unit vector ``b``."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = float(np.linalg.norm(axis)), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        # Opposite: half a turn about any axis perpendicular to a.
        perpendicular = np.cross(a, [1.0, 0.0, 0.0] if abs(a[0]) < 0.9 else [0.0, 1.0, 0.0])
        return trimesh.transformations.rotation_matrix(np.pi, perpendicular)[:3, :3]
    return trimesh.transformations.rotation_matrix(np.arctan2(s, c), axis / s)[:3, :3]
