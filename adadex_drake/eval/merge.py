"""Merges evaluation folders run separately (other machines, other methods, resumed at another trial count)
into one folder with one report, refusing anything that would make the trials incomparable.

    python -m adadex_drake.evaluate merge results/ALL results/A results/B [...]

Sources must agree on every `COMPARABLE` setting (seed, contact model, scenario, weights, closed-loop
settings) and on each shared object's mesh and scale: then trial i of an object had the same placement and
camera noise in every source, and the merged report is a paired comparison. A trial (method, object,
index) found in several sources must have the same seed and outcome there (a rerun of identical code);
otherwise the merge stops. The output folder must not hold trials yet; config.json records the sources.
"""

from __future__ import annotations

import json
from pathlib import Path

from adadex_drake.atomic_io import write_json_atomic, write_text_atomic
from adadex_drake.errors import AdadexError
from adadex_drake.eval.protocol import COMPARABLE, TrialLog, comparable_settings, object_difference, still_skipped

__all__ = ["MergeError", "merge_evaluations"]


class MergeError(AdadexError, ValueError):
    """The sources cannot be merged (missing files, other settings, conflicting trials)."""


def _load_source(folder: Path) -> tuple[dict, list[dict]]:
    cfg_path, trials_path = folder / "config.json", folder / "trials.jsonl"
    if not cfg_path.is_file() or not trials_path.is_file():
        raise MergeError(f"{folder}: not an evaluation folder (needs config.json and trials.jsonl)")
    try:
        cfg = json.loads(cfg_path.read_text())
    except ValueError as e:
        raise MergeError(f"{cfg_path}: unreadable ({e})") from e
    return cfg, TrialLog(trials_path).load(repair=False)


def merge_evaluations(out, sources) -> dict:
    """Writes ``out/config.json`` and ``out/trials.jsonl`` from `sources` (folders); returns the config.

    Raises MergeError when a source is not an evaluation folder, when two sources differ in a comparable
    setting or an object's (spec, scale), when one trial has different seeds or outcomes in two sources,
    or when `out` already holds trials."""
    out, sources = Path(out), [Path(s) for s in sources]
    if not sources:
        raise MergeError("merge needs at least one source folder")
    if (out / "trials.jsonl").exists():
        raise MergeError(f"{out} already holds trials; merge into a new folder")
    loaded = [(s, *_load_source(s)) for s in sources]
    base_dir, base, _ = loaded[0]
    objects, methods, trials, origin = {}, [], {}, {}
    for folder, cfg, records in loaded:
        base_settings, settings = comparable_settings(base), comparable_settings(cfg)
        diff = [f"{k}: {base_settings[k]!r} ({base_dir}) vs {settings[k]!r}" for k in COMPARABLE
                if settings[k] != base_settings[k]]
        if diff:
            raise MergeError(f"{folder} was run with other settings ({'; '.join(diff)}); its trials are not "
                             "comparable")
        for o in cfg.get("objects", []):
            why = object_difference(objects.setdefault(o["key"], o), o)
            if why:
                raise MergeError(f"object {o['key']}: {why} in {folder}")
        methods += [m for m in cfg.get("methods", []) if m not in methods]
        for r in records:
            key = TrialLog.key(r)
            if key in trials:
                first = trials[key]
                if (first.get("seed"), bool(first.get("success"))) != (r.get("seed"), bool(r.get("success"))):
                    raise MergeError(f"trial {key} differs between {origin[key]} and {folder} (seed "
                                     f"{first.get('seed')} / {r.get('seed')}, success {first.get('success')} / "
                                     f"{r.get('success')}): not the same code or settings")
                continue
            trials[key], origin[key] = r, folder
            if r["method"] not in methods:
                methods.append(r["method"])
    config = {**{k: base.get(k) for k in base if k not in ("objects", "methods", "command")},
              "methods": methods, "objects": list(objects.values()),
              "skipped_objects": still_skipped([c for _, c, _ in loaded], list(objects.values())),
              "trials_per_object": max(int(c.get("trials_per_object", 0)) for _, c, _ in loaded),
              "command": "python -m adadex_drake.evaluate merge " + " ".join(map(str, [out, *sources])),
              "merged_from": [{"folder": str(f), "command": c.get("command"), "trials": len(r)}
                              for f, c, r in loaded]}
    out.mkdir(parents=True, exist_ok=True)
    # config first: trials.jsonl appears last, atomically, so an interrupted merge can simply be rerun.
    write_json_atomic(out / "config.json", config)
    write_text_atomic(out / "trials.jsonl", "".join(json.dumps(r, allow_nan=False) + "\n" for r in trials.values()))
    return config
