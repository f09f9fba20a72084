# default.yaml with each fingertip pad its capsule alone under point contact (Scenario.point_pad_spheres: 0):
# one contact point per pad and object piece. Every point-contact table before eval_v20 and the data of the
# shipped weights ran with it; pass it with --scenario to rerun them (docs/results.md,
# adadex_drake/assets/weights/TRAINING.md). tests/test_station.py checks it is default.yaml with this one
# field. Fields missing here keep the defaults of adadex_drake/config/scenario.py; those default.yaml sets
# otherwise are repeated.
point_pad_spheres: 0
point_cloud:
  depth_noise_std: 0.001       # m, as in default.yaml
