"""Writes an `ObjectModel` as OBJ meshes plus an SDFormat 1.9 model that Drake's `Parser` loads.

Output layout, for ``write_drake_model(model, directory, collision=...)``::

    directory/<name>-<collision>-<hash16>/
        <name>.sdf           model <name>, one link <name>_body whose frame is the object frame O
        visual.obj           the full mesh (metres, in O)
        collision.obj        "mesh" / "convex_hull" modes
        collision_00.obj...  "convex_decomposition" mode, one convex piece each

The hash is a SHA-256 over every input of the output (mesh, mass properties, colour, friction, mode,
face bound, hydroelastic flag, decomposition settings, tool versions and `FORMAT_VERSION`): a folder
that exists is complete (it is written under a temporary name and renamed into place) and is reused.

Contact geometry notes (Drake 1.51):
- ``hydroelastic="compliant"`` (what the station uses): every convex piece is compliant hydroelastic
  geometry (`CompliantObjectProperties`), so the object rests on the rigid table through a contact patch.
  Compliant geometry must be convex here: use "convex_hull" or "convex_decomposition".
- ``hydroelastic="rigid"``: a rigid hydroelastic mesh may be non-convex; it makes hydroelastic contact only
  with compliant geometry (the hand's pads). Against the rigid table it falls back to point contact, which
  reports ONE contact point per geometry pair: a flat or thin object then sinks into the table (measured:
  a tool 20-24 mm and turned over, a torus 11 mm in 1 s), and a convex piece rocks and sinks slowly.
- Under point contact a non-convex ``<mesh>`` collision shape is replaced by its CONVEX HULL. A mug's
  cavity or a torus's hole then vanish: use ``collision="convex_decomposition"`` for point contact on
  non-convex objects.
- ``<drake:declare_convex/>`` makes Drake use the hull of the file's vertices as a `Convex` shape.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import fast_simplification
import numpy as np
import trimesh

from adadex_drake.errors import AdadexError

FORMAT_VERSION = 2
"""Bump whenever the files written for the same inputs change, to invalidate old cache folders."""

COLLISION_MODES: tuple[str, ...] = ("mesh", "convex_hull", "convex_decomposition")
HYDROELASTIC_MODES: tuple[str, ...] = ("compliant", "rigid", "none")
CollisionMode = Literal["mesh", "convex_hull", "convex_decomposition"]
"""How the written model's collision geometry represents the object (see `ObjectModel.write_drake_model`)."""


def body_name(object_name: str) -> str:
    """Name of the single rigid body in the SDFormat model written for ``object_name``.

    Look the body up after parsing with ``plant.GetBodyByName(body_name(name), model_instance)``.
    """
    return f"{object_name}_body"

# Convex pieces' vertices are snapped to this grid (m) before their hull is taken: CoACD leaves
# micrometre-long edges whose degenerate triangles Drake's compliant convex meshing rejects.
_HULL_GRID = 2e-4

# A decimated mesh whose volume moved by more than this fraction no longer represents the object.
_MAX_DECIMATION_VOLUME_CHANGE = 0.15


class MissingDependencyError(AdadexError, ImportError):
    """An optional package needed for the requested export is not installed."""


@dataclass(frozen=True)
class ConvexDecompositionSettings:
    """CoACD parameters for ``collision="convex_decomposition"`` (see CoACD's documentation).

    Measured on the registry (one 2-core machine): convex-ish objects (box, fruit, L-block, tools,
    bottles) take 0.05-0.6 s and 1-2 pieces; a torus 2-3.5 s and 10-12 pieces; a mug or a bowl 4-7 s
    and 19-24 pieces, whose hulls exceed the shell's volume by 10-25 % (the cavity stays open). All 50
    registry objects take ~70 s; the result is cached, so each object pays this once.
    """

    threshold: float = 0.05  # concavity bound, a fraction of the bounding-box diagonal (~6 mm for a mug)
    max_convex_hull: int = 24  # cap on pieces: merging below ~20 fills a bowl's cavity noticeably
    resolution: int = 1000  # surface samples for the concavity metric (CoACD's 2000 doubles the time)
    preprocess_mode: str = "off"  # ObjectModel meshes are already closed manifolds: no voxel remeshing
    mcts_iterations: int = 80
    mcts_max_depth: int = 3
    max_ch_vertex: int = 64  # vertices per piece: keeps Drake's convex queries (GJK) cheap
    seed: int = 0  # CoACD's own random seed, fixed so the output is deterministic


DEFAULT_DECOMPOSITION = ConvexDecompositionSettings()


@dataclass(frozen=True)
class CompliantObjectProperties:
    """Hydroelastic properties of a compliant object (``hydroelastic="compliant"``).

    modulus: hydroelastic modulus, Pa. Ten times the hand's skin (1e6 Pa), so a grasp's pads deform and
      the object hardly does; a 0.3 kg object on the table then sinks < 0.1 mm.
    hunt_crossley_dissipation: s/m. At 5 s/m a light thin-walled object (a bowl, a mug) kept hopping
      1.7-2.9 mm on the table forever (a 5 ms SAP step against a stiff thin piece); at 50 s/m it comes to
      rest (restitution ~0 above a few cm/s, like a plastic object dropped on wood).
    resolution_hint: m; Drake meshes a compliant convex shape from its hull regardless, so this only
      matters to Drake's checks.
    """

    modulus: float = 1.0e7
    hunt_crossley_dissipation: float = 50.0
    resolution_hint: float = 0.01


DEFAULT_COMPLIANT = CompliantObjectProperties()


def hydroelastic_mode(hydroelastic: bool | str) -> str:
    """Normalises a ``hydroelastic`` argument: True -> "rigid", False -> "none", or a mode name."""
    if hydroelastic is True:
        return "rigid"
    if hydroelastic is False:
        return "none"
    if hydroelastic not in HYDROELASTIC_MODES:
        raise ValueError(f"hydroelastic must be one of {HYDROELASTIC_MODES} (or a bool), got {hydroelastic!r}")
    return hydroelastic


def write_drake_model(
    model,
    directory: str | Path,
    *,
    collision: CollisionMode = "mesh",
    max_collision_faces: int = 800,
    hydroelastic: bool | str = "rigid",
    decomposition: ConvexDecompositionSettings = DEFAULT_DECOMPOSITION,
    compliant: CompliantObjectProperties = DEFAULT_COMPLIANT,
) -> Path:
    """Writes (or reuses) the Drake model files of ``model``; returns the ``.sdf`` path.

    See `ObjectModel.write_drake_model` for the meaning of the arguments and the module docstring for
    the layout. ``decomposition`` tunes CoACD in ``"convex_decomposition"`` mode; ``compliant`` gives the
    properties of ``hydroelastic="compliant"`` geometry.
    """
    if collision not in COLLISION_MODES:
        raise ValueError(f"collision must be one of {COLLISION_MODES}, got {collision!r}")
    hydroelastic = hydroelastic_mode(hydroelastic)
    if hydroelastic == "compliant" and collision == "mesh":
        raise ValueError("compliant hydroelastic geometry must be convex: use collision='convex_hull' or"
                         " 'convex_decomposition' (or hydroelastic='rigid' for a non-convex mesh)")
    max_collision_faces = int(max_collision_faces)
    if max_collision_faces < 4:
        raise ValueError(f"max_collision_faces must be >= 4 (a tetrahedron), got {max_collision_faces}")
    directory = Path(directory).expanduser()
    digest = content_hash(
        model,
        collision=collision,
        max_collision_faces=max_collision_faces,
        hydroelastic=hydroelastic,
        decomposition=decomposition,
        compliant=compliant,
    )
    final_dir = directory / f"{model.name}-{collision}-{digest[:16]}"
    sdf_path = final_dir / f"{model.name}.sdf"
    if sdf_path.is_file():
        return sdf_path
    # A decomposition that crashed CoACD is recorded beside the cache folders, so the next station build of
    # the same object (every trial of an evaluation) does not run the crash again.
    failure = final_dir.with_name(final_dir.name + ".failed")
    if failure.is_file():
        raise ConvexDecompositionError(f"{failure.read_text(encoding='utf-8')} (recorded in {failure}; delete it"
                                       " to retry)")

    try:
        collision_meshes = _collision_meshes(model, collision, max_collision_faces, decomposition)
    except ConvexDecompositionError as err:
        if err.deterministic:
            directory.mkdir(parents=True, exist_ok=True)
            tmp = failure.with_name(f".{failure.name}.{os.getpid()}")
            tmp.write_text(str(err), encoding="utf-8")
            os.replace(tmp, failure)
        raise
    files = {"visual.obj": _obj_text(model.mesh, f"{model.name} visual mesh, metres, object frame O")}
    if len(collision_meshes) == 1 and collision != "convex_decomposition":
        collision_files = ["collision.obj"]
    else:
        collision_files = [f"collision_{i:02d}.obj" for i in range(len(collision_meshes))]
    for file_name, mesh in zip(collision_files, collision_meshes):
        files[file_name] = _obj_text(mesh, f"{model.name} collision ({collision}), metres, object frame O")
    files[sdf_path.name] = sdf_text(
        model,
        visual_file="visual.obj",
        collision_files=collision_files,
        convex=collision != "mesh",
        hydroelastic=hydroelastic,
        compliant=compliant,
    )
    _write_folder_atomically(final_dir, files)
    return sdf_path


def content_hash(
    model,
    *,
    collision: str,
    max_collision_faces: int,
    hydroelastic: bool | str,
    decomposition: ConvexDecompositionSettings = DEFAULT_DECOMPOSITION,
    compliant: CompliantObjectProperties = DEFAULT_COMPLIANT,
) -> str:
    """Hex SHA-256 of everything the written files depend on (deterministic across runs)."""
    h = hashlib.sha256()

    def add(label: str, data: bytes) -> None:
        h.update(label.encode())
        h.update(len(data).to_bytes(8, "little"))
        h.update(data)

    add("format", str(FORMAT_VERSION).encode())
    add("name", model.name.encode())
    add("vertices", np.ascontiguousarray(model.mesh.vertices, dtype="<f8").tobytes())
    add("faces", np.ascontiguousarray(model.mesh.faces, dtype="<i8").tobytes())
    add("mass", np.float64(model.mass).astype("<f8").tobytes())
    add("inertia", np.ascontiguousarray(model.inertia, dtype="<f8").tobytes())
    add("rgb", np.asarray(model.rgb, dtype="<f8").tobytes())
    add("friction", np.float64(model.friction).astype("<f8").tobytes())
    add("collision", collision.encode())
    add("max_faces", str(max_collision_faces).encode())
    hydroelastic = hydroelastic_mode(hydroelastic)
    add("hydroelastic", hydroelastic.encode())
    if hydroelastic == "compliant":
        add("compliant", repr(sorted(asdict(compliant).items())).encode())
    add("fast_simplification", _version("fast_simplification").encode())
    if collision == "convex_decomposition":
        add("coacd", repr(sorted(asdict(decomposition).items())).encode())
        add("coacd_version", _version("coacd").encode())
        turn = _resting_turn(model)
        if turn is not None:  # only imported meshes turned to rest: the registry's hashes are unchanged
            add("decomposition_frame", np.ascontiguousarray(turn.R_NF, dtype="<f8").tobytes())
            add("decomposed_vertices", np.ascontiguousarray(turn.mesh_F.vertices, dtype="<f8").tobytes())
    return h.hexdigest()


# --------------------------------------------------------------------------------------------------
# Collision geometry
# --------------------------------------------------------------------------------------------------
def decimate_watertight(mesh: trimesh.Trimesh, max_faces: int) -> tuple[trimesh.Trimesh, bool]:
    """Decimates ``mesh`` to at most ``max_faces`` triangles, keeping it a closed solid.

    Returns ``(mesh, True)`` on success (the input itself when it is already small enough), or
    ``(input mesh, False)`` with a warning when no decimation stayed watertight, consistently wound
    and within 15 % of the original volume.
    """
    if len(mesh.faces) <= max_faces:
        return mesh, True
    volume = float(mesh.volume)
    # fast_simplification may stop short of the target: aim a little lower on each retry.
    for fraction in (1.0, 0.9, 0.75, 0.6):
        target = max(4, int(max_faces * fraction))
        vertices, faces = fast_simplification.simplify(
            np.asarray(mesh.vertices, dtype=np.float64),
            np.asarray(mesh.faces, dtype=np.int32),
            target_count=target,
        )
        candidate = trimesh.Trimesh(vertices, faces, process=True)
        if (
            len(candidate.faces) <= max_faces
            and _is_closed_solid(candidate)
            and abs(float(candidate.volume) - volume) <= _MAX_DECIMATION_VOLUME_CHANGE * volume
        ):
            return candidate, True
    warnings.warn(
        f"decimating a {len(mesh.faces)}-face mesh to {max_faces} faces broke its watertightness; "
        "using the full mesh as collision geometry (slower contact)",
        RuntimeWarning,
        stacklevel=2,
    )
    return mesh, False


def convex_hull(mesh: trimesh.Trimesh, max_faces: int) -> trimesh.Trimesh:
    """Convex hull of ``mesh`` with at most about ``max_faces`` triangles (hull of the decimated mesh)."""
    hull = mesh.convex_hull
    if len(hull.faces) > max_faces:
        # Hull of a decimated hull: fewer vertices, hence at most 2V - 4 faces.
        reduced, _ = decimate_watertight(hull, max_faces)
        hull = reduced.convex_hull
    return snapped_hull(hull.vertices)


def snapped_hull(vertices: np.ndarray, grid: float = _HULL_GRID) -> trimesh.Trimesh:
    """Convex hull of ``vertices`` snapped to a ``grid`` (m): no edge shorter than the grid remains."""
    snapped = np.unique(np.round(np.asarray(vertices, dtype=float) / grid) * grid, axis=0)
    return trimesh.convex.convex_hull(snapped)


class ConvexDecompositionError(AdadexError, RuntimeError):
    """CoACD failed or crashed on a mesh (it runs in a child process, so a crash is only this error).

    deterministic: False when the child was killed from outside (SIGKILL, SIGTERM, SIGINT, SIGHUP: the OOM
      killer, a user), which a retry may survive; `write_drake_model` records only deterministic failures.
    """

    def __init__(self, message: str, *, deterministic: bool = True):
        super().__init__(message)
        self.deterministic = deterministic


# Signals that mean the child was stopped from outside (the OOM killer, a user's kill or Ctrl-C), not that
# CoACD crashed on this mesh: such a failure is not recorded, so the next build retries.
_KILLED_FROM_OUTSIDE = frozenset({signal.SIGKILL, signal.SIGTERM, signal.SIGINT, signal.SIGHUP})

#: s, the wall time CoACD may take on one mesh. Most take 1-30 s; some pybullet_data meshes run for tens
#: of minutes (random 241: more than 6 minutes, still running), which would stall every build of the
#: object. Past the limit the decomposition fails (recorded, like a crash) and the station uses the hull.
#: Not part of the export hash: a time limit does not change the pieces of a decomposition that finishes.
COACD_TIME_LIMIT_S = 300.0

#: bytes, the address space the CoACD child may map. On a few pybullet_data meshes CoACD's tree search grew
#: one child to 19.5 GB of a 24 GB machine before its time limit; past this cap its allocations fail, the
#: child exits with an error (recorded, like a crash) and the station uses the hull. Normal decompositions
#: of the registry and pybullet meshes stay well below it. Not part of the export hash, like the time limit.
COACD_MEMORY_LIMIT_BYTES = 4 * 1024**3

#: The command that runs `adadex_drake.objects.coacd_child` (a module attribute so tests can replace it).
COACD_CHILD_COMMAND = (sys.executable, "-m", "adadex_drake.objects.coacd_child")


def solid_pieces(parts: list[np.ndarray], grid: float = _HULL_GRID) -> list[trimesh.Trimesh]:
    """The snapped hulls (`snapped_hull`) of CoACD's pieces (vertex arrays), without the slivers: a piece
    with no volume, or one that the grid collapses to a point, a segment or a plane (qhull cannot build a
    hull of it; measured on a pybullet_data random mesh), adds queries but no contact."""
    from scipy.spatial import QhullError

    pieces = []
    for vertices in parts:
        try:
            hull = snapped_hull(vertices, grid)
        except QhullError:
            continue
        if hull.volume > 1e-12:
            pieces.append(hull)
    return pieces


def convex_decomposition(
    mesh: trimesh.Trimesh, settings: ConvexDecompositionSettings = DEFAULT_DECOMPOSITION
) -> list[trimesh.Trimesh]:
    """Approximate convex decomposition with CoACD; returns closed convex pieces in the mesh's frame.

    CoACD runs in a child process (`adadex_drake.objects.coacd_child`): a crash in its native code
    becomes a `ConvexDecompositionError` here instead of killing the caller.

    Raises:
        MissingDependencyError: ``coacd`` is not installed.
        ConvexDecompositionError: CoACD crashed, failed or returned no piece with volume.
    """
    try:
        import coacd  # noqa: F401 (the child imports it; this checks it is there)
    except ImportError as err:
        raise MissingDependencyError(
            "collision='convex_decomposition' needs the 'coacd' package (pip install coacd). Without it,"
            " use collision='convex_hull' (or 'mesh' with rigid hydroelastic contact)."
        ) from err
    with tempfile.TemporaryDirectory(prefix="adadex_coacd_") as tmp:
        source, target = Path(tmp) / "in.npz", Path(tmp) / "out.npz"
        np.savez(source, vertices=np.asarray(mesh.vertices, dtype=np.float64),
                 faces=np.asarray(mesh.faces, dtype=np.int64), threshold=settings.threshold,
                 max_convex_hull=settings.max_convex_hull, resolution=settings.resolution,
                 preprocess_mode=settings.preprocess_mode, mcts_iterations=settings.mcts_iterations,
                 mcts_max_depth=settings.mcts_max_depth, max_ch_vertex=settings.max_ch_vertex, seed=settings.seed)
        try:
            command = [*COACD_CHILD_COMMAND, str(source), str(target), str(int(COACD_MEMORY_LIMIT_BYTES))]
            proc = subprocess.run(command, capture_output=True, text=True, timeout=COACD_TIME_LIMIT_S)
        except subprocess.TimeoutExpired as err:  # run() has killed the child
            raise ConvexDecompositionError(
                f"CoACD ran past its {COACD_TIME_LIMIT_S:g} s limit on a {len(mesh.faces)}-face mesh") from err
        if proc.returncode != 0 or not target.is_file():
            how = f"was killed by signal {-proc.returncode}" if proc.returncode < 0 else f"exited {proc.returncode}"
            detail = proc.stderr.strip().splitlines()[-1:] if proc.stderr else []
            raise ConvexDecompositionError(
                f"CoACD {how} on a {len(mesh.faces)}-face mesh{': ' + detail[0] if detail else ''}",
                deterministic=-proc.returncode not in _KILLED_FROM_OUTSIDE)
        with np.load(target) as out:
            parts = [out[f"piece_{i}"] for i in range(len(out.files))]
    pieces = solid_pieces(parts)
    if not pieces:
        raise ConvexDecompositionError("CoACD returned no convex piece with positive volume")
    # CoACD's piece order depends on its tree search; sort by centroid for a stable file order.
    pieces.sort(key=lambda p: tuple(np.round(p.center_mass, 9)))
    return pieces


def _collision_meshes(
    model, collision: str, max_faces: int, decomposition: ConvexDecompositionSettings
) -> list[trimesh.Trimesh]:
    if collision == "mesh":
        return [decimate_watertight(model.mesh, max_faces)[0]]
    if collision == "convex_hull":
        return [convex_hull(model.mesh, max_faces)]
    turn = _resting_turn(model)
    if turn is None:
        return convex_decomposition(model.mesh, decomposition)
    # CoACD cuts along the axes of the frame it is given, and its result and run time change with any
    # perturbation of its input: an imported mesh turned onto its resting face (`ObjectModel.resting`) is
    # decomposed as the file's own mesh (`RestingTurn.mesh_F`, bit for bit what was decomposed before the
    # importer turned meshes) and the pieces are turned with it. Measured: a pybullet_data block decomposed
    # turned (11 deg) ran for more than 15 minutes; another, turned back and rounded to 1 nm, for more than
    # 5 minutes where the file's own mesh took 6.5 s.
    pieces = [turn.turn(piece) for piece in convex_decomposition(turn.mesh_F, decomposition)]
    pieces.sort(key=lambda p: tuple(np.round(p.center_mass, 9)))
    return pieces


def _resting_turn(model):
    """The `RestingTurn` of an imported mesh the importer turned to rest, else None (not turned)."""
    turn = getattr(model, "resting", None)
    return None if turn is None or turn.angle == 0.0 else turn


def _is_closed_solid(mesh: trimesh.Trimesh) -> bool:
    return bool(len(mesh.faces) > 0 and mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0)


# --------------------------------------------------------------------------------------------------
# File text
# --------------------------------------------------------------------------------------------------
def _f(x: float) -> str:
    # 17 significant digits round-trip a float64 exactly, so Drake reads back the dataclass's numbers.
    return f"{float(x):.17g}"


def sdf_text(
    model,
    *,
    visual_file: str,
    collision_files: list[str],
    convex: bool,
    hydroelastic: bool | str,
    compliant: CompliantObjectProperties = DEFAULT_COMPLIANT,
) -> str:
    """SDFormat 1.9 text of the model; mesh URIs are relative to the ``.sdf`` file."""
    hydroelastic = hydroelastic_mode(hydroelastic)
    i = model.inertia
    r, g, b = model.rgb
    lines = [
        '<?xml version="1.0"?>',
        f"<!-- {model.name}: category {model.category}, split {model.split}, seed {model.seed}."
        " Written by adadex_drake.objects.drake_export; do not edit. -->",
        '<sdf version="1.9" xmlns:drake="http://drake.mit.edu">',
        f'  <model name="{model.name}">',
        f'    <link name="{body_name(model.name)}">',
        "      <!-- The link frame is the object frame O: origin at the centre of mass. -->",
        "      <inertial>",
        "        <pose>0 0 0 0 0 0</pose>",
        f"        <mass>{_f(model.mass)}</mass>",
        "        <inertia>",
        f"          <ixx>{_f(i[0, 0])}</ixx>",
        f"          <ixy>{_f(i[0, 1])}</ixy>",
        f"          <ixz>{_f(i[0, 2])}</ixz>",
        f"          <iyy>{_f(i[1, 1])}</iyy>",
        f"          <iyz>{_f(i[1, 2])}</iyz>",
        f"          <izz>{_f(i[2, 2])}</izz>",
        "        </inertia>",
        "      </inertial>",
        '      <visual name="visual">',
        f"        <geometry><mesh><uri>{visual_file}</uri></mesh></geometry>",
        "        <material>",
        f"          <diffuse>{_f(r)} {_f(g)} {_f(b)} 1</diffuse>",
        f"          <ambient>{_f(r)} {_f(g)} {_f(b)} 1</ambient>",
        "        </material>",
        "      </visual>",
    ]
    convex_tag = "<drake:declare_convex/>" if convex else ""
    for file_name in collision_files:
        lines += [
            f'      <collision name="{Path(file_name).stem}">',
            f"        <geometry><mesh><uri>{file_name}</uri>{convex_tag}</mesh></geometry>",
            "        <drake:proximity_properties>",
        ]
        if hydroelastic == "rigid":
            lines.append("          <drake:rigid_hydroelastic/>")
        elif hydroelastic == "compliant":
            lines += [
                "          <drake:compliant_hydroelastic/>",
                f"          <drake:hydroelastic_modulus>{_f(compliant.modulus)}</drake:hydroelastic_modulus>",
                f"          <drake:mesh_resolution_hint>{_f(compliant.resolution_hint)}</drake:mesh_resolution_hint>",
                f"          <drake:hunt_crossley_dissipation>{_f(compliant.hunt_crossley_dissipation)}"
                "</drake:hunt_crossley_dissipation>",
            ]
        lines += [
            # Drake's SAP-family solvers use only mu_dynamic; mu_static must not be smaller.
            f"          <drake:mu_dynamic>{_f(model.friction)}</drake:mu_dynamic>",
            f"          <drake:mu_static>{_f(model.friction)}</drake:mu_static>",
            "        </drake:proximity_properties>",
            "      </collision>",
        ]
    lines += ["    </link>", "  </model>", "</sdf>", ""]
    return "\n".join(lines)


def _obj_text(mesh: trimesh.Trimesh, comment: str) -> str:
    """Wavefront OBJ text (vertices, vertex normals, 1-based triangles), byte-for-byte deterministic.

    Drake's VTK renderer refuses OBJ files without normals, so every vertex carries its (area-weighted)
    normal and faces reference them as `f v//vn`.
    """
    vertices = np.asarray(mesh.vertices, dtype=float)
    normals = np.asarray(mesh.vertex_normals, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64) + 1
    parts = [f"# {comment}\n# {len(vertices)} vertices, {len(faces)} faces\n"]
    parts.append("".join(f"v {x:.10g} {y:.10g} {z:.10g}\n" for x, y, z in vertices))
    parts.append("".join(f"vn {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in normals))
    parts.append("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in faces))
    return "".join(parts)


def _write_folder_atomically(final_dir: Path, files: dict[str, str]) -> None:
    """Writes ``files`` into a temporary sibling folder, then renames it to ``final_dir``.

    Another process writing the same content at the same time is harmless: whoever renames second
    finds the complete folder in place and discards its own.
    """
    final_dir.parent.mkdir(parents=True, exist_ok=True)
    if final_dir.exists() and not any(final_dir.glob("*.sdf")):
        shutil.rmtree(final_dir, ignore_errors=True)  # left over by an interrupted older writer
    tmp_dir = Path(tempfile.mkdtemp(prefix=f".{final_dir.name}.", dir=final_dir.parent))
    try:
        os.chmod(tmp_dir, 0o755)
        for file_name, text in files.items():
            (tmp_dir / file_name).write_text(text, encoding="utf-8")
        try:
            os.rename(tmp_dir, final_dir)
        except OSError:
            if not any(final_dir.glob("*.sdf")):
                raise
    finally:
        if tmp_dir.exists():
            shutil.rmtree(tmp_dir, ignore_errors=True)


def _version(package: str) -> str:
    try:
        return importlib.metadata.version(package)
    except importlib.metadata.PackageNotFoundError:
        return "absent"
