"""Adaptation pairs: each failed attempt and the successful attempt of the same object it should become.

Pairing (`PairingRule`): a failure that is a perturbation of a success (`parent` >= 0, the data engine's
informative failures) is paired with that parent: its correction is exactly the inverse of the
perturbation, a target the touch can explain (the fingers landed off where the success put them). Every
other failure is paired with its nearest success under d (the paper's rule), kept only when that success
is within `max_distance`: on the seen store the median nearest success of a synthesized or heuristic
failure is d = 7.1 (about 5 cm and 0.4 rad away, a different grasp altogether), and regressing the
adapter onto such pairs taught it nothing but noise (issue 4: validation d no better than no correction).
`PairingRule(use_parents=False, max_distance=inf)` is the paper's rule exactly.

Distance (paper Sec. 3.5), with theta the geodesic angle between the palm orientations:

    d(s, s') = 10 * sqrt(||p - p'||^2 + theta(q, q')^2) + ||j - j'||        (metric "combined")

and the supplementary ablations' "se3" (the first term) and "joints" (the second term), see
`adadex_drake.hand.state.state_distance`.

Frames: records are in each placement's perceived frame C, whose yaw relative to the object differs between
placements, so states are compared in the true object frame O (X_CO at rest is stored per shard; the
simulation knows it). The stored correction target is the success expressed in the *failure's* frame C:
the adapter sees the failure's P_vt in C and must output Δs in C.

Layout: STORE/pairs/<metric>/ arrays `fail` (P,) and `success` (P,) row indices into the store's
`read_all()` order, `distance` (P,), `correction` (P, 28) = s^f.correction_to(s^s in C_f) between the measured pre-lift
states, `target_correction` (P, 28), the same between the two attempts' commanded grasps, and `kind` (P,)
(PAIR_KINDS: 0 nearest success, 1 parent); written atomically like shards; attrs record the shard list the
rows refer to and the pairing rule.
"""

import math
import os
import shutil
import uuid
from dataclasses import dataclass

import numpy as np
import zarr
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RigidTransform

from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.state import CORRECTION_DIM, HandState

METRICS = ("combined", "se3", "joints")

PAIR_KINDS = {"nearest": 0, "parent": 1}


@dataclass(frozen=True)
class PairingRule:
    """How failures find their success. `max_distance` (in units of d) bounds nearest-success pairs only."""

    use_parents: bool = True
    max_distance: float = 4.0

    def as_dict(self) -> dict:
        return {"use_parents": self.use_parents, "max_distance": self.max_distance}


PAPER_PAIRING = PairingRule(use_parents=False, max_distance=math.inf)


def _X(pose7: np.ndarray) -> RigidTransform:
    q = np.asarray(pose7[3:], dtype=float)
    return RigidTransform(Quaternion(q / np.linalg.norm(q)), np.asarray(pose7[:3], dtype=float))


def pairwise_distance(a: np.ndarray, b: np.ndarray, mode: str = "combined") -> np.ndarray:
    """d between every state of a (A, 29) and b (B, 29), same frame -> (A, B). Vectorised state_distance."""
    if mode not in METRICS:
        raise ValueError(f"unknown pair metric {mode!r}; choose from {METRICS}")
    dp2 = np.sum((a[:, None, :3] - b[None, :, :3]) ** 2, axis=-1)
    qa = a[:, 3:7] / np.linalg.norm(a[:, 3:7], axis=1, keepdims=True)
    qb = b[:, 3:7] / np.linalg.norm(b[:, 3:7], axis=1, keepdims=True)
    dot = np.clip(np.abs(qa @ qb.T), 0.0, 1.0)
    theta = 2.0 * np.arccos(dot)
    se3 = 10.0 * np.sqrt(dp2 + theta**2)
    joints = np.linalg.norm(a[:, None, 7:] - b[None, :, 7:], axis=-1)
    return {"combined": se3 + joints, "se3": se3, "joints": joints}[mode]


def _global_parents(rows: dict, meta: list[dict]) -> np.ndarray:
    """The store row of each attempt's parent success (-1 for none); `parent` is a row inside the shard."""
    if "parent" not in rows:
        return np.full(len(meta), -1, dtype=np.int64)
    index = {(m["shard"], m["row"]): i for i, m in enumerate(meta) if "row" in m}
    out = np.full(len(meta), -1, dtype=np.int64)
    for i, (m, p) in enumerate(zip(meta, rows["parent"])):
        if p >= 0:
            out[i] = index.get((m["shard"], int(p)), -1)
    return out


def build_pairs(rows: dict, meta: list[dict], shard_attrs: dict[str, dict], mode: str = "combined",
                rule: PairingRule = PairingRule()) -> dict:
    """Pairs every failure with its parent success or its nearest success of the same object (see
    `PairingRule`); failures with neither are left out."""
    states_O = np.empty_like(rows["state"])
    X_CO = {name: _X(np.asarray(a["X_CO_rest"])) for name, a in shard_attrs.items()}
    for i, m in enumerate(meta):
        # s in C -> s in O: X_OC = X_CO^-1
        states_O[i] = HandState.from_vector(rows["state"][i]).expressed_in(X_CO[m["shard"]].inverse()).to_vector()
    objects = np.array([m["object"] for m in meta])
    success = rows["success"].astype(bool)
    parents = _global_parents(rows, meta) if rule.use_parents else np.full(len(meta), -1, dtype=np.int64)
    fail_idx, succ_idx, dist, corr, tcorr, kind = [], [], [], [], [], []
    for obj in np.unique(objects):
        f = np.flatnonzero((objects == obj) & ~success)
        s = np.flatnonzero((objects == obj) & success)
        if len(f) == 0 or len(s) == 0:
            continue
        d = pairwise_distance(states_O[f], states_O[s], mode)
        nearest = np.argmin(d, axis=1)
        column = {int(si): c for c, si in enumerate(s)}
        for k, fi in enumerate(f):
            p = int(parents[fi])
            if p >= 0 and rows["success"][p] and p in column:
                si, dk, kd = p, d[k, column[p]], PAIR_KINDS["parent"]
            elif d[k, nearest[k]] <= rule.max_distance:
                si, dk, kd = s[nearest[k]], d[k, nearest[k]], PAIR_KINDS["nearest"]
            else:
                continue
            s_f = HandState.from_vector(rows["state"][fi])
            # The success in the failure's frame C_f: X_CfO X_OCs.
            X_CfCs = X_CO[meta[fi]["shard"]] @ X_CO[meta[si]["shard"]].inverse()
            s_s = HandState.from_vector(rows["state"][si]).expressed_in(X_CfCs)
            fail_idx.append(fi)
            succ_idx.append(si)
            dist.append(dk)
            kind.append(kd)
            corr.append(s_f.correction_to(s_s))
            if "target" in rows:  # the same pair between the commanded grasps
                t_s = HandState.from_vector(rows["target"][si]).expressed_in(X_CfCs)
                tcorr.append(HandState.from_vector(rows["target"][fi]).correction_to(t_s))
    return {"fail": np.asarray(fail_idx, dtype=np.int64), "success": np.asarray(succ_idx, dtype=np.int64),
            "distance": np.asarray(dist, dtype=np.float64), "kind": np.asarray(kind, dtype=np.uint8),
            "correction": np.asarray(corr, dtype=np.float64).reshape(-1, CORRECTION_DIM),
            "target_correction": np.asarray(tcorr if tcorr else np.zeros((0, CORRECTION_DIM)),
                                            dtype=np.float64).reshape(-1, CORRECTION_DIM)}


def write_pairs(store: AttemptStore, mode: str = "combined", rule: PairingRule = PairingRule()) -> dict:
    """Builds the pairs of `mode` over the whole store and writes STORE/pairs/<mode> atomically."""
    shard_attrs = store.finished_shards(repair=False)
    rows, meta = store.read_all(fields=["state", "target", "success", "parent"])
    pairs = build_pairs(rows, meta, shard_attrs, mode, rule)
    base = store.path / "pairs"
    if not (base / "zarr.json").exists():
        zarr.open_group(str(base), mode="w")
    tmp = base / f".tmp-{mode}-{uuid.uuid4().hex[:8]}"
    group = zarr.open_group(str(tmp), mode="w")
    for name, a in pairs.items():
        arr = group.create_array(name, shape=a.shape, dtype=a.dtype, chunks=tuple(max(1, s) for s in a.shape))
        if a.size:
            arr[...] = a
    group.attrs.update({"metric": mode, "shards": sorted(shard_attrs), "num_pairs": int(len(pairs["fail"])),
                         "pairing": rule.as_dict()})
    final = base / mode
    old = None
    if final.exists():
        old = base / f".old-{mode}-{uuid.uuid4().hex[:8]}"
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return pairs


def read_pairs(store: AttemptStore, mode: str = "combined") -> dict:
    path = store.path / "pairs" / mode
    if not path.exists():
        raise FileNotFoundError(f"{store.path} has no '{mode}' pairs; run "
                                f"`python -m adadex_drake.collect pairs {store.path} --metric {mode}`")
    group = zarr.open_group(str(path), mode="r")
    shards = sorted(store.finished_shards(repair=False))
    if list(group.attrs["shards"]) != shards:
        raise ValueError(f"{path} was built for another shard set; rebuild it with `collect pairs`")
    out = {k: np.asarray(group[k][...]) for k in ("fail", "success", "distance", "correction", "target_correction")}
    # Pairs written before parents were used are all nearest-success pairs.
    out["kind"] = (np.asarray(group["kind"][...]) if "kind" in group
                   else np.zeros(len(out["fail"]), dtype=np.uint8))
    return out


__all__ = ["METRICS", "PAIR_KINDS", "PAPER_PAIRING", "PairingRule", "build_pairs", "pairwise_distance", "read_pairs",
           "write_pairs"]
