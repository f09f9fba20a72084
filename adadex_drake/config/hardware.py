"""Configuration of the LCM hardware interface: channels, rates, safety limits (the scenario's `hardware:`).

Plain data that a YAML scenario carries (see `assets/scenarios/hardware.yaml` for every field with its
meaning). Both sides read it: the controller's hardware station
(`adadex_drake.diagrams.hardware_station`) and the robot side (a real driver bridge, or the stand-in
`python -m adadex_drake.hardware_sim`). The message layouts on each channel are documented in
`docs/hardware.md` and in the codec modules `adadex_drake/systems/lcm_*.py`.

Units: seconds, metres, radians. Frames: W is the world frame of the scenario (z up, origin at the
table top's centre); the palm frame P is the hand's root (`adadex_drake.hand.spec`).

This module is a leaf of the package (it imports only pydrake's schema types) so configuration can be
loaded without building a diagram.
"""

# No `from __future__ import annotations` here: yaml_load_typed reads the dataclass field types at run
# time and does not resolve string annotations.
import math
from dataclasses import dataclass, field

from pydrake.common.schema import Transform

__all__ = ["HardwareCameraConfig", "HardwareConfig", "DEFAULT_CAMERA_NAMES"]

#: The simulated station's default cameras (`config.perception.default_cameras`), one channel each.
DEFAULT_CAMERA_NAMES = ("front_left", "front_right", "overhead")


@dataclass
class HardwareCameraConfig:
    """One RGB-D camera whose point cloud arrives as `lcmt_point_cloud` on `channel`.

    frame: the cloud's `frame_name`. "world" means the driver already publishes world-frame points
      (p_WQ); any other name means camera-frame points p_CQ, turned into world with `X_WC` (the
      extrinsic calibration; its `base_frame` is ignored, it is always relative to W). A message whose
      `frame_name` differs from `frame` is rejected (logged), so a mis-wired camera cannot inject
      points in the wrong frame.
    """

    name: str = "camera"
    channel: str = "ADADEX_POINT_CLOUD"
    frame: str = "world"
    X_WC: Transform = field(default_factory=Transform)


def _default_cameras() -> list:
    return [HardwareCameraConfig(name=n, channel=f"ADADEX_POINT_CLOUD_{n.upper()}", frame="world")
            for n in DEFAULT_CAMERA_NAMES]


@dataclass
class HardwareConfig:
    """Channels, rates and safety limits of the hardware (LCM) station.

    Channels (message type, who publishes):
      hand_command_channel   lcmt_allegro_command (22 joints)      controller -> robot
      root_command_channel   lcmt_drake_signal (7: X_WP)           controller -> robot (the arm)
      hand_status_channel    lcmt_allegro_status (22 joints)       robot -> controller
      root_status_channel    lcmt_drake_signal (13: X_WP, V_WP)    robot -> controller
      tactile_channel        lcmt_drake_signal (48: 6 pads x 8)    robot -> controller
      estop_channel          lcmt_drake_signal (1)                 anyone -> controller
      cameras[i].channel     lcmt_point_cloud                      camera driver -> controller
      ground_truth_channel   lcmt_drake_signal (7: X_WO)           the simulated stand-in only
    """

    #: LCM URL. Empty: Drake's default (UDP multicast, `udpm://239.255.76.67:7667?ttl=0`), what a real
    #: robot network uses. `--lcm-url` on the command line overrides it. `memq://` works in one process
    #: only. Big point clouds over udpm need a large receive buffer: append `&recv_buf_size=4194304`
    #: (and raise `net.core.rmem_max` to at least that).
    lcm_url: str = ""

    hand_command_channel: str = "ADADEX_HAND_COMMAND"
    root_command_channel: str = "ADADEX_ROOT_COMMAND"
    hand_status_channel: str = "ADADEX_HAND_STATUS"
    root_status_channel: str = "ADADEX_ROOT_STATUS"
    tactile_channel: str = "ADADEX_TACTILE_STATUS"
    estop_channel: str = "ADADEX_ESTOP"
    ground_truth_channel: str = "ADADEX_SIM_GROUND_TRUTH"
    cameras: list[HardwareCameraConfig] = field(default_factory=_default_cameras)

    #: Command publishing period, s (100 Hz: the sequencer's rate).
    command_period: float = 0.01
    #: Status (hand joints, root pose, ground truth) publishing period of the robot side, s.
    status_period: float = 0.01
    #: Tactile publishing period of the robot side, s (the simulated pads sample at 100 Hz).
    tactile_period: float = 0.01
    #: Point-cloud publishing period of the robot side, s. The controller needs a cloud only when it
    #: plans; each simulated cloud costs ~50 ms of rendering and noise, so the stand-in publishes at 1 Hz.
    point_cloud_period: float = 1.0

    #: If no new hand status arrives for this long the controller holds its last safe command and
    #: reports `hardware.fault` = STATUS_TIMEOUT (latched), s. 25 status periods: long enough for the
    #: jitter of two Python processes sharing a CPU (a simulated camera frame stalls the stand-in ~50 ms),
    #: short enough that a finger moves at most a few degrees blind.
    status_timeout: float = 0.25
    #: The clock the status watchdog measures `status_timeout` on. "wall" (real robots): the status
    #: must be silent that long on both the wall clock and the controller's context clock, so neither a
    #: controller stall (wall time runs, context time does not) nor the real-time-paced simulator's
    #: catch-up after it (the reverse) reads as a silent robot. "sim": the context clock only,
    #: deterministic for unpaced tests.
    watchdog_clock: str = "wall"
    #: Start-up waits this long (wall clock) for the first status before failing with a clear error, s.
    startup_timeout: float = 10.0

    #: Rate limits of the commands the controller sends. The sequencer's fastest segment (the approach
    #: pre-shape) peaks at ~4 rad/s at a joint and its reach at ~0.6 m/s; the limits leave headroom so
    #: they never alter a nominal grasp and only stop jumps (a bad target, a restarted planner).
    max_joint_speed: float = 8.0  # rad/s
    max_root_speed: float = 1.0  # m/s
    max_root_angular_speed: float = 3.0  # rad/s
    #: World-frame box the commanded palm origin is clamped to, m.
    workspace_min: list[float] = field(default_factory=lambda: [-0.6, -0.6, -0.05])
    workspace_max: list[float] = field(default_factory=lambda: [0.6, 0.6, 0.8])

    def validate(self) -> "HardwareConfig":
        """Checks every field; raises ValueError naming the bad one."""
        for name in ("hand_command_channel", "root_command_channel", "hand_status_channel",
                     "root_status_channel", "tactile_channel", "estop_channel", "ground_truth_channel"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name):
                raise ValueError(f"hardware.{name} must be a non-empty channel name")
        for name in ("command_period", "status_period", "tactile_period", "point_cloud_period",
                     "status_timeout", "startup_timeout", "max_joint_speed", "max_root_speed",
                     "max_root_angular_speed"):
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"hardware.{name} must be a finite number > 0, got {getattr(self, name)!r}")
            setattr(self, name, value)
        if self.watchdog_clock not in ("wall", "sim"):
            raise ValueError(f"hardware.watchdog_clock must be 'wall' or 'sim', got {self.watchdog_clock!r}")
        if self.status_timeout < 2 * self.status_period:
            raise ValueError(f"hardware.status_timeout ({self.status_timeout} s) must be at least two status "
                             f"periods ({2 * self.status_period} s), or ordinary jitter trips it")
        for name in ("workspace_min", "workspace_max"):
            v = getattr(self, name)
            if len(v) != 3 or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"hardware.{name} must be 3 finite numbers (x, y, z in W, m), got {v}")
        if any(lo >= hi for lo, hi in zip(self.workspace_min, self.workspace_max)):
            raise ValueError(f"hardware.workspace_min {self.workspace_min} must be below workspace_max "
                             f"{self.workspace_max} on every axis")
        if not self.cameras:
            raise ValueError("hardware.cameras is empty: the controller needs at least one point-cloud channel")
        names = [c.name for c in self.cameras]
        channels = [c.channel for c in self.cameras]
        if len(set(names)) != len(names) or not all(names):
            raise ValueError(f"hardware.cameras names must be unique and non-empty, got {names}")
        if len(set(channels)) != len(channels) or not all(channels):
            raise ValueError(f"hardware.cameras channels must be unique and non-empty, got {channels}")
        for c in self.cameras:
            if not c.frame:
                raise ValueError(f"hardware.cameras[{c.name}].frame must be 'world' or the camera's frame name")
        return self
