"""SIGINT / SIGTERM as a polled request to stop, not as an exception raised wherever the signal lands.

A Python signal handler that raises `KeyboardInterrupt` fires between any two bytecodes of the main thread:
inside a Drake callback, inside the environments' close, inside the `except` block that writes the
checkpoint. Where it lands decides the outcome, and a run of the test suite saw one in seven end killed by
SIGINT instead of with a checkpoint and exit status 130. Here the handler only records the signal; the
training loop asks `requested` at every environment step (`StopOnRequest`), returns from `learn`, writes
the checkpoint, closes the environments and raises `TrainingInterrupted`; the CLI turns that into exit
status 130 and only then restores the previous handlers.

A second signal while a stop is pending raises `KeyboardInterrupt` (an impatient user's hard stop).
"""

import signal
import threading

__all__ = ["StopRequest", "TrainingInterrupted"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)


class TrainingInterrupted(Exception):
    """Training stopped on request; the checkpoint of `steps` environment steps is written."""

    def __init__(self, steps: int, signum: int):
        super().__init__(f"interrupted by {signal.Signals(signum).name} at {steps} steps; checkpoint written")
        self.steps = steps
        self.signum = signum


class StopRequest:
    """Records SIGINT / SIGTERM while installed (a context manager; main thread only, else inert).

    `requested` is the first signal number received, or 0. SIGINT is caught even where the shell started
    the job with SIGINT ignored (a background job of a non-interactive shell), so `kill -INT` stops it too.
    """

    def __init__(self):
        self.requested = 0
        self._previous: dict | None = None

    def _handle(self, signum, frame):
        if self.requested:
            raise KeyboardInterrupt
        self.requested = signum

    def __enter__(self) -> "StopRequest":
        if threading.current_thread() is threading.main_thread():
            self._previous = {sig: signal.signal(sig, self._handle) for sig in _SIGNALS}
        return self

    def __exit__(self, *exc) -> None:
        if self._previous is not None:
            for sig, handler in self._previous.items():
                signal.signal(sig, handler)
            self._previous = None
