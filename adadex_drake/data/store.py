"""Reading and writing the zarr attempt store (schema in `adadex_drake.data.schema`).

Crash safety: a shard is written completely into a hidden temporary group beside its final place, with
`complete: True` as the last attribute, then moved into place with one `os.rename` (atomic on POSIX). A
killed writer leaves only a `.tmp-*` directory, which the next run deletes. On resume every finished shard
is validated (attrs, shapes, dtypes, and every chunk decoded); a truncated or corrupt shard is moved aside
to `STORE/corrupt/` (never deleted: nothing is lost) and collected again.
"""

import datetime
import json
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from adadex_drake.data.schema import FIELDS, SCHEMA_VERSION, SHARD_ATTRS, SchemaError, validate_rows
from adadex_drake.hand.spec import HAND_ID

# zstd level 3 with byte shuffle: the object cloud repeats across a shard's attempts, so it compresses to
# nearly nothing; floats of poses and forces compress ~2x.
_COMPRESSORS = (BloscCodec(cname="zstd", clevel=3, shuffle="shuffle"),)


def shard_name(object_name: str, shard_index: int) -> str:
    return f"{object_name}__{shard_index:04d}"


def _jsonable(value):
    """attrs must be JSON: numpy scalars and arrays become Python numbers and lists."""
    return json.loads(json.dumps(value, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))


class AttemptStore:
    """A store directory. `AttemptStore(path, create=True)` makes it if needed."""

    def __init__(self, path, *, create: bool = False, attrs: dict | None = None):
        self.path = Path(path)
        if not (self.path / "zarr.json").exists():
            if not create:
                raise FileNotFoundError(f"{self.path} is not an attempt store (no zarr.json); "
                                        "make one with `python -m adadex_drake.collect`")
            root = zarr.open_group(str(self.path), mode="w")
            root.attrs.update(_jsonable({"schema_version": SCHEMA_VERSION, "hand_id": HAND_ID,
                                         "created": datetime.datetime.now().isoformat(timespec="seconds"),
                                         **(attrs or {})}))
            zarr.open_group(str(self.path / "shards"), mode="w")
        root = zarr.open_group(str(self.path), mode="r")
        version = root.attrs.get("schema_version")
        if version != SCHEMA_VERSION:
            raise SchemaError(f"{self.path}: schema version {version}, this code reads {SCHEMA_VERSION}")
        if root.attrs.get("hand_id") != HAND_ID:
            raise SchemaError(f"{self.path}: recorded for hand {root.attrs.get('hand_id')!r}, not {HAND_ID!r}")
        self.attrs = dict(root.attrs)

    @property
    def shards_dir(self) -> Path:
        return self.path / "shards"

    # ---- writing ------------------------------------------------------------------------------------
    def write_shard(self, name: str, rows: dict[str, np.ndarray], attrs: dict) -> Path:
        """Writes one shard atomically. `rows` are stacked per-attempt arrays (see FIELDS)."""
        n = validate_rows(rows)
        final = self.shards_dir / name
        if final.exists():
            raise FileExistsError(f"shard {name} already exists in {self.path}")
        tmp = self.shards_dir / f".tmp-{name}-{uuid.uuid4().hex[:8]}"
        group = zarr.open_group(str(tmp), mode="w")
        for field, (shape, dtype, _) in FIELDS.items():
            full = (n, *shape)
            arr = group.create_array(field, shape=full, dtype=dtype, chunks=tuple(max(1, s) for s in full),
                                     compressors=_COMPRESSORS)
            if n:
                arr[...] = rows[field]
        group.attrs.update(_jsonable({**attrs, "schema_version": SCHEMA_VERSION, "num_attempts": n}))
        group.attrs["complete"] = True  # last: a shard without it was interrupted
        _fsync_tree(tmp)
        os.rename(tmp, final)
        return final

    def clean_temporaries(self) -> list[str]:
        """Deletes leftovers of interrupted writes; returns their names."""
        removed = []
        for p in self.shards_dir.glob(".tmp-*"):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p.name)
        return removed

    # ---- reading ------------------------------------------------------------------------------------
    def shard_names(self) -> list[str]:
        return sorted(p.name for p in self.shards_dir.iterdir() if p.is_dir() and not p.name.startswith("."))

    def validate_shard(self, name: str) -> dict:
        """Returns the shard's attrs if it is complete and readable; raises SchemaError otherwise."""
        path = self.shards_dir / name
        try:
            group = zarr.open_group(str(path), mode="r")
            attrs = dict(group.attrs)
        except Exception as e:  # unreadable metadata: a truncated or foreign directory
            raise SchemaError(f"shard {name}: unreadable group ({e})") from e
        if attrs.get("complete") is not True:
            raise SchemaError(f"shard {name}: not marked complete (interrupted write)")
        missing = [a for a in SHARD_ATTRS if a not in attrs]
        if missing:
            raise SchemaError(f"shard {name}: missing attrs {missing}")
        if attrs["schema_version"] != SCHEMA_VERSION:
            raise SchemaError(f"shard {name}: schema version {attrs['schema_version']}")
        n = attrs["num_attempts"]
        for field, (shape, dtype, _) in FIELDS.items():
            try:
                arr = group[field]
                if tuple(arr.shape) != (n, *shape) or arr.dtype != np.dtype(dtype):
                    raise SchemaError(f"shard {name}: field {field} is {arr.shape} {arr.dtype}, "
                                      f"expected {(n, *shape)} {dtype}")
                np.asarray(arr[...])  # decode every chunk: catches truncated or corrupt chunk files
            except SchemaError:
                raise
            except Exception as e:
                raise SchemaError(f"shard {name}: field {field} unreadable ({type(e).__name__}: {e})") from e
        if len(attrs["reasons"]) != n:
            raise SchemaError(f"shard {name}: {len(attrs['reasons'])} reasons for {n} attempts")
        return attrs

    def quarantine(self, name: str) -> Path:
        """Moves a bad shard to STORE/corrupt/ so it can be redone; returns where it went."""
        dest_dir = self.path / "corrupt"
        dest_dir.mkdir(exist_ok=True)
        dest = dest_dir / f"{name}.{datetime.datetime.now().strftime('%Y%m%dT%H%M%S')}.{uuid.uuid4().hex[:4]}"
        os.rename(self.shards_dir / name, dest)
        return dest

    def finished_shards(self, *, repair: bool = True, log=print) -> dict[str, dict]:
        """Valid shards by name (attrs). With `repair`, temporaries are deleted and bad shards quarantined."""
        if repair:
            for t in self.clean_temporaries():
                log(f"removed interrupted write {t}")
        done = {}
        for name in self.shard_names():
            try:
                done[name] = self.validate_shard(name)
            except SchemaError as e:
                if not repair:
                    raise
                log(f"{e}; moved to {self.quarantine(name)} and will be collected again")
        return done

    def read_shard(self, name: str) -> tuple[dict[str, np.ndarray], dict]:
        group = zarr.open_group(str(self.shards_dir / name), mode="r")
        return {f: np.asarray(group[f][...]) for f in FIELDS}, dict(group.attrs)

    def read_all(self, fields=None) -> tuple[dict[str, np.ndarray], list[dict]]:
        """Concatenates every valid shard. Returns (rows, per-attempt metadata dicts: object, category,
        split, shard, row)."""
        fields = list(fields or FIELDS)
        parts = {f: [] for f in fields}
        meta = []
        for name, attrs in self.finished_shards(repair=False).items():
            group = zarr.open_group(str(self.shards_dir / name), mode="r")
            for f in fields:
                parts[f].append(np.asarray(group[f][...]))
            for i in range(attrs["num_attempts"]):
                meta.append({"object": attrs["object"], "category": attrs["category"], "split": attrs["split"],
                             "shard": name, "row": i})
        rows = {f: (np.concatenate(v) if v else np.zeros((0, *FIELDS[f][0]), FIELDS[f][1]))
                for f, v in parts.items()}
        return rows, meta


def _fsync_tree(path: Path) -> None:
    """Flushes a freshly written directory tree so the rename publishes durable data."""
    for root, _, files in os.walk(path):
        for f in files:
            fd = os.open(os.path.join(root, f), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
