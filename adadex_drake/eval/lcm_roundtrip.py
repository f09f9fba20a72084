"""A grasp episode over LCM between two processes, and its agreement with the in-process simulation.

`run_two_process_episode` starts `python -m adadex_drake.hardware_sim` (the stand-in robot) and
`python -m adadex_drake.simulate --hardware` (the controller) inside a private network namespace whose
only interface is loopback (`unshare -n`), talking UDP multicast there, so no packet can reach a real
network interface. `compare_with_in_process` runs the same scenario and seed in one process
(`eval.episode.run_episode`) and reports whether the outcomes agree. Used by
`benchmarks/hardware_roundtrip.py` (not a unit test: both processes are paced at real time, so
its agreement depends on the machine's load).

Needs Linux, root (or unprivileged user namespaces) and the `unshare` and `ip` tools;
`private_namespace_unavailable()` says why not when they are missing.
"""

import os
import re
import shlex
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

from adadex_drake.config.scenario import default_scenario_path

__all__ = ["LcmEpisode", "compare_with_in_process", "parse_simulate_output", "private_namespace_unavailable",
           "roundtrip_scenario_text", "run_two_process_episode"]

# Inside the private namespace only; `recv_buf_size` lets LCM take ~1.2 MB point clouds over udpm.
NAMESPACE_LCM_URL = "udpm://239.241.17.3:20317?ttl=0&recv_buf_size=4194304"
_NETNS_SETUP = "ip link set lo up && ip link set lo multicast on && ip route add 239.0.0.0/8 dev lo"


def private_namespace_unavailable() -> str:
    """'' if a private loopback-only network namespace can be made here, else the reason it cannot."""
    if not sys.platform.startswith("linux"):
        return f"private network namespaces need Linux (this is {sys.platform})"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"the `{tool}` tool is not installed"
    try:
        r = subprocess.run(["unshare", "-n", "sh", "-c", _NETNS_SETUP], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired) as e:
        return f"`unshare -n` failed to run: {e}"
    if r.returncode != 0:
        return f"`unshare -n` with loopback multicast set-up failed (needs root): {r.stderr.strip()}"
    return ""


def roundtrip_scenario_text(*, contact: str = "point", point_cloud_period: float = 60.0) -> str:
    """The shipped default scenario plus the hardware settings of the agreement test.

    point_cloud_period: the stand-in renders a camera frame in ~50-150 ms of CPU; on a 2-core machine
    shared by both processes that starves the real-time-paced controller. The grasp is planned from the
    first cloud (the frozen scene's, re-sent until the controller starts), so the test sets a period
    longer than the episode: no frame is rendered while the hand moves.
    """
    base = Path(default_scenario_path()).read_text()
    if re.search(r"^hardware:", base, flags=re.M):
        raise ValueError("default.yaml has a hardware: section; roundtrip_scenario_text appends its own")
    base = re.sub(r"^contact:.*$", f"contact: {contact}", base, flags=re.M)
    return base + f"\nhardware:\n  point_cloud_period: {point_cloud_period}\n"


@dataclass
class LcmEpisode:
    """The controller's reported outcome of a two-process episode."""

    returncode: int
    success: bool
    reason: str
    timeline: list  # [(stage, t_start (s, printed to 0.01 s))]
    object_rise: float
    controller_output: str
    robot_output: str
    extras: dict = field(default_factory=dict)


def parse_simulate_output(text: str) -> dict:
    """Timeline, rise and result from `python -m adadex_drake.simulate`'s stdout."""
    timeline, in_timeline = [], False
    for line in text.splitlines():
        if line.startswith("stage timeline"):
            in_timeline = True
            continue
        if in_timeline:
            m = re.match(r"^\s+(-?\d+\.\d+)\s+(\w+)\s*$", line)
            if m:
                timeline.append((m.group(2), float(m.group(1))))
                continue
            in_timeline = False
    m = re.search(r"^object rise (-?[\d.]+) m", text, flags=re.M)
    result = re.search(r"^result: (success|failure: .*)$", text, flags=re.M)
    return {"timeline": timeline, "object_rise": float(m.group(1)) if m else float("nan"),
            "success": bool(result) and result.group(1) == "success",
            "reason": "" if not result or result.group(1) == "success" else result.group(1)[len("failure: "):],
            "has_result": bool(result)}


def run_two_process_episode(*, seed: int = 0, method: str = "heuristic", contact: str = "point",
                            timeout: float = 300.0, scenario_text: str | None = None,
                            url: str = NAMESPACE_LCM_URL, max_sim_time: float = 20.0) -> LcmEpisode:
    """Runs the stand-in robot and the controller as two processes over udpm in a private namespace."""
    reason = private_namespace_unavailable()
    if reason:
        raise RuntimeError(f"cannot run the two-process episode: {reason}")
    with tempfile.TemporaryDirectory(prefix="adadex_lcm_") as tmp:
        tmp = Path(tmp)
        scenario = tmp / "scenario.yaml"
        scenario.write_text(scenario_text if scenario_text is not None else roundtrip_scenario_text(contact=contact))
        robot_log, ctrl_log = tmp / "robot.log", tmp / "controller.log"
        py = shlex.quote(sys.executable)
        common = (f"--scenario {shlex.quote(str(scenario))} --seed {seed} --contact {contact} "
                  f"--lcm-url {shlex.quote(url)}")
        script = (f"{_NETNS_SETUP} || exit 90; "
                  f"{py} -m adadex_drake.hardware_sim {common} > {robot_log} 2>&1 & "
                  f"{py} -m adadex_drake.simulate --hardware {common} --method {shlex.quote(method)} "
                  f"--max-sim-time {max_sim_time} > {ctrl_log} 2>&1; rc=$?; wait; exit $rc")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        try:
            proc = subprocess.run(["unshare", "-n", "sh", "-c", script], timeout=timeout, env=env,
                                  capture_output=True, text=True)
            rc = proc.returncode
        except subprocess.TimeoutExpired:
            rc = -1
        ctrl = ctrl_log.read_text() if ctrl_log.exists() else ""
        robot = robot_log.read_text() if robot_log.exists() else ""
    parsed = parse_simulate_output(ctrl)
    reason = parsed["reason"] if parsed["has_result"] else (
        f"no result from the controller (exit {rc}{', timed out' if rc == -1 else ''})")
    return LcmEpisode(returncode=rc, success=parsed["success"], reason=reason, timeline=parsed["timeline"],
                      object_rise=parsed["object_rise"], controller_output=ctrl, robot_output=robot)


def compare_with_in_process(lcm: LcmEpisode, *, seed: int = 0, method: str = "heuristic", contact: str = "point",
                            scenario_text: str | None = None, max_sim_time: float = 20.0) -> dict:
    """Runs the in-process episode of the same scenario and seed and compares it with `lcm`.

    Returns a dict: in_process_success, lcm_success, same_success, same_stages (the same stage sequence),
    max_timeline_error (s, over stages; the LCM times are printed to 0.01 s), command_period (s),
    timeline_within_period (max error <= one command period plus the 0.005 s print rounding),
    in_process_timeline, lcm_timeline, in_process_rise, lcm_rise.
    """
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.methods import MethodContext, build_method

    if scenario_text is None:
        scenario_text = roundtrip_scenario_text(contact=contact)
    base = load_scenario(data=scenario_text)
    scenario = base.for_trial(base.object, seed)
    parts = build_method(method, MethodContext(weights=None, seed=seed), scenario)
    pipeline = MakeGraspPipeline(scenario, proposer=parts.proposer, refinement=parts.refinement)
    ref = run_episode(scenario, pipeline=pipeline, max_sim_time=max_sim_time, log=lambda *a: None)
    stages_ref = [s for s, _ in ref.timeline]
    stages_lcm = [s for s, _ in lcm.timeline]
    same_stages = stages_ref == stages_lcm
    err = max((abs(a[1] - b[1]) for a, b in zip(ref.timeline, lcm.timeline)), default=float("nan")) \
        if same_stages else float("inf")
    period = scenario.hardware.command_period
    return {"in_process_success": ref.success, "in_process_reason": ref.reason, "lcm_success": lcm.success,
            "lcm_reason": lcm.reason, "same_success": ref.success == lcm.success, "same_stages": same_stages,
            "max_timeline_error": err, "command_period": period,
            "timeline_within_period": same_stages and err <= period + 0.005 + 1e-9,
            "in_process_timeline": ref.timeline, "lcm_timeline": lcm.timeline,
            "in_process_rise": ref.object_rise, "lcm_rise": lcm.object_rise}
