"""Time of the first grasp: the learned proposer, regressed and decoded from the contact map, side by side.

For a few objects the executor renders the camera cloud at rest; then each proposer (built anew for each
call, so nothing is cached) computes its grasp, `--repeats` times, in this process on one torch thread.
Prints the median and the worst wall time per proposal (seconds) and the resident memory.

    python benchmarks/first_grasp_speed.py --objects mug_02,box_01,bowl_00,fruit_00 --repeats 5
"""

import argparse
import resource
import sys
import time

import numpy as np


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--objects", default="mug_02,box_01,bowl_00,fruit_00")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)
    import torch

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.data.executor import AttemptExecutor
    from adadex_drake.models.pretrained import load_models
    from adadex_drake.planning.map_grasp import MapGraspConfig
    from adadex_drake.systems.grasp_pose_generator import LearnedGraspProposer
    from adadex_drake.systems.point_cloud_utils import numpy_to_point_cloud

    torch.set_num_threads(1)
    models = load_models(None, names=("cmap", "pose"))
    clouds = {}
    for name in args.objects.split(","):
        scenario = load_scenario(data="contact: point\n")
        scenario.object = name
        scenario.validate()
        obs = AttemptExecutor(scenario).observe(np.random.default_rng(args.seed))
        clouds[name] = (numpy_to_point_cloud(obs.xyz_W, obs.rgb), scenario.table.top_z)
    variants = {
        "regressed (paper)": {},
        "decoded, coarse grasp only": {"decoder": MapGraspConfig(hypotheses=False)},
        "decoded + 8 hypotheses (default)": {"decoder": MapGraspConfig()},
    }
    print(f"{'proposer':34s} {'object':10s} {'median s':>9s} {'max s':>7s} {'candidates':>10s}")
    for label, kw in variants.items():
        for name, (cloud, table_z) in clouds.items():
            times, k = [], 0
            for _ in range(args.repeats):  # a new proposer each time: nothing cached from the last call
                proposer = LearnedGraspProposer(models.contact_map, models.pose, table_top_z=table_z, **kw)
                ctx = proposer.CreateDefaultContext()
                proposer.GetInputPort("object.point_cloud").FixValue(ctx, cloud)
                t0 = time.perf_counter()
                proposer.GetOutputPort("target_grasp").Eval(ctx)
                times.append(time.perf_counter() - t0)
                k = len(proposer.GetOutputPort("grasp_candidates").Eval(ctx))
            print(f"{label:34s} {name:10s} {np.median(times):9.3f} {np.max(times):7.3f} {k:10d}")
    print(f"max resident memory {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
