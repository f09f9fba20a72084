"""Training tasks of the DexDiffuser baselines (methods ``diffuser`` and ``diffuser-vt``).

    python -m adadex_drake.train diffuser --data STORE --out runs/NAME
    python -m adadex_drake.train diffuser_evaluator --data STORE --out runs/NAME
    python -m adadex_drake.train diffuser_evaluator_vt --data STORE --out runs/NAME

| task                  | model (KIND)                           | data (split by object)                      |
|-----------------------|----------------------------------------|---------------------------------------------|
| diffuser              | BPSGraspDiffuser (diffuser)            | successes: BPS(P_obj) -> commanded grasp    |
| diffuser_evaluator    | BPSGraspEvaluator (diffuser_evaluator) | every attempt: (BPS, commanded grasp) -> y  |
| diffuser_evaluator_vt | BPSGraspEvaluator, ``tactile=True``    | every attempt: (BPS, measured pre-lift      |
|                       |                                        | state, touch) -> y                          |

The vision-only evaluator scores the diffuser's samples before anything is executed, so its grasp input is
the commanded grasp. The visuo-tactile one judges the grasp at the pre-lift moment through the closed loop's
`Judge` protocol, which hands over the measured state and P_vt (not the commanded grasp): it is trained on
exactly those, the measured pre-lift ``state`` and the tactile vector `adadex_drake.models.bps.tactile_features`
of the stored P_vt (intensities, contact flags and per-pad contact locations, 30 floats).

The BPS vector of every cloud is computed once per run (in memory) with the basis of the model's config.
The models are MLPs on ~300-D inputs: an epoch takes seconds on one CPU thread.

Validation and the trivial references (``baseline_*``, same validation data):
- diffuser: ``val_best_d``, the mean over validation successes of the best of ``num_samples`` (16) seeded
  samples' pair distance d (`adadex_drake.data.pairs.pairwise_distance`, combined) to the nearest success of
  the same placement (shard: the same cloud and frame C), on a fixed seeded subset of ``val_rows``
  validation successes; ``val_sample_d`` the mean over samples. References: the training-mean grasp (mean p,
  chordal-mean q, mean j) ``baseline_mean_grasp_d``, and the best of as many random training successes
  (other objects: the unconditional prior) ``baseline_random_best_d``.
- evaluators: BCE, accuracy, precision, recall, F1, AUROC, ECE, Brier (as the classifier's); best epoch by
  AUROC, reference 0.5 (and the constant training success rate's BCE and accuracy).

Registration: importing this module adds its tasks to `adadex_drake.training.tasks.TASKS`; `DiffuserTrainConfig`
is the `TrainConfig` of these tasks (its own defaults and model presets; ablations do not apply).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from adadex_drake.data.pairs import pairwise_distance
from adadex_drake.training.errors import TrainingError
from adadex_drake.training.metrics import mean_quaternion
from adadex_drake.training.tasks import (
    TASKS,
    ClassifierTask,
    Defaults,
    Rows,
    Task,
    TrainConfig,
    _position_stats,
    resolve_model_config,
)

__all__ = ["DIFFUSER_DEFAULTS", "DIFFUSER_MODELS", "DIFFUSER_PRESETS", "DiffuserTask", "DiffuserTrainConfig",
           "EvaluatorTask", "VTEvaluatorTask", "resolve_diffuser_model_config"]

DIFFUSER_MODELS = ("diffuser", "diffuser_evaluator", "diffuser_evaluator_vt")

DIFFUSER_DEFAULTS = {
    # Measured on the 2-core machine (one thread, shared): diffuser ~1 s per epoch of 1,310 successes plus
    # ~2 s of validation sampling; evaluators ~1 s per epoch of 3,750 attempts.
    "diffuser": Defaults(64, 1e-3, 150),
    "diffuser_evaluator": Defaults(128, 1e-3, 60),
    "diffuser_evaluator_vt": Defaults(128, 1e-3, 60),
}

DIFFUSER_PRESETS: dict[str, dict[str, dict]] = {
    "default": {},
    # Small networks for tests and smoke runs.
    "tiny": {"diffuser": dict(num_basis=32, cond_dim=32, cond_widths=[32], hidden=32, num_blocks=1, time_dim=16),
             "diffuser_evaluator": dict(num_basis=32, widths=[32])},
}
_CONFIG_KEYS = ("diffuser", "diffuser_evaluator")


def resolve_diffuser_model_config(value) -> dict[str, dict]:
    """``--model-config`` for these tasks: a preset (default, tiny), a JSON object or a JSON file mapping
    ``diffuser`` / ``diffuser_evaluator`` (both evaluators) to constructor keyword arguments."""
    return resolve_model_config(value, DIFFUSER_PRESETS, _CONFIG_KEYS)


@dataclass
class DiffuserTrainConfig(TrainConfig):
    """`TrainConfig` of the DexDiffuser tasks.

    Extra attributes:
      num_samples: the diffuser's best-of-N in validation (the method's default N).
      val_rows: validation successes the diffuser is sampled for each epoch (a fixed seeded subset).
    """

    num_samples: int = 16
    val_rows: int = 128

    def __post_init__(self):
        if self.model not in DIFFUSER_MODELS:
            raise TrainingError(f"unknown DexDiffuser model {self.model!r}; choose from {', '.join(DIFFUSER_MODELS)}")
        if self.ablation:
            raise TrainingError(f"ablations do not apply to the {self.model} model")
        d = DIFFUSER_DEFAULTS[self.model]
        self.epochs = d.epochs if self.epochs is None else int(self.epochs)
        self.batch_size = d.batch_size if self.batch_size is None else int(self.batch_size)
        self.lr = d.lr if self.lr is None else float(self.lr)
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise TrainingError("--epochs and --batch-size must be >= 1 and --lr > 0")
        if self.max_train_samples is not None and self.max_train_samples < 2:
            raise TrainingError("--max-train-samples must be >= 2")
        if self.num_samples < 1 or self.val_rows < 1:
            raise TrainingError("num_samples and val_rows must be >= 1")
        self.model_config = resolve_diffuser_model_config(self.model_config)


# ---- shared data ---------------------------------------------------------------------------------------
class _BPSTask(Task):
    """Reads the attempts of a split and replaces the clouds by their BPS vectors (and touch by its vector)."""

    def _basis(self) -> torch.Tensor:
        from adadex_drake.models.bps import DEFAULT_BPS_RADIUS, DEFAULT_BPS_SEED, DEFAULT_NUM_BASIS, basis_points
        kw = self.model_kwargs()
        return torch.from_numpy(basis_points(kw.get("num_basis", DEFAULT_NUM_BASIS),
                                             kw.get("bps_radius", DEFAULT_BPS_RADIUS),
                                             kw.get("bps_seed", DEFAULT_BPS_SEED)))

    def _bps_rows(self, split: str, successes_only: bool, grasp_key: str, tactile: bool) -> Rows:
        from adadex_drake.models.bps import bps_encode, tactile_features
        ds = self._attempts(split, successes_only)
        what = "successful attempts" if successes_only else "attempts"
        self._check_split(ds, split, what)
        t = ds[slice(None)]
        self._num_points = int(t["p_obj"].shape[1])
        _, meta = self.store.read_all(fields=["success"])
        shards = sorted({m["shard"] for m in meta})
        shard_id = np.array([shards.index(meta[i]["shard"]) for i in ds.indices], dtype=np.int64)
        out = {"bps": bps_encode(t["p_obj"][..., :3], self._basis()), "state": t[grasp_key].float(),
               "success": t["success"].float(), "shard": torch.from_numpy(shard_id)}
        if tactile:
            out["tactile"] = torch.cat([tactile_features(part) for part in t["p_vt"].split(256)])
        return Rows(out)

    def _check_basis(self, model) -> None:
        if not torch.equal(model.bps_basis.cpu(), self._basis()):
            raise TrainingError("the model's BPS basis differs from the one the data was encoded with")

    def set_statistics(self, model, train):
        model.set_position_stats(*_position_stats(train.tensors["state"][:, :3]))

    def fingerprint(self):
        return {**super().fingerprint(), "num_samples": self.cfg.num_samples, "val_rows": self.cfg.val_rows}


# ---- diffuser ------------------------------------------------------------------------------------------
class DiffuserTask(_BPSTask):
    """BPSGraspDiffuser: BPS(P_obj) -> the commanded grasps of successful attempts."""

    name = "diffuser"
    main_metric = "val_best_d"
    baseline_key = "baseline_mean_grasp_d"

    def datasets(self):
        tr = self._bps_rows("train", True, "target", False)
        va = self._bps_rows("val", True, "target", False)
        self.data_counts = {"samples": "successful attempts"}
        self._val_all = va  # every validation success: the references a sample is compared with
        n = min(self.cfg.val_rows, len(va))
        pick = np.sort(np.random.default_rng(self.cfg.seed).permutation(len(va))[:n])
        return self._limit(tr), va.subset(pick)

    def build_model(self, train):
        from adadex_drake.models.diffuser import BPSGraspDiffuser
        model = BPSGraspDiffuser(**{"num_points": self._num_points, **self.model_kwargs()})
        self._check_basis(model)
        return model

    def prepare(self, batch, device):
        b = {k: v.to(device) for k, v in batch.items()}
        b["target"] = b["state"]  # the grasp the diffuser models (the commanded grasp, see datasets)
        return b

    def stats_forward(self, model, batch):
        model.condition(batch["bps"])

    def _nearest(self, grasps: np.ndarray, shards: np.ndarray) -> np.ndarray:
        """(V, S, 29) grasps of V validation rows -> (V, S) d to the nearest validation success of each row's
        shard."""
        ref_s = self._val_all.tensors["state"].double().numpy()
        ref_shard = self._val_all.tensors["shard"].numpy()
        out = np.empty(grasps.shape[:2])
        for i, (g, sh) in enumerate(zip(grasps, shards)):
            out[i] = pairwise_distance(g, ref_s[ref_shard == sh]).min(axis=1)
        return out

    @torch.no_grad()
    def validate(self, model, loader, device):
        gen = torch.Generator(device=device).manual_seed(self.cfg.seed)
        samples, shards = [], []
        for batch in loader:
            b = self.prepare(batch, device)
            samples.append(model.sample(b["bps"], self.cfg.num_samples, generator=gen).double().cpu())
            shards.append(batch["shard"])
        d = self._nearest(torch.cat(samples).numpy(), torch.cat(shards).numpy())
        val_loss, _ = self._val_loss(model, loader, device)
        return {"val_loss": val_loss, "val_best_d": float(d.min(axis=1).mean()),
                "val_sample_d": float(d.mean()), "val_sample_d_median": float(np.median(d))}, {}

    def baselines(self, model, train, val):
        t = train.tensors["state"].float()
        mean = torch.cat([t[:, :3].mean(0), mean_quaternion(t[:, 3:7]), t[:, 7:].mean(0)]).double().numpy()
        shards = val.tensors["shard"].numpy()
        d_mean = self._nearest(np.broadcast_to(mean, (len(val), 1, 29)), shards)[:, 0]
        rng = np.random.default_rng(self.cfg.seed)
        rand = t.double().numpy()[rng.integers(0, len(t), (len(val), self.cfg.num_samples))]
        d_rand = self._nearest(rand, shards)
        return {"baseline_mean_grasp_d": float(d_mean.mean()), "baseline_random_best_d": float(d_rand.min(1).mean()),
                "baseline_random_sample_d": float(d_rand.mean()), "val_rows": len(val),
                "val_successes": len(self._val_all)}


# ---- evaluators -----------------------------------------------------------------------------------------
class EvaluatorTask(_BPSTask, ClassifierTask):
    """BPSGraspEvaluator on (BPS, commanded grasp): success logit on every attempt."""

    name = "diffuser_evaluator"
    main_metric = "val_auroc"
    mode = "max"
    baseline_key = "baseline_const_auroc"
    tactile = False
    grasp_key = "target"

    @property
    def image(self) -> bool:
        return False

    @property
    def dense(self) -> bool:
        return False

    def model_key(self):
        return "diffuser_evaluator"

    def model_kwargs(self):
        kw = super().model_kwargs()
        kw.update(tactile=self.tactile, state_input=self.grasp_key)
        return kw

    def datasets(self):
        tr = self._bps_rows("train", False, self.grasp_key, self.tactile)
        va = self._bps_rows("val", False, self.grasp_key, self.tactile)
        self.data_counts = {"samples": "every attempt", "grasp_input": self.grasp_key, "tactile": self.tactile}
        return self._limit(tr), va

    def build_model(self, train):
        from adadex_drake.models.diffuser import BPSGraspEvaluator
        model = BPSGraspEvaluator(**{"num_points": self._num_points, **self.model_kwargs()})
        self._check_basis(model)
        return model

    def set_statistics(self, model, train):
        _BPSTask.set_statistics(self, model, train)
        self.train_rate = float(train.tensors["success"].float().mean())

    def prepare(self, batch, device):
        return {k: v.to(device) for k, v in batch.items()}

    def stats_forward(self, model, batch):
        model(batch["bps"], batch["state"], batch.get("tactile"))

    @torch.no_grad()
    def validate(self, model, loader, device):
        from adadex_drake.models.classifier import classification_metrics
        logits, labels = [], []
        for batch in loader:
            b = self.prepare(batch, device)
            logits.append(model(b["bps"], b["state"], b.get("tactile")).cpu())
            labels.append(b["success"].cpu())
        z, y = torch.cat(logits), torch.cat(labels)
        pw = torch.tensor(model.config["pos_weight"])
        loss = float(torch.nn.functional.binary_cross_entropy_with_logits(z, y, pos_weight=pw))
        m = classification_metrics(torch.sigmoid(z), y)
        out = {"val_loss": loss, **{f"val_{k}": m[k] for k in ("accuracy", "precision", "recall", "f1", "auroc",
                                                                 "ece", "brier")}}
        return out, {"reliability": m["reliability"]}


class VTEvaluatorTask(EvaluatorTask):
    """BPSGraspEvaluator with touch: (BPS, measured pre-lift state, tactile vector of P_vt) -> success."""

    name = "diffuser_evaluator_vt"
    tactile = True
    grasp_key = "state"


DIFFUSER_TASKS = {"diffuser": DiffuserTask, "diffuser_evaluator": EvaluatorTask,
                  "diffuser_evaluator_vt": VTEvaluatorTask}
TASKS.update(DIFFUSER_TASKS)  # `adadex_drake.training.tasks.make_task` finds them from here on
