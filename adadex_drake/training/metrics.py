"""Validation metrics and plots of the training runs (each with the trivial reference it must beat).

- contact map: dataset-level IoU from a confusion matrix: per pad class, their mean over the contact classes
  (1..6, or the single "contact" class of the 2-class ablation) and the binary contact / no-contact IoU;
- pose: per-sample errors between two states: position (m), rotation (geodesic angle, rad), joints (rad);
- adapter: the paper's pair distance d(s, s') = 10 sqrt(|p - p'|^2 + theta^2) + |j - j'| and its terms;
- plots: loss / main-metric curves per epoch and the classifier's reliability diagram (Agg canvas, no pyplot
  state), written atomically.

States are s = [p (3, m), q (4, w x y z), j (22, rad)], batched (B, 29) tensors.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from adadex_drake.atomic_io import save_figure_atomic

__all__ = ["auroc", "confusion_matrix", "iou_metrics", "mean_quaternion", "plot_curves", "plot_reliability",
           "quat_angle", "state_errors"]


# ---- contact map -------------------------------------------------------------------------------------
def confusion_matrix(pred: torch.Tensor, target: torch.Tensor, num_classes: int) -> np.ndarray:
    """(C, C) int64 counts, rows = target class, columns = predicted class."""
    t = target.reshape(-1).long().cpu()
    p = pred.reshape(-1).long().cpu()
    idx = t * num_classes + p
    return torch.bincount(idx, minlength=num_classes * num_classes).reshape(num_classes, num_classes).numpy()


def iou_metrics(conf: np.ndarray) -> dict[str, float]:
    """IoU metrics of a confusion matrix (class 0 = no contact).

    Returns ``miou`` (mean IoU over the contact classes 1..C-1 whose union is non-empty; NaN if none),
    ``contact_iou`` (contact vs no contact), ``accuracy`` (per point) and ``iou_<c>`` per contact class
    (NaN where the class is neither predicted nor present).
    """
    conf = np.asarray(conf, dtype=np.float64)
    C = conf.shape[0]
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    out = {f"iou_{c}": float(iou[c]) for c in range(1, C)}
    contact = iou[1:][union[1:] > 0]
    out["miou"] = float(contact.mean()) if contact.size else float("nan")
    t_c, p_c = conf[1:].sum(), conf[:, 1:].sum()
    both = conf[1:, 1:].sum()
    u = t_c + p_c - both
    out["contact_iou"] = float(both / u) if u > 0 else float("nan")
    out["accuracy"] = float(tp.sum() / max(conf.sum(), 1))
    return out


def auroc(scores, labels) -> float:
    """Area under the ROC curve (Mann-Whitney, tie-averaged ranks); NaN with one class only."""
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64).reshape(-1)
    y = np.asarray(labels).reshape(-1) > 0.5
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if not n_pos or not n_neg:
        return float("nan")
    r = rankdata(s)
    return float((r[y].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


# ---- states ------------------------------------------------------------------------------------------
def quat_angle(qa: torch.Tensor, qb: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (rad, [0, pi]) between orientations (..., 4) w x y z (any norm)."""
    qa = qa / qa.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    qb = qb / qb.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    d = (qa * qb).sum(-1).abs().clamp(max=1.0)
    return 2.0 * torch.acos(d)


def state_errors(a: torch.Tensor, b: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-sample errors between states a, b (B, 29): ``pos`` |dp| (m), ``rot`` theta (rad), ``joint`` |dj|
    (rad, L2 over the 22 joints), ``joint_mse`` mean dj^2 (rad^2), ``d`` the combined pair distance,
    ``d_se3`` 10 sqrt(|dp|^2 + theta^2). Shapes (B,)."""
    a, b = a.double(), b.double()
    dp = (a[:, :3] - b[:, :3]).norm(dim=-1)
    th = quat_angle(a[:, 3:7], b[:, 3:7])
    dj = a[:, 7:] - b[:, 7:]
    se3 = 10.0 * torch.sqrt(dp**2 + th**2)
    joint = dj.norm(dim=-1)
    return {"pos": dp, "rot": th, "joint": joint, "joint_mse": (dj**2).mean(-1), "d_se3": se3, "d": se3 + joint}


def mean_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Chordal L2 mean of unit quaternions (K, 4): the principal eigenvector of sum q q^T (sign-free)."""
    q = q.double()
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    _, vecs = torch.linalg.eigh(q.T @ q)
    m = vecs[:, -1]
    return (m if m[0] >= 0 else -m).to(torch.float32)


# ---- plots -------------------------------------------------------------------------------------------
def _save_figure(fig, path: Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    FigureCanvasAgg(fig)
    save_figure_atomic(fig, path)


def _finite(v) -> float:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return float("nan")
    return v if math.isfinite(v) else float("nan")


def plot_curves(history: list[dict], path: Path, *, main_metric: str, baseline: float | None = None,
                baseline_label: str = "baseline", title: str = "") -> None:
    """Two panels per epoch: train / val loss, and the main validation metric (with its trivial reference)."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4))
    ax1, ax2 = fig.subplots(1, 2)
    ep = [r["epoch"] for r in history]
    ax1.plot(ep, [_finite(r.get("train_loss")) for r in history], "o-", label="train")
    ax1.plot(ep, [_finite(r.get("val_loss")) for r in history], "s-", label="val")
    ax1.set_xlabel("epoch")
    ax1.set_ylabel("loss")
    ax1.legend()
    ax1.grid(alpha=0.3)
    ax2.plot(ep, [_finite(r.get(main_metric)) for r in history], "s-", color="C1", label=main_metric)
    if baseline is not None and math.isfinite(_finite(baseline)):
        ax2.axhline(float(baseline), color="gray", ls="--", label=baseline_label)
    ax2.set_xlabel("epoch")
    ax2.set_ylabel(main_metric)
    ax2.legend()
    ax2.grid(alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    _save_figure(fig, path)


def plot_reliability(reliability: list[dict], path: Path, *, title: str = "") -> None:
    """Reliability diagram: observed success frequency vs mean predicted probability per bin, and counts."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=(5, 5))
    ax = fig.subplots()
    mp = np.array([_finite(b["mean_predicted"]) for b in reliability])
    of = np.array([_finite(b["observed_frequency"]) for b in reliability])
    centres = np.array([(b["lo"] + b["hi"]) / 2 for b in reliability])
    width = reliability[0]["hi"] - reliability[0]["lo"] if reliability else 0.1
    counts = np.array([b["count"] for b in reliability], dtype=float)
    ax.plot([0, 1], [0, 1], "--", color="gray", label="perfect calibration")
    ok = np.isfinite(mp) & np.isfinite(of)
    ax.plot(mp[ok], of[ok], "o-", label="model")
    ax2 = ax.twinx()
    ax2.bar(centres, counts, width=width * 0.9, alpha=0.2, color="C0")
    ax2.set_ylabel("count")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("predicted P(success)")
    ax.set_ylabel("observed success frequency")
    ax.legend(loc="upper left")
    if title:
        ax.set_title(title)
    fig.tight_layout()
    _save_figure(fig, path)
