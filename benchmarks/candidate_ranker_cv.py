"""Can a pre-contact score learned from executed candidates choose a better first grasp than the fixed order?

Reads `benchmarks/candidate_oracle.py` JSON lines (every candidate of each scene executed, with its
pre-contact features) and fits, in 5 folds split by object, a logistic score on each whole-object
hypothesis's features before contact: the distance of each pad to the nearest cloud point at the
decoded grasp (cm, clipped at 5), the contact-map model's probability of the pad's own id there, and the
hypothesis's rank in the fixed order. In each held-out scene the best-scored hypothesis is "executed";
its outcome is compared with the first hypothesis's (the deployed choice) and with the best one (an
oracle).

    python benchmarks/candidate_ranker_cv.py results/cand_s11.jsonl results/cand_se_s12.jsonl [--seed 0]
"""

import argparse
import json
import sys

import numpy as np
import torch

HYPOTHESES = 8  # 4 directions x 2 thumb sides at the default height: the deployed whole-object candidates
FEATURES = {"all": slice(0, 12 + HYPOTHESES), "pad distances": slice(0, 6), "rank only": slice(12, 12 + HYPOTHESES)}


def scene_features(row: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(features (H, 20), outcomes (H,)) of a scene's whole-object hypotheses in their order, or None."""
    cands = [c for c in row["candidates"] if c["name"].startswith("hypothesis") and "height 0.40" in c["name"]]
    cands = cands[:HYPOTHESES]
    if len(cands) < HYPOTHESES or any("pad_surface_m" not in c for c in cands):
        return None
    x = []
    for j, c in enumerate(cands):
        probs = np.asarray(c["pad_probs"])
        own = [probs[k, k + 1] for k in range(6)]
        x.append(np.concatenate([np.minimum(c["pad_surface_m"], 0.05) * 100.0, own, np.eye(HYPOTHESES)[j]]))
    return np.asarray(x, dtype=np.float32), np.asarray([float(c["success"]) for c in cands], dtype=np.float32)


def fit_logistic(x: np.ndarray, y: np.ndarray, l2: float = 1e-2):
    """A standardised L2 logistic regression (L-BFGS); returns a scoring function."""
    mu, sd = x.mean(0), x.std(0) + 1e-6
    xt, yt = torch.from_numpy((x - mu) / sd), torch.from_numpy(y)
    w = torch.zeros(x.shape[1], requires_grad=True)
    b = torch.zeros(1, requires_grad=True)
    opt = torch.optim.LBFGS([w, b], max_iter=200)

    def closure():
        opt.zero_grad()
        loss = torch.nn.functional.binary_cross_entropy_with_logits(xt @ w + b, yt) + l2 * (w * w).sum()
        loss.backward()
        return loss

    opt.step(closure)
    return lambda z: (torch.from_numpy((z - mu) / sd) @ w + b).detach().numpy()


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("files", nargs="+", help="candidate_oracle.py outputs (JSON lines)")
    p.add_argument("--seed", type=int, default=0, help="seeds the assignment of objects to folds")
    args = p.parse_args(argv)
    torch.manual_seed(args.seed)
    scenes = []
    for f in args.files:
        with open(f) as fh:
            for line in fh:
                row = json.loads(line)
                feats = scene_features(row)
                if feats is not None:
                    scenes.append((row["object"], *feats))
    if not scenes:
        p.error("no scene with all whole-object hypotheses executed")
    objects = sorted({s[0] for s in scenes})
    perm = np.random.default_rng(args.seed).permutation(objects)
    fold = {o: i % 5 for i, o in enumerate(perm)}
    print(f"{len(scenes)} scenes of {len(objects)} objects, {HYPOTHESES} hypotheses each, "
          f"{np.mean([s[2].mean() for s in scenes]):.1%} of them lift")
    print(f"{'features':<16} {'first hypothesis':>17} {'learned pick':>13} {'best (oracle)':>14}")
    for name, cols in FEATURES.items():
        first, pick, best = [], [], []
        for k in range(5):
            train = [s for s in scenes if fold[s[0]] != k]
            test = [s for s in scenes if fold[s[0]] == k]
            if not train or not test:
                continue
            score = fit_logistic(np.concatenate([s[1][:, cols] for s in train]), np.concatenate([s[2] for s in train]))
            for _, x, y in test:
                first.append(y[0])
                pick.append(y[int(np.argmax(score(x[:, cols])))])
                best.append(y.max())
        print(f"{name:<16} {np.mean(first):>17.1%} {np.mean(pick):>13.1%} {np.mean(best):>14.1%}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
