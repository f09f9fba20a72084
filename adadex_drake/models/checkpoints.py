"""Model checkpoints: ``<name>.safetensors`` (weights and stats buffers) + ``<name>.json`` (everything else).

The JSON holds: ``schema_version``, ``kind`` (the model class's KIND), ``hand_id``, ``num_points``,
``feature_layout`` (column names of each input, e.g. the P_vt columns), ``model_config`` (constructor keyword
arguments: rebuilding needs no code-side defaults), ``normalization`` (dataset statistics, also in the
weights), ``metrics``, ``training`` (the caller's training config / info), ``tensors`` (name -> shape, dtype),
``weights_file`` and ``weights_sha256`` (so a JSON is never paired with other weights), ``created``.

Both files are written atomically (a temporary file in the same folder, then `os.replace`), weights first.
`load_checkpoint` rebuilds the model from the JSON and raises `CheckpointError` with a readable reason on
any mismatch: missing or unreadable files, schema version, kind, hand id, point count, feature layout,
weights hash, tensor names or shapes.
"""

from __future__ import annotations

import datetime
import hashlib
import json
import os
from pathlib import Path

import torch
from safetensors.torch import load_file, save_file

from adadex_drake.atomic_io import atomic_path, json_safe
from adadex_drake.errors import AdadexError
from adadex_drake.hand.spec import HAND_ID
from adadex_drake.models import adapter, classifier, contact_map, image_classifier, pose_generator  # noqa: F401
from adadex_drake.models.common import MODEL_REGISTRY, GraspModel

__all__ = ["SCHEMA_VERSION", "CheckpointError", "checkpoint_paths", "load_checkpoint", "read_checkpoint_meta",
           "save_checkpoint"]

SCHEMA_VERSION = 1


class CheckpointError(AdadexError, RuntimeError):
    """A checkpoint is missing, corrupt or does not match what the caller expects."""


def checkpoint_paths(path_dir_or_prefix: str | os.PathLike, kind: str | None = None) -> tuple[Path, Path]:
    """(weights, json) paths: ``dir/<kind>.*`` for a folder, else ``<prefix>.*`` (a ``.json`` or
    ``.safetensors`` suffix on the prefix is dropped)."""
    p = Path(path_dir_or_prefix)
    if p.is_dir() or str(path_dir_or_prefix).endswith(("/", os.sep)):
        if kind is None:
            raise CheckpointError(f"{p} is a folder: say which model kind to find in it (expected_kind=...)")
        p = p / kind
    if p.suffix in (".json", ".safetensors"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _atomic_write(path: Path, write) -> None:
    """`write(tmp_path)` then publish atomically (adadex_drake.atomic_io)."""
    with atomic_path(path) as tmp:
        write(str(tmp))


def save_checkpoint(model: GraspModel, path_dir_or_prefix: str | os.PathLike, config: dict | None = None,
                    metrics: dict | None = None) -> Path:
    """Writes ``<name>.safetensors`` and ``<name>.json``; returns the JSON path.

    Args:
      model: a registered `GraspModel`.
      path_dir_or_prefix: a folder (files named after ``model.KIND``) or a path prefix.
      config: training configuration / info recorded under ``training`` (any JSON-able dict).
      metrics: evaluation metrics recorded under ``metrics``.
    """
    if model.KIND not in MODEL_REGISTRY:
        raise CheckpointError(f"model kind {model.KIND!r} is not registered; cannot save it")
    st_path, json_path = checkpoint_paths(path_dir_or_prefix, model.KIND)
    st_path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().clone().contiguous() for k, v in model.state_dict().items()}
    _atomic_write(st_path, lambda tmp: save_file(tensors, tmp, metadata={"kind": model.KIND,
                                                                          "hand_id": model.hand_id}))
    meta = {
        "schema_version": SCHEMA_VERSION,
        "kind": model.KIND,
        "hand_id": model.hand_id,
        "num_points": model.num_points,
        "feature_layout": model.feature_layout(),
        "model_config": model.config,
        "normalization": model.normalization(),
        "metrics": metrics or {},
        "training": config or {},
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")}
                    for k, v in tensors.items()},
        "weights_file": st_path.name,
        "weights_sha256": _sha256(st_path),
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "torch_version": torch.__version__,
    }
    text = json.dumps(json_safe(meta), indent=2, allow_nan=False)
    _atomic_write(json_path, lambda tmp: Path(tmp).write_text(text + "\n"))
    return json_path


def read_checkpoint_meta(path: str | os.PathLike, *, expected_kind: str | None = None) -> dict:
    """The checkpoint's JSON as a dict (no weights read)."""
    _, json_path = checkpoint_paths(path, expected_kind)
    if not json_path.is_file():
        raise CheckpointError(f"checkpoint metadata {json_path} does not exist")
    try:
        return json.loads(json_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"checkpoint metadata {json_path} is unreadable: {e}") from e


def load_checkpoint(path: str | os.PathLike, *, expected_kind: str | None = None, hand_id: str | None = HAND_ID,
                    num_points: int | None = None, feature_layout: dict[str, list[str]] | None = None,
                    map_location: str | torch.device = "cpu") -> GraspModel:
    """Rebuilds a model from a checkpoint and checks it is the one the caller expects.

    Args:
      path: the folder (with ``expected_kind``), the prefix, or either file of the checkpoint.
      expected_kind: e.g. "classifier"; None accepts any kind.
      hand_id: the hand the caller runs (default: the built-in ShadowHand's); None skips the check.
      num_points: the cloud size the caller feeds; None skips the check.
      feature_layout: input name -> column names the caller provides; only the names given are compared.
      map_location: device of the loaded tensors.

    Returns:
      The model in eval mode; its JSON is in ``model.checkpoint_meta``.

    Raises:
      CheckpointError: see the module docstring.
    """
    st_path, json_path = checkpoint_paths(path, expected_kind)
    meta = read_checkpoint_meta(json_path)
    where = f"checkpoint {json_path}"
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise CheckpointError(f"{where} has schema version {meta.get('schema_version')!r}; this code reads "
                              f"version {SCHEMA_VERSION}")
    kind = meta.get("kind")
    if expected_kind is not None and kind != expected_kind:
        raise CheckpointError(f"{where} holds a {kind!r} model, expected {expected_kind!r}")
    if kind not in MODEL_REGISTRY:
        raise CheckpointError(f"{where} holds unknown model kind {kind!r}; known: {sorted(MODEL_REGISTRY)}")
    if hand_id is not None and meta.get("hand_id") != hand_id:
        raise CheckpointError(f"{where} was trained for hand {meta.get('hand_id')!r}, not {hand_id!r}")
    if num_points is not None and meta.get("num_points") != num_points:
        raise CheckpointError(f"{where} was trained on {meta.get('num_points')}-point clouds, not {num_points}")
    saved_layout = meta.get("feature_layout", {})
    for name, cols in (feature_layout or {}).items():
        if name not in saved_layout:
            raise CheckpointError(f"{where} has no input {name!r} (inputs: {sorted(saved_layout)})")
        if list(saved_layout[name]) != list(cols):
            raise CheckpointError(f"{where}: input {name!r} has columns {saved_layout[name]}, the caller "
                                  f"provides {list(cols)}")
    if not st_path.is_file():
        raise CheckpointError(f"{where}: weights file {st_path} does not exist")
    digest = _sha256(st_path)
    if meta.get("weights_sha256") not in (None, digest):
        raise CheckpointError(f"{where}: weights file {st_path} does not match the metadata (sha256 differs); "
                              "the two files come from different saves")
    try:
        model = MODEL_REGISTRY[kind](**meta["model_config"])
    except (TypeError, ValueError, KeyError) as e:
        raise CheckpointError(f"{where}: cannot rebuild the {kind!r} model from its config: {e}") from e
    if model.feature_layout() != saved_layout:
        raise CheckpointError(f"{where}: the rebuilt model reads {model.feature_layout()}, the metadata says "
                              f"{saved_layout}")
    try:
        tensors = load_file(str(st_path), device=str(map_location))
    except Exception as e:  # safetensors raises its own error types for corrupt files
        raise CheckpointError(f"{where}: weights file {st_path} is unreadable: {e}") from e
    expected = model.state_dict()
    missing = sorted(set(expected) - set(tensors))
    unexpected = sorted(set(tensors) - set(expected))
    shapes = [f"{k}: file {tuple(tensors[k].shape)} vs model {tuple(v.shape)}" for k, v in expected.items()
              if k in tensors and tuple(tensors[k].shape) != tuple(v.shape)]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing tensors {missing[:5]}{'...' if len(missing) > 5 else ''}")
        if unexpected:
            parts.append(f"unexpected tensors {unexpected[:5]}{'...' if len(unexpected) > 5 else ''}")
        if shapes:
            parts.append("shape mismatch " + "; ".join(shapes[:5]))
        raise CheckpointError(f"{where}: weights do not fit the {kind!r} model: " + ", ".join(parts))
    model.load_state_dict(tensors, strict=True)
    model.to(map_location).eval()
    model.__dict__["checkpoint_meta"] = meta
    return model
