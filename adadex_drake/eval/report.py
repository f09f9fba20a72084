"""The evaluation report: ``results.json``, ``results.csv``, ``results.md`` and PNG plots from trials.jsonl.

    write_report("results/NAME")   # reads results/NAME/trials.jsonl (+ config.json), writes next to it

- ``results.json``: config, seed, versions, git revision; per method x split (and "all"): n, successes,
  rate and its Wilson 95% interval; per method x category; refinement statistics of closed-loop methods
  (fraction of trials with >= 1 correction, iterations-to-success histogram among those, fraction of them
  succeeding within 3 iterations); the tactile analysis (average intensity vs object size and vs outcome);
  the paired gain of adadexgrasp over no-adaptation; every ``ablation-*`` method against adadexgrasp (its
  control) on the scenes both ran, with an exact two-sided sign test; failure reasons; timing.
- ``results.csv``: one row per (level, group, method): level "split" or "category".
- ``results.md``: the paper's table layout (rows = methods; columns = seen / unseen objects / unseen
  categories; cells "rate% [lo, hi]") with the paper's numbers beside, the gain table next to the
  paper's +10 / +4 / +24, refinement and category tables, failure reasons.
- ``success_by_split.png``, ``refinement.png``, ``tactile.png``.

Every file is written atomically (a temporary file in the same folder, then os.replace).

Wilson score interval for k successes in n trials at z = 1.96:
    centre = (p + z^2 / 2n) / (1 + z^2 / n),  half = z sqrt(p (1 - p) / n + z^2 / 4n^2) / (1 + z^2 / n),
with p = k / n; unlike the normal approximation it stays inside [0, 1] and is honest at small n
(7/10 -> [0.397, 0.892]).
"""

from __future__ import annotations

import csv
import io
import json
import math
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from adadex_drake.atomic_io import write_bytes_atomic, write_json_atomic, write_text_atomic
from adadex_drake.eval.protocol import TrialLog, has_error
from adadex_drake.provenance import git_revision, versions

__all__ = ["PAPER_GAIN", "SPLIT_COLUMNS", "sign_test_p", "summarize", "wilson_interval", "write_report"]

SPLIT_COLUMNS = {"seen": "Seen Objects", "unseen_objects": "Unseen Objects", "unseen_categories": "Unseen Categories",
                 "user": "User Objects"}
PAPER_SPLITS = ("seen", "unseen_objects", "unseen_categories")
#: Paper, Table 2: Ours (91 / 82 / 83) minus w/o adaptation (81 / 78 / 59), percentage points.
PAPER_GAIN = {"seen": 10, "unseen_objects": 4, "unseen_categories": 24}
WITHIN_ITERATIONS = 3


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval (lo, hi) of a binomial proportion; (nan, nan) for n = 0."""
    if n <= 0:
        return (float("nan"), float("nan"))
    p = successes / n
    d = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    lo = 0.0 if successes <= 0 else max(0.0, centre - half)  # exact ends: no rounding just inside 0 / 1
    hi = 1.0 if successes >= n else min(1.0, centre + half)
    return (min(lo, p), max(hi, p))


def _rate(recs: list[dict]) -> dict:
    n = len(recs)
    k = sum(1 for r in recs if r.get("success"))
    lo, hi = wilson_interval(k, n)
    return {"n": n, "successes": k, "rate": k / n if n else float("nan"), "lo": lo, "hi": hi,
            # errors: trials recorded with any error (`protocol.has_error`); raised: the trial itself raised
            # (a failure); refinement_errors: its judge or corrector raised and the grasp was lifted as it was.
            "errors": sum(1 for r in recs if has_error(r)), "raised": sum(1 for r in recs if r.get("error")),
            "refinement_errors": sum(1 for r in recs if r.get("refinement_errors"))}


def _order(values, preferred) -> list:
    values = list(dict.fromkeys(values))
    return [v for v in preferred if v in values] + [v for v in values if v not in preferred]


def _reason_class(reason: str) -> str:
    """A failure reason without its numbers: "object not lifted", "error: ValueError", ..."""
    if not reason:
        return "success"
    head = reason.split(" (")[0]
    if head.startswith("error:"):
        head = ":".join(head.split(":")[:2])
    return head[:80]


def _refinement_stats(recs: list[dict]) -> dict:
    closed = [r for r in recs if r.get("closed_loop") and not r.get("error")]
    if not closed:
        return {}
    trig = [r for r in closed if (r.get("iterations") or 0) >= 1]
    hist = Counter(int(r["iterations"]) for r in trig if r.get("success"))
    within = sum(1 for r in trig if r.get("success") and int(r["iterations"]) <= WITHIN_ITERATIONS)
    untrig = [r for r in closed if (r.get("iterations") or 0) == 0]
    return {
        "n": len(closed), "triggered": len(trig), "triggered_fraction": len(trig) / len(closed),
        "iterations_to_success": {str(k): hist[k] for k in sorted(hist)},
        "triggered_failed": sum(1 for r in trig if not r.get("success")),
        f"triggered_success_within_{WITHIN_ITERATIONS}": within,
        f"triggered_success_within_{WITHIN_ITERATIONS}_fraction": within / len(trig) if trig else float("nan"),
        "triggered_success_rate": _rate(trig)["rate"], "untriggered_success_rate": _rate(untrig)["rate"],
        "mean_iterations": float(np.mean([r["iterations"] for r in closed])),
    }


def _tactile_stats(recs: list[dict]) -> dict:
    ok = [r for r in recs if not r.get("error") and r.get("object_size") is not None
          and r.get("mean_intensity") is not None]
    if not ok:
        return {}
    sizes = np.array([r["object_size"] for r in ok])
    nbins = int(min(6, len(np.unique(np.round(sizes, 4)))))
    edges = np.histogram_bin_edges(sizes, bins=max(1, nbins))
    idx = np.clip(np.digitize(sizes, edges[1:-1]), 0, len(edges) - 2)
    bins = []
    for b in range(len(edges) - 1):
        rs = [r for r, i in zip(ok, idx) if i == b]
        if rs:
            bins.append({"size_lo": float(edges[b]), "size_hi": float(edges[b + 1]), "n": len(rs),
                         "mean_intensity": float(np.mean([r["mean_intensity"] for r in rs])),
                         "success_rate": _rate(rs)["rate"]})
    out = {"by_size": bins}
    for label, sel in (("success", True), ("failure", False)):
        rs = [r for r in ok if bool(r.get("success")) == sel]
        out[label] = {"n": len(rs),
                      "mean_intensity": float(np.mean([r["mean_intensity"] for r in rs])) if rs else float("nan"),
                      "mean_fingers_in_contact": float(np.mean([r.get("fingers_in_contact", 0) for r in rs]))
                      if rs else float("nan")}
    return out


def _paired_gain(by_method: dict, a: str, b: str, splits: list[str]) -> dict:
    """a minus b per split, on the trials both ran (same object, same trial index: the same seeds)."""
    out = {}
    for split in [*splits, "all"]:
        ra = {(r["object"], r["trial"]): r for r in by_method.get(a, []) if split in ("all", r["split"])}
        rb = {(r["object"], r["trial"]): r for r in by_method.get(b, []) if split in ("all", r["split"])}
        keys = sorted(set(ra) & set(rb))
        if not keys:
            continue
        sa = np.array([bool(ra[k]["success"]) for k in keys])
        sb = np.array([bool(rb[k]["success"]) for k in keys])
        out[split] = {"pairs": len(keys), "rate_a": float(sa.mean()), "rate_b": float(sb.mean()),
                      "gain_points": float(100 * (sa.mean() - sb.mean())), "both": int((sa & sb).sum()),
                      "only_a": int((sa & ~sb).sum()), "only_b": int((~sa & sb).sum()),
                      "neither": int((~sa & ~sb).sum()), "paper_gain_points": PAPER_GAIN.get(split)}
    return out


def sign_test_p(only_a: int, only_b: int) -> float:
    """Exact two-sided sign test of paired binary outcomes: P(a split of the discordant pairs at least as
    uneven as (only_a, only_b)) under "a and b are equally likely to win one"; 1.0 with no discordant pair."""
    n = only_a + only_b
    if n == 0:
        return 1.0
    from scipy.stats import binomtest
    return float(binomtest(only_a, n, 0.5, alternative="two-sided").pvalue)


def _paired_vs_control(by_method: dict, control: str) -> dict:
    """Every ``ablation-*`` method against ``control`` on the (object, trial) scenes both ran, all splits."""
    out = {}
    if control not in by_method:
        return out
    for m in by_method:
        if not m.startswith("ablation-"):
            continue
        g = _paired_gain(by_method, m, control, []).get("all")
        if g:
            g.pop("paper_gain_points", None)
            out[m] = {**g, "sign_test_p": sign_test_p(g["only_a"], g["only_b"])}
    return out


def summarize(records: list[dict], config: dict | None = None) -> dict:
    """The results.json content."""
    from adadex_drake.eval.methods import METHODS
    config = config or {}
    methods = _order([r["method"] for r in records], config.get("methods", []))
    splits = _order([r["split"] for r in records], list(SPLIT_COLUMNS))
    by_method = defaultdict(list)
    for r in records:
        by_method[r["method"]].append(r)
    res = {"config": {k: v for k, v in config.items() if k != "scenario_yaml"}, "seed": config.get("seed"),
           "versions": versions(), "git_revision": git_revision(), "methods": methods, "splits": splits,
           "num_trials": len(records), "success": {}, "category": {}, "refinement": {}, "tactile": {},
           "failure_reasons": {}, "timing": {}, "paper": {}}
    for m in methods:
        recs = by_method[m]
        res["success"][m] = {s: _rate([r for r in recs if r["split"] == s]) for s in splits}
        res["success"][m]["all"] = _rate(recs)
        cats = _order([r["category"] for r in recs], [])
        res["category"][m] = {c: _rate([r for r in recs if r["category"] == c]) for c in cats}
        ref = _refinement_stats(recs)
        if ref:
            ref["by_split"] = {s: _refinement_stats([r for r in recs if r["split"] == s]) for s in splits}
            res["refinement"][m] = ref
        res["tactile"][m] = _tactile_stats(recs)
        res["failure_reasons"][m] = dict(Counter(_reason_class(r.get("reason", "")) for r in recs
                                                 if not r.get("success")).most_common(8))
        walls = [r["wall_time"] for r in recs if r.get("wall_time") is not None]
        sims = [r["sim_time"] for r in recs if r.get("sim_time") is not None]
        res["timing"][m] = {"mean_wall_time": float(np.mean(walls)) if walls else float("nan"),
                            "mean_sim_time": float(np.mean(sims)) if sims else float("nan")}
        spec = METHODS.get(m)
        if spec is not None and spec.paper:
            res["paper"][m] = {"row": spec.paper_name, **dict(zip(PAPER_SPLITS, spec.paper))}
    if "adadexgrasp" in by_method and "no-adaptation" in by_method:
        res["gain_adadexgrasp_over_no_adaptation"] = _paired_gain(by_method, "adadexgrasp", "no-adaptation", splits)
    vs = _paired_vs_control(by_method, "adadexgrasp")
    if vs:
        res["ablations_vs_adadexgrasp"] = vs
    return res


# ---- files ------------------------------------------------------------------------------------------
def _cell(s: dict | None) -> str:
    if not s or not s["n"]:
        return "–"
    return f"{100 * s['rate']:.0f}% [{100 * s['lo']:.0f}, {100 * s['hi']:.0f}] (n={s['n']})"


def _skipped_lines(cfg: dict) -> list[str]:
    """The mesh files `evaluate --objects` could not import, with why (none: no lines)."""
    skipped = cfg.get("skipped_objects") or []
    if not skipped:
        return []
    return [f"**Objects skipped ({len(skipped)}): the mesh could not be imported**", "",
            *[f"- `{Path(d['file']).name}`: {d['reason']}" for d in skipped], ""]


def _markdown(res: dict, name: str) -> str:
    cfg = res["config"]
    cols = [s for s in SPLIT_COLUMNS if s in PAPER_SPLITS or s in res["splits"]]
    lines = [f"# Evaluation: {name}", "",
             f"- command: `{cfg.get('command', '?')}`",
             f"- seed {res['seed']}, contact model {cfg.get('contact', '?')}, "
             f"{cfg.get('trials_per_object', '?')} trials per object, {res['num_trials']} trials in all",
             f"- closed loop: tau {cfg.get('tau', '?')}, K = {cfg.get('max_iterations', '?')}; weights "
             f"{cfg.get('weights') or 'shipped'}",
             f"- git revision {res['git_revision']}; versions "
             + ", ".join(f"{k} {v}" for k, v in res["versions"].items()), "",
             *_skipped_lines(cfg),
             "Success: lifted >= 80% of the lift height and held without slipping (< 2 cm, < 15 deg in the palm) "
             "for the hold time (`adadex_drake.eval.success`). Cells: rate [Wilson 95% interval] (trials).", "",
             "## Success rate", "",
             "| Method | " + " | ".join(SPLIT_COLUMNS[s] for s in cols)
             + " | Paper (seen / unseen obj. / unseen cat.) |",
             "|---" * (len(cols) + 2) + "|"]
    for m in res["methods"]:
        paper = res["paper"].get(m)
        ptxt = (f"{paper['row']}: {paper['seen']:.0f} / {paper['unseen_objects']:.0f} / "
                f"{paper['unseen_categories']:.0f}" if paper else "–")
        lines.append(f"| {m} | " + " | ".join(_cell(res["success"][m].get(s)) for s in cols) + f" | {ptxt} |")
    errors = {m: res["success"][m]["all"] for m in res["methods"] if res["success"][m]["all"]["errors"]}
    if errors:
        lines += ["", "**Trials recorded with an error:** "
                  + ", ".join(f"{m}: {a['errors']} ({a['raised']} raised and count as failures, "
                              f"{a['refinement_errors']} with a judge / corrector error, lifted as they were)"
                              for m, a in errors.items())
                  + " — see `error` and `refinement_errors` in trials.jsonl; rerun them with `--retry-errors`."]
    gain = res.get("gain_adadexgrasp_over_no_adaptation")
    lines += ["", "## Gain of adadexgrasp over no-adaptation (paired trials)", ""]
    if gain:
        lines += ["| Split | pairs | adadexgrasp | no-adaptation | gain (points) | paper gain | both / only ada. / "
                  "only no-ad. / neither |", "|---|---|---|---|---|---|---|"]
        for s, g in gain.items():
            pg = f"+{g['paper_gain_points']}" if g.get("paper_gain_points") is not None else "–"
            lines.append(f"| {SPLIT_COLUMNS.get(s, s)} | {g['pairs']} | {100 * g['rate_a']:.0f}% | "
                         f"{100 * g['rate_b']:.0f}% | {g['gain_points']:+.0f} | {pg} | {g['both']} / {g['only_a']} / "
                         f"{g['only_b']} / {g['neither']} |")
    else:
        lines.append("Needs both `adadexgrasp` and `no-adaptation` in the evaluation (paper: +10 / +4 / +24).")
    vs = res.get("ablations_vs_adadexgrasp")
    if vs:
        lines += ["", "## Ablations against adadexgrasp (paired trials, all splits)", "",
                  "The scenes both ran (same object, same trial index: the same seeds). Sign test: exact, two-sided, "
                  "on the scenes only one of the two lifts.", "",
                  "| Ablation | pairs | ablation | adadexgrasp | difference (points) | only abl. / only ada. | "
                  "sign test p |", "|---|---|---|---|---|---|---|"]
        for m, g in vs.items():
            lines.append(f"| {m} | {g['pairs']} | {100 * g['rate_a']:.0f}% | {100 * g['rate_b']:.0f}% | "
                         f"{g['gain_points']:+.0f} | {g['only_a']} / {g['only_b']} | {g['sign_test_p']:.2g} |")
    if res["refinement"]:
        lines += ["", "## Closed-loop refinement", "",
                  "Paper: refinement triggered in ~30% of the trials; > 90% of those succeed within < 3 "
                  "iterations.", "",
                  "| Method | trials | triggered | succeed within 3 (of triggered) | iterations to success | "
                  "success triggered / not |", "|---|---|---|---|---|---|"]
        for m, r in res["refinement"].items():
            w = r[f"triggered_success_within_{WITHIN_ITERATIONS}_fraction"]
            hist = ", ".join(f"{k}: {v}" for k, v in r["iterations_to_success"].items()) or "–"
            st, su = r["triggered_success_rate"], r["untriggered_success_rate"]
            lines.append(f"| {m} | {r['n']} | {100 * r['triggered_fraction']:.0f}% ({r['triggered']}) | "
                         f"{'–' if not math.isfinite(w) else f'{100 * w:.0f}%'} | {hist} | "
                         f"{_pct(st)} / {_pct(su)} |")
    cats = _order([c for m in res["methods"] for c in res["category"][m]], [])
    if cats:
        lines += ["", "## Success rate per category", "", "| Method | " + " | ".join(cats) + " |",
                  "|---" * (len(cats) + 1) + "|"]
        for m in res["methods"]:
            cells = []
            for c in cats:
                s = res["category"][m].get(c)
                cells.append(f"{100 * s['rate']:.0f}% ({s['successes']}/{s['n']})" if s and s["n"] else "–")
            lines.append(f"| {m} | " + " | ".join(cells) + " |")
    lines += ["", "## Failure reasons", ""]
    for m in res["methods"]:
        fr = res["failure_reasons"][m]
        lines.append(f"- {m}: " + ("; ".join(f"{k} ({v})" for k, v in fr.items()) if fr else "none"))
    lines += ["", "## Time per trial", "", "| Method | wall s | simulated s |", "|---|---|---|"]
    for m in res["methods"]:
        t = res["timing"][m]
        lines.append(f"| {m} | {t['mean_wall_time']:.1f} | {t['mean_sim_time']:.1f} |")
    lines += ["", "Plots: `success_by_split.png`, `refinement.png`, `tactile.png`.", ""]
    return "\n".join(lines)


def _pct(x) -> str:
    return "–" if x is None or not math.isfinite(x) else f"{100 * x:.0f}%"


def _csv(res: dict) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["level", "group", "method", "n", "successes", "rate", "wilson_lo", "wilson_hi", "errors"])
    for level, table in (("split", res["success"]), ("category", res["category"])):
        for m, groups in table.items():
            for g, s in groups.items():
                w.writerow([level, g, m, s["n"], s["successes"], *(f"{v:.4f}" if math.isfinite(v) else ""
                                                                    for v in (s["rate"], s["lo"], s["hi"])),
                            s["errors"]])
    return buf.getvalue()


def _save_png(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    import matplotlib.pyplot as plt
    plt.close(fig)
    return write_bytes_atomic(path, buf.getvalue())


def _plots(res: dict, out: Path) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    files = []
    methods = res["methods"]
    splits = [s for s in res["splits"]] or ["seen"]
    # 1. success per split and method, Wilson error bars.
    fig, ax = plt.subplots(figsize=(max(6.0, 1.2 * len(splits) * max(1, len(methods)) ** 0.5 + 3), 4))
    width = 0.8 / max(1, len(methods))
    x = np.arange(len(splits))
    for i, m in enumerate(methods):
        rates, lo, hi = [], [], []
        for s in splits:
            st = res["success"][m].get(s, {"n": 0})
            ok = st["n"] > 0
            rates.append(100 * st["rate"] if ok else 0.0)
            lo.append(max(0.0, 100 * (st["rate"] - st["lo"])) if ok else 0.0)
            hi.append(max(0.0, 100 * (st["hi"] - st["rate"])) if ok else 0.0)
        ax.bar(x + (i - (len(methods) - 1) / 2) * width, rates, width, yerr=[lo, hi], capsize=3, label=m,
               error_kw={"elinewidth": 1, "ecolor": "0.3"})
    ax.set_xticks(x, [SPLIT_COLUMNS.get(s, s) for s in splits])
    ax.set_ylim(0, 105)
    ax.set_ylabel("grasp success (%)")
    ax.set_title("Success rate per split (Wilson 95% intervals)")
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    files.append(_save_png(fig, out / "success_by_split.png"))

    # 2. refinement: triggered fraction, iterations to success (and triggered trials that failed).
    ref = res["refinement"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4.5))
    if ref:
        names = list(ref)
        axes[0].bar(names, [100 * ref[m]["triggered_fraction"] for m in names], color="tab:orange")
        axes[0].axhline(30, ls="--", c="k", lw=1, label="paper ~30%")
        axes[0].set_ylim(0, 105)
        axes[0].legend(fontsize=8)
        kmax = max([int(k) for m in names for k in ref[m]["iterations_to_success"]]
                   + [int(res["config"].get("max_iterations") or 1)])
        ks = np.arange(1, kmax + 2)  # the last bar: triggered trials that failed
        w = 0.8 / len(names)
        for i, m in enumerate(names):
            h = ref[m]["iterations_to_success"]
            axes[1].bar(ks + (i - (len(names) - 1) / 2) * w,
                        [h.get(str(k), 0) for k in ks[:-1]] + [ref[m]["triggered_failed"]], w, label=m)
        axes[1].set_xticks(ks, [str(k) for k in ks[:-1]] + ["failed"])
        axes[1].legend(fontsize=8)
    else:
        for a in axes:
            a.text(0.5, 0.5, "no closed-loop method evaluated", ha="center", va="center", transform=a.transAxes)
    axes[0].set_ylabel("trials with >= 1 correction (%)")
    axes[0].set_title("Refinement triggered")
    axes[1].set_xlabel("corrections before the successful lift")
    axes[1].set_ylabel("triggered trials")
    axes[1].set_title("Iterations to success (triggered trials)")
    for lab in axes[0].get_xticklabels():
        lab.set_rotation(25)
        lab.set_ha("right")
    files.append(_save_png(fig, out / "refinement.png"))

    # 3. tactile analysis (paper Fig. "Deep analysis in tactile signals").
    fig, axes = plt.subplots(1, 3, figsize=(14, 4))
    tac = {m: t for m, t in res["tactile"].items() if t}
    for m, t in tac.items():
        centres = [100 * (b["size_lo"] + b["size_hi"]) / 2 for b in t["by_size"]]
        axes[0].plot(centres, [b["mean_intensity"] for b in t["by_size"]], "o-", label=m)
        axes[1].plot(centres, [100 * b["success_rate"] for b in t["by_size"]], "s--", label=m)
    axes[0].set_ylim(0, 1.05)
    axes[1].set_ylim(0, 105)
    axes[0].set_xlabel("object size: largest extent (cm)")
    axes[0].set_ylabel("avg. tactile intensity of touching pads")
    axes[0].set_title("Avg. intensity vs object size")
    axes[1].set_xlabel("object size: largest extent (cm)")
    axes[1].set_ylabel("grasp success (%)")
    axes[1].set_title("Success vs object size")
    names = list(tac)
    if names:
        x = np.arange(len(names))
        for j, (label, colour) in enumerate((("success", "tab:green"), ("failure", "tab:red"))):
            vals = [tac[m][label]["mean_intensity"] for m in names]
            fing = [tac[m][label]["mean_fingers_in_contact"] for m in names]
            axes[2].bar(x + (j - 0.5) * 0.38, np.nan_to_num(vals), 0.38, color=colour, label=f"{label}: avg. intensity")
            for xi, f, v in zip(x + (j - 0.5) * 0.38, fing, vals):
                if math.isfinite(f):
                    axes[2].text(xi, (v if math.isfinite(v) else 0) + 0.01, f"{f:.1f} fingers", ha="center", fontsize=7)
        axes[2].set_xticks(x, names, rotation=25, ha="right")
        axes[2].set_ylim(0, 1.1)
        axes[0].legend(fontsize=8)
        axes[2].legend(fontsize=8)
    axes[2].set_ylabel("avg. tactile intensity (labels: fingers in contact)")
    axes[2].set_title("Successful vs failed grasps")
    files.append(_save_png(fig, out / "tactile.png"))
    return files


def write_report(out_dir, *, log=None) -> list[Path]:
    """Builds results.json / .csv / .md and the plots in `out_dir` from its trials.jsonl; returns the paths."""
    out = Path(out_dir)
    path = out / "trials.jsonl"
    if not path.exists():
        raise FileNotFoundError(f"{path} does not exist: run `python -m adadex_drake.evaluate ... --out {out}` first")
    records = TrialLog(path).load(repair=False, log=log)
    cfg_path = out / "config.json"
    config = json.loads(cfg_path.read_text()) if cfg_path.exists() else {}
    res = summarize(records, config)
    files = [write_json_atomic(out / "results.json", res),
             write_text_atomic(out / "results.csv", _csv(res)),
             write_text_atomic(out / "results.md", _markdown(res, out.name))]
    files += _plots(res, out)
    return files
