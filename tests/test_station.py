"""The grasp station and a full episode, diagram-based."""

import numpy as np
import pytest
from pydrake.common.eigen_geometry import AngleAxis
from pydrake.math import RollPitchYaw, RotationMatrix
from pydrake.systems.framework import LeafSystem

from adadex_drake.config.scenario import load_scenario
from adadex_drake.diagrams.pipeline import MakeGraspPipeline
from adadex_drake.diagrams.station import MakeGraspStation
from adadex_drake.eval.episode import PARK_POSITION_W, run_episode
from adadex_drake.eval.success import off_table_reason
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer
from adadex_drake.planning.reach_planner import ReachPlanner

STATION_PORTS_OUT = ["hand.state_estimated", "hand.velocity_estimated", "tactile.force", "tactile.intensity",
                     "tactile.in_contact", "tactile.contact_points_W", "tactile.patch", "object.point_cloud"]


def _scenario(**kw):
    s = load_scenario(data="{}")
    s.contact = kw.pop("contact", "point")  # point contact keeps the suite fast
    for k, v in kw.items():
        setattr(s, k, v)
    return s.validate()


def test_default_scenario_file_loads():
    s = load_scenario()
    assert s.object == "box_00" and s.plant.contact_model == "hydroelastic_with_fallback"
    with pytest.raises(ValueError, match="contact"):
        load_scenario(data="contact: soft")


def test_station_exports_the_documented_ports():
    station = MakeGraspStation(_scenario())
    assert station.GetInputPort("hand.desired_state").size() == STATE_DIM
    for name in STATION_PORTS_OUT:
        assert station.HasOutputPort(name), name
    assert station.plant.num_positions() == 28 + 7


def _hydroelastic_links(station) -> dict[str, bool]:
    """Hand link name -> whether its collision geometry carries hydroelastic properties; plus "object"."""
    plant, inspector = station.plant, station.scene_graph.model_inspector()

    def compliant(body) -> bool:
        return all(inspector.GetProximityProperties(g).HasProperty("hydroelastic", "compliance_type")
                   for g in plant.GetCollisionGeometriesForBody(body))

    bodies = {link.name: plant.GetBodyByName(link.name, station.hand.instance) for link in station.hand.spec.links}
    links = {name: compliant(body) for name, body in bodies.items() if plant.GetCollisionGeometriesForBody(body)}
    links["object"] = compliant(station.object_body)
    return links


@pytest.mark.parametrize("contact, hand_skin, expected", [
    ("point", "all", "none"), ("hydroelastic", "all", "all"), ("hydroelastic", "pads", "pads")])
def test_contact_model_decides_which_hand_links_are_hydroelastic(contact, hand_skin, expected):
    scenario = load_scenario(data=f"contact: {contact}\nhand_skin: {hand_skin}\n")
    station = MakeGraspStation(scenario)
    links = _hydroelastic_links(station)
    assert links.pop("object"), "the object is compliant under every contact model (it rests on the table)"
    pads = {pad.link for pad in station.hand.spec.pads}
    want = {"none": set(), "all": set(links), "pads": pads}[expected]
    assert {name for name, hydro in links.items() if hydro} == want
    assert station.plant.get_contact_model().name == "kHydroelasticWithFallback"


def test_desired_state_holds_the_hand_where_commanded():
    station = MakeGraspStation(_scenario())
    from pydrake.systems.analysis import Simulator

    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    station.place_object(ctx, np.random.default_rng(0))
    s = HandState([0.1, 0.3, 0.3], [0.9, 0.1, 0.3, 0.2], np.full(22, 0.2)).clamped()
    station.hand.set_hand_state(station.plant_context(ctx), s)
    station.set_root_chart(ctx, s.X_AP())
    target = HandState(s.p + [0.02, 0.0, -0.03], s.q, s.j)
    station.GetInputPort("hand.desired_state").FixValue(ctx, target.to_vector())
    sim.AdvanceTo(0.5)
    out = HandState.from_vector(station.GetOutputPort("hand.state_estimated").Eval(ctx))
    np.testing.assert_allclose(out.p, target.p, atol=2e-3)


def test_a_half_turn_of_the_palm_stays_inside_the_recentred_root_chart():
    """A re-grasp with the thumb on the other side turns the palm ~180 deg: in the chart centred on the grasp
    it leaves (80 deg of pitch) the command raises; after `recentre_chart_for_regrasp` the commanded geodesic
    stays inside the chart and the simulated hand arrives at the new orientation."""
    from pydrake.systems.analysis import Simulator

    from adadex_drake.eval.episode import recentre_chart_for_regrasp
    from adadex_drake.hand.state import quat_geodesic_angle
    from adadex_drake.planning.interpolation import interpolate
    station = MakeGraspStation(_scenario())
    sim = Simulator(station)
    ctx = sim.get_mutable_context()
    station.place_object(ctx, np.random.default_rng(0))
    start = HandState([0.0, 0.0, 0.35], RollPitchYaw(0.3, 0.2, 0.1).ToQuaternion().wxyz(), np.zeros(22))
    # About the palm normal (its y axis, the chart's pitch axis): the thumb to the other side of the object.
    turn = RotationMatrix(AngleAxis(np.deg2rad(175.0), np.array([0.05, 1.0, 0.05]) / np.sqrt(1.005)))
    end = HandState(start.p, (start.X_AP().rotation() @ turn).ToQuaternion().wxyz(), start.j)
    station.hand.set_hand_state(station.plant_context(ctx), start)
    station.set_root_chart(ctx, start.X_AP())
    desired = station.GetInputPort("hand.desired_state")
    desired.FixValue(ctx, interpolate(start, end, 0.5).to_vector())
    converter = station.desired_to_plant
    with pytest.raises(Exception, match="re-centre"):  # the converter reads the command in the chart
        converter.get_plant_desired_state_output_port().Eval(station.GetSubsystemContext(converter, ctx))
    recentre_chart_for_regrasp(station, ctx, end)
    assert quat_geodesic_angle(station.hand.get_hand_state(station.plant_context(ctx)).q, start.q) < 1e-9
    for k, u in enumerate(np.linspace(0.0, 1.0, 21)):
        desired.FixValue(ctx, interpolate(start, end, u).to_vector())
        sim.AdvanceTo(0.05 * (k + 1))
    sim.AdvanceTo(ctx.get_time() + 0.5)
    out = HandState.from_vector(station.GetOutputPort("hand.state_estimated").Eval(ctx))
    assert quat_geodesic_angle(out.q, end.q) < np.deg2rad(3.0)
    np.testing.assert_allclose(out.p, end.p, atol=5e-3)


def test_ik_pregrasp_is_collision_free_against_the_true_object():
    station = MakeGraspStation(_scenario())
    ctx = station.CreateDefaultContext()
    station.place_object(ctx, np.random.default_rng(1))
    pc = station.plant_context(ctx)
    station.hand.set_hand_state(pc, HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22)))
    xyz = station.GetOutputPort("object.point_cloud").Eval(ctx).xyzs().T
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(xyz)
    plan = ReachPlanner(xyz, 0.0).plan(grasp)
    assert plan.min_clearance >= 0.0075
    # Check with the simulated scene's real geometry, not the planner's hull.
    station.hand.set_hand_state(pc, plan.pregrasp)
    sg_ctx = station.GetSubsystemContext(station.scene_graph, ctx)
    query = station.scene_graph.get_query_output_port().Eval(sg_ctx)
    hand_geoms = {g for b in station.plant.GetBodyIndices(station.hand.instance)
                  for g in station.plant.GetCollisionGeometriesForBody(station.plant.get_body(b))}
    distances = [p.distance for p in query.ComputeSignedDistancePairwiseClosestPoints(0.1)
                 if (p.id_A in hand_geoms) != (p.id_B in hand_geoms)]
    assert distances, "no hand-object pair within 0.1 m: the pre-grasp is not next to the object"
    assert min(distances) > 0.0, min(distances)


def test_full_episode_on_a_box_succeeds():
    result = run_episode(_scenario(object="box_00", seed=0), log=lambda *a: None)
    assert result.success, result.reason
    stages = [s for s, _ in result.timeline]
    assert stages == ["reach", "approach", "close", "settle", "pre_lift", "lift", "hold", "done"]
    assert result.object_rise > 0.16
    # The grasp is held by touch: the thumb pad presses. (Since the object is compliant and rests on a patch,
    # this scene's fingers hold the box with their middle links, not their distal pads, at the pre-lift.)
    assert result.tactile_force[4] > 1.0


class _AirGrasp(LeafSystem):
    """A proposer that aims the heuristic grasp 15 cm beside the object: the hand closes on air."""

    def __init__(self):
        super().__init__()
        from pydrake.common.value import AbstractValue
        from pydrake.perception import PointCloud

        self._proposer = HeuristicGraspProposer(table_top_z=0.0)
        self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
        self.DeclareVectorOutputPort("target_grasp", STATE_DIM, self._calc)

    def _calc(self, context, output):
        xyz = self.get_input_port(0).Eval(context).xyzs().T
        s = self._proposer.propose(xyz)
        output.SetFromVector(HandState(s.p + [0.0, -0.15, 0.0], s.q, s.j).to_vector())


def test_episode_closing_on_air_fails():
    scenario = _scenario(object="box_00", seed=0)
    pipeline = MakeGraspPipeline(scenario, proposer=_AirGrasp())
    result = run_episode(scenario, pipeline=pipeline, log=lambda *a: None)
    assert not result.success
    assert "not lifted" in result.reason
    assert np.all(result.tactile_force < 0.01)


class _FixedGrasp(LeafSystem):
    """A proposer that ignores the cloud and aims a fixed open-hand grasp above the table centre."""

    def __init__(self):
        super().__init__()
        from pydrake.common.value import AbstractValue
        from pydrake.perception import PointCloud

        self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
        self.DeclareVectorOutputPort("target_grasp", STATE_DIM, lambda c, o: o.SetFromVector(
            HandState([0.0, 0.0, 0.15], [1.0, 0.0, 0.0, 0.0], np.zeros(22)).to_vector()))


def test_an_object_under_the_table_ends_the_episode_at_once_as_a_failure():
    # An object that tunnelled through the table (point contact, a hard squeeze) falls without end until
    # its state is NaN; the episode must stop at the first step with the reason, not raise later.
    from pydrake.math import RigidTransform

    scenario = _scenario(object="box_00", seed=0)
    pipeline = MakeGraspPipeline(scenario, proposer=_FixedGrasp())
    station = pipeline.station

    def under_the_table(station_context, rng):
        X_WO = RigidTransform([0.0, 0.0, scenario.table.top_z - scenario.table.size[2] - 0.2])
        station.plant.SetFreeBodyPose(station.plant_context(station_context), station.object_body, X_WO)
        return X_WO

    station.place_object = under_the_table
    result = run_episode(scenario, pipeline=pipeline, log=lambda *a: None)
    assert not result.success and result.reason.startswith("object pushed through the table"), result.reason
    assert result.sim_time < 0.11  # the first 0.05 s step
    size = scenario.table.size  # 0.8 x 0.8 m, 5 cm thick, top at z = 0
    assert off_table_reason([0.0, 0.0, -0.049], size, 0.0, 1.0) == ""  # sunk into the slab, not yet below it
    assert off_table_reason([0.5, 0.0, -0.2], size, 0.0, 1.0) == "object fell off the table at 1.00 s"


def test_an_ejected_object_ends_the_episode_as_a_failure_before_its_state_is_nan():
    # A contact blow-up (seen once in 156 development trials of a re-grasping method: 0.3 -> 16 m/s in
    # 50 ms, NaN 15 ms later) must end the trial with its reason, not an exception from SceneGraph.
    from pydrake.multibody.math import SpatialVelocity

    from adadex_drake.eval.success import ejected_reason
    scenario = _scenario(object="box_00", seed=0)
    pipeline = MakeGraspPipeline(scenario, proposer=_FixedGrasp())
    station = pipeline.station
    place = station.place_object

    def thrown(station_context, rng):
        X_WO = place(station_context, rng)
        station.plant.SetFreeBodySpatialVelocity(station.object_body, SpatialVelocity([0.0, 0.0, 0.0],
                                                 [0.0, 0.0, 12.0]), station.plant_context(station_context))
        return X_WO

    station.place_object = thrown
    result = run_episode(scenario, pipeline=pipeline, log=lambda *a: None)
    assert not result.success and result.reason.startswith("object ejected at 0.05 s"), result.reason
    assert ejected_reason(SpatialVelocity([0.0, 0.0, 30.0], [0.0, 0.0, -2.0]), 1.0) == ""  # a tumbling drop
    assert "blew up" in ejected_reason(SpatialVelocity([0.0, 250.0, 0.0], [0.0, 0.0, 0.0]), 1.0)


@pytest.mark.slow
def test_push_test_pushes_the_held_object():
    from adadex_drake.eval.episode import SuccessCriteria

    scenario = _scenario(object="box_00", seed=0)
    ok = run_episode(scenario, push_test=True, log=lambda *a: None)
    assert ok.success, ok.reason
    # With a 0.1 mm tolerance the same 1 g pushes must register as giving way.
    strict = run_episode(scenario, push_test=True, criteria=SuccessCriteria(push_max_displacement=1e-4),
                         log=lambda *a: None)
    assert not strict.success and strict.reason.startswith("push test")


def test_pad_spheres_give_each_fingertip_several_contact_points_at_the_capsules_stiffness():
    assert load_scenario().point_pad_spheres == 3  # the default
    plain, spheres = MakeGraspStation(_scenario(point_pad_spheres=0)), MakeGraspStation(_scenario())
    from pydrake.geometry import Capsule, Sphere

    from adadex_drake.systems.tactile_sensor import pad_geometry_map

    def geometries(station, link):
        inspector = station.scene_graph.model_inspector()
        body = station.plant.GetBodyByName(link, station.hand.instance)
        return [(inspector.GetShape(g), inspector.GetPoseInFrame(g),
                 inspector.GetProximityProperties(g).GetProperty("material", "point_contact_stiffness"), g)
                for g in station.plant.GetCollisionGeometriesForBody(body)]

    pads = pad_geometry_map(spheres.plant, spheres.hand)
    for pad in spheres.hand.spec.pads:
        before, after = geometries(plain, pad.link), geometries(spheres, pad.link)
        if not isinstance(before[0][0], Capsule):  # the palm's box is left as it is
            assert len(after) == len(before)
            continue
        (capsule, X_BG, k, _), = before
        added = [(shape, X, kk, g) for shape, X, kk, g in after if isinstance(shape, Sphere)]
        assert len(after) == 4 and len(added) == 3
        assert sum(kk for _, _, kk, _ in after) == pytest.approx(k)  # a pad lying flat is as stiff as before
        centres_G = np.array([(X_BG.inverse() @ X).translation() for _, X, _, _ in added])
        np.testing.assert_allclose(centres_G[:, :2], 0.0, atol=1e-12)  # on the capsule's axis
        np.testing.assert_allclose(sorted(centres_G[:, 2]), [-capsule.length() / 2, 0.0, capsule.length() / 2])
        assert all(shape.radius() == capsule.radius() for shape, _, _, _ in added)
        assert all(pads[g] == pad.pad_id for _, _, _, g in after)  # the tactile sensor reads them as the pad
    with pytest.raises(ValueError, match="point_pad_spheres must be 0 or >= 2"):
        _scenario(point_pad_spheres=1)
    # Under hydroelastic contact the compliant pads touch through patches: no spheres are added.
    hydro = MakeGraspStation(_scenario(contact="hydroelastic"))
    assert all(not isinstance(shape, Sphere) for pad in hydro.hand.spec.pads
               for shape, _, _, _ in geometries(hydro, pad.link))


@pytest.mark.parametrize("name, fields", [("pad_spheres.yaml", {"contact": "point"}),
                                          ("capsule_pads.yaml", {"point_pad_spheres": 0})])
def test_the_pad_scenario_files_are_the_default_one_with_their_fields(name, fields):
    from pathlib import Path

    from pydrake.common.yaml import yaml_dump_typed

    import adadex_drake

    shipped = load_scenario(filename=Path(adadex_drake.__file__).parent / "assets/scenarios" / name)
    default = load_scenario()
    for key, value in fields.items():
        setattr(default, key, value)
    assert yaml_dump_typed(shipped) == yaml_dump_typed(default)
