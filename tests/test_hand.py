"""The hand model: DoF, names, limits, kinematics against the reference table, HandState algebra."""

from pathlib import Path

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlantConfig
from pydrake.systems.framework import DiagramBuilder

from adadex_drake.hand.model import ROOT_JOINT_NAMES, AddShadowHand, ApplyHandCollisionFilters
from adadex_drake.hand.sdf import generate_hand_sdf, shipped_sdf_path
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState, quat_geodesic_angle, state_distance

TABLE = Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "shadowhand_kinematics.tsv"
EXPECTED_ORDER = ("FFJ4 FFJ3 FFJ2 FFJ1 MFJ4 MFJ3 MFJ2 MFJ1 RFJ4 RFJ3 RFJ2 RFJ1 "
                  "LFJ5 LFJ4 LFJ3 LFJ2 LFJ1 THJ5 THJ4 THJ3 THJ2 THJ1").split()


@pytest.fixture(scope="module")
def hand_world():
    builder = DiagramBuilder()
    plant, scene_graph = AddMultibodyPlant(MultibodyPlantConfig(time_step=0.005), builder)
    hand = AddShadowHand(plant)
    ApplyHandCollisionFilters(hand, scene_graph)
    plant.Finalize()
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    return plant, hand, plant.GetMyMutableContextFromRoot(context)


def test_shipped_sdf_matches_generator():
    assert shipped_sdf_path().read_text() == generate_hand_sdf(), (
        "assets/hand/shadow_hand.sdf is stale: run `python -m adadex_drake.hand.sdf --write`")


def test_dof_names_and_limits(hand_world):
    plant, hand, _ = hand_world
    assert plant.num_positions() == 28 and plant.num_velocities() == 28 and plant.num_actuators() == 28
    assert [j.name() for j in hand.joints] == EXPECTED_ORDER
    assert [j.name() for j in hand.root_joints] == list(ROOT_JOINT_NAMES)
    spec = shadow_hand_spec()
    for joint, js in zip(hand.joints, spec.joints_in_order()):
        assert joint.position_lower_limits()[0] == pytest.approx(js.lower, abs=1e-6)
        assert joint.position_upper_limits()[0] == pytest.approx(js.upper, abs=1e-6)
    assert not plant.is_gravity_enabled(hand.instance)


def _table_rows():
    if not TABLE.exists():
        pytest.skip(f"reference table not found at {TABLE}")
    lines = TABLE.read_text().strip().splitlines()
    header = lines[0].split("\t")
    return [dict(zip(header, line.split("\t"))) for line in lines[1:]]


def _table_chain_tip(rows, tip_link, tip_offset, angles):
    """Tip position in the palm frame by chaining the table's joint origins directly."""
    by_child = {r["child_link"]: r for r in rows}
    chain, link = [], tip_link
    while link != "rh_palm":
        r = by_child[link]
        chain.append(r)
        link = r["parent_link"]
    X = RigidTransform()
    for r in reversed(chain):
        xyz = [float(v) for v in r["origin_xyz_m"].split()]
        w, x, y, z = (float(v) for v in r["origin_quat_wxyz"].split())
        axis = np.array([float(v) for v in r["axis"].split()])
        from pydrake.common.eigen_geometry import AngleAxis, Quaternion
        R0 = RotationMatrix(Quaternion(np.array([w, x, y, z]) / np.linalg.norm([w, x, y, z])))
        name = r["joint"].replace("rh_", "")
        Rj = RotationMatrix(AngleAxis(angles[name], axis / np.linalg.norm(axis)))
        X = X @ RigidTransform(R0, xyz) @ RigidTransform(Rj, np.zeros(3))
    return X @ np.array([0.0, 0.0, tip_offset])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fingertip_kinematics_match_table(hand_world, seed):
    plant, hand, context = hand_world
    rows = _table_rows()
    spec = shadow_hand_spec()
    rng = np.random.default_rng(seed)
    j = rng.uniform(spec.lower_limits(), spec.upper_limits())
    X_WP = RigidTransform(RollPitchYaw(rng.uniform(-1, 1, 3)), rng.uniform(-0.5, 0.5, 3))
    hand.set_hand_state(context, HandState.from_pose(X_WP, j))
    angles = dict(zip(EXPECTED_ORDER, j))
    for link, offset in [("ffdistal", 0.026), ("mfdistal", 0.026), ("rfdistal", 0.026),
                         ("lfdistal", 0.026), ("thdistal", 0.0275)]:
        expected_P = _table_chain_tip(rows, "rh_" + link, offset, angles)
        body = plant.GetBodyByName(link, hand.instance)
        p_W = body.EvalPoseInWorld(context) @ np.array([0, 0, offset])
        np.testing.assert_allclose(X_WP.inverse() @ p_W, expected_P, atol=1e-5, err_msg=link)


def test_hand_state_round_trip_through_plant(hand_world):
    plant, hand, context = hand_world
    rng = np.random.default_rng(3)
    spec = shadow_hand_spec()
    for _ in range(5):
        q = rng.normal(size=4)
        s = HandState(rng.uniform(-1, 1, 3), q, rng.uniform(spec.lower_limits(), spec.upper_limits()))
        hand.set_hand_state(context, s)
        back = hand.get_hand_state(context)
        np.testing.assert_allclose(back.p, s.p, atol=1e-12)
        assert quat_geodesic_angle(back.q, s.q) < 1e-9
        np.testing.assert_allclose(back.j, s.j, atol=1e-12)
        np.testing.assert_allclose(HandState.from_vector(s.to_vector()).to_vector(), s.to_vector())


def test_root_chart_recentring_keeps_the_physical_pose(hand_world):
    plant, hand, context = hand_world
    # Palm pointing sideways: 90 deg from the identity chart's pitch, fine in a chart centred on it.
    s = HandState([0.1, 0.0, 0.3], RollPitchYaw(0.0, np.pi / 2, 0.3).ToQuaternion().wxyz(), np.zeros(22))
    hand.set_hand_state(context, s)
    np.testing.assert_allclose(plant.GetPositions(context)[hand.root_q_indices()][3:], 0.0, atol=1e-12)
    X_WR = RigidTransform(RollPitchYaw(0.0, np.pi / 2 - 0.4, 0.0), [0.0, 0.1, 0.2])
    hand.set_root_chart(context, X_WR)
    back = hand.get_hand_state(context)
    np.testing.assert_allclose(back.p, s.p, atol=1e-12)
    assert quat_geodesic_angle(back.q, s.q) < 1e-9
    with pytest.raises(ValueError, match="re-centre"):
        hand.set_root_chart(context, RigidTransform())


def test_correction_is_so3_correct():
    spec = shadow_hand_spec()
    s = HandState([0, 0, 0], RollPitchYaw(0.2, -0.4, 1.0).ToQuaternion().wxyz(), np.full(22, 0.1))
    dw = np.array([0.0, 0.0, np.pi / 2])
    ds = np.concatenate([[0.01, 0.02, 0.03], dw, np.full(22, 0.05)])
    out = s.apply_correction(ds, spec)
    expected_R = RotationMatrix.MakeZRotation(np.pi / 2) @ s.X_AP().rotation()
    np.testing.assert_allclose(out.X_AP().rotation().matrix(), expected_R.matrix(), atol=1e-12)
    assert np.linalg.norm(out.q) == pytest.approx(1.0)
    np.testing.assert_allclose(out.p, [0.01, 0.02, 0.03])
    # correction_to inverts apply_correction away from joint limits.
    back = s.correction_to(out)
    np.testing.assert_allclose(back, ds, atol=1e-12)
    # Joint corrections are clamped to the limits.
    big = np.concatenate([np.zeros(6), np.full(22, 10.0)])
    np.testing.assert_allclose(s.apply_correction(big, spec).j, spec.upper_limits())


def test_pair_distance_matches_hand_computed_value():
    a = HandState([0, 0, 0], [1, 0, 0, 0], np.zeros(22))
    b = HandState([0.03, 0.04, 0], RotationMatrix.MakeXRotation(0.1).ToQuaternion().wxyz(),
                  np.concatenate([[0.3, 0.4], np.zeros(20)]))
    assert state_distance(a, b) == pytest.approx(10 * np.sqrt(0.05**2 + 0.1**2) + 0.5)
    assert state_distance(a, b, mode="se3") == pytest.approx(10 * np.sqrt(0.05**2 + 0.1**2))
    assert state_distance(a, b, mode="joints") == pytest.approx(0.5)


def test_bad_hand_states_are_rejected():
    with pytest.raises(ValueError):
        HandState([0, 0], [1, 0, 0, 0], np.zeros(22))
    with pytest.raises(ValueError):
        HandState([0, 0, np.nan], [1, 0, 0, 0], np.zeros(22))
    with pytest.raises(ValueError):
        HandState([0, 0, 0], [0, 0, 0, 0], np.zeros(22))
