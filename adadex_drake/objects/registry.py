"""The object split registry: 50 named procedural objects in the paper's three evaluation splits.

Following AdaDexGrasp's protocol (train on some objects, test on new instances and on new categories):

- ``seen`` (20 objects): the training set, over the 6 training categories `TRAIN_CATEGORIES`.
- ``unseen_objects`` (15): new instances (other seeds) of the same 6 categories.
- ``unseen_categories`` (15): the 3 held-out categories `HELDOUT_CATEGORIES`.

Besides the splits, ``train_extra`` (`TRAIN_EXTRA_SPLIT`, `list_training_extras`) holds 34 more objects of
the 6 training categories for training data only (``collect --split train_extra``), never evaluated:
new instances, and cans, bottles and boxes lying on their side (`procedural.lay_down`), so the learned
models see elongated objects lying on the table and grasps off their centre of mass, which the 20 upright
seen objects never show. Their names are ``<category>_x<NN>``.

Names are ``<category>_<NN>``, numbered per category across the splits in the order above (``box_00``
to ``box_03`` are seen, ``box_04`` to ``box_06`` unseen objects), so every name is unique.

Seeds: ``seed = uint32(first 4 bytes of SHA-256("adadex_drake/<split>/<name>"))``. They depend on
nothing but the name and the split (never on Python's salted ``hash()``), so the registry is the same
on every machine and run. ``box_00`` and ``cylinder_00`` are pinned to fixed, easy dimensions: the
default object of the simulate command and a standard drink can.
"""

from __future__ import annotations

import difflib
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from adadex_drake.errors import AdadexError
from adadex_drake.objects.drake_export import CollisionMode
from adadex_drake.objects.mesh_import import SUPPORTED_EXTENSIONS, load_user_mesh
from adadex_drake.objects.object_model import TRAIN_EXTRA_SPLIT, ObjectModel
from adadex_drake.objects.procedural import make_object

TRAIN_CATEGORIES: tuple[str, ...] = ("box", "cylinder", "bottle", "mug", "bowl", "fruit")
HELDOUT_CATEGORIES: tuple[str, ...] = ("tool", "torus", "lblock")

# Objects per category in each split; the totals (20 / 15 / 15) follow the project's brief of the paper.
_SPLIT_COUNTS: dict[str, dict[str, int]] = {
    "seen": {"box": 4, "cylinder": 4, "bottle": 3, "mug": 3, "bowl": 3, "fruit": 3},
    "unseen_objects": {"box": 3, "cylinder": 3, "bottle": 3, "mug": 2, "bowl": 2, "fruit": 2},
    "unseen_categories": {"tool": 5, "torus": 5, "lblock": 5},
}

SPLITS: tuple[str, ...] = tuple(_SPLIT_COUNTS)
"""The evaluation splits, in order: ``("seen", "unseen_objects", "unseen_categories")``."""

# Training extras per category: (upright, lying on the side).
_EXTRA_COUNTS: dict[str, tuple[int, int]] = {
    "box": (3, 5), "cylinder": (2, 5), "bottle": (2, 5), "mug": (3, 0), "bowl": (3, 0), "fruit": (6, 0),
}

# Fixed dimensions (m) for objects other modules and tests rely on.
_PINNED_PARAMS: dict[str, dict[str, object]] = {
    # An easy box for the simulate command: 6 x 6 cm, narrower than a hand's grasp span, 10 cm tall.
    "box_00": {"size": (0.06, 0.06, 0.10)},
    # A standard 330 ml drink can: 66 mm diameter, 115 mm tall.
    "cylinder_00": {"radius": 0.033, "height": 0.115},
}

DEFAULT_OBJECT = "box_00"
"""Object the simulate command uses when none is given."""

CACHE_ENV_VAR = "ADADEX_CACHE"


@dataclass(frozen=True)
class ObjectEntry:
    """One registry object: where it belongs and how to rebuild it.

    Attributes:
        split: One of `SPLITS`.
        category: Procedural category.
        name: Unique object name, e.g. ``"mug_01"``.
        seed: Generator seed.
        params: Fixed generator dimensions as ``(keyword, value)`` pairs; empty unless pinned.
    """

    split: str
    category: str
    name: str
    seed: int
    params: tuple[tuple[str, object], ...] = ()

    def build(self) -> ObjectModel:
        """Generates the object's `ObjectModel` (a few milliseconds)."""
        return make_object(self.category, self.seed, name=self.name, split=self.split, **dict(self.params))


def stable_seed(split: str, name: str) -> int:
    """Seed of a registry object: uint32 from the SHA-256 of ``"adadex_drake/<split>/<name>"``."""
    digest = hashlib.sha256(f"adadex_drake/{split}/{name}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


def _build_entries() -> tuple[ObjectEntry, ...]:
    entries = []
    next_index: dict[str, int] = {}
    for split, counts in _SPLIT_COUNTS.items():
        for category, count in counts.items():
            for _ in range(count):
                index = next_index.get(category, 0)
                next_index[category] = index + 1
                name = f"{category}_{index:02d}"
                params = tuple(sorted(_PINNED_PARAMS.get(name, {}).items()))
                entries.append(ObjectEntry(split, category, name, stable_seed(split, name), params))
    return tuple(entries)


def _build_extra_entries() -> tuple[ObjectEntry, ...]:
    entries = []
    for category, (upright, lying) in _EXTRA_COUNTS.items():
        for index in range(upright + lying):
            name = f"{category}_x{index:02d}"
            params = (("lying", True),) if index >= upright else ()
            entries.append(ObjectEntry(TRAIN_EXTRA_SPLIT, category, name, stable_seed(TRAIN_EXTRA_SPLIT, name),
                                       params))
    return tuple(entries)


_ENTRIES: tuple[ObjectEntry, ...] = _build_entries()
_EXTRA_ENTRIES: tuple[ObjectEntry, ...] = _build_extra_entries()
_BY_NAME: dict[str, ObjectEntry] = {e.name: e for e in (*_ENTRIES, *_EXTRA_ENTRIES)}


class UnknownObjectError(AdadexError, KeyError):
    """No registry object has the requested name; the message lists close names."""

    def __str__(self) -> str:  # KeyError would print the message in quotes
        return str(self.args[0]) if self.args else ""


def list_objects(split: str | None = None) -> list[ObjectEntry]:
    """Registry entries, in registry order; only those of ``split`` when given.

    Raises:
        ValueError: unknown split.
    """
    if split is None:
        return list(_ENTRIES)
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; splits: {', '.join(SPLITS)}")
    return [e for e in _ENTRIES if e.split == split]


def list_training_extras() -> list[ObjectEntry]:
    """The training-only objects of `TRAIN_EXTRA_SPLIT`, in registry order (not in `list_objects`)."""
    return list(_EXTRA_ENTRIES)


def get_object(name: str) -> ObjectModel:
    """Builds the registry object ``name`` (a fresh `ObjectModel` on each call).

    Raises:
        UnknownObjectError: (a KeyError) no such name; the message suggests close names.
    """
    entry = _BY_NAME.get(name)
    if entry is None:
        raise UnknownObjectError(_unknown_message(name))
    return entry.build()


def resolve_object(spec: str, *, scale: float = 1.0) -> ObjectModel:
    """An object from a registry name (``"mug_01"``) or a mesh file path (``"~/meshes/duck.obj"``).

    A spec that names a registry object is one; otherwise a spec that has a file extension, contains a
    path separator or exists on disk is loaded with `load_user_mesh`. ``scale`` multiplies the file's
    units (mesh files) or the registry object's size at constant density.

    Raises:
        UnknownObjectError: neither a registry name nor a path.
        MeshImportError: the file cannot be imported.
    """
    if spec in _BY_NAME:
        return get_object(spec).scaled(scale)
    path = Path(spec).expanduser()
    if path.suffix or os.sep in spec or "/" in spec or path.exists():
        return load_user_mesh(path, scale=scale)
    raise UnknownObjectError(
        _unknown_message(spec) + f"; or give a mesh file path ({', '.join(SUPPORTED_EXTENSIONS)})"
    )


def cache_dir() -> Path:
    """Root cache folder: ``$ADADEX_CACHE`` if set, else ``~/.cache/adadex_drake`` (not created here).

    Object models are written under ``cache_dir() / "objects"`` by `drake_model_path`.
    """
    override = os.environ.get(CACHE_ENV_VAR)
    return Path(override).expanduser() if override else Path.home() / ".cache" / "adadex_drake"


def drake_model_path(
    spec: str,
    *,
    scale: float = 1.0,
    collision: CollisionMode = "mesh",
    max_collision_faces: int | None = None,
    hydroelastic: bool | str = "rigid",
) -> tuple[ObjectModel, Path]:
    """Resolves ``spec`` and writes (or reuses) its Drake model under ``cache_dir() / "objects"``.

    Returns the model and the ``.sdf`` path to give ``Parser(plant).AddModels``.
    """
    model = resolve_object(spec, scale=scale)
    path = model.write_drake_model(
        cache_dir() / "objects",
        collision=collision,
        max_collision_faces=max_collision_faces,
        hydroelastic=hydroelastic,
    )
    return model, path


def _unknown_message(name: str) -> str:
    close = difflib.get_close_matches(name, list(_BY_NAME), n=5, cutoff=0.5)
    hint = f"; did you mean {', '.join(close)}?" if close else ""
    return f"unknown object {name!r}: the registry has {len(_BY_NAME)} objects, e.g. {DEFAULT_OBJECT}{hint}"
