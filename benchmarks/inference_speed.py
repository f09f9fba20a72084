"""Inference latency of the learned models on ONE CPU thread, batch 1 (the closed loop's setting).

Inputs: 1024 object points (P_obj / P_vt), 512 hand points, default model widths, random weights (latency
does not depend on the weights). Each case runs ``--warmup`` times, then ``--runs`` timed runs; the table gives
wall-clock mean, p95 and min in ms, and the mean CPU time of the calling thread (with one torch thread all
work runs there, so on a machine shared with other jobs "cpu" estimates the uncontended latency; the load
average is printed for that reason). "refinement iteration" is one closed-loop step: classifier forward +
adapter DDIM sampling (10 steps), the paper's 20-25 Hz (<= 40 ms) target.

    python benchmarks/inference_speed.py [--runs 30] [--warmup 5] [--threads 1] [--steps 10]

On glibc, fresh multi-megabyte activations are page-faulted in on every call; keeping freed memory in the
process (``MALLOC_MMAP_THRESHOLD_=268435456 MALLOC_TRIM_THRESHOLD_=268435456``) was ~10% faster here.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import numpy as np
import torch

from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.models.adapter import GraspAdapter
from adadex_drake.models.classifier import GraspClassifier
from adadex_drake.models.contact_map import ContactMapModel
from adadex_drake.models.image_classifier import ImageGraspClassifier
from adadex_drake.models.pose_generator import GraspPoseGenerator

TARGET_MS = 40.0


def _inputs(n: int, m: int, seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    spec = shadow_hand_spec()
    lo = torch.tensor(spec.lower_limits(), dtype=torch.float32)
    up = torch.tensor(spec.upper_limits(), dtype=torch.float32)
    # An object-sized blob (~10 cm) in O, a hand cloud around it.
    xyz = torch.randn(1, n, 3, generator=g) * 0.03
    p_obj = torch.cat([xyz, torch.rand(1, n, 3, generator=g)], dim=-1)
    p_vt = torch.zeros(1, n, 13)
    p_vt[..., :6] = p_obj
    contact = torch.rand(1, n, generator=g) < 0.05
    p_vt[..., 6] = torch.where(contact, torch.randint(1, 7, (1, n), generator=g).float(), torch.zeros(1, n))
    p_vt[..., 7:] = contact[..., None] * torch.rand(1, 1, 6, generator=g)
    hand = torch.cat([torch.randn(1, m, 3, generator=g) * 0.06,
                      torch.randint(1, 7, (1, m, 1), generator=g).float()], dim=-1)
    q = torch.nn.functional.normalize(torch.randn(1, 4, generator=g), dim=-1)
    j = lo + (up - lo) * torch.rand(1, 22, generator=g)
    state = torch.cat([torch.randn(1, 3, generator=g) * 0.05, q, j], dim=-1)
    cmap = torch.randint(0, 7, (1, n), generator=g)
    return p_obj, p_vt, hand, state, cmap


def _time(fn, runs: int, warmup: int) -> tuple[list[float], list[float]]:
    """-> (wall ms, thread CPU ms) per run."""
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(runs):
        t0, c0 = time.perf_counter(), time.thread_time()
        fn()
        wall.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    return wall, cpu


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=30)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--steps", type=int, help="DDIM steps of the adapter (default: its config's, 10 untrained)")
    ap.add_argument("--weights", nargs="?", const="shipped",
                    help="time trained models: a weights folder, or no value for the shipped ones (default: "
                         "untrained models of the constructors' default sizes)")
    ap.add_argument("--points", type=int, default=1024)
    ap.add_argument("--hand-points", type=int, default=512)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    p_obj, p_vt, hand, state, cmap = _inputs(args.points, args.hand_points)
    cm, pg = ContactMapModel().eval(), GraspPoseGenerator().eval()
    gcm = ContactMapModel(condition_on_grasp=True).eval()
    cl, ad, ic = GraspClassifier().eval(), GraspAdapter().eval(), ImageGraspClassifier().eval()
    if args.weights:
        from adadex_drake.models.pretrained import load_models
        m = load_models(None if args.weights == "shipped" else args.weights)
        cm, pg, cl, ad = m.contact_map.eval(), m.pose.eval(), m.classifier.eval(), m.adapter.eval()
        if args.weights == "shipped":
            from adadex_drake.models.pretrained import load_grasp_contact_map
            gcm = load_grasp_contact_map()
    args.steps = args.steps or ad.config["num_inference_steps"]
    # The adapter's other conditioning input, when it has one: the failed commanded grasp.
    target = state if ad.config.get("condition_on_target") else None
    gen = torch.Generator()

    def refine_iteration():
        prob = cl.predict_proba(p_vt, hand, state)
        gen.manual_seed(0)
        return prob, ad.refine(p_vt, state, num_steps=args.steps, generator=gen, target=target)

    cases = [
        ("contact map h_psi1", lambda: cm.predict(p_obj)),
        ("grasp-conditioned contact map", lambda: gcm.predict(p_obj, state)),
        ("pose generator h'_psi2", lambda: pg(p_obj, cmap)),
        ("generation (cmap + pose)", lambda: pg(p_obj, cm.predict(p_obj)[1])),
        ("classifier f_theta", lambda: cl.predict_proba(p_vt, hand, state)),
        (f"adapter g_phi ({args.steps} DDIM steps)",
         lambda: ad.sample(p_vt, state, num_steps=args.steps, generator=gen.manual_seed(0), target=target)),
        ("image classifier (render + CNN)", lambda: ic.predict_proba(p_vt, None, state)),
        ("refinement iteration (cls + adapter)", refine_iteration),
    ]
    params = {n: sum(p.numel() for p in m.parameters()) for n, m in
              (("contact map", cm), ("grasp cmap", gcm), ("pose", pg), ("classifier", cl), ("adapter", ad),
               ("image cls", ic))}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), batch 1, {args.points} object points, "
          f"{args.hand_points} hand points, {args.runs} runs after {args.warmup} warm-up; "
          f"load average {os.getloadavg()[0]:.2f} on {os.cpu_count()} CPUs")
    print("parameters: " + ", ".join(f"{n} {v / 1e6:.2f} M" for n, v in params.items()))
    print(f"{'model':40s} {'mean ms':>8s} {'p95 ms':>8s} {'min ms':>8s} {'cpu ms':>8s}")
    results = {}
    with torch.inference_mode():
        for name, fn in cases:
            wall, cpu = _time(fn, args.runs, args.warmup)
            results[name] = (wall, cpu)
            print(f"{name:40s} {statistics.fmean(wall):8.2f} {float(np.percentile(wall, 95)):8.2f} "
                  f"{min(wall):8.2f} {statistics.fmean(cpu):8.2f}")
    wall, cpu = results["refinement iteration (cls + adapter)"]
    mean = statistics.fmean(wall)
    print(f"refinement iteration: {mean:.1f} ms wall mean ({1e3 / mean:.0f} Hz), "
          f"p95 {np.percentile(wall, 95):.1f} ms, "
          f"{statistics.fmean(cpu):.1f} ms CPU; target <= {TARGET_MS:.0f} ms: "
          f"{'met' if mean <= TARGET_MS else 'NOT met'} (wall mean)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
