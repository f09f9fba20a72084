"""The data engine: attempt records, the zarr store, resume after a kill, pairs, datasets, the Ray path."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from adadex_drake.config.scenario import load_scenario
from adadex_drake.data.collector import CollectConfig, plan_tasks, provenance, run_tasks
from adadex_drake.data.dataset import AdaptationPairDataset, GraspAttemptDataset, validation_objects
from adadex_drake.data.executor import OUTCOME_CODES, AttemptExecutor
from adadex_drake.data.pairs import PAIR_KINDS, PAPER_PAIRING, PairingRule, build_pairs, pairwise_distance, write_pairs
from adadex_drake.data.schema import FIELDS, SchemaError, validate_rows
from adadex_drake.data.stats import compute_stats, write_report
from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.state import HandState, quat_from_rotvec, state_distance
from adadex_drake.planning.heuristic_proposer import HeuristicGraspProposer

# Machinery tests use the heuristic grasp and its perturbations only (fast, no synthesis).
SMALL = CollectConfig(attempts_per_shard=3, heuristic_per_shard=1, synthesis_per_shard=0)


def _scenario():
    s = load_scenario()
    s.contact = "point"
    return s


def _fake_rows(n, rng):
    rows = {}
    for name, (shape, dtype, _) in FIELDS.items():
        if dtype == "bool":
            rows[name] = rng.uniform(size=(n, *shape)) > 0.5
        elif dtype.startswith(("int", "uint")):
            rows[name] = rng.integers(0, 2, size=(n, *shape)).astype(dtype)
        else:
            rows[name] = rng.normal(size=(n, *shape)).astype(dtype)
    return rows


def _attrs(name="box_00", k=0):
    return {"object": name, "category": "box", "split": "seen", "contact": "point", "shard_index": k,
            "shard_seed": 1, "num_unreachable": 0, "reasons": ["", "x", "y"], "p_WC": [0, 0, 0],
            "X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}


def test_schema_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    store = AttemptStore(tmp_path / "s.zarr", create=True)
    rows = _fake_rows(3, rng)
    store.write_shard("box_00__0000", rows, _attrs())
    back, attrs = store.read_shard("box_00__0000")
    for f in FIELDS:
        np.testing.assert_array_equal(back[f], rows[f])
        assert back[f].dtype == rows[f].dtype
    assert attrs["complete"] is True and attrs["num_attempts"] == 3
    bad = dict(rows, state=rows["state"][:, :28])
    with pytest.raises(SchemaError, match="state"):
        validate_rows(bad)
    with pytest.raises(FileExistsError):
        store.write_shard("box_00__0000", rows, _attrs())


def test_corrupt_and_truncated_shards_are_quarantined(tmp_path):
    rng = np.random.default_rng(1)
    store = AttemptStore(tmp_path / "s.zarr", create=True)
    for k in range(3):
        store.write_shard(f"box_00__000{k}", _fake_rows(3, rng), _attrs(k=k))
    # Truncate a chunk of shard 1, drop the completion mark of shard 2, leave a temporary behind.
    chunk = next(p for p in (store.shards_dir / "box_00__0001" / "p_vt").rglob("*") if p.is_file()
                 and p.name != "zarr.json")
    chunk.write_bytes(chunk.read_bytes()[:20])
    meta = store.shards_dir / "box_00__0002" / "zarr.json"
    meta.write_text(meta.read_text().replace('"complete": true', '"complete": false'))
    (store.shards_dir / ".tmp-box_00__0003-dead").mkdir()
    logs = []
    done = store.finished_shards(repair=True, log=logs.append)
    assert sorted(done) == ["box_00__0000"]
    assert len(list((store.path / "corrupt").iterdir())) == 2  # moved aside, not deleted
    assert not list(store.shards_dir.glob(".tmp-*"))
    assert any("p_vt" in m for m in logs) and any("not marked complete" in m for m in logs)


def test_store_rejects_other_hand(tmp_path):
    import zarr
    AttemptStore(tmp_path / "s.zarr", create=True)
    zarr.open_group(str(tmp_path / "s.zarr"), mode="r+").attrs["hand_id"] = "allegro"
    with pytest.raises(SchemaError, match="allegro"):
        AttemptStore(tmp_path / "s.zarr")


def test_pair_distance_matches_hand_computed_values():
    a = HandState([0.0, 0.0, 0.0], [1, 0, 0, 0], np.zeros(22))
    q = quat_from_rotvec(np.array([0.0, 0.0, 0.3]))  # 0.3 rad about z
    j = np.zeros(22)
    j[0], j[5] = 0.3, 0.4  # ||dj|| = 0.5
    b = HandState([0.03, 0.04, 0.0], q, j)  # ||dp|| = 0.05
    se3 = 10.0 * np.sqrt(0.05**2 + 0.3**2)
    assert state_distance(a, b) == pytest.approx(se3 + 0.5, abs=1e-9)
    d = pairwise_distance(a.to_vector()[None], b.to_vector()[None])
    assert d[0, 0] == pytest.approx(se3 + 0.5, abs=1e-9)
    assert pairwise_distance(a.to_vector()[None], b.to_vector()[None], "se3")[0, 0] == pytest.approx(se3)
    assert pairwise_distance(a.to_vector()[None], b.to_vector()[None], "joints")[0, 0] == pytest.approx(0.5)


def test_pairs_pick_the_nearest_success_of_the_same_object():
    base = HandState([0.0, 0.0, 0.1], [1, 0, 0, 0], np.zeros(22)).to_vector()
    states = np.stack([base, base + np.r_[0.01, 0, 0, np.zeros(26)], base + np.r_[0.05, 0, 0, np.zeros(26)],
                       base + np.r_[0.002, 0, 0, np.zeros(26)]])
    rows = {"state": states, "target": states, "success": np.array([False, True, True, True])}
    meta = [{"object": "a", "shard": "a0"}, {"object": "a", "shard": "a0"}, {"object": "a", "shard": "a0"},
            {"object": "b", "shard": "b0"}]  # the closest success (row 3) is another object
    attrs = {"a0": {"X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}, "b0": {"X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}}
    pairs = build_pairs(rows, meta, attrs)
    assert pairs["fail"].tolist() == [0] and pairs["success"].tolist() == [1]
    assert pairs["distance"][0] == pytest.approx(0.1)
    np.testing.assert_allclose(pairs["correction"][0][:3], [0.01, 0, 0], atol=1e-12)


def test_perturbation_failures_pair_with_their_parent_and_far_nearest_pairs_are_dropped():
    base = HandState([0.0, 0.0, 0.1], [1, 0, 0, 0], np.zeros(22)).to_vector()
    dx = lambda x: base + np.r_[x, 0, 0, np.zeros(26)]  # noqa: E731
    # rows: 0 success (parent), 1 success nearer to row 2, 2 perturbation of row 0 (failed),
    # 3 a failure 1 m from every success (d = 10 * 0.9 > max_distance)
    states = np.stack([dx(0.0), dx(0.03), dx(0.025), dx(0.9)])
    rows = {"state": states, "target": states, "success": np.array([True, True, False, False]),
            "parent": np.array([-1, -1, 0, -1], dtype=np.int32)}
    meta = [{"object": "a", "shard": "a0", "row": i} for i in range(4)]
    attrs = {"a0": {"X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}}
    pairs = build_pairs(rows, meta, attrs, rule=PairingRule(max_distance=4.0))
    assert pairs["fail"].tolist() == [2] and pairs["success"].tolist() == [0]
    assert pairs["kind"].tolist() == [PAIR_KINDS["parent"]]
    np.testing.assert_allclose(pairs["target_correction"][0][:3], [-0.025, 0, 0], atol=1e-12)
    assert pairs["distance"][0] == pytest.approx(0.25)
    paper = build_pairs(rows, meta, attrs, rule=PAPER_PAIRING)  # nearest success, no bound
    assert paper["fail"].tolist() == [2, 3] and paper["success"].tolist() == [1, 1]
    assert paper["kind"].tolist() == [PAIR_KINDS["nearest"]] * 2


def test_pairs_compare_states_in_the_object_frame():
    """Two placements of one object, rotated 90 deg about z: the same grasp on the object is distance 0."""
    rz = quat_from_rotvec(np.array([0, 0, np.pi / 2]))
    s_O = HandState([0.1, 0.0, 0.0], [1, 0, 0, 0], np.zeros(22))
    from pydrake.common.eigen_geometry import Quaternion
    from pydrake.math import RigidTransform
    X_C1O = RigidTransform()
    X_C2O = RigidTransform(Quaternion(rz), [0, 0, 0])
    rows = {"state": np.stack([s_O.expressed_in(X_C1O).to_vector(), s_O.expressed_in(X_C2O).to_vector()]),
            "success": np.array([False, True])}
    meta = [{"object": "a", "shard": "p1"}, {"object": "a", "shard": "p2"}]
    attrs = {"p1": {"X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}, "p2": {"X_CO_rest": [0, 0, 0, *rz]}}
    pairs = build_pairs(rows, meta, attrs)
    assert pairs["distance"][0] == pytest.approx(0.0, abs=1e-9)
    np.testing.assert_allclose(pairs["correction"][0], 0.0, atol=1e-9)


def test_attempt_record_on_a_box():
    """A heuristic grasp on the box succeeds; touch, contact map and frames are consistent; the same grasp
    10 cm above the box touches nothing and fails."""
    ex = AttemptExecutor(_scenario())
    obs = ex.observe(np.random.default_rng(0))
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(obs.xyz_W)
    rec = ex.run(grasp)
    assert rec.success, rec.reason
    assert np.abs(rec.object_cloud[:, :3].mean(axis=0)).max() < 1e-6  # frame C: centroid at the origin
    touched = set(np.flatnonzero(rec.in_contact > 0.5) + 1)
    assert 5 in touched  # the heuristic grasp opposes the thumb
    assert set(np.unique(rec.contact_map)) - {0} <= touched
    assert (rec.contact_map > 0).sum() > 0
    assert np.all(rec.force[rec.in_contact < 0.5] < 0.01)
    np.testing.assert_allclose(rec.state[:3], grasp.p - obs.p_WC, atol=0.03)  # measured near the target
    assert rec.p_vt.shape == (1024, 13) and rec.hand_cloud.shape == (512, 4)
    miss = ex.run(HandState(grasp.p + [0, 0, 0.10], grasp.q, grasp.j))
    assert not miss.success and "not lifted" in miss.reason
    assert np.all(miss.in_contact < 0.5)


def test_an_attempt_whose_object_goes_through_the_table_is_a_labelled_failure():
    """With the object moved under the table after the cameras saw it (as a point-contact squeeze can push
    a thin object through), the attempt stops at once and is recorded as a failure, not a NaN crash."""
    from pydrake.math import RigidTransform

    ex = AttemptExecutor(_scenario())
    obs = ex.observe(np.random.default_rng(0))
    grasp = HeuristicGraspProposer(table_top_z=0.0).propose(obs.xyz_W)
    rest_station = ex.station.GetMyMutableContextFromRoot(ex._rest_context)
    ex.station.plant.SetFreeBodyPose(ex.station.plant_context(rest_station), ex.station.object_body,
                                     RigidTransform([0.0, 0.0, -0.3]))
    rec = ex.run(grasp)
    assert not rec.success and rec.reason.startswith("object pushed through the table"), rec.reason
    assert rec.outcome == OUTCOME_CODES["not_lifted"] and rec.sim_time < 0.05


def _collect_cmd(out, cfg_path, extra=()):
    return [sys.executable, "-m", "adadex_drake.collect", "--objects", "box_00,cylinder_00",
            "--attempts-per-object", "6", "--out", str(out), "--config", str(cfg_path), "--workers", "1",
            "--seed", "3", *extra]


def _write_cfg(tmp_path):
    from pydrake.common.yaml import yaml_dump_typed
    cfg = tmp_path / "collect.yaml"
    cfg.write_text(yaml_dump_typed(SMALL))
    return cfg


@pytest.mark.slow
@pytest.mark.subprocess
def test_collect_resumes_after_a_kill_without_loss_or_duplicates(tmp_path):
    out = tmp_path / "kill.zarr"
    cfg = _write_cfg(tmp_path)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(_collect_cmd(out, cfg), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    shards = out / "shards"
    hang_guard = time.monotonic() + 1800  # not a time limit: it only ends a run that hangs
    while time.monotonic() < hang_guard and proc.poll() is None:
        if shards.exists() and len([p for p in shards.iterdir() if p.is_dir() and not p.name.startswith(".")]) >= 1:
            break
        time.sleep(0.2)
    assert proc.poll() is None, "collect finished before it could be killed"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    first = sorted(p.name for p in shards.iterdir() if p.is_dir() and not p.name.startswith("."))
    assert 1 <= len(first) < 4
    kept = {n: (shards / n / "zarr.json").stat().st_mtime_ns for n in first}
    done = subprocess.run(_collect_cmd(out, cfg), env=env, capture_output=True, text=True, timeout=1800)
    assert done.returncode == 0, done.stderr[-2000:]
    store = AttemptStore(out)
    names = store.shard_names()
    assert names == ["box_00__0000", "box_00__0001", "cylinder_00__0000", "cylinder_00__0001"]
    for n, t in kept.items():  # finished work was not redone
        assert (shards / n / "zarr.json").stat().st_mtime_ns == t
    rows, meta = store.read_all()
    assert len(meta) == 12 and len({(m["shard"], m["row"]) for m in meta}) == 12
    assert (out / "stats" / "stats.png").exists() and (out / "pairs" / "combined").exists()
    stats = compute_stats(store)
    assert stats["attempts"] == 12 and set(stats["per_category"]) == {"box", "cylinder"}


def test_datasets_split_by_object(tmp_path):
    rng = np.random.default_rng(2)
    store = AttemptStore(tmp_path / "s.zarr", create=True)
    for i, name in enumerate(["box_00", "box_01", "cylinder_00", "mug_00", "bowl_00"]):
        rows = _fake_rows(3, rng)
        rows["state"][:, 3:7] = [1, 0, 0, 0]
        rows["success"][:] = [True, False, False]
        store.write_shard(f"{name}__0000", rows, dict(_attrs(name), category=name.split("_")[0]))
    write_pairs(store, "combined", PAPER_PAIRING)  # random states: no distance bound
    train = GraspAttemptDataset(store, "train", val_fraction=0.4)
    val = GraspAttemptDataset(store, "val", val_fraction=0.4)
    assert len(train) + len(val) == 15 and len(val) > 0
    assert not set(train._t["object_index"].tolist()) & set(val._t["object_index"].tolist())
    item = train[0]
    assert item["p_obj"].shape == (1024, 6) and item["contact_map"].dtype.__str__() == "torch.int64"
    pairs = AdaptationPairDataset(store, "all")
    assert len(pairs) == 10  # two failures per object, each paired with its object's one success
    assert pairs[0]["correction"].shape == (28,)
    assert validation_objects(["a", "b"], 0.5, 0) != {"a", "b"}
    _, files = write_report(store)
    assert all(f.exists() for f in files)


@pytest.mark.slow
def test_ray_gives_the_same_records_as_the_process_pool(tmp_path):
    import ray  # a test dependency (pyproject [test])

    scenario = _scenario()
    cfg = CollectConfig(attempts_per_shard=2, heuristic_per_shard=1, synthesis_per_shard=0)
    results = {}
    for mode in ("pool", "ray"):
        store = AttemptStore(tmp_path / f"{mode}.zarr", create=True)
        tasks = plan_tasks(str(store.path), ["box_00"], 4, 5, scenario, cfg, provenance(5))
        if mode == "ray":
            ray.init(num_cpus=2, include_dashboard=False, _node_ip_address="127.0.0.1", log_to_driver=False)
            try:
                list(run_tasks(tasks, ray_address="auto"))
            finally:
                ray.shutdown()
        else:
            list(run_tasks(tasks, workers=2))
        results[mode] = store.read_all()[0]
    for f in FIELDS:
        if f == "wall_time":
            continue
        np.testing.assert_array_equal(results["pool"][f], results["ray"][f], err_msg=f)


def test_learned_candidates_are_the_deployed_proposers_grasp(tmp_path):
    """`learned_per_shard`: the shard's first attempt is the shipped learned proposer's grasp on the shard's
    cloud (source "learned"), then perturbations around it or around any success."""
    from adadex_drake.data.collector import run_tasks
    from adadex_drake.data.schema import SOURCES
    cfg = CollectConfig(attempts_per_shard=2, heuristic_per_shard=0, synthesis_per_shard=0, learned_per_shard=1)
    store = AttemptStore(tmp_path / "learned.zarr", create=True)
    tasks = plan_tasks(str(store.path), ["box_00"], 2, 0, _scenario(), cfg, provenance(0))
    list(run_tasks(tasks, workers=1))
    rows, meta = store.read_all(fields=["source", "target", "parent"])
    assert list(rows["source"]) == [SOURCES["learned"], SOURCES["perturbation"]]
    # The recorded target is the proposer's grasp, clamped to the joint limits like every command.
    from adadex_drake.hand.state import HandState
    g = HandState.from_vector(rows["target"][0])
    assert np.all(np.isfinite(rows["target"][0])) and np.linalg.norm(g.p) < 0.3  # frame C: near the object
    with pytest.raises(ValueError, match="learned"):
        CollectConfig(attempts_per_shard=1, heuristic_per_shard=1, synthesis_per_shard=0,
                      learned_per_shard=1).validate()


def test_learned_candidates_can_be_the_grasp_decoded_from_the_map(tmp_path):
    """`learned_decoded`: the shard's learned attempt is the deployed first grasp (the map-decoded one, the
    best of `MapGraspProposer`'s ranked candidates), not the regressed grasp of the same cloud."""
    from adadex_drake.data.collector import run_tasks
    from adadex_drake.data.schema import SOURCES
    from adadex_drake.hand.state import HandState
    targets = {}
    for decoded in (False, True):
        cfg = CollectConfig(attempts_per_shard=1, heuristic_per_shard=0, synthesis_per_shard=0, learned_per_shard=1,
                            learned_decoded=decoded)
        store = AttemptStore(tmp_path / f"decoded_{decoded}.zarr", create=True)
        list(run_tasks(plan_tasks(str(store.path), ["box_00"], 1, 0, _scenario(), cfg, provenance(0)), workers=1))
        rows, _ = store.read_all(fields=["source", "target"])
        assert list(rows["source"]) == [SOURCES["learned"]]
        targets[decoded] = HandState.from_vector(rows["target"][0])
    assert np.linalg.norm(targets[True].p - targets[False].p) > 1e-3  # another grasp: the decoder ran
    assert np.linalg.norm(targets[True].p) < 0.3  # frame C: near the object


@pytest.mark.slow
def test_worker_pools_are_replaced_in_chunks_without_hanging(tmp_path, monkeypatch):
    """Workers are recycled by running the shards in chunks of workers x SHARDS_PER_WORKER, a fresh pool per
    chunk (with `max_tasks_per_child`, Python 3.11's pool hangs once every worker reached its limit,
    CPython gh-115634). Here 3 shards, 2 workers, 1 shard per worker: two pools, every shard done."""
    import adadex_drake.data.collector as collector
    monkeypatch.setattr(collector, "SHARDS_PER_WORKER", 1)
    cfg = CollectConfig(attempts_per_shard=1, heuristic_per_shard=1, synthesis_per_shard=0)
    store = AttemptStore(tmp_path / "chunks.zarr", create=True)
    tasks = plan_tasks(str(store.path), ["box_00", "cylinder_00", "box_01"], 1, 0, _scenario(), cfg, provenance(0))
    done = list(run_tasks(tasks, workers=2))
    assert sorted(s.name for s in done) == sorted(store.shard_names()) and len(done) == 3


def test_collect_plans_the_training_extras_only_with_their_split():
    from adadex_drake.objects import TRAIN_EXTRA_SPLIT, list_objects, list_training_extras
    from adadex_drake.objects.selection import resolve_objects  # what collect --split / --objects reads

    extras = [o.key for o in resolve_objects(TRAIN_EXTRA_SPLIT, None)]
    assert extras == [e.name for e in list_training_extras()] and "bottle_x03" in extras
    everything = [o.key for o in resolve_objects("all", None)]
    assert len(everything) == len(list_objects()) and not set(extras) & set(everything)
    named = resolve_objects("seen", "bottle_x03,box_00")  # by name, like any object
    assert [(o.key, o.split) for o in named] == [("bottle_x03", TRAIN_EXTRA_SPLIT), ("box_00", "seen")]


def test_collect_on_a_folder_of_the_users_meshes(tmp_path):
    """`collect --objects DIR`: a user's mesh files are collected on like registry objects; the shard is
    named by the file's stem and records split and category "user" and the file it came from; a file that
    cannot be imported is skipped with its reason (or stops the command with --strict)."""
    import trimesh

    from adadex_drake.objects import MeshImportError
    from adadex_drake.objects.selection import resolve_objects
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.box(extents=(0.05, 0.07, 0.09)).export(meshes / "crate.obj")
    (meshes / "broken.obj").write_text("v 0 0 0\nf 1 1 1\n")
    skipped = []
    objects = resolve_objects("seen", str(meshes), skipped=skipped)
    assert [o.key for o in objects] == ["crate"] and "broken.obj" in skipped[0]["file"]
    with pytest.raises(MeshImportError):
        resolve_objects("seen", str(meshes))
    cfg = CollectConfig(attempts_per_shard=1, heuristic_per_shard=1, synthesis_per_shard=0)
    store = AttemptStore(tmp_path / "user.zarr", create=True)
    list(run_tasks(plan_tasks(str(store.path), objects, 1, 0, _scenario(), cfg, provenance(0)), workers=1))
    rows, meta = store.read_all(fields=["success", "object_cloud"])
    assert [(m["object"], m["split"], m["category"]) for m in meta] == [("crate", "user", "user")]
    assert np.all(np.isfinite(rows["object_cloud"]))
    (name,) = store.shard_names()
    assert store.read_shard(name)[1]["object_spec"] == str((meshes / "crate.obj").resolve())
    # Resuming the store on the same file plans nothing new; on a changed file it is refused (by name).
    from adadex_drake.data.collector import changed_meshes
    done = store.finished_shards(repair=False)
    assert changed_meshes(plan_tasks(str(store.path), objects, 1, 0, _scenario(), cfg, provenance(0)), done) == []
    trimesh.creation.box(extents=(0.05, 0.07, 0.10)).export(meshes / "crate.obj")
    edited = resolve_objects("seen", str(meshes), skipped=[])
    (why,) = changed_meshes(plan_tasks(str(store.path), edited, 1, 0, _scenario(), cfg, provenance(0)), done)
    assert why.startswith("crate: shard 0")
