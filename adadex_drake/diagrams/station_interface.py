"""The port contract of the grasp stations, and the base both stations share.

The simulated station (`diagrams.station.MakeGraspStation`) and the LCM hardware interface
(`diagrams.hardware_station.MakeHardwareStation`) are siblings, as Drake's `ManipulationStation` and
`ManipulationStationHardwareInterface` are: a controller built for one runs on the other because both
export the ports below under the same names, sizes and value types (a test checks it).

Shared ports:
  inputs:
    hand.desired_state (29): s_d = [p_WP (m), q_WP (wxyz), j (22, rad)], the root's and joints' PD targets.
  outputs:
    hand.state_estimated (29), hand.velocity_estimated (28: w_WP, v_WP, j_dot)
    tactile.force (6, N), tactile.intensity (6, [0, 1]), tactile.in_contact (6, 0/1),
    tactile.contact_points_W (18, m), tactile.patch (12: area m^2, peak pressure Pa per pad)
    object.point_cloud (PointCloud, xyz + rgb, world frame W)
    hand.point_cloud ((M, 4) x y z part, W)
"""

from __future__ import annotations

from pydrake.systems.framework import Diagram

__all__ = ["SHARED_INPUT_PORTS", "SHARED_OUTPUT_PORTS", "TACTILE_PORTS", "StationBase"]

TACTILE_PORTS: tuple[str, ...] = ("force", "intensity", "in_contact", "contact_points_W", "patch")
"""The tactile signals, exported as ``tactile.<name>``."""

SHARED_INPUT_PORTS: tuple[str, ...] = ("hand.desired_state",)
SHARED_OUTPUT_PORTS: tuple[str, ...] = (
    "hand.state_estimated", "hand.velocity_estimated", *(f"tactile.{p}" for p in TACTILE_PORTS),
    "object.point_cloud", "hand.point_cloud")


class StationBase(Diagram):
    """A station diagram plus the handles set-up code needs; the ports are the controllers' interface.

    scenario: the Scenario it was built from; plant / hand: the simulated plant, or on hardware the
    kinematic-only model posed at the measured state; meshcat: where it draws, or None.
    """

    def __init__(self):
        super().__init__()
        self.scenario = None
        self.plant = None
        self.hand = None
        self.meshcat = None

    def plant_context(self, station_context):
        """The plant's context inside this station's context (the station may be nested in a pipeline)."""
        return self.GetMutableSubsystemContext(self.plant, station_context)
