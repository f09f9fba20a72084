"""Typed errors of the training code; the CLI (`adadex_drake.train`) turns them into one-line messages."""

from adadex_drake.errors import AdadexError


class TrainingError(AdadexError, RuntimeError):
    """Base class: a training run cannot start or continue; the message says why and what to do."""


class DataError(TrainingError):
    """The attempt store is missing, unreadable, or a split the model needs is empty."""


class RunMismatchError(TrainingError):
    """An existing run folder was made with other settings, so it cannot be resumed by this command."""
