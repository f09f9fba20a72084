# default.yaml under point contact: three spheres along each fingertip capsule (Scenario.point_pad_spheres,
# hand.model.AddPadSpheres), which has been the default since eval_v20. Kept so the commands of spheres_v19
# and eval_v20 (docs/results.md) run as they were written; tests/test_station.py checks it is default.yaml
# under point contact. Fields missing here keep the defaults of adadex_drake/config/scenario.py; those
# default.yaml sets otherwise are repeated.
contact: point
point_pad_spheres: 3
point_cloud:
  depth_noise_std: 0.001       # m, as in default.yaml
