"""The RL path end to end on tiny settings: PPO updates on subprocess envs, resume, rollouts into the attempt
store (schema-valid, source rl), the train --source filter, and the ppo evaluation method."""

import csv
import dataclasses

import numpy as np
import pytest
import torch

from adadex_drake.data.dataset import GraspAttemptDataset, set_default_source
from adadex_drake.data.schema import FIELDS, SOURCES
from adadex_drake.data.store import AttemptStore
from adadex_drake.eval.methods import MethodContext, MethodError, check_method
from adadex_drake.rl.config import RLConfig, load_rl_config
from adadex_drake.rl.train import latest_checkpoint, train

torch.set_num_threads(1)

TINY = """
env: {objects: [box_00], episode_time: 0.5, views_per_object: 1}
ppo: {n_steps: 16, batch_size: 16, n_epochs: 2, net_arch: [32, 32]}
checkpoint_every: 32
final_eval_episodes: 2
stats_window: 10
"""


def _tiny() -> RLConfig:
    return load_rl_config(data=TINY)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """64 steps of PPO on 2 spawned subprocess envs (2 updates of 2 x 16 steps)."""
    out = tmp_path_factory.mktemp("rl") / "ppo_tiny"
    summary = train(_tiny(), out=out, steps=64, envs=2, seed=1, command="test", log=lambda *a: None)
    return out, summary


@pytest.mark.slow
def test_ppo_updates_write_checkpoints_logs_curve_and_summary(run):
    out, summary = run
    assert summary["steps"] >= 64 and (out / "final_model.zip").is_file()
    assert (out / "curve.png").stat().st_size > 0 and (out / "config.yaml").is_file()
    ckpt, steps = latest_checkpoint(out)
    assert ckpt is not None and steps >= 32
    with open(out / "logs" / "progress-0.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 and rows[-1]["time/total_timesteps"] == "64"
    assert float(rows[-1]["train/n_updates"]) >= 2  # PPO's gradient epochs ran
    assert summary["final_eval"]["episodes"] == 2 and 0.0 <= summary["final_eval"]["success_rate"] <= 1.0
    assert summary["versions"]["stable-baselines3"] and summary["seed"] == 1


def test_training_resumes_and_keeps_counting_steps(run, tmp_path):
    import shutil
    out = tmp_path / "run"  # a copy: the module's 64-step run stays as it was for the rollout tests
    shutil.copytree(run[0], out)
    again = train(_tiny(), out=out, steps=64, envs=1, seed=1, log=lambda *a: None)
    assert again["steps"] == 64  # a finished run is a no-op
    more = train(_tiny(), out=out, steps=96, envs=1, seed=1, log=lambda *a: None)
    assert more["steps"] == 96
    assert (out / "logs" / "progress-64.csv").is_file()
    with pytest.raises(ValueError, match="seed"):
        train(_tiny(), out=out, steps=128, envs=1, seed=2, log=lambda *a: None)


@pytest.fixture(scope="module")
def rl_store(run, tmp_path_factory):
    from adadex_drake.rl.rollout import rollout_to_store
    out, _ = run
    store = tmp_path_factory.mktemp("store") / "rl.zarr"
    totals = rollout_to_store(out, store, episodes=3, episodes_per_shard=3, seed=0, log=lambda *a: None)
    assert totals["shards"] == 1 and totals["attempts"] == 3
    return store


def test_rollouts_land_in_the_store_with_the_schema(run, rl_store):
    from adadex_drake.rl.rollout import rollout_to_store
    store = AttemptStore(rl_store)
    shards = store.finished_shards(repair=False)  # validates attrs, shapes, dtypes, every chunk
    assert list(shards) == ["box_00__rl0000"]
    rows, attrs = store.read_shard("box_00__rl0000")
    assert attrs["num_attempts"] == 3 and attrs["split"] == "seen" and attrs["policy"]
    assert (rows["source"] == SOURCES["rl"]).all() and (rows["parent"] == -1).all()
    for f, (shape, dtype, _) in FIELDS.items():
        assert rows[f].shape == (3, *shape) and rows[f].dtype == np.dtype(dtype)
    # Frame C: the object cloud is centred on its centroid, the hand starts within reach of it.
    assert np.abs(rows["object_cloud"][:, :, :3].mean(axis=1)).max() < 1e-5
    assert np.linalg.norm(rows["state"][:, :3], axis=1).max() < 0.3
    assert len(set(map(tuple, rows["target"].round(6)))) == 3  # perturbed goals: three different targets
    assert (rl_store / "pairs" / "combined" / "zarr.json").is_file()  # adaptation pairs rebuilt
    # Resuming finds the shard done and records nothing twice.
    again = rollout_to_store(run[0], rl_store, episodes=3, episodes_per_shard=3, seed=0, log=lambda *a: None)
    assert again == {"shards": 0, "attempts": 0, "successes": 0, "skipped": 1}


def test_train_source_filter_selects_rl_or_synthesis_records(rl_store, tmp_path):
    from adadex_drake.train import main
    store = AttemptStore(rl_store)
    rows, attrs = store.read_shard("box_00__rl0000")
    # A shard of the data engine's records on another object: heuristic, synthesis, perturbation.
    synth = {k: v.copy() for k, v in rows.items()}
    synth["source"][:] = [SOURCES["heuristic"], SOURCES["synthesis"], SOURCES["perturbation"]]
    store.write_shard("box_01__0000", synth, {**attrs, "object": "box_01"})
    n = {s: len(GraspAttemptDataset(store, "all", source=s)) for s in ("rl", "synthesis", "both")}
    assert n == {"rl": 3, "synthesis": 3, "both": 6}
    previous = set_default_source("rl")
    try:
        ds = GraspAttemptDataset(store, "all")
        assert len(ds) == 3
    finally:
        set_default_source(previous)
    # The train CLI passes --source to the datasets: a store without RL records is refused by name.
    only_synth = AttemptStore(tmp_path / "synth.zarr", create=True)
    only_synth.write_shard("box_01__0000", synth, {**attrs, "object": "box_01"})
    with pytest.raises(SystemExit, match="no attempts of source 'rl'"):
        main(["classifier", "--data", str(only_synth.path), "--out", str(tmp_path / "r"), "--source", "rl",
              "--epochs", "1", "--model-config", "tiny"])
    assert len(GraspAttemptDataset(store, "all")) == 6  # the default is restored after the command


def test_ppo_method_runs_the_policy_in_the_evaluation_protocol(run, tmp_path):
    from pydrake.common.yaml import yaml_dump_typed

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.eval.protocol import Trial, TrialTask, run_trial, trial_seed
    out, _ = run
    with pytest.raises(MethodError, match=r"python -m adadex_drake\.rl train"):
        check_method("ppo", MethodContext(weights=str(tmp_path)))
    ctx = MethodContext(ppo_policy=str(out))
    check_method("ppo", ctx)
    scenario = load_scenario(data="contact: point\nsequencer: {hold_time: 0.3}\n")
    trial = Trial("ppo", "seen", "box", "box_00", "box_00", 1.0, 0, trial_seed(0, "box_00", 0))
    rec = run_trial(TrialTask(trial, yaml_dump_typed(scenario), dataclasses.replace(ctx), max_sim_time=5.0))
    assert rec["error"] is None, rec["reason"]
    assert rec["success"] is False and rec["reason"].startswith("object not lifted")  # 64 steps of training
    assert rec["closed_loop"] is False and rec["object_size"] > 0
    assert [s for s, _ in rec["timeline"]] == ["policy", "hold", "done"]


def test_a_stop_request_ends_training_at_a_step_with_a_checkpoint_and_resumes(tmp_path):
    """In-process and deterministic: a signal already recorded stops `learn` at its first step."""
    import signal

    from adadex_drake.rl.stop_request import StopRequest, TrainingInterrupted
    out = tmp_path / "run"
    stop = StopRequest()
    stop.requested = signal.SIGTERM
    with pytest.raises(TrainingInterrupted, match="SIGTERM at 1 steps") as info:
        train(_tiny(), out=out, steps=64, envs=1, seed=0, log=lambda *a: None, stop=stop)
    assert info.value.steps == 1 and latest_checkpoint(out) == (out / "checkpoints" / "ppo_1_steps.zip", 1)
    assert not (out / "final_model.zip").exists()
    summary = train(_tiny(), out=out, steps=17, envs=1, seed=0, log=lambda *a: None)
    assert summary["steps"] == 17 and (out / "final_model.zip").is_file()


def test_stop_request_records_the_first_signal_and_raises_on_the_second():
    import signal

    from adadex_drake.rl.stop_request import StopRequest
    before = signal.getsignal(signal.SIGTERM)
    with StopRequest() as stop:
        signal.raise_signal(signal.SIGTERM)  # the handler runs in this thread before the next line
        assert stop.requested == signal.SIGTERM
        with pytest.raises(KeyboardInterrupt):
            signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGTERM) is before


@pytest.mark.slow
@pytest.mark.subprocess
def test_sigterm_checkpoints_a_running_training_and_the_same_command_resumes(tmp_path):
    """The CLI end to end: SIGTERM once the first checkpoint is on disk -> a checkpoint, exit status 130.

    Nothing here depends on timing: the signal is only recorded (`rl.stop_request`) and acted on at the next
    environment step, wherever it lands. The waits are hang guards, far beyond a loaded machine's start-up.
    """
    import os
    import signal
    import subprocess
    import sys
    import time
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(TINY)
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "adadex_drake.rl", "train", "--objects", "box_00", "--steps", "100000", "--envs", "1",
           "--out", str(out), "--seed", "0", "--config", str(cfg)]
    err_path = tmp_path / "stderr.txt"  # quoted in the assertion messages: a failure here says why
    with open(err_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env={**os.environ, "OMP_NUM_THREADS": "1"})

    def stderr_tail() -> str:
        return err_path.read_text(errors="replace")[-3000:]

    first = out / "checkpoints" / "ppo_32_steps.zip"
    hang_guard = time.monotonic() + 1800
    while proc.poll() is None and not first.exists() and time.monotonic() < hang_guard:
        time.sleep(0.5)
    assert proc.poll() is None, f"training exited early with {proc.returncode}:\n{stderr_tail()}"
    assert first.exists(), f"no checkpoint after 30 minutes:\n{stderr_tail()}"
    proc.send_signal(signal.SIGTERM)
    rc = proc.wait(timeout=1800)
    assert rc == 130, f"exit status {rc} after SIGTERM:\n{stderr_tail()}"
    assert "run the same command again to resume" in stderr_tail(), stderr_tail()
    ckpt, steps = latest_checkpoint(out)
    assert ckpt is not None and steps >= 32
    summary = train(_tiny(), out=out, steps=steps + 16, envs=1, seed=0, log=lambda *a: None)
    assert summary["steps"] == steps + 16
