# default.yaml under point contact with three spheres along each fingertip capsule
# (Scenario.point_pad_spheres, hand.model.AddPadSpheres): a pad lying along a face presses it at several
# points, which resist a twist about the pinch. A development option; see docs/closed_loop.md. Fields
# missing here keep the defaults of adadex_drake/config/scenario.py; those default.yaml sets otherwise are
# repeated (tests/test_station.py checks the two files differ in these two fields only).
contact: point                 # the spheres apply to point contact only
point_pad_spheres: 3
point_cloud:
  depth_noise_std: 0.001       # m, as in default.yaml
