"""Run one grasp episode in the Drake grasp station.

    python -m adadex_drake.simulate                       # box_00, learned closed loop (shipped weights)
    python -m adadex_drake.simulate --method heuristic    # any method of `evaluate --list-methods`
    python -m adadex_drake.simulate --object cylinder_03 --seed 4 --contact point
    python -m adadex_drake.simulate --object my_mug.obj --scale 0.001 --meshcat
    python -m adadex_drake.simulate --record episode.html
    python -m adadex_drake.simulate --list-objects
    python -m adadex_drake.simulate --hardware --lcm-url URL --method heuristic   # a robot over LCM

With --hardware the same pipeline drives `MakeHardwareStation(scenario)`: a real hand (see
docs/hardware.md) or the stand-in `python -m adadex_drake.hardware_sim --lcm-url URL` started first.
The object, seed and contact flags then describe nothing the controller simulates (the robot side owns
the scene); --seed still seeds the method.

The default method is `adadexgrasp`: contact map -> grasp pose -> execute -> classify the grasp from touch;
if p < 0.5 adapt it (at most 5 times) -> lift. Prints the stage timeline, the closed loop's y_k per
iteration, the tactile reading per pad at the first pre-lift moment and the outcome; the last
line is `result: success` or `result: failure: <reason>`. Exit status 0 on success, 1 on failure, 2 on
bad input, 3 when the robot does not answer (--hardware).
"""

import argparse
import sys

from adadex_drake.errors import INPUT_ERRORS, AdadexError, RobotError, report_error
from adadex_drake.hand.spec import shadow_hand_spec


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m adadex_drake.simulate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default=None, help="registry name or mesh file (.obj/.stl/.ply); default box_00")
    p.add_argument("--scale", type=float, default=1.0, help="scale applied to a mesh file (e.g. 0.001 for mm)")
    p.add_argument("--seed", type=int, default=0, help="seed of the object placement and camera noise")
    p.add_argument("--contact", choices=["hydroelastic", "point"], default=None, help="contact model")
    p.add_argument("--scenario", default=None, help="scenario YAML (default: the shipped default.yaml)")
    p.add_argument("--meshcat", action="store_true", help="serve MeshCat on 127.0.0.1 and keep it up until Ctrl-C")
    p.add_argument("--record", metavar="OUT.html", default=None, help="write a standalone MeshCat replay")
    p.add_argument("--push-test", action="store_true",
                   help="after the hold, push the object with 1 g along +-x, +-y, +-z (stricter peer protocol)")
    p.add_argument("--list-objects", action="store_true", help="print split, category, name of every object")
    p.add_argument("--method", default="adadexgrasp",
                   help="grasp method (default adadexgrasp: the learned closed loop)")
    p.add_argument("--weights", default=None, help="folder of trained models (default: the shipped weights)")
    p.add_argument("--max-sim-time", type=float, default=40.0, help="s; five re-grasps need ~30 s")
    p.add_argument("--hardware", action="store_true",
                   help="drive a robot over LCM (channels in the scenario's hardware: section)")
    p.add_argument("--lcm-url", default=None,
                   help="LCM URL for --hardware (default: the scenario's hardware.lcm_url, else Drake's default "
                        "udpm://239.255.76.67:7667?ttl=0)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    from adadex_drake.objects.registry import DEFAULT_OBJECT, list_objects, list_training_extras

    if args.list_objects:  # the evaluation splits, then the training-only extras
        for e in [*list_objects(), *list_training_extras()]:
            print(f"{e.split}\t{e.category}\t{e.name}")
        return 0
    if args.lcm_url is not None and not args.hardware:
        print("error: --lcm-url needs --hardware", file=sys.stderr)
        return 2

    from adadex_drake.config.scenario import scenario_from_cli

    try:
        scenario = scenario_from_cli(args, default_object=DEFAULT_OBJECT)
    except (AdadexError, *INPUT_ERRORS) as e:
        return report_error(e)

    meshcat = None
    if args.meshcat or args.record:
        from pydrake.geometry import Meshcat, MeshcatParams

        meshcat = Meshcat(MeshcatParams(host="localhost"))
        if args.meshcat:
            print(f"MeshCat: {meshcat.web_url()}")

    from adadex_drake.eval.episode import run_episode

    print(f"object {scenario.object} (scale {scenario.object_scale}), contact {scenario.contact}, seed {scenario.seed}")
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.methods import MethodContext, build_method

    try:
        parts = build_method(args.method, MethodContext(weights=args.weights, seed=args.seed), scenario)
        if args.hardware:
            from adadex_drake.diagrams.hardware_station import MakeHardwareStation
            from adadex_drake.eval.hardware_episode import run_hardware_episode

            if args.push_test:
                raise NotImplementedError("--push-test pushes the simulated object; it has no meaning with --hardware")
            station = MakeHardwareStation(scenario, meshcat)
            pipeline = MakeGraspPipeline(scenario, meshcat, proposer=parts.proposer, refinement=parts.refinement,
                                         station=station)
            print(f"method {args.method} on hardware over LCM {station.lcm_url}", flush=True)
            result = run_hardware_episode(scenario, pipeline=pipeline, meshcat=meshcat, record=args.record,
                                          max_sim_time=args.max_sim_time)
        else:
            pipeline = MakeGraspPipeline(scenario, meshcat, proposer=parts.proposer, refinement=parts.refinement)
            repair = pipeline.station.object_model.repair
            if repair is not None and repair.changed:  # an imported mesh: say what the importer did to it
                print(f"mesh repaired: {repair.summary()}")
            resting = pipeline.station.object_model.resting
            if resting is not None and resting.angle > 0:  # an imported mesh the importer turned to rest
                print(f"mesh set down: {resting.summary()}")
            print(f"method {args.method}")
            result = run_episode(scenario, meshcat=meshcat, record=args.record, push_test=args.push_test,
                                 pipeline=pipeline, max_sim_time=args.max_sim_time)
    except RobotError as e:
        return report_error(e, "error: hardware")
    except (AdadexError, *INPUT_ERRORS) as e:
        return report_error(e)
    if "first_grasp" in result.extras:  # a proposer that ranks candidates: which one it chose
        fg = result.extras["first_grasp"]
        if fg["candidates"]:
            print(f"first grasp: {fg['source']} (first of {fg['candidates']} ranked candidates, contact-map "
                  f"score {fg['score']:.2f})")
    print("stage timeline (s):")
    for stage, t in result.timeline:
        print(f"  {t:6.2f}  {stage}")
    if "probabilities" in result.extras:
        probs = ", ".join(f"{p:.2f}" for p in result.extras["probabilities"])
        print(f"closed loop: {result.extras['iterations']} correction(s); classifier y_k = [{probs}]")
    for check in result.extras.get("lift_checks", []):  # RefinementConfig.lift_check alarms (none by default)
        print(f"lift check at {check['time']:.2f} s ({check['stage']}): {check['pads_pressing']} pad(s) pressing "
              f"-> {check['action']}")
    for look in result.extras.get("looks", []):  # after a lift check's look again: the re-grasp decided
        change = "" if look["height_change"] is None else f", the cloud's height {look['height_change']:+.0%}"
        print(f"looked again at {look['time']:.2f} s{change} -> {look['action']}")
    for switch in result.extras.get("switches", []):  # RefinementConfig.switch_after_rejections
        print(f"switched at {switch['time']:.2f} s: {switch['reason']}")
    if result.extras.get("lift_extension"):
        print(f"lifts after the look {100 * result.extras['lift_extension']:.1f} cm farther (the object rests lower)")
    for err in result.extras.get("refinement_errors", []):  # the loop lifted instead: say why, loudly
        print(f"closed-loop error at iteration {err['iteration']} ({err['time']:.2f} s), {err['component']}: "
              f"{err['error']}", file=sys.stderr)
    print("tactile at the first pre-lift (pad: force N, intensity):")
    for pad, f, c in zip(shadow_hand_spec().pad_names(), result.tactile_force, result.tactile_intensity):
        print(f"  {pad:>4}: {f:6.2f} N  {c:4.2f}")
    print(f"object rise {result.object_rise:.3f} m, slip in hand during hold {result.slip * 100:.2f} cm")
    print(f"simulated {result.sim_time:.2f} s in {result.wall_time:.1f} s wall "
          f"(real-time factor {result.sim_time / result.wall_time:.2f})")
    if args.meshcat:
        print(f"MeshCat still serving at {meshcat.web_url()}; press Ctrl-C to quit")
        try:
            import time

            while True:
                time.sleep(1.0)
        except KeyboardInterrupt:
            pass
    print("result: success" if result.success else f"result: failure: {result.reason}")
    return 0 if result.success else 1


if __name__ == "__main__":
    raise SystemExit(main())
