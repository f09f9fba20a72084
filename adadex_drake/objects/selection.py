"""The objects a command runs on: registry splits, registry names, mesh files and folders of mesh files.

`evaluate --objects` and `collect --objects` both read their object list through `resolve_objects`, so a
folder of a user's own meshes can be evaluated on and trained on alike.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

__all__ = ["SelectedObject", "file_sha256", "resolve_objects"]


@dataclass(frozen=True)
class SelectedObject:
    """One object of a command. `key` names it in seeds, results and store shards (registry name or mesh
    stem); `spec` is what the scenario's `object` gets (a registry name or a mesh file path)."""

    key: str
    spec: str
    split: str  # a registry split, `TRAIN_EXTRA_SPLIT`, or "user" for mesh files
    category: str
    scale: float = 1.0
    sha256: str = ""  # a mesh file's bytes (resuming or merging runs refuses a changed file); "" = registry


def file_sha256(path: str | os.PathLike) -> str:
    """SHA-256 (hex) of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def resolve_objects(split: str, objects: str | None = None, *, scale: float = 1.0,
                    skipped: list | None = None) -> list[SelectedObject]:
    """The objects of `split` ("seen", "unseen_objects", "unseen_categories", "all", or the training-only
    extras' `TRAIN_EXTRA_SPLIT`), or those of `objects`.

    `objects` (it overrides `split`): comma-separated registry names (training extras included), mesh files
    (.obj/.stl/.ply) or folders of mesh files (every supported file in it, sorted). Mesh files are imported
    (and checked) here, all of them before anything runs; they get split and category "user" and are
    scaled by `scale` (e.g. 0.001 for millimetres).

    skipped: when a list, a mesh file that cannot be imported is appended to it as {"file", "reason"} and
      the rest are used (without --strict); when None (strict) its MeshImportError is raised.

    Raises:
      UnknownObjectError, MeshImportError, ValueError: a bad name, file (strict), folder or split; a
      ValueError too when no object is left.
    """
    from adadex_drake.objects.mesh_import import SUPPORTED_EXTENSIONS, MeshImportError, load_user_mesh
    from adadex_drake.objects.object_model import TRAIN_EXTRA_SPLIT
    from adadex_drake.objects.registry import (
        SPLITS,
        UnknownObjectError,
        list_objects,
        list_training_extras,
        resolve_object,
    )

    registry = {e.name: e for e in (*list_objects(), *list_training_extras())}
    if not objects:
        if split == TRAIN_EXTRA_SPLIT:
            entries = list_training_extras()
        elif split == "all" or split in SPLITS:
            entries = [e for s in (SPLITS if split == "all" else (split,)) for e in list_objects(s)]
        else:
            raise ValueError(f"unknown split {split!r}; splits: {', '.join(SPLITS)}, all, {TRAIN_EXTRA_SPLIT}")
        return [SelectedObject(e.name, e.name, e.split, e.category) for e in entries]
    out: list[SelectedObject] = []
    for item in (s.strip() for s in objects.split(",")):
        if not item:
            continue
        if item in registry:
            e = registry[item]
            out.append(SelectedObject(e.name, e.name, e.split, e.category))  # `scale` is for mesh files only
            continue
        path = Path(item).expanduser()
        if path.is_dir():
            files = sorted(p for p in path.iterdir() if p.suffix.lower() in SUPPORTED_EXTENSIONS)
            if not files:
                raise ValueError(f"--objects: folder {path} has no mesh files ({', '.join(SUPPORTED_EXTENSIONS)})")
        elif path.suffix or "/" in item or os.sep in item or path.exists():
            files = [path]
        else:
            resolve_object(item)  # raises UnknownObjectError with close names
            raise UnknownObjectError(f"unknown object {item!r}")
        for f in files:
            try:
                model = load_user_mesh(f, scale=scale)  # raises MeshImportError naming the problem
            except MeshImportError as e:
                if skipped is None:
                    raise
                skipped.append({"file": str(f.resolve()), "reason": e.problem})
                continue
            out.append(SelectedObject(model.name, str(f.resolve()), "user", "user", scale, file_sha256(f)))
    keys = [o.key for o in out]
    dup = sorted({k for k in keys if keys.count(k) > 1})
    if dup:
        raise ValueError(f"--objects: several objects are named {', '.join(dup)} (mesh files with the same stem?)")
    if not out:
        raise ValueError("--objects: no objects given" if not skipped else
                         f"--objects: none of the {len(skipped)} mesh file(s) could be imported, e.g. "
                         f"{skipped[0]['file']}: {skipped[0]['reason']}")
    return out
