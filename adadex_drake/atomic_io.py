"""Atomic file writes: a temporary file beside the target, fsynced, then `os.replace`d into place.

A reader never sees a half-written file, and a crash leaves the previous version (or nothing) behind.
Used by the data engine's reports, checkpoints, training state and the evaluation's results. JSON is
written strict (`json_safe`: NaN and infinities become null, numpy and torch values plain Python).
"""

import json
import math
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


def json_safe(x):
    """Plain, strict-JSON data from `x`, recursively: NaN / inf -> None, tuples -> lists, dict keys -> str,
    numpy arrays and scalars and torch tensors -> Python numbers and lists, str subclasses -> str."""
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    if hasattr(x, "detach"):  # a torch tensor (torch is not imported here)
        x = x.detach().cpu()
    if hasattr(x, "tolist") and not isinstance(x, (str, bytes)):  # numpy / torch arrays and scalars
        return json_safe(x.tolist())
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, str) and type(x) is not str:  # e.g. torch's TorchVersion
        return str(x)
    return x


def write_json_atomic(path, obj, **dump_kw) -> Path:
    """`obj` through `json_safe` as indented, strict JSON (dump_kw: more `json.dumps` options)."""
    text = json.dumps(json_safe(obj), **{"indent": 2, **dump_kw, "allow_nan": False})
    return write_text_atomic(path, text + "\n")


def save_figure_atomic(fig, path, dpi: int = 110) -> Path:
    """A matplotlib figure as PNG."""
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return Path(path)
