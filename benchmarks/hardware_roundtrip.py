"""Agreement of a grasp episode over LCM (two processes) with the in-process simulation.

For each seed: runs `python -m adadex_drake.hardware_sim` + `python -m adadex_drake.simulate --hardware`
over UDP multicast inside a private loopback-only network namespace (`unshare -n`; needs root), then
the same scenario and seed in one process, and prints both outcomes, the stage timelines and their
largest difference, which should be within one LCM command period (0.01 s).

    python benchmarks/hardware_roundtrip.py [--seeds 0,1] [--method heuristic] [--contact point]

Both sides are paced at real time, so each seed takes about 2 x (5 s of episode + ~5 s start-up).
"""

import argparse
import json
import sys

from adadex_drake.eval.lcm_roundtrip import (
    compare_with_in_process,
    private_namespace_unavailable,
    run_two_process_episode,
)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--seeds", default="0", help="comma-separated seeds")
    p.add_argument("--method", default="heuristic")
    p.add_argument("--contact", default="point", choices=["point", "hydroelastic"])
    p.add_argument("--json", action="store_true", help="print one JSON line per seed instead of a table")
    args = p.parse_args(argv)
    reason = private_namespace_unavailable()
    if reason:
        print(f"skipped: {reason}", file=sys.stderr)
        return 2
    all_agree = True
    for seed in [int(s) for s in args.seeds.split(",") if s.strip()]:
        lcm = run_two_process_episode(seed=seed, method=args.method, contact=args.contact)
        cmp = compare_with_in_process(lcm, seed=seed, method=args.method, contact=args.contact)
        agree = cmp["same_success"] and cmp["timeline_within_period"]
        all_agree &= agree
        if args.json:
            print(json.dumps({"seed": seed, "agree": agree, **cmp}, default=str))
            continue
        print(f"seed {seed}: in-process {'success' if cmp['in_process_success'] else 'failure'} "
              f"(rise {cmp['in_process_rise']:.3f} m), LCM {'success' if cmp['lcm_success'] else 'failure'} "
              f"(rise {cmp['lcm_rise']:.3f} m){'' if cmp['lcm_success'] else ': ' + cmp['lcm_reason']}")
        print(f"  {'stage':<10} {'in-process':>10} {'LCM':>8}")
        for (stage, t0), (_, t1) in zip(cmp["in_process_timeline"], cmp["lcm_timeline"]):
            print(f"  {stage:<10} {t0:10.3f} {t1:8.2f}")
        print(f"  same success: {cmp['same_success']}; same stages: {cmp['same_stages']}; largest timeline "
              f"difference {cmp['max_timeline_error']:.3f} s (LCM period {cmp['command_period']:.3f} s, "
              f"LCM times printed to 0.01 s): {'AGREE' if agree else 'DISAGREE'}")
        if lcm.returncode not in (0, 1):
            print("  controller output:\n" + lcm.controller_output + "\n  robot output:\n" + lcm.robot_output)
    return 0 if all_agree else 1


if __name__ == "__main__":
    raise SystemExit(main())
