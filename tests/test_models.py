"""The learned models: shapes, point-order invariance, overfitting a tiny batch, checkpoints, sampling,
and the torch state algebra against `HandState`.

Models are built with tiny widths and 128-point clouds so each test runs in a few seconds on one thread.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from adadex_drake.hand.spec import HAND_ID, shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.models.adapter import GraspAdapter, make_success_prob
from adadex_drake.models.checkpoints import CheckpointError, load_checkpoint, read_checkpoint_meta, save_checkpoint
from adadex_drake.models.classifier import GraspClassifier, classification_metrics
from adadex_drake.models.common import P_VT_COLUMNS
from adadex_drake.models.contact_map import ContactMapModel, inverse_sqrt_class_weights
from adadex_drake.models.image_classifier import ImageGraspClassifier, render_tactile_views
from adadex_drake.models.pointnet2 import (
    MLP,
    PointNet2Encoder,
    PointNet2Segmenter,
    SetAbstraction,
    ball_query,
    farthest_point_sample,
    gather_points,
)
from adadex_drake.models.pose_generator import GraspPoseGenerator
from adadex_drake.models.state_torch import (
    apply_correction_torch,
    correction_between_torch,
    matrix_to_quat,
    matrix_to_rot6d,
    quat_to_matrix,
    rot6d_to_matrix,
)

torch.set_num_threads(1)

N, M, B = 128, 64, 4
SA = ((32, 0.03, 8, (16, 16)), (8, 0.08, 8, (32, 32)))
HAND_SA = ((16, 0.05, 8, (16, 16)), (8, 0.1, 8, (32, 32)))
GLOBAL = (32, 64)
SPEC = shadow_hand_spec()
LOWER = torch.tensor(SPEC.lower_limits(), dtype=torch.float32)
UPPER = torch.tensor(SPEC.upper_limits(), dtype=torch.float32)

TINY = {
    "contact_map": lambda **kw: ContactMapModel(num_points=N, sa=SA, global_widths=GLOBAL,
                                                fp_widths=((32,), (32,), (32,)), head_widths=(32,), **kw),
    "pose_generator": lambda **kw: GraspPoseGenerator(num_points=N, sa=SA, global_widths=GLOBAL,
                                                      head_widths=(64, 64), **kw),
    "classifier": lambda **kw: GraspClassifier(num_points=N, hand_points=M, obj_sa=SA, hand_sa=HAND_SA,
                                               global_widths=GLOBAL, d_model=32, heads=2, state_widths=(32,),
                                               head_widths=(64,), **kw),
    "image_classifier": lambda **kw: ImageGraspClassifier(num_points=N, image_size=32, channels=(8, 16),
                                                          state_widths=(32,), head_widths=(32,), **kw),
    "adapter": lambda **kw: GraspAdapter(num_points=N, sa=SA, global_widths=GLOBAL, state_widths=(32,),
                                         cond_dim=64, hidden=64, num_blocks=2, time_dim=16, **kw),
}


def _random_states(b: int, g: torch.Generator) -> torch.Tensor:
    p = torch.randn(b, 3, generator=g) * 0.08
    q = torch.nn.functional.normalize(torch.randn(b, 4, generator=g), dim=-1)
    j = LOWER + (UPPER - LOWER) * torch.rand(b, 22, generator=g)
    return torch.cat([p, q, j], dim=-1)


def _batch(seed: int = 0, b: int = B) -> dict[str, torch.Tensor]:
    """A fake batch with the dataset's keys (object frame O, metres)."""
    g = torch.Generator().manual_seed(seed)
    xyz = torch.randn(b, N, 3, generator=g) * 0.03
    rgb = torch.rand(b, N, 3, generator=g)
    cmap = torch.where(torch.rand(b, N, generator=g) < 0.15, torch.randint(1, 7, (b, N), generator=g),
                       torch.zeros(b, N, dtype=torch.long))
    intensity = torch.rand(b, 6, generator=g)
    p_vt = torch.cat([xyz, rgb, cmap[..., None].float(), (cmap[..., None] > 0) * intensity[:, None]], dim=-1)
    hand = torch.cat([torch.randn(b, M, 3, generator=g) * 0.05,
                      torch.randint(1, 7, (b, M, 1), generator=g).float()], dim=-1)
    state_f = _random_states(b, g)
    corr = torch.cat([torch.randn(b, 3, generator=g) * 0.01, torch.randn(b, 3, generator=g) * 0.1,
                      torch.randn(b, 22, generator=g) * 0.1], dim=-1)
    state_s = apply_correction_torch(state_f, corr, LOWER, UPPER)
    return {"p_obj": torch.cat([xyz, rgb], -1), "contact_map": cmap, "p_vt": p_vt, "hand_cloud": hand,
            "state": state_s, "intensity": intensity, "force": intensity * 10,
            "success": (torch.arange(b) % 2).float(),
            "p_vt_f": p_vt, "hand_cloud_f": hand, "state_f": state_f, "state_s": state_s,
            "correction": correction_between_torch(state_f, state_s), "distance": torch.ones(b)}


def _forward(kind: str, model, batch):
    if kind == "contact_map":
        return model(batch["p_obj"])
    if kind == "pose_generator":
        return model(batch["p_obj"], batch["contact_map"])
    if kind in ("classifier", "image_classifier"):
        return model(batch["p_vt"], batch["hand_cloud"], batch["state"])
    return model.sample(batch["p_vt_f"], batch["state_f"], generator=torch.Generator().manual_seed(3))


# ---- PointNet++ ----------------------------------------------------------------------------------------
def test_fps_backends_agree_and_start_is_geometric():
    g = torch.Generator().manual_seed(1)
    xyz = torch.randn(3, 200, 3, generator=g)
    a = farthest_point_sample(xyz, 50, backend="fpsample")
    b = farthest_point_sample(xyz, 50, backend="torch")
    assert a.dtype == torch.int64 and a.shape == (3, 50)
    assert torch.equal(a, b)
    far = ((xyz - xyz.mean(1, keepdim=True)) ** 2).sum(-1).argmax(1)
    assert torch.equal(a[:, 0], far)
    assert all(len(set(row.tolist())) == 50 for row in a)


def test_ball_query_keeps_nearest_inside_radius():
    xyz = torch.tensor([[[0.0, 0, 0], [0.1, 0, 0], [0.02, 0, 0], [0.01, 0, 0], [0.5, 0, 0]]])
    idx = ball_query(xyz, xyz[:, :1], radius=0.05, nsample=4)
    assert sorted(idx[0, 0].tolist()) == [0, 0, 2, 3]  # 1 and 4 are outside: replaced by the nearest (0)


def test_ball_query_backends_agree():
    g = torch.Generator().manual_seed(3)
    xyz = torch.randn(2, 300, 3, generator=g) * 0.05
    centers = xyz[:, :40]
    a = ball_query(xyz, centers, 0.04, 16, backend="numpy").sort(-1).values
    b = ball_query(xyz, centers, 0.04, 16, backend="torch").sort(-1).values
    assert a.shape == (2, 40, 16) and torch.equal(a, b)


@pytest.mark.parametrize("norm", ["batch", "layer"])
def test_encoders_are_point_order_invariant(norm):
    torch.manual_seed(0)
    enc = PointNet2Encoder(3, sa=SA, global_widths=GLOBAL, norm=norm).eval()
    seg = PointNet2Segmenter(3, sa=SA, global_widths=GLOBAL, fp_widths=((32,), (32,), (16,)), norm=norm).eval()
    g = torch.Generator().manual_seed(2)
    xyz, f = torch.randn(2, N, 3, generator=g) * 0.03, torch.rand(2, N, 3, generator=g)
    perm = torch.randperm(N, generator=g)
    with torch.no_grad():
        out, out_p = enc(xyz, f), enc(xyz[:, perm], f[:, perm])
        seg_out, seg_p = seg(xyz, f), seg(xyz[:, perm], f[:, perm])
    assert out.shape == (2, GLOBAL[-1])
    torch.testing.assert_close(out, out_p, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(seg_out[:, perm], seg_p, atol=1e-5, rtol=1e-5)
    # A model (two encoders + attention) is invariant to the order of both clouds.
    clf = TINY["classifier"]().eval()
    batch = _batch()
    pm = torch.randperm(M, generator=g)
    with torch.no_grad():
        a = clf(batch["p_vt"], batch["hand_cloud"], batch["state"])
        b = clf(batch["p_vt"][:, perm], batch["hand_cloud"][:, pm], batch["state"])
    torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("training", [True, False])
def test_set_abstraction_matches_naive_grouping(training):
    """The per-point evaluation of the first layer equals the textbook MLP on grouped [Δxyz / r, f]."""
    torch.manual_seed(0)
    sa = SetAbstraction(16, 0.05, 8, 5, (12, 10))
    sa.train()
    xyz, f = torch.randn(2, 60, 3) * 0.05, torch.randn(2, 60, 5)
    sa(xyz, f)  # non-default running stats
    sa.train(training)
    new_xyz, out = sa(xyz, f)
    nbr = ball_query(xyz, new_xyz, 0.05, 8)
    g = torch.cat([(gather_points(xyz, nbr) - new_xyz[:, :, None]) / 0.05, gather_points(f, nbr)], dim=-1)
    x = g
    for lin, nrm in zip(sa.mlp.linears, sa.mlp.norms):
        x = torch.relu(nrm(lin(x)))
    torch.testing.assert_close(out, x.amax(dim=2), atol=1e-5, rtol=1e-5)


def test_mlp_folds_batch_norm_in_eval():
    torch.manual_seed(0)
    mlp = MLP(5, (8, 4), norm="batch")
    mlp.train()
    for _ in range(3):
        mlp(torch.randn(64, 5) * 3 + 1)
    mlp.eval()
    x = torch.randn(10, 5)
    ref = x
    for i, (lin, nrm) in enumerate(zip(mlp.linears, mlp.norms)):
        ref = torch.relu(nrm(lin(ref)))
    torch.testing.assert_close(mlp(x), ref, atol=1e-5, rtol=1e-5)


# ---- shapes and the ablation switches ----------------------------------------------------------------------
def test_shapes_dtypes_and_state_validity():
    torch.manual_seed(0)
    batch = _batch()
    cm = TINY["contact_map"]().eval()
    logits = cm(batch["p_obj"])
    assert logits.shape == (B, N, 7) and logits.dtype == torch.float32
    labels, prob = cm.predict(batch["p_obj"])
    assert labels.shape == (B, N) and labels.dtype == torch.int64 and prob.shape == (B, N, 7)

    pg = TINY["pose_generator"]().eval()
    for cmap in (batch["contact_map"], prob):  # ids or class probabilities
        s0 = pg(batch["p_obj"], cmap)
        assert s0.shape == (B, 29) and s0.dtype == torch.float32
        q = s0[:, 3:7]
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(B))
        assert (q[:, 0] >= 0).all()
        assert ((s0[:, 7:] >= LOWER) & (s0[:, 7:] <= UPPER)).all()

    clf = TINY["classifier"]().eval()
    y = clf(batch["p_vt"], batch["hand_cloud"], batch["state"])
    assert y.shape == (B,) and y.dtype == torch.float32
    p = clf.predict_proba(batch["p_vt"], batch["hand_cloud"], batch["state"])
    assert ((p > 0) & (p < 1)).all()

    ad = TINY["adapter"]().eval()
    d = ad.sample(batch["p_vt_f"], batch["state_f"], num_steps=4)
    assert d.shape == (B, 28) and d.dtype == torch.float32
    assert ad.sample(batch["p_vt_f"], batch["state_f"], num_samples=3, num_steps=2).shape == (B, 3, 28)
    s_new, delta = ad.refine(batch["p_vt_f"], batch["state_f"], num_steps=2)
    assert s_new.shape == (B, 29) and ((s_new[:, 7:] >= LOWER) & (s_new[:, 7:] <= UPPER)).all()

    ic = TINY["image_classifier"]().eval()
    assert ic(batch["p_vt"], None, batch["state"]).shape == (B,)


def test_ablation_switches():
    torch.manual_seed(0)
    batch = _batch()
    # contact_ids=False: 2-class contact map; the generator sees contact / no contact only.
    cm = TINY["contact_map"](contact_ids=False)
    assert cm(batch["p_obj"]).shape == (B, N, 2)
    cm.loss(batch)[0].backward()
    pg = TINY["pose_generator"](contact_ids=False).eval()
    relabel = torch.where(batch["contact_map"] > 0, 3, 0)  # any pad id: same input
    torch.testing.assert_close(pg(batch["p_obj"], batch["contact_map"]), pg(batch["p_obj"], relabel))
    # No contact map at all.
    pg = TINY["pose_generator"](use_contact_map=False).eval()
    assert pg(batch["p_obj"]).shape == (B, 29)
    assert "contact_map" not in pg.feature_layout()
    # Classifier variants.
    clf = TINY["classifier"](use_hand_cloud=False).eval()
    assert clf(batch["p_vt"], None, batch["state"]).shape == (B,)
    assert "hand_cloud" not in clf.feature_layout()
    clf = TINY["classifier"](tactile_features=False).eval()
    assert clf.feature_layout()["p_vt"] == ["x", "y", "z", "r", "g", "b"]
    torch.testing.assert_close(clf(batch["p_vt"], batch["hand_cloud"], batch["state"]),
                               clf(batch["p_vt"][..., :6], batch["hand_cloud"], batch["state"]))
    clf = TINY["classifier"](contact_ids=False).eval()
    other = batch["p_vt"].clone()
    other[..., 6] = torch.where(other[..., 6] > 0, 1.0, 0.0)
    torch.testing.assert_close(clf(batch["p_vt"], batch["hand_cloud"], batch["state"]),
                               clf(other, batch["hand_cloud"], batch["state"]))
    dense = torch.cat([batch["p_vt"][..., :7], batch["p_vt"][..., 7:8] * 10.0], dim=-1)  # x y z r g b k f
    clf = TINY["classifier"](dense_tactile=True).eval()
    assert clf.feature_layout()["p_vt"] == ["x", "y", "z", "r", "g", "b", "k", "f"]
    assert clf(dense, batch["hand_cloud"], batch["state"]).shape == (B,)
    with pytest.raises(ValueError, match="columns"):
        clf(batch["p_vt"], batch["hand_cloud"], batch["state"])
    ad = TINY["adapter"](dense_tactile=True, contact_ids=False).eval()
    assert ad.sample(dense, batch["state_f"], num_steps=2).shape == (B, 28)
    ic = TINY["image_classifier"](tactile_features=False, contact_ids=False)
    assert ic(batch["p_vt"], None, batch["state"]).shape == (B,)


def test_classifier_is_differentiable_in_hand_cloud_and_state():
    torch.manual_seed(0)
    batch = _batch()
    clf = TINY["classifier"]().eval()
    hand = batch["hand_cloud"].clone().requires_grad_(True)
    state = batch["state"].clone().requires_grad_(True)
    clf(batch["p_vt"], hand, state).sum().backward()
    assert hand.grad[..., :3].abs().sum() > 0 and torch.isfinite(hand.grad).all()
    assert state.grad.abs().sum() > 0 and torch.isfinite(state.grad).all()


# ---- training: each model overfits a tiny batch ------------------------------------------------------------
def _overfit(model, batch, steps: int, lr: float) -> tuple[float, float]:
    def fixed_loss():
        torch.manual_seed(123)  # the same timesteps / noise / latent samples before and after
        with torch.no_grad():
            return float(model.loss(batch)[0])

    model.train()
    before = fixed_loss()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    for _ in range(steps):
        loss, logs = model.loss(batch)
        assert np.isfinite(logs["loss"])
        opt.zero_grad()
        loss.backward()
        opt.step()
    return before, fixed_loss()


@pytest.mark.parametrize("kind,kw,steps,lr,ratio", [
    ("contact_map", {}, 100, 3e-3, 0.1),
    ("pose_generator", {}, 100, 3e-3, 0.05),
    ("pose_generator", {"latent_dim": 4}, 100, 3e-3, 0.05),
    ("classifier", {}, 60, 1e-3, 0.1),
    ("image_classifier", {}, 60, 3e-3, 0.1),
    ("adapter", {}, 100, 3e-3, 0.05),
    ("adapter", {"prediction_type": "epsilon"}, 100, 3e-3, 0.6),
])
def test_overfits_tiny_batch(kind, kw, steps, lr, ratio):
    torch.manual_seed(0)
    batch = _batch(b=4)
    if kind == "pose_generator":
        batch["success"] = torch.ones(4)
    model = TINY[kind](**kw)
    before, after = _overfit(model, batch, steps, lr)
    assert after < ratio * before, f"{kind}: loss {before:.4f} -> {after:.4f}"


def test_overfit_adapter_samples_its_target():
    """After overfitting, DDIM (10 steps, seeded) reproduces the target corrections."""
    torch.manual_seed(0)
    batch = _batch(b=4)
    ad = TINY["adapter"]()
    ad.set_correction_stats(batch["correction"].mean(0), batch["correction"].std(0))

    def sample_error():
        ad.eval()
        d = ad.sample(batch["p_vt_f"], batch["state_f"], num_steps=10, generator=torch.Generator().manual_seed(0))
        ad.train()
        return float(((ad.normalize(d) - ad.normalize(batch["correction"])) ** 2).mean())

    before = sample_error()
    _overfit(ad, batch, 100, 3e-3)
    after = sample_error()
    assert after < 0.05 and after < 0.1 * before, f"sample MSE {before:.4f} -> {after:.4f}"


def test_adapter_classifier_term_and_guidance():
    torch.manual_seed(0)
    batch = _batch()
    goal = torch.tensor([0.05, -0.02, 0.03])

    def success_prob(p_vt, state):  # a differentiable stand-in for the frozen classifier
        return torch.exp(-((state[:, :3] - goal) ** 2).sum(-1) / 0.01)

    ad = TINY["adapter"](classifier_weight=1.0)
    ad.set_correction_stats(torch.zeros(28), torch.full((28,), 0.05))
    loss, logs = ad.loss(batch, success_prob=success_prob)
    assert "classifier_term" in logs and 0.0 <= logs["classifier_term"] <= 1.0
    loss.backward()
    assert all(p.grad is not None for p in ad.denoiser.parameters())
    ad.zero_grad()
    ad.set_success_prob(success_prob)  # the generic path: loss(batch) alone
    assert "classifier_term" in ad.loss(batch)[1]
    assert "_success_prob" not in dict(ad.named_modules())
    # Classifier guidance moves samples towards higher success.
    ad.eval()
    kw = dict(num_steps=5, generator=torch.Generator().manual_seed(0))
    plain = ad.refine(batch["p_vt_f"], batch["state_f"], **kw)[0]
    kw["generator"] = torch.Generator().manual_seed(0)
    guided = ad.refine(batch["p_vt_f"], batch["state_f"], guidance=success_prob, guidance_scale=0.5, **kw)[0]
    assert success_prob(None, guided).mean() > success_prob(None, plain).mean()


def test_make_success_prob_freezes_classifier():
    torch.manual_seed(0)
    batch = _batch()
    clf = TINY["classifier"]()
    hand = batch["hand_cloud"]
    fn = make_success_prob(clf, lambda s: hand + 0.0 * s[:, None, :1])
    assert not clf.training and not any(p.requires_grad for p in clf.parameters())
    state = batch["state"].clone().requires_grad_(True)
    p = fn(batch["p_vt"], state)
    assert p.shape == (B,)
    p.sum().backward()
    assert state.grad.abs().sum() > 0


# ---- sampling --------------------------------------------------------------------------------------------
def test_adapter_temperature_zero_is_the_deterministic_path_and_target_conditioning_is_used():
    torch.manual_seed(0)
    batch = _batch()
    ad = TINY["adapter"](condition_on_target=True, inference_temperature=0.0).eval()
    target = _random_states(B, torch.Generator().manual_seed(5))

    def draw(seed, tgt=target, **kw):
        return ad.sample(batch["p_vt_f"], batch["state_f"], num_steps=4, target=tgt,
                         generator=torch.Generator().manual_seed(seed), **kw)

    # x_T = 0 and eta = 0: the seed no longer matters; at temperature 1 it does.
    torch.testing.assert_close(draw(1), draw(2), rtol=0, atol=0)
    assert not torch.allclose(draw(1, temperature=1.0), draw(2, temperature=1.0))
    # The commanded grasp is an input: another target, another correction.
    assert not torch.allclose(draw(1), draw(1, tgt=_random_states(B, torch.Generator().manual_seed(6))))
    with pytest.raises(ValueError, match="commanded grasp"):
        draw(1, tgt=None)
    with pytest.raises(ValueError, match="inference_temperature"):
        TINY["adapter"](inference_temperature=2.0)
    # Training reads the batch's commanded grasp.
    loss, _ = ad.train().loss({**batch, "target_f": target})
    assert torch.isfinite(loss)


def test_seeded_sampling_is_deterministic():
    torch.manual_seed(0)
    batch = _batch()
    ad = TINY["adapter"]().eval()

    def draw(seed, **kw):
        return ad.sample(batch["p_vt_f"], batch["state_f"], num_steps=4,
                         generator=torch.Generator().manual_seed(seed), **kw)

    torch.testing.assert_close(draw(7), draw(7), rtol=0, atol=0)
    assert not torch.allclose(draw(7), draw(8))
    torch.testing.assert_close(draw(7, eta=1.0), draw(7, eta=1.0), rtol=0, atol=0)
    torch.testing.assert_close(draw(7, sampler="ddpm"), draw(7, sampler="ddpm"), rtol=0, atol=0)
    pg = TINY["pose_generator"](latent_dim=4).eval()
    a = pg.sample(batch["p_obj"], batch["contact_map"], 5, generator=torch.Generator().manual_seed(1))
    b = pg.sample(batch["p_obj"], batch["contact_map"], 5, generator=torch.Generator().manual_seed(1))
    assert a.shape == (B, 5, 29)
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert a[:, 0].sub(a[:, 1]).abs().max() > 0  # different candidates
    with pytest.raises(ValueError, match="latent_dim"):
        TINY["pose_generator"]().sample(batch["p_obj"], batch["contact_map"], 2)


# ---- checkpoints -----------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", sorted(TINY))
def test_save_load_roundtrip(kind, tmp_path):
    torch.manual_seed(0)
    batch = _batch()
    model = TINY[kind]()
    model.train()
    model.loss(batch)  # move batch-norm running stats off their defaults
    if hasattr(model, "set_position_stats"):
        model.set_position_stats([0.01, 0.02, 0.03], [0.05, 0.06, 0.07])
    if kind == "adapter":
        model.set_correction_stats(torch.linspace(-0.01, 0.01, 28), torch.linspace(0.01, 0.1, 28))
    model.eval()
    path = save_checkpoint(model, tmp_path, {"lr": 1e-3, "epochs": 1}, {"val_loss": 0.5, "auroc": float("nan")})
    assert path == tmp_path / f"{kind}.json" and (tmp_path / f"{kind}.safetensors").is_file()
    assert not list(tmp_path.glob("*.tmp"))
    meta = json.loads(path.read_text())
    assert meta["kind"] == kind and meta["hand_id"] == HAND_ID and meta["num_points"] == N
    assert meta["training"]["lr"] == 1e-3 and meta["metrics"]["auroc"] is None
    if kind in ("classifier", "adapter"):
        assert meta["feature_layout"]["p_vt"] == list(P_VT_COLUMNS)
    loaded = load_checkpoint(tmp_path, expected_kind=kind, hand_id=HAND_ID, num_points=N)
    assert type(loaded) is type(model) and not loaded.training
    assert loaded.checkpoint_meta["metrics"]["val_loss"] == 0.5
    with torch.no_grad():
        torch.testing.assert_close(_forward(kind, loaded, batch), _forward(kind, model, batch), rtol=0, atol=0)
    # A prefix path works the same.
    save_checkpoint(model, tmp_path / "sub" / "best", {}, {})
    again = load_checkpoint(tmp_path / "sub" / "best.json", expected_kind=kind)
    with torch.no_grad():
        torch.testing.assert_close(_forward(kind, again, batch), _forward(kind, model, batch), rtol=0, atol=0)


def test_mismatched_checkpoints_are_rejected(tmp_path):
    torch.manual_seed(0)
    model = TINY["classifier"]()
    prefix = tmp_path / "clf"
    save_checkpoint(model, prefix, {}, {})
    load_checkpoint(prefix, expected_kind="classifier", hand_id=HAND_ID, num_points=N,
                    feature_layout={"p_vt": list(P_VT_COLUMNS)})
    with pytest.raises(CheckpointError, match="adapter"):
        load_checkpoint(prefix, expected_kind="adapter")
    with pytest.raises(CheckpointError, match="hand"):
        load_checkpoint(prefix, hand_id="allegro_v4")
    with pytest.raises(CheckpointError, match="1024-point|128-point"):
        load_checkpoint(prefix, num_points=1024)
    with pytest.raises(CheckpointError, match="columns"):
        load_checkpoint(prefix, feature_layout={"p_vt": ["x", "y", "z", "r", "g", "b"]})
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nothing")
    with pytest.raises(CheckpointError, match="folder"):
        load_checkpoint(tmp_path)
    meta_path = prefix.with_suffix(".json")
    meta = json.loads(meta_path.read_text())

    def rewrite(**changes):
        m = json.loads(json.dumps(meta))
        for k, v in changes.items():
            m[k] = v
        meta_path.write_text(json.dumps(m))

    rewrite(schema_version=99)
    with pytest.raises(CheckpointError, match="schema version"):
        load_checkpoint(prefix)
    # Another model's hand id written into the metadata (a checkpoint trained for another hand).
    rewrite(hand_id="other_hand")
    with pytest.raises(CheckpointError, match="other_hand"):
        load_checkpoint(prefix)
    # A config that builds different shapes than the weights.
    rewrite(model_config={**meta["model_config"], "d_model": 48})
    with pytest.raises(CheckpointError, match="shape mismatch"):
        load_checkpoint(prefix)
    rewrite()
    # Weights from another save next to this JSON.
    other = TINY["classifier"]()
    save_checkpoint(other, tmp_path / "other", {}, {})
    (tmp_path / "other.safetensors").replace(prefix.with_suffix(".safetensors"))
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(prefix)
    prefix.with_suffix(".safetensors").unlink()
    with pytest.raises(CheckpointError, match="weights file"):
        load_checkpoint(prefix)
    assert read_checkpoint_meta(prefix)["kind"] == "classifier"


# ---- state algebra ---------------------------------------------------------------------------------------
def test_apply_correction_torch_matches_hand_state():
    rng = np.random.default_rng(0)
    lo, up = SPEC.lower_limits(), SPEC.upper_limits()
    states, deltas, expected, back = [], [], [], []
    for i in range(50):
        q = rng.normal(size=4)
        s = HandState(rng.normal(size=3) * 0.1, q, rng.uniform(lo, up))
        scale = [1e-9, 0.05, 1.0, 3.0][i % 4]  # tiny, small, large rotations (up to ~pi)
        ds = np.concatenate([rng.normal(size=3) * 0.02, rng.normal(size=3) * scale, rng.normal(size=22) * 0.5])
        states.append(s.to_vector())
        deltas.append(ds)
        expected.append(s.apply_correction(ds, SPEC).to_vector())
        t = HandState(rng.normal(size=3) * 0.1, rng.normal(size=4), rng.uniform(lo, up))
        back.append((s.to_vector(), t.to_vector(), s.correction_to(t)))
    st = torch.tensor(np.array(states))
    out = apply_correction_torch(st, torch.tensor(np.array(deltas)), torch.tensor(lo), torch.tensor(up))
    np.testing.assert_allclose(out.numpy(), np.array(expected), atol=1e-9)
    a, b, c = (torch.tensor(np.array(x)) for x in zip(*back))
    np.testing.assert_allclose(correction_between_torch(a, b).numpy(), c.numpy(), atol=1e-9)
    # float32 too, and differentiable at a zero rotation.
    d = torch.zeros(2, 28, requires_grad=True)
    s32 = apply_correction_torch(st[:2].float(), d, LOWER, UPPER)
    torch.testing.assert_close(s32, st[:2].float(), atol=1e-6, rtol=0)
    s32.sum().backward()
    assert torch.isfinite(d.grad).all()


def test_rotation_conversions_roundtrip():
    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(500, 4, generator=g), dim=-1)
    q = torch.where(q[:, :1] < 0, -q, q)
    q = torch.cat([q, torch.tensor([[1.0, 0, 0, 0], [0.0, 1, 0, 0], [0.0, 0, 0, 1]])])
    R = quat_to_matrix(q)
    torch.testing.assert_close(R @ R.transpose(-1, -2), torch.eye(3).expand_as(R), atol=1e-5, rtol=0)
    back = matrix_to_quat(R)
    # Equal up to the double cover (w = 0 rows may flip sign).
    assert torch.minimum((back - q).abs().amax(-1), (back + q).abs().amax(-1)).max() < 1e-5
    torch.testing.assert_close(rot6d_to_matrix(matrix_to_rot6d(R)), R, atol=1e-5, rtol=0)


# ---- metrics and rendering -------------------------------------------------------------------------------
def test_classification_metrics():
    m = classification_metrics([0.9, 0.8, 0.3, 0.2], [1, 1, 0, 0])
    assert m["accuracy"] == 1.0 and m["auroc"] == 1.0 and m["precision"] == 1.0 and m["recall"] == 1.0
    m = classification_metrics(torch.tensor([0.9, 0.6, 0.7, 0.1]), torch.tensor([1, 0, 1, 1]), num_bins=2)
    assert m["precision"] == pytest.approx(2 / 3) and m["recall"] == pytest.approx(2 / 3)
    assert m["auroc"] == pytest.approx(2 / 3)  # positives beat the negative in 2 of 3 pairs
    lo_bin, hi_bin = m["reliability"]
    assert lo_bin["count"] == 1 and lo_bin["observed_frequency"] == 1.0
    assert lo_bin["mean_predicted"] == pytest.approx(0.1)
    assert hi_bin["count"] == 3 and hi_bin["observed_frequency"] == pytest.approx(2 / 3)
    assert m["ece"] == pytest.approx(0.25 * 0.9 + 0.75 * abs(2 / 3 - 2.2 / 3))
    assert np.isnan(classification_metrics([0.2, 0.4], [1, 1])["auroc"])


def test_inverse_sqrt_class_weights():
    w = inverse_sqrt_class_weights([900, 100, 0, 0, 0, 0, 0])
    assert w[1] == pytest.approx(3 * w[0]) and w[2] == w[1]
    assert 0.9 * w[0] + 0.1 * w[1] == pytest.approx(1.0)


def test_render_tactile_views():
    p = np.zeros((3, 13))
    p[0, :3] = [0.0, 0.0, 0.05]   # nearest along z
    p[1, :3] = [0.0, 0.0, -0.05]  # behind point 0 in the z view
    p[2, :3] = [0.0, 0.1, 0.0]
    p[0, 6], p[0, 7:] = 2, [0.1, 0.7, 0, 0, 0, 0]  # MF contact with intensity 0.7
    img = render_tactile_views(p, size=32, extent=0.15, splat=0)
    assert img.shape == (12, 32, 32) and img.dtype == np.float32
    z_occ, z_depth, z_k, z_c = img[8:12]
    rel = p[:, :3] - p[:, :3].mean(0)
    u = int(np.floor((rel[0, 0] / 0.3 + 0.5) * 32))
    v = int(np.floor((rel[0, 1] / 0.3 + 0.5) * 32))
    assert z_occ[v, u] == 1 and z_k[v, u] == pytest.approx(2 / 6) and z_c[v, u] == pytest.approx(0.7)
    assert z_depth[v, u] == pytest.approx(rel[0, 2] / 0.3 + 0.5)
    assert z_occ.sum() == 2  # points 0 and 1 share a pixel
    assert render_tactile_views(p[None].repeat(2, 0), size=16).shape == (2, 12, 16, 16)


# ---- the grasp-conditioned contact map -------------------------------------------------------------------
def _grasp_cmap():
    return TINY["contact_map"](condition_on_grasp=True)


def test_grasp_conditioned_map_reads_the_grasp_and_refuses_to_run_without_it(tmp_path):
    """The map moves with the grasp (the pads' offsets are inputs), the unconditional model refuses a grasp,
    bad grasps get clear errors, and the checkpoint restores the conditioning."""
    torch.manual_seed(0)
    batch = _batch()
    model = _grasp_cmap().eval()
    g = torch.Generator().manual_seed(1)
    s1, s2 = _random_states(B, g), _random_states(B, g)
    with torch.no_grad():
        a, b = model(batch["p_obj"], s1), model(batch["p_obj"], s2)
    assert a.shape == (B, N, 7) and not torch.allclose(a, b)
    feats = model.grasp_features(batch["p_obj"][..., :3], s1)
    assert feats.shape == (B, N, 30)
    pads, _ = model.kinematics.pad_poses(s1)
    # The distance channels are each point's distance to each pad over coord_scale (0.1 m), the last six
    # the one-hot of the nearest pad within 1.2 cm (the geometric reference's label).
    d = torch.cdist(batch["p_obj"][..., :3], pads)
    torch.testing.assert_close(feats[..., 18:24] * 0.1, d, atol=1e-5, rtol=0)
    from adadex_drake.training.tasks import geometry_labels
    near = batch["p_obj"][..., :3].clone()
    near[:, :6] = pads + 0.004  # six points 7 mm from their pads
    onehot = model.grasp_features(near, s1)[..., 24:]
    ref = geometry_labels(model, near, s1)
    assert (ref[:, :6] == torch.arange(1, 7)).all()
    assert torch.equal(torch.where(onehot.sum(-1) > 0, onehot.argmax(-1) + 1, 0), ref)
    with pytest.raises(ValueError, match="conditioned on a grasp"):
        model(batch["p_obj"])
    with pytest.raises(ValueError, match=r"\(B, 29\)"):
        model(batch["p_obj"], s1[:, :7])
    with pytest.raises(ValueError, match="non-finite"):
        model(batch["p_obj"], torch.full_like(s1, float("nan")))
    with pytest.raises(ValueError, match="not conditioned"):
        TINY["contact_map"]()(batch["p_obj"], s1)
    with pytest.raises(ValueError, match="pads of"):
        TINY["contact_map"](condition_on_grasp=True, hand_id="another_hand")
    save_checkpoint(model, tmp_path, {}, {})
    loaded = load_checkpoint(tmp_path, expected_kind="contact_map", num_points=N)
    assert loaded.condition_on_grasp
    assert "grasp" in read_checkpoint_meta(tmp_path / "contact_map.json")["feature_layout"]
    with torch.no_grad():
        torch.testing.assert_close(loaded(batch["p_obj"], s1), a, rtol=0, atol=0)


def test_grasp_conditioned_map_learns_the_touch_of_the_grasp():
    """Two grasps on one cloud leave two maps (here the geometric reference: each point's nearest pad within
    1.2 cm); with the same points and colours the grasp is the only thing that tells them apart, and the
    conditioned model fits both."""
    from adadex_drake.training.tasks import geometry_labels

    torch.manual_seed(0)
    g = torch.Generator().manual_seed(2)
    model = _grasp_cmap()
    s = _random_states(2, g)
    pads, _ = model.kinematics.pad_poses(s)
    # Clouds around the pads of the two grasps (the same points for both), so each map has contacts.
    base = torch.cat([pads.reshape(-1, 3), pads.reshape(-1, 3)[:1].expand(N - 12, 3)], 0)
    xyz = (base + torch.randn(N, 3, generator=g) * 0.01)[None].expand(2, N, 3).contiguous()
    labels = geometry_labels(model, xyz, s)
    assert (labels[0] != labels[1]).any() and (labels > 0).any()
    p_obj = torch.cat([xyz, torch.full((2, N, 3), 0.5)], -1)
    model.set_class_weights_from_counts(torch.bincount(labels.reshape(-1), minlength=7).numpy(), power=0.0)
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    batch = {"p_obj": p_obj, "contact_map": labels, "target": s}
    first = float(model.loss(batch)[0].detach())
    for _ in range(150):
        opt.zero_grad()
        loss, _ = model.loss(batch)
        loss.backward()
        opt.step()
    model.eval()
    with torch.no_grad():
        pred = model.predict(p_obj, s)[0]
    assert float(loss.detach()) < 0.3 * first
    # Labels at a threshold: the most probable pad where P(contact) reaches it.
    prob = torch.tensor([[[0.6, 0.1, 0.3, 0, 0, 0, 0], [0.9, 0.05, 0, 0, 0, 0.05, 0]]])
    assert ContactMapModel.labels_at(prob, 0.35).tolist() == [[2, 0]]
    assert ContactMapModel.labels_at(prob, 0.1).tolist() == [[2, 1]]
    assert (pred == labels).float().mean() > 0.9
