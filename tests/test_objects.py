"""Tests of the object library: procedural categories, mesh import, the registry, Drake export."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydrake.geometry import (
    AddCompliantHydroelasticPropertiesForHalfSpace,
    AddContactMaterial,
    Convex,
    HalfSpace,
    Mesh,
    ProximityProperties,
)
from pydrake.math import RigidTransform
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import (
    AddMultibodyPlant,
    CoulombFriction,
    MultibodyPlantConfig,
)
from pydrake.systems.framework import DiagramBuilder
from scipy.spatial import ConvexHull

import adadex_drake.objects.drake_export as drake_export
from adadex_drake.objects import (
    CATEGORIES,
    DEFAULT_OBJECT,
    HELDOUT_CATEGORIES,
    MASS_RANGE,
    SPLITS,
    TRAIN_CATEGORIES,
    TRAIN_EXTRA_SPLIT,
    MeshImportError,
    MissingDependencyError,
    ObjectModel,
    UnknownObjectError,
    body_name,
    cache_dir,
    get_object,
    list_objects,
    list_training_extras,
    load_user_mesh,
    make_object,
    resolve_object,
)
from adadex_drake.objects.registry import stable_seed
from adadex_drake.objects.resting_face import MIN_TIP_ANGLE, resting_turn

SEEDS = (0, 1, 2, 3, 11)


# --------------------------------------------------------------------------------------------------
# Procedural categories
# --------------------------------------------------------------------------------------------------
def _support_contains_com(model: ObjectModel, tol: float = 1e-6) -> bool:
    """True if the COM's ground projection lies in the hull of the vertices on the bottom plane."""
    vertices = np.asarray(model.mesh.vertices)
    on_floor = vertices[vertices[:, 2] < model.bottom_z + tol][:, :2]
    if len(on_floor) < 3:
        return False
    hull = ConvexHull(on_floor)
    # Facet inequalities n.x + d <= 0 hold inside; evaluate them at the origin (the COM's projection).
    return bool(np.all(hull.equations[:, -1] <= 1e-9))


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_category_builds_valid_graspable_solid(category: str) -> None:
    lo, hi = MASS_RANGE
    for seed in SEEDS:
        model = make_object(category, seed)
        mesh = model.mesh
        where = f"{category} seed {seed}"
        assert mesh.is_watertight and mesh.is_winding_consistent, where
        assert mesh.volume > 0, where
        assert lo <= model.mass <= hi, f"{where}: mass {model.mass} kg"
        assert 0.04 <= model.max_dimension <= 0.25, f"{where}: extents {model.extents} m"
        assert np.min(model.extents) >= 0.015, f"{where}: extents {model.extents} m"
        assert np.linalg.norm(mesh.center_mass) < 1e-9, where
        assert model.bottom_z < 0, where
        assert len(mesh.faces) <= 4000, where
        assert np.all(np.linalg.eigvalsh(model.inertia) > 0), where
        assert model.split == "user" and model.category == category and model.seed == seed
        assert model.name == f"{category}_s{seed}"
        # Canonical resting pose: the COM lies above the support polygon, so the object stays put.
        assert _support_contains_com(model), f"{where}: COM not above the support polygon"


@pytest.mark.parametrize("category", sorted(CATEGORIES))
def test_same_seed_gives_identical_mesh(category: str) -> None:
    a, b, c = make_object(category, 5), make_object(category, 5), make_object(category, 6)
    assert np.array_equal(a.mesh.vertices, b.mesh.vertices)
    assert np.array_equal(a.mesh.faces, b.mesh.faces)
    assert a.mass == b.mass and np.array_equal(a.inertia, b.inertia)
    same_shape = a.mesh.vertices.shape == c.mesh.vertices.shape
    assert not (same_shape and np.allclose(a.mesh.vertices, c.mesh.vertices)), "seeds must differ"


def test_box_inertia_matches_closed_form() -> None:
    dx, dy, dz = 0.06, 0.05, 0.10
    model = make_object("box", 0, size=(dx, dy, dz))
    m = model.mass
    assert m == pytest.approx(400.0 * dx * dy * dz)
    expected = m / 12.0 * np.diag([dy**2 + dz**2, dx**2 + dz**2, dx**2 + dy**2])
    np.testing.assert_allclose(model.inertia, expected, rtol=1e-9, atol=1e-15)
    assert model.bottom_z == pytest.approx(-dz / 2)


def test_mass_is_clamped_by_rescaling_density() -> None:
    big = make_object("box", 0, size=(0.2, 0.2, 0.2))  # 3.2 kg at 400 kg/m^3
    small = make_object("box", 0, size=(0.02, 0.02, 0.02))  # 3.2 g
    assert big.mass == pytest.approx(MASS_RANGE[1]) and big.density == pytest.approx(0.6 / 0.008)
    assert small.mass == pytest.approx(MASS_RANGE[0])
    # Inertia follows the clamped density.
    np.testing.assert_allclose(big.inertia, np.eye(3) * big.mass * (0.04 + 0.04) / 12.0, rtol=1e-9)


def test_unknown_category_and_bad_model_fields_are_rejected() -> None:
    with pytest.raises(KeyError, match="unknown object category 'teapot'"):
        make_object("teapot", 0)
    good = make_object("box", 0)
    with pytest.raises(ValueError, match="split"):
        ObjectModel(good.name, "box", "train", good.mesh, good.mass, good.inertia, good.rgb)
    with pytest.raises(ValueError, match="file-name safe"):
        ObjectModel("a b", "box", "user", good.mesh, good.mass, good.inertia, good.rgb)
    shifted = good.mesh.copy()
    shifted.apply_translation([0.0, 0.0, 0.05])
    with pytest.raises(ValueError, match="centre of mass"):
        ObjectModel(good.name, "box", "user", shifted, good.mass, good.inertia, good.rgb)
    with pytest.raises(ValueError, match="not physical"):
        ObjectModel(good.name, "box", "user", good.mesh, good.mass, np.diag([1e-4, 1e-4, 1e-3]), good.rgb)
    with pytest.raises(ValueError, match="mass"):
        ObjectModel(good.name, "box", "user", good.mesh, -1.0, good.inertia, good.rgb)


def test_scaled_model_keeps_density() -> None:
    model = get_object("cylinder_00")
    double = model.scaled(2.0)
    assert double.mass == pytest.approx(8 * model.mass)
    np.testing.assert_allclose(double.inertia, 32 * model.inertia, rtol=1e-12)
    np.testing.assert_allclose(double.extents, 2 * model.extents, rtol=1e-12)
    assert model.scaled(1.0) is model


# --------------------------------------------------------------------------------------------------
# Registry
# --------------------------------------------------------------------------------------------------
def test_registry_splits_follow_the_protocol() -> None:
    assert SPLITS == ("seen", "unseen_objects", "unseen_categories")
    sizes = {split: len(list_objects(split)) for split in SPLITS}
    assert sizes == {"seen": 20, "unseen_objects": 15, "unseen_categories": 15}
    entries = list_objects()
    assert len(entries) == 50
    assert len({e.name for e in entries}) == 50, "names must be unique across splits"
    assert len({(e.category, e.seed) for e in entries}) == 50, "no object may appear twice"
    for split in ("seen", "unseen_objects"):
        assert {e.category for e in list_objects(split)} == set(TRAIN_CATEGORIES)
    assert {e.category for e in list_objects("unseen_categories")} == set(HELDOUT_CATEGORIES)
    assert not set(TRAIN_CATEGORIES) & set(HELDOUT_CATEGORIES)
    assert set(TRAIN_CATEGORIES) | set(HELDOUT_CATEGORIES) == set(CATEGORIES)
    for e in entries:
        assert e.name.startswith(e.category + "_") and e.name[-2:].isdigit()
    with pytest.raises(ValueError, match="unknown split"):
        list_objects("train")


def test_training_extras_are_training_categories_outside_the_splits() -> None:
    extras = list_training_extras()
    assert len(extras) == 34
    assert {e.category for e in extras} == set(TRAIN_CATEGORIES)
    assert {e.split for e in extras} == {TRAIN_EXTRA_SPLIT}
    names = {e.name for e in extras}
    assert len(names) == 34 and not names & {e.name for e in list_objects()}, "extras are never evaluated"
    assert not {(e.category, e.seed) for e in extras} & {(e.category, e.seed) for e in list_objects()}
    lying = [e for e in extras if dict(e.params).get("lying")]
    assert {e.category for e in lying} == {"box", "cylinder", "bottle"} and len(lying) == 15
    # A can on its side: its axis (the longest extent) is horizontal and its centre of mass at the origin,
    # like every other object; the same solid, so the same mass.
    can = get_object("cylinder_x02")
    assert can.split == TRAIN_EXTRA_SPLIT and can.name == "cylinder_x02"
    upright = make_object("cylinder", can.seed)
    assert can.extents[1] == pytest.approx(upright.extents[2]) and can.extents[2] == pytest.approx(upright.extents[0])
    np.testing.assert_allclose(can.mesh.center_mass, 0.0, atol=1e-9)
    assert can.mass == pytest.approx(upright.mass)


def test_registry_seeds_are_stable() -> None:
    # Regression values: changing them silently changes every split.
    assert stable_seed("seen", "box_00") == 3751953909
    entry = {e.name: e for e in list_objects()}["mug_01"]
    assert entry.seed == stable_seed("seen", "mug_01")
    assert entry.split == "seen"


def test_default_and_pinned_objects_are_easy_to_grasp() -> None:
    assert DEFAULT_OBJECT in {e.name for e in list_objects("seen")}
    box = get_object(DEFAULT_OBJECT)
    assert box.category == "box" and box.split == "seen"
    assert 0.05 <= box.extents[0] <= 0.07 and 0.05 <= box.extents[1] <= 0.07
    assert 0.08 <= box.extents[2] <= 0.12
    can = get_object("cylinder_00")
    assert 0.06 <= can.extents[0] <= 0.07 and can.extents[0] == pytest.approx(can.extents[1])


def test_get_object_builds_named_models_and_reports_unknown_names() -> None:
    model = get_object("tool_02")
    assert model.name == "tool_02" and model.split == "unseen_categories" and model.category == "tool"
    with pytest.raises(UnknownObjectError) as info:
        get_object("box_0")
    assert isinstance(info.value, KeyError)
    assert "box_00" in str(info.value) and "did you mean" in str(info.value)


def test_resolve_object_takes_names_and_paths(tmp_path: Path) -> None:
    assert resolve_object("bowl_01").name == "bowl_01"
    assert resolve_object("box_00", scale=0.5).max_dimension == pytest.approx(0.05)
    path = tmp_path / "my cube.obj"
    trimesh.creation.box(extents=(0.05, 0.05, 0.05)).export(path)
    model = resolve_object(str(path))
    assert model.name == "my_cube" and model.split == "user"
    with pytest.raises(UnknownObjectError, match="mesh file path"):
        resolve_object("no_such_object")
    with pytest.raises(MeshImportError, match="file not found"):
        resolve_object(str(tmp_path / "missing.stl"))


def test_cache_dir_honours_environment(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("ADADEX_CACHE", str(tmp_path / "cache"))
    assert cache_dir() == tmp_path / "cache"
    monkeypatch.delenv("ADADEX_CACHE")
    assert cache_dir() == Path.home() / ".cache" / "adadex_drake"


# --------------------------------------------------------------------------------------------------
# Mesh import
# --------------------------------------------------------------------------------------------------
_CUBE_V = [(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1)]
# Outward-wound triangles, two per side, in side order: bottom, top, front(y=0), right(x=1), back, left.
_CUBE_F = [
    (1, 3, 2), (1, 4, 3), (5, 6, 7), (5, 7, 8), (1, 2, 6), (1, 6, 5),
    (2, 3, 7), (2, 7, 6), (3, 4, 8), (3, 8, 7), (4, 1, 5), (4, 5, 8),
]  # fmt: skip


def _write_obj(path: Path, vertices, faces, size: float = 1.0) -> Path:
    lines = [f"v {x * size} {y * size} {z * size}" for x, y, z in vertices]
    lines += [f"f {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines) + "\n")
    return path


def test_import_accepts_and_recentres_a_cube_in_millimetres(tmp_path: Path) -> None:
    path = _write_obj(tmp_path / "cube.obj", _CUBE_V, _CUBE_F, size=40.0)  # 40 mm cube at a corner
    model = load_user_mesh(path, scale=0.001)
    np.testing.assert_allclose(model.extents, [0.04] * 3, atol=1e-12)
    assert np.linalg.norm(model.mesh.center_mass) < 1e-12
    assert model.mass == pytest.approx(500.0 * 0.04**3)
    heavy = load_user_mesh(path, scale=0.001, mass=0.2, name="heavy")
    assert heavy.mass == pytest.approx(0.2) and heavy.density == pytest.approx(0.2 / 0.04**3)
    assert heavy.name == "heavy" and heavy.category == "user" and heavy.split == "user"


@pytest.mark.parametrize("extension", ["stl", "ply"])
def test_import_reads_stl_and_ply(tmp_path: Path, extension: str) -> None:
    path = tmp_path / f"can.{extension}"
    trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32).export(path)
    model = load_user_mesh(path)
    assert model.extents[2] == pytest.approx(0.1)
    assert model.mesh.is_watertight


def test_import_repairs_small_holes_and_inverted_winding(tmp_path: Path) -> None:
    one_triangle_missing = _write_obj(tmp_path / "hole3.obj", _CUBE_V, _CUBE_F[1:], size=0.05)
    one_side_missing = _write_obj(tmp_path / "hole4.obj", _CUBE_V, _CUBE_F[2:], size=0.05)
    opposite_sides_missing = _write_obj(tmp_path / "holes44.obj", _CUBE_V, _CUBE_F[4:], size=0.05)
    inverted = _write_obj(tmp_path / "inverted.obj", _CUBE_V, [f[::-1] for f in _CUBE_F], size=0.05)
    for path in (one_triangle_missing, one_side_missing, opposite_sides_missing, inverted):
        model = load_user_mesh(path)
        assert model.volume == pytest.approx(0.05**3), path.name


def _scan_like(mesh: trimesh.Trimesh, defect: str, seed: int = 0) -> trimesh.Trimesh:
    """A procedural shape with one defect of the kind scanned meshes arrive with."""
    rng = np.random.default_rng(seed)
    v, f = np.asarray(mesh.vertices).copy(), np.asarray(mesh.faces).copy()
    if defect == "holes":  # three holes of a few triangles each, around three vertices
        drop = np.zeros(len(f), bool)
        for i in rng.choice(len(v), 3, replace=False):
            drop |= np.any(f == i, axis=1)
        f = f[~drop]
    elif defect == "crack":  # one vertex not welded: copied 10 um away and used by one of its faces
        face = int(rng.integers(len(f)))
        v = np.vstack([v, v[f[face, 0]] + 1e-5])
        f[face, 0] = len(v) - 1
    elif defect == "duplicates_and_degenerate":
        f = np.vstack([f, f[rng.choice(len(f), 5, replace=False)], [[f[0, 0], f[0, 0], f[0, 1]]]])
    elif defect == "flipped":  # a tenth of the faces wound the other way
        flip = rng.choice(len(f), len(f) // 10, replace=False)
        f[flip] = f[flip][:, ::-1]
    elif defect == "nonmanifold":  # a 0.3 mm flap on one edge: three faces share it
        a, b, c = f[0]
        normal = np.cross(v[b] - v[a], v[c] - v[a])
        v = np.vstack([v, (v[a] + v[b] + v[c]) / 3 + 3e-4 * normal / np.linalg.norm(normal)])
        f = np.vstack([f, [[a, b, len(v) - 1]]])
    return trimesh.Trimesh(v, f, process=False)


@pytest.mark.parametrize("defect", ["holes", "crack", "duplicates_and_degenerate", "flipped", "nonmanifold"])
@pytest.mark.parametrize("name", ["mug_00", "fruit_00", "torus_00"])
def test_import_repairs_what_scans_arrive_with_and_keeps_the_surface(tmp_path: Path, name: str, defect: str) -> None:
    original = get_object(name).mesh
    path = tmp_path / f"{name}_{defect}.obj"
    broken = _scan_like(original, defect)
    assert not (broken.is_watertight and broken.is_winding_consistent) or defect == "duplicates_and_degenerate"
    broken.export(str(path))
    model = load_user_mesh(path)
    assert model.mesh.is_watertight and model.mesh.is_winding_consistent and model.volume > 0
    assert model.volume == pytest.approx(original.volume, rel=0.01)
    repair = model.repair
    assert repair.changed and repair.steps, repair
    assert repair.tolerance == pytest.approx(max(1e-3, 0.01 * max(original.extents)))
    if np.isfinite(repair.max_kept_deviation):  # holes were closed: the scan's own surface stayed put
        assert repair.max_kept_deviation <= repair.tolerance
    summary = repair.summary()
    assert summary and ("moved at most" in summary) == np.isfinite(repair.max_kept_deviation)
    # Independently of the report: the repaired surface lies on the input's but for small patches.
    pts, _ = trimesh.sample.sample_surface(model.mesh, 2000, seed=3)
    d = trimesh.proximity.closest_point(broken, pts + (original.center_mass - model.mesh.center_mass))[1]
    assert np.mean(d > repair.tolerance) <= 0.05 and repair.added_area <= 0.05 * model.mesh.area


def test_a_closed_mesh_imports_unchanged_and_says_so(tmp_path: Path) -> None:
    path = tmp_path / "fruit.obj"
    get_object("fruit_00").mesh.export(str(path))
    repair = load_user_mesh(path).repair
    assert not repair.changed and repair.summary() == "closed and consistently wound: no repair needed"
    assert (repair.open_edges, repair.nonmanifold_edges) == (0, 0)


def test_import_rejects_a_point_cloud_and_a_one_sided_shell(tmp_path: Path) -> None:
    cloud = tmp_path / "scan_points.ply"
    trimesh.PointCloud(np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3))).export(str(cloud))
    with pytest.raises(MeshImportError, match="scan_points.ply.*no triangle faces"):
        load_user_mesh(cloud)
    # A bowl as a zero-thickness sheet (the lower half of a sphere): closing it would invent a lid.
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    lower = sphere.faces[np.all(sphere.vertices[sphere.faces][:, :, 2] < 1e-9, axis=1)]
    shell = tmp_path / "shell.obj"
    trimesh.Trimesh(sphere.vertices, lower).export(str(shell))
    with pytest.raises(MeshImportError, match=r"shell.obj.*open \(\d+ boundary edges\).*too large"):
        load_user_mesh(shell)
    huge = tmp_path / "room.obj"
    trimesh.creation.box((10.0, 8.0, 3.0)).export(str(huge))
    with pytest.raises(MeshImportError, match=r"room.obj.*largest extent is 10 m"):
        load_user_mesh(huge)
    point = tmp_path / "point.obj"  # one face on one vertex: an error that says so, not a ZeroDivisionError
    point.write_text("v 0 0 0\nf 1 1 1\n")
    with pytest.raises(MeshImportError, match=r"point.obj.*degenerate"):
        load_user_mesh(point)


def _slab(thickness: float, tilt_deg: float = 0.0) -> trimesh.Trimesh:
    """A slab 12 cm wide and 9 cm tall, `thickness` thick along y, standing on its edge, tilted about x."""
    slab = trimesh.creation.box(extents=[0.12, thickness, 0.09])
    slab.apply_transform(trimesh.transformations.rotation_matrix(np.radians(tilt_deg), [1.0, 0.0, 0.0]))
    return slab


def test_resting_turn_keeps_a_stable_file_orientation_and_levels_a_slight_tilt() -> None:
    upright = resting_turn(trimesh.creation.cylinder(radius=0.03, height=0.1, sections=32))
    assert upright.angle == 0.0 and not upright.toppled
    assert upright.tip_angle == pytest.approx(np.arctan2(0.03 * np.cos(np.pi / 32), 0.05), abs=1e-9)
    thick = resting_turn(_slab(0.03))  # 1.5 cm each side of a 4.5 cm high centre of mass: tips at 18 deg
    assert thick.angle == 0.0 and thick.tip_angle == pytest.approx(np.arctan2(0.015, 0.045))
    levelled = resting_turn(_slab(0.03, tilt_deg=2.0))
    assert levelled.angle == pytest.approx(np.radians(2.0)) and not levelled.toppled
    np.testing.assert_allclose(levelled.R_NF @ [0.0, np.sin(np.radians(2.0)), -np.cos(np.radians(2.0))],
                               [0.0, 0.0, -1.0], atol=1e-12)


def test_resting_turn_lays_a_thin_slab_flat() -> None:
    """A 6 mm slab standing on its edge would tip over at a 3.8 deg tilt (under `MIN_TIP_ANGLE`): it is
    laid on a broad face, and so is one tilted 4 deg (its centre of mass beyond the edge); the 18
    deg-margin 3 cm slab above is not."""
    turn = resting_turn(_slab(0.006))
    assert turn.toppled and turn.angle == pytest.approx(np.pi / 2)
    assert resting_turn(_slab(0.006, tilt_deg=4.0)).angle == pytest.approx(np.radians(94.0))
    assert turn.tip_angle >= MIN_TIP_ANGLE
    np.testing.assert_allclose(np.abs(turn.R_NF @ [0.0, 1.0, 0.0]), [0.0, 0.0, 1.0], atol=1e-12)


def test_import_sets_a_toppling_mesh_down_on_a_face_it_rests_on(tmp_path: Path) -> None:
    path = tmp_path / "slab.stl"
    _slab(0.006).export(path)
    model = load_user_mesh(path)
    assert model.resting.toppled and "tips over" in model.resting.summary()
    np.testing.assert_allclose(np.sort(model.extents), [0.006, 0.09, 0.12], atol=1e-9)
    assert model.extents[2] == pytest.approx(0.006)  # lying on a broad face
    assert np.linalg.norm(model.mesh.center_mass) < 1e-12
    as_given = load_user_mesh(path, rest=False)
    assert as_given.resting is None and as_given.extents[2] == pytest.approx(0.09)
    doubled = model.scaled(2.0)
    np.testing.assert_array_equal(doubled.resting.R_NF, model.resting.R_NF)
    np.testing.assert_allclose(doubled.resting.mesh_F.extents, 2 * model.resting.mesh_F.extents, rtol=1e-12)
    # The mesh the decomposition runs on is the file's own, centred: the model's mesh turned back.
    np.testing.assert_allclose(model.resting.mesh_F.vertices @ model.resting.R_NF.T, model.mesh.vertices,
                               atol=1e-12)


def test_import_concatenates_a_multi_mesh_scene(tmp_path: Path) -> None:
    second = [(x + 2, y, z) for x, y, z in _CUBE_V]
    text = ["o first"] + [f"v {x * 0.02} {y * 0.02} {z * 0.02}" for x, y, z in _CUBE_V]
    text += [f"f {a} {b} {c}" for a, b, c in _CUBE_F]
    text += ["o second"] + [f"v {x * 0.02} {y * 0.02} {z * 0.02}" for x, y, z in second]
    text += [f"f {a + 8} {b + 8} {c + 8}" for a, b, c in _CUBE_F]
    path = tmp_path / "pair.obj"
    path.write_text("\n".join(text) + "\n")
    model = load_user_mesh(path)
    assert model.volume == pytest.approx(2 * 0.02**3)
    assert model.extents[0] == pytest.approx(0.06)


def test_import_rejects_bad_files_with_clear_messages(tmp_path: Path) -> None:
    def rejects(path: Path, pattern: str, **kwargs) -> None:
        with pytest.raises(MeshImportError, match=pattern) as info:
            load_user_mesh(path, **kwargs)
        assert path.name in str(info.value), "the message must name the file"
        assert isinstance(info.value, ValueError)

    rejects(tmp_path / "missing.obj", "file not found")
    (tmp_path / "notes.txt").write_text("v 0 0 0\n")
    rejects(tmp_path / "notes.txt", r"unsupported extension '\.txt'.*\.obj")
    (tmp_path / "empty.obj").write_text("")
    rejects(tmp_path / "empty.obj", "empty")
    (tmp_path / "comments.obj").write_text("# only a comment\nv 0 0 0\n")
    rejects(tmp_path / "comments.obj", "no triangle faces")
    (tmp_path / "garbage.ply").write_text("this is not a ply file\n")
    rejects(tmp_path / "garbage.ply", "could not be read")
    nan_vertices = [*_CUBE_V[:-1], (1, float("nan"), 1)]
    rejects(_write_obj(tmp_path / "nan.obj", nan_vertices, _CUBE_F, size=0.05), "NaN or infinite")
    # Bottom and front sides removed: one six-edge hole, a third of the box: a missing side, not a hole.
    open_box = _CUBE_F[2:4] + _CUBE_F[6:]
    rejects(_write_obj(tmp_path / "open.obj", _CUBE_V, open_box, size=0.05),
            r"open \(6 boundary edges\) and its holes are too large.*3[0-9]% of the surface \(at most 20%\)")
    rejects(_write_obj(tmp_path / "triangle.obj", _CUBE_V[:3], [(1, 2, 3)], size=0.05), "flat")
    square = [(1, 2, 3), (1, 3, 4), (1, 3, 2), (1, 4, 3)]  # both sides of a square: closed but flat
    rejects(_write_obj(tmp_path / "flat.obj", _CUBE_V[:4], square, size=0.05), "flat.*zero volume")
    big = _write_obj(tmp_path / "big.obj", _CUBE_V, _CUBE_F, size=2.0)
    rejects(big, r"largest extent is 2 m.*--scale 0\.05")
    rejects(_write_obj(tmp_path / "tiny.obj", _CUBE_V, _CUBE_F, size=0.005), r"0\.005 m.*--scale")
    accepted = load_user_mesh(big, scale=0.05)
    assert accepted.max_dimension == pytest.approx(0.1)


# --------------------------------------------------------------------------------------------------
# Drake export
# --------------------------------------------------------------------------------------------------
def _load_into_plant(sdf: Path, *, ground: bool = False, point_contact: bool = False):
    builder = DiagramBuilder()
    config = MultibodyPlantConfig(
        time_step=0.001,
        contact_model="point" if point_contact else "hydroelastic_with_fallback",
        use_sampled_output_ports=False,  # lets a test read contact results without stepping
    )
    plant, scene_graph = AddMultibodyPlant(config, builder)
    instances = Parser(plant).AddModels(str(sdf))
    if ground:
        props = ProximityProperties()
        # 1 cm slab, 1e6 Pa: a soft floor so the rigid object makes a hydroelastic contact with it.
        AddCompliantHydroelasticPropertiesForHalfSpace(0.01, 1e6, props)
        AddContactMaterial(friction=CoulombFriction(0.7, 0.7), properties=props)
        plant.RegisterCollisionGeometry(plant.world_body(), RigidTransform(), HalfSpace(), "ground", props)
    plant.Finalize()
    diagram = builder.Build()
    return diagram, plant, scene_graph, instances


@pytest.mark.parametrize("name", ["box_00", "mug_00"])
def test_written_model_parses_with_matching_mass_properties(tmp_path: Path, name: str) -> None:
    model = get_object(name)
    sdf = model.write_drake_model(tmp_path)
    assert sdf.suffix == ".sdf" and sdf.parent.parent == tmp_path
    _, plant, scene_graph, instances = _load_into_plant(sdf)
    assert len(instances) == 1 and plant.GetModelInstanceName(instances[0]) == name
    body = plant.GetBodyByName(body_name(name), instances[0])
    assert body.default_mass() == pytest.approx(model.mass, rel=1e-12)
    inertia = body.default_rotational_inertia().CopyToFullMatrix3()
    np.testing.assert_allclose(inertia, model.inertia, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(body.default_com(), np.zeros(3), atol=1e-15)
    inspector = scene_graph.model_inspector()
    (geometry,) = plant.GetCollisionGeometriesForBody(body)
    assert isinstance(inspector.GetShape(geometry), Mesh)
    props = inspector.GetProximityProperties(geometry)
    assert props.HasProperty("hydroelastic", "compliance_type")
    friction = props.GetProperty("material", "coulomb_friction")
    assert friction.dynamic_friction() == pytest.approx(model.friction)
    assert len(plant.GetVisualGeometriesForBody(body)) == 1


def test_convex_modes_declare_convex_pieces(tmp_path: Path) -> None:
    model = get_object("lblock_01")
    hull_sdf = model.write_drake_model(tmp_path, collision="convex_hull", hydroelastic=False)
    _, plant, scene_graph, _ = _load_into_plant(hull_sdf, point_contact=True)
    inspector = scene_graph.model_inspector()
    (geometry,) = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name(model.name)))
    assert isinstance(inspector.GetShape(geometry), Convex)
    assert not inspector.GetProximityProperties(geometry).HasProperty("hydroelastic", "compliance_type")

    # CoACD on an L-shaped block is quick (~0.2 s): it must split the L into several convex parts.
    pieces_sdf = model.write_drake_model(tmp_path, collision="convex_decomposition")
    _, plant, scene_graph, _ = _load_into_plant(pieces_sdf)
    inspector = scene_graph.model_inspector()
    geometries = plant.GetCollisionGeometriesForBody(plant.GetBodyByName(body_name(model.name)))
    assert len(geometries) >= 2
    for geometry in geometries:
        assert isinstance(inspector.GetShape(geometry), Convex)
        assert inspector.GetProximityProperties(geometry).HasProperty("hydroelastic", "compliance_type")


def test_rigid_hydroelastic_mesh_touches_a_compliant_floor(tmp_path: Path) -> None:
    model = get_object("cylinder_00")
    diagram, plant, _, _ = _load_into_plant(model.write_drake_model(tmp_path), ground=True)
    context = diagram.CreateDefaultContext()
    plant_context = plant.GetMyMutableContextFromRoot(context)
    body = plant.GetBodyByName(body_name(model.name))
    # 1 mm into the floor: the resting height is -bottom_z above the table top (z = 0).
    plant.SetFreeBodyPose(plant_context, body, RigidTransform([0.0, 0.0, -model.bottom_z - 0.001]))
    results = plant.get_contact_results_output_port().Eval(plant_context)
    assert results.num_hydroelastic_contacts() == 1
    assert results.num_point_pair_contacts() == 0


def test_writing_is_cached_and_deterministic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = get_object("fruit_00")
    first = model.write_drake_model(tmp_path / "a")
    again = get_object("fruit_00").write_drake_model(tmp_path / "b")
    assert first.parent.name == again.parent.name, "the content hash names the folder"
    for file in first.parent.iterdir():
        assert file.read_bytes() == (again.parent / file.name).read_bytes(), file.name
    # A second write of the same content must not regenerate anything.
    def fail(*args, **kwargs):
        raise AssertionError("cached model was regenerated")

    monkeypatch.setattr(drake_export, "_collision_meshes", fail)
    assert model.write_drake_model(tmp_path / "a") == first
    monkeypatch.undo()
    other = model.write_drake_model(tmp_path / "a", hydroelastic=False)
    assert other != first and len(list((tmp_path / "a").iterdir())) == 2


def test_decimation_bounds_collision_faces(tmp_path: Path) -> None:
    model = get_object("torus_00")
    assert len(model.mesh.faces) > 300
    sdf = model.write_drake_model(tmp_path, max_collision_faces=300)
    collision = trimesh.load(sdf.parent / "collision.obj", process=True)
    visual = trimesh.load(sdf.parent / "visual.obj", process=True)
    assert len(collision.faces) <= 300 and collision.is_watertight
    assert len(visual.faces) == len(model.mesh.faces)
    assert collision.volume == pytest.approx(model.volume, rel=0.1)
    _load_into_plant(sdf)  # the decimated mesh is still a valid Drake mesh


def test_decimation_falls_back_to_the_full_mesh(tmp_path: Path) -> None:
    mesh = get_object("tool_00").mesh  # 208 faces of thin features: 20 faces cannot stay closed
    with pytest.warns(RuntimeWarning, match="watertight"):
        result, ok = drake_export.decimate_watertight(mesh, 20)
    assert not ok and result is mesh


def test_decomposition_pieces_the_grid_collapses_are_dropped() -> None:
    """A CoACD piece smaller than the 0.2 mm snapping grid collapses to a point or a segment, which qhull
    cannot hull (a pybullet_data random mesh stopped its station build this way); it is dropped like a
    sliver, the solid pieces stay."""
    cube = trimesh.creation.box((0.03, 0.03, 0.03)).vertices
    speck = np.array([[0.0, 0.0, 0.0], [5e-5, 0.0, 0.0], [0.0, 5e-5, 0.0], [0.0, 0.0, 5e-5]]) + 0.05
    flat = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [0.0, 0.01, 0.0], [0.01, 0.01, 5e-5]]) - 0.05
    pieces = drake_export.solid_pieces([cube, speck, flat])
    assert len(pieces) == 1 and pieces[0].volume == pytest.approx(0.03**3, rel=0.05)


def test_export_errors_are_clear(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = get_object("box_01")
    with pytest.raises(ValueError, match="collision must be one of"):
        model.write_drake_model(tmp_path, collision="voxels")  # type: ignore[arg-type]
    monkeypatch.setitem(sys.modules, "coacd", None)  # makes `import coacd` fail
    with pytest.raises(MissingDependencyError, match="pip install coacd"):
        model.write_drake_model(tmp_path, collision="convex_decomposition")


def test_a_coacd_crash_is_a_clear_error_and_the_station_falls_back_to_the_hull(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """CoACD runs in a child process: a segfault there (seen on a pybullet mesh) is an error, not a crash."""
    crash = (sys.executable, "-c", "import ctypes, sys; ctypes.string_at(0)")  # SIGSEGV in the child
    monkeypatch.setattr(drake_export, "COACD_CHILD_COMMAND", crash)
    model = get_object("torus_00")
    with pytest.raises(drake_export.ConvexDecompositionError, match="killed by signal 11"):
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")

    from adadex_drake.config.scenario import Scenario
    from adadex_drake.diagrams.station import MakeGraspStation

    monkeypatch.setenv("ADADEX_CACHE", str(tmp_path / "cache"))
    with pytest.warns(RuntimeWarning, match="using its convex hull"):
        station = MakeGraspStation(Scenario(object="torus_00", contact="point").validate())
    assert len(station.plant.GetCollisionGeometriesForBody(station.object_body)) == 1


def test_a_coacd_crash_is_recorded_so_the_next_build_does_not_rerun_it(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = get_object("torus_00")
    monkeypatch.setattr(drake_export, "COACD_CHILD_COMMAND",
                        (sys.executable, "-c", "import ctypes; ctypes.string_at(0)"))
    with pytest.raises(drake_export.ConvexDecompositionError, match="killed by signal 11"):
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")
    # A child that would now "succeed" without output is not run: the recorded crash is raised.
    monkeypatch.setattr(drake_export, "COACD_CHILD_COMMAND", (sys.executable, "-c", "pass"))
    with pytest.raises(drake_export.ConvexDecompositionError, match="signal 11.*recorded in .*delete it"):
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")
    (failure,) = tmp_path.glob("*.failed")
    failure.unlink()
    with pytest.raises(drake_export.ConvexDecompositionError, match="exited 0"):
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")


def test_a_turned_mesh_is_decomposed_into_pieces_in_its_resting_frame(tmp_path: Path) -> None:
    """CoACD runs in the file's axes; the pieces come back turned with the mesh (the object frame O)."""
    pytest.importorskip("coacd")
    upright = trimesh.creation.box(extents=[0.02, 0.03, 0.08],
                                   transform=trimesh.transformations.translation_matrix([0.03, 0.0, 0.045]))
    ell = trimesh.boolean.union([trimesh.creation.box(extents=[0.08, 0.03, 0.02]), upright])  # an L, 8 x 9.5 cm
    ell.apply_transform(trimesh.transformations.rotation_matrix(np.radians(60.0), [1.0, 0.0, 0.0]))
    path = tmp_path / "ell.stl"
    ell.export(path)
    model = load_user_mesh(path)
    assert model.resting.angle > np.radians(20.0)
    pieces = drake_export._collision_meshes(model, "convex_decomposition", 800, drake_export.DEFAULT_DECOMPOSITION)
    vertices = np.concatenate([p.vertices for p in pieces])
    lo, hi = model.mesh.bounds
    assert np.all(vertices >= lo - 2e-3) and np.all(vertices <= hi + 2e-3)
    assert vertices[:, 2].min() == pytest.approx(lo[2], abs=1e-3)  # the pieces stand where the mesh does
    assert sum(p.volume for p in pieces) == pytest.approx(model.volume, rel=0.15)


def test_a_coacd_run_past_its_time_limit_is_recorded_and_the_child_stopped(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    model = get_object("torus_00")
    monkeypatch.setattr(drake_export, "COACD_CHILD_COMMAND", (sys.executable, "-c", "import time; time.sleep(60)"))
    monkeypatch.setattr(drake_export, "COACD_TIME_LIMIT_S", 0.5)
    with pytest.raises(drake_export.ConvexDecompositionError, match="ran past its 0.5 s limit") as raised:
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")
    assert raised.value.deterministic and len(list(tmp_path.glob("*.failed"))) == 1


def test_a_coacd_child_stopped_from_outside_is_not_recorded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A SIGTERM (a user's kill, a job's stop) says nothing about the mesh: the next build runs CoACD again."""
    model = get_object("torus_00")
    monkeypatch.setattr(drake_export, "COACD_CHILD_COMMAND",
                        (sys.executable, "-c", "import os, signal; os.kill(os.getpid(), signal.SIGTERM)"))
    with pytest.raises(drake_export.ConvexDecompositionError, match="killed by signal 15") as raised:
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")
    assert not raised.value.deterministic and not list(tmp_path.glob("*.failed"))


def test_the_coacd_child_runs_under_a_memory_cap_and_a_run_past_it_is_recorded(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """CoACD once grew to 19.5 GB on a pybullet mesh: the child's address space is capped (RLIMIT_AS)."""
    pytest.importorskip("coacd")
    model = get_object("torus_00")
    # The real child decomposes the torus (~120 MB resident) well inside a 1 GiB cap...
    monkeypatch.setattr(drake_export, "COACD_MEMORY_LIMIT_BYTES", 1024**3)
    assert len(drake_export.convex_decomposition(model.mesh)) > 1
    # ...and at 200 MB its allocations fail: a clear error, recorded like a crash, the caller unharmed.
    monkeypatch.setattr(drake_export, "COACD_MEMORY_LIMIT_BYTES", 200 * 1024**2)
    with pytest.raises(drake_export.ConvexDecompositionError, match="exited 1") as raised:
        model.write_drake_model(tmp_path, collision="convex_decomposition", hydroelastic="compliant")
    assert raised.value.deterministic and len(list(tmp_path.glob("*.failed"))) == 1


def test_simulate_lists_the_splits_then_the_training_extras(capsys: pytest.CaptureFixture) -> None:
    from adadex_drake.simulate import main

    assert main(["--list-objects"]) == 0
    rows = [line.split("\t") for line in capsys.readouterr().out.splitlines()]
    assert [r[2] for r in rows] == [e.name for e in list_objects()] + [e.name for e in list_training_extras()]
    assert {r[0] for r in rows[50:]} == {TRAIN_EXTRA_SPLIT}
