"""Speed and quality of the differentiable grasp synthesizer on one CPU thread.

For a box and a mug from `adadex_drake.objects.procedural.make_object(category, seed)` and batch sizes 64
and 256 it prints: wall time (SDF build included), candidates per second, the fraction of "valid"
candidates (mean chosen-pad distance < 1 cm, penetration < 5 mm, above the table), percentiles of the
contact distance and of the penetration depth (mm), the wrench residual, and the joint-angle entropy
(nats, mean over the 22 joints of a 100-bin histogram; log 100 = 4.61 is uniform).

    python benchmarks/synthesis_speed.py [--categories box,mug] [--nums 64,256] [--seed 0] [--steps N]

The published GPU synthesizer (DexGraspNet) reaches 49 grasps/s on an RTX 3090 with 6000 steps; ours runs
`SynthesisConfig.num_steps` (300) steps on one CPU thread.
"""

import argparse
import os

# One thread: the figure is per core, and the data engine runs one synthesizer per worker process.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402

from adadex_drake.data.synthesis import GraspSynthesizer, SynthesisConfig, joint_angle_entropy  # noqa: E402
from adadex_drake.objects.procedural import make_object  # noqa: E402


def _pct(x: np.ndarray, scale: float = 1000.0) -> str:
    p = np.percentile(x, [10, 50, 90, 100]) * scale
    return "/".join(f"{v:.1f}" for v in p)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--categories", default="box,mug")
    p.add_argument("--nums", default="64,256")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--steps", type=int, default=None, help="override SynthesisConfig.num_steps")
    args = p.parse_args()
    torch.set_num_threads(1)
    config = SynthesisConfig()
    if args.steps is not None:
        config.num_steps = args.steps
    synth = GraspSynthesizer(config=config)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread, {config.num_steps} steps")
    print("percentiles are p10/p50/p90/max; distances in mm")
    header = (f"{'object':<10}{'num':>5}{'wall s':>8}{'cand/s':>8}{'valid':>7}  {'contact dist':<22}"
              f"{'penetration':<20}{'wrench res.':<18}{'entropy':>8}")
    print(header)
    for category in args.categories.split(","):
        obj = make_object(category, args.seed)
        for num in (int(n) for n in args.nums.split(",")):
            r = synth.synthesize(obj.mesh, num, seed=args.seed, table_z=obj.bottom_z)
            fc = r.terms["force_closure"]
            print(f"{obj.name:<10}{num:>5}{r.wall_time:8.2f}{num / r.wall_time:8.2f}{r.valid.mean():7.2f}  "
                  f"{_pct(r.contact_distance):<22}{_pct(r.penetration):<20}{_pct(fc, 1.0):<18}"
                  f"{joint_angle_entropy(r.states, synth.spec):8.2f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
