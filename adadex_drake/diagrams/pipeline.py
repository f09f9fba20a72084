"""MakeGraspPipeline: the station plus a grasp proposer and the sequencer, as one diagram.

    object.point_cloud -> proposer (target_grasp) -> GraspSequencer -> hand.desired_state

The proposer is any system with an `object.point_cloud` input and a `target_grasp` (29) output: the
heuristic proposer now, the learned contact-map + pose generator later.
"""

from dataclasses import dataclass

from pydrake.geometry import Meshcat
from pydrake.systems.framework import Diagram, DiagramBuilder

from adadex_drake.diagrams.station import GraspStation, MakeGraspStation
from adadex_drake.scenario import Scenario
from adadex_drake.systems.grasp_sequencer import GraspSequencer
from adadex_drake.systems.heuristic_proposer_system import HeuristicGraspProposerSystem


@dataclass
class GraspPipeline:
    diagram: Diagram
    station: GraspStation
    proposer: object
    sequencer: GraspSequencer

    def station_context(self, root_context):
        return self.station.GetMyMutableContextFromRoot(root_context)


def MakeGraspPipeline(scenario: Scenario, meshcat: Meshcat | None = None, *, proposer=None) -> GraspPipeline:
    """Builds station + proposer + sequencer.

    Args:
      scenario: the station scenario (its `sequencer` section configures the stages).
      meshcat: optional MeshCat for visualisation.
      proposer: a LeafSystem with ports `object.point_cloud` -> `target_grasp`; default the heuristic.
    """
    builder = DiagramBuilder()
    station = builder.AddNamedSystem("station", MakeGraspStation(scenario, meshcat))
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
    diagram = builder.Build()
    diagram.set_name("grasp_pipeline")
    return GraspPipeline(diagram=diagram, station=station, proposer=proposer, sequencer=sequencer)
