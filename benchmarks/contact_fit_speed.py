"""Time of one first-grasp fit (`planning.contact_fit.ContactMapFitter.fit`) on one CPU thread.

The cloud: 1024 points sampled on mug_02; the map: the pads of a grasp synthesized on the mesh, each
labelling the points within 1 cm of it; the guess: that grasp moved 2 cm and its joints 0.1 rad. Prints
seconds per fit for the default settings and for 1, 2 and 4 guesses, the time per optimisation step, and
the fitted pads' distance to their regions.

    python benchmarks/contact_fit_speed.py [--repeats 3] [--object mug_02]
"""

import argparse
import time

import numpy as np
import torch
import trimesh


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--object", default="mug_02")
    p.add_argument("--repeats", type=int, default=3)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from adadex_drake.data.synthesis import GraspSynthesizer
    from adadex_drake.objects import get_object
    from adadex_drake.planning.contact_fit import ContactMapFitter

    mesh = get_object(args.object).mesh
    table_z = float(mesh.bounds[0, 2])
    synth = GraspSynthesizer().synthesize(mesh, 8, seed=0, table_z=table_z)
    best = int(np.argmin(np.where(synth.valid, synth.energy, np.inf)))
    state = synth.states[best]
    cloud, _ = trimesh.sample.sample_surface_even(mesh, 1024, seed=1)
    fitter = ContactMapFitter()
    pads, _ = fitter.kin.pad_poses(torch.as_tensor(state[None], dtype=torch.float32))
    labels = np.zeros(len(cloud), dtype=np.int64)
    for k in np.flatnonzero(synth.contact_pads[best]) + 1:
        labels[np.linalg.norm(cloud - pads[0, k - 1].numpy(), axis=1) < 0.01] = k
    guess = state.copy()
    guess[:3] += [0.02, 0.0, 0.0]
    guess[7:] += 0.1
    cfg = fitter.config
    pads = sorted(int(k) for k in set(labels[labels > 0]))
    print(f"{args.object}: {int((labels > 0).sum())} labelled points, pads {pads}; "
          f"{cfg.particles_per_guess} particles per guess, {cfg.synthesis.num_steps} steps")
    print(f"{'guesses':>8}{'particles':>10}{'s per fit':>11}{'ms per step':>13}{'pad error cm':>14}")
    for g in (1, 2, 4):
        times = []
        for r in range(args.repeats):
            t0 = time.perf_counter()
            fit = fitter.fit(cloud, labels, np.repeat(guess[None], g, axis=0), table_z=table_z, seed=r)
            times.append(time.perf_counter() - t0)
        sel = np.flatnonzero(fit.pads)
        p_fit, _ = fitter.kin.pad_poses(torch.as_tensor(fit.states[:1], dtype=torch.float32))
        err = np.linalg.norm(p_fit[0].numpy()[sel] - fit.centroids[sel], axis=1).mean()
        t = float(np.median(times))
        print(f"{g:>8}{g * cfg.particles_per_guess:>10}{t:>11.2f}{1e3 * t / cfg.synthesis.num_steps:>13.1f}"
              f"{100 * err:>14.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
