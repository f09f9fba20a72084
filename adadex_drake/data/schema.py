"""The grasp-attempt store's schema, version 1 (documented in docs/data.md).

A store is a zarr v3 directory:

    STORE/zarr.json                      root group; attrs: schema_version, hand_id, created, command
    STORE/shards/<object>__<k>/          one shard = one object placement and its attempts (atomic unit)
    STORE/pairs/<metric>/                adaptation pairs, built from the shards (metric: combined|se3|joints)

Every shard holds `num_attempts` rows of the per-attempt fields below (first axis = attempt), all in one
chunk, plus these attrs: `complete` (True, written last), `schema_version`, `object`, `category`, `split`,
`contact`, `shard_index`, `shard_seed`, `num_attempts`, `num_unreachable`, `reasons` (free text per
attempt), `p_WC` (record frame origin in world, m), `X_CO_rest` (true object pose in C at rest, [p, q wxyz]),
`config`, `versions`, `git_revision`, `wall_time`.

Frames: everything is in the object-centric frame C of `adadex_drake.data.executor` (origin at the
perceived cloud's centroid, axes parallel to the world, z up), metres, radians, newtons.
"""

import numpy as np

from adadex_drake.errors import AdadexError

SCHEMA_VERSION = 1

NUM_OBJECT_POINTS = 1024  # N, the station's PointCloudConfig.num_points
NUM_HAND_POINTS = 512  # M, systems.hand_point_cloud.DEFAULT_NUM_POINTS

# Candidate sources (`source` field).
# "learned": the shipped (or a given) contact-map + pose generator's grasp, i.e. the closed loop's own
# first grasp: on-policy data for the classifier and the adapter.
SOURCES = {"synthesis": 0, "heuristic": 1, "perturbation": 2, "rl": 3, "learned": 4}
SOURCE_NAMES = {v: k for k, v in SOURCES.items()}

# name -> (per-attempt shape, dtype, description)
FIELDS: dict[str, tuple[tuple, str, str]] = {
    "object_cloud": ((NUM_OBJECT_POINTS, 6), "float32", "P_obj: x y z (C, m) r g b (0..1), seen at rest"),
    "p_vt": ((NUM_OBJECT_POINTS, 13), "float32", "P_vt at pre-lift: x y z r g b k c1..c6"),
    "contact_map": ((NUM_OBJECT_POINTS,), "uint8", "M: pad id 1..6 touching near each point, 0 none"),
    "hand_cloud": ((NUM_HAND_POINTS, 4), "float32", "hand surface at pre-lift: x y z (C, m), part id 1..6"),
    "state": ((29,), "float64", "measured hand state s at pre-lift: p (C, m), q wxyz, j (rad)"),
    "target": ((29,), "float64", "commanded grasp s_g (C)"),
    "force": ((6,), "float32", "pad normal force magnitude at pre-lift, N, pads 1..6"),
    "intensity": ((6,), "float32", "pad intensity c in [0, 1] at pre-lift"),
    "in_contact": ((6,), "uint8", "pad contact flag at pre-lift"),
    "contact_points": ((6, 3), "float32", "pad contact centroid (C, m), NaN without contact"),
    "X_CO": ((7,), "float64", "true object pose in C at pre-lift [p, q wxyz]"),
    "success": ((), "bool", "label y: lifted 80% of 0.2 m and held without slip"),
    "outcome": ((), "int8", "data.executor.OUTCOME_CODES"),
    "object_rise": ((), "float32", "m"),
    "slip": ((), "float32", "m, object in palm frame during the hold (inf if never held)"),
    "slip_angle": ((), "float32", "rad"),
    "sim_time": ((), "float32", "s simulated"),
    "wall_time": ((), "float32", "s wall clock"),
    "source": ((), "uint8", "SOURCES"),
    "parent": ((), "int32", "row of the successful attempt a perturbation came from, -1 for none"),
    "attempt_seed": ((), "int64", "seed of the attempt's randomness"),
}

SHARD_ATTRS = ("complete", "schema_version", "object", "category", "split", "contact", "shard_index",
               "shard_seed", "num_attempts", "num_unreachable", "reasons", "p_WC", "X_CO_rest")


class SchemaError(AdadexError, ValueError):
    """A shard or store that does not match the schema (truncated, corrupt, or another version)."""


def validate_rows(rows: dict[str, np.ndarray]) -> int:
    """Checks a dict of stacked per-attempt arrays against FIELDS; returns the number of attempts."""
    missing = set(FIELDS) - set(rows)
    if missing:
        raise SchemaError(f"missing fields {sorted(missing)}")
    n = None
    for name, (shape, dtype, _) in FIELDS.items():
        a = rows[name]
        if a.dtype != np.dtype(dtype):
            raise SchemaError(f"field {name}: dtype {a.dtype}, schema says {dtype}")
        if tuple(a.shape[1:]) != shape:
            raise SchemaError(f"field {name}: per-attempt shape {tuple(a.shape[1:])}, schema says {shape}")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise SchemaError(f"field {name}: {a.shape[0]} rows, other fields have {n}")
    return int(n or 0)
