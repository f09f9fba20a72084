"""Where a result came from: the checkout's git revision and the versions of the packages that made it.

One home for both, recorded by the data engine's shards, training runs, evaluations and RL runs.
Nothing here imports a heavy package: versions are read from the installed distributions' metadata.
"""

import platform
import subprocess
from importlib import metadata
from pathlib import Path

__all__ = ["DISTRIBUTIONS", "git_revision", "versions"]

DISTRIBUTIONS: tuple[str, ...] = ("drake", "torch", "numpy", "scipy", "trimesh", "open3d", "zarr", "safetensors",
                                  "diffusers", "matplotlib", "gymnasium", "stable-baselines3")
"""The distributions `versions` reports (None for one that is not installed)."""


def git_revision(mark_dirty: bool = False) -> str:
    """The package checkout's commit, read from the .git files (no git process; works in a worktree);
    "unknown" outside a checkout (an installed wheel). `mark_dirty`: append "-dirty" when tracked files
    differ from the commit (this one runs `git status`)."""
    rev = _head_commit()
    if mark_dirty and rev != "unknown":
        try:
            out = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                                 text=True, timeout=10, cwd=Path(__file__).resolve().parent)
            rev += "-dirty" if out.returncode == 0 and out.stdout.strip() else ""
        except (OSError, subprocess.SubprocessError):
            pass
    return rev


def _head_commit() -> str:
    here = Path(__file__).resolve()
    for d in here.parents:
        git = d / ".git"
        if git.is_file():  # a worktree / submodule: "gitdir: PATH"
            try:
                git = (d / git.read_text().split(":", 1)[1].strip()).resolve()
            except (OSError, IndexError):
                return "unknown"
        if git.is_dir():
            try:
                head = (git / "HEAD").read_text().strip()
                if not head.startswith("ref:"):
                    return head
                ref = head.split(":", 1)[1].strip()
                for base in (git, _common_dir(git)):
                    if (base / ref).is_file():
                        return (base / ref).read_text().strip()
                    packed = base / "packed-refs"
                    if packed.is_file():
                        for line in packed.read_text().splitlines():
                            if line.endswith(" " + ref):
                                return line.split()[0]
            except OSError:
                pass
            return "unknown"
    return "unknown"


def _common_dir(git: Path) -> Path:
    f = git / "commondir"
    try:
        return (git / f.read_text().strip()).resolve() if f.is_file() else git
    except OSError:
        return git


def versions() -> dict:
    """{"python": ..., distribution: version or None} for `DISTRIBUTIONS`."""
    out = {"python": platform.python_version()}
    for dist in DISTRIBUTIONS:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out
