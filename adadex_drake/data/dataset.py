"""Torch datasets over the attempt store, split into train and validation *by object*.

`GraspAttemptDataset` items (dict of tensors, frame C, see `adadex_drake.data.schema`):
  p_obj (N, 6) float32, contact_map (N,) int64, p_vt (N, 13) float32, hand_cloud (M, 4) float32,
  state (29,) float32, target (29,), force (6,), intensity (6,), success () float32, object_index () int64.
`AdaptationPairDataset` items: p_vt_f, hand_cloud_f, state_f, state_s (the success in the failure's frame),
  correction (28,) from state_f to state_s, target_f (29,) the failure's commanded grasp, target_correction
  (28,) between the commanded grasps, distance ().

The store is read into memory once (a 5,000-attempt store is ~0.5 GB as float32 arrays).

Sources (`source=`, the record's ``source`` field, `adadex_drake.data.schema.SOURCES`): "rl" keeps the PPO
rollouts' attempts, "synthesis" every other source (the data engine's synthesis, heuristic and perturbation
records), "both" everything. Pairs are kept when both of their attempts are of the chosen sources. The
object split is computed over the whole store, so it is the same whichever sources are chosen. `None`
means the process default, `set_default_source` (what ``python -m adadex_drake.train --source`` sets).
"""

import zlib

import numpy as np
import torch
from torch.utils.data import Dataset

from adadex_drake.data.pairs import read_pairs
from adadex_drake.data.schema import SOURCES
from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.state import HandState

SPLITS = ("train", "val", "all")
SOURCE_SELECTIONS = ("both", "rl", "synthesis")
_default_source = "both"


def set_default_source(selection: str) -> str:
    """Sets the source selection of datasets built without an explicit `source` (both, rl or synthesis);
    returns the previous one (to restore it)."""
    global _default_source
    previous, _default_source = _default_source, _check_source(selection)
    return previous


def _check_source(selection: str) -> str:
    if selection not in SOURCE_SELECTIONS:
        raise ValueError(f"source must be one of {SOURCE_SELECTIONS}, got {selection!r}")
    return selection


def source_mask(source_codes: np.ndarray, selection: str) -> np.ndarray:
    """Per attempt, whether its `source` code belongs to `selection` (both, rl, synthesis = every non-rl)."""
    codes = np.asarray(source_codes)
    if _check_source(selection) == "both":
        return np.ones(len(codes), dtype=bool)
    rl = codes == SOURCES["rl"]
    return rl if selection == "rl" else ~rl


def validation_objects(objects, val_fraction: float, seed: int) -> set:
    """A deterministic object-level split: an object is in validation if its hash falls below the fraction."""
    names = sorted(set(objects))
    if len(names) < 2:
        return set()
    chosen = {n for n in names if (zlib.crc32(f"{seed}:{n}".encode()) % 10_000) / 10_000 < val_fraction}
    if not chosen:  # small stores: at least one validation object
        chosen = {names[zlib.crc32(str(seed).encode()) % len(names)]}
    if chosen == set(names):
        chosen.discard(names[0])
    return chosen


class _StoreRows:
    def __init__(self, store, fields, source: str | None = None):
        self.store = store if isinstance(store, AttemptStore) else AttemptStore(store)
        self.rows, self.meta = self.store.read_all(fields=list(dict.fromkeys([*fields, "source"])))
        if not self.meta:
            raise ValueError(f"{self.store.path} holds no attempts")
        self.source = _check_source(source or _default_source)
        self.in_source = source_mask(self.rows["source"], self.source)
        if not self.in_source.any():
            raise ValueError(f"{self.store.path} holds no attempts of source {self.source!r} "
                             f"(sources here: {sorted(set(int(c) for c in self.rows['source']))}, codes {SOURCES})")
        self.objects = [m["object"] for m in self.meta]
        self.object_names = sorted(set(self.objects))


def _split_indices(objects, split, val_fraction, seed):
    if split not in SPLITS:
        raise ValueError(f"split must be one of {SPLITS}, got {split!r}")
    val = validation_objects(objects, val_fraction, seed)
    if split == "all":
        return np.arange(len(objects)), val
    keep = [(o in val) == (split == "val") for o in objects]
    return np.flatnonzero(keep), val


class GraspAttemptDataset(Dataset):
    """Every attempt of the chosen split (classifier; contact map and pose use `successes_only`)."""

    FIELDS = ("object_cloud", "contact_map", "p_vt", "hand_cloud", "state", "target", "force", "intensity",
              "success")

    def __init__(self, store, split: str = "train", *, val_fraction: float = 0.2, seed: int = 0,
                 successes_only: bool = False, source: str | None = None):
        data = _StoreRows(store, self.FIELDS, source)
        idx, self.validation_objects = _split_indices(data.objects, split, val_fraction, seed)
        idx = idx[data.in_source[idx]]
        if successes_only:
            idx = idx[data.rows["success"][idx].astype(bool)]
        self.indices = idx
        r = data.rows
        self.object_names = data.object_names
        obj_index = np.array([data.object_names.index(o) for o in data.objects])
        self._t = {
            "p_obj": torch.from_numpy(r["object_cloud"][idx].astype(np.float32)),
            "contact_map": torch.from_numpy(r["contact_map"][idx].astype(np.int64)),
            "p_vt": torch.from_numpy(r["p_vt"][idx].astype(np.float32)),
            "hand_cloud": torch.from_numpy(r["hand_cloud"][idx].astype(np.float32)),
            "state": torch.from_numpy(r["state"][idx].astype(np.float32)),
            "target": torch.from_numpy(r["target"][idx].astype(np.float32)),
            "force": torch.from_numpy(r["force"][idx].astype(np.float32)),
            "intensity": torch.from_numpy(r["intensity"][idx].astype(np.float32)),
            "success": torch.from_numpy(r["success"][idx].astype(np.float32)),
            "object_index": torch.from_numpy(obj_index[idx].astype(np.int64)),
        }

    def __len__(self):
        return len(self.indices)

    def __getitem__(self, i):
        return {k: v[i] for k, v in self._t.items()}

    def success_rate(self) -> float:
        return float(self._t["success"].mean()) if len(self) else float("nan")


class AdaptationPairDataset(Dataset):
    """(failure, nearest success) pairs of the chosen split and pair metric."""

    FIELDS = ("p_vt", "hand_cloud", "state", "target", "success")

    def __init__(self, store, split: str = "train", *, metric: str = "combined", val_fraction: float = 0.2,
                 seed: int = 0, source: str | None = None):
        data = _StoreRows(store, self.FIELDS, source)
        pairs = read_pairs(data.store, metric)
        idx, self.validation_objects = _split_indices(data.objects, split, val_fraction, seed)
        keep = np.isin(pairs["fail"], idx) & data.in_source[pairs["fail"]] & data.in_source[pairs["success"]]
        f, s = pairs["fail"][keep], pairs["success"][keep]
        corr = pairs["correction"][keep]
        r = data.rows
        state_s = np.stack([HandState.from_vector(r["state"][fi]).apply_correction(c).to_vector()
                            for fi, c in zip(f, corr)]) if len(f) else np.zeros((0, 29))
        self._t = {
            "p_vt_f": torch.from_numpy(r["p_vt"][f].astype(np.float32)),
            "hand_cloud_f": torch.from_numpy(r["hand_cloud"][f].astype(np.float32)),
            "state_f": torch.from_numpy(r["state"][f].astype(np.float32)),
            "state_s": torch.from_numpy(state_s.astype(np.float32)),
            "correction": torch.from_numpy(corr.astype(np.float32)),
            "target_f": torch.from_numpy(r["target"][f].astype(np.float32)),
            "target_correction": torch.from_numpy(pairs["target_correction"][keep].astype(np.float32)),
            "distance": torch.from_numpy(pairs["distance"][keep].astype(np.float32)),
        }
        self.success_rows = s

    def __len__(self):
        return len(self._t["distance"])

    def __getitem__(self, i):
        return {k: v[i] for k, v in self._t.items()}
