"""Atomic file writes: a temporary file beside the target, fsynced, then `os.replace`d into place.

A reader never sees a half-written file, and a crash leaves the previous version (or nothing) behind.
Used by the data engine's reports, checkpoints, training state and the evaluation's results.
"""

import json
import os
import tempfile
from contextlib import contextmanager
from pathlib import Path


@contextmanager
def atomic_path(path):
    """Yields a temporary path next to `path`; on a clean exit it is fsynced, made 0644 (mkstemp makes
    0600; results are meant to be shared) and renamed onto `path`. On an exception it is deleted."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_bytes_atomic(path, data: bytes) -> Path:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text_atomic(path, text: str) -> Path:
    return write_bytes_atomic(path, text.encode())


def write_json_atomic(path, obj, **dump_kw) -> Path:
    return write_text_atomic(path, json.dumps(obj, **{"indent": 2, **dump_kw}) + "\n")


def save_figure_atomic(fig, path, dpi: int = 110) -> Path:
    """A matplotlib figure as PNG."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return Path(path)
