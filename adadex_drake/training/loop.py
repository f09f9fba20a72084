"""The training loop shared by the four models: epochs, validation, checkpoints, resume, outputs.

`train(cfg)` trains one model into ``cfg.run_dir`` (``runs/NAME/<model>[-<ablation>]/``):

    best.safetensors / best.json   the epoch with the best main validation metric (`save_checkpoint`)
    last.safetensors / last.json   the last finished epoch
    metrics.csv                    one row per finished epoch: train_* (means over the epoch) and val_*
    curves.png                     train / val loss and the main validation metric, with its trivial reference
    train_state.pt                 model, optimizer, RNG states, history, best value, summary (atomic)
    summary.json                   command, seed, data, epochs, wall time, best / final metrics, git revision
    reliability*.png               (classifier) reliability diagrams of the last and the best epoch

After each epoch's training steps the batch-norm statistics are re-estimated with the epoch's final weights
(`recalibrate_batchnorm`, ``--bn-batches``), then the model is validated and saved in eval mode.

Crash safety and resume. Everything is written at the end of an epoch, each file atomically (a temporary in
the same folder, then `os.replace`), checkpoints first and ``train_state.pt`` after them. Ctrl-C or a kill
loses at most the epoch in progress. Running the same command again loads ``train_state.pt`` and continues
with the next epoch: model, optimizer and RNG states are restored and each epoch's shuffle is seeded by
(seed, epoch), so a resumed run reproduces an uninterrupted one (on the same device and thread count).
A run whose ``train_state.pt`` already has the requested epochs is a no-op that prints the summary; a larger
``--epochs`` trains on. Resuming with other settings (model options, batch size, learning rate, seed, data
store or its split sizes, ...) raises `RunMismatchError` rather than mixing two runs.
"""

from __future__ import annotations

import csv
import datetime
import io
import json
import math
import random
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader
from tqdm import tqdm

from adadex_drake.atomic_io import atomic_path, json_safe, write_json_atomic
from adadex_drake.models.checkpoints import save_checkpoint
from adadex_drake.provenance import git_revision, versions
from adadex_drake.training.errors import DataError, RunMismatchError, TrainingError
from adadex_drake.training.metrics import plot_curves
from adadex_drake.training.tasks import Task, TrainConfig, make_task

__all__ = ["STATE_VERSION", "format_summary", "recalibrate_batchnorm", "train"]

STATE_VERSION = 1


# ---- atomic files ------------------------------------------------------------------------------------
def _atomic(path: Path, write, mode: str = "w") -> None:
    """Writes through `write(file)` atomically (adadex_drake.atomic_io)."""
    with atomic_path(path) as tmp, open(tmp, mode) as f:
        write(f)


def _write_json(path: Path, obj) -> None:
    write_json_atomic(path, obj)


def _write_csv(path: Path, history: list[dict]) -> None:
    keys = {k for row in history for k in row}
    first = ["epoch", "epoch_time_s", "lr"]
    cols = [k for k in first if k in keys]
    cols += sorted(k for k in keys if k.startswith("train_"))
    cols += sorted(k for k in keys if k.startswith("val_"))
    cols += sorted(keys - set(cols))
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow({k: row.get(k, "") for k in cols})
    _atomic(path, lambda f: f.write(buf.getvalue()))


def _save_state(path: Path, state: dict) -> None:
    _atomic(path, lambda f: torch.save(state, f), mode="wb")


def _load_state(path: Path) -> dict:
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # a foreign or damaged file: say so instead of guessing
        raise TrainingError(f"{path} is unreadable ({type(e).__name__}: {e}); move it away to start the run "
                            "again from scratch") from e
    if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
        raise TrainingError(f"{path} is not a train state of this code (version {STATE_VERSION})")
    return state


# ---- RNG ---------------------------------------------------------------------------------------------
def _seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


def _rng_state() -> dict:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    out = {"torch": torch.get_rng_state(), "numpy": [name, keys.tolist(), int(pos), int(has_gauss), float(cached)],
           "python": random.getstate()}
    if torch.cuda.is_available():
        out["cuda"] = torch.cuda.get_rng_state_all()
    return out


def _set_rng_state(s: dict) -> None:
    torch.set_rng_state(s["torch"])
    name, keys, pos, has_gauss, cached = s["numpy"]
    np.random.set_state((name, np.asarray(keys, dtype=np.uint32), pos, has_gauss, cached))
    random.setstate(_tuples(s["python"]))
    if "cuda" in s and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(s["cuda"])


def _tuples(x):
    return tuple(_tuples(v) for v in x) if isinstance(x, (list, tuple)) else x


# ---- the loop ----------------------------------------------------------------------------------------
def _better(value: float, best: float | None, mode: str, loss: float, best_loss: float | None) -> bool:
    """Is this epoch better? The main metric decides; a tie (e.g. an IoU still 0) goes to the lower val loss."""
    if best is None:
        return True
    if not math.isfinite(value):
        return False
    if not math.isfinite(best):
        return True
    if value == best:
        return math.isfinite(loss) and (best_loss is None or not math.isfinite(best_loss) or loss < best_loss)
    return value > best if mode == "max" else value < best


def _fingerprint(task: Task) -> dict:
    return {**task.fingerprint(), "model_class": task.model_key(), "model_kwargs": task.model_kwargs()}


def _mismatch(old: dict, new: dict) -> list[str]:
    keys = sorted(set(old) | set(new))
    return [f"{k}: {json.dumps(json_safe(old.get(k)))} -> {json.dumps(json_safe(new.get(k)))}"
            for k in keys if json_safe(old.get(k)) != json_safe(new.get(k))]


def _train_epoch(task: Task, model, opt, loader, device, desc: str) -> dict:
    model.train()
    sums: dict[str, float] = {}
    count = 0
    bar = tqdm(loader, desc=desc, leave=False, dynamic_ncols=True, disable=None, unit="batch")
    for batch in bar:
        b = task.prepare(batch, device)
        loss, logs = task.train_loss(model, b)
        if not torch.isfinite(loss):
            raise TrainingError(f"{desc}: the loss is {float(loss.detach())}; try a lower --lr")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        n = len(next(iter(b.values())))
        count += n
        for k, v in logs.items():
            sums[k] = sums.get(k, 0.0) + float(v) * n
        bar.set_postfix(loss=f"{float(loss.detach()):.4g}")
    bar.close()
    return {f"train_{k}": v / max(count, 1) for k, v in sums.items()}


def recalibrate_batchnorm(task: Task, model, loader, device, max_batches: int) -> int:
    """Re-estimates every batch norm's running mean and variance with the current weights ("precise BN").

    The running statistics are exponential averages over the last ~10 training batches, each computed with
    the weights of its own step; while the weights still move fast (the first epochs at the paper's learning
    rates) they lag behind the weights, and eval-mode outputs drift (on a 2,250-attempt store the classifier's
    eval-mode validation BCE was 1.29 with the stale statistics and 0.56 after re-estimation, train-mode
    0.59). So before validating and saving, the statistics are recomputed as plain averages over up to
    ``max_batches`` training batches (train mode, no gradients). Returns the number of batches used.
    """
    bns = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)
           and m.track_running_stats]
    if not bns or max_batches <= 0:
        return 0
    momenta = [bn.momentum for bn in bns]
    for bn in bns:
        bn.reset_running_stats()
        bn.momentum = None  # cumulative average
    model.train()
    used = 0
    try:
        with torch.no_grad():
            for batch in loader:
                if used >= max_batches:
                    break
                task.stats_forward(model, task.prepare(batch, device))
                used += 1
    finally:
        for bn, m in zip(bns, momenta):
            bn.momentum = m
    return used


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def format_summary(s: dict) -> str:
    """A few lines: where, how long, and the best and final main metric against its reference."""
    m = s["main_metric"]
    base = s.get("baseline_value")
    lines = [f"{s['run_dir']}: {s['model']} ({s['kind']}{', ablation ' + s['ablation'] if s['ablation'] else ''}), "
             f"{s['epochs_done']}/{s['epochs']} epochs, {s['wall_time_s'] / 60:.1f} min of training",
             f"  data {s['data']['path']}: {s['data']['train_samples']} train / {s['data']['val_samples']} val samples",
             f"  best epoch {s['best_epoch']}: {m} = {_fmt(s['best_value'])}"
             + (f" ({s['baseline_key']} = {_fmt(base)})" if base is not None else ""),
             "  final: " + ", ".join(f"{k} = {_fmt(v)}" for k, v in s["final"].items()
                                      if k.startswith("val_") and isinstance(v, (int, float)))]
    return "\n".join(lines)


def _summary(task: Task, cfg: TrainConfig, model, history, best_epoch, best_value, wall, baselines,
             data_info) -> dict:
    run_dir = cfg.run_dir
    best_row = next((r for r in history if r["epoch"] == best_epoch), {})
    return {
        "model": cfg.model, "kind": model.KIND, "ablation": cfg.ablation, "run_dir": str(run_dir),
        "command": cfg.command, "seed": cfg.seed, "data": data_info, "epochs": cfg.epochs,
        "epochs_done": len(history), "batch_size": cfg.batch_size, "lr": cfg.lr, "optimizer": "Adam",
        "wall_time_s": wall, "main_metric": task.main_metric, "mode": task.mode, "best_epoch": best_epoch,
        "best_value": best_value, "baseline_key": task.baseline_key,
        "baseline_value": baselines.get(task.baseline_key) if task.baseline_key else None,
        "best": best_row, "final": history[-1] if history else {}, "baselines": baselines,
        "checkpoints": {"best": str(run_dir / "best.json"), "last": str(run_dir / "last.json")},
        "model_config": model.config, "options": _training_options(cfg),
        "git_revision": git_revision(), "versions": versions(),
        "updated": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
    }


def _training_options(cfg: TrainConfig) -> dict:
    out = {"workers": cfg.workers, "device": cfg.device, "max_train_samples": cfg.max_train_samples,
           "bn_batches": cfg.bn_batches,
           "val_fraction": cfg.val_fraction, "split_seed": cfg.split_seed}
    if cfg.model == "adapter":
        out.update(adapter_target=cfg.adapter_target, lambda_cls=cfg.lambda_cls, classifier=cfg.classifier)
    return out


def _write_outputs(run_dir: Path, task: Task, history: list[dict], summary: dict) -> None:
    _write_csv(run_dir / "metrics.csv", history)
    plot_curves(history, run_dir / "curves.png", main_metric=task.main_metric, baseline=summary["baseline_value"],
                baseline_label=task.baseline_key or "baseline", title=run_dir.name)
    _write_json(run_dir / "summary.json", summary)


def _summary_is_current(run_dir: Path, state: dict) -> bool:
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return s.get("epochs_done") == state["epoch"] and (run_dir / "metrics.csv").is_file() \
        and (run_dir / "curves.png").is_file()


def train(cfg: TrainConfig, *, log=print) -> dict:
    """Trains (or resumes, or confirms finished) one model; returns its summary dict.

    Raises:
      DataError: the store is missing or unreadable, or a split the model needs is empty.
      RunMismatchError: ``cfg.run_dir`` holds a run made with other settings.
      TrainingError: other unusable settings (an ablation that does not change this model, a classifier
        checkpoint the adapter cannot use, a diverging loss).
    """
    task = make_task(cfg)
    run_dir = cfg.run_dir
    run_dir.mkdir(parents=True, exist_ok=True)
    with _RunLock(run_dir):
        for tmp in run_dir.glob(".*.tmp"):  # left by a kill during a write; the real files are intact
            tmp.unlink(missing_ok=True)
        return _train_locked(task, cfg, run_dir, log)


class _RunLock:
    """An exclusive lock on the run folder: two processes never train into the same folder at once."""

    def __init__(self, run_dir: Path):
        self.path = run_dir / ".lock"
        self.f = None

    def __enter__(self):
        import fcntl
        self.f = open(self.path, "a")
        try:
            fcntl.flock(self.f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            self.f.close()
            raise TrainingError(f"another process is training into {self.path.parent}; wait for it or stop it")
        return self

    def __exit__(self, *exc):
        self.f.close()  # releases the lock
        return False


def _initialise_from(model, cfg: TrainConfig, log) -> None:
    """Loads the weights (and input statistics) of the checkpoint `cfg.init` into `model` (fine-tuning)."""
    from adadex_drake.models.checkpoints import load_checkpoint
    from adadex_drake.models.pretrained import KINDS
    source = load_checkpoint(cfg.init, expected_kind=KINDS.get(cfg.model, cfg.model))
    try:
        model.load_state_dict(source.state_dict(), strict=True)
    except RuntimeError as e:
        raise RunMismatchError(f"--init {cfg.init}: its weights do not fit the {cfg.model} model built here "
                               f"(use the --model-config it was trained with): {str(e).splitlines()[0]}") from None
    log(f"initialised {cfg.model} from {cfg.init}")


def _train_locked(task: Task, cfg: TrainConfig, run_dir: Path, log) -> dict:
    device = torch.device(cfg.device)
    state_path = run_dir / "train_state.pt"
    fingerprint = _fingerprint(task)
    state = _load_state(state_path) if state_path.is_file() else None
    if state is not None:
        diff = _mismatch(state["fingerprint"], fingerprint)
        if diff:
            raise RunMismatchError(f"{run_dir} holds a run made with other settings ({'; '.join(diff)}); "
                                   "use another --out, or move that folder away to start again")
        if state["epoch"] >= cfg.epochs:
            summary = state["summary"]
            if not _summary_is_current(run_dir, state):  # killed between train_state and the other outputs
                _write_outputs(run_dir, task, state["history"], summary)
            note = "" if state["epoch"] == cfg.epochs else f" (it has {state['epoch']} epochs, more than {cfg.epochs})"
            log(f"{run_dir}: already trained{note}; nothing to do")
            log(format_summary(summary))
            return summary

    _seed_everything(cfg.seed)
    train_ds, val_ds = task.datasets()
    if len(train_ds) < 2:
        raise DataError(f"{cfg.data}: the train split has {len(train_ds)} {cfg.model} sample(s); need at least 2")
    model = task.build_model(train_ds)
    task.set_statistics(model, train_ds)
    if cfg.init and state is None:
        _initialise_from(model, cfg, log)
    baselines = task.baselines(model, train_ds, val_ds)
    model.to(device)
    task.setup(model, device)
    data_info = task.data_info(train_ds, val_ds)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    history: list[dict] = []
    best_value, best_epoch, best_loss, start, wall = None, None, None, 0, 0.0
    if state is not None:
        old = state["summary"]["data"]
        if (old.get("train_samples"), old.get("val_samples")) != (len(train_ds), len(val_ds)):
            raise RunMismatchError(f"{run_dir} was trained on {old.get('train_samples')} train / "
                                   f"{old.get('val_samples')} val samples, the store now gives {len(train_ds)} / "
                                   f"{len(val_ds)}: use another --out for the new data")
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        history = list(state["history"])
        best_value, best_epoch, best_loss = state["best_value"], state["best_epoch"], state["best_loss"]
        start, wall = state["epoch"], state["wall_time_s"]
        _set_rng_state(state["rng"])
        log(f"{run_dir}: resuming after epoch {start} of {cfg.epochs}")
    else:
        log(f"{run_dir}: training {cfg.model} ({model.KIND}) for {cfg.epochs} epochs on {len(train_ds)} train / "
            f"{len(val_ds)} val samples (batch {cfg.batch_size}, lr {cfg.lr:g}, seed {cfg.seed}, {device})")

    val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, shuffle=False, num_workers=cfg.workers)
    info = {"model": cfg.model, "ablation": cfg.ablation, "seed": cfg.seed, "batch_size": cfg.batch_size,
            "lr": cfg.lr, "data": str(Path(cfg.data).resolve()), "command": cfg.command,
            "main_metric": task.main_metric, **_training_options(cfg)}
    summary = _summary(task, cfg, model, history, best_epoch, best_value, wall, baselines, data_info)
    for epoch in range(start + 1, cfg.epochs + 1):
        t0 = time.time()
        gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch)
        loader = DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=True, generator=gen,
                            drop_last=len(train_ds) > cfg.batch_size, num_workers=cfg.workers)
        desc = f"{run_dir.name} {epoch}/{cfg.epochs}"
        try:
            row = {"epoch": epoch, "lr": cfg.lr,
                   **_train_epoch(task, model, opt, loader, device, desc)}
            # Batch-norm re-estimation and validation draw their own random numbers (shuffle, diffusion
            # timesteps, DDIM noise) from fixed seeds and leave the training RNG untouched.
            with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
                torch.manual_seed(cfg.seed + 7919)
                bn_gen = torch.Generator().manual_seed(cfg.seed * 1_000_003 + epoch + 500_009)
                recalibrate_batchnorm(task, model, DataLoader(
                    train_ds, batch_size=cfg.batch_size, shuffle=True, generator=bn_gen,
                    drop_last=len(train_ds) > cfg.batch_size, num_workers=cfg.workers), device, cfg.bn_batches)
                model.eval()
                val, extras = task.validate(model, val_loader, device)
        except KeyboardInterrupt:
            log(f"\ninterrupted in epoch {epoch}: the {epoch - 1} finished epoch(s) are kept in {run_dir}; run the "
                "same command again to resume")
            raise
        row.update(val)
        row["epoch_time_s"] = time.time() - t0
        row = {k: (v.item() if isinstance(v, (np.generic, torch.Tensor)) else v) for k, v in row.items()}
        history.append(row)
        value = float(row.get(task.main_metric, float("nan")))
        loss = float(row.get("val_loss", float("nan")))
        improved = _better(value, best_value, task.mode, loss, best_loss)
        if improved:
            best_value, best_epoch, best_loss = value, epoch, loss
        wall += time.time() - t0
        metrics = {**row, **baselines}
        if improved:
            save_checkpoint(model, run_dir / "best", config={**info, "epoch": epoch}, metrics=metrics)
        save_checkpoint(model, run_dir / "last", config={**info, "epoch": epoch}, metrics=metrics)
        task.epoch_outputs(run_dir, extras, improved)
        summary = _summary(task, cfg, model, history, best_epoch, best_value, wall, baselines, data_info)
        _save_state(state_path, {
            "version": STATE_VERSION, "epoch": epoch, "model": model.state_dict(), "optimizer": opt.state_dict(),
            "rng": _rng_state(), "best_value": best_value, "best_epoch": best_epoch, "best_loss": best_loss,
            "wall_time_s": wall,
            "history": history, "fingerprint": fingerprint, "summary": json_safe(summary)})
        _write_outputs(run_dir, task, history, summary)
        base = baselines.get(task.baseline_key) if task.baseline_key else None
        main = "" if task.main_metric == "val_loss" else f", {task.main_metric} {_fmt(value)}"
        log(f"{desc}: train loss {_fmt(row.get('train_loss'))}, val loss {_fmt(row.get('val_loss'))}{main}"
            + (f" (reference {_fmt(base)})" if base is not None else "")
            + (" *best*" if improved else "") + f" [{row['epoch_time_s']:.0f} s]")
    log(format_summary(summary))
    return summary
