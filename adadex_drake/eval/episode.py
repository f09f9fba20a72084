"""One grasp episode: set up the scene from a seed, run the staged grasp, judge success.

Success is `adadex_drake.eval.success` (lifted 80% of the lift height, no slip in the palm during the hold).

Optional stricter test (`push_test=True`, after the protocols of BODex / DexGraspBench): after the hold, a
force of 1 g times the object's mass is applied at its centre of mass along +x, -x, +y, -y, +z, -z in
turn (`push_duration` each, with a rest in between); the grasp passes if the object's pose in the palm
frame never moves more than 5 cm or turns more than 15 deg from where it was at the end of the hold.
"""

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from pydrake.geometry import Box, Meshcat, Rgba, Sphere
from pydrake.math import RigidTransform
from pydrake.multibody.math import SpatialForce
from pydrake.multibody.plant import ExternallyAppliedSpatialForce
from pydrake.systems.analysis import Simulator

from adadex_drake.config.scenario import Scenario
from adadex_drake.config.sequencer import SequencerConfig
from adadex_drake.diagrams.pipeline import GraspPipeline, MakeGraspPipeline
from adadex_drake.eval.success import SuccessCriteria, lift_failure_reason, object_lost_reason, pose_change
from adadex_drake.hand.model import chart_along, chart_centred_on, chart_covers
from adadex_drake.hand.sdf import PART_COLOURS
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.systems.grasp_sequencer import Mode
from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud, point_cloud_to_numpy
from adadex_drake.systems.tactile_mapper import map_tactile

# Contact-id colours in MeshCat: grey for no contact, then the hand-part colours of the SDFormat visuals.
PAD_COLOURS = {0: (0.75, 0.75, 0.75), **{k: PART_COLOURS[name][:3]
                                         for k, name in enumerate(shadow_hand_spec().pad_names(), start=1)}}


@dataclass
class EpisodeResult:
    success: bool
    reason: str  # "" on success
    timeline: list  # [(stage, t_start)]
    tactile_force: np.ndarray  # (6,) N at the pre-lift moment
    tactile_intensity: np.ndarray  # (6,)
    object_rise: float  # m, the object's height at the end over its height at the start (the success criterion)
    slip: float  # m, in the palm frame during the hold
    sim_time: float  # s
    wall_time: float  # s
    target: HandState | None = None
    # extras: build and simulation wall times (s), rise_last_lift (m: the height at the end over the height
    # when the last pre-lift or lift was first polled, <= 2 mm into that lift; differs from object_rise
    # when a re-grasp moved the object), the proposer's and the closed loop's records.
    extras: dict = field(default_factory=dict)


# Park the hand far to the side of the table, outside the cameras' crop box and lines of sight, while the
# cameras take the first point cloud.
# The hand's park position at an episode's start (world, m), out of the cameras' view of the object: the
# sequencer's default look position after a dropped lift.
PARK_POSITION_W = np.array(SequencerConfig().look_position)


def _X_PO(station, ctx) -> RigidTransform:
    pc = station.plant_context(ctx)
    return station.hand.palm_body.EvalPoseInWorld(pc).inverse() @ station.object_body.EvalPoseInWorld(pc)


def run_episode(scenario: Scenario, *, meshcat: Meshcat | None = None, record: str | None = None,
                pipeline: GraspPipeline | None = None, criteria: SuccessCriteria | None = None,
                max_sim_time: float = 20.0, push_test: bool = False, log=print,
                observer: Callable | None = None) -> EpisodeResult:
    """Runs one grasp episode of `scenario` (seeded by `scenario.seed`) and returns its outcome.

    `observer(t, mode, station, station_context)`, if given, is called after every 0.05 s of simulation
    (t in s, the sequencer's Mode) to read the station's outputs, e.g. to trace the touch during the lift."""
    criteria = criteria or SuccessCriteria()
    wall0 = time.perf_counter()
    pipeline = pipeline or MakeGraspPipeline(scenario, meshcat)
    build_time = time.perf_counter() - wall0
    station = pipeline.station
    simulator = Simulator(pipeline.diagram)
    ctx = simulator.get_mutable_context()
    st_ctx = pipeline.station_context(ctx)
    rng = np.random.default_rng(scenario.seed)
    X_WO0 = station.place_object(st_ctx, rng)
    pc = station.plant_context(st_ctx)
    park = HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22))
    station.hand.set_hand_state(pc, park)
    station.set_root_chart(st_ctx, chart_centred_on(park))

    # The first look: the proposer sees the cloud with the hand parked out of view.
    target_vec = pipeline.proposer.GetOutputPort("target_grasp").Eval(pipeline.proposer.GetMyContextFromRoot(ctx))
    target = HandState.from_vector(target_vec) if np.all(np.isfinite(target_vec)) else None
    proposer_error = proposer_failure(pipeline.proposer, target, ctx)
    # Read now: the proposal is a cache entry of the cloud, which changes once the hand is in view.
    first_grasp = first_grasp_extras(pipeline.proposer, ctx)
    if target is not None:
        # Turn the parked hand to the grasp orientation and centre the root chart there (see hand.model).
        station.hand.set_hand_state(pc, HandState(PARK_POSITION_W, target.q, np.zeros(22)))
        station.set_root_chart(st_ctx, chart_centred_on(target))
    if meshcat is not None:
        # Look at the table from the front-left, close enough to see the fingers.
        meshcat.SetCameraPose([-0.45, 0.35, 0.45], [0.0, 0.0, 0.12])
        draw_cloud(meshcat, station, st_ctx)
        _draw_predicted_contact_map(meshcat, pipeline, ctx, station, st_ctx)
        _draw_candidates(meshcat, pipeline, ctx)
        if record:
            meshcat.StartRecording(set_visualizations_while_recording=False)

    seq_ctx = pipeline.sequencer.GetMyContextFromRoot(ctx)
    status_port = pipeline.sequencer.get_status_output_port()
    simulator.Initialize()
    sim_wall0 = time.perf_counter()
    marks: dict[str, tuple[float, RigidTransform]] = {}
    tactile = (np.zeros(6), np.zeros(6))
    step = 0.05
    drawn_prelifts = drawn_looks = 0
    regrasps_seen = 0
    off_table = ""
    lift_start_z = None  # the object's height when the last pre-lift / lift was first polled
    while ctx.get_time() < max_sim_time:
        simulator.AdvanceTo(ctx.get_time() + step)
        off_table = object_lost_reason(station.object_pose(st_ctx).translation(), station.object_velocity(st_ctx),
                                       scenario.table.size, scenario.table.top_z, ctx.get_time())
        if off_table:
            break  # ends here, before the falling body's state drifts to NaN
        status = status_port.Eval(seq_ctx)
        mode = status.mode
        if status.regrasps > regrasps_seen:
            regrasps_seen = status.regrasps
            recentre_chart_for_regrasp(station, st_ctx, status.pregrasp)
        prelifts = sum(1 for stage, _ in status.timeline if stage == "pre_lift")
        looks = sum(1 for stage, _ in status.timeline if stage == "reobserve") if meshcat is not None else 0
        if looks > drawn_looks:
            drawn_looks = looks  # a second look after a drop (lift_check_regrasp look_*): the cloud seen now
            draw_cloud(meshcat, station, st_ctx)
        if meshcat is not None and prelifts > drawn_prelifts and mode in (Mode.PRE_LIFT, Mode.LIFT, Mode.RELEASE):
            drawn_prelifts = prelifts  # every iteration of the closed loop: P_vt and the classifier's y_k
            _draw_touch(meshcat, station, st_ctx, scenario)
            _draw_probability(meshcat, pipeline, ctx)
        if mode in (Mode.PRE_LIFT, Mode.LIFT) and marks.get("mode") not in (Mode.PRE_LIFT, Mode.LIFT):
            lift_start_z = float(station.object_pose(st_ctx).translation()[2])
        touch = mark_stage(marks, mode, ctx.get_time(), lambda: _X_PO(station, st_ctx), station, st_ctx)
        tactile = touch if touch is not None else tactile
        if observer is not None:
            observer(ctx.get_time(), mode, station, st_ctx)
        if mode in (Mode.DONE, Mode.FAILED):
            break
    status = status_port.Eval(seq_ctx)
    sim_wall = time.perf_counter() - sim_wall0
    if meshcat is not None and record:
        save_replay(meshcat, record, log)

    X_WO = station.object_pose(st_ctx)
    rise = float(X_WO.translation()[2] - X_WO0.translation()[2])
    slip, slip_angle = np.inf, np.inf
    if "hold" in marks:
        slip, slip_angle = pose_change(marks["hold"][1], _X_PO(station, st_ctx))
    lift = scenario.sequencer.lift_height
    if off_table:
        reason = off_table
    elif status.mode == Mode.FAILED:
        reason = ": ".join(r for r in (status.failure, proposer_error) if r)
    elif status.mode != Mode.DONE:
        reason = f"timeout: still in {status.mode.name.lower()} at {ctx.get_time():.1f} s"
    else:
        reason = lift_failure_reason(rise, lift, slip, slip_angle, criteria)
        if not reason and push_test:
            reason = push_test_reason(simulator, station, st_ctx, criteria)
    return EpisodeResult(success=not reason, reason=reason, timeline=list(status.timeline),
                         tactile_force=tactile[0], tactile_intensity=tactile[1], object_rise=rise,
                         slip=slip, sim_time=ctx.get_time(), wall_time=time.perf_counter() - wall0,
                         target=target, extras={"build_time": build_time, "sim_wall_time": sim_wall,
                                                "rise_last_lift": (None if lift_start_z is None else
                                                                   float(X_WO.translation()[2] - lift_start_z)),
                                                "proposer_error": proposer_error,
                                                "lift_extension": float(status.lift_extension),
                                                **first_grasp,
                                                **refinement_extras(pipeline, ctx)})


def recentre_chart_for_regrasp(station, station_context, pregrasp: HandState | None) -> None:
    """Before a re-grasp turns the palm to `pregrasp`'s orientation, re-centres the hand's root chart (see
    `hand.model`) on that turn's geodesic when the current chart does not cover it, so a re-grasp at a
    hypothesis half a turn away (the thumb on the other side) stays inside the chart. Called while the
    re-grasp releases (the sequencer's status is polled every 50 ms; release takes 0.3 s), when the palm
    is still at the grasp it leaves. Small turns (the adapter's corrections) keep the chart."""
    if pregrasp is None:
        return
    hand = station.hand
    plant_context = station.plant_context(station_context)
    R_now = hand.palm_body.EvalPoseInWorld(plant_context).rotation()
    R_new = pregrasp.X_AP().rotation()
    if not chart_covers(hand.root_chart(plant_context), R_now, R_new):
        station.set_root_chart(station_context, chart_along(R_now, R_new, pregrasp.p))


def proposer_failure(proposer, target: HandState | None, root_context) -> str:
    """Why `proposer` gave no grasp ("" when it gave one): its `proposal.error` output in this context
    (every proposer has one; "" for a system without it)."""
    if target is None and proposer.HasOutputPort("proposal.error"):
        return str(proposer.GetOutputPort("proposal.error").Eval(proposer.GetMyContextFromRoot(root_context)))
    return ""


def first_grasp_extras(proposer, root_context) -> dict:
    """How a ranking proposer chose its grasp (its `proposal` output, a `MapGraspProposal`): the chosen
    candidate's source and map score, and how many candidates there were. {} for other proposers."""
    if not proposer.HasOutputPort("proposal"):
        return {}
    p = proposer.GetOutputPort("proposal").Eval(proposer.GetMyContextFromRoot(root_context))
    if not len(p.states_W):
        return {"first_grasp": {"source": "", "score": None, "candidates": 0}}
    return {"first_grasp": {"source": p.sources[0], "score": float(p.scores[0]), "candidates": len(p.states_W)}}


def refinement_extras(pipeline: GraspPipeline, ctx) -> dict:
    """The closed loop's record: y_k per iteration, the corrections, how many were made, the lift checks
    (time, pads pressing, action, and the pads that let go for ``RefinementConfig.hold_release_time``;
    ``lift_check``), the decisions after each look again (time, action, the cloud's height change where it
    was measured, the contact hypothesis re-grasped once the loop switched, ``switch_after_rejections``),
    every switch to a contact hypothesis (time, hypothesis, reason) and the errors of its judge and corrector
    (`GraspRefinement`'s refinement.errors: component, iteration, time, error)."""
    ref = pipeline.refinement
    if ref is None:
        return {}
    rctx = ref.GetMyContextFromRoot(ctx)
    log = ref.get_log_output_port().Eval(rctx)
    checks = [{"time": e["time"], "stage": e["stage"], "pads_pressing": e["pads_pressing"], "action": e["action"],
               **({"released": e["released"]} if "released" in e else {})} for e in log if e.get("check") == "lift"]
    looks = [{"time": e["time"], "action": e["action"], "height_change": e.get("height_change"),
              "hypothesis": e.get("hypothesis")} for e in log if e.get("check") == "look"]
    switches = [{"time": e["time"], "hypothesis": e["hypothesis"], "reason": e["reason"]}
                for e in log if e.get("hypothesis") is not None]
    return {"iterations": int(ref.get_iteration_output_port().Eval(rctx)[0]), "lift_checks": checks, "looks": looks,
            "switches": switches,
            "probabilities": [float(p) for p in ref.get_probabilities_output_port().Eval(rctx)],
            "corrections": [list(map(float, c)) for c in ref.get_corrections_output_port().Eval(rctx)],
            "refinement_errors": list(ref.get_errors_output_port().Eval(rctx))}


def push_test_reason(simulator: Simulator, station, st_ctx, criteria: SuccessCriteria) -> str:
    """Pushes the held object with 1 g along each world axis; returns "" or the failure reason."""
    port = station.GetInputPort("plant.applied_spatial_force")
    body = station.object_body
    weight = 9.81 * body.default_mass()
    X0 = _X_PO(station, st_ctx)
    ctx = simulator.get_mutable_context()
    dt = 0.02
    for axis, name in enumerate("xyz"):
        for sign in (+1.0, -1.0):
            force = ExternallyAppliedSpatialForce()
            force.body_index = body.index()
            force.p_BoBq_B = body.default_com()
            f = np.zeros(3)
            f[axis] = sign * weight
            force.F_Bq_W = SpatialForce(np.zeros(3), f)
            port.FixValue(st_ctx, [force])
            t_end = ctx.get_time() + criteria.push_duration
            while ctx.get_time() < t_end - 1e-9:
                simulator.AdvanceTo(ctx.get_time() + dt)
                moved, turned = pose_change(X0, _X_PO(station, st_ctx))
                if moved > criteria.push_max_displacement or turned > criteria.push_max_angle:
                    port.FixValue(st_ctx, [])
                    return (f"push test: the object gave way to a 1 g push along {'+' if sign > 0 else '-'}{name} "
                            f"({moved * 100:.1f} cm, {np.rad2deg(turned):.0f} deg)")
            port.FixValue(st_ctx, [])
            simulator.AdvanceTo(ctx.get_time() + criteria.push_rest)
    return ""


def _draw_predicted_contact_map(meshcat: Meshcat, pipeline: GraspPipeline, ctx, station, st_ctx) -> None:
    """Before the reach: the object cloud coloured by the predicted contact map (learned proposers)."""
    proposer = pipeline.proposer
    if not proposer.HasOutputPort("contact_map.labels"):
        return
    labels = np.asarray(proposer.GetOutputPort("contact_map.labels").Eval(proposer.GetMyContextFromRoot(ctx)))
    xyz, _ = point_cloud_to_numpy(station.GetOutputPort("object.point_cloud").Eval(st_ctx))
    if len(labels) != len(xyz) or len(xyz) == 0:
        return
    colours = np.array([PAD_COLOURS[int(k)] for k in labels])
    meshcat.SetObject("/perception/predicted_contact_map", numpy_to_point_cloud(xyz, colours),
                      point_size=0.005)


def _draw_candidates(meshcat: Meshcat, pipeline: GraspPipeline, ctx) -> None:
    """The ranked candidate grasps of a proposer that has them: a sphere at each palm position, the chosen
    (first) one green, the others grey (`/perception/candidates/<rank>`)."""
    proposer = pipeline.proposer
    if not proposer.HasOutputPort("grasp_candidates"):
        return
    candidates = np.asarray(proposer.GetOutputPort("grasp_candidates").Eval(proposer.GetMyContextFromRoot(ctx)))
    for rank, s in enumerate(candidates):
        if not np.all(np.isfinite(s)):
            continue
        path = f"/perception/candidates/{rank}"
        colour = Rgba(0.1, 0.8, 0.2, 0.9) if rank == 0 else Rgba(0.6, 0.6, 0.6, 0.5)
        meshcat.SetObject(path, Sphere(0.008 if rank == 0 else 0.005), colour)
        meshcat.SetTransform(path, RigidTransform(s[:3]))


def _draw_probability(meshcat: Meshcat, pipeline: GraspPipeline, ctx) -> None:
    """The classifier's latest y_k as a bar beside the table: height y_k x 10 cm, red below tau, green above."""
    ref = pipeline.refinement
    if ref is None:
        return
    probs = ref.get_probabilities_output_port().Eval(ref.GetMyContextFromRoot(ctx))
    if not len(probs):
        return
    y = float(probs[-1])
    tau = getattr(getattr(ref, "config", None), "tau", 0.5)
    colour = Rgba(0.2, 0.8, 0.2, 0.9) if y > tau else Rgba(0.9, 0.2, 0.2, 0.9)
    meshcat.SetObject("/refinement/probability", Box(0.02, 0.02, max(0.1 * y, 1e-3)), colour)
    meshcat.SetTransform("/refinement/probability", RigidTransform([0.25, -0.25, 0.05 * y]))


def mark_stage(marks: dict, mode, t: float, X_PO, station, st_ctx):
    """Notes the first pre-lift moment and the start of the last hold as (t, X_PO()) in `marks` (a hold the
    lift check aborts is followed by another; ``marks["mode"]`` keeps the mode of the previous call);
    returns the pads' (force, intensity) at the first pre-lift moment, else None."""
    touch = None
    if mode in (Mode.PRE_LIFT, Mode.LIFT) and "pre_lift" not in marks:
        marks["pre_lift"] = (t, X_PO())
        touch = (station.GetOutputPort("tactile.force").Eval(st_ctx).copy(),
                 station.GetOutputPort("tactile.intensity").Eval(st_ctx).copy())
    if mode == Mode.HOLD and marks.get("mode") != Mode.HOLD:
        marks["hold"] = (t, X_PO())
    marks["mode"] = mode
    return touch


def save_replay(meshcat: Meshcat, path: str, log=print) -> None:
    """Stops MeshCat's recording and writes it as a standalone HTML replay at `path`."""
    meshcat.StopRecording()
    meshcat.PublishRecording()
    with open(path, "w") as f:
        f.write(meshcat.StaticHtml())
    log(f"wrote MeshCat replay {path}")


def draw_cloud(meshcat: Meshcat, station, st_ctx) -> None:
    cloud = station.GetOutputPort("object.point_cloud").Eval(st_ctx)
    meshcat.SetObject("/perception/object_cloud", cloud, point_size=0.004, rgba=Rgba(0.1, 0.6, 1.0, 1.0))


def _draw_touch(meshcat: Meshcat, station, st_ctx, scenario: Scenario) -> None:
    """At the pre-lift moment: the object cloud coloured by contact id (P_vt's k) and one sphere per pad
    whose size and colour grow with its intensity."""
    cloud = station.GetOutputPort("object.point_cloud").Eval(st_ctx)
    xyz, rgb = point_cloud_to_numpy(cloud)
    if len(xyz) == 0:
        return
    in_contact = station.GetOutputPort("tactile.in_contact").Eval(st_ctx)
    intensity = station.GetOutputPort("tactile.intensity").Eval(st_ctx)
    points = station.GetOutputPort("tactile.contact_points_W").Eval(st_ctx)
    p_vt = map_tactile(xyz, rgb if rgb is not None else np.full_like(xyz, 0.5), in_contact, intensity, points,
                       scenario.tactile.mapping_radius)
    colours = np.array([PAD_COLOURS[int(k)] for k in p_vt[:, 6]])
    meshcat.SetObject("/perception/object_cloud", numpy_to_point_cloud(xyz, colours), point_size=0.004)
    pc = station.plant_context(st_ctx)
    for pad in range(1, 7):
        X_WF = station.hand.pad_frame(pad).CalcPoseInWorld(pc)
        c = float(intensity[pad - 1])
        path = f"/tactile/pad_{pad}"
        meshcat.SetObject(path, Sphere(0.003 + 0.007 * c), Rgba(*PAD_COLOURS[pad], 0.4 + 0.6 * c))
        meshcat.SetTransform(path, X_WF)
