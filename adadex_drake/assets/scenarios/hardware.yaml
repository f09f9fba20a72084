# Grasp-station scenario for the LCM hardware mode (a real hand, or `python -m adadex_drake.hardware_sim`).
# Every field is optional; missing ones keep the defaults documented in adadex_drake/config/scenario.py and
# adadex_drake/config/hardware.py. Frames: world z up, origin at the table top's centre.
# The scene fields below are the stand-in robot's scene (hardware_sim simulates it); the controller uses
# only table (for the perception crop), point_cloud (segmentation), tactile, sequencer and hardware.
object: box_00
object_scale: 1.0
contact: hydroelastic          # hydroelastic (compliant fingertips) | point
seed: 0
plant:
  time_step: 0.005             # s; SAP-family solver needed by the implicit PD
  discrete_contact_approximation: lagged
table:
  size: [0.8, 0.8, 0.05]
  top_z: 0.0
  friction: 0.5
placement:
  center_xy: [0.0, 0.0]
  xy_jitter: 0.03
  yaw_range: 3.14159
point_cloud:
  num_points: 1024
  depth_noise_std: 0.001       # m, per-pixel depth noise of the simulated RGB-D cameras
tactile:
  contact_threshold: 0.01      # N (the paper's threshold)
  saturation_force: 10.0       # N
  mapping_radius: 0.012        # m
sequencer:
  lift_height: 0.2             # m
  hold_time: 1.0               # s
hardware:
  # LCM URL; empty = Drake's default udpm://239.255.76.67:7667?ttl=0. --lcm-url overrides it. Big clouds
  # over udpm need a large receive buffer: append &recv_buf_size=4194304 (and net.core.rmem_max >= that).
  lcm_url: ""
  # Channels (see docs/hardware.md for every layout; units SI, frames: world W, palm P, object O).
  hand_command_channel: ADADEX_HAND_COMMAND    # lcmt_allegro_command, 22 joint targets (rad); controller -> robot
  root_command_channel: ADADEX_ROOT_COMMAND    # lcmt_drake_signal 7: p_WP (m), q_WP (wxyz); controller -> arm
  hand_status_channel: ADADEX_HAND_STATUS      # lcmt_allegro_status, 22 joints; robot -> controller
  root_status_channel: ADADEX_ROOT_STATUS      # lcmt_drake_signal 13: p_WP, q_WP, w_WP, v_WP; robot -> controller
  tactile_channel: ADADEX_TACTILE_STATUS       # lcmt_drake_signal 48: 6 pads x 8; robot -> controller
  estop_channel: ADADEX_ESTOP                  # lcmt_drake_signal 1: estop = 1 latches the stop
  ground_truth_channel: ADADEX_SIM_GROUND_TRUTH  # lcmt_drake_signal 7: p_WO, q_WO; the stand-in only
  cameras:                                     # one lcmt_point_cloud channel per RGB-D camera
    - {name: front_left, channel: ADADEX_POINT_CLOUD_FRONT_LEFT, frame: world}
    - {name: front_right, channel: ADADEX_POINT_CLOUD_FRONT_RIGHT, frame: world}
    - {name: overhead, channel: ADADEX_POINT_CLOUD_OVERHEAD, frame: world}
    # A driver that publishes camera-frame points: frame: <its frame_name>, plus the calibration, e.g.
    #   X_WC: {translation: [0.4, 0.0, 0.5], rotation: !Rpy {deg: [-150, 0, 90]}}
  command_period: 0.01         # s, controller -> robot (100 Hz, the sequencer's rate)
  status_period: 0.01          # s, robot -> controller (hand, root, ground truth)
  tactile_period: 0.01         # s
  point_cloud_period: 1.0      # s, the stand-in's camera rate (each simulated frame costs ~50 ms of CPU)
  status_timeout: 0.25         # s without a new hand status -> hold the last safe command, fault (latched)
  watchdog_clock: wall         # wall (real robots) | sim (unpaced in-process tests)
  startup_timeout: 10.0        # s to wait for the robot's first status before failing with a clear error
  max_joint_speed: 8.0         # rad/s, command rate limit per joint (joints are also clamped to their limits)
  max_root_speed: 1.0          # m/s, palm origin
  max_root_angular_speed: 3.0  # rad/s, palm orientation
  workspace_min: [-0.6, -0.6, -0.05]  # m, world box the commanded palm origin is clamped to
  workspace_max: [0.6, 0.6, 0.8]
