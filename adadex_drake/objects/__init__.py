"""Object library: procedural categories, mesh import and repair, the split registry, Drake export.

Quick use::

    from adadex_drake.objects import get_object, cache_dir
    model = get_object("mug_01")                       # ObjectModel, frame O at the COM, z up
    sdf = model.write_drake_model(cache_dir() / "objects", collision="convex_decomposition")
    Parser(plant).AddModels(str(sdf))                  # body: body_name("mug_01")

See ``docs/objects.md`` for the frames, the splits and the contact-geometry choices.
"""

from adadex_drake.objects.drake_export import (
    COLLISION_MODES,
    CollisionMode,
    ConvexDecompositionError,
    ConvexDecompositionSettings,
    MissingDependencyError,
    body_name,
)
from adadex_drake.objects.mesh_import import SUPPORTED_EXTENSIONS, MeshImportError, load_user_mesh
from adadex_drake.objects.object_model import (
    DEFAULT_FRICTION,
    DEFAULT_MAX_COLLISION_FACES,
    SPLIT_NAMES,
    TRAIN_EXTRA_SPLIT,
    ObjectModel,
)
from adadex_drake.objects.procedural import CATEGORIES, MASS_RANGE, CategorySpec, make_object
from adadex_drake.objects.registry import (
    DEFAULT_OBJECT,
    HELDOUT_CATEGORIES,
    SPLITS,
    TRAIN_CATEGORIES,
    ObjectEntry,
    UnknownObjectError,
    cache_dir,
    drake_model_path,
    get_object,
    list_objects,
    list_training_extras,
    resolve_object,
)

__all__ = [
    "CATEGORIES",
    "COLLISION_MODES",
    "DEFAULT_FRICTION",
    "DEFAULT_MAX_COLLISION_FACES",
    "DEFAULT_OBJECT",
    "HELDOUT_CATEGORIES",
    "MASS_RANGE",
    "SPLITS",
    "SPLIT_NAMES",
    "SUPPORTED_EXTENSIONS",
    "TRAIN_CATEGORIES",
    "TRAIN_EXTRA_SPLIT",
    "CategorySpec",
    "CollisionMode",
    "ConvexDecompositionError",
    "ConvexDecompositionSettings",
    "MeshImportError",
    "MissingDependencyError",
    "ObjectEntry",
    "ObjectModel",
    "UnknownObjectError",
    "body_name",
    "cache_dir",
    "drake_model_path",
    "get_object",
    "list_objects",
    "list_training_extras",
    "load_user_mesh",
    "make_object",
    "resolve_object",
]
