"""Training of the four learned models (`python -m adadex_drake.train`).

- `tasks`: per model, its data, statistics, batch preparation, validation metrics and trivial references;
  `TrainConfig` (one model's run) and the paper's defaults (`DEFAULTS`).
- `loop`: `train(cfg)`, the shared epoch loop with checkpoints, metrics.csv, curves, resume and summary.
- `ablations`: the ablation table (`ABLATIONS`) and run folder names.
- `metrics`: IoU, state errors, pair distance, curve and reliability plots.
- `errors`: `TrainingError`, `DataError`, `RunMismatchError`.
"""

from adadex_drake.training.errors import DataError, RunMismatchError, TrainingError

__all__ = ["DataError", "RunMismatchError", "TrainingError"]
