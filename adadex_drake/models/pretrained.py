"""The shipped default weights (`adadex_drake/assets/weights/`) and loading a trained set from a run folder.

A weights folder holds one checkpoint per model: `cmap`, `pose`, `classifier`, `adapter` (each a
`.safetensors` + `.json` pair written by `adadex_drake.models.checkpoints.save_checkpoint`), and a
`TRAINING.md` saying how they were made; the DexDiffuser baselines add `diffuser`, `diffuser_evaluator`
and `diffuser_evaluator_vt` (`export_weights(run, names=DIFFUSER_NAMES)`).
`python -m adadex_drake.train all ... --out runs/NAME` writes `runs/NAME/<model>/best.*`;
`load_models("runs/NAME")` reads either layout.
"""

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from adadex_drake.data.schema import NUM_OBJECT_POINTS
from adadex_drake.models import diffuser  # noqa: F401 (registers the DexDiffuser baselines' kinds)
from adadex_drake.models.checkpoints import CheckpointError, load_checkpoint

KINDS = {"cmap": "contact_map", "grasp_cmap": "contact_map",
         "pose": "pose_generator", "classifier": "classifier", "adapter": "adapter",
         # The DexDiffuser baselines (`adadex_drake.models.diffuser`; methods diffuser, diffuser-vt):
         "diffuser": "diffuser", "diffuser_evaluator": "diffuser_evaluator",
         "diffuser_evaluator_vt": "diffuser_evaluator"}


DIFFUSER_NAMES = ("diffuser", "diffuser_evaluator", "diffuser_evaluator_vt")


def shipped_weights_dir() -> Path:
    return Path(str(resources.files("adadex_drake") / "assets" / "weights"))


@dataclass
class GraspModels:
    contact_map: object
    pose: object
    classifier: object
    adapter: object


def _checkpoint(folder: Path, name: str) -> Path:
    flat = folder / f"{name}.json"
    if flat.exists():
        return flat
    run = folder / name / "best.json"
    if run.exists():
        return run
    raise CheckpointError(f"no '{name}' checkpoint in {folder} (looked for {flat} and {run}); train one with "
                          f"`python -m adadex_drake.train {name} --data STORE --out RUN`")


def load_models(folder=None, *, names=("cmap", "pose", "classifier", "adapter")) -> GraspModels:
    """Loads the four models (or `names` of them; the others are None) from `folder` (default: shipped)."""
    folder = Path(folder) if folder else shipped_weights_dir()
    loaded = {}
    for name in names:
        path = _checkpoint(folder, name)
        loaded[name] = load_checkpoint(path, expected_kind=KINDS[name], num_points=NUM_OBJECT_POINTS)
    return GraspModels(contact_map=loaded.get("cmap"), pose=loaded.get("pose"),
                       classifier=loaded.get("classifier"), adapter=loaded.get("adapter"))


def export_weights(run_dir, out_dir=None, *, names=("cmap", "pose", "classifier", "adapter")) -> list[Path]:
    """Copies a training run's best checkpoints to a flat weights folder (default: the shipped one),
    re-saved so each JSON names its own weights file; training info and metrics are kept."""
    from adadex_drake.models.checkpoints import save_checkpoint

    run_dir = Path(run_dir)
    out_dir = Path(out_dir) if out_dir else shipped_weights_dir()
    written = []
    for name in names:
        model = load_checkpoint(_checkpoint(run_dir, name), expected_kind=KINDS[name])
        meta = model.checkpoint_meta
        written.append(save_checkpoint(model, out_dir / name, config={**meta.get("training", {}),
                                                                      "exported_from": str(run_dir / name)},
                                       metrics=meta.get("metrics", {})))
    return written


def load_grasp_contact_map(path=None):
    """The grasp-conditioned contact map (`train grasp_cmap`) at `path` (a checkpoint file or prefix, a run
    folder or a weights folder; default: the shipped one), in eval mode. CheckpointError when it is missing
    or is not grasp-conditioned."""
    path = Path(path) if path else shipped_weights_dir()
    if path.is_dir():
        path = _checkpoint(path, "grasp_cmap")
    model = load_checkpoint(path, expected_kind=KINDS["grasp_cmap"], num_points=NUM_OBJECT_POINTS)
    if not getattr(model, "condition_on_grasp", False):
        raise CheckpointError(f"{path}: not a grasp-conditioned contact map (train one with "
                              "`python -m adadex_drake.train grasp_cmap`)")
    return model.eval()

