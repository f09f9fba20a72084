"""Every configuration schema of the package, one home: plain dataclasses loaded from YAML with Drake's
`yaml_load_typed` (`loader.load_typed_config`), each with a `validate()` that raises ValueError naming the
field. Importing this package imports no planner, solver or network.

- `scenario.Scenario`: the simulated world (plant, table, object, placement, cameras, point cloud,
  tactile, sequencer, hardware sections); `load_scenario`, `Scenario.for_trial(object, seed)`.
- `perception.PointCloudConfig`, `perception.default_cameras`: the cameras and the cloud extraction.
- `tactile.TactileConfig`; `hardware.HardwareConfig` (LCM channels, rates, safety limits);
  `sequencer.SequencerConfig`, `sequencer.ReachConfig` (stage timing, the reach planner).
"""
