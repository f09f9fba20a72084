"""A grasp episode end to end over LCM between two processes agrees with the in-process simulation.

`python -m adadex_drake.hardware_sim` (the stand-in robot) and `python -m adadex_drake.simulate --hardware`
(the controller) talk UDP multicast inside a private network namespace whose only interface is loopback
(`unshare -n`), so nothing leaves the machine. Heuristic proposer, point contact; both paced at real
time (~25 s). Skipped, with the reason, where such a namespace cannot be made (not root, no `unshare`).
"""

import pytest

from adadex_drake.eval.lcm_roundtrip import (
    compare_with_in_process,
    parse_simulate_output,
    private_namespace_unavailable,
    run_two_process_episode,
)


def test_parse_simulate_output():
    text = ("stage timeline (s):\n    0.00  reach\n    1.34  approach\ntactile at the first pre-lift (pad):\n"
            "object rise 0.188 m, slip in hand during hold 0.04 cm\nresult: failure: planning: no target\n")
    out = parse_simulate_output(text)
    assert out["timeline"] == [("reach", 0.0), ("approach", 1.34)]
    assert out["object_rise"] == pytest.approx(0.188) and not out["success"]
    assert out["reason"] == "planning: no target"


def test_two_process_lcm_episode_agrees_with_the_in_process_simulation():
    reason = private_namespace_unavailable()
    if reason:
        pytest.skip(f"two-process LCM test needs a private network namespace: {reason}")
    lcm = run_two_process_episode(seed=0, method="heuristic", contact="point", timeout=240)
    assert lcm.returncode in (0, 1), lcm.controller_output + "\n--- robot ---\n" + lcm.robot_output
    cmp = compare_with_in_process(lcm, seed=0, method="heuristic", contact="point")
    assert cmp["in_process_success"] and cmp["lcm_success"], cmp
    assert cmp["same_stages"], (cmp["in_process_timeline"], cmp["lcm_timeline"])
    assert cmp["timeline_within_period"], cmp["max_timeline_error"]
    assert abs(cmp["in_process_rise"] - cmp["lcm_rise"]) < 0.02
