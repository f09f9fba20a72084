"""Settings of the grasp sequencer and its reach planner (`systems.grasp_sequencer`, `planning.reach_planner`).

Plain dataclasses (loaded with `yaml_load_typed` as the scenario's `sequencer:` section); importing this
module imports no planner or solver.
"""

from dataclasses import dataclass, field

__all__ = ["ReachConfig", "SequencerConfig"]


@dataclass
class ReachConfig:
    """Pre-grasp planning parameters (metres)."""

    backoff: float = 0.06  # nominal pre-grasp distance along the palm normal
    max_backoff: float = 0.15  # the planner widens the back-off up to this if the nominal one is infeasible
    clearance: float = 0.008  # minimum hand-to-object and hand-to-table distance at the pre-grasp
    # Pre-shape: every finger pad drawn back this far along its normal from the grasp (PadKinematics).
    open_distance: float = 0.03
    approach_waypoints: int = 8
    contact_zone: float = 0.02  # last part of the approach that may touch (fingers meet the surface)

    def __post_init__(self):
        self.validate()

    def validate(self) -> "ReachConfig":
        if not 0 < self.backoff <= self.max_backoff:
            raise ValueError(f"ReachConfig: need 0 < backoff ({self.backoff}) <= max_backoff ({self.max_backoff})")
        if self.clearance < 0:
            raise ValueError("ReachConfig: clearance must be >= 0")
        return self


@dataclass
class SequencerConfig:
    """Stage timing (s), speeds (m/s) and grasp parameters (m, rad)."""

    period: float = 0.01  # update and command rate: 100 Hz
    reach_speed: float = 0.4  # palm speed towards the pre-grasp
    min_reach_time: float = 0.4
    approach_time: float = 0.6
    close_time: float = 0.5
    settle_time: float = 0.3
    release_time: float = 0.3
    lift_time: float = 1.0
    hold_time: float = 1.0
    lift_height: float = 0.2  # paper / UniDexGrasp goal: 0.2 m above the start
    # The closing target pushes every finger pad this far along its outward normal, past the surface the
    # grasp target touches, so the PD presses: ~2 cm is ~0.3 rad at the finger joints, i.e. ~1 Nm with
    # kp 3-4 Nm/rad, ~10 N at a fingertip, bounded by the effort limits.
    squeeze_depth: float = 0.02
    # After a dropped lift (Decision.LOOK_AGAIN) the palm goes here (world, m: the episode's park position,
    # from which the cameras see the object unoccluded) and waits `look_time` for the object to come to rest.
    look_position: list[float] = field(default_factory=lambda: [0.0, 0.45, 0.45])
    look_time: float = 0.5
    # After a look (REOBSERVE), lift farther by as much as the object's cloud now rests lower than the cloud
    # at the start (its centroid's height, at most `max_lift_extension` m): the lift's goal is the object
    # `lift_height` above where it stood, and a drop that turned a bottle over left it lower. A sink below
    # `min_lift_extension` is the clouds' noise (an object that slid), and the lift stays `lift_height`. Off:
    # every lift is `lift_height`. (A method sets it; the success criterion is unchanged: `eval.success`.)
    regain_rest_height: bool = False
    min_lift_extension: float = 0.01
    max_lift_extension: float = 0.1
    reach: ReachConfig = field(default_factory=ReachConfig)

    def __post_init__(self):
        self.validate()

    def validate(self) -> "SequencerConfig":
        for name in ("period", "approach_time", "close_time", "lift_time", "hold_time"):
            if getattr(self, name) <= 0:
                raise ValueError(f"SequencerConfig.{name} must be > 0")
        if len(self.look_position) != 3:
            raise ValueError(f"SequencerConfig.look_position must be (x, y, z), got {self.look_position}")
        if self.look_time <= 0:
            raise ValueError("SequencerConfig.look_time must be > 0")
        if self.lift_height < 0:
            raise ValueError("SequencerConfig.lift_height must be >= 0")
        if not 0 <= self.min_lift_extension <= self.max_lift_extension:
            raise ValueError(f"SequencerConfig: need 0 <= min_lift_extension ({self.min_lift_extension}) <= "
                             f"max_lift_extension ({self.max_lift_extension})")
        self.reach.validate()
        return self
