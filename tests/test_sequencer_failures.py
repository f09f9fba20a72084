"""The grasp sequencer's failure branches, on the sequencer alone (fixed inputs, no physics): each one
ends in FAILED with a reason that names what went wrong, and stops commanding new stages."""

import numpy as np
import trimesh
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantValueSource, ConstantVectorSource

from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.hand.state import STATE_DIM, HandState
from adadex_drake.objects import get_object
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer
from adadex_drake.systems.grasp_sequencer import Decision, GraspSequencer, Mode
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud

PARKED = HandState([0.0, 0.45, 0.45], [1, 0, 0, 0], np.zeros(22))


def _box_cloud() -> np.ndarray:
    mesh = get_object("box_01").mesh
    pts, _ = trimesh.sample.sample_surface_even(mesh, 800, seed=0)
    return pts[pts[:, 2] > mesh.bounds[0, 2] + 1e-3] - [0.0, 0.0, mesh.bounds[0, 2]]


def _run(target: np.ndarray, cloud: np.ndarray, decision: np.ndarray | None = None, t_end: float = 0.05,
         config: SequencerConfig | None = None):
    builder = DiagramBuilder()
    seq = builder.AddSystem(GraspSequencer(table_top_z=0.0, config=config))
    target_src = builder.AddSystem(ConstantVectorSource(np.asarray(target, dtype=float)))
    state_src = builder.AddSystem(ConstantVectorSource(PARKED.to_vector()))
    cloud_src = builder.AddSystem(ConstantValueSource(AbstractValue.Make(numpy_to_point_cloud(cloud))))
    builder.Connect(target_src.get_output_port(), seq.get_target_input_port())
    builder.Connect(state_src.get_output_port(), seq.get_measured_state_input_port())
    builder.Connect(cloud_src.get_output_port(), seq.get_point_cloud_input_port())
    if decision is not None:
        decision_src = builder.AddSystem(ConstantVectorSource(np.asarray(decision, dtype=float)))
        builder.Connect(decision_src.get_output_port(), seq.get_decision_input_port())
    diagram = builder.Build()
    sim = Simulator(diagram)
    sim.AdvanceTo(t_end)
    return seq.get_status_output_port().Eval(seq.GetMyContextFromRoot(sim.get_context()))


def test_no_target_and_an_unusable_cloud_fail_at_planning():
    cloud = _box_cloud()
    status = _run(np.full(STATE_DIM, np.nan), cloud)
    assert status.mode == Mode.FAILED and status.failure == "planning: no grasp target (the proposer found none)"
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(cloud).to_vector()
    status = _run(grasp, cloud[:2])
    assert status.mode == Mode.FAILED and status.failure == "planning: object point cloud has 2 usable points"
    assert [s for s, _ in status.timeline] == ["failed"]


def test_a_bad_decision_at_pre_lift_fails_with_its_reason():
    cloud = _box_cloud()
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(cloud).to_vector()
    unknown = _run(grasp, cloud, decision=np.r_[7.0, np.zeros(STATE_DIM)], t_end=4.0)
    assert unknown.mode == Mode.FAILED and unknown.failure == "unknown decision code 7"
    stages = [s for s, _ in unknown.timeline]
    assert stages[-2:] == ["pre_lift", "failed"] and "lift" not in stages
    regrasp = _run(grasp, cloud, decision=np.r_[float(Decision.REGRASP), np.full(STATE_DIM, np.nan)], t_end=4.0)
    assert regrasp.mode == Mode.FAILED and regrasp.failure.startswith("re-grasp planning: ")
