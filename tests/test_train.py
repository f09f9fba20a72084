"""The training CLI: all four models on a tiny synthetic store, outputs, resume, ablations, bad input."""

import csv
import json

import numpy as np
import pytest
import torch

from adadex_drake.data.pairs import METRICS, PAPER_PAIRING, write_pairs
from adadex_drake.data.schema import FIELDS
from adadex_drake.data.store import AttemptStore
from adadex_drake.hand.spec import shadow_hand_spec
from adadex_drake.models.checkpoints import load_checkpoint, read_checkpoint_meta, save_checkpoint
from adadex_drake.train import main
from adadex_drake.training.ablations import ABLATIONS, MODELS
from adadex_drake.training.metrics import confusion_matrix, iou_metrics, state_errors
from adadex_drake.training.tasks import dense_tactile_cloud

torch.set_num_threads(1)

OBJECTS = ("box_00", "box_01", "cylinder_00", "bottle_00", "mug_00")
ATTEMPTS = 8  # per object, half successes
KINDS = {"cmap": "contact_map", "pose": "pose_generator", "classifier": "classifier", "adapter": "adapter"}
FAST = ["--epochs", "1", "--batch-size", "8", "--model-config", "tiny"]


def _unit(q):
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _rows(n: int, rng: np.random.Generator) -> dict:
    """Plausible attempts on one object placement (frame C, metres): shared object cloud, sparse contact
    maps with pad ids 1..6, unit quaternions, joints inside the limits, half of them successes."""
    spec = shadow_hand_spec()
    lo, hi = np.array(spec.lower_limits()), np.array(spec.upper_limits())
    N, M = FIELDS["object_cloud"][0][0], FIELDS["hand_cloud"][0][0]
    xyz = rng.normal(size=(N, 3)) * 0.03
    rgb = rng.uniform(size=(N, 3))
    cloud = np.repeat(np.concatenate([xyz, rgb], 1)[None], n, axis=0)
    cmap = np.where(rng.uniform(size=(n, N)) < 0.08, rng.integers(1, 7, size=(n, N)), 0)
    force = rng.uniform(0, 12, size=(n, 6))
    intensity = np.minimum(force / 10.0, 1.0)
    k = np.where(rng.uniform(size=(n, N)) < 0.08, rng.integers(1, 7, size=(n, N)), 0)
    c = np.where(k[..., None] > 0, intensity[:, None, :], 0.0)
    p_vt = np.concatenate([cloud, k[..., None], c], axis=-1)
    hand = np.concatenate([rng.normal(size=(n, M, 3)) * 0.05, rng.integers(1, 7, size=(n, M, 1))], -1)
    q = _unit(np.array([1.0, 0, 0, 0]) + rng.normal(size=(n, 4)) * 0.2)
    state = np.concatenate([rng.normal(size=(n, 3)) * 0.05 + [0, 0, 0.1], q, rng.uniform(lo, hi, size=(n, 22))], 1)
    target = state + rng.normal(size=state.shape) * 0.01
    target[:, 3:7] = _unit(target[:, 3:7])
    success = np.arange(n) % 2 == 0
    values = {
        "object_cloud": cloud, "p_vt": p_vt, "contact_map": cmap, "hand_cloud": hand, "state": state,
        "target": target, "force": force, "intensity": intensity, "in_contact": force > 1.0,
        "contact_points": rng.normal(size=(n, 6, 3)) * 0.03, "X_CO": np.tile([0, 0, 0, 1, 0, 0, 0.0], (n, 1)),
        "success": success, "outcome": np.where(success, 0, 1), "object_rise": np.where(success, 0.19, 0.0),
        "slip": np.zeros(n), "slip_angle": np.zeros(n), "sim_time": np.full(n, 4.0), "wall_time": np.ones(n),
        "source": np.zeros(n), "parent": np.full(n, -1), "attempt_seed": np.arange(n)}
    return {f: np.asarray(values[f]).astype(dtype) for f, (_, dtype, _) in FIELDS.items()}


def _attrs(obj: str, n: int) -> dict:
    return {"object": obj, "category": obj.split("_")[0], "split": "seen", "contact": "point", "shard_index": 0,
            "shard_seed": 1, "num_unreachable": 0, "reasons": [""] * n, "p_WC": [0, 0, 0],
            "X_CO_rest": [0, 0, 0, 1, 0, 0, 0]}


def _make_store(path, objects=OBJECTS, successes=True):
    rng = np.random.default_rng(0)
    store = AttemptStore(path, create=True)
    for obj in objects:
        rows = _rows(ATTEMPTS, rng)
        if not successes:
            rows["success"][:] = False
        store.write_shard(f"{obj}__0000", rows, _attrs(obj, ATTEMPTS))
    for metric in METRICS:
        write_pairs(store, metric, PAPER_PAIRING)  # random synthetic states: no distance bound
    return store


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    return _make_store(tmp_path_factory.mktemp("store") / "s.zarr").path


@pytest.fixture(scope="module")
def run_all(store, tmp_path_factory):
    """`train all --epochs 1` once for the module (tiny networks)."""
    out = tmp_path_factory.mktemp("runs") / "r"
    assert main(["all", "--data", str(store), "--out", str(out), *FAST]) == 0
    return out


def _csv(path):
    with open(path) as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_train_all_writes_checkpoints_metrics_and_curves(run_all, store):
    for model in MODELS:
        d = run_all / model
        for name in ("best.safetensors", "best.json", "last.safetensors", "last.json", "metrics.csv", "curves.png",
                     "train_state.pt", "summary.json"):
            assert (d / name).is_file(), f"{model}: {name} missing"
        for ck in ("best", "last"):
            m = load_checkpoint(d / ck, expected_kind=KINDS[model])
            assert m.num_points == 1024
        rows = _csv(d / "metrics.csv")
        assert [r["epoch"] for r in rows] == ["1"]
        assert "train_loss" in rows[0] and "val_loss" in rows[0]
        s = json.loads((d / "summary.json").read_text())
        assert s["epochs_done"] == 1 and s["seed"] == 0 and s["git_revision"]
        assert s["data"]["attempts"] == len(OBJECTS) * ATTEMPTS and s["data"]["path"] == str(store)
        assert s["baseline_value"] is not None and s["main_metric"] in rows[0]
    cm = _csv(run_all / "cmap" / "metrics.csv")[0]
    assert {"val_miou", "val_contact_iou"} <= set(cm)
    assert json.loads((run_all / "cmap" / "summary.json").read_text())["baselines"]["baseline_none_miou"] == 0.0
    assert {"val_pos_err", "val_rot_err", "val_joint_mse"} <= set(_csv(run_all / "pose" / "metrics.csv")[0])
    cl = _csv(run_all / "classifier" / "metrics.csv")[0]
    assert {"val_accuracy", "val_precision", "val_recall", "val_auroc", "val_ece"} <= set(cl)
    assert (run_all / "classifier" / "reliability.png").is_file()
    ad = _csv(run_all / "adapter" / "metrics.csv")[0]
    assert {"val_d", "val_p_success_before", "val_p_success_after", "train_classifier_term"} <= set(ad)
    meta = read_checkpoint_meta(run_all / "adapter" / "best")
    assert meta["model_config"]["classifier_weight"] == pytest.approx(0.1)
    assert meta["normalization"]["state_features.stat_pos_std"] != [0.1, 0.1, 0.1]  # train stats were set


def test_finished_run_is_a_noop(run_all, store, capsys):
    state = run_all / "cmap" / "train_state.pt"
    before = state.stat().st_mtime_ns
    assert main(["cmap", "--data", str(store), "--out", str(run_all), *FAST]) == 0
    assert state.stat().st_mtime_ns == before
    assert "nothing to do" in capsys.readouterr().out


@pytest.mark.slow
def test_resume_continues_and_matches_an_uninterrupted_run(store, tmp_path, capsys):
    args = ["cmap", "--data", str(store), "--batch-size", "8", "--model-config", "tiny"]
    a, b = tmp_path / "a", tmp_path / "b"
    assert main([*args, "--out", str(a), "--epochs", "1"]) == 0
    assert main([*args, "--out", str(a), "--epochs", "2"]) == 0
    assert "resuming after epoch 1" in capsys.readouterr().out
    assert [r["epoch"] for r in _csv(a / "cmap" / "metrics.csv")] == ["1", "2"]
    mtime = (a / "cmap" / "train_state.pt").stat().st_mtime_ns
    assert main([*args, "--out", str(a), "--epochs", "2"]) == 0  # a third identical call: no-op
    assert (a / "cmap" / "train_state.pt").stat().st_mtime_ns == mtime
    assert "nothing to do" in capsys.readouterr().out
    assert main([*args, "--out", str(b), "--epochs", "2"]) == 0
    wa, wb = load_checkpoint(a / "cmap" / "last").state_dict(), load_checkpoint(b / "cmap" / "last").state_dict()
    for k in wa:
        torch.testing.assert_close(wa[k], wb[k], msg=k)
    with pytest.raises(SystemExit, match="other settings.*lr"):  # resuming with another learning rate
        main([*args, "--out", str(a), "--epochs", "3", "--lr", "0.01"])


@pytest.mark.slow
def test_ablations_land_in_their_own_folders(run_all, store):
    out = str(run_all)
    assert main(["all", "--data", str(store), "--out", out, "--ablation", "dense_tactile", *FAST]) == 0
    clf = load_checkpoint(run_all / "classifier-dense_tactile" / "best", expected_kind="classifier")
    assert clf.config["dense_tactile"] and clf.feature_layout()["p_vt"][-1] == "f"
    ad = load_checkpoint(run_all / "adapter-dense_tactile" / "best", expected_kind="adapter")
    assert ad.config["dense_tactile"]
    assert not (run_all / "cmap-dense_tactile").exists()  # not changed by this ablation
    assert main(["classifier", "--data", str(store), "--out", out, "--ablation", "image", *FAST]) == 0
    assert load_checkpoint(run_all / "classifier-image" / "best").KIND == "image_classifier"
    with pytest.raises(SystemExit, match="does not change the cmap"):
        main(["cmap", "--data", str(store), "--out", out, "--ablation", "object_only", *FAST])


def test_ablation_table_is_consistent():
    for name, a in ABLATIONS.items():
        assert a.models and set(a.models) <= set(MODELS), name


def test_bad_input_gives_clear_errors(run_all, store, tmp_path):
    with pytest.raises(SystemExit, match="does not exist"):
        main(["cmap", "--data", str(tmp_path / "missing.zarr"), "--out", str(tmp_path / "r")])
    failures = _make_store(tmp_path / "failures.zarr", objects=OBJECTS[:3], successes=False).path
    with pytest.raises(SystemExit, match="no successful attempts"):
        main(["cmap", "--data", str(failures), "--out", str(tmp_path / "r"), *FAST])
    with pytest.raises(SystemExit, match="no adaptation pairs"):
        main(["adapter", "--data", str(failures), "--out", str(tmp_path / "r"), "--lambda-cls", "0", *FAST])
    # A classifier for another P_vt layout (no tactile columns) cannot score the default adapter's input.
    from adadex_drake.models.classifier import GraspClassifier
    from adadex_drake.training.tasks import MODEL_PRESETS
    other = GraspClassifier(tactile_features=False, **MODEL_PRESETS["tiny"]["classifier"])
    save_checkpoint(other, tmp_path / "other")
    with pytest.raises(SystemExit, match="columns"):
        main(["adapter", "--data", str(store), "--out", str(tmp_path / "r2"), "--classifier", str(tmp_path / "other"),
              *FAST])
    with pytest.raises(SystemExit, match="needs a trained classifier"):
        main(["adapter", "--data", str(store), "--out", str(tmp_path / "r3"), *FAST])


def test_init_fine_tunes_from_a_checkpoint_and_refuses_one_that_does_not_fit(run_all, store, tmp_path, capsys):
    from adadex_drake.models.checkpoints import load_checkpoint
    start = run_all / "classifier" / "best"
    out = tmp_path / "ft"
    # lr ~0: one epoch of "fine-tuning" keeps the initial weights, so the run started from the checkpoint.
    assert main(["classifier", "--data", str(store), "--out", str(out), "--init", str(start), "--lr", "1e-12",
                 "--bn-batches", "0", *FAST]) == 0
    assert "initialised classifier from" in capsys.readouterr().out
    a = load_checkpoint(start, expected_kind="classifier").state_dict()
    b = load_checkpoint(out / "classifier" / "best", expected_kind="classifier").state_dict()
    for k in a:
        if a[k].dtype.is_floating_point and "running" not in k:
            assert np.allclose(a[k].numpy(), b[k].numpy(), atol=1e-6), k
    # A checkpoint of another architecture (the default preset, not tiny) is refused, naming --model-config.
    from adadex_drake.models.classifier import GraspClassifier
    from adadex_drake.training.tasks import MODEL_PRESETS
    other = GraspClassifier(**{**MODEL_PRESETS["tiny"]["classifier"], "d_model": 16})
    save_checkpoint(other, tmp_path / "other")
    with pytest.raises(SystemExit, match="model-config"):
        main(["classifier", "--data", str(store), "--out", str(tmp_path / "ft2"), "--init", str(tmp_path / "other"),
              *FAST])
    with pytest.raises(SystemExit, match="--init fine-tunes one"):
        main(["all", "--data", str(store), "--out", str(tmp_path / "ft3"), "--init", str(start), *FAST])


def test_metrics_on_hand_made_cases():
    target = torch.tensor([0, 0, 1, 1, 2, 2])
    pred = torch.tensor([0, 1, 1, 1, 0, 2])
    m = iou_metrics(confusion_matrix(pred, target, 3))
    assert m["iou_1"] == pytest.approx(2 / 3) and m["iou_2"] == pytest.approx(1 / 2)
    assert m["miou"] == pytest.approx((2 / 3 + 1 / 2) / 2)
    assert m["contact_iou"] == pytest.approx(3 / 5)
    assert iou_metrics(confusion_matrix(torch.zeros_like(target), target, 3))["miou"] == 0.0
    a = torch.zeros(1, 29)
    a[0, 3] = 1.0
    b = a.clone()
    b[0, 0], b[0, 7] = 0.03, 0.4  # 3 cm, 0.4 rad on one joint, same orientation
    e = state_errors(a, b)
    assert float(e["d"]) == pytest.approx(10 * 0.03 + 0.4) and float(e["rot"]) == pytest.approx(0.0, abs=1e-6)


def test_dense_tactile_cloud_puts_pad_force_on_its_points():
    p_vt = torch.zeros(1, 4, 13)
    p_vt[0, :, 6] = torch.tensor([0.0, 1.0, 5.0, 6.0])
    force = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]])
    d = dense_tactile_cloud(p_vt, force)
    assert d.shape == (1, 4, 8)
    assert d[0, :, 7].tolist() == [0.0, 1.0, 5.0, 6.0]


def test_batchnorm_statistics_are_reestimated_with_the_current_weights():
    from adadex_drake.models.pointnet2 import MLP
    from adadex_drake.training.loop import recalibrate_batchnorm

    class _Task:  # the two hooks recalibrate_batchnorm uses
        def prepare(self, batch, device):
            return batch

        def stats_forward(self, model, batch):
            model(batch)

    g = torch.Generator().manual_seed(0)
    torch.manual_seed(0)
    mlp = MLP(8, [16, 4], norm="batch")
    x = torch.randn(2000, 8, generator=g) * 3 + 1
    for bn in mlp.norms:
        if hasattr(bn, "running_mean"):
            bn.running_mean.fill_(5.0)  # stale statistics
    assert recalibrate_batchnorm(_Task(), mlp, [x, x[:10]], "cpu", 1) == 1  # at most max_batches
    with torch.no_grad():
        train_out = mlp.train()(x)
        eval_out = mlp.eval()(x)
    torch.testing.assert_close(eval_out, train_out, atol=2e-3, rtol=2e-3)
    assert mlp.norms[0].momentum == 0.1  # restored


def test_pose_cmap_source_scores_the_pose_generator_as_its_validation_does(run_all, store, tmp_path, capsys):
    """The measured-map row reproduces the training CLI's val_pose_cost and the mean-pose row its reference;
    the predicted and empty maps are scored on the same validation successes."""
    from adadex_drake.training import pose_cmap_source
    out = tmp_path / "sources.json"
    assert pose_cmap_source.main(["--data", str(store), "--weights", str(run_all), "--json", str(out)]) == 0
    res = json.loads(out.read_text())["metrics"]
    assert set(res) == {"measured", "predicted", "predicted, density-matched", "measured, other sample", "none",
                        "mean pose"}
    val = _csv(run_all / "pose" / "metrics.csv")[0]
    assert res["measured"]["pose_cost"] == pytest.approx(float(val["val_pose_cost"]), rel=1e-4)
    baselines = json.loads((run_all / "pose" / "summary.json").read_text())["baselines"]
    assert res["mean pose"]["pose_cost"] == pytest.approx(baselines["baseline_mean_pose_cost"], rel=1e-4)
    assert 0.0 <= res["predicted"]["point_contact_agreement"] <= 1.0
    assert "measured" in capsys.readouterr().out
    assert pose_cmap_source.main(["--data", str(tmp_path / "missing.zarr"), "--weights", str(run_all)]) == 2
    assert pose_cmap_source.main(["--data", str(store), "--weights", str(tmp_path)]) == 2  # no checkpoints there


def test_grasp_cmap_trains_on_every_attempt_against_the_geometric_reference(store, tmp_path):
    """`train grasp_cmap`: every attempt is a sample (successes and failures), the summary has the
    geometric reference, the checkpoint is conditioned on the grasp; `all` does not train it."""
    from adadex_drake.training.tasks import geometry_labels

    out = tmp_path / "r"
    assert main(["grasp_cmap", "--data", str(store), "--out", str(out), *FAST]) == 0
    summary = json.loads((out / "grasp_cmap" / "summary.json").read_text())
    n_objects_val = len(summary["data"]["validation_objects"])
    assert summary["data"]["train_samples"] + summary["data"]["val_samples"] == len(OBJECTS) * ATTEMPTS
    assert summary["data"]["val_samples"] == n_objects_val * ATTEMPTS  # failures included
    for key in ("baseline_geometry_miou", "baseline_geometry_contact_iou", "baseline_prior_loss"):
        assert key in summary["baselines"]
    model = load_checkpoint(out / "grasp_cmap" / "best", expected_kind="contact_map")
    assert model.condition_on_grasp
    torch.testing.assert_close(model.stat_class_weights, torch.ones(7))  # plain cross-entropy
    final = summary["final"]
    assert float(model.stat_contact_threshold) == pytest.approx(final["val_threshold"])
    assert 0 < final["val_threshold"] <= 0.5
    assert 0 <= final["val_threshold_contact_iou"] <= 1
    # The geometric reference on a hand-made case: a point on each pad gets that pad, a far one none.
    s = torch.as_tensor(_rows(1, np.random.default_rng(1))["target"], dtype=torch.float32)
    pads, _ = model.kinematics.pad_poses(s)
    xyz = torch.cat([pads[0], pads[0].mean(0, keepdim=True) + torch.tensor([[0.0, 0.0, 1.0]])])[None]
    assert geometry_labels(model, xyz, s).tolist() == [[1, 2, 3, 4, 5, 6, 0]]
    assert "grasp_cmap" not in MODELS  # `train all` trains the four models only
