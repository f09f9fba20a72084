"""The scenario: everything that defines a grasp station, as dataclasses loaded from YAML.

Load with `load_scenario(filename=...)` or `load_scenario(data="...")`; the shipped default is
`assets/scenarios/default.yaml`. Values not given keep the defaults below. `yaml_load_typed` assigns
fields after construction (it skips `__post_init__`), so `load_scenario` validates explicitly.

Frames: the world W has z up and its origin on the table top's centre (so `table.top_z` is normally 0).
"""

import copy
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path

from pydrake.multibody.plant import MultibodyPlantConfig
from pydrake.systems.sensors import CameraConfig

from adadex_drake.config.hardware import HardwareConfig
from adadex_drake.config.loader import load_typed_config
from adadex_drake.config.perception import PointCloudConfig
from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.config.tactile import TactileConfig

CONTACT_MODELS = {
    # Our names -> Drake's contact_model strings. Both run Drake's hydroelastic_with_fallback: the object is
    # compliant hydroelastic in both, so it rests on the rigid table on a contact patch (Drake's point contact
    # reports one point per geometry pair, and a flat or thin object sinks into the table on one point).
    # What differs is the hand: "point" strips its hydroelastic properties, so the hand touches through point
    # contact (cheaper; the evaluation tables' default), "hydroelastic" keeps its compliant skin.
    "hydroelastic": "hydroelastic_with_fallback",
    "point": "hydroelastic_with_fallback",
}


def _default_plant_config() -> MultibodyPlantConfig:
    # 5 ms: the largest step at which the compliant fingertips' hydroelastic contact stays smooth under SAP
    # (lagged); halving it doubled run time with no change in grasp outcome in our trials. Polygon contact
    # surfaces are Drake's default and the cheapest.
    return MultibodyPlantConfig(time_step=0.005, discrete_contact_approximation="lagged",
                                contact_model="hydroelastic_with_fallback")


@dataclass
class TableConfig:
    size: list[float] = field(default_factory=lambda: [0.8, 0.8, 0.05])  # m (x, y, thickness)
    top_z: float = 0.0  # world z of the table top
    # Laminate/wood against plastic: mu ~ 0.5. Lower than the hand's skin so objects slide out of a weak
    # grasp rather than sticking to the table.
    friction: float = 0.5


@dataclass
class PlacementConfig:
    """Where the object is put on the table (world frame); randomized from the trial seed."""

    center_xy: list[float] = field(default_factory=lambda: [0.0, 0.0])  # m
    xy_jitter: float = 0.03  # m, uniform in a disc of this radius
    yaw_range: float = 3.14159  # rad, uniform yaw in [-yaw_range, yaw_range]


@dataclass
class Scenario:
    """A grasp station scenario.

    object: a registry name (see `python -m adadex_drake.simulate --list-objects`) or a mesh file path.
    contact: "hydroelastic" (the hand's compliant skin makes hydroelastic contact) or "point" (the hand
      touches through point contact). In both the object is compliant hydroelastic and rests on the rigid
      table through a contact patch (see CONTACT_MODELS).
    object_collision: "auto" (the convex hull for a convex object, a convex decomposition otherwise; see
      `diagrams.station.object_collision_mode`), "convex_hull" or "convex_decomposition"; "mesh" (a rigid
      hydroelastic mesh; non-convex objects sink into the table on it) for comparison.
    """

    object: str = "box_00"
    object_scale: float = 1.0
    object_collision: str = "auto"
    contact: str = "hydroelastic"
    #: Under contact "hydroelastic": "all" (every link's skin compliant) or "pads" (only the links with a
    #: tactile pad, the distal links and the palm; the others touch through point contact). "pads" runs the
    #: default episode 1.6-2x faster but moves the grip's force between the links (docs/performance.md).
    hand_skin: str = "all"
    #: Under contact "point": n >= 2 spheres of the capsule's radius along each fingertip capsule as well
    #: (`hand.model.AddPadSpheres`): a pad lying along a face presses it at several points, which resist a
    #: twist about the pinch (one contact point per pad resists none; docs/closed_loop.md), or 0 for the
    #: capsule alone (every point-contact table before eval_v20 and the shipped weights' data:
    #: assets/scenarios/capsule_pads.yaml). No effect under "hydroelastic", whose compliant pads touch
    #: through patches.
    point_pad_spheres: int = 3
    seed: int = 0
    plant: MultibodyPlantConfig = field(default_factory=_default_plant_config)
    table: TableConfig = field(default_factory=TableConfig)
    placement: PlacementConfig = field(default_factory=PlacementConfig)
    cameras: list[CameraConfig] = field(default_factory=list)  #; empty = default_cameras()
    point_cloud: PointCloudConfig = field(default_factory=PointCloudConfig)
    tactile: TactileConfig = field(default_factory=TactileConfig)
    sequencer: SequencerConfig = field(default_factory=SequencerConfig)
    #: The LCM hardware interface (channels, rates, safety limits); used by `MakeHardwareStation(...)`
    #: and `python -m adadex_drake.hardware_sim`. See `assets/scenarios/hardware.yaml`.
    hardware: HardwareConfig = field(default_factory=HardwareConfig)

    def validate(self) -> "Scenario":
        if self.contact not in CONTACT_MODELS:
            raise ValueError(f"scenario.contact must be one of {sorted(CONTACT_MODELS)}, got {self.contact!r}")
        if self.object_collision not in ("auto", "mesh", "convex_hull", "convex_decomposition"):
            raise ValueError(f"scenario.object_collision {self.object_collision!r} is not a collision mode")
        if self.point_pad_spheres == 1 or self.point_pad_spheres < 0:
            raise ValueError(f"scenario.point_pad_spheres must be 0 or >= 2, got {self.point_pad_spheres}")
        if self.hand_skin not in ("pads", "all"):
            raise ValueError(f"scenario.hand_skin must be 'pads' or 'all', got {self.hand_skin!r}")
        if self.object_scale <= 0:
            raise ValueError("scenario.object_scale must be > 0")
        if self.plant.time_step <= 0:
            raise ValueError("the station needs a discrete plant: plant.time_step must be > 0")
        if self.plant.discrete_contact_approximation not in ("sap", "similar", "lagged"):
            raise ValueError("implicit PD needs a SAP-family solver: plant.discrete_contact_approximation must "
                             "be sap, similar or lagged")
        self.plant.contact_model = CONTACT_MODELS[self.contact]  # derived from `contact`: kept in step
        for section in (self.point_cloud, self.tactile, self.sequencer, self.hardware):
            section.validate()
        return self

    def for_trial(self, object: str, seed: int, *, scale: float | None = None) -> "Scenario":
        """A validated copy for one trial or shard: `object` (a registry name or a mesh path), its scale
        (default this scenario's), the placement seed `seed` and the camera noise seed `seed % 2**31`.
        This scenario is not changed."""
        trial = copy.deepcopy(self)
        trial.object = object
        trial.object_scale = self.object_scale if scale is None else float(scale)
        trial.seed = int(seed)
        trial.point_cloud.seed = int(seed) % (2**31)
        return trial.validate()



def default_scenario_path() -> Path:
    return Path(str(resources.files("adadex_drake") / "assets" / "scenarios" / "default.yaml"))


def load_scenario(*, filename: str | Path | None = None, data: str | None = None) -> Scenario:
    """Reads a Scenario from a YAML file or string (defaults fill what is missing) and validates it."""
    return load_typed_config(Scenario, filename=filename, data=data, default_path=default_scenario_path(),
                             what="scenario file")


def scenario_from_cli(args, *, default_object: str | None = None) -> Scenario:
    """The scenario of a command line with the usual options (``--scenario``, ``--object``, ``--scale``,
    ``--seed``, ``--contact``, optionally ``--lcm-url``): the file's, overridden by the options, validated.
    Raises ValueError, FileNotFoundError or KeyError on bad input (the commands print it and exit 2)."""
    scenario = load_scenario(filename=args.scenario)
    scenario = scenario.for_trial(args.object or scenario.object or default_object, args.seed, scale=args.scale)
    if args.contact:
        scenario.contact = args.contact
    if getattr(args, "lcm_url", None) is not None:
        scenario.hardware.lcm_url = args.lcm_url
    return scenario.validate()
