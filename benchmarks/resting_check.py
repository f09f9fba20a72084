"""Do objects stay where they are put? Each object is put on the table (0.5 mm above it, the hand 0.6 m
above), the plant runs for `--seconds`, and the script prints how far the object's frame dropped (mm) and
how far it turned (deg) from the placement: what the cameras saw against what the hand meets.

    python benchmarks/resting_check.py /tmp/pb_dev [/tmp/pb ...] [--as-given] [--contact point] [--seconds 2]

Arguments are registry names, mesh files or folders of meshes. `--as-given` imports meshes with the
file's axes (`load_user_mesh(rest=False)`), as the importer did before `objects/resting_face.py`; the
default sets them down on the face they rest on. docs/objects.md quotes both on 31 pybullet_data meshes.
"""

import argparse
import functools
import sys
import time
from pathlib import Path

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("objects", nargs="+")
    p.add_argument("--as-given", action="store_true", help="keep each mesh file's axes (no resting turn)")
    p.add_argument("--contact", default="point", choices=["point", "hydroelastic"])
    p.add_argument("--seconds", type=float, default=2.0)
    p.add_argument("--seed", type=int, default=0, help="seeds the placement (xy, yaw)")
    args = p.parse_args(argv)

    from pydrake.systems.analysis import Simulator

    import adadex_drake.objects.registry as registry
    from adadex_drake.config.scenario import Scenario
    from adadex_drake.diagrams.station import MakeGraspStation
    from adadex_drake.errors import AdadexError
    from adadex_drake.hand.state import HandState
    from adadex_drake.objects.mesh_import import load_user_mesh
    from adadex_drake.objects.selection import resolve_objects

    if args.as_given:  # the registry's resolver imports mesh files through this name
        registry.load_user_mesh = functools.partial(load_user_mesh, rest=False)
    print(f"{'object':28s} {'drop mm':>8s} {'turn deg':>8s} {'wall s':>6s}  ({args.contact}, {args.seconds:g} s, "
          f"{'file axes' if args.as_given else 'set down on a resting face'})")
    skipped: list[dict] = []  # mesh files that cannot be imported: listed with their reasons, the rest run
    specs = [o.spec for o in resolve_objects("all", ",".join(args.objects), skipped=skipped)]
    for s in skipped:
        print(f"{Path(s['file']).stem:28s} skipped: {s['reason']}")
    moved = simulated = 0
    for spec in specs:
        try:
            station = MakeGraspStation(Scenario(object=spec, contact=args.contact).validate())
        except (AdadexError, ValueError) as err:
            print(f"{Path(spec).stem:28s} skipped: {err}")
            continue
        context = station.CreateDefaultContext()
        plant_context = station.plant_context(context)
        X_WO0 = station.place_object(context, np.random.default_rng(args.seed))
        hand = station.hand.get_hand_state(plant_context)
        station.hand.set_hand_state(plant_context, HandState([0.0, 0.0, 0.6], hand.q, hand.j))
        station.set_root_chart(context, station.hand.root_chart(plant_context))
        station.GetInputPort("hand.desired_state").FixValue(
            context, np.array(station.GetOutputPort("hand.state_estimated").Eval(context)))
        t0 = time.perf_counter()
        Simulator(station, context).AdvanceTo(args.seconds)
        X_WO = station.object_pose(context)
        drop = 1000 * (X_WO0.translation()[2] - 5e-4 - X_WO.translation()[2])
        turn = np.degrees(X_WO0.rotation().inverse().multiply(X_WO.rotation()).ToAngleAxis().angle())
        moved += turn > 10.0
        simulated += 1
        print(f"{Path(spec).stem:28s} {drop:8.2f} {turn:8.1f} {time.perf_counter() - t0:6.1f}", flush=True)
    print(f"{moved} of {simulated} turned more than 10 deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
