"""Dataset statistics and plots: counts, success rates, and the paper's tactile analysis (Fig. tactile:
average intensity and number of contacted pads, successes vs failures)."""

import json
from pathlib import Path

import numpy as np

from adadex_drake.atomic_io import save_figure_atomic, write_text_atomic
from adadex_drake.data.schema import SOURCE_NAMES
from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.spec import shadow_hand_spec


def compute_stats(store: AttemptStore) -> dict:
    rows, meta = store.read_all(fields=["success", "intensity", "in_contact", "source", "outcome", "wall_time",
                                        "sim_time"])
    shards = store.finished_shards(repair=False)
    n = len(meta)
    y = rows["success"].astype(bool)
    cats = np.array([m["category"] for m in meta])
    objs = np.array([m["object"] for m in meta])
    pads = rows["in_contact"].sum(axis=1)
    mean_int = rows["intensity"].mean(axis=1)

    def group(mask):
        k = int(mask.sum())
        return {"attempts": k, "successes": int((y & mask).sum()),
                "success_rate": float((y & mask).sum() / k) if k else None}

    def tactile(mask):
        if not mask.any():
            return None
        return {"mean_intensity": float(mean_int[mask].mean()), "mean_contacted_pads": float(pads[mask].mean()),
                "per_pad_intensity": rows["intensity"][mask].mean(axis=0).round(4).tolist(),
                "contacted_pads_hist": np.bincount(pads[mask].astype(int), minlength=7).tolist()}

    return {
        "attempts": n, "successes": int(y.sum()), "success_rate": float(y.mean()) if n else None,
        "shards": len(shards), "objects": len(set(objs)),
        "unreachable_candidates": int(sum(a["num_unreachable"] for a in shards.values())),
        "per_category": {c: group(cats == c) for c in sorted(set(cats))},
        "per_object": {o: group(objs == o) for o in sorted(set(objs))},
        "per_source": {SOURCE_NAMES.get(int(s), f"source_{int(s)}"): group(rows["source"] == s)
                       for s in sorted(set(rows["source"]))},
        "outcomes": {int(k): int(v) for k, v in zip(*np.unique(rows["outcome"], return_counts=True))},
        "tactile": {"success": tactile(y), "failure": tactile(~y)},
        "timing": {"mean_attempt_wall_s": float(rows["wall_time"].mean()) if n else None,
                   "mean_attempt_sim_s": float(rows["sim_time"].mean()) if n else None,
                   "shard_wall_s_total": float(sum(a.get("wall_time", 0.0) for a in shards.values()))},
    }


def format_stats(s: dict) -> str:
    lines = [f"{s['attempts']} attempts in {s['shards']} shards over {s['objects']} objects; "
             f"success rate {s['success_rate']:.1%}; {s['unreachable_candidates']} candidates unreachable"]
    lines.append(f"{'category':<12}{'attempts':>9}{'success':>9}")
    for c, g in s["per_category"].items():
        lines.append(f"{c:<12}{g['attempts']:>9}{g['success_rate']:>9.1%}")
    lines.append("by source: " + ", ".join(f"{k} {g['attempts']} ({g['success_rate']:.0%})"
                                           for k, g in s["per_source"].items()))
    for label in ("success", "failure"):
        t = s["tactile"][label]
        if t:
            lines.append(f"{label + 'es' if label == 'success' else label + 's'}: mean intensity "
                         f"{t['mean_intensity']:.3f}, contacted pads {t['mean_contacted_pads']:.2f}")
    return "\n".join(lines)


def write_report(store: AttemptStore, out_dir=None) -> tuple[dict, list[Path]]:
    """Writes stats.json and PNG plots to `out_dir` (default STORE/stats); returns (stats, files)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = compute_stats(store)
    out = Path(out_dir or store.path / "stats")
    out.mkdir(parents=True, exist_ok=True)
    files = [out / "stats.json"]
    write_text_atomic(files[0], json.dumps(s, indent=2))

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    cats = list(s["per_category"])
    axes[0].bar(cats, [s["per_category"][c]["success_rate"] for c in cats], color="tab:blue")
    axes[0].set_ylim(0, 1)
    axes[0].set_ylabel("success rate")
    axes[0].set_title(f"success per category ({s['attempts']} attempts)")
    pad_names = [p.upper() for p in shadow_hand_spec().pad_names()]
    for label, colour, off in (("success", "tab:green", -0.2), ("failure", "tab:red", 0.2)):
        t = s["tactile"][label]
        if t:
            axes[1].bar(np.arange(6) + off, t["per_pad_intensity"], width=0.4, color=colour, label=label)
            h = np.asarray(t["contacted_pads_hist"], dtype=float)
            axes[2].bar(np.arange(7) + off, h / max(h.sum(), 1), width=0.4, color=colour, label=label)
    axes[1].set_xticks(range(6), pad_names)
    axes[1].set_ylabel("mean intensity at pre-lift")
    axes[1].set_title("tactile intensity per pad")
    axes[1].legend()
    axes[2].set_xlabel("pads in contact at pre-lift")
    axes[2].set_ylabel("fraction of attempts")
    axes[2].set_title("contacted pads")
    axes[2].legend()
    fig.tight_layout()
    files.append(save_figure_atomic(fig, out / "stats.png"))
    plt.close(fig)
    return s, files
