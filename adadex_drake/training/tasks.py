"""What each of the four models trains on, how its statistics are set and how it is validated.

A `Task` holds everything model-specific; `adadex_drake.training.loop.train` runs any of them.

| task       | model (KIND)                       | data (split by object, `adadex_drake.data.dataset`)       |
|------------|------------------------------------|------------------------------------------------------------|
| cmap       | ContactMapModel (contact_map)      | GraspAttemptDataset(successes_only=True): p_obj -> contact_map |
| grasp_cmap | ContactMapModel(condition_on_grasp) | GraspAttemptDataset (every attempt): (p_obj, target) -> contact_map |
| pose       | GraspPoseGenerator (pose_generator)| the same: (p_obj, one-hot contact_map) -> the commanded grasp |
| classifier | GraspClassifier / ImageGraspClassifier | GraspAttemptDataset (every attempt): (p_vt, hand_cloud, state) -> success |
| adapter    | GraspAdapter (adapter)             | AdaptationPairDataset(metric): (p_vt_f, state_f) -> correction |

Targets:
- pose: the dataset's ``target`` (the commanded grasp s_g) rather than the measured pre-lift ``state``:
  executing the commanded grasp is what reproduced the success (the measured state is where the hand ended
  up against the object, a consequence of the command), and the pose generator's output is commanded.
- adapter (``adapter_target``): ``"target"`` (default) learns the pair's ``target_correction``, between the
  two attempts' commanded grasps: applied to the failure's commanded grasp it gives the success's commanded
  grasp (in the failure's frame C). ``"state"`` learns ``correction``, between the measured states. Either
  way the condition is (P_vt^f, s^f), the measured failure, and the classifier term of the loss scores
  f_theta(P_vt^f, s^f (+) Δs) at the measured state (in ``target`` mode an approximation: the measured state
  after re-executing the corrected command is near s^f (+) Δs).

Statistics are set from the TRAIN split before training: the contact map's class weights
(`set_class_weights_from_counts`), the palm position stats of every state input or output
(`set_position_stats`) and the adapter's correction stats (`set_correction_stats`).

Validation metrics and the trivial reference each must beat (``baseline_*`` keys, same validation data):
- cmap: the weighted cross-entropy (the best epoch's criterion) vs the best constant class distribution;
  mean IoU over the contact classes and binary contact IoU of the arg-max labels vs "all no contact"
  (IoU 0) and "the training set's most frequent pad everywhere"; AUROC of P(contact) per point (vs 0.5).
- grasp_cmap: the same, and the geometric reference it has to beat: every point within the tactile mapping
  radius (1.2 cm) of a pad at the commanded grasp labelled with the nearest such pad (``baseline_geometry_*``).
- pose: position error (m), rotation geodesic angle (rad), joint MSE (rad^2) and ``pose_cost`` (the
  training loss's reconstruction terms: normalised position MSE + rotation-matrix MSE + range-normalised
  joint MSE); reference: the training-mean pose (mean p, chordal-mean q, mean j) for every object.
- classifier: BCE, accuracy, precision, recall, F1, AUROC, ECE, Brier (`classification_metrics`) and a
  reliability diagram; reference: the constant training success rate.
- adapter: the pair distance d between the seeded DDIM sample (at the model's deployed
  ``inference_temperature``) applied to the failure and the success, and its terms, vs applying no
  correction (and the training-mean correction); the same d at temperatures 0, 0.5 and 1
  (``val_d_t0`` ...); d of the mean of 8 unit-temperature samples
  (``val_d_mean8``, an estimate of the conditional mean); and the frozen classifier's mean P(success) before / after the
  sampled correction (and at the true correction).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from adadex_drake.config.tactile import TactileConfig
from adadex_drake.data.dataset import AdaptationPairDataset, GraspAttemptDataset, validation_objects
from adadex_drake.data.pairs import METRICS, read_pairs
from adadex_drake.data.schema import SchemaError
from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models.common import GraspModel
from adadex_drake.training.ablations import (
    EXTRA_MODELS,
    MODELS,
    applies_to,
    classifier_folder_for_adapter,
    get_ablation,
    run_folder,
)
from adadex_drake.training.errors import DataError, TrainingError
from adadex_drake.training.metrics import confusion_matrix, iou_metrics, mean_quaternion, plot_reliability, state_errors

__all__ = ["DEFAULTS", "MODEL_PRESETS", "Rows", "Task", "TrainConfig", "dense_tactile_cloud", "make_task",
           "resolve_model_config"]


# ---- configuration -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Defaults:
    batch_size: int
    lr: float
    epochs: int


DEFAULTS = {
    # Batch size and learning rate: the paper's supplementary (Adam). Epochs: what a 2-core CPU trains in a
    # few hours each on a ~5,000-attempt store (~2,000 successes, ~2,500 pairs at ~40% success). Measured
    # with the default networks, one thread, on a busy 2-core machine: cmap ~0.09 s per training sample and
    # epoch (~1.5 h for 30 epochs of 2,000 successes), pose ~0.05 s, classifier ~0.1 s (~2.5 h for 20
    # epochs of 4,000 attempts), adapter with the classifier term ~0.14 s (~4 h for 40 epochs of 2,400
    # pairs). The adapter is the one that wants far more (the paper: three GPU days): 40 epochs are only
    # ~400 optimizer steps at batch 256.
    "cmap": Defaults(32, 1e-3, 30),
    "grasp_cmap": Defaults(32, 1e-3, 10),
    "pose": Defaults(32, 1e-3, 30),
    "classifier": Defaults(128, 3e-4, 20),
    # The adapter: batch 64 / lr 1e-3, not the paper's 256 / 1e-4: 256 leaves ~5 steps an epoch on the
    # ~1,200 training pairs of a 5,000-attempt store (the paper's data is orders of magnitude larger).
    "adapter": Defaults(64, 1e-3, 40),
}

_SA = [[32, 0.03, 8, [16, 16]], [8, 0.08, 8, [32, 32]]]
_HAND_SA = [[16, 0.05, 8, [16, 16]], [8, 0.1, 8, [32, 32]]]
_GLOBAL = [32, 64]
MODEL_PRESETS: dict[str, dict[str, dict]] = {
    # The adapter is deployed at temperature 0 with one DDIM step: the x0-prediction from x_T = 0 at the
    # last timestep, where x_T carries no information about x0, i.e. the network's MMSE estimate
    # E[Δs | P_vt^f, s^f, s_g^f]. See `adadex_drake.models.adapter` on why unit-temperature draws land
    # farther than no correction; the 10-step path from x_T = 0 feeds the denoiser noise-free x_t that it
    # never saw in training and drifted (validation d 2.72 vs 2.53 for the one-step estimate, epoch 2).
    # Its encoder is smaller than the other models' (64/16 centroids, widths to 128): the ~1,200 parent
    # pairs of a 5,000-attempt store overfit the full encoder within a few epochs, and most of what can be
    # predicted comes from the states (see `adadex_drake.models.adapter`); it also trains ~4x faster.
    "default": {"adapter": dict(inference_temperature=0.0, num_inference_steps=1, condition_on_target=True,
                                sa=[[64, 0.04, 16, [32, 32, 64]], [16, 0.10, 16, [64, 64, 128]]],
                                global_widths=[128, 128], state_widths=[128, 128], cond_dim=128, hidden=128,
                                num_blocks=3)},
    # Small networks for smoke runs and tests (minutes -> seconds); not for real training.
    "tiny": {
        "cmap": dict(sa=_SA, global_widths=_GLOBAL, fp_widths=[[32], [32], [32]], head_widths=[32]),
        "grasp_cmap": dict(sa=_SA, global_widths=_GLOBAL, fp_widths=[[32], [32], [32]], head_widths=[32]),
        "pose": dict(sa=_SA, global_widths=_GLOBAL, head_widths=[64, 64]),
        "classifier": dict(obj_sa=_SA, hand_sa=_HAND_SA, global_widths=_GLOBAL, d_model=32, heads=2,
                           state_widths=[32], head_widths=[64]),
        "image_classifier": dict(image_size=32, channels=[8, 16], state_widths=[32], head_widths=[32]),
        "adapter": dict(sa=_SA, global_widths=_GLOBAL, state_widths=[32], cond_dim=64, hidden=64, num_blocks=2,
                        time_dim=16),
    },
}
_CONFIG_KEYS = ("cmap", "grasp_cmap", "pose", "classifier", "image_classifier", "adapter")


def resolve_model_config(value: str | dict | None, presets: dict[str, dict[str, dict]] = MODEL_PRESETS,
                         keys: tuple[str, ...] = _CONFIG_KEYS) -> dict[str, dict]:
    """``--model-config``: a preset name (default, tiny), a JSON object or a JSON file, mapping a model
    (cmap, pose, classifier, image_classifier, adapter; or the given ``keys``) to constructor keyword
    arguments. ``presets`` / ``keys``: another model family's (the DexDiffuser tasks pass theirs)."""
    if value is None or value == "":
        value = "default"
    if isinstance(value, dict):
        cfg = value
    elif value in presets:
        cfg = presets[value]
    else:
        text = value
        if not value.lstrip().startswith("{"):
            path = Path(value)
            if not path.is_file():
                raise TrainingError(f"--model-config {value!r} is not a preset ({', '.join(presets)}), "
                                    "a JSON object or a JSON file")
            text = path.read_text()
        try:
            cfg = json.loads(text)
        except json.JSONDecodeError as e:
            raise TrainingError(f"--model-config is not valid JSON: {e}") from e
    if not isinstance(cfg, dict) or any(k not in keys or not isinstance(v, dict) for k, v in cfg.items()):
        raise TrainingError(f"--model-config must map model names ({', '.join(keys)}) to keyword "
                            f"dicts, got {cfg!r}")
    return {k: dict(v) for k, v in cfg.items()}


@dataclass
class TrainConfig:
    """One model's training run (the CLI's options; None means the model's default from `DEFAULTS`)."""

    model: str
    data: str
    out: str
    epochs: int | None = None
    seed: int = 0
    batch_size: int | None = None
    lr: float | None = None
    workers: int = 0
    ablation: str | None = None
    max_train_samples: int | None = None
    device: str = "cpu"
    model_config: dict = field(default_factory=dict)
    adapter_target: str = "target"
    source: str = "both"  # which records the datasets read: both, rl or synthesis (`data.dataset`)
    lambda_cls: float = 0.1
    classifier: str | None = None
    val_fraction: float = 0.2
    split_seed: int = 0
    bn_batches: int = 10
    # Fine-tuning: start from this checkpoint's weights (folder, prefix or file) instead of a random
    # initialisation; the model config must match it. E.g. the shipped classifier on new (on-policy) data.
    init: str | None = None
    command: str = ""

    def __post_init__(self):
        if self.model not in MODELS + EXTRA_MODELS:
            raise TrainingError(f"unknown model {self.model!r}; choose from {', '.join(MODELS + EXTRA_MODELS)}")
        d = DEFAULTS[self.model]
        self.epochs = d.epochs if self.epochs is None else int(self.epochs)
        self.batch_size = d.batch_size if self.batch_size is None else int(self.batch_size)
        self.lr = d.lr if self.lr is None else float(self.lr)
        if self.epochs < 1 or self.batch_size < 1 or not self.lr > 0:
            raise TrainingError("--epochs and --batch-size must be >= 1 and --lr > 0")
        if self.adapter_target not in ("target", "state"):
            raise TrainingError(f"--adapter-target must be target or state, got {self.adapter_target!r}")
        if self.lambda_cls < 0:
            raise TrainingError("--lambda-cls must be >= 0")
        if self.max_train_samples is not None and self.max_train_samples < 2:
            raise TrainingError("--max-train-samples must be >= 2")
        get_ablation(self.ablation)  # validates the name
        self.model_config = resolve_model_config(self.model_config)

    @property
    def run_dir(self) -> Path:
        return Path(self.out) / run_folder(self.model, self.ablation)


# ---- data --------------------------------------------------------------------------------------------
class Rows(Dataset):
    """Equally long tensors as a dataset of dicts (the library datasets' items, possibly subsampled)."""

    def __init__(self, tensors: dict[str, torch.Tensor]):
        lengths = {len(v) for v in tensors.values()}
        if len(lengths) > 1:
            raise ValueError(f"Rows: fields of different lengths {lengths}")
        self.tensors = tensors
        self.n = lengths.pop() if lengths else 0

    @classmethod
    def of(cls, dataset, keys) -> "Rows":
        everything = dataset[slice(None)] if len(dataset) else {}
        if not len(dataset):
            return cls({k: torch.zeros(0) for k in keys})
        return cls({k: everything[k] for k in keys})

    def __len__(self):
        return self.n

    def __getitem__(self, i):
        return {k: v[i] for k, v in self.tensors.items()}

    def subset(self, idx) -> "Rows":
        idx = torch.as_tensor(np.asarray(idx, dtype=np.int64))
        return Rows({k: v[idx] for k, v in self.tensors.items()})


def open_store(path) -> AttemptStore:
    p = Path(path)
    if not p.exists():
        raise DataError(f"attempt store {p} does not exist; collect one with "
                        f"`python -m adadex_drake.collect --out {p} ...`")
    try:
        return AttemptStore(p)
    except (FileNotFoundError, SchemaError) as e:
        raise DataError(str(e)) from e


def dense_tactile_cloud(p_vt: torch.Tensor, force: torch.Tensor) -> torch.Tensor:
    """P_vt (B, N, 13) + pad forces (B, 6) -> the dense layout (B, N, 8) ``x y z r g b k f`` with
    f = force[k - 1] for k > 0, else 0 (`adadex_drake.models.common.P_VT_DENSE_COLUMNS`)."""
    k = p_vt[..., 6].round().long().clamp(0, 6)
    f = torch.gather(force.to(p_vt), 1, (k - 1).clamp_min(0)) * (k > 0).to(p_vt)
    return torch.cat([p_vt[..., :7], f[..., None]], dim=-1)


def _position_stats(p: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    p = p.double()
    std = p.std(0) if len(p) > 1 else torch.full((3,), 0.1, dtype=p.dtype)
    return p.mean(0).float(), std.float()


def _to(batch: dict, device) -> dict:
    return {k: v.to(device) for k, v in batch.items()}


def _mean(values: list[float], weights: list[int]) -> float:
    w = np.asarray(weights, dtype=float)
    v = np.asarray(values, dtype=float)
    return float((v * w).sum() / w.sum()) if w.sum() else float("nan")


# ---- tasks -------------------------------------------------------------------------------------------
class Task:
    """Model-specific pieces of a training run (see the module docstring)."""

    name = ""
    main_metric = "val_loss"
    mode = "min"  # "min" or "max": which direction of main_metric is better
    baseline_key: str | None = None  # the trivial reference of main_metric, drawn on the curves

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg
        if cfg.ablation and not applies_to(cfg.ablation, self.name):
            changed = ", ".join(get_ablation(cfg.ablation).models)
            raise TrainingError(f"ablation {cfg.ablation!r} does not change the {self.name} model (it changes: "
                                f"{changed}); its {self.name} is the base run's")
        self.ablation = get_ablation(cfg.ablation)
        self.store = open_store(cfg.data)
        self.data_counts: dict = {}

    # -- configuration --
    def model_key(self) -> str:
        return self.name

    def model_kwargs(self) -> dict:
        kw = dict(self.cfg.model_config.get(self.model_key(), {}))
        if self.ablation is not None:
            kw.update(self.ablation.options.get(self.name, {}))
        kw.setdefault("hand_id", HAND_ID)
        return kw

    def fingerprint(self) -> dict:
        """Settings a resumed run must share with the run it continues (besides the model config)."""
        c = self.cfg
        return {"model": c.model, "ablation": c.ablation, "seed": c.seed, "batch_size": c.batch_size,
                "lr": c.lr, "max_train_samples": c.max_train_samples, "val_fraction": c.val_fraction,
                "split_seed": c.split_seed, "bn_batches": c.bn_batches, "data": str(Path(c.data).resolve()),
                **({"init": str(Path(c.init).resolve())} if c.init else {}),
                # only when filtered, so runs made before --source existed (all records) still resume
                **({"source": c.source} if c.source != "both" else {})}

    # -- data --
    def _attempts(self, split: str, successes_only: bool) -> GraspAttemptDataset:
        try:
            return GraspAttemptDataset(self.store, split, val_fraction=self.cfg.val_fraction,
                                       seed=self.cfg.split_seed, successes_only=successes_only)
        except ValueError as e:
            raise DataError(str(e)) from e

    def _check_split(self, ds, split: str, what: str) -> None:
        if len(ds) == 0:
            extra = ""
            if split == "val":
                extra = (" (the split is by object: a store needs at least 2 objects, validation gets "
                         f"{self.cfg.val_fraction:.0%} of them)")
            raise DataError(f"{self.store.path}: the {split} split has no {what}{extra}; "
                            f"the {self.name} model cannot be trained")

    def _limit(self, train: Rows) -> Rows:
        k = self.cfg.max_train_samples
        if k is None or k >= len(train):
            return train
        idx = np.sort(np.random.default_rng(self.cfg.seed).permutation(len(train))[:k])
        return train.subset(idx)

    def datasets(self) -> tuple[Rows, Rows]:
        raise NotImplementedError

    # -- model --
    def build_model(self, train: Rows) -> GraspModel:
        raise NotImplementedError

    def set_statistics(self, model: GraspModel, train: Rows) -> None:
        pass

    def setup(self, model: GraspModel, device) -> None:
        """Anything the loss needs besides the model (the adapter's frozen classifier)."""

    # -- steps --
    def prepare(self, batch: dict, device) -> dict:
        return _to(batch, device)

    def train_loss(self, model, batch):
        return model.loss(batch)

    def stats_forward(self, model, batch) -> None:
        """A forward pass through every batch-norm layer (to re-estimate their statistics)."""
        raise NotImplementedError

    @torch.no_grad()
    def _val_loss(self, model, loader, device) -> tuple[float, dict]:
        losses, weights, logs_acc = [], [], {}
        for batch in loader:
            b = self.prepare(batch, device)
            loss, logs = model.loss(b)
            n = len(next(iter(b.values())))
            losses.append(float(loss))
            weights.append(n)
            for k, v in logs.items():
                logs_acc.setdefault(k, []).append(v)
        return _mean(losses, weights), {k: _mean(v, weights) for k, v in logs_acc.items()}

    def validate(self, model, loader, device) -> tuple[dict, dict]:
        """-> (scalar metrics with ``val_`` keys, extras for `epoch_outputs`)."""
        raise NotImplementedError

    def baselines(self, model, train: Rows, val: Rows) -> dict:
        return {}

    def epoch_outputs(self, run_dir: Path, extras: dict, improved: bool) -> None:
        pass

    def data_info(self, train: Rows, val: Rows) -> dict:
        """The store's path and attempt counts (whole store and per split) and this model's sample counts."""
        rows, meta = self.store.read_all(fields=["success"])
        objects = [m["object"] for m in meta]
        val_objects = validation_objects(objects, self.cfg.val_fraction, self.cfg.split_seed)
        in_val = np.array([o in val_objects for o in objects], dtype=bool)
        ok = rows["success"].astype(bool)
        return {"path": str(self.store.path), "attempts": len(objects), "successes": int(ok.sum()),
                "objects": len(set(objects)), "train_attempts": int((~in_val).sum()),
                "train_successes": int(ok[~in_val].sum()), "val_attempts": int(in_val.sum()),
                "val_successes": int(ok[in_val].sum()), "validation_objects": sorted(val_objects),
                **self.data_counts, "train_samples": len(train), "val_samples": len(val)}


class CmapTask(Task):
    """h_psi1: P_obj -> per-point pad class, supervised by the contact maps of successful attempts.

    The best epoch is the one with the lowest validation loss (the class-weighted cross-entropy, a proper
    score of the predicted distribution): the arg-max IoUs stay near 0 for many epochs because the contact
    map of a given object is multimodal (many grasps touch it in different places), and a deterministic
    per-point classifier predicts "no contact" wherever no pad is likely enough. The reference of the loss
    is the best constant distribution under the same weighted loss (p_c ∝ w_c n_c of the training set).
    """

    name = "cmap"
    main_metric = "val_loss"
    baseline_key = "baseline_prior_loss"
    successes_only = True  # which attempts are samples, what they are called, and the keys they carry
    samples = "successful attempts"
    sample_keys = ("p_obj", "contact_map", "success")

    def datasets(self):
        tr, va = self._attempts("train", self.successes_only), self._attempts("val", self.successes_only)
        self.data_counts = {"samples": self.samples}
        self._check_split(tr, "train", f"{self.samples} (their contact maps are the targets)")
        self._check_split(va, "val", self.samples)
        return self._limit(Rows.of(tr, self.sample_keys)), Rows.of(va, self.sample_keys)

    def build_model(self, train):
        from adadex_drake.models.contact_map import ContactMapModel
        return ContactMapModel(num_points=int(train.tensors["p_obj"].shape[1]), **self.model_kwargs())

    def _counts(self, model, contact_map) -> np.ndarray:
        t = model.targets(contact_map).reshape(-1)
        return torch.bincount(t, minlength=model.num_classes).numpy()

    def set_statistics(self, model, train):
        model.set_class_weights_from_counts(self._counts(model, train.tensors["contact_map"]))

    def _forward(self, model, batch):
        return model(batch["p_obj"])

    def stats_forward(self, model, batch):
        self._forward(model, batch)

    @torch.no_grad()
    def validate(self, model, loader, device):
        from adadex_drake.training.metrics import auroc
        C = model.num_classes
        conf = np.zeros((C, C), dtype=np.int64)
        p_contact, is_contact = [], []
        for batch in loader:
            b = self.prepare(batch, device)
            prob = self._forward(model, b).softmax(-1)
            target = model.targets(b["contact_map"])
            conf += confusion_matrix(prob.argmax(-1), target, C)
            p_contact.append((1.0 - prob[..., 0]).reshape(-1).cpu())
            is_contact.append((target > 0).reshape(-1).cpu())
        val_loss, logs = self._val_loss(model, loader, device)
        out = {"val_loss": val_loss, **{f"val_{k}": v for k, v in iou_metrics(conf).items()},
               "val_contact_recall": logs.get("contact_recall", float("nan")),
               "val_contact_auroc": auroc(torch.cat(p_contact), torch.cat(is_contact))}
        return out, {"confusion": conf.tolist()}

    def baselines(self, model, train, val):
        C = model.num_classes
        w = model.stat_class_weights.detach().cpu().double().numpy()
        n_train = self._counts(model, train.tensors["contact_map"]).astype(float)
        n_val = self._counts(model, val.tensors["contact_map"]).astype(float)
        prior = w * n_train
        prior = np.maximum(prior / prior.sum(), 1e-12)
        W = w * n_val
        prior_loss = float(-(W * np.log(prior)).sum() / W.sum())
        target = model.targets(val.tensors["contact_map"]).reshape(-1)
        none = iou_metrics(confusion_matrix(torch.zeros_like(target), target, C))
        majority = int(np.argmax(n_train[1:])) + 1
        maj = iou_metrics(confusion_matrix(torch.full_like(target, majority), target, C))
        return {"baseline_prior_loss": prior_loss, "baseline_none_miou": none["miou"],
                "baseline_none_contact_iou": none["contact_iou"], "baseline_none_accuracy": none["accuracy"],
                "baseline_majority_pad": majority, "baseline_majority_miou": maj["miou"],
                "baseline_majority_contact_iou": maj["contact_iou"], "baseline_contact_auroc": 0.5,
                "val_contact_fraction": float((target > 0).float().mean())}


class GraspCmapTask(CmapTask):
    """The contact map a given grasp leaves: (P_obj, the commanded grasp) -> per-point pad class.

    Trained on every attempt (a failed grasp's touch is a map too; the loss has no success mask), validated
    like the cmap task and against the geometric reference of `geometry_labels`: what the model adds to
    the pads' own positions at the grasp.
    """

    name = "grasp_cmap"
    successes_only = False
    samples = "attempts"
    sample_keys = ("p_obj", "contact_map", "target")

    def model_kwargs(self) -> dict:
        return {**super().model_kwargs(), "condition_on_grasp": True}

    def _forward(self, model, batch):
        return model(batch["p_obj"], batch["target"])

    #: the contact thresholds tried on the validation objects after every epoch (`validate`)
    thresholds = tuple(np.round(np.arange(0.05, 0.55, 0.05), 2))

    @torch.no_grad()
    def validate(self, model, loader, device):
        """The cmap task's metrics, then the contact threshold of the best contact IoU on these validation
        objects, stored in the model (`stat_contact_threshold`, saved with the checkpoint), with the IoUs
        of the labels at it (``val_threshold_*``)."""
        out, extras = super().validate(model, loader, device)
        C = model.num_classes
        confs = {t: np.zeros((C, C), dtype=np.int64) for t in self.thresholds}
        for batch in loader:
            b = self.prepare(batch, device)
            prob = self._forward(model, b).softmax(-1)
            target = model.targets(b["contact_map"])
            for t in self.thresholds:
                confs[t] += confusion_matrix(model.labels_at(prob, t), target, C)
        scores = {t: iou_metrics(c) for t, c in confs.items()}
        best = max(self.thresholds, key=lambda t: scores[t]["contact_iou"])
        model.stat_contact_threshold.fill_(float(best))
        out.update({"val_threshold": float(best), "val_threshold_contact_iou": scores[best]["contact_iou"],
                    "val_threshold_miou": scores[best]["miou"],
                    "val_threshold_contact_fraction": float(confs[best][:, 1:].sum() / confs[best].sum())})
        return out, extras

    def set_statistics(self, model, train):
        """Every class weighs 1: the plain cross-entropy, whose arg-max is the calibrated map. (The cmap
        task's inverse-frequency weights keep a multimodal per-point model off "no contact everywhere";
        given the grasp the map is unimodal, and those weights would make the arg-max mark 5-15x too many
        points.)"""
        model.set_class_weights_from_counts(self._counts(model, train.tensors["contact_map"]), power=0.0)

    @torch.no_grad()
    def baselines(self, model, train, val):
        out = super().baselines(model, train, val)
        labels = []
        for i in range(0, len(val), 64):
            p_obj, grasp = val.tensors["p_obj"][i:i + 64], val.tensors["target"][i:i + 64]
            labels.append(geometry_labels(model, p_obj[..., :3], grasp))
        target = model.targets(val.tensors["contact_map"])
        geo = iou_metrics(confusion_matrix(model.targets(torch.cat(labels)), target, model.num_classes))
        out.update({"baseline_geometry_miou": geo["miou"], "baseline_geometry_contact_iou": geo["contact_iou"],
                    "baseline_geometry_accuracy": geo["accuracy"]})
        return out


#: the tactile mapping radius the measured maps are drawn with (m; the scenario's ``tactile.mapping_radius``).
GEOMETRY_RADIUS = TactileConfig().mapping_radius


def geometry_labels(model, xyz: torch.Tensor, grasp: torch.Tensor, radius: float = GEOMETRY_RADIUS) -> torch.Tensor:
    """The no-model map of grasps (B, 29) on clouds (B, N, 3), frame O: each point within `radius` (m) of a pad
    labelled with the nearest pad (1..6), else 0 (pads from the grasp-conditioned `model`'s kinematics)."""
    pads, _ = model.kinematics.pad_poses(grasp.to(model.kinematics.dtype))
    d = torch.cdist(xyz.to(pads), pads)  # (B, N, 6)
    dmin, k = d.min(-1)
    return torch.where(dmin < radius, k + 1, torch.zeros_like(k))


class PoseTask(Task):
    """h'_psi2: (P_obj, contact map) -> the commanded grasp of successful attempts."""

    name = "pose"
    main_metric = "val_pose_cost"
    baseline_key = "baseline_mean_pose_cost"

    def datasets(self):
        tr, va = self._attempts("train", True), self._attempts("val", True)
        self.data_counts = {"samples": "successful attempts"}
        self._check_split(tr, "train", "successful attempts (their commanded grasps are the targets)")
        self._check_split(va, "val", "successful attempts")
        keys = ("p_obj", "contact_map", "target", "success")
        return self._limit(Rows.of(tr, keys)), Rows.of(va, keys)

    def build_model(self, train):
        from adadex_drake.models.pose_generator import GraspPoseGenerator
        return GraspPoseGenerator(num_points=int(train.tensors["p_obj"].shape[1]), **self.model_kwargs())

    def set_statistics(self, model, train):
        model.set_position_stats(*_position_stats(train.tensors["target"][:, :3]))

    def prepare(self, batch, device):
        b = _to(batch, device)
        b["state"] = b["target"]  # the commanded grasp is the pose target (module docstring)
        return b

    def stats_forward(self, model, batch):
        model(batch["p_obj"], batch["contact_map"])

    @staticmethod
    def pose_cost(model, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Per-sample reconstruction terms of the generator's loss (no KL), (B,)."""
        from adadex_drake.models.state_torch import quat_to_matrix
        sn, c = model.state_norm, model.config
        pred, target = pred.to(sn.stat_pos_std), target.to(sn.stat_pos_std)  # on the model's device
        pos = (((pred[:, :3] - target[:, :3]) / sn.stat_pos_std) ** 2).mean(-1)
        rot = ((quat_to_matrix(pred[:, 3:7]) - quat_to_matrix(target[:, 3:7])) ** 2).flatten(1).mean(-1)
        jnt = (((pred[:, 7:] - target[:, 7:]) / (sn.upper - sn.lower)) ** 2).mean(-1)
        return (c["w_pos"] * pos + c["w_rot"] * rot + c["w_joint"] * jnt).cpu()

    @staticmethod
    def _summarise(err: dict, cost: torch.Tensor, prefix: str) -> dict:
        return {f"{prefix}pose_cost": float(cost.mean()), f"{prefix}pos_err": float(err["pos"].mean()),
                f"{prefix}pos_mse": float((err["pos"] ** 2).mean()), f"{prefix}rot_err": float(err["rot"].mean()),
                f"{prefix}joint_mse": float(err["joint_mse"].mean()),
                f"{prefix}joint_rmse": float(err["joint_mse"].mean().sqrt())}

    @torch.no_grad()
    def validate(self, model, loader, device):
        preds, targets = [], []
        for batch in loader:
            b = self.prepare(batch, device)
            preds.append(model(b["p_obj"], b["contact_map"]).cpu())
            targets.append(b["target"].cpu())
        pred, target = torch.cat(preds), torch.cat(targets)
        err = state_errors(pred, target)
        val_loss, _ = self._val_loss(model, loader, device)
        return {"val_loss": val_loss, **self._summarise(err, self.pose_cost(model, pred, target), "val_")}, {}

    def baselines(self, model, train, val):
        t = train.tensors["target"].float()
        mean = torch.cat([t[:, :3].mean(0), mean_quaternion(t[:, 3:7]), t[:, 7:].mean(0)])
        target = val.tensors["target"].float()
        pred = mean.expand_as(target)
        return self._summarise(state_errors(pred, target), self.pose_cost(model, pred, target), "baseline_mean_")


class ClassifierTask(Task):
    """f_theta: (P_vt, hand cloud, s) -> P(success), on every attempt."""

    name = "classifier"
    baseline_key = "baseline_const_loss"

    @property
    def image(self) -> bool:
        return bool(self.ablation and self.ablation.image_classifier)

    @property
    def dense(self) -> bool:
        return bool(self.model_kwargs().get("dense_tactile", False))

    def model_key(self):
        return "image_classifier" if self.image else "classifier"

    def datasets(self):
        tr, va = self._attempts("train", False), self._attempts("val", False)
        self.data_counts = {"samples": "every attempt"}
        self._check_split(tr, "train", "attempts")
        self._check_split(va, "val", "attempts")
        keys = ["p_vt", "hand_cloud", "state", "success"] + (["force"] if self.dense else [])
        return self._limit(Rows.of(tr, keys)), Rows.of(va, keys)

    def build_model(self, train):
        kw = self.model_kwargs()
        n = int(train.tensors["p_vt"].shape[1])
        if self.image:
            from adadex_drake.models.image_classifier import ImageGraspClassifier
            return ImageGraspClassifier(num_points=n, **kw)
        from adadex_drake.models.classifier import GraspClassifier
        return GraspClassifier(num_points=n, hand_points=int(train.tensors["hand_cloud"].shape[1]), **kw)

    def set_statistics(self, model, train):
        model.set_position_stats(*_position_stats(train.tensors["state"][:, :3]))
        self.train_rate = float(train.tensors["success"].float().mean())

    def prepare(self, batch, device):
        b = _to(batch, device)
        if "force" in b:
            b["p_vt"] = dense_tactile_cloud(b["p_vt"], b.pop("force"))
        return b

    def stats_forward(self, model, batch):
        model(batch["p_vt"], batch["hand_cloud"], batch["state"])

    @torch.no_grad()
    def validate(self, model, loader, device):
        from adadex_drake.models.classifier import classification_metrics
        logits, labels = [], []
        for batch in loader:
            b = self.prepare(batch, device)
            logits.append(model(b["p_vt"], b["hand_cloud"], b["state"]).cpu())
            labels.append(b["success"].cpu())
        z, y = torch.cat(logits), torch.cat(labels)
        pw = torch.tensor(model.config["pos_weight"])
        loss = float(nn.functional.binary_cross_entropy_with_logits(z, y, pos_weight=pw))
        m = classification_metrics(torch.sigmoid(z), y)
        out = {"val_loss": loss, **{f"val_{k}": m[k] for k in ("accuracy", "precision", "recall", "f1", "auroc",
                                                                 "ece", "brier")}}
        return out, {"reliability": m["reliability"]}

    def baselines(self, model, train, val):
        r = float(train.tensors["success"].float().mean())
        y = val.tensors["success"].float()
        p = torch.full_like(y, min(max(r, 1e-6), 1 - 1e-6))
        pw = torch.tensor(model.config["pos_weight"])
        loss = float(nn.functional.binary_cross_entropy_with_logits(torch.logit(p), y, pos_weight=pw))
        return {"baseline_const_loss": loss, "baseline_const_p": r,
                "baseline_const_accuracy": float(((p > 0.5).float() == y).float().mean()),
                "baseline_const_brier": float(((p - y) ** 2).mean()), "baseline_const_auroc": 0.5,
                "val_success_rate": float(y.mean())}

    def epoch_outputs(self, run_dir, extras, improved):
        rel = extras.get("reliability")
        if not rel:
            return
        plot_reliability(rel, run_dir / "reliability.png", title=f"{run_dir.name}: last epoch (val)")
        if improved:
            plot_reliability(rel, run_dir / "reliability_best.png", title=f"{run_dir.name}: best epoch (val)")


_MEAN_OF = 8  # samples averaged for the adapter's val_d_mean8
_TEMPERATURES = (0.0, 0.5, 1.0)  # initial-noise scales whose sample d is reported (val_d_t0, val_d_t0.5, val_d_t1)


class AdapterTask(Task):
    """g_phi: (P_vt^f, s^f) -> Δs, a diffusion model, trained on the store's adaptation pairs."""

    name = "adapter"
    main_metric = "val_d"
    baseline_key = "baseline_zero_d"

    def __init__(self, cfg):
        super().__init__(cfg)
        self.metric = (self.ablation.pair_metric if self.ablation and self.ablation.pair_metric else "combined")
        self.classifier = None
        self.success_prob = None
        self.classifier_path = None

    @property
    def dense(self) -> bool:
        return bool(self.model_kwargs().get("dense_tactile", False))

    def fingerprint(self):
        return {**super().fingerprint(), "adapter_target": self.cfg.adapter_target, "lambda_cls": self.cfg.lambda_cls,
                "pair_metric": self.metric}

    def _pairs(self, split: str) -> AdaptationPairDataset:
        try:
            return AdaptationPairDataset(self.store, split, metric=self.metric, val_fraction=self.cfg.val_fraction,
                                         seed=self.cfg.split_seed)
        except FileNotFoundError as e:
            raise DataError(str(e)) from e
        except ValueError as e:
            raise DataError(f"{self.store.path}: {e}") from e

    def _fail_forces(self, split: str) -> torch.Tensor:
        """The failures' pad forces (the dense layout needs them; the pair dataset does not carry them)."""
        rows, meta = self.store.read_all(fields=["force"])
        objects = [m["object"] for m in meta]
        val = validation_objects(objects, self.cfg.val_fraction, self.cfg.split_seed)
        in_split = np.array([(o in val) == (split == "val") for o in objects])
        fail = read_pairs(self.store, self.metric)["fail"]
        return torch.from_numpy(rows["force"][fail[in_split[fail]]].astype(np.float32))

    def datasets(self):
        if self.metric not in METRICS:
            raise TrainingError(f"unknown pair metric {self.metric!r}")
        tr, va = self._pairs("train"), self._pairs("val")
        self.data_counts = {"samples": f"adaptation pairs ({self.metric})", "pair_metric": self.metric,
                            "train_pairs": len(tr), "val_pairs": len(va)}
        self._check_split(tr, "train", f"adaptation pairs (metric {self.metric}: failures with a success of "
                                        "the same object)")
        self._check_split(va, "val", f"adaptation pairs (metric {self.metric})")
        keys = ("p_vt_f", "state_f", "state_s", "correction", "target_f", "target_correction")
        rows = []
        for split, ds in (("train", tr), ("val", va)):
            r = Rows.of(ds, keys)
            if self.dense:
                force = self._fail_forces(split)
                if len(force) != len(r):
                    raise DataError(f"{self.store.path}: pairs and attempts disagree ({len(force)} failures vs "
                                    f"{len(r)} pairs); rebuild the pairs with `collect pairs`")
                r.tensors["force_f"] = force
            rows.append(r)
        return self._limit(rows[0]), rows[1]

    def build_model(self, train):
        from adadex_drake.models.adapter import GraspAdapter
        kw = self.model_kwargs()
        kw.setdefault("classifier_weight", self.cfg.lambda_cls)
        return GraspAdapter(num_points=int(train.tensors["p_vt_f"].shape[1]), **kw)

    def _correction_key(self) -> str:
        return "target_correction" if self.cfg.adapter_target == "target" else "correction"

    def set_statistics(self, model, train):
        model.set_position_stats(*_position_stats(train.tensors["state_f"][:, :3]))
        c = train.tensors[self._correction_key()].double()
        model.set_correction_stats(c.mean(0).float(), (c.std(0) if len(c) > 1 else torch.ones(28)).float())

    def setup(self, model, device):
        """Loads the frozen classifier of the classifier term (required when lambda > 0)."""
        from adadex_drake.models.adapter import make_success_prob
        from adadex_drake.models.checkpoints import CheckpointError, load_checkpoint
        explicit = self.cfg.classifier is not None
        path = Path(self.cfg.classifier) if explicit else (
            Path(self.cfg.out) / classifier_folder_for_adapter(self.cfg.ablation) / "best")
        self.classifier_path = str(path)
        json_path = path.with_name(path.name + ".json") if path.suffix != ".json" else path
        if not explicit and not json_path.is_file():
            if self.cfg.lambda_cls > 0:
                abl = self.cfg.ablation if applies_to(self.cfg.ablation, "classifier") and self.cfg.ablation else None
                cmd = f"python -m adadex_drake.train classifier --data {self.cfg.data} --out {self.cfg.out}"
                cmd += f" --ablation {abl}" if abl else ""
                raise DataError(f"the adapter's classifier term (lambda {self.cfg.lambda_cls}) needs a trained "
                                f"classifier, and {json_path} does not exist: train it first (`{cmd}`), pass "
                                "--classifier PATH, or --lambda-cls 0")
            self.classifier_path = None
            return  # lambda = 0 and no classifier: no classifier metrics either
        p_vt_cols = model.feature_layout()["p_vt"]
        try:
            clf = load_checkpoint(path, expected_kind="classifier", hand_id=model.hand_id,
                                  num_points=model.num_points, feature_layout={"p_vt": p_vt_cols},
                                  map_location=device)
        except CheckpointError as e:
            raise TrainingError(f"cannot use this classifier for the adapter: {e}") from e
        from adadex_drake.hand.torch_kinematics import TorchHandKinematics
        from adadex_drake.systems.hand_point_cloud import sample_hand_surface
        kin = TorchHandKinematics(dtype=torch.float32, device=device)
        samples = sample_hand_surface(kin.spec, int(clf.config["hand_points"]), seed=0)

        def hand_cloud(state: torch.Tensor) -> torch.Tensor:
            pts, part = kin.surface_points(state.float(), samples)
            return torch.cat([pts, part.to(pts).expand(pts.shape[0], -1)[..., None]], dim=-1)

        self.classifier = clf
        self.success_prob = make_success_prob(clf, hand_cloud)
        if self.cfg.lambda_cls > 0:
            model.set_success_prob(self.success_prob)

    def prepare(self, batch, device):
        b = _to(batch, device)
        if "force_f" in b:
            b["p_vt_f"] = dense_tactile_cloud(b["p_vt_f"], b.pop("force_f"))
        b["correction"] = b[self._correction_key()]
        return b

    def stats_forward(self, model, batch):
        model.condition(batch["p_vt_f"], batch["state_f"], batch["target_f"])  # the denoiser has layer norms only

    def _base_goal(self, model, b) -> tuple[torch.Tensor, torch.Tensor]:
        """(the state the correction applies to, the success it should reach), both in the failure's C."""
        from adadex_drake.models.state_torch import apply_correction_torch
        if self.cfg.adapter_target == "target":
            return b["target_f"], apply_correction_torch(b["target_f"], b["target_correction"], model.lower,
                                                         model.upper)
        return b["state_f"], b["state_s"]

    @torch.no_grad()
    def validate(self, model, loader, device):
        from adadex_drake.models.state_torch import apply_correction_torch
        gen = torch.Generator(device=device).manual_seed(self.cfg.seed)
        errs_pred, errs_mean, errs_zero, probs = [], [], [], {"before": [], "after": [], "goal": []}
        errs_temp = {t: [] for t in _TEMPERATURES}
        for batch in loader:
            b = self.prepare(batch, device)
            # Encode P_vt once for all the draws below.
            cond_kw = {"generator": gen,
                       "condition": model.condition(b["p_vt_f"], b["state_f"], b["target_f"])}
            delta = model.sample(b["p_vt_f"], b["state_f"], **cond_kw)  # the deployed temperature
            base, goal = self._base_goal(model, b)
            for t in _TEMPERATURES:
                d_t = model.sample(b["p_vt_f"], b["state_f"], temperature=t, **cond_kw)
                errs_temp[t].append(state_errors(apply_correction_torch(base, d_t, model.lower, model.upper), goal))
            # The mean of several samples estimates the conditional mean E[Δs | P_vt^f, s^f]: it shows
            # whether the model learned the direction of the correction even where single draws, which
            # carry the spread of the learned distribution, land farther than no correction at all.
            mean = model.sample(b["p_vt_f"], b["state_f"], num_samples=_MEAN_OF, temperature=1.0, **cond_kw).mean(1)
            errs_pred.append(state_errors(apply_correction_torch(base, delta, model.lower, model.upper), goal))
            errs_mean.append(state_errors(apply_correction_torch(base, mean, model.lower, model.upper), goal))
            errs_zero.append(state_errors(base, goal))
            if self.success_prob is not None:
                s_f = b["state_f"]
                probs["before"].append(self.success_prob(b["p_vt_f"], s_f).cpu())
                probs["after"].append(self.success_prob(
                    b["p_vt_f"], apply_correction_torch(s_f, delta, model.lower, model.upper)).cpu())
                probs["goal"].append(self.success_prob(
                    b["p_vt_f"], apply_correction_torch(s_f, b["correction"], model.lower, model.upper)).cpu())
        cat = lambda errs: {k: torch.cat([e[k].cpu() for e in errs]) for k in errs[0]}  # noqa: E731
        ep, em, ez = cat(errs_pred), cat(errs_mean), cat(errs_zero)
        val_loss, logs = self._val_loss(model, loader, device)
        out = {"val_loss": val_loss, "val_denoise_mse": logs.get("denoise_mse", float("nan")),
               "val_d": float(ep["d"].mean()), "val_d_se3": float(ep["d_se3"].mean()),
               "val_pos_err": float(ep["pos"].mean()), "val_rot_err": float(ep["rot"].mean()),
               "val_joint_err": float(ep["joint"].mean()),
               "val_improved_fraction": float((ep["d"] < ez["d"]).double().mean()),
               f"val_d_mean{_MEAN_OF}": float(em["d"].mean()),
               **{f"val_d_t{t:g}": float(cat(errs_temp[t])["d"].mean()) for t in _TEMPERATURES}}
        if "classifier_term" in logs:
            out["val_classifier_term"] = logs["classifier_term"]
        if probs["before"]:
            for k, v in probs.items():
                out[f"val_p_success_{k}"] = float(torch.cat(v).mean())
        return out, {}

    def baselines(self, model, train, val):
        dev = model.lower.device
        b = {k: v.to(dev) for k, v in val.tensors.items() if k != "force_f"}
        b["correction"] = b[self._correction_key()]
        base, goal = self._base_goal(model, b)
        ez = state_errors(base, goal)
        from adadex_drake.models.state_torch import apply_correction_torch
        mean = train.tensors[self._correction_key()].to(dev).mean(0).expand_as(b["correction"])
        em = state_errors(apply_correction_torch(base, mean, model.lower, model.upper), goal)
        return {"baseline_zero_d": float(ez["d"].mean()), "baseline_mean_correction_d": float(em["d"].mean()),
                "baseline_zero_d_se3": float(ez["d_se3"].mean()),
                "baseline_zero_pos_err": float(ez["pos"].mean()), "baseline_zero_rot_err": float(ez["rot"].mean()),
                "baseline_zero_joint_err": float(ez["joint"].mean())}

    def data_info(self, train, val):
        info = super().data_info(train, val)
        info["adapter_target"] = self.cfg.adapter_target
        info["classifier"] = self.classifier_path
        if self.classifier is not None:
            info["classifier_weights_sha256"] = self.classifier.checkpoint_meta.get("weights_sha256")
        return info


TASKS = {"cmap": CmapTask, "grasp_cmap": GraspCmapTask, "pose": PoseTask, "classifier": ClassifierTask, "adapter": AdapterTask}


def make_task(cfg: TrainConfig) -> Task:
    return TASKS[cfg.model](cfg)

