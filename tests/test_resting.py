"""Objects rest on the table under both contact models: nothing sinks, hops or keeps moving (issue 18).

For one object of every registry category and an imported non-convex mesh, the station is built with the
hand 0.6 m above the table, the object is put down 0.5 mm above it, and the plant runs for 1.5 s. From
0.5 s on, the lowest point of the object's collision geometry stays within 2 mm of the table top and the
object's frame within 2 mm of its resting height. Before the object was made compliant (a rigid mesh or
rigid convex pieces on the rigid table, one point contact per pair), a tool sank 20-24 mm and turned
over, a torus 11 mm, an L-block 17 mm and a small box 6 mm in 1 s.
"""

from pathlib import Path

import numpy as np
import pytest
import trimesh
from pydrake.systems.analysis import Simulator

from adadex_drake.config.scenario import Scenario
from adadex_drake.diagrams.station import MakeGraspStation
from adadex_drake.hand.state import HandState
from adadex_drake.objects.registry import list_objects

TOLERANCE = 2e-3  # m

CATEGORY_OBJECTS = sorted({e.category: e.name for e in reversed(list_objects())}.values())
LYING_OBJECTS = ["bottle_x03"]  # a training extra on its side: it rests on a line, and may roll


def _ring_mesh(path: Path) -> str:
    """A non-convex mesh file a user could import: a flat ring 8 cm across, 1.5 cm tall (metres)."""
    trimesh.creation.annulus(r_min=0.025, r_max=0.04, height=0.015).export(path)
    return str(path)


def _settle(object_spec: str, contact: str, object_collision: str = "auto") -> tuple[np.ndarray, np.ndarray, float]:
    """(lowest collision point's z, object frame z, m) at 10 ms samples over [0.5, 1.5] s, and the table's
    top z."""
    scenario = Scenario(object=object_spec, contact=contact, object_collision=object_collision).validate()
    station = MakeGraspStation(scenario)
    context = station.CreateDefaultContext()
    plant_context = station.plant_context(context)
    station.place_object(context, np.random.default_rng(0))
    hand = station.hand.get_hand_state(plant_context)
    station.hand.set_hand_state(plant_context, HandState([0.0, 0.0, 0.6], hand.q, hand.j))
    station.set_root_chart(context, station.hand.root_chart(plant_context))
    hold = np.array(station.GetOutputPort("hand.state_estimated").Eval(context))
    station.GetInputPort("hand.desired_state").FixValue(context, hold)

    vertices_O = _collision_vertices_O(station)
    simulator = Simulator(station, context)
    lowest, frame_z = [], []
    for t in np.arange(0.5, 1.5 + 1e-9, 0.01):
        simulator.AdvanceTo(t)
        X_WO = station.object_pose(context)
        lowest.append(float(np.min(X_WO.multiply(vertices_O.T)[2])))
        frame_z.append(float(X_WO.translation()[2]))
    return np.array(lowest), np.array(frame_z), scenario.table.top_z


def _collision_vertices_O(station) -> np.ndarray:
    """(N, 3) vertices of the object's convex collision shapes' hulls, in the object frame O, m."""
    plant, inspector = station.plant, station.scene_graph.model_inspector()
    points = []
    for geometry_id in plant.GetCollisionGeometriesForBody(station.object_body):
        shape = inspector.GetShape(geometry_id)
        hull = shape.GetConvexHull()  # in the geometry frame G, scaled; a Mesh: its hull (same lowest point)
        p_GV = np.array([hull.vertex(i) for i in range(hull.num_vertices())])
        points.append(inspector.GetPoseInFrame(geometry_id).multiply(p_GV.T).T)
    return np.concatenate(points)


@pytest.mark.parametrize("contact", ["point", "hydroelastic"])
@pytest.mark.parametrize("object_name", CATEGORY_OBJECTS + LYING_OBJECTS)
def test_registry_objects_rest_on_the_table(object_name: str, contact: str) -> None:
    lowest, frame_z, top_z = _settle(object_name, contact)
    print(f"\n{object_name} {contact}: lowest point {1000 * (lowest.min() - top_z):+.2f} to "
          f"{1000 * (lowest.max() - top_z):+.2f} mm, frame z range {1000 * np.ptp(frame_z):.2f} mm")
    assert np.all(np.abs(lowest - top_z) <= TOLERANCE), f"{object_name} sinks or hops under {contact}"
    assert np.ptp(frame_z) <= TOLERANCE, f"{object_name} keeps moving under {contact}"


@pytest.mark.parametrize("contact", ["point", "hydroelastic"])
def test_an_imported_non_convex_mesh_rests_on_the_table(tmp_path: Path, contact: str) -> None:
    spec = _ring_mesh(tmp_path / "ring.obj")
    lowest, frame_z, top_z = _settle(spec, contact)
    assert np.all(np.abs(lowest - top_z) <= TOLERANCE)
    assert np.ptp(frame_z) <= TOLERANCE


def test_an_imported_slab_standing_on_its_edge_is_set_down_flat_and_rests(tmp_path: Path) -> None:
    """A 6 mm slab 9 cm tall, tilted 4 deg on its edge: as the file has it (``rest=False``), its centre of
    mass is beyond the edge and it falls flat within 0.5 s (measured: its frame 4.2 cm lower), after the
    cameras saw it standing; the importer lays it on a broad face (`resting_face`), where it rests."""
    path = tmp_path / "slab.stl"
    slab = trimesh.creation.box(extents=[0.12, 0.006, 0.09])
    slab.apply_transform(trimesh.transformations.rotation_matrix(np.radians(4.0), [1.0, 0.0, 0.0]))
    slab.export(path)
    lowest, frame_z, top_z = _settle(str(path), "point")
    assert np.all(np.abs(lowest - top_z) <= TOLERANCE)
    assert np.ptp(frame_z) <= TOLERANCE
    assert frame_z[-1] - top_z == pytest.approx(0.003, abs=TOLERANCE)


def test_categories_cover_the_registry() -> None:
    assert {e.category for e in list_objects()} == {name.split("_")[0] for name in CATEGORY_OBJECTS}


def test_a_rigid_tool_mesh_sinks_so_the_check_can_fail() -> None:
    """The old geometry (a rigid hydroelastic mesh on the rigid table: one point contact) fails the check."""
    lowest, _, top_z = _settle("tool_00", "hydroelastic", object_collision="mesh")
    assert lowest.min() - top_z < -5e-3
