"""The first grasp decoded from a contact map: the contact IK, the map decoder, the ranked proposer and its
LeafSystem (a diagram with fixed inputs; two contexts)."""

import numpy as np
import pytest
import trimesh
from pydrake.math import RotationMatrix
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.hand.spec import NUM_PADS
from adadex_drake.hand.state import HandState
from adadex_drake.objects import get_object
from adadex_drake.planning.cloud_sdf import CloudSDF
from adadex_drake.planning.contact_ik import ContactIK, ContactIKError
from adadex_drake.planning.heuristic_proposer import HeuristicConfig, HeuristicGraspProposer, grasp_centre
from adadex_drake.planning.map_decoder import ContactMapDecoder, MapDecoderConfig, map_around_grasp
from adadex_drake.planning.map_grasp import MapGraspConfig, MapGraspProposer
from adadex_drake.systems.map_grasp_decoder import MapGraspDecoderSystem
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy

TABLE_Z = 0.0


@pytest.fixture(scope="module")
def scene():
    """A box's surface cloud resting on the table (W, m), the heuristic's grasp on it and its pad positions."""
    mesh = get_object("box_01").mesh
    pts, _ = trimesh.sample.sample_surface_even(mesh, 1024, seed=0)
    pts = pts[pts[:, 2] > mesh.bounds[0, 2] + 1e-3] - [0.0, 0.0, mesh.bounds[0, 2]]  # the camera sees no bottom
    heuristic = HeuristicGraspProposer(table_top_z=TABLE_Z)
    grasp = heuristic.propose(pts)
    ik = ContactIK()
    ik.kin.set_state(grasp)
    return pts, grasp, ik.kin.pad_positions()


def _perturbed(s: HandState, dp, angle) -> HandState:
    R = RotationMatrix.MakeZRotation(angle) @ s.X_AP().rotation()
    q = R.ToQuaternion()
    return HandState(s.p + np.asarray(dp), [q.w(), q.x(), q.y(), q.z()], s.j)


def _one_hot_map(pts, pads, radius=0.01):
    """Labels: each point within `radius` of pad k (1..5) gets k."""
    labels = np.zeros(len(pts), np.int64)
    for k in range(1, NUM_PADS):
        labels[np.linalg.norm(pts - pads[k - 1], axis=1) < radius] = k
    return labels


def test_contact_ik_puts_the_pads_on_moved_targets_and_refuses_the_unreachable(scene):
    pts, grasp, pads = scene
    ik = ContactIK()
    targets = {k: pads[k - 1] + [0.0, 0.0, -0.01] for k in (1, 2, 3, 5)}  # every contact 1 cm lower
    s = ik.solve(targets, grasp.X_AP().rotation(), grasp)
    ik.kin.set_state(s)
    reached = ik.kin.pad_positions()
    for k, p in targets.items():
        assert np.abs(reached[k - 1] - p).max() <= ik.config.pad_tolerance + 1e-4
    angle = (grasp.X_AP().rotation().inverse() @ s.X_AP().rotation()).ToAngleAxis().angle()
    assert angle <= ik.config.orientation_tolerance + 1e-4
    assert abs(s.p[2] - grasp.p[2] + 0.01) < 0.006  # the palm went down with the contacts
    with pytest.raises(ContactIKError):
        ik.solve({2: pads[1], 5: pads[1] + [1.0, 0.0, 0.0]}, grasp.X_AP().rotation(), grasp)  # 1 m apart
    with pytest.raises(ValueError, match="pad id"):
        ik.solve({7: pads[0]}, grasp.X_AP().rotation(), grasp)


def test_the_decoder_brings_a_moved_grasp_back_onto_the_map_it_left(scene):
    pts, grasp, pads = scene
    labels = _one_hot_map(pts, pads)
    decoder = ContactMapDecoder()
    targets = decoder.targets(pts, labels)
    assert set(targets) >= {2, 5}
    start = _perturbed(grasp, [0.015, -0.01, 0.01], 0.1)
    s = decoder.decode(pts, labels, start)
    decoder.ik.kin.set_state(s)
    reached = decoder.ik.kin.pad_positions()
    decoder.ik.kin.set_state(start)
    before = decoder.ik.kin.pad_positions()
    for k, p in targets.items():
        assert np.linalg.norm(reached[k - 1] - p) < 0.008 < np.linalg.norm(before[k - 1] - p)
    with pytest.raises(ValueError, match="no pad region"):
        decoder.decode(pts, np.zeros(len(pts), np.int64), start)
    with pytest.raises(ValueError, match="labels for"):
        decoder.targets(pts, labels[:10])


def test_the_root_pull_keeps_the_palm_near_the_guess_with_the_pads_on_the_map(scene):
    pts, grasp, pads = scene
    labels = _one_hot_map(pts, pads)
    start = _perturbed(grasp, [0.02, -0.015, 0.01], 0.15)
    free = ContactMapDecoder(MapDecoderConfig(opposition_start="guess"))  # decoded from the guess
    pulled = ContactMapDecoder(MapDecoderConfig(root_position_weight=1000.0, opposition_start="guess"))
    targets = free.targets(pts, labels)
    offsets = {}
    for name, decoder in (("free", free), ("pulled", pulled)):
        s = decoder.decode(pts, labels, start)
        decoder.ik.kin.set_state(s)
        reached = decoder.ik.kin.pad_positions()
        for k, p in targets.items():  # the pull never trades away the contacts (they are constraints)
            assert np.abs(reached[k - 1] - p).max() <= decoder.config.ik.pad_tolerance + 1e-4, (name, k)
        offsets[name] = float(np.linalg.norm(s.p - start.p))
    assert offsets["pulled"] < offsets["free"] - 1e-3, offsets
    with pytest.raises(ValueError, match="root_position_weight"):
        MapDecoderConfig(root_position_weight=-1.0).validate()
    with pytest.raises(ValueError, match="root_position_weight"):
        free.ik.solve(targets, grasp.X_AP().rotation(), grasp, root_position_weight=float("nan"))


def test_contact_ik_turns_a_pad_to_face_the_surface_it_touches(scene):
    pts, grasp, pads = scene
    ik = ContactIK()
    decoder = ContactMapDecoder()
    targets = {k: pads[k - 1] for k in (2, 5)}
    normals = decoder.surface_normals(CloudSDF(pts), decoder.targets(pts, _one_hot_map(pts, pads)))
    start = _perturbed(grasp, [0.01, -0.01, 0.0], 0.2)

    def facing_deg(s):  # angle between each pad's outward normal and the surface's inward normal
        ik.kin.set_state(s)
        n_pad = ik.kin.pad_normals()
        return {k: float(np.degrees(np.arccos(np.clip(-n_pad[k - 1] @ normals[k], -1, 1)))) for k in targets}

    free = facing_deg(ik.solve(targets, start.X_AP().rotation(), start))
    tolerance = np.deg2rad(min(free.values()) * 0.5)  # tighter than the free solve meets on both pads
    faced = facing_deg(ik.solve(targets, start.X_AP().rotation(), start,
                                normals_W={k: normals[k] for k in targets}, normal_tolerance=tolerance))
    for k in targets:
        assert faced[k] <= np.degrees(tolerance) + 0.5, (faced, free)
    assert max(faced.values()) < max(free.values())
    with pytest.raises(ValueError, match="no target"):
        ik.solve(targets, start.X_AP().rotation(), start, normals_W={3: normals[2]})
    with pytest.raises(ValueError, match="non-zero"):
        ik.solve(targets, start.X_AP().rotation(), start, normals_W={2: np.zeros(3)})
    with pytest.raises(ValueError, match="normal_tolerance"):
        ik.solve(targets, start.X_AP().rotation(), start, normals_W={2: normals[2]}, normal_tolerance=0.0)
    with pytest.raises(ValueError, match="normal_tolerance"):
        MapDecoderConfig(normal_tolerance=4.0).validate()


def test_the_decoder_keeps_the_restart_of_lowest_energy_and_is_repeatable(scene):
    pts, grasp, pads = scene
    labels = _one_hot_map(pts, pads)
    start = _perturbed(grasp, [0.015, -0.01, 0.01], 0.1)
    single = ContactMapDecoder(MapDecoderConfig(root_position_weight=100.0, opposition_start="guess"))
    multi = ContactMapDecoder(MapDecoderConfig(root_position_weight=100.0, restarts=6, seed=3,
                                               opposition_start="guess"))
    targets = multi.targets(pts, labels)
    one = single.decode(pts, labels, start, table_z=TABLE_Z)
    best = multi.decode(pts, labels, start, table_z=TABLE_Z)
    assert np.array_equal(best.to_vector(), multi.decode(pts, labels, start, table_z=TABLE_Z).to_vector())
    starts = multi.restart_states(start)
    assert len(starts) == 7 and np.array_equal(starts[0].to_vector(), start.to_vector())
    assert len({tuple(np.round(s.p, 6)) for s in starts}) == 7  # the draws differ from the guess
    sdf = CloudSDF(pts)
    decoded = [single.place(targets, s) for s in starts]
    energy, terms = multi.energies(sdf, decoded + [one, best], targets, table_z=TABLE_Z)
    assert set(terms) >= {"penetration", "force_closure", "normal_alignment"}
    assert energy[-1] == pytest.approx(energy[:-2].min(), rel=1e-5)  # the best of the restarts is kept
    assert energy[-1] <= energy[-2] + 1e-6  # never worse than the guess's own decode
    multi.ik.kin.set_state(best)
    reached = multi.ik.kin.pad_positions()
    for k, p in targets.items():
        assert np.abs(reached[k - 1] - p).max() <= multi.config.ik.pad_tolerance + 1e-4
    with pytest.raises(ValueError, match="restarts"):
        MapDecoderConfig(restarts=-1).validate()
    with pytest.raises(ValueError, match="need the object cloud"):
        multi.place(targets, start)


def test_the_opposition_start_places_a_thumb_and_finger_map_top_down_from_any_guess(scene):
    pts, grasp, pads = scene
    labels = _one_hot_map(pts, pads)
    far_guess = _perturbed(grasp, [0.03, 0.03, 0.05], 1.2)  # turned 69 deg about z: outside the 25 deg cone
    plain = ContactMapDecoder(MapDecoderConfig(opposition_start="guess"))
    prefer = ContactMapDecoder()  # the default: "prefer"
    targets = prefer.targets(pts, labels)
    assert 5 in targets and {1, 2} & set(targets)
    start = prefer.opposition_start_state(targets)
    y_P = start.X_AP().rotation().matrix()[:, 1]
    np.testing.assert_allclose(y_P, [0.0, 0.0, 1.0], atol=1e-9)  # the palm faces down
    s = prefer.decode(pts, labels, far_guess)
    prefer.ik.kin.set_state(s)
    reached = prefer.ik.kin.pad_positions()
    for k, p in targets.items():
        assert np.abs(reached[k - 1] - p).max() <= prefer.config.ik.pad_tolerance + 1e-4
    facing = np.degrees(np.arccos(np.clip(s.X_AP().rotation().matrix()[2, 1], -1, 1)))
    assert facing <= np.degrees(prefer.config.ik.orientation_tolerance) + 0.1
    # From the same guess the plain decoder keeps the guess's turn (or finds nothing within its cone).
    try:
        t = plain.decode(pts, labels, far_guess)
        assert abs((t.X_AP().rotation().inverse() @ far_guess.X_AP().rotation()).ToAngleAxis().angle()) <= \
            plain.config.ik.orientation_tolerance + 1e-4
    except ContactIKError:
        pass
    # "rank" keeps whichever of the two decodes has the lower synthesis energy.
    rank = ContactMapDecoder(MapDecoderConfig(opposition_start="rank"))
    best = rank.decode(pts, labels, far_guess, table_z=TABLE_Z)
    energy, _ = rank.energies(CloudSDF(pts), [best, s], targets, table_z=TABLE_Z)
    assert energy[0] <= energy[1] + 1e-6
    assert prefer.opposition_start_state({k: v for k, v in targets.items() if k != 5}) is None  # no thumb
    with pytest.raises(ValueError, match="opposition_start"):
        MapDecoderConfig(opposition_start="always").validate()


def test_the_map_around_a_grasp_gives_each_pad_one_region_near_it(scene):
    pts, grasp, pads = scene
    probs = np.full((len(pts), NUM_PADS + 1), 0.5 / NUM_PADS)
    probs[:, 0] = 0.5
    probs[:, 2] = 0.3  # the model says "middle finger" everywhere ...
    labels = map_around_grasp(pts, probs, pads, radius=0.03, min_probability=0.2)
    assert set(np.unique(labels)) == {0, 2}  # ... but only near the grasp's middle finger
    assert np.linalg.norm(pts[labels == 2] - pads[1], axis=1).max() <= 0.03
    assert map_around_grasp(pts, probs, pads, min_probability=0.4).max() == 0  # too unsure: all free
    with pytest.raises(ValueError, match="probabilities"):
        map_around_grasp(pts, probs[:, :3], pads)


def test_the_proposer_ranks_first_the_hypothesis_whose_contacts_the_map_marks(scene):
    pts, grasp, _ = scene
    proposer = MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(ranking="map"))
    hyps = proposer.hypotheses.hypotheses(pts, yaw_offsets=tuple(np.deg2rad([0.0, 45.0, 90.0, 135.0])),
                                          both_sides=True)
    chosen = proposer.hypotheses.solve(hyps[3])  # yaw 45 deg, mirrored: not the heuristic's own grasp
    probs = np.full((len(pts), NUM_PADS + 1), 0.01)
    probs[:, 0] = 1.0 - 0.01 * NUM_PADS
    labels = _one_hot_map(pts, proposer.pad_positions(chosen), radius=0.015)
    probs[labels > 0] = 0.01
    probs[labels > 0, labels[labels > 0]] = 1.0 - 0.01 * NUM_PADS
    p = proposer.propose(pts, probs, np.zeros((0, 29)))
    assert len(p.states_W) == 8 and not p.failures
    assert np.all(np.diff(p.scores) <= 0)  # best first
    assert "yaw +45 deg" in p.sources[0] and "mirrored" in p.sources[0]
    np.testing.assert_allclose(p.states_W[0], chosen.to_vector(), atol=1e-9)
    assert set(np.unique(p.labels)) - {0} <= {1, 2, 3, 5}  # the chosen grasp's map: its contact pads
    in_order = MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(ranking="order"))
    q = in_order.propose(pts, np.full_like(probs, 0.3), grasp.to_vector()[None])
    assert q.sources[0] == "coarse grasp 0, decoded" and len(q.states_W) == 9
    r = in_order.propose(pts, probs, grasp.to_vector()[None])  # no region around the coarse grasp's pads
    assert len(r.states_W) == 8 and r.failures == ("coarse grasp 0: the map around it labels no pad",)
    default = MapGraspProposer(table_top_z=TABLE_Z).propose(pts, probs, grasp.to_vector()[None])
    assert default.sources[0] == "hypothesis yaw +0 deg, height 0.40"  # hypotheses first: the heuristic's
    np.testing.assert_allclose(default.states_W[0], grasp.to_vector(), atol=1e-9)
    with pytest.raises(ValueError, match="probabilities"):
        proposer.propose(pts, probs[:10], np.zeros((0, 29)))
    with pytest.raises(ValueError, match="MapGraspConfig.ranking"):
        MapGraspConfig(ranking="best").validate()


def test_the_system_keeps_each_contexts_proposal_and_reports_a_bad_cloud(scene):
    pts, grasp, _ = scene
    builder = DiagramBuilder()
    system = builder.AddSystem(MapGraspDecoderSystem(table_top_z=TABLE_Z, config=MapGraspConfig(hypotheses=False)))
    diagram = builder.Build()
    probs = np.full((len(pts), NUM_PADS + 1), 0.3)

    def context_for(cloud_pts, coarse):
        root = diagram.CreateDefaultContext()
        c = system.GetMyContextFromRoot(root)
        system.get_point_cloud_input_port().FixValue(c, numpy_to_point_cloud(cloud_pts))
        system.get_probabilities_input_port().FixValue(c, probs[:len(cloud_pts)])
        system.get_coarse_grasps_input_port().FixValue(c, coarse)
        return c

    a = context_for(pts, grasp.to_vector()[None])
    shifted = pts + [0.05, 0.0, 0.0]
    b = context_for(shifted, HandState(grasp.p + [0.05, 0.0, 0.0], grasp.q, grasp.j).to_vector()[None])
    ta = system.get_target_output_port().Eval(a).copy()
    tb = system.get_target_output_port().Eval(b).copy()
    np.testing.assert_allclose(tb[:3] - ta[:3], [0.05, 0.0, 0.0], atol=2e-3)  # each context its own grasp
    np.testing.assert_array_equal(system.get_target_output_port().Eval(a), ta)  # interleaved: unchanged
    alone = MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(hypotheses=False))
    seen, _ = point_cloud_to_numpy(numpy_to_point_cloud(pts))  # the port's cloud: float32 points
    np.testing.assert_allclose(ta, alone.propose(seen, probs, grasp.to_vector()[None]).states_W[0])
    assert system.get_error_output_port().Eval(a) == ""
    assert system.get_labels_output_port().Eval(a).shape == (len(pts),)
    bad = context_for(pts[:5], grasp.to_vector()[None])
    assert np.all(np.isnan(system.get_target_output_port().Eval(bad)))
    assert "points" in system.get_error_output_port().Eval(bad)
    assert system.get_candidates_output_port().Eval(bad).shape == (0, 29)


def test_meshcat_shows_the_chosen_grasps_contact_map_and_the_ranked_candidates():
    """The episode's first look draws the decoded proposer's map and one sphere per candidate (chosen first)."""
    from pydrake.geometry import Meshcat, MeshcatParams

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import _draw_candidates, _draw_predicted_contact_map
    from adadex_drake.eval.methods import MethodContext, build_method
    scenario = load_scenario(data="contact: point\n")
    scenario.validate()
    parts = build_method("no-adaptation", MethodContext(seed=0), scenario)
    pipeline = MakeGraspPipeline(scenario, proposer=parts.proposer)
    ctx = pipeline.diagram.CreateDefaultContext()
    st_ctx = pipeline.station_context(ctx)
    pipeline.station.place_object(st_ctx, np.random.default_rng(0))
    meshcat = Meshcat(MeshcatParams(host="localhost"))
    _draw_predicted_contact_map(meshcat, pipeline, ctx, pipeline.station, st_ctx)
    _draw_candidates(meshcat, pipeline, ctx)
    n = len(pipeline.proposer.GetOutputPort("grasp_candidates").Eval(pipeline.proposer.GetMyContextFromRoot(ctx)))
    assert n >= 1 and meshcat.HasPath("/perception/predicted_contact_map")
    assert all(meshcat.HasPath(f"/perception/candidates/{k}") for k in range(n))
    assert not meshcat.HasPath(f"/perception/candidates/{n}")


def _resting_cloud(name: str, n: int = 1500) -> np.ndarray:
    """An object's surface cloud on the table (W, m), without its underside (the camera sees no bottom)."""
    mesh = get_object(name).mesh
    pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=0)
    return pts[pts[:, 2] > mesh.bounds[0, 2] + 1e-3] - [0.0, 0.0, mesh.bounds[0, 2]]


def test_outer_wall_pinches_a_rings_tube_and_leaves_a_solid_object_whole(scene):
    heuristic = HeuristicGraspProposer(table_top_z=TABLE_Z)
    box = scene[0]
    whole = heuristic.hypotheses(box, both_sides=True)
    walls = heuristic.hypotheses(box, both_sides=True, outer_wall=True)
    assert all(h.label.endswith(", whole") for h in walls)  # the top face closes the box: no opening
    for a, b in zip(whole, walls):
        assert all(np.array_equal(a.targets[k], b.targets[k]) for k in a.targets)

    ring = _resting_cloud("torus_00")
    r_xy = lambda p: float(np.linalg.norm(np.asarray(p)[:2] - ring[:, :2].mean(axis=0)))  # noqa: E731
    r_in, r_out = min(r_xy(p) for p in ring), max(r_xy(p) for p in ring)  # the hole's and the ring's radii
    for h in heuristic.hypotheses(ring, yaw_offsets=(0.0, np.pi / 2), both_sides=True, outer_wall=True):
        assert h.label.endswith(", outer wall")
        # fingers on the outside of the tube, the thumb on its inside at the hole: a pinch across the tube
        assert r_xy(h.targets[2]) > r_out - 0.005 and r_xy(h.targets[5]) < r_in + 0.005
        assert np.linalg.norm(h.targets[2] - h.targets[5]) < (r_out - r_in) + 0.01
    # The ring is wider than the hand wraps: the first grasp pinches its tube, the thumb in the hole.
    proposer = MapGraspProposer(table_top_z=TABLE_Z)
    p = proposer.propose(ring, np.full((len(ring), NUM_PADS + 1), 1.0 / (NUM_PADS + 1)), np.zeros((0, 29)))
    assert p.sources[0].endswith("mirrored, outer wall") and "height 0.15" in p.sources[0]
    thumb, middle = proposer.pad_positions(HandState.from_vector(p.states_W[0]))[[4, 1]]
    assert r_xy(thumb) < r_in + 0.01 and r_xy(middle) > r_out - 0.01  # the IK put the pads there
    assert sum(s.endswith("outer wall") for s in p.sources) == 8 and len(p.states_W) == 16
    no_walls = MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(outer_wall=False))
    assert no_walls.propose(ring, np.full_like(np.zeros((len(ring), NUM_PADS + 1)), 1.0 / 7),
                            np.zeros((0, 29))).sources[0] == "hypothesis yaw +0 deg, height 0.40"


def test_the_switch_corrector_proposes_the_next_hypothesis_within_the_palms_turn(scene):
    """`NextHypothesisCorrector` (method adadexgrasp-switch): after a predicted failure, the first hypothesis
    after the current target's in the deployed order (wrapping around; the current one found by its palm
    pose, so a squeezed target counts) whose palm is within `max_turn_deg` of the first's (here 60 deg;
    by default any: the episode re-centres the root chart on a re-grasp's turn), in frame C."""
    from adadex_drake.hand.state import quat_geodesic_angle
    from adadex_drake.planning.next_hypothesis import NextHypothesisCorrector
    pts, heuristic_grasp, _ = scene
    p_WC = pts.mean(axis=0)
    xyz_C = pts - p_WC
    corrector = NextHypothesisCorrector(max_turn_deg=60.0)
    grasps = corrector.hypothesis_grasps(xyz_C)
    assert len(grasps) >= 4
    np.testing.assert_allclose(grasps[0].p + p_WC, heuristic_grasp.p, atol=2e-3)  # the heuristic's grasp, in C
    p_vt = np.zeros((len(xyz_C), 13))
    p_vt[:, :3] = xyz_C
    hand = np.zeros((0, 4))

    def expected(i):
        for k in range(1, len(grasps)):
            g = grasps[(i + k) % len(grasps)]
            if quat_geodesic_angle(g.q, grasps[0].q) <= np.deg2rad(60.0):
                return g
        return grasps[i]

    for i in range(len(grasps)):
        squeezed = HandState(grasps[i].p, grasps[i].q, grasps[i].j + 0.2)
        got = corrector.propose(p_vt, hand, squeezed, squeezed)
        np.testing.assert_allclose(got.p, expected(i).p)
        assert quat_geodesic_angle(got.q, grasps[0].q) <= np.deg2rad(60.0) + 1e-9 or got is squeezed
    assert not np.allclose(corrector.propose(p_vt, hand, grasps[0], grasps[0]).p, grasps[0].p)  # it moves
    few = p_vt[:8]  # no hypothesis from 8 points: the target stays
    assert corrector.propose(few, hand, grasps[0], grasps[0]) is grasps[0]
    anywhere = NextHypothesisCorrector()  # default: no bound, each hypothesis's successor in order
    for i in range(len(grasps)):
        np.testing.assert_allclose(anywhere.propose(p_vt, hand, grasps[i], grasps[i]).p,
                                   grasps[(i + 1) % len(grasps)].p)
    with pytest.raises(ValueError, match="max_turn_deg"):
        NextHypothesisCorrector(max_turn_deg=0.0)
    # The switch's source (RefinementConfig.switch_after_rejections): the n-th of the same grasps, None past
    # the last or for a cloud with none.
    for n in (0, 1, len(grasps) - 1):
        np.testing.assert_allclose(anywhere.nth_hypothesis(xyz_C, n).p, grasps[n].p)
    assert anywhere.nth_hypothesis(xyz_C, len(grasps)) is None and anywhere.nth_hypothesis(xyz_C[:8], 0) is None
    with pytest.raises(ValueError, match="n must be >= 0"):
        anywhere.nth_hypothesis(xyz_C, -1)


def test_adapt_then_switch_corrects_locally_first_then_moves_to_the_next_hypothesis(scene):
    """`AdaptThenSwitchCorrector` (method adadexgrasp-adapt-switch): the adapter's correction for the first
    `local_corrections` iterations; after them the hypothesis after the one nearest the (adapted) target."""
    from adadex_drake.planning.next_hypothesis import AdaptThenSwitchCorrector, NextHypothesisCorrector

    class Nudge:  # a stand-in adapter: 4 mm along x
        def propose(self, p_vt_C, hand_cloud_C, state_C, target_C, *, iteration=0):
            return HandState(target_C.p + [0.004, 0.0, 0.0], target_C.q, target_C.j)

    pts, _, _ = scene
    xyz_C = pts - pts.mean(axis=0)
    p_vt = np.zeros((len(xyz_C), 13))
    p_vt[:, :3] = xyz_C
    hand = np.zeros((0, 4))
    switch = NextHypothesisCorrector()
    grasps = switch.hypothesis_grasps(xyz_C)
    corrector = AdaptThenSwitchCorrector(Nudge(), switch, local_corrections=1)
    adapted = corrector.propose(p_vt, hand, grasps[0], grasps[0], iteration=0)
    np.testing.assert_allclose(adapted.p, grasps[0].p + [0.004, 0.0, 0.0])
    np.testing.assert_allclose(corrector.propose(p_vt, hand, adapted, adapted, iteration=1).p, grasps[1].p)
    np.testing.assert_allclose(corrector.propose(p_vt, hand, grasps[1], grasps[1], iteration=2).p, grasps[2].p)
    with pytest.raises(ValueError, match="local_corrections"):
        AdaptThenSwitchCorrector(Nudge(), switch, local_corrections=-1)


def test_mirrored_first_swaps_each_direction_with_its_mirror(scene):
    """`MapGraspConfig.mirrored_first` (a development option): the same hypotheses, each direction's
    mirrored one (the thumb on the far side) before the other."""
    pts, _, _ = scene
    default = [h.label for h in MapGraspProposer(table_top_z=TABLE_Z).ordered_hypotheses(pts)]
    mirrored = [h.label for h in MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(mirrored_first=True))
                .ordered_hypotheses(pts)]
    assert sorted(default) == sorted(mirrored) and default != mirrored
    assert mirrored[0] == default[1] and mirrored[1] == default[0] and mirrored[0].endswith("mirrored")


def test_the_column_volume_centre_moves_a_tools_grasp_line_towards_its_mass_centre():
    """A hammer-like tool's seen surface is mostly handle: its cloud's mean lies ~1.5 cm from the mass centre
    towards the handle; the height map's centroid is within a few mm of it, and the hypotheses' grasp line
    goes through it. A symmetric box keeps its centre."""
    mesh = get_object("tool_03").mesh
    com = mesh.center_mass - [0.0, 0.0, mesh.bounds[0, 2]]
    samples, faces = trimesh.sample.sample_surface_even(mesh, 4000, seed=0)
    pts = samples[mesh.face_normals[faces][:, 2] > -0.3] - [0.0, 0.0, mesh.bounds[0, 2]]  # the cameras' side
    mean = grasp_centre(pts, TABLE_Z)
    column = grasp_centre(pts, TABLE_Z, "column volume")
    assert np.linalg.norm(mean[:2] - com[:2]) > 0.01
    assert np.linalg.norm(column[:2] - com[:2]) < 0.007
    assert column[2] == pytest.approx(mean[2])
    box = _resting_cloud("box_01")
    np.testing.assert_allclose(grasp_centre(box, TABLE_Z, "column volume")[:2], box.mean(axis=0)[:2], atol=2e-3)

    def line_offset(proposer):  # the middle-thumb line's closest approach to the mass centre, in xy
        h = proposer.hypotheses(pts)[0]
        p, q = np.asarray(h.targets[2])[:2], np.asarray(h.targets[5])[:2]
        d = (q - p) / np.linalg.norm(q - p)
        r = com[:2] - p
        return float(np.linalg.norm(r - (r @ d) * d))

    by_mean = HeuristicGraspProposer(table_top_z=TABLE_Z)
    by_column = HeuristicGraspProposer(table_top_z=TABLE_Z, config=HeuristicConfig(centre="column volume"))
    assert line_offset(by_column) < 0.007 < line_offset(by_mean)
    proposer = MapGraspProposer(table_top_z=TABLE_Z, config=MapGraspConfig(hypothesis_centre="column volume"))
    assert proposer.hypotheses.config.centre == "column volume"
    with pytest.raises(ValueError, match="hypothesis_centre"):
        MapGraspConfig(hypothesis_centre="median").validate()
    with pytest.raises(ValueError, match="centre"):
        HeuristicGraspProposer(table_top_z=TABLE_Z, config=HeuristicConfig(centre="median"))
