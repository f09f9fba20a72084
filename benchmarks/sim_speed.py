"""Simulation speed of one full grasp episode (reach, grasp, lift 0.2 m, hold 1 s).

For each contact model and object it runs the episode in a fresh subprocess (so peak memory is per run)
and prints: simulated time, wall time of the simulation loop, real-time factor (simulated / wall),
diagram build time, total wall time, peak resident memory and the outcome.

    python benchmarks/sim_speed.py [--objects box_00,fruit_00] [--contacts point,hydroelastic] [--seed 0]
        [--pad-hints 0.006]   # hydroelastic again with a coarser fingertip mesh (the shipped one: 4 mm)

box_00 is a 12-triangle box mesh (as cheap as a primitive); fruit_00 is a bumpy ellipsoid whose collision
mesh is decimated to 800 triangles. Single-threaded: run it on an otherwise idle core.

In the same run it prints the engine a user would pick instead as a reference: MuJoCo's Adroit relocate
scene (a 30-actuator hand and a ball, `adroit_relocate.xml` from gymnasium-robotics' assets), 5 simulated
seconds under random controls changed every 5 steps, and each episode's real-time factor as a fraction of
MuJoCo's. Optional: skipped with a message when `mujoco` or the scene is not installed
(`pip install mujoco gymnasium-robotics`, or `--mujoco-xml PATH`).
"""

import argparse
import glob
import json
import os
import subprocess
import sys
import time

CHILD = r"""
import json, resource, sys
from adadex_drake.config.scenario import load_scenario
from adadex_drake.eval.episode import run_episode
if float(sys.argv[4]) > 0:  # the five distal links' resolution hint (m): the station builds this hand instead
    import functools, tempfile
    from pathlib import Path
    sys.path.insert(0, sys.argv[5])
    from tactile_resolution import spec_with_pad_hint
    import adadex_drake.diagrams.station as station_module
    from adadex_drake.hand.model import AddShadowHand
    from adadex_drake.hand.sdf import generate_hand_sdf
    spec = spec_with_pad_hint(float(sys.argv[4]))
    sdf = Path(tempfile.mkdtemp()) / "hand.sdf"
    sdf.write_text(generate_hand_sdf(spec))
    station_module.AddShadowHand = functools.partial(AddShadowHand, spec=spec, sdf_path=sdf)
s = load_scenario()
s.object, s.contact, s.seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
s.validate()
r = run_episode(s, log=lambda *a: None)
print(json.dumps(dict(sim=r.sim_time, sim_wall=r.extras["sim_wall_time"], build=r.extras["build_time"],
                      wall=r.wall_time, rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                      success=r.success, reason=r.reason)))
"""


def mujoco_reference(xml: str | None, seconds: float = 5.0, seed: int = 0) -> tuple[float | None, str]:
    """(real-time factor, description) of MuJoCo's Adroit relocate scene, or (None, why it was skipped)."""
    try:
        import mujoco
        import numpy as np
    except ImportError:
        return None, "MuJoCo reference skipped: mujoco is not installed (pip install mujoco gymnasium-robotics)"
    if xml is None:
        try:
            import gymnasium_robotics
            found = glob.glob(os.path.join(os.path.dirname(gymnasium_robotics.__file__), "envs", "assets",
                                           "adroit_hand", "adroit_relocate.xml"))
        except ImportError:
            found = []
        if not found:
            return None, ("MuJoCo reference skipped: no adroit_relocate.xml (pip install gymnasium-robotics, "
                          "or --mujoco-xml)")
        xml = found[0]
    model = mujoco.MjModel.from_xml_path(xml)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(seed)
    steps = int(round(seconds / model.opt.timestep))
    t0 = time.perf_counter()
    for i in range(steps):
        if i % 5 == 0:
            data.ctrl[:] = rng.uniform(model.actuator_ctrlrange[:, 0], model.actuator_ctrlrange[:, 1])
        mujoco.mj_step(model, data)
    rtf = steps * model.opt.timestep / (time.perf_counter() - t0)
    return rtf, (f"MuJoCo {mujoco.__version__} Adroit relocate ({model.nu} actuators, {model.nq} positions, "
                 f"step {model.opt.timestep * 1000:.0f} ms): RTF {rtf:.1f}")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default="box_00,fruit_00")
    p.add_argument("--contacts", default="point,hydroelastic")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--mujoco-xml", default=None, help="MuJoCo scene for the reference (default: gymnasium-robotics'")
    p.add_argument("--pad-hints", default="", help="hydroelastic rows again with these resolution hints (m, "
                   "comma-separated) on the five distal links, as benchmarks/tactile_resolution.py sets them")
    args = p.parse_args()
    ref_rtf, ref_line = mujoco_reference(args.mujoco_xml, seed=args.seed)
    print(ref_line)
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    print(f"{'contact':<13}{'object':<11}{'sim s':>7}{'loop s':>8}{'RTF':>6}{'build s':>9}{'total s':>9}"
          f"{'peak MB':>9}{'/MuJoCo':>9}  outcome")
    rows = [(contact, 0.0) for contact in args.contacts.split(",")]
    if "hydroelastic" in args.contacts.split(","):
        rows += [("hydroelastic", float(h)) for h in args.pad_hints.split(",") if h]
    here = os.path.dirname(os.path.abspath(__file__))
    for contact, hint in rows:
        label = f"hydro {hint * 1000:.0f}mm" if hint else contact
        for obj in args.objects.split(","):
            out = subprocess.run([sys.executable, "-c", CHILD, obj, contact, str(args.seed), str(hint), here],
                                 env=env, capture_output=True, text=True)
            if out.returncode != 0:
                print(f"{label:<13}{obj:<11} failed to run:\n{out.stderr[-2000:]}")
                continue
            r = json.loads(out.stdout.strip().splitlines()[-1])
            outcome = "success" if r["success"] else f"failure: {r['reason']}"
            rtf = r["sim"] / r["sim_wall"]
            ratio = f"{rtf / ref_rtf:9.3f}" if ref_rtf else f"{'-':>9}"
            print(f"{label:<13}{obj:<11}{r['sim']:7.2f}{r['sim_wall']:8.2f}{rtf:6.2f}"
                  f"{r['build']:9.2f}{r['wall']:9.2f}{r['rss_mb']:9.0f}{ratio}  {outcome}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
