"""Golden test: `python -m adadex_drake.simulate` with no arguments (the README's first command: box_00,
hydroelastic contact, seed 0, the adadexgrasp method with the shipped weights) prints what
`tests/golden/simulate_default.txt` holds: the same first grasp, stage times, classifier y_k, tactile
reading and outcome. Regenerate the file (and the README's copy) when a change is meant to alter them:

    python -m adadex_drake.simulate | grep -v '^simulated ' > tests/golden/simulate_default.txt
"""

import re
import subprocess
import sys
from pathlib import Path

import pytest

from adadex_drake.eval.lcm_roundtrip import parse_simulate_output

ROOT = Path(__file__).resolve().parents[1]
GOLDEN = ROOT / "tests" / "golden" / "simulate_default.txt"


def _numbers(line: str) -> list[float]:
    return [float(x) for x in re.findall(r"-?\d+\.\d+", line)]


@pytest.mark.slow
@pytest.mark.subprocess
def test_simulate_default_run_prints_the_golden_episode():
    proc = subprocess.run([sys.executable, "-m", "adadex_drake.simulate"], capture_output=True, text=True,
                          timeout=1800, cwd=ROOT)  # a hang guard, not a time limit
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = [line for line in proc.stdout.splitlines() if not line.startswith("simulated ")]
    want = GOLDEN.read_text().splitlines()
    assert len(got) == len(want), "\n".join(got)
    run, golden = parse_simulate_output(proc.stdout), parse_simulate_output(GOLDEN.read_text())
    assert run["success"] and run["timeline"] == golden["timeline"]  # stage starts: multiples of the 10 ms period
    for g, w in zip(got, want):
        if g.startswith(("closed loop:", "    ", "  palm", "object rise", "first grasp:")):
            # numbers with a tolerance (y_k 0.02, forces 0.5 N, rise and slip 5 mm, the map score 0.05); words exact
            assert re.sub(r"-?\d+\.\d+", "#", g) == re.sub(r"-?\d+\.\d+", "#", w), (g, w)
            tol = 0.05 if g.startswith("first grasp") else 0.5 if " N " in g else 0.02
            assert all(abs(a - b) <= tol for a, b in zip(_numbers(g), _numbers(w))), (g, w)
        else:
            assert g == w
