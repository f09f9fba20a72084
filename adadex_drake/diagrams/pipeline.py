"""MakeGraspPipeline: the station, a grasp proposer, the sequencer and optionally the closed loop.

    object.point_cloud -> proposer (target_grasp) -> GraspSequencer -> hand.desired_state
    at pre-lift: station touch + hand cloud -> GraspRefinement (classify; adapt) -> sequencer.decision

The proposer is any system with an `object.point_cloud` input and a `target_grasp` (29) output: the
heuristic proposer, or the learned contact-map + pose generator (`LearnedGraspProposer`). The refinement
is any `GraspRefinement` (learned judge and corrector, or a baseline's); without one the sequencer lifts
right after settling (open loop). The station may be the simulation or the hardware interface: the
pipeline only uses ports both export.
"""

from dataclasses import dataclass

from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram, DiagramBuilder

from adadex_drake.config.scenario import Scenario
from adadex_drake.diagrams.station import GraspStation, MakeGraspStation
from adadex_drake.systems.grasp_sequencer import GraspSequencer
from adadex_drake.systems.heuristic_proposer_system import HeuristicGraspProposerSystem

# Station outputs the refinement reads (the visuo-tactile inputs of GraspRefinement).
_REFINEMENT_INPUTS = ("object.point_cloud", "tactile.in_contact", "tactile.intensity", "tactile.contact_points_W",
                      "hand.point_cloud", "hand.state_estimated")


@dataclass
class GraspPipeline:
    diagram: Diagram
    station: GraspStation
    proposer: object
    sequencer: GraspSequencer
    refinement: object = None

    def station_context(self, root_context):
        return self.station.GetMyMutableContextFromRoot(root_context)


def MakeGraspPipeline(scenario: Scenario, meshcat: Meshcat | None = None, *, proposer=None, refinement=None,
                      station: GraspStation | None = None) -> GraspPipeline:
    """Builds station + proposer + sequencer (+ refinement).

    Args:
      scenario: the station scenario (its `sequencer` section configures the stages).
      meshcat: optional MeshCat for visualisation.
      proposer: a system with ports `object.point_cloud` -> `target_grasp`; default the heuristic.
      refinement: an optional `GraspRefinement` closing the loop at the pre-lift moment.
      station: a prebuilt station (e.g. the hardware interface); default `MakeGraspStation(scenario, meshcat)`.
    """
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", station or MakeGraspStation(scenario, meshcat))
    if proposer is None:
        proposer = HeuristicGraspProposerSystem(table_top_z=scenario.table.top_z)
    builder.AddNamedSystem("proposer", proposer)
    sequencer = builder.AddNamedSystem(
        "sequencer", GraspSequencer(table_top_z=scenario.table.top_z, config=scenario.sequencer))
    builder.Connect(station.GetOutputPort("object.point_cloud"), proposer.GetInputPort("object.point_cloud"))
    builder.Connect(proposer.GetOutputPort("target_grasp"), sequencer.get_target_input_port())
    builder.Connect(station.GetOutputPort("hand.state_estimated"), sequencer.get_measured_state_input_port())
    builder.Connect(station.GetOutputPort("object.point_cloud"), sequencer.get_point_cloud_input_port())
    builder.Connect(sequencer.get_desired_state_output_port(), station.GetInputPort("hand.desired_state"))
    if refinement is not None:
        builder.AddNamedSystem("refinement", refinement)
        for name in _REFINEMENT_INPUTS:
            builder.Connect(station.GetOutputPort(name), refinement.GetInputPort(name))
        builder.Connect(sequencer.get_mode_output_port(), refinement.get_mode_input_port())
        builder.Connect(sequencer.get_status_output_port(), refinement.get_status_input_port())
        builder.Connect(refinement.get_decision_output_port(), sequencer.get_decision_input_port())
    diagram = builder.Build()
    diagram.set_name("grasp_pipeline")
    return GraspPipeline(diagram=diagram, station=station, proposer=proposer, sequencer=sequencer,
                         refinement=refinement)
