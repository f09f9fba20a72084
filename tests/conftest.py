"""Test markers (select with `-m`, e.g. `python -m pytest -q tests -m "not slow"` for a quick pass).

- slow: runs a full grasp episode, a training run or a data collection (seconds to a minute each).
- subprocess: starts the package's CLIs in child processes (`python -m adadex_drake.*`).
- netns: needs a private network namespace with loopback only (`unshare -rn`); none in the suite today (the
  two-process LCM round trip is a benchmark, `benchmarks/hardware_roundtrip.py`; tests use `memq://`).

The whole suite (`python -m pytest -q tests`, the README's command) runs every test.
"""


def pytest_configure(config):
    for name, what in (("slow", "runs a full grasp episode, a training run or a data collection"),
                       ("subprocess", "starts the package's CLIs in child processes"),
                       ("netns", "needs a private network namespace with loopback only")):
        config.addinivalue_line("markers", f"{name}: {what}")
