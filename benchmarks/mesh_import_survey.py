"""Imports every mesh of a folder as `simulate --object` / `evaluate --objects` would, and tabulates why
those it refuses are refused, with what the importer repaired in the others.

    python benchmarks/mesh_import_survey.py DIR [--scale S] [--json OUT.json]

DIR: mesh files (.obj/.stl/.ply, searched recursively) or a folder made by `benchmarks/pybullet_objects.py`
(its `scales.json` gives each file's scale). Prints one line per file and the totals.
"""

import argparse
import json
import sys
import time
from collections import Counter
from pathlib import Path

from adadex_drake.objects.mesh_import import SUPPORTED_EXTENSIONS, MeshImportError, load_user_mesh


def survey(root: Path, scale: float = 1.0) -> list[dict]:
    scales = json.loads((root / "scales.json").read_text()) if (root / "scales.json").exists() else {}
    rows = []
    for path in sorted(p for p in root.rglob("*") if p.suffix.lower() in SUPPORTED_EXTENSIONS):
        s = float(scales.get(path.name, scale))
        t0 = time.perf_counter()
        try:
            model = load_user_mesh(path, scale=s)
            rows.append({"file": str(path.relative_to(root)), "ok": True, "scale": s,
                         "repair": model.repair.summary(), "repaired": model.repair.changed,
                         "size_m": float(model.max_dimension), "seconds": time.perf_counter() - t0})
        except MeshImportError as e:
            rows.append({"file": str(path.relative_to(root)), "ok": False, "scale": s, "problem": e.problem,
                         "seconds": time.perf_counter() - t0})
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", type=Path)
    p.add_argument("--scale", type=float, default=1.0, help="file units to metres where scales.json says nothing")
    p.add_argument("--json", type=Path, help="also write the rows here")
    args = p.parse_args(argv)
    rows = survey(args.root, args.scale)
    if not rows:
        print(f"no mesh files under {args.root}", file=sys.stderr)
        return 2
    for r in rows:
        what = (("repaired: " + r["repair"]) if r["repaired"] else "imported as is") if r["ok"] else r["problem"]
        print(f"{'ok  ' if r['ok'] else 'FAIL'} {r['file']}: {what}")
    ok = [r for r in rows if r["ok"]]
    print(f"\n{len(ok)} / {len(rows)} imported ({sum(r['repaired'] for r in ok)} of them repaired), "
          f"{len(rows) - len(ok)} refused; {sum(r['seconds'] for r in rows) / len(rows):.2f} s per file")
    reasons = Counter(r["problem"].split(";")[0].split(" (")[0] for r in rows if not r["ok"])
    for reason, n in reasons.most_common():
        print(f"  {n:4d}  {reason}")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
