"""The evaluation: Wilson intervals, paired trial seeds, methods and baselines, a tiny real run and resume.

The real run (`heuristic` on box_00, 2 trials, point contact) goes through the CLI in a subprocess with
``--workers 1``; it is shared by the report and resume tests (module fixture). Everything else is in-process
and needs no simulation.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from adadex_drake.eval.baselines import (
    FLEXION_JOINTS,
    ContactCountJudge,
    MoveCloserCorrector,
    ResampleCorrector,
    dense_p_vt,
    pads_in_contact,
)
from adadex_drake.eval.methods import METHODS, MethodContext, MethodError, build_method, check_method
from adadex_drake.eval.protocol import (
    TrialLog,
    TrialTask,
    _scenario_for,
    plan_trials,
    trial_seed,
)
from adadex_drake.eval.report import sign_test_p, summarize, wilson_interval
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.objects.selection import SelectedObject, resolve_objects

torch.set_num_threads(1)
SPEC = shadow_hand_spec()
NAMES = SPEC.joint_names()


# ---- statistics and seeds ---------------------------------------------------------------------------
def test_wilson_interval_matches_hand_computed_values():
    # 7/10: p = 0.7, z = 1.96: centre 0.89208 / 1.38416 = 0.64449, half 1.96 * 0.17495 / 1.38416 = 0.24773.
    lo, hi = wilson_interval(7, 10)
    assert lo == pytest.approx(0.3968, abs=1e-3) and hi == pytest.approx(0.8922, abs=1e-3)
    lo, hi = wilson_interval(0, 10)  # never below 0: [0, z^2 / (n + z^2)] = [0, 0.2775]
    assert lo == 0.0 and hi == pytest.approx(3.8416 / 13.8416, abs=1e-4)
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and lo == pytest.approx(10 / 13.8416, abs=1e-4)
    assert all(math.isnan(v) for v in wilson_interval(0, 0))


def test_trial_seed_depends_on_object_and_index_not_on_the_method():
    objs = [SelectedObject("box_00", "box_00", "seen", "box"), SelectedObject("mug_00", "mug_00", "seen", "mug")]
    trials = plan_trials(["heuristic", "adadexgrasp", "analytic"], objs, 3, seed=7)
    assert len(trials) == 18
    by = {}
    for t in trials:
        by.setdefault((t.object, t.index), set()).add(t.seed)
        assert t.seed == trial_seed(7, t.object, t.index)
    assert all(len(s) == 1 for s in by.values())  # one seed per (object, index), whatever the method
    seeds = [next(iter(s)) for s in by.values()]
    assert len(set(seeds)) == len(seeds)  # distinct across objects and indices
    assert trial_seed(8, "box_00", 0) != trial_seed(7, "box_00", 0)
    # The scenarios two methods get for the same trial are identical: placement and camera noise seeds.
    from pydrake.common.yaml import yaml_dump_typed

    from adadex_drake.config.scenario import load_scenario
    yaml = yaml_dump_typed(load_scenario())
    a, b = (next(t for t in trials if t.method == m and t.object == "mug_00" and t.index == 2)
            for m in ("heuristic", "adadexgrasp"))
    sa, sb = _scenario_for(TrialTask(a, yaml, MethodContext())), _scenario_for(TrialTask(b, yaml, MethodContext()))
    assert (sa.seed, sa.point_cloud.seed, sa.object) == (sb.seed, sb.point_cloud.seed, sb.object) == (
        a.seed, a.seed % 2**31, "mug_00")


def test_resolve_objects_splits_names_and_bad_input(tmp_path):
    seen = resolve_objects("seen")
    assert len(seen) == 20 and {o.split for o in seen} == {"seen"}
    assert len(resolve_objects("all")) == 50
    mixed = resolve_objects("seen", "torus_00,box_00")
    assert [(o.key, o.split) for o in mixed] == [("torus_00", "unseen_categories"), ("box_00", "seen")]
    from adadex_drake.objects.registry import UnknownObjectError
    with pytest.raises(UnknownObjectError, match="box_0"):
        resolve_objects("seen", "box_0x")
    with pytest.raises(ValueError, match="no mesh files"):
        resolve_objects("seen", str(tmp_path))
    import trimesh
    trimesh.creation.box((60, 50, 90)).export(tmp_path / "carton.obj")  # millimetres
    user = resolve_objects("seen", f"{tmp_path},box_00", scale=0.001)
    assert [(o.key, o.split, o.category, o.scale) for o in user] == [("carton", "user", "user", 0.001),
                                                                     ("box_00", "seen", "box", 1.0)]
    assert user[0].spec == str((tmp_path / "carton.obj").resolve())


def test_each_objects_model_is_written_once_before_the_trials(tmp_path, monkeypatch):
    """`build_object_models` writes one model per distinct object, however many trials and methods it has,
    into the cache the stations read; a failure comes back with its reason instead of stopping the run."""
    import trimesh
    from pydrake.common.yaml import yaml_dump_typed

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.eval.protocol import build_object_models
    monkeypatch.setenv("ADADEX_CACHE", str(tmp_path / "cache"))
    for name in ("carton", "gone"):
        trimesh.creation.box((0.05, 0.04, 0.08)).export(tmp_path / f"{name}.obj")
    objs = resolve_objects("seen", f"{tmp_path / 'carton.obj'},{tmp_path / 'gone.obj'},box_00")
    (tmp_path / "gone.obj").unlink()  # deleted after its selection: its model cannot be written
    yaml = yaml_dump_typed(load_scenario(data="contact: point\n"))
    tasks = [TrialTask(t, yaml, MethodContext()) for t in plan_trials(["heuristic", "adadexgrasp"], objs, 3, seed=0)]
    assert len(tasks) == 18
    built = {b["object"]: b for b in build_object_models(tasks, workers=1)}
    assert len(built) == 3
    assert built["box_00"]["error"] == "" and built[str((tmp_path / "carton.obj").resolve())]["error"] == ""
    assert "gone.obj" in built[str((tmp_path / "gone.obj").resolve())]["error"]
    folders = sorted(p.name for p in (tmp_path / "cache" / "objects").iterdir())
    assert [f.split("-")[0] for f in folders] == ["box_00", "carton"], folders
    sdfs = {p: p.stat().st_mtime_ns for p in (tmp_path / "cache" / "objects").glob("*/*.sdf")}
    list(build_object_models(tasks, workers=1))  # found in the cache: nothing is written again
    assert {p: p.stat().st_mtime_ns for p in (tmp_path / "cache" / "objects").glob("*/*.sdf")} == sdfs


def test_a_scenario_setting_added_since_a_run_at_its_default_keeps_the_run_comparable():
    """comparable_settings reads each saved scenario with today's defaults: a folder written before a
    sequencer option existed merges with one written after (the option at its default), not with another value."""
    import hashlib

    from pydrake.common.yaml import yaml_dump_typed

    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.eval.protocol import comparable_settings
    now = yaml_dump_typed(load_scenario())
    older = "\n".join(line for line in now.split("\n") if "regain_rest_height" not in line)
    assert older != now
    saved = {"scenario_yaml": older, "scenario_sha256": hashlib.sha256(older.encode()).hexdigest()}
    current = {"scenario_yaml": now, "scenario_sha256": hashlib.sha256(now.encode()).hexdigest()}
    assert comparable_settings(saved) == comparable_settings(current)
    other = now.replace("regain_rest_height: false", "regain_rest_height: true")
    assert other != now and comparable_settings({"scenario_yaml": other}) != comparable_settings(current)
    gone = now + "no_such_setting: 1\n"  # a field since removed: compared as the raw text, so never equal
    raw = hashlib.sha256(gone.encode()).hexdigest()
    assert comparable_settings({"scenario_yaml": gone, "scenario_sha256": raw})["scenario_sha256"] == raw


def test_a_run_is_not_resumed_or_merged_on_a_changed_mesh_file(tmp_path):
    """Mesh files are recorded with the SHA-256 of their bytes: resuming into a folder, or merging folders,
    whose runs saw another file under the same path is refused, where it would mix two objects."""
    import dataclasses
    import hashlib

    import trimesh

    from adadex_drake.atomic_io import write_json_atomic
    from adadex_drake.eval.merge import MergeError, merge_evaluations
    from adadex_drake.eval.protocol import EvalConfig, check_resumable
    mesh = tmp_path / "carton.obj"
    trimesh.creation.box((0.05, 0.04, 0.08)).export(mesh)
    (before,) = resolve_objects("seen", str(mesh))
    assert before.sha256 == hashlib.sha256(mesh.read_bytes()).hexdigest()
    assert resolve_objects("seen", "box_00")[0].sha256 == ""  # registry objects are built from code
    runs = {}
    for name in ("a", "b"):
        runs[name] = tmp_path / name
        runs[name].mkdir()
        (runs[name] / "trials.jsonl").write_text("")
    cfg = EvalConfig(methods=["heuristic"], objects=[dataclasses.asdict(before)])
    write_json_atomic(runs["a"] / "config.json", cfg.as_json())
    assert check_resumable(runs["a"], cfg) is not None  # the same file: resumable
    trimesh.creation.box((0.05, 0.04, 0.09)).export(mesh)
    (after,) = resolve_objects("seen", str(mesh))
    changed = EvalConfig(methods=["heuristic"], objects=[dataclasses.asdict(after)])
    with pytest.raises(ValueError, match="carton.*changed"):
        check_resumable(runs["a"], changed)
    write_json_atomic(runs["b"] / "config.json", changed.as_json())
    with pytest.raises(MergeError, match="carton.*other contents"):
        merge_evaluations(tmp_path / "merged", [runs["a"], runs["b"]])


def test_objects_that_cannot_be_imported_are_skipped_with_the_reason_or_stop_a_strict_run(tmp_path):
    import trimesh

    from adadex_drake.objects import MeshImportError
    trimesh.creation.box((0.05, 0.04, 0.08)).export(tmp_path / "carton.obj")
    sheet = trimesh.Trimesh([[0, 0, 0], [0.1, 0, 0], [0, 0.1, 0]], [[0, 1, 2]])
    sheet.export(tmp_path / "napkin.obj")
    skipped = []
    objects = resolve_objects("seen", str(tmp_path), skipped=skipped)
    assert [o.key for o in objects] == ["carton"]
    assert skipped == [{"file": str((tmp_path / "napkin.obj").resolve()),
                        "reason": "the mesh is flat (all vertices lie in one plane), so it has zero volume"}]
    with pytest.raises(MeshImportError, match="napkin.obj.*flat"):
        resolve_objects("seen", str(tmp_path))  # strict
    (tmp_path / "carton.obj").unlink()
    with pytest.raises(ValueError, match=r"none of the 1 mesh file\(s\) could be imported.*napkin.obj.*flat"):
        resolve_objects("seen", str(tmp_path), skipped=[])


def test_skipped_objects_of_several_runs_are_listed_once_unless_one_run_used_them():
    from adadex_drake.eval.protocol import still_skipped
    a = {"skipped_objects": [{"file": "/s/napkin.obj", "reason": "flat"}, {"file": "/s/cup.obj", "reason": "open"}]}
    b = {"skipped_objects": [{"file": "/s/napkin.obj", "reason": "flat"}]}
    assert still_skipped([a, b], [{"spec": "/s/cup.obj"}]) == [{"file": "/s/napkin.obj", "reason": "flat"}]


def test_the_report_lists_the_skipped_objects(tmp_path):
    from adadex_drake.eval.report import write_report
    out = tmp_path / "eval"
    out.mkdir()
    (out / "config.json").write_text(json.dumps({"methods": ["heuristic"], "skipped_objects": [
        {"file": "/data/scans/napkin.obj", "reason": "the mesh is flat (all vertices lie in one plane)"}]}))
    TrialLog(out / "trials.jsonl").append({"method": "heuristic", "split": "user", "category": "user",
                                           "object": "carton", "trial": 0, "success": True, "error": None})
    write_report(out)
    md = (out / "results.md").read_text()
    assert "**Objects skipped (1): the mesh could not be imported**" in md
    assert "- `napkin.obj`: the mesh is flat (all vertices lie in one plane)" in md
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["skipped_objects"][0]["file"] == "/data/scans/napkin.obj"


# ---- trial log ----------------------------------------------------------------------------------------
def test_trial_log_drops_a_truncated_last_line(tmp_path):
    log = TrialLog(tmp_path / "trials.jsonl")
    log.append({"method": "m", "object": "o", "trial": 0, "success": True})
    log.append({"method": "m", "object": "o", "trial": 1, "success": False})
    text = log.path.read_text()
    log.path.write_text(text[:-15])  # cut the second line mid-way, as a kill during the write would
    messages = []
    recs = log.load(log=messages.append)
    assert [r["trial"] for r in recs] == [0] and "dropped 1" in messages[0]
    assert log.path.read_text() == text.splitlines(keepends=True)[0]  # repaired: appends start clean
    log.append({"method": "m", "object": "o", "trial": 1, "success": True})
    assert [r["trial"] for r in log.load()] == [0, 1]


# ---- methods ------------------------------------------------------------------------------------------
def _tiny_weights(folder: Path, ablations=()) -> Path:
    from adadex_drake.models.adapter import GraspAdapter
    from adadex_drake.models.checkpoints import save_checkpoint
    from adadex_drake.models.classifier import GraspClassifier
    from adadex_drake.models.contact_map import ContactMapModel
    from adadex_drake.models.pose_generator import GraspPoseGenerator
    from adadex_drake.training.tasks import MODEL_PRESETS
    tiny = MODEL_PRESETS["tiny"]
    torch.manual_seed(0)
    save_checkpoint(ContactMapModel(**tiny["cmap"]), folder / "cmap")
    save_checkpoint(GraspPoseGenerator(**tiny["pose"]), folder / "pose")
    save_checkpoint(GraspClassifier(**tiny["classifier"]), folder / "classifier")
    save_checkpoint(GraspAdapter(**tiny["adapter"], num_inference_steps=2), folder / "adapter")
    if "object_only" in ablations:
        save_checkpoint(GraspClassifier(**tiny["classifier"], use_hand_cloud=False),
                        folder / "classifier-object_only" / "best")
    return folder


def test_every_method_is_registered_with_its_name():
    """The registry is exactly the documented methods (adding or removing one must update this list), each
    describing itself, the closed-loop ones with a refinement and the ablations with their training rule."""
    names = {"heuristic", "no-adaptation", "adadexgrasp", "resample-cl", "intuitive-closed-loop", "analytic",
             "diffuser", "diffuser-vt", "ppo", "ablation-cid-generation", "ablation-cid-adaptation",
             "ablation-object-only", "ablation-no-tactile", "ablation-image", "ablation-no-cmap",
             "ablation-pair-se3", "ablation-pair-joints", "ablation-dense-tactile", "ablation-no-adaptation",
             "ablation-regressed-pose", "adadexgrasp-regressed-pose", "adadexgrasp-keep-best",
             "intuitive-closed-loop-learned", "adadexgrasp-switch", "adadexgrasp-adapt-switch",
             "adadexgrasp-lift-check", "adadexgrasp-switch-lift-check", "adadexgrasp-adapt-switch-lift-check",
             "adadexgrasp-look-again", "adadexgrasp-look-again-correct", "adadexgrasp-carry-check",
             "adadexgrasp-topple-check", "adadexgrasp-switch-check", "adadexgrasp-drop-switch-check",
             "adadexgrasp-release-check"}
    assert set(METHODS) == names
    for name, spec in METHODS.items():
        assert spec.name == name and len(spec.description) > 10, name
    assert METHODS["adadexgrasp"].closed_loop and not METHODS["no-adaptation"].closed_loop
    assert METHODS["heuristic"].models == () and set(METHODS["adadexgrasp"].models) >= {"cmap", "pose", "classifier"}
    check_method("diffuser", MethodContext())  # the shipped weights include the DexDiffuser baselines
    with pytest.raises(MethodError, match="unknown method 'adadex'.*adadexgrasp"):
        check_method("adadex", MethodContext())


def test_missing_weights_name_the_train_command(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(MethodError, match=r"python -m adadex_drake\.train"):
        check_method("adadexgrasp", MethodContext(weights=str(empty)))
    with pytest.raises(MethodError, match="train diffuser"):
        check_method("diffuser", MethodContext(weights=str(empty)))
    check_method("heuristic", MethodContext(weights=str(empty)))  # needs none
    weights = _tiny_weights(tmp_path / "run")
    check_method("adadexgrasp", MethodContext(weights=str(weights)))
    with pytest.raises(MethodError, match=r"classifier-no_tactile.*train all --ablation no_tactile"):
        check_method("ablation-no-tactile", MethodContext(weights=str(weights)))


def test_learned_and_ablation_methods_build_their_pieces(tmp_path):
    from adadex_drake.config.scenario import load_scenario
    from adadex_drake.systems.grasp_refinement import GraspRefinement
    weights = _tiny_weights(tmp_path / "run", ablations=("object_only",))
    ctx = MethodContext(weights=str(weights), seed=5, tau=0.6, max_iterations=3)
    scenario = load_scenario()
    open_loop = build_method("no-adaptation", ctx, scenario)
    assert open_loop.refinement is None and open_loop.proposer.GetOutputPort("target_grasp").size() == 29
    assert open_loop.proposer.decoder is not None  # the grasp read off the contact map
    assert open_loop.proposer.decoder.config.ranking == "hypotheses first"
    regressed = build_method("ablation-regressed-pose", ctx, scenario)
    assert regressed.proposer.decoder is None and not regressed.proposer.HasOutputPort("proposal")
    assert regressed.proposer.HasOutputPort("proposal.error")  # every proposer says why it has no grasp
    tuned = build_method("no-adaptation", dataclasses.replace(ctx, map_grasp="{ranking: map, hypotheses: false}"),
                         scenario)
    assert (tuned.proposer.decoder.config.ranking, tuned.proposer.decoder.config.hypotheses) == \
        ("map", False)
    with pytest.raises(MethodError, match="map-grasp"):
        check_method("no-adaptation", dataclasses.replace(ctx, map_grasp="ranking: best"))
    ada = build_method("adadexgrasp", ctx, scenario)
    assert isinstance(ada.refinement, GraspRefinement)
    assert (ada.refinement.config.tau, ada.refinement.config.max_iterations, ada.refinement.config.seed) == (0.6, 3, 5)
    abl = build_method("ablation-object-only", ctx, scenario)
    assert abl.refinement.judge.model.config["use_hand_cloud"] is False
    assert isinstance(build_method("resample-cl", ctx, scenario).refinement.corrector, ResampleCorrector)
    intuitive = build_method("intuitive-closed-loop", ctx, scenario)
    assert isinstance(intuitive.refinement.judge, ContactCountJudge)
    from adadex_drake.planning.next_hypothesis import AdaptThenSwitchCorrector
    from adadex_drake.systems.grasp_adapter_system import AdapterCorrector
    hybrid = build_method("adadexgrasp-adapt-switch", ctx, scenario).refinement.corrector
    assert isinstance(hybrid, AdaptThenSwitchCorrector) and isinstance(hybrid.adapter, AdapterCorrector)
    assert hybrid.adapter.seed == 5  # wrapped with the refinement's seed, as adadexgrasp's adapter is
    assert not ada.refinement.config.lift_check  # the paper's loop
    for name in ("adadexgrasp-lift-check", "adadexgrasp-switch-lift-check", "adadexgrasp-adapt-switch-lift-check"):
        config = build_method(name, ctx, scenario).refinement.config
        assert config.lift_check and config.lift_check_regrasp == "correct", name
    for name, regrasp in (("adadexgrasp-look-again", "look_propose"),
                          ("adadexgrasp-look-again-correct", "look_correct")):
        config = build_method(name, ctx, scenario).refinement.config
        assert config.lift_check and config.lift_check_regrasp == regrasp and not config.lift_check_hold, name
    config = build_method("adadexgrasp-carry-check", ctx, scenario).refinement.config
    assert config.lift_check and config.lift_check_regrasp == "look_correct" and config.lift_check_hold
    assert not config.propose_when_turned_over and not scenario.sequencer.regain_rest_height
    # The topple check sets its sequencer option on the scenario it is built for, and only there.
    own = copy.deepcopy(scenario)
    config = build_method("adadexgrasp-topple-check", ctx, own).refinement.config
    assert config.lift_check_hold and config.lift_check_regrasp == "look_correct" and config.propose_when_turned_over
    assert own.sequencer.regain_rest_height and not scenario.sequencer.regain_rest_height
    # The switch check is the topple check with the switch after two rejections, its source the first grasp's order.
    own = copy.deepcopy(scenario)
    refinement = build_method("adadexgrasp-switch-check", ctx, own).refinement
    assert refinement.config.switch_after_rejections == 2 and refinement.config.propose_when_turned_over
    assert refinement.hypotheses is not None and own.sequencer.regain_rest_height
    assert build_method("adadexgrasp-topple-check", ctx, copy.deepcopy(scenario)).refinement.hypotheses is None
    # The drop switch: the switch check, and the look after the first drop takes the next hypothesis too.
    refinement = build_method("adadexgrasp-drop-switch-check", ctx, copy.deepcopy(scenario)).refinement
    assert refinement.config.switch_after_drops == 1 and refinement.config.switch_after_rejections == 2
    assert refinement.hypotheses is not None and refinement.config.switches
    # The release check: the switch check, and a pad letting go in the hold is a drop.
    refinement = build_method("adadexgrasp-release-check", ctx, copy.deepcopy(scenario)).refinement
    assert refinement.config.hold_release_time == 0.05 and refinement.config.switch_after_rejections == 2
    assert refinement.config.lift_check_hold and refinement.hypotheses is not None


# ---- baselines ----------------------------------------------------------------------------------------
def _p_vt(active_pads, n=200, seed=0):
    """A P_vt (n, 13) on a 6 cm box around the origin of C, with the given pads touching."""
    rng = np.random.default_rng(seed)
    p = np.zeros((n, 13), dtype=np.float32)
    p[:, :3] = rng.uniform(-0.03, 0.03, (n, 3))
    p[:, 3:6] = 0.5
    c = np.zeros(6)
    for i, pad in enumerate(active_pads):
        p[10 * i:10 * i + 5, 6] = pad
        c[pad - 1] = 0.3 + 0.1 * i
    p[p[:, 6] > 0, 7:13] = c
    return p


def test_contact_count_judge_needs_two_pads_and_the_thumb():
    judge = ContactCountJudge()
    state = HandState(np.zeros(3), [1, 0, 0, 0], np.zeros(22))
    assert judge.probability(_p_vt([1, 5]), None, state) == 1.0
    assert judge.probability(_p_vt([1, 2, 3]), None, state) == 0.0  # no thumb
    assert judge.probability(_p_vt([5]), None, state) == 0.0  # thumb alone
    assert judge.probability(_p_vt([]), None, state) == 0.0
    np.testing.assert_array_equal(pads_in_contact(_p_vt([2, 6])), [0, 1, 0, 0, 0, 1])


def test_intuitive_corrector_flexes_the_fingers_of_pads_without_contact():
    corrector = MoveCloserCorrector(flexion_step=0.1, palm_step=0.01)
    j = np.full(22, 0.2)
    j[NAMES.index("FFJ1")] = 1.55  # near its 1.5708 upper limit: clamped, not pushed past it
    target = HandState([0.0, 0.12, 0.02], [0.7071068, 0.7071068, 0.0, 0.0], j)
    new = corrector.propose(_p_vt([1, 5]), None, target, target)  # FF and TH touch; MF, RF, LF do not
    dj = new.j - target.j
    for pad, joints in FLEXION_JOINTS.items():
        for name in joints:
            i = NAMES.index(name)
            if pad in (1, 5):
                assert dj[i] == 0.0, name
            else:
                assert dj[i] == pytest.approx(0.1), name
    others = [i for i, n in enumerate(NAMES) if not any(n in js for js in FLEXION_JOINTS.values())]
    assert np.all(dj[others] == 0.0)  # abduction, LFJ5, THJ5/4/3 untouched
    # The palm moves 1 cm, towards the object: its palm pad ends closer to the cloud's centroid.
    assert np.linalg.norm(new.p - target.p) == pytest.approx(0.01)
    palm = np.asarray(SPEC.pad(6).xyz)
    dist = [np.linalg.norm(s.p + s.X_AP().rotation().matrix() @ palm - _p_vt([1, 5])[:, :3].mean(0))
            for s in (target, new)]
    assert dist[1] == pytest.approx(dist[0] - 0.01, abs=1e-6)
    np.testing.assert_allclose(new.q, target.q)
    # Nothing touching: every finger flexes; FFJ1 stops at its limit.
    all_open = corrector.propose(_p_vt([]), None, target, target)
    assert all_open.j[NAMES.index("FFJ1")] == pytest.approx(SPEC.upper_limits()[NAMES.index("FFJ1")])
    assert all_open.j[NAMES.index("THJ2")] == pytest.approx(0.3)


def test_resample_corrector_draws_a_new_reproducible_grasp(tmp_path):
    from adadex_drake.models.pretrained import load_models
    models = load_models(_tiny_weights(tmp_path / "run"), names=("cmap", "pose"))
    pvt = _p_vt([1, 5], n=1024)
    s = HandState([0.0, 0.1, 0.05], [1, 0, 0, 0], np.full(22, 0.3))
    a = ResampleCorrector(models.contact_map, models.pose, seed=1).propose(pvt, None, s, s)
    b = ResampleCorrector(models.contact_map, models.pose, seed=1).propose(pvt, None, s, s)
    c = ResampleCorrector(models.contact_map, models.pose, seed=2).propose(pvt, None, s, s)
    np.testing.assert_allclose(a.to_vector(), b.to_vector())
    assert not np.allclose(a.to_vector(), c.to_vector())  # deterministic model: the perturbed cloud differs
    assert np.all(a.j >= SPEC.lower_limits() - 1e-12) and np.all(a.j <= SPEC.upper_limits() + 1e-12)


def test_dense_p_vt_recovers_pad_forces_from_intensities():
    p = _p_vt([1, 5])
    d = dense_p_vt(p, saturation_force=10.0)
    assert d.shape == (len(p), 8)
    np.testing.assert_allclose(d[p[:, 6] == 1, 7], 3.0, atol=1e-5)  # c_FF = 0.3 -> 3 N
    np.testing.assert_allclose(d[p[:, 6] == 5, 7], 4.0, atol=1e-5)
    assert np.all(d[p[:, 6] == 0, 7] == 0.0)


def test_summary_counts_refinement_and_gain():
    recs = []
    for i in range(10):
        recs.append(dict(method="no-adaptation", split="seen", category="box", object="box_00", trial=i,
                         success=i < 6, reason="" if i < 6 else "object not lifted (rose 0.0 m)"))
        it = 0 if i < 6 else (1 if i < 8 else 5)
        recs.append(dict(method="adadexgrasp", split="seen", category="box", object="box_00", trial=i,
                         success=i < 9, closed_loop=True, iterations=it, reason=""))
    res = summarize(recs, {"methods": ["no-adaptation", "adadexgrasp"]})
    s = res["success"]["adadexgrasp"]["seen"]
    assert (s["n"], s["successes"]) == (10, 9) and s["lo"] == pytest.approx(wilson_interval(9, 10)[0])
    r = res["refinement"]["adadexgrasp"]
    assert r["triggered"] == 4 and r["triggered_fraction"] == pytest.approx(0.4)
    assert r["iterations_to_success"] == {"1": 2, "5": 1} and r["triggered_success_within_3"] == 2
    g = res["gain_adadexgrasp_over_no_adaptation"]["seen"]
    assert g["gain_points"] == pytest.approx(30) and (g["only_a"], g["only_b"]) == (3, 0)
    assert g["paper_gain_points"] == 10


def test_ablations_are_paired_with_adadexgrasp_and_sign_tested():
    # 12 shared scenes: both lift 3, only the ablation 1, only adadexgrasp 7, neither 1; two scenes only
    # the ablation ran (trial 12, 13) and one other split must not enter the pairs.
    outcome = ["both"] * 3 + ["abl"] + ["ada"] * 7 + ["neither"]
    recs = []
    for i, o in enumerate(outcome):
        split = "seen" if i < 6 else "unseen_objects"
        recs.append(dict(method="adadexgrasp", split=split, category="box", object=f"box_{i % 2:02d}", trial=i,
                         success=o in ("both", "ada"), reason=""))
        recs.append(dict(method="ablation-image", split=split, category="box", object=f"box_{i % 2:02d}", trial=i,
                         success=o in ("both", "abl"), reason=""))
    recs += [dict(method="ablation-image", split="seen", category="box", object="box_00", trial=t, success=True,
                  reason="") for t in (12, 13)]
    recs.append(dict(method="heuristic", split="seen", category="box", object="box_00", trial=0, success=True,
                     reason=""))
    res = summarize(recs, {"methods": ["adadexgrasp", "ablation-image", "heuristic"]})
    vs = res["ablations_vs_adadexgrasp"]
    assert set(vs) == {"ablation-image"}  # only ablation-* methods are compared with the control
    g = vs["ablation-image"]
    assert g["pairs"] == 12 and (g["both"], g["only_a"], g["only_b"], g["neither"]) == (3, 1, 7, 1)
    assert g["gain_points"] == pytest.approx(100 * (4 - 10) / 12)
    # two-sided exact sign test on 8 discordant pairs split 1 / 7: 2 (C(8,0) + C(8,1)) / 2^8 = 18 / 256
    assert g["sign_test_p"] == pytest.approx(18 / 256)
    assert sign_test_p(0, 0) == 1.0 and sign_test_p(4, 4) == pytest.approx(1.0)


# ---- errors of the closed loop reach the record and the report -------------------------------------
def test_a_raising_judge_is_in_the_trial_record_and_the_reports_error_count(tmp_path):
    """A diagram with the heuristic proposer and a closed loop whose judge raises: the grasp is lifted as it
    is (the episode ends safely), and the record, the summary and results.md say the judge failed."""
    import time

    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.protocol import Trial, episode_record, has_error, new_record
    from adadex_drake.eval.report import write_report
    from adadex_drake.systems.grasp_refinement import GraspRefinement

    class BrokenJudge:
        def probability(self, p_vt_C, hand_cloud_C, state_C):
            raise RuntimeError("classifier checkpoint is for another hand")

    class KeepTarget:
        def propose(self, p_vt_C, hand_cloud_C, state_C, target_C, *, iteration=0):
            return target_C

    trial = Trial("adadexgrasp", "seen", "box", "box_00", "box_00", 1.0, 0, trial_seed(0, "box_00", 0))
    scenario = _scenario_for(TrialTask(trial, "contact: point\nsequencer: {hold_time: 0.3}\n", MethodContext()))
    proposer = build_method("heuristic", MethodContext(seed=trial.seed), scenario).proposer
    refinement = GraspRefinement(BrokenJudge(), KeepTarget(), mapping_radius=scenario.tactile.mapping_radius)
    pipeline = MakeGraspPipeline(scenario, proposer=proposer, refinement=refinement)
    wall0 = time.perf_counter()
    result = run_episode(scenario, pipeline=pipeline, max_sim_time=10.0, log=lambda *a: None)
    assert [s for s, _ in result.timeline][-3:] == ["lift", "hold", "done"]  # lifted as it was, and ended
    rec = episode_record(new_record(trial), result, scenario, closed_loop=True, wall0=wall0)
    (err,) = rec["refinement_errors"]
    assert err["component"] == "judge" and err["iteration"] == 0 and err["time"] > 1.0
    assert err["error"] == "RuntimeError: classifier checkpoint is for another hand"
    assert has_error(rec) and rec["error"] is None and rec["iterations"] == 0 and rec["probabilities"] == []
    assert rec["looks"] == [] and rec["switches"] == []  # the loop's record, copied whole (none switched here)

    out = tmp_path / "eval"
    out.mkdir()
    log = TrialLog(out / "trials.jsonl")
    log.append(rec)
    ok = dict(rec, trial=1, refinement_errors=[])
    log.append(ok)
    write_report(out)
    res = json.loads((out / "results.json").read_text())
    a = res["success"]["adadexgrasp"]["all"]
    assert (a["n"], a["errors"], a["raised"], a["refinement_errors"]) == (2, 1, 0, 1)
    md = (out / "results.md").read_text()
    assert "adadexgrasp: 1 (0 raised and count as failures, 1 with a judge / corrector error" in md


def test_why_the_proposer_gave_no_grasp_is_in_the_reason_and_the_record():
    import time

    from pydrake.common.value import AbstractValue
    from pydrake.perception import PointCloud
    from pydrake.systems.framework import LeafSystem

    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import run_episode
    from adadex_drake.eval.protocol import Trial, episode_record, new_record

    class BrokenProposer(LeafSystem):
        """Reads the cloud, proposes nothing (NaN), and says why on `proposal.error`, as every proposer does."""

        def __init__(self):
            super().__init__()
            self.DeclareAbstractInputPort("object.point_cloud", AbstractValue.Make(PointCloud()))
            self.DeclareAbstractOutputPort(
                "proposal.error", lambda: AbstractValue.Make(""),
                lambda context, out: out.set_value("GraspPoseGeneratorSystem: the pose generator returned "
                                                   "non-finite grasps"))
            self.DeclareVectorOutputPort("target_grasp", 29,
                                         lambda context, out: out.SetFromVector(np.full(29, np.nan)))

    trial = Trial("adadexgrasp", "seen", "box", "box_00", "box_00", 1.0, 0, trial_seed(0, "box_00", 0))
    scenario = _scenario_for(TrialTask(trial, "contact: point\n", MethodContext()))
    pipeline = MakeGraspPipeline(scenario, proposer=BrokenProposer())
    result = run_episode(scenario, pipeline=pipeline, max_sim_time=2.0, log=lambda *a: None)
    assert not result.success and result.sim_time < 0.5
    assert result.reason == ("planning: no grasp target (the proposer found none): "
                             "GraspPoseGeneratorSystem: the pose generator returned non-finite grasps")
    rec = episode_record(new_record(trial), result, scenario, closed_loop=False, wall0=time.perf_counter())
    assert rec["proposer_error"].endswith("non-finite grasps") and rec["target"] is None


# ---- a tiny real evaluation through the CLI -------------------------------------------------------
def _cli(*args, timeout=1800):  # a hang guard, not a time limit
    return subprocess.run([sys.executable, "-m", "adadex_drake.evaluate", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=Path(__file__).resolve().parents[1])


@pytest.fixture(scope="module")
def heuristic_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("eval") / "heuristic"
    args = ("--method", "heuristic", "--objects", "box_00", "--trials-per-object", "2", "--workers", "1",
            "--seed", "3", "--out", str(out))
    proc = _cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, args, proc


@pytest.mark.subprocess
def test_cli_writes_trials_and_the_report(heuristic_run):
    out, _, proc = heuristic_run
    recs = [json.loads(line) for line in (out / "trials.jsonl").read_text().splitlines()]
    assert [(r["method"], r["object"], r["trial"]) for r in recs] == [("heuristic", "box_00", 0),
                                                                      ("heuristic", "box_00", 1)]
    for r in recs:
        assert r["error"] is None, r["error"]
        assert r["seed"] == trial_seed(3, "box_00", r["trial"])
        assert len(r["tactile_intensity"]) == 6 and r["object_size"] == pytest.approx(0.10, abs=1e-6)
        assert r["sim_time"] > 1.0 and r["wall_time"] > 0 and r["timeline"][0][0] == "reach"
        assert r["iterations"] is None and r["closed_loop"] is False
    res = json.loads((out / "results.json").read_text())
    s = res["success"]["heuristic"]["seen"]
    k = sum(r["success"] for r in recs)
    assert (s["n"], s["successes"]) == (2, k)
    assert s["lo"] == pytest.approx(wilson_interval(k, 2)[0]) and s["hi"] == pytest.approx(wilson_interval(k, 2)[1])
    assert res["seed"] == 3 and res["versions"]["drake"] and res["git_revision"]
    md = (out / "results.md").read_text()
    assert "| Method | Seen Objects | Unseen Objects | Unseen Categories |" in md and "| heuristic |" in md
    assert "+10" in md or "paper: +10 / +4 / +24" in md
    assert "level,group,method,n,successes" in (out / "results.csv").read_text()
    for png in ("success_by_split.png", "refinement.png", "tactile.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.subprocess
def test_cli_resumes_after_a_truncated_line_without_rerunning_finished_trials(heuristic_run, tmp_path):
    import shutil
    src, args, _ = heuristic_run
    out = tmp_path / "resumed"  # a copy: the module's run stays as it was for the other tests
    shutil.copytree(src, out)
    args = tuple(str(out) if a == str(src) else a for a in args)
    log = out / "trials.jsonl"
    lines = log.read_text().splitlines(keepends=True)
    first = json.loads(lines[0])
    log.write_text(lines[0] + lines[1][: len(lines[1]) // 2])  # the second trial was being written
    proc = _cli(*args)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 already done, 1 to run" in proc.stdout
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    assert [r["trial"] for r in recs] == [0, 1]
    assert recs[0] == first  # not rerun
    proc = _cli(*args)  # everything done: nothing runs, the report is rebuilt
    assert proc.returncode == 0 and "0 to run" in proc.stdout
    assert len(log.read_text().splitlines()) == 2
    # Resuming with other settings (another seed) is refused.
    proc = _cli(*[a if a != "3" else "4" for a in args])
    assert proc.returncode == 2 and "seed" in proc.stderr


@pytest.mark.subprocess
def test_merge_combines_runs_into_one_report_and_refuses_incomparable_ones(heuristic_run, tmp_path, capsys):
    """Two runs of the same settings (trial 0 in one, trials 0 and 1 in the other) merge into one report
    with each trial once; a source with another seed, or with the same trial's outcome flipped, is refused."""
    from adadex_drake.eval.merge import MergeError, merge_evaluations
    from adadex_drake.evaluate import main
    out, _, _ = heuristic_run
    cfg = json.loads((out / "config.json").read_text())
    lines = (out / "trials.jsonl").read_text().splitlines(keepends=True)

    def source(name, trial_lines, **changes):
        d = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({**cfg, **changes}))
        (d / "trials.jsonl").write_text("".join(trial_lines))
        return d

    a, b = source("a", lines[:1]), source("b", lines)
    assert main(["merge", str(tmp_path / "ab"), str(a), str(b)]) == 0
    merged = [json.loads(x) for x in (tmp_path / "ab" / "trials.jsonl").read_text().splitlines()]
    assert sorted(r["trial"] for r in merged) == [0, 1]
    res = json.loads((tmp_path / "ab" / "results.json").read_text())
    assert res["success"]["heuristic"]["seen"]["n"] == 2
    mcfg = json.loads((tmp_path / "ab" / "config.json").read_text())
    assert [m["trials"] for m in mcfg["merged_from"]] == [1, 2] and mcfg["seed"] == cfg["seed"]
    assert "| heuristic |" in capsys.readouterr().out
    assert main(["merge", str(tmp_path / "ab"), str(a)]) == 2  # the output already holds trials
    with pytest.raises(MergeError, match="seed"):
        merge_evaluations(tmp_path / "x", [a, source("other_seed", lines, seed=cfg["seed"] + 1)])
    flipped = json.loads(lines[0])
    flipped["success"] = not flipped["success"]
    with pytest.raises(MergeError, match="differs"):
        merge_evaluations(tmp_path / "y", [a, source("flipped", [json.dumps(flipped) + "\n"])])
    with pytest.raises(MergeError, match="not an evaluation folder"):
        merge_evaluations(tmp_path / "z", [tmp_path / "missing"])
    assert not (tmp_path / "y" / "trials.jsonl").exists()


@pytest.mark.subprocess
def test_cli_rejects_unknown_methods_and_missing_weights(tmp_path, capsys):
    from adadex_drake.evaluate import main
    assert main(["--method", "heuristic,grasp-everything", "--out", str(tmp_path / "a")]) == 2
    assert "unknown method 'grasp-everything'" in capsys.readouterr().err
    empty = tmp_path / "w"
    empty.mkdir()
    assert main(["--method", "no-adaptation", "--weights", str(empty), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "python -m adadex_drake.train" in err and "'cmap'" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()  # failed before creating anything


@pytest.mark.subprocess
def test_cli_strict_stops_at_a_mesh_that_cannot_be_imported(tmp_path, capsys):
    import trimesh

    from adadex_drake.evaluate import main
    scans = tmp_path / "scans"
    scans.mkdir()
    trimesh.creation.box((0.05, 0.04, 0.08)).export(scans / "carton.obj")
    trimesh.creation.box((5.0, 4.0, 8.0)).export(scans / "wardrobe.obj")  # metres: no hand grasps it
    assert main(["--method", "heuristic", "--objects", str(scans), "--strict", "--out", str(tmp_path / "a")]) == 2
    err = capsys.readouterr().err
    assert "wardrobe.obj" in err and "largest extent is 8 m" in err and "--strict" in err
    (scans / "carton.obj").unlink()
    assert main(["--method", "heuristic", "--objects", str(scans), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "none of the 1 mesh file(s) could be imported" in err and "wardrobe.obj" in err
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


@pytest.mark.subprocess
def test_retry_errors_reruns_only_the_trials_that_raised(heuristic_run, tmp_path):
    """A trial recorded with an error is kept as done on a plain resume, and rerun (its record replaced) with
    --retry-errors; the other trial is not touched."""
    import shutil

    src, args, _ = heuristic_run
    out = tmp_path / "copy"
    shutil.copytree(src, out)
    args = [*args[:-1], str(out)]
    log = out / "trials.jsonl"
    recs = [json.loads(line) for line in log.read_text().splitlines()]
    broken = {**recs[1], "success": False, "error": "Traceback ...", "reason": "error: RuntimeError: NaN"}
    log.write_text(json.dumps(recs[0]) + "\n" + json.dumps(broken) + "\n")
    proc = _cli(*args)
    assert proc.returncode == 0 and "2 already done, 0 to run" in proc.stdout
    proc = _cli(*args, "--retry-errors")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "1 already done, 1 to run" in proc.stdout and "rerunning 1 trial" in proc.stderr
    after = {r["trial"]: r for r in TrialLog(log).load()}
    assert after[0] == recs[0] and after[1]["error"] is None
    assert after[1]["success"] == recs[1]["success"] and after[1]["seed"] == recs[1]["seed"]  # same trial again
    res = json.loads((out / "results.json").read_text())
    assert res["success"]["heuristic"]["seen"]["n"] == 2 and res["success"]["heuristic"]["seen"]["errors"] == 0


def test_the_first_grasp_in_the_record_is_the_one_chosen_at_the_first_look():
    """The proposal is a cache entry of the cloud; the record must keep what it was before the hand came
    into view (an episode's later clouds show the hand and a moved object)."""
    from adadex_drake.diagrams.pipeline import MakeGraspPipeline
    from adadex_drake.eval.episode import PARK_POSITION_W, run_episode
    from adadex_drake.eval.protocol import Trial
    from adadex_drake.hand.model import chart_centred_on

    trial = Trial("no-adaptation", "unseen_categories", "torus", "torus_00", "torus_00", 1.0, 0,
                  trial_seed(0, "torus_00", 0))
    scenario = _scenario_for(TrialTask(trial, "contact: point\n", MethodContext()))
    parts = build_method("no-adaptation", MethodContext(seed=trial.seed), scenario)
    result = run_episode(scenario, pipeline=MakeGraspPipeline(scenario, proposer=parts.proposer), max_sim_time=3.0,
                         log=lambda *a: None)
    again = build_method("no-adaptation", MethodContext(seed=trial.seed), scenario).proposer  # a fresh system
    pipeline = MakeGraspPipeline(scenario, proposer=again)
    ctx = pipeline.diagram.CreateDefaultContext()
    st_ctx = pipeline.station_context(ctx)
    pipeline.station.place_object(st_ctx, np.random.default_rng(scenario.seed))
    park = HandState(PARK_POSITION_W, [1, 0, 0, 0], np.zeros(22))
    pipeline.station.hand.set_hand_state(pipeline.station.plant_context(st_ctx), park)
    pipeline.station.set_root_chart(st_ctx, chart_centred_on(park))
    first = pipeline.proposer.GetOutputPort("proposal").Eval(pipeline.proposer.GetMyContextFromRoot(ctx))
    recorded = result.extras["first_grasp"]
    assert recorded["source"] == first.sources[0] and recorded["candidates"] == len(first.states_W)
    assert recorded["source"].endswith("outer wall")  # the ring is pinched at its tube
    np.testing.assert_allclose(result.target.to_vector(), first.states_W[0], atol=1e-9)
