"""MakeHardwareStation: the LCM interface to a real hand, exporting the simulated station's ports.

The sibling of `diagrams.station.MakeGraspStation` (as Drake's ManipulationStationHardwareInterface is of
ManipulationStation): controllers see the same `<instance>.<signal>` ports (`diagrams.station_interface`)
whether they drive the simulation or a robot. Channels, rates and limits come from `scenario.hardware`
(`adadex_drake.config.hardware`); the
message layouts are in `docs/hardware.md` and the codec modules `adadex_drake/systems/lcm_*.py`.

    hand.desired_state ─► HardwareSafetyFilter ─► split ─► RootPoseCommandEncoder ─► publish root command
                            ▲  ▲  ▲                    └─► HandCommandEncoder     ─► publish hand command
        MeasuredHandState ──┘  │  └── EStopDecoder ◄── subscribe e-stop
        ▲            ▲         └───── hand.status.time
        │            └ HandStatusDecoder ◄── subscribe hand status
        └ RootStatusDecoder ◄── subscribe root status
    TactileDecoder ◄── subscribe tactile            ObjectPoseDecoder ◄── subscribe ground truth (stand-in)
    LcmToPointCloud (per camera) ◄── subscribe clouds ─► ObjectPointCloudExtractor (crop, table, DBSCAN, FPS)
    MeasuredHandKinematics (kinematic-only plant) ─► HandPointCloud;  ─► SceneGraph ─► MeshCat

Exported ports:
  inputs:
    hand.desired_state (29): s_d = [p_WP, q_WP (wxyz), j (22)], the same as in simulation.
  outputs (the simulated station's names):
    hand.state_estimated (29), hand.velocity_estimated (28: w_WP, v_WP, j_dot), measured.
    tactile.force (6), tactile.intensity (6), tactile.in_contact (6), tactile.contact_points_W (18),
      tactile.patch (12), as the robot reports them.
    object.point_cloud (PointCloud, world frame): the cameras' clouds after the same crop, table
      removal, clustering and sampling as in simulation (no added noise: real depth is noisy already).
    hand.point_cloud ((M, 4) x y z part): the hand's surface posed at the *measured* state on a
      kinematic-only plant (the simulated station reads it from its plant).
  outputs (hardware only):
    hardware.command (29): the safe command actually sent; hardware.fault (1: FaultCode);
    hardware.fault_reason (str); object.pose_ground_truth (7: p_WO, q_WO; NaN unless the robot is the
      simulated stand-in `python -m adadex_drake.hardware_sim`).
  not on hardware: the simulated cameras' images, plant.* (ground truth and disturbances).

Start-up: build, then call `station.wait_for_robot(station_context)` before `Simulator.Initialize()`; it
waits (at most `hardware.startup_timeout`) for the robot's first status and fills the subscribers'
state, and raises HardwareStartupError with the URL and channels it listened on if nothing came.
"""

import dataclasses
import time

import numpy as np
from drake import (
    lcmt_allegro_command,
    lcmt_allegro_status,
    lcmt_drake_signal,
    lcmt_point_cloud,
)
from pydrake.geometry import Box, Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role, SceneGraph
from pydrake.lcm import DrakeLcm
from pydrake.math import RigidTransform
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem, PySerializer
from pydrake.systems.primitives import Demultiplexer

from adadex_drake.config.scenario import Scenario
from adadex_drake.diagrams.station_interface import TACTILE_PORTS, StationBase
from adadex_drake.hand.spec import NUM_JOINTS, shadow_hand_spec
from adadex_drake.planning.hand_kinematics import AddKinematicHand
from adadex_drake.systems.hand_point_cloud import HandPointCloud
from adadex_drake.systems.hardware_safety import FaultCode, HardwareSafetyFilter, HardwareStartupError
from adadex_drake.systems.lcm_estop import ESTOP_LAYOUT, EStopDecoder
from adadex_drake.systems.lcm_ground_truth import OBJECT_POSE_LAYOUT, ObjectPoseDecoder
from adadex_drake.systems.lcm_hand_command import HandCommandEncoder
from adadex_drake.systems.lcm_hand_status import HandStatusDecoder, check_hand_status
from adadex_drake.systems.lcm_point_cloud import LcmToPointCloud, check_point_cloud
from adadex_drake.systems.lcm_root_pose import ROOT_STATUS_LAYOUT, RootPoseCommandEncoder, RootStatusDecoder
from adadex_drake.systems.lcm_serializer import CheckedSerializer
from adadex_drake.systems.lcm_tactile import TactileDecoder, check_tactile
from adadex_drake.systems.measured_hand_state import MeasuredHandKinematics, MeasuredHandState
from adadex_drake.systems.object_point_cloud import ObjectPointCloudExtractor

__all__ = ["HardwareGraspStation", "MakeHardwareStation", "make_lcm"]

def make_lcm(url: str = "") -> DrakeLcm:
    """A DrakeLcm on `url`; empty means Drake's default (UDP multicast on the local network)."""
    return DrakeLcm(url) if url else DrakeLcm()


class HardwareGraspStation(StationBase):
    """The hardware station diagram plus handles (`lcm`, the subscribers, the safety filter).

    .. pydrake_system::

        name: HardwareGraspStation
        input_ports:
        - hand.desired_state
        output_ports:
        - hand.state_estimated
        - hand.velocity_estimated
        - tactile.force
        - tactile.intensity
        - tactile.in_contact
        - tactile.contact_points_W
        - tactile.patch
        - object.point_cloud
        - hand.point_cloud
        - hardware.command
        - hardware.fault
        - hardware.fault_reason
        - object.pose_ground_truth

    `plant` and `hand` are the kinematic-only model posed at the measured state (for MeshCat and the
    hand cloud); there is no object body and no simulated physics.
    """

    def __init__(self):
        super().__init__()
        self.lcm = None
        self.lcm_url = ""
        self.subscribers: dict = {}
        self.serializers: dict = {}
        self.channels: dict = {}
        self.safety: HardwareSafetyFilter | None = None
        self.kinematics: MeasuredHandKinematics | None = None
        self._required = ()

    # ---- start-up -----------------------------------------------------------------------------------
    def wait_for_robot(self, station_context, timeout: float | None = None, *, require_point_cloud: bool = True):
        """Waits for the robot's first hand and root status (and a cloud from every camera), then copies the
        latest received message of every channel into `station_context`'s subscribers.

        Call it before `Simulator.Initialize()`: systems that read the measured state in their
        initialization (the sequencer, the safety filter) then see the robot, not an empty message.
        Raises HardwareStartupError after `timeout` (default `hardware.startup_timeout`) wall seconds.
        """
        timeout = self.scenario.hardware.startup_timeout if timeout is None else timeout
        required = [n for n in self._required if require_point_cloud or not n.startswith("camera_")]
        deadline = time.monotonic() + timeout
        missing = list(required)
        while True:
            self.lcm.HandleSubscriptions(10)
            missing = [n for n in required if self.subscribers[n].WaitForMessage(0, None, 1e-4) == 0]
            if not missing:
                break
            if time.monotonic() > deadline:
                channels = ", ".join(f"{n} on {self.channels[n]!r}" for n in missing)
                raise HardwareStartupError(
                    f"no message from the robot within {timeout:.1f} s on LCM {self.lcm_url!r}: missing {channels}. "
                    "Is the robot's driver bridge (or `python -m adadex_drake.hardware_sim --lcm-url URL`) running "
                    "with the same URL and the same `hardware:` channel names?")
        self.copy_latest_messages(station_context)

    def copy_latest_messages(self, station_context) -> None:
        """Puts each subscriber's latest received message into `station_context` (nothing if none yet)."""
        for name, sub in self.subscribers.items():
            value = self.serializers[name].CreateDefaultValue()
            if sub.WaitForMessage(0, value, 1e-4) > 0:
                self.GetMutableSubsystemContext(sub, station_context).SetAbstractState(0, value.get_value())

    def fault(self, station_context) -> tuple[FaultCode, str]:
        """(fault code, reason) of the safety filter in `station_context`."""
        code = FaultCode(int(self.GetOutputPort("hardware.fault").Eval(station_context)[0]))
        return code, self.GetOutputPort("hardware.fault_reason").Eval(station_context)


def _add_table_visual(plant: MultibodyPlant, table) -> None:
    size = np.asarray(table.size, dtype=float)
    plant.RegisterVisualGeometry(plant.world_body(), RigidTransform([0.0, 0.0, table.top_z - size[2] / 2]),
                                 Box(*size), "table_visual", [0.76, 0.70, 0.60, 1.0])


def MakeHardwareStation(scenario: Scenario, meshcat: Meshcat | None = None, *, lcm=None) -> HardwareGraspStation:
    """Builds the LCM hardware interface for `scenario` (see the module docstring for the ports).

    Args:
      scenario: a validated Scenario; `scenario.hardware` gives channels, rates and limits.
      meshcat: if given, the measured hand (and the table) are drawn there.
      lcm: a DrakeLcm to use (e.g. a shared `DrakeLcm("memq://")` in tests); default
        `make_lcm(scenario.hardware.lcm_url)`.
    """
    scenario.validate()
    hw = scenario.hardware
    lcm = lcm if lcm is not None else make_lcm(hw.lcm_url)
    builder = DiagramBuilder()
    lcm_system = builder.AddNamedSystem("lcm", LcmInterfaceSystem(lcm))
    subscribers, serializers, channels = {}, {}, {}

    def subscribe(name, channel, lcm_type, check):
        serializer = CheckedSerializer(lcm_type, check, channel)
        sub = builder.AddNamedSystem(f"lcm_subscriber_{name}",
                                     LcmSubscriberSystem(channel=channel, serializer=serializer, lcm=lcm_system))
        subscribers[name], serializers[name], channels[name] = sub, serializer, channel
        return sub

    def publish(name, channel, lcm_type, period):
        return builder.AddNamedSystem(f"lcm_publisher_{name}", LcmPublisherSystem(
            channel=channel, serializer=PySerializer(lcm_type), lcm=lcm_system, publish_period=period))

    # ---- status in ---------------------------------------------------------------------------------
    hand_status = builder.AddNamedSystem("hand_status_decoder", HandStatusDecoder())
    builder.Connect(subscribe("hand_status", hw.hand_status_channel, lcmt_allegro_status, check_hand_status)
                    .get_output_port(), hand_status.get_message_input_port())
    root_status = builder.AddNamedSystem("root_status_decoder", RootStatusDecoder())
    builder.Connect(subscribe("root_status", hw.root_status_channel, lcmt_drake_signal, ROOT_STATUS_LAYOUT.check)
                    .get_output_port(), root_status.get_message_input_port())
    measured = builder.AddNamedSystem("measured_hand_state", MeasuredHandState())
    builder.Connect(root_status.get_values_output_port(), measured.get_root_status_input_port())
    builder.Connect(hand_status.get_position_output_port(), measured.get_joint_position_input_port())
    builder.Connect(hand_status.get_velocity_output_port(), measured.get_joint_velocity_input_port())

    tactile = builder.AddNamedSystem("tactile_decoder", TactileDecoder())
    builder.Connect(subscribe("tactile", hw.tactile_channel, lcmt_drake_signal, check_tactile).get_output_port(),
                    tactile.get_message_input_port())
    estop = builder.AddNamedSystem("estop_decoder", EStopDecoder())
    builder.Connect(subscribe("estop", hw.estop_channel, lcmt_drake_signal, ESTOP_LAYOUT.check).get_output_port(),
                    estop.get_message_input_port())
    truth = builder.AddNamedSystem("ground_truth_decoder", ObjectPoseDecoder())
    builder.Connect(subscribe("ground_truth", hw.ground_truth_channel, lcmt_drake_signal, OBJECT_POSE_LAYOUT.check)
                    .get_output_port(), truth.get_message_input_port())

    # ---- perception: camera clouds -> the same segmentation as in simulation -------------------------
    cloud_cfg = dataclasses.replace(scenario.point_cloud, table_top_z=scenario.table.top_z, depth_noise_std=0.0)
    extractor = builder.AddNamedSystem("object_point_cloud_extractor",
                                       ObjectPointCloudExtractor([c.name for c in hw.cameras], cloud_cfg))
    for cam in hw.cameras:
        decoder = builder.AddNamedSystem(f"point_cloud_decoder_{cam.name}", LcmToPointCloud(
            cam.frame, None if cam.frame == "world" else cam.X_WC.GetDeterministicValue()))
        sub = subscribe(f"camera_{cam.name}", cam.channel, lcmt_point_cloud,
                        lambda msg, frame=cam.frame: check_point_cloud(msg, frame))
        builder.Connect(sub.get_output_port(), decoder.get_message_input_port())
        builder.Connect(decoder.get_point_cloud_output_port(), extractor.get_camera_point_cloud_input_port(cam.name))

    # ---- commands out, through the safety filter ------------------------------------------------------
    safety = builder.AddNamedSystem("safety_filter", HardwareSafetyFilter(hw))
    builder.Connect(measured.get_state_output_port(), safety.get_measured_state_input_port())
    builder.Connect(hand_status.get_time_output_port(), safety.get_status_time_input_port())
    builder.Connect(estop.get_values_output_port(), safety.get_estop_input_port())
    split = builder.AddNamedSystem("command_split", Demultiplexer([7, NUM_JOINTS]))
    builder.Connect(safety.get_command_output_port(), split.get_input_port())
    root_cmd = builder.AddNamedSystem("root_command_encoder", RootPoseCommandEncoder())
    hand_cmd = builder.AddNamedSystem("hand_command_encoder", HandCommandEncoder())
    builder.Connect(split.get_output_port(0), root_cmd.get_input_port_values())
    builder.Connect(split.get_output_port(1), hand_cmd.get_command_input_port())
    builder.Connect(root_cmd.get_message_output_port(),
                    publish("root_command", hw.root_command_channel, lcmt_drake_signal,
                            hw.command_period).get_input_port())
    builder.Connect(hand_cmd.get_message_output_port(),
                    publish("hand_command", hw.hand_command_channel, lcmt_allegro_command,
                            hw.command_period).get_input_port())

    # ---- the measured hand on a kinematic-only plant: hand cloud and MeshCat ------------------------
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    plant = MultibodyPlant(0.0)
    plant.set_name("measured_hand_plant")
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    hand = AddKinematicHand(plant, shadow_hand_spec())
    _add_table_visual(plant, scenario.table)
    plant.Finalize()
    kinematics = builder.AddNamedSystem("measured_hand_kinematics", MeasuredHandKinematics(hand))
    builder.Connect(measured.get_state_output_port(), kinematics.get_state_input_port())
    builder.Connect(kinematics.get_geometry_pose_output_port(), scene_graph.get_source_pose_port(plant.get_source_id()))
    hand_cloud = builder.AddNamedSystem("hand_point_cloud", HandPointCloud(hand))
    builder.Connect(kinematics.get_body_poses_output_port(), hand_cloud.get_body_poses_input_port())
    if meshcat is not None:
        MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat,
                                       MeshcatVisualizerParams(role=Role.kIllustration, prefix="measured"))

    # ---- exports ------------------------------------------------------------------------------------
    builder.ExportInput(safety.get_desired_state_input_port(), "hand.desired_state")
    builder.ExportOutput(measured.get_state_output_port(), "hand.state_estimated")
    builder.ExportOutput(measured.get_velocity_output_port(), "hand.velocity_estimated")
    for port in TACTILE_PORTS:
        builder.ExportOutput(tactile.GetOutputPort(f"tactile.{port}"), f"tactile.{port}")
    builder.ExportOutput(extractor.get_point_cloud_output_port(), "object.point_cloud")
    builder.ExportOutput(hand_cloud.get_point_cloud_output_port(), "hand.point_cloud")
    builder.ExportOutput(safety.get_command_output_port(), "hardware.command")
    builder.ExportOutput(safety.get_fault_output_port(), "hardware.fault")
    builder.ExportOutput(safety.get_fault_reason_output_port(), "hardware.fault_reason")
    builder.ExportOutput(truth.get_values_output_port(), "object.pose_ground_truth")

    station = HardwareGraspStation()
    builder.BuildInto(station)
    station.set_name("grasp_station")
    station.scenario = scenario
    station.plant = plant
    station.scene_graph = scene_graph
    station.hand = hand
    station.meshcat = meshcat
    station.lcm = lcm
    station.lcm_url = lcm.get_lcm_url()
    station.subscribers = subscribers
    station.serializers = serializers
    station.channels = channels
    station.safety = safety
    station.kinematics = kinematics
    station._required = ("hand_status", "root_status", *(f"camera_{c.name}" for c in hw.cameras))
    return station
