"""Copies the graspable household objects that ship inside pybullet's `pybullet_data` into one folder of
meshes for `evaluate --objects DIR` / `simulate --object FILE`, with each file's URDF scale.

    pip install pybullet   # only for its data folder; nothing of pybullet runs
    python benchmarks/pybullet_objects.py OUT [--random N] [--start K] [--no-singles] [--root PYBULLET_DATA]

Takes the single objects (duck, teddy, lego brick, mug, soccer ball) and N of the 1,000 `random_urdfs`
(the scanned-looking random objects of Google's grasping work) from number K on, reading each
`<mesh filename=... scale=...>` of the URDF's visual so the objects have their simulated size, and writes
`OUT/scales.json` (file name -> scale) beside the copies. `evaluate --objects` takes one `--scale` for all
files, so `--bake` writes each mesh already scaled to metres instead (then no scales.json is needed).

The real-mesh tables: docs/results/pb_v10 uses `--random 7 --bake` (the singles and random 000-006), the
held-out pbheld_v10 / pbheld2_v10 `--start 200` / `--start 240 --random 40 --no-singles --bake`; the
development folder, disjoint from them all: `--start 100 --random 20 --no-singles --bake`.
"""

import argparse
import json
import re
import shutil
import sys
from pathlib import Path

SINGLE_OBJECTS = ["duck_vhacd.urdf", "teddy_vhacd.urdf", "lego/lego.urdf", "objects/mug.urdf", "soccerball.urdf"
]


def _visual_mesh(urdf: Path) -> tuple[Path, float] | None:
    text = urdf.read_text(errors="replace")
    visual = re.search(r"<visual>.*?</visual>", text, flags=re.S)
    m = re.search(r'<mesh\s+filename="([^"]+)"(?:\s+scale="([^"]+)")?', visual.group(0) if visual else text)
    if not m:
        return None
    scale = float(m.group(2).split()[0]) if m.group(2) else 1.0
    return urdf.parent / m.group(1), scale


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--random", type=int, default=40, help="how many of random_urdfs to take")
    p.add_argument("--start", type=int, default=0, help="the first random_urdfs number to take")
    p.add_argument("--no-singles", action="store_true", help="leave out the single objects (duck, teddy, ...)")
    p.add_argument("--root", type=Path, help="pybullet_data folder (default: the installed package's)")
    p.add_argument("--bake", action="store_true", help="write every mesh scaled to metres (for evaluate)")
    args = p.parse_args(argv)
    root = args.root
    if root is None:
        try:
            import pybullet_data
        except ImportError:
            print("pybullet_data not found: pip install pybullet, or pass --root", file=sys.stderr)
            return 2
        root = Path(pybullet_data.getDataPath())
    if not (0 <= args.start and 0 <= args.random and args.start + args.random <= 1000):
        p.error("random_urdfs holds 000..999: --start and --random must be >= 0, their sum <= 1000")
    singles = [] if args.no_singles else [root / u for u in SINGLE_OBJECTS]
    urdfs = singles + [root / "random_urdfs" / f"{i:03d}" / f"{i:03d}.urdf"
                       for i in range(args.start, args.start + args.random)]
    args.out.mkdir(parents=True, exist_ok=True)
    scales, missing = {}, []
    for urdf in urdfs:
        found = _visual_mesh(urdf) if urdf.exists() else None
        if found is None or not found[0].exists():
            missing.append(str(urdf.relative_to(root)))
            continue
        mesh, scale = found
        name = f"pb_{mesh.stem}{mesh.suffix.lower()}"
        if args.bake:
            import trimesh
            loaded = trimesh.load(str(mesh), force="mesh", process=False)
            loaded.apply_scale(scale)
            loaded.export(str(args.out / name))
        else:
            shutil.copyfile(mesh, args.out / name)
            scales[name] = scale
    if not args.bake:
        (args.out / "scales.json").write_text(json.dumps(scales, indent=1, sort_keys=True))
    print(f"{len(urdfs) - len(missing)} meshes -> {args.out}"
          + (f"; not found: {', '.join(missing)}" if missing else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
