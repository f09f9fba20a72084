# Default grasp-station scenario. Every field is optional; missing ones keep the defaults documented in
# adadex_drake/config/scenario.py. Frames: world z up, origin at the table top's centre.
object: box_00
object_scale: 1.0
contact: hydroelastic          # hydroelastic (compliant fingertips) | point
point_pad_spheres: 3           # under point contact: spheres along each fingertip capsule (0: the capsule alone)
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
# hardware: the LCM hardware interface (MakeHardwareStation(...), python -m adadex_drake.hardware_sim,
# python -m adadex_drake.simulate --hardware); defaults in adadex_drake/config/hardware.py, every field
# documented in hardware.yaml next to this file.
