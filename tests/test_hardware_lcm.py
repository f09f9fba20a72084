"""LCM codecs of the hardware mode: every message round-trips in-process (memq://), bad ones are rejected.

Each round trip is a diagram: encoder -> LcmPublisherSystem -> memq LCM -> LcmSubscriberSystem (with the
CheckedSerializer the hardware station uses) -> decoder, simulated a few steps under an LcmInterfaceSystem.
"""

import logging

import numpy as np
import pytest
from drake import lcmt_allegro_command, lcmt_allegro_status, lcmt_drake_signal, lcmt_point_cloud
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform, RollPitchYaw
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem, PySerializer

from adadex_drake.config.scenario import load_scenario
from adadex_drake.diagrams.pipeline import MakeGraspPipeline
from adadex_drake.diagrams.station import MakeGraspStation
from adadex_drake.hand.spec import NUM_JOINTS
from adadex_drake.hand.state import STATE_DIM
from adadex_drake.systems.lcm_estop import ESTOP_LAYOUT, EStopDecoder, EStopEncoder
from adadex_drake.systems.lcm_ground_truth import OBJECT_POSE_LAYOUT, ObjectPoseDecoder, ObjectPoseEncoder
from adadex_drake.systems.lcm_hand_command import HandCommandDecoder, HandCommandEncoder, check_hand_command
from adadex_drake.systems.lcm_hand_status import (
    HandStatusDecoder,
    HandStatusEncoder,
    check_hand_status,
    hand_status_message,
)
from adadex_drake.systems.lcm_point_cloud import (
    LcmToPointCloud,
    PointCloudEncoder,
    check_point_cloud,
    decode_point_cloud,
    point_cloud_message,
)
from adadex_drake.systems.lcm_root_pose import (
    ROOT_COMMAND_LAYOUT,
    ROOT_STATUS_LAYOUT,
    RootPoseCommandDecoder,
    RootPoseCommandEncoder,
    RootStatusDecoder,
    RootStatusEncoder,
)
from adadex_drake.systems.lcm_serializer import CheckedSerializer, MessageLayoutError
from adadex_drake.systems.lcm_tactile import TactileDecoder, TactileEncoder, check_tactile
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy

RNG = np.random.default_rng(7)


def _unit_quaternion():
    q = RNG.standard_normal(4)
    return q / np.linalg.norm(q)


def _roundtrip(encoder, decoder, lcm_type, check, inputs: dict, *, channel="TEST"):
    """Builds encoder -> LCM (memq) -> decoder, fixes the encoder's inputs, simulates; returns (diagram, ctx)."""
    lcm = DrakeLcm("memq://")
    builder = DiagramBuilder()
    lcm_system = builder.AddSystem(LcmInterfaceSystem(lcm))
    builder.AddSystem(encoder)
    pub = builder.AddSystem(LcmPublisherSystem(channel=channel, serializer=PySerializer(lcm_type), lcm=lcm_system,
                                               publish_period=0.01))
    builder.Connect(encoder.get_message_output_port(), pub.get_input_port())
    sub = builder.AddSystem(LcmSubscriberSystem(channel=channel, serializer=CheckedSerializer(lcm_type, check, channel),
                                                lcm=lcm_system))
    builder.AddSystem(decoder)
    builder.Connect(sub.get_output_port(), decoder.get_message_input_port())
    for name in inputs:
        builder.ExportInput(encoder.GetInputPort(name), name)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    ctx = simulator.get_mutable_context()
    for name, value in inputs.items():
        diagram.GetInputPort(name).FixValue(ctx, value)
    simulator.AdvanceTo(0.05)
    return decoder, decoder.GetMyContextFromRoot(ctx)


def test_hand_command_roundtrip():
    j = RNG.uniform(-1, 1, NUM_JOINTS)
    dec, ctx = _roundtrip(HandCommandEncoder(), HandCommandDecoder(), lcmt_allegro_command, check_hand_command,
                          {"hand.joint_position_commanded": j})
    np.testing.assert_allclose(dec.get_command_output_port().Eval(ctx), j, rtol=0, atol=0)
    assert 0.0 < dec.get_time_output_port().Eval(ctx)[0] <= 0.05


def test_hand_status_roundtrip():
    values = {name: RNG.uniform(-1, 1, NUM_JOINTS) for name in (
        "hand.joint_position_measured", "hand.joint_velocity_estimated", "hand.joint_position_commanded",
        "hand.joint_torque_commanded")}
    dec, ctx = _roundtrip(HandStatusEncoder(), HandStatusDecoder(), lcmt_allegro_status, check_hand_status, values)
    for name, v in values.items():
        np.testing.assert_array_equal(dec.GetOutputPort(name).Eval(ctx), v)
    assert np.isfinite(dec.get_time_output_port().Eval(ctx)[0])


def test_root_pose_command_and_status_roundtrip():
    pose = np.r_[RNG.uniform(-0.5, 0.5, 3), _unit_quaternion()]
    dec, ctx = _roundtrip(RootPoseCommandEncoder(), RootPoseCommandDecoder(), lcmt_drake_signal,
                          ROOT_COMMAND_LAYOUT.check, {"root.pose_commanded": pose})
    np.testing.assert_array_equal(dec.get_values_output_port().Eval(ctx), pose)
    status = np.r_[pose, RNG.uniform(-1, 1, 6)]
    dec, ctx = _roundtrip(RootStatusEncoder(), RootStatusDecoder(), lcmt_drake_signal, ROOT_STATUS_LAYOUT.check,
                          {"root.status": status})
    np.testing.assert_array_equal(dec.get_values_output_port().Eval(ctx), status)


def test_tactile_roundtrip():
    force = RNG.uniform(0, 12, 6)
    values = {"tactile.force": force, "tactile.intensity": np.clip(force / 10, 0, 1),
              "tactile.in_contact": (force > 1).astype(float), "tactile.contact_points_W": RNG.uniform(-1, 1, 18),
              "tactile.patch": RNG.uniform(0, 1e-3, 12)}
    dec, ctx = _roundtrip(TactileEncoder(), TactileDecoder(), lcmt_drake_signal, check_tactile, values)
    for name, v in values.items():
        np.testing.assert_array_equal(dec.GetOutputPort(name).Eval(ctx), v, err_msg=name)


def test_estop_and_ground_truth_roundtrip():
    dec, ctx = _roundtrip(EStopEncoder(), EStopDecoder(), lcmt_drake_signal, ESTOP_LAYOUT.check, {"estop": [1.0]})
    assert dec.get_values_output_port().Eval(ctx)[0] == 1.0
    pose = np.r_[RNG.uniform(-0.5, 0.5, 3), _unit_quaternion()]
    dec, ctx = _roundtrip(ObjectPoseEncoder(), ObjectPoseDecoder(), lcmt_drake_signal, OBJECT_POSE_LAYOUT.check,
                          {"object.pose": pose})
    np.testing.assert_array_equal(dec.get_values_output_port().Eval(ctx), pose)


def test_point_cloud_roundtrip_world_and_camera_frames():
    xyz = RNG.uniform(-0.3, 0.3, (500, 3))
    rgb = RNG.integers(0, 256, (500, 3)).astype(np.uint8)
    cloud = numpy_to_point_cloud(xyz, rgb)
    check = lambda m: check_point_cloud(m, "world")  # noqa: E731
    dec, ctx = _roundtrip(PointCloudEncoder("world"), LcmToPointCloud("world"), lcmt_point_cloud, check,
                          {"point_cloud": cloud})
    out_xyz, out_rgb = point_cloud_to_numpy(dec.get_point_cloud_output_port().Eval(ctx))
    np.testing.assert_array_equal(out_xyz, xyz.astype(np.float32))
    np.testing.assert_array_equal(np.round(out_rgb * 255).astype(np.uint8), rgb)
    # Camera-frame points are taken into W with the calibration X_WC.
    X_WC = RigidTransform(RollPitchYaw(0.3, -0.2, 1.0), [0.4, -0.1, 0.5])
    p_CQ = xyz @ X_WC.inverse().rotation().matrix().T + X_WC.inverse().translation()
    dec, ctx = _roundtrip(PointCloudEncoder("cam"), LcmToPointCloud("cam", X_WC), lcmt_point_cloud,
                          lambda m: check_point_cloud(m, "cam"), {"point_cloud": numpy_to_point_cloud(p_CQ, rgb)})
    out_xyz, _ = point_cloud_to_numpy(dec.get_point_cloud_output_port().Eval(ctx))
    np.testing.assert_allclose(out_xyz, xyz, atol=1e-6)


def test_point_cloud_decoder_reads_ros_style_packed_rgb_and_drops_nonfinite():
    # A PointCloud2-style buffer: x y z float32, packed rgb float32 (0x00RRGGBB), 4 padding bytes.
    points = np.zeros(3, dtype=[("xyz", "<f4", 3), ("rgb", "<u4"), ("pad", "<u4")])
    points["xyz"] = [[0.1, 0.2, 0.3], [np.nan, 0, 0], [0.4, 0.5, 0.6]]
    points["rgb"] = [0x00FF8001, 0, 0x00102030]
    msg = point_cloud_message(np.zeros((0, 3)), frame_name="world", utime=0)
    f = msg.fields
    msg.fields = [f[0], f[1], f[2], type(f[0])()]
    msg.fields[3].name, msg.fields[3].byte_offset, msg.fields[3].datatype, msg.fields[3].count = "rgb", 12, 7, 1
    msg.num_fields, msg.width, msg.height, msg.point_step = 4, 3, 1, 20
    msg.row_step, msg.data = 60, points.tobytes()
    msg.data_size = len(msg.data)
    xyz, rgb = decode_point_cloud(msg)
    np.testing.assert_allclose(xyz, [[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]], atol=1e-7)
    np.testing.assert_array_equal(rgb, [[0xFF, 0x80, 0x01], [0x10, 0x20, 0x30]])


def test_wrong_size_message_is_rejected_with_a_logged_error_and_no_crash(caplog):
    """A 16-joint status (an Allegro's) on the 22-joint channel: logged, dropped, the last valid one kept."""
    lcm = DrakeLcm("memq://")
    builder = DiagramBuilder()
    lcm_system = builder.AddSystem(LcmInterfaceSystem(lcm))
    serializer = CheckedSerializer(lcmt_allegro_status, check_hand_status, "HAND_STATUS")
    sub = builder.AddSystem(LcmSubscriberSystem(channel="HAND_STATUS", serializer=serializer, lcm=lcm_system))
    dec = builder.AddSystem(HandStatusDecoder())
    builder.Connect(sub.get_output_port(), dec.get_message_input_port())
    simulator = Simulator(builder.Build())
    ctx = simulator.get_mutable_context()
    good = np.linspace(0, 1, NUM_JOINTS)
    lcm.Publish("HAND_STATUS", hand_status_message(good, good, good, utime=1000).encode())
    simulator.AdvanceTo(0.01)
    bad = lcmt_allegro_status()
    bad.utime, bad.num_joints = 2000, 16
    bad.joint_position_measured = bad.joint_velocity_estimated = [0.5] * 16
    bad.joint_position_commanded = bad.joint_torque_commanded = [0.5] * 16
    with caplog.at_level(logging.ERROR):
        lcm.Publish("HAND_STATUS", bad.encode())
        simulator.AdvanceTo(0.02)
        lcm.Publish("HAND_STATUS", b"\x00\x01garbage")
        simulator.AdvanceTo(0.03)
    assert serializer.num_rejected == 2
    assert any("expected num_joints 22, got 16" in r.getMessage() for r in caplog.records)
    dctx = dec.GetMyContextFromRoot(ctx)
    np.testing.assert_array_equal(dec.get_position_output_port().Eval(dctx), good)
    assert dec.get_time_output_port().Eval(dctx)[0] == pytest.approx(1e-3)


def test_decoders_raise_a_clear_error_on_a_hand_fixed_bad_message():
    dec = RootStatusDecoder()
    ctx = dec.CreateDefaultContext()
    dec.get_message_input_port().FixValue(ctx, lcmt_drake_signal())  # a subscriber's value before any message
    np.testing.assert_array_equal(dec.get_values_output_port().Eval(ctx), np.full(13, np.nan))
    msg = ROOT_STATUS_LAYOUT.make(np.r_[0, 0, 0, 1, 0, 0, 0, np.zeros(6)], 0)
    msg.coord[3] = "q_WP.x"
    dec.get_message_input_port().FixValue(ctx, msg)
    with pytest.raises(MessageLayoutError, match="coordinate 3 is 'q_WP.x', expected 'q_WP.w'"):
        dec.get_values_output_port().Eval(ctx)
    with pytest.raises(MessageLayoutError, match="norm"):
        ROOT_COMMAND_LAYOUT.check(ROOT_COMMAND_LAYOUT.make([0, 0, 0, 2, 0, 0, 0], 0))


def _port_signature(port):
    """(kind, size or value type) of a port: what a controller connected to it relies on."""
    from pydrake.systems.framework import PortDataType
    if port.get_data_type() == PortDataType.kVectorValued:
        return ("vector", port.size())
    return ("abstract", type(port.Allocate().get_value()).__name__)


def test_hardware_station_exports_the_simulated_stations_ports_and_builds_the_same_pipeline():
    """The two stations are siblings with one port contract (`diagrams.station_interface`): every shared
    port exists in both, with the same size (vector) or value type (abstract)."""
    from adadex_drake.diagrams.hardware_station import MakeHardwareStation
    from adadex_drake.diagrams.station_interface import SHARED_INPUT_PORTS, SHARED_OUTPUT_PORTS

    scenario = load_scenario(data="contact: point")
    hw = MakeHardwareStation(scenario, lcm=DrakeLcm("memq://"))
    sim = MakeGraspStation(scenario)
    for name in SHARED_OUTPUT_PORTS:
        assert _port_signature(hw.GetOutputPort(name)) == _port_signature(sim.GetOutputPort(name)), name
    for name in SHARED_INPUT_PORTS:
        assert hw.GetInputPort(name).size() == sim.GetInputPort(name).size() == STATE_DIM
    sim_only = {sim.get_output_port(i).get_name() for i in range(sim.num_output_ports())} - set(SHARED_OUTPUT_PORTS)
    assert all(n.startswith(("plant.", "camera_")) for n in sim_only), sim_only  # documented as simulation only
    assert hw.HasOutputPort("hardware.fault") and not hw.HasOutputPort("plant.state")
    pipeline = MakeGraspPipeline(scenario, station=hw)  # the same builder for both
    assert pipeline.station is hw


def test_parse_simulate_output():
    from adadex_drake.eval.lcm_roundtrip import parse_simulate_output

    text = ("stage timeline (s):\n    0.00  reach\n    1.34  approach\ntactile at the first pre-lift (pad):\n"
            "object rise 0.188 m, slip in hand during hold 0.04 cm\nresult: failure: planning: no target\n")
    out = parse_simulate_output(text)
    assert out["timeline"] == [("reach", 0.0), ("approach", 1.34)]
    assert out["object_rise"] == pytest.approx(0.188) and not out["success"]
    assert out["reason"] == "planning: no target"
