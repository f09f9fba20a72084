"""Can a pre-contact score learned from executed candidates choose a better first grasp than the fixed order?

Reads `benchmarks/candidate_oracle.py` JSON lines (every candidate of each scene executed, with its
pre-contact features) and fits, in 5 folds split by object, a logistic score on each whole-object
hypothesis's features before contact: the distance of each pad to the nearest cloud point at the
decoded grasp (cm, clipped at 5), the contact-map model's probability of the pad's own id there, and the
hypothesis's rank in the fixed order. In each held-out scene the best-scored hypothesis is "executed";
its outcome is compared with the first hypothesis's (the deployed choice) and with the best one (an
oracle).

`--geometry` re-observes each scene (the candidate oracle's scenario and seed: the same cloud) and adds
analytic grasp features of each hypothesis's contact targets: grasp width (cm), the alignment of the
thumb's and the fingers' surface normals (local PCA of the cloud, pointing outwards) with the grasp line,
the torque arm of the cloud's centroid about the grasp line (cm), the grasp centre's height above the
centroid (cm), the grasp line's tilt, the contacts' local flatness.

`--evaluator` adds the DexDiffuser vision evaluator's logit of P(lift) before contact (recorded by
`candidate_oracle.py` as `evaluator_p`) as a feature.

`--touch` prints, per file, what a touch-then-choose policy would lift: try the hypotheses in their order
(up to K), close on each, and lift the first whose pre-lift touch has the thumb and at least `n` pads in
contact (else the K-th: where the hand is). No learning, no fit: the recorded touch of each candidate.
With `--predicted-touch CHECKPOINT` (a model of `python -m adadex_drake.train grasp_cmap`) the same
policy runs on the touch that grasp-conditioned contact map *predicts* before contact (a pad touches where it
labels >= 3 points; the scene re-observed, or the prediction `candidate_oracle.py --grasp-cmap` recorded),
so the chosen hypothesis is the first grasp itself; and how often the predicted pads agree with the
recorded ones.

    python benchmarks/candidate_ranker_cv.py results/cand_s11.jsonl results/cand_se_s12.jsonl \
        [--geometry] [--evaluator] [--touch] [--predicted-touch runs/NAME/grasp_cmap/best] [--seed 0]
"""

import argparse
import sys

import numpy as np
import torch
from scene_runs import scene_rows

HYPOTHESES = 8  # 4 directions x 2 thumb sides at the default height: the deployed whole-object candidates
BASE = 12 + HYPOTHESES  # pad distances (6), own-id probabilities (6), rank one-hot
GEOMETRY = 7
FEATURES = {"all": list(range(BASE)), "pad distances": list(range(6)), "rank only": list(range(12, BASE))}
GEOMETRY_FEATURES = {"geometry": list(range(BASE, BASE + GEOMETRY)),
                     "geometry + rank": [*range(12, BASE), *range(BASE, BASE + GEOMETRY)],
                     "geometry + all": list(range(BASE + GEOMETRY))}


def whole_object_hypotheses(row: dict, needs: str) -> list[dict] | None:
    """A scene's whole-object hypotheses (the deployed 8, default height) in their order, or None when one
    is missing or has no `needs` field (it could not be built or executed)."""
    cands = [c for c in row["candidates"] if c["name"].startswith("hypothesis") and "height 0.40" in c["name"]]
    cands = cands[:HYPOTHESES]
    if len(cands) < HYPOTHESES or any(needs not in c for c in cands):
        return None
    return cands


def evaluator_logit(cands: list[dict]) -> np.ndarray:
    """(H, 1): the vision evaluator's logit of P(lift) of each hypothesis."""
    p = np.clip([c["evaluator_p"] for c in cands], 1e-4, 1 - 1e-4)
    return np.log(p / (1 - p))[:, None].astype(np.float32)


def predicted_pads(c: dict, min_points: int = 3) -> list[int]:
    """The pads (1..6) the grasp-conditioned map predicts in contact at candidate c."""
    return [k + 1 for k, n in enumerate(c["predicted_pad_points"]) if n >= min_points]


def scene_features(row: dict) -> tuple[np.ndarray, np.ndarray] | None:
    """(features (H, 20), outcomes (H,)) of a scene's whole-object hypotheses in their order, or None."""
    cands = whole_object_hypotheses(row, "pad_surface_m")
    if cands is None:
        return None
    x = []
    for j, c in enumerate(cands):
        probs = np.asarray(c["pad_probs"])
        own = [probs[k, k + 1] for k in range(6)]
        x.append(np.concatenate([np.minimum(c["pad_surface_m"], 0.05) * 100.0, own, np.eye(HYPOTHESES)[j]]))
    return np.asarray(x, dtype=np.float32), np.asarray([float(c["success"]) for c in cands], dtype=np.float32)


def observed_cloud(row: dict, rgb: bool = False):
    """The scene's object cloud (N, 3) in W, observed as `candidate_oracle.py` observed it (with `rgb`:
    (xyz, rgb (N, 3)))."""
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.data.executor import AttemptExecutor

    scenario = load_scenario(data="contact: point\n").for_trial(row["object"], row["scene_seed"])
    obs = AttemptExecutor(scenario).observe(np.random.default_rng(row["scene_seed"]))
    return (obs.xyz_W, obs.rgb) if rgb else obs.xyz_W


def add_predicted_touch(row: dict, model) -> None:
    """Fills each executed candidate's `predicted_pad_points` (points the grasp-conditioned `model` labels
    with each pad 1..6 at the candidate's recorded state) where the candidate oracle did not record them."""
    from adadex_drake.systems.object_frame import cloud_frame, cloud_to_C, state_to_C

    todo = [c for c in row["candidates"] if "state" in c and "predicted_pad_points" not in c]
    if not todo:
        return
    xyz, rgb = observed_cloud(row, rgb=True)
    p_WC = cloud_frame(xyz)
    p_obj = torch.as_tensor(np.concatenate([cloud_to_C(xyz, p_WC), rgb], axis=1), dtype=torch.float32)[None]
    states = torch.as_tensor(np.stack([state_to_C(np.asarray(c["state"]), p_WC).to_vector() for c in todo]),
                             dtype=torch.float32)
    labels = model.predict(p_obj.expand(len(todo), -1, -1), states)[0].numpy()
    for c, lab in zip(todo, labels):
        c["predicted_pad_points"] = [int((lab == k).sum()) for k in range(1, 7)]


def geometry_features(cloud: np.ndarray, targets: dict, k: int = 16) -> np.ndarray:
    """Analytic features (GEOMETRY,) of a thumb-opposition hypothesis: see the module docstring."""
    from scipy.spatial import cKDTree

    pts = np.asarray(cloud, dtype=float)
    centre = pts.mean(axis=0)
    t = {int(pad): np.asarray(p, dtype=float) for pad, p in targets.items()}
    thumb, fingers = t[5], [t[pad] for pad in (1, 2, 3, 4) if pad in t]
    finger_mean = np.mean(fingers, axis=0)
    width = float(np.linalg.norm(finger_mean - thumb))
    u = (finger_mean - thumb) / max(width, 1e-9)
    tree = cKDTree(pts)
    normals, flatness = [], []
    for q in [thumb, *fingers]:
        _, nb = tree.query(q, k)
        local = pts[nb] - pts[nb].mean(axis=0)
        w, v = np.linalg.eigh(local.T @ local)
        n = v[:, 0] if v[:, 0] @ (q - centre) >= 0 else -v[:, 0]
        normals.append(n)
        flatness.append(w[0] / max(w.sum(), 1e-12))
    mid = 0.5 * (thumb + finger_mean)
    d = centre - mid
    arm = float(np.linalg.norm(d - (d @ u) * u))
    return np.array([width * 100.0, normals[0] @ -u, np.mean([n @ u for n in normals[1:]]), arm * 100.0,
                     (mid[2] - centre[2]) * 100.0, abs(u[2]), 10.0 * np.mean(flatness)], dtype=np.float32)


#: which touch a touch-then-choose policy reads: the recorded pre-lift touch, the grasp-conditioned map's
#: prediction before contact, or the geometric one (the pads within the 1.2 cm touch radius of the cloud at
#: the pre-squeeze grasp).
TOUCHES = {"recorded": lambda c: c["touch_pads"], "predicted": lambda c: predicted_pads(c),
           "geometry": lambda c: [k + 1 for k, d in enumerate(c["pad_surface_m"]) if d < 0.012]}


def touch_then_choose(rows: list[dict], tries: int, min_pads: int, touch: str = "recorded") -> list[bool]:
    """Per scene with all whole-object hypotheses executed: the outcome of the first of the first `tries`
    hypotheses whose touch (`TOUCHES`) has the thumb (pad 5) and >= `min_pads` pads in contact, else of the
    last tried (a predicted touch: of the first, where nothing has moved)."""
    out, pads = [], TOUCHES[touch]
    for row in rows:
        cands = whole_object_hypotheses(row, "predicted_pad_points" if touch == "predicted" else "touch_pads")
        if cands is None or any("touch_pads" not in c for c in cands):
            continue
        tried = cands[:tries]
        good = [c for c in tried if 5 in pads(c) and len(pads(c)) >= min_pads]
        fallback = tried[-1] if touch == "recorded" else tried[0]
        out.append(bool((good[0] if good else fallback)["success"]))
    return out


def touch_agreement(rows: list[dict], touch: str) -> tuple[float, float, int]:
    """(share of pads whose `touch` contact matches the recorded one, share of candidates whose pad set is
    exactly the recorded one, candidates) over the executed candidates that have it."""
    pads, exact, n = [], [], 0
    for row in rows:
        for c in row["candidates"]:
            try:
                pred, real = set(TOUCHES[touch](c)), set(c["touch_pads"])
            except KeyError:
                continue
            pads.extend((k in pred) == (k in real) for k in range(1, 7))
            exact.append(pred == real)
            n += 1
    return float(np.mean(pads)) if pads else float("nan"), float(np.mean(exact)) if exact else float("nan"), n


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
    p.add_argument("--geometry", action="store_true", help="add analytic features (re-observes every scene)")
    p.add_argument("--evaluator", action="store_true", help="add the vision evaluator's logit as a feature")
    p.add_argument("--touch", action="store_true", help="also the touch-then-choose policy, per file")
    p.add_argument("--predicted-touch", metavar="CHECKPOINT",
                   help="also that policy on this grasp-conditioned contact map's predicted touch, per file")
    p.add_argument("--seed", type=int, default=0, help="seeds the assignment of objects to folds")
    args = p.parse_args(argv)
    torch.set_num_threads(1)  # deterministic reductions in the fits
    scenes = []
    for f in args.files:
        for row in scene_rows(f):
            feats = scene_features(row)
            if feats is None:
                continue
            x, y = feats
            if args.geometry:
                cloud = observed_cloud(row)
                x = np.concatenate([x, [geometry_features(cloud, c["targets"])
                                        for c in whole_object_hypotheses(row, "targets")]], axis=1)
            if args.evaluator:  # the last column
                cands = whole_object_hypotheses(row, "evaluator_p")
                if cands is None:
                    continue
                x = np.concatenate([x, evaluator_logit(cands)], axis=1)
            scenes.append((row["object"], x, y))
    if not scenes:
        p.error("no scene with all whole-object hypotheses executed")
    objects = sorted({s[0] for s in scenes})
    perm = np.random.default_rng(args.seed).permutation(objects)
    fold = {o: i % 5 for i, o in enumerate(perm)}
    print(f"{len(scenes)} scenes of {len(objects)} objects, {HYPOTHESES} hypotheses each, "
          f"{np.mean([s[2].mean() for s in scenes]):.1%} of them lift")
    print(f"{'features':<16} {'first hypothesis':>17} {'learned pick':>13} {'best (oracle)':>14}")
    sets = {**FEATURES, **(GEOMETRY_FEATURES if args.geometry else {})}
    if args.evaluator:
        ev = BASE + (GEOMETRY if args.geometry else 0)
        sets = {**sets, "evaluator": [ev], "evaluator + rank": [*range(12, BASE), ev]}
    for name, cols in sets.items():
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
    if args.touch:
        print("touch-then-choose (lifts; K hypotheses tried at most, thumb and >= n pads in contact):")
        for f in args.files:
            rows = scene_rows(f)
            cells = [f"K {k}, n {n}: {np.mean(touch_then_choose(rows, k, n)):.0%}"
                     for k in (1, 2, 3, 8) for n in (3, 4)]
            print(f"  {f} ({len(touch_then_choose(rows, 1, 3))} scenes): " + "; ".join(cells))
    if args.predicted_touch:
        print("predict-then-choose (lifts; the first of K hypotheses whose PREDICTED touch has the thumb and >= n "
              "pads, else the first):")
        from adadex_drake.models.checkpoints import CheckpointError
        from adadex_drake.models.pretrained import load_grasp_contact_map
        try:
            model = load_grasp_contact_map(args.predicted_touch)
        except CheckpointError as e:
            p.error(str(e))
        for f in args.files:
            rows = scene_rows(f)
            for row in rows:
                add_predicted_touch(row, model)
            done = touch_then_choose(rows, 1, 3, "predicted")
            if not done:
                print(f"  {f}: no scene with every whole-object hypothesis executed")
                continue
            print(f"  {f} ({len(done)} scenes):")
            for touch in ("predicted", "geometry"):
                cells = [f"K {k}, n {n}: {np.mean(touch_then_choose(rows, k, n, touch)):.0%}"
                         for k in (2, 3, 8) for n in (2, 3, 4)]
                agree, exact, n = touch_agreement(rows, touch)
                print(f"    {touch:<9} touch: " + "; ".join(cells)
                      + f"\n              against the recorded touch, {n} candidates: {agree:.0%} of the pads "
                      f"agree, {exact:.0%} of the pad sets are exact")
    return 0


if __name__ == "__main__":
    sys.exit(main())
