"""A stand-in robot: the simulated station behind the hardware LCM channels.

    python -m adadex_drake.hardware_sim --lcm-url 'udpm://239.255.76.67:7667?ttl=0'   # then, elsewhere:
    python -m adadex_drake.simulate --hardware --lcm-url 'udpm://239.255.76.67:7667?ttl=0' --method heuristic

It runs `MakeGraspStation(scenario)` and speaks exactly what a real robot's driver
bridge must speak (see docs/hardware.md): it subscribes to the hand and root commands and publishes the
hand status, root status and tactile status at the scenario's `hardware.*_period` rates, and one
world-frame `lcmt_point_cloud` per camera (raw, table and all: the controller segments it) every
`hardware.point_cloud_period`. It also publishes the object's true pose on
`hardware.ground_truth_channel`, which a real robot does not have, so the controller can judge the
episode like the in-process simulation does.

The scene is set up like `eval.episode.run_episode`: the object placed from `--seed`, the hand parked at
`PARK_POSITION_W`. Physics is frozen until the first complete command arrives (status keeps flowing,
stamped with the robot's wall clock; the frozen scene's clouds, rendered once, are re-sent every
0.5 s), so a controller started later sees the same first point cloud as the in-process episode; then the
simulation runs paced at `--realtime-rate` (1.0: real time, which
keeps the controller's and the robot's timelines in lockstep). It exits when no command has arrived
for `--idle-exit` seconds after the controller started, or after `--max-time` simulated seconds.

The camera depth noise of `scenario.point_cloud.depth_noise_std` is applied here (a simulated camera
is noisy), drawn exactly as the in-process extractor draws it; the controller adds none.
"""

import argparse
import sys
import time

from adadex_drake.errors import INPUT_ERRORS, AdadexError, report_error

# Re-send period of the frozen scene's (cached) clouds before the first command, s.
_FROZEN_CLOUD_PERIOD = 0.5


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.hardware_sim", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default=None, help="scenario YAML (default: the shipped default.yaml)")
    p.add_argument("--object", default=None, help="registry name or mesh file; default the scenario's")
    p.add_argument("--scale", type=float, default=1.0, help="scale applied to a mesh file")
    p.add_argument("--seed", type=int, default=0, help="seed of the object placement and camera noise")
    p.add_argument("--contact", choices=["hydroelastic", "point"], default=None, help="contact model")
    p.add_argument("--lcm-url", default=None,
                   help="LCM URL (default: the scenario's hardware.lcm_url, else Drake's default udpm)")
    p.add_argument("--realtime-rate", type=float, default=1.0, help="target real-time rate (default 1.0)")
    p.add_argument("--max-time", type=float, default=120.0, help="simulated seconds before exiting")
    p.add_argument("--idle-exit", type=float, default=2.0,
                   help="exit after this many wall seconds without a command, once commands have started")
    p.add_argument("--startup-wait", type=float, default=120.0,
                   help="wall seconds to wait for the first command before giving up")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from adadex_drake.config.scenario import scenario_from_cli

    try:
        scenario = scenario_from_cli(args)
    except (AdadexError, *INPUT_ERRORS) as e:
        return report_error(e)
    robot = StandInRobot(scenario, realtime_rate=args.realtime_rate)
    print(f"hardware_sim: {scenario.object}, contact {scenario.contact}, seed {scenario.seed}, "
          f"LCM {robot.lcm.get_lcm_url()}", flush=True)
    return robot.run(max_time=args.max_time, idle_exit=args.idle_exit, startup_wait=args.startup_wait)


class StandInRobot:
    """The simulated station wired to the hardware channels (see the module docstring)."""

    def __init__(self, scenario, *, lcm=None, realtime_rate: float = 1.0):
        import numpy as np
        from drake import lcmt_allegro_command, lcmt_allegro_status, lcmt_drake_signal
        from pydrake.systems.analysis import Simulator
        from pydrake.systems.framework import DiagramBuilder
        from pydrake.systems.lcm import LcmInterfaceSystem, LcmPublisherSystem, LcmSubscriberSystem, PySerializer
        from pydrake.systems.primitives import Demultiplexer, Multiplexer

        from adadex_drake.diagrams.hardware_station import make_lcm
        from adadex_drake.diagrams.station import MakeGraspStation
        from adadex_drake.hand.spec import NUM_JOINTS
        from adadex_drake.systems.body_pose_selector import BodyPoseSelector
        from adadex_drake.systems.lcm_ground_truth import ObjectPoseEncoder
        from adadex_drake.systems.lcm_hand_command import HandCommandDecoder, check_hand_command
        from adadex_drake.systems.lcm_hand_status import HandStatusEncoder
        from adadex_drake.systems.lcm_root_pose import ROOT_COMMAND_LAYOUT, RootPoseCommandDecoder, RootStatusEncoder
        from adadex_drake.systems.lcm_serializer import CheckedSerializer
        from adadex_drake.systems.lcm_tactile import TactileEncoder
        from adadex_drake.systems.robot_command_hold import RobotCommandHold

        self.np = np
        self.scenario = scenario
        hw = scenario.hardware
        self.lcm = lcm if lcm is not None else make_lcm(hw.lcm_url)
        builder = DiagramBuilder()
        station = builder.AddNamedSystem("station", MakeGraspStation(scenario))
        self.station = station
        lcm_system = builder.AddNamedSystem("lcm", LcmInterfaceSystem(self.lcm))

        def publish(name, channel, lcm_type, period, source):
            pub = builder.AddNamedSystem(f"lcm_publisher_{name}", LcmPublisherSystem(
                channel=channel, serializer=PySerializer(lcm_type), lcm=lcm_system, publish_period=period))
            builder.Connect(source, pub.get_input_port())

        # Commands in.
        hand_sub = builder.AddNamedSystem("lcm_subscriber_hand_command", LcmSubscriberSystem(
            channel=hw.hand_command_channel, lcm=lcm_system,
            serializer=CheckedSerializer(lcmt_allegro_command, check_hand_command, hw.hand_command_channel)))
        root_sub = builder.AddNamedSystem("lcm_subscriber_root_command", LcmSubscriberSystem(
            channel=hw.root_command_channel, lcm=lcm_system,
            serializer=CheckedSerializer(lcmt_drake_signal, ROOT_COMMAND_LAYOUT.check, hw.root_command_channel)))
        self.command_subscribers = (hand_sub, root_sub)
        hand_dec = builder.AddNamedSystem("hand_command_decoder", HandCommandDecoder())
        root_dec = builder.AddNamedSystem("root_command_decoder", RootPoseCommandDecoder())
        builder.Connect(hand_sub.get_output_port(), hand_dec.get_message_input_port())
        builder.Connect(root_sub.get_output_port(), root_dec.get_message_input_port())
        hold = builder.AddNamedSystem("command_hold", RobotCommandHold(hw.command_period))
        self.hold = hold
        builder.Connect(root_dec.get_values_output_port(), hold.get_root_command_input_port())
        builder.Connect(hand_dec.get_command_output_port(), hold.get_joint_command_input_port())
        builder.Connect(station.GetOutputPort("hand.state_estimated"), hold.get_measured_state_input_port())
        builder.Connect(hold.get_desired_state_output_port(), station.GetInputPort("hand.desired_state"))

        # Status out.
        s_split = builder.AddNamedSystem("state_split", Demultiplexer([7, NUM_JOINTS]))
        v_split = builder.AddNamedSystem("velocity_split", Demultiplexer([6, NUM_JOINTS]))
        d_split = builder.AddNamedSystem("command_split", Demultiplexer([7, NUM_JOINTS]))
        builder.Connect(station.GetOutputPort("hand.state_estimated"), s_split.get_input_port())
        builder.Connect(station.GetOutputPort("hand.velocity_estimated"), v_split.get_input_port())
        builder.Connect(hold.get_desired_state_output_port(), d_split.get_input_port())
        status = builder.AddNamedSystem("hand_status_encoder", HandStatusEncoder())
        builder.Connect(s_split.get_output_port(1), status.GetInputPort("hand.joint_position_measured"))
        builder.Connect(v_split.get_output_port(1), status.GetInputPort("hand.joint_velocity_estimated"))
        builder.Connect(d_split.get_output_port(1), status.GetInputPort("hand.joint_position_commanded"))
        publish("hand_status", hw.hand_status_channel, lcmt_allegro_status, hw.status_period,
                status.get_message_output_port())
        root = builder.AddNamedSystem("root_status_mux", Multiplexer([7, 6]))
        builder.Connect(s_split.get_output_port(0), root.get_input_port(0))
        builder.Connect(v_split.get_output_port(0), root.get_input_port(1))
        root_enc = builder.AddNamedSystem("root_status_encoder", RootStatusEncoder())
        builder.Connect(root.get_output_port(), root_enc.get_input_port_values())
        publish("root_status", hw.root_status_channel, lcmt_drake_signal, hw.status_period,
                root_enc.get_message_output_port())
        tactile = builder.AddNamedSystem("tactile_encoder", TactileEncoder())
        for port in ("force", "intensity", "in_contact", "contact_points_W", "patch"):
            builder.Connect(station.GetOutputPort(f"tactile.{port}"), tactile.GetInputPort(f"tactile.{port}"))
        publish("tactile", hw.tactile_channel, lcmt_drake_signal, hw.tactile_period, tactile.get_message_output_port())
        selector = builder.AddNamedSystem("object_pose", BodyPoseSelector(station.object_body.index(), "object.pose"))
        builder.Connect(station.GetOutputPort("plant.body_poses"), selector.get_body_poses_input_port())
        truth = builder.AddNamedSystem("ground_truth_encoder", ObjectPoseEncoder())
        builder.Connect(selector.get_pose_output_port(), truth.get_input_port_values())
        publish("ground_truth", hw.ground_truth_channel, lcmt_drake_signal, hw.status_period,
                truth.get_message_output_port())

        self.diagram = builder.Build()
        self.simulator = Simulator(self.diagram)
        self.simulator.set_target_realtime_rate(realtime_rate)
        self.context = self.simulator.get_mutable_context()
        self.station_context = station.GetMyMutableContextFromRoot(self.context)
        self._cameras = []
        for cam in hw.cameras:
            name = f"depth_to_point_cloud_{cam.name}"
            if not station.HasSubsystemNamed(name):
                raise ValueError(f"hardware_sim: hardware.cameras has {cam.name!r} but the simulated station has no "
                                 f"such camera (its cameras are the scenario's `cameras`, default "
                                 f"front_left, front_right, overhead)")
            sensor = station.GetSubsystemByName(f"rgbd_sensor_{cam.name}")
            self._cameras.append((cam, station.GetSubsystemByName(name), sensor))
        self._setup_scene()

    # ---- scene ------------------------------------------------------------------------------------------
    def _setup_scene(self):
        from adadex_drake.eval.episode import PARK_POSITION_W
        from adadex_drake.hand.model import chart_centred_on
        from adadex_drake.hand.state import HandState

        np = self.np
        rng = np.random.default_rng(self.scenario.seed)
        self.X_WO0 = self.station.place_object(self.station_context, rng)
        park = HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22))
        self.station.hand.set_hand_state(self.station.plant_context(self.station_context), park)
        self.station.set_root_chart(self.station_context, chart_centred_on(park))

    def _recentre_chart(self):
        """Keeps the plant's root chart within 20 deg of the commanded orientation (see hand.model)."""
        from pydrake.common.eigen_geometry import Quaternion
        from pydrake.math import RigidTransform, RotationMatrix

        np = self.np
        s_d = self.hold.get_desired_state_output_port().Eval(self.hold.GetMyContextFromRoot(self.context))
        X_WR = self.station.hand.root_chart(self.station.plant_context(self.station_context))
        R_d = RotationMatrix(Quaternion(s_d[3:7] / np.linalg.norm(s_d[3:7])))
        angle = (X_WR.rotation().inverse() @ R_d).ToAngleAxis().angle()
        if angle > np.deg2rad(20.0):
            self.station.set_root_chart(self.station_context, RigidTransform(R_d, s_d[:3]))

    # ---- point clouds -------------------------------------------------------------------------------------
    def publish_point_clouds(self, physics_time: float, utime: int) -> list:
        """Renders every camera, adds depth noise as the in-process extractor does (seeded by the physics
        time), and publishes each camera's finite points on its channel; returns [(channel, message)]."""
        from adadex_drake.systems.lcm_point_cloud import point_cloud_message
        from adadex_drake.systems.object_point_cloud import add_depth_noise
        from adadex_drake.systems.point_cloud_utils import point_cloud_to_numpy

        np = self.np
        cfg = self.scenario.point_cloud
        time_us = int(round(physics_time * 1e6)) & 0xFFFFFFFFFFFFFFFF
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, time_us]))
        sent = []
        for cam, to_cloud, sensor in self._cameras:
            cloud = to_cloud.point_cloud_output_port().Eval(
                self.station.GetSubsystemContext(to_cloud, self.station_context))
            X_WC = sensor.body_pose_in_world_output_port().Eval(
                self.station.GetSubsystemContext(sensor, self.station_context))
            xyz, rgb = point_cloud_to_numpy(cloud)
            finite = np.all(np.isfinite(xyz), axis=1)
            xyz, rgb = xyz[finite], rgb[finite]
            if cfg.depth_noise_std > 0 and len(xyz):
                xyz = add_depth_noise(xyz, X_WC, cfg.depth_noise_std, rng)
            if cam.frame != "world":
                X_CW = cam.X_WC.GetDeterministicValue().inverse()
                xyz = xyz @ X_CW.rotation().matrix().T + X_CW.translation()
            msg = point_cloud_message(xyz, rgb, frame_name=cam.frame, utime=utime)
            self.lcm.Publish(cam.channel, msg.encode())
            sent.append((cam.channel, msg))
        return sent

    def _commands_received(self) -> int:
        return min(sub.WaitForMessage(0, None, 1e-4) for sub in self.command_subscribers)

    # ---- main loop ------------------------------------------------------------------------------------------
    def run(self, *, max_time: float, idle_exit: float, startup_wait: float) -> int:
        hw = self.scenario.hardware
        wall0 = time.monotonic()
        # Frozen until a controller sends a complete command: status flows, stamped with the wall clock.
        # The frozen scene's clouds are rendered once and re-sent (new stamps) every _FROZEN_CLOUD_PERIOD,
        # so a controller that starts late gets them soon without the stand-in spending CPU on renders.
        next_cloud, frozen_clouds = 0.0, None
        while self._commands_received() == 0:
            elapsed = time.monotonic() - wall0
            if elapsed > startup_wait:
                print(f"hardware_sim: no command within {startup_wait:.0f} s; exiting", file=sys.stderr)
                return 1
            self.context.SetTime(elapsed)
            self.diagram.ForcedPublish(self.context)
            if elapsed >= next_cloud:
                if frozen_clouds is None:
                    frozen_clouds = self.publish_point_clouds(0.0, round(elapsed * 1e6))
                else:
                    for channel, msg in frozen_clouds:
                        msg.utime = round(elapsed * 1e6)
                        self.lcm.Publish(channel, msg.encode())
                next_cloud = elapsed + min(_FROZEN_CLOUD_PERIOD, hw.point_cloud_period)
            self.lcm.HandleSubscriptions(int(hw.status_period * 1000))
        t_start = self.context.get_time()
        print(f"hardware_sim: first command after {t_start:.2f} s; running", flush=True)
        self.simulator.Initialize()
        last_count, last_command_wall = self._commands_received(), time.monotonic()
        next_cloud = t_start + hw.point_cloud_period
        while self.context.get_time() - t_start < max_time:
            self.simulator.AdvanceTo(self.context.get_time() + hw.command_period)
            self._recentre_chart()
            t = self.context.get_time()
            if t >= next_cloud:
                self.publish_point_clouds(t - t_start, round(t * 1e6))
                next_cloud = t + hw.point_cloud_period
            count = self._commands_received()
            if count != last_count:
                last_count, last_command_wall = count, time.monotonic()
            elif time.monotonic() - last_command_wall > idle_exit:
                print(f"hardware_sim: no command for {idle_exit:.1f} s; exiting at t = {t - t_start:.2f} s", flush=True)
                return 0
        print(f"hardware_sim: reached --max-time {max_time:.0f} s; exiting", flush=True)
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
