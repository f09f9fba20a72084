"""Foreseeing a failed lift in the data engine (`data.lift_foresight`): the hand's lowest point, the test on
a station context, and attempts that stop early keep the full run's label."""

import numpy as np
from pydrake.multibody.math import SpatialVelocity

from adadex_drake.config.scenario import load_scenario
from adadex_drake.data.executor import OUTCOME_CODES, AttemptExecutor
from adadex_drake.data.lift_foresight import hand_extreme_points
from adadex_drake.eval.episode import PARK_POSITION_W
from adadex_drake.hand.state import HandState
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer
from adadex_drake.systems.hand_point_cloud import hand_points_at_state, sample_hand_surface


def _executor():
    s = load_scenario()
    s.contact = "point"
    ex = AttemptExecutor(s)
    return ex, ex.observe(np.random.default_rng(0))


def test_the_hand_bottom_is_the_lowest_point_of_its_collision_primitives():
    """Against 20,000 points sampled on the same capsules and boxes, at three random poses and joint
    configurations: none is lower than the computed bottom, and the lowest is within 2 mm of it."""
    ex, _ = _executor()
    hand, pc = ex.station.hand, ex.plant_context
    samples = sample_hand_surface(hand.spec, num_points=20000, seed=1)
    rng = np.random.default_rng(0)
    lo, hi = hand.spec.lower_limits(), hand.spec.upper_limits()
    for _ in range(3):
        q = rng.standard_normal(4)
        s = HandState([0.0, 0.0, 0.4], q, rng.uniform(lo, hi))
        lowest_sample = float(hand_points_at_state(hand, pc, samples, s)[:, 2].min())
        bottom = ex._foresight.hand_bottom_z(pc)
        assert bottom <= lowest_sample + 1e-9
        assert lowest_sample - bottom < 0.002
    names, link_index, p_LQ, radius = hand_extreme_points(hand.spec)
    assert len(names) == len({link.name for link in hand.spec.links if link.geometry})
    assert p_LQ.shape == (len(link_index), 3) and radius.shape == link_index.shape


def test_the_lift_is_foreseen_failed_only_when_nothing_can_lift_the_object_any_more():
    ex, obs = _executor()
    pc, station = ex.plant_context, ex.station
    rest_z = float(obs.X_WO.translation()[2])
    # The hand parked 0.45 m up, the object at rest on the table: decided.
    station.hand.set_hand_state(pc, HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22)))
    assert "clear above the object" in ex._foresight.failed(pc, rest_z)
    # The same, with the object moving up at 2 m/s (enough energy for 0.2 m): not decided.
    station.plant.SetFreeBodySpatialVelocity(pc, station.object_body, SpatialVelocity(np.zeros(3), [0.0, 0.0, 2.0]))
    assert ex._foresight.failed(pc, rest_z) == ""
    station.plant.SetFreeBodySpatialVelocity(pc, station.object_body, SpatialVelocity(np.zeros(3), np.zeros(3)))
    # The hand at the grasp, around the object: not decided.
    station.hand.set_hand_state(pc, HeuristicGraspProposer(table_top_z=0.0).propose(obs.xyz_W))
    assert ex._foresight.failed(pc, rest_z) == ""


def test_an_attempt_that_cannot_lift_stops_early_with_the_full_runs_label():
    """A grasp 10 cm above the box touches nothing: stopped once the hand is clear, it is the same labelled
    failure as the full run, in less simulated time; a successful grasp runs to the end either way."""
    ex, obs = _executor()
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(obs.xyz_W)
    miss = HandState(grasp.p + [0, 0, 0.10], grasp.q, grasp.j)
    ex.stop_decided_failures = False
    full = ex.run(miss)
    ex.stop_decided_failures = True
    stopped = ex.run(miss)
    assert not full.success and not stopped.success
    assert full.outcome == stopped.outcome == OUTCOME_CODES["not_lifted"]
    assert "decided at" in stopped.reason and "decided" not in full.reason
    assert stopped.sim_time < full.sim_time - 0.3
    np.testing.assert_array_equal(stopped.p_vt, full.p_vt)  # the pre-lift record is the same moment
    np.testing.assert_array_equal(stopped.state, full.state)
    ok = ex.run(grasp)
    assert ok.success and "decided" not in ok.reason
