"""The torch hand kinematics against Drake's plant built from the same spec, gradients, sphere model."""

import numpy as np
import pytest
import torch

from adadex_drake.hand.spec import Box, Capsule, shadow_hand_spec
from adadex_drake.hand.state import HandState
from adadex_drake.hand.torch_kinematics import TorchHandKinematics, rpy_to_matrix
from adadex_drake.planning.hand_kinematics import PadKinematics
from adadex_drake.systems.hand_point_cloud import hand_points_at_state, sample_hand_surface

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def drake_kin():
    return PadKinematics(shadow_hand_spec())


def _random_states(n: int, seed: int) -> np.ndarray:
    spec = shadow_hand_spec()
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        # Any orientation (the quaternion is normalised inside), palm anywhere within a metre.
        s = HandState(rng.uniform(-1.0, 1.0, 3), rng.normal(size=4),
                      rng.uniform(spec.lower_limits(), spec.upper_limits()))
        out.append(s.to_vector())
    return np.array(out)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_pads_and_surface_points_match_drake(drake_kin, dtype):
    kin = TorchHandKinematics(dtype=dtype)
    samples = sample_hand_surface(drake_kin.spec, 512, seed=0)
    states = _random_states(6, seed=1)
    state_t = torch.as_tensor(states, dtype=dtype)
    pos, normal = kin.pad_poses(state_t)
    pts, part = kin.surface_points(state_t, samples)
    assert pos.shape == (6, 6, 3) and normal.shape == (6, 6, 3) and pts.shape == (6, 512, 3)
    np.testing.assert_array_equal(part.numpy(), samples.part_id)
    for i, v in enumerate(states):
        s = HandState.from_vector(v)
        drake_kin.set_state(s)
        np.testing.assert_allclose(pos[i].double().numpy(), drake_kin.pad_positions(), atol=1e-5)
        # The SDF writes rpy with 6 significant digits (pi/2 -> 1.5708): normals agree to ~4e-6.
        np.testing.assert_allclose(normal[i].double().numpy(), drake_kin.pad_normals(), atol=1e-5)
        cloud = hand_points_at_state(drake_kin.hand, drake_kin.context, samples, s)
        np.testing.assert_allclose(pts[i].double().numpy(), cloud[:, :3], atol=1e-5)


def test_link_poses_match_drake_bodies(drake_kin):
    kin = TorchHandKinematics(dtype=torch.float64)
    states = _random_states(3, seed=2)
    R, p = kin.link_poses(torch.as_tensor(states))
    assert R.shape == (3, kin.num_links, 3, 3) and p.shape == (3, kin.num_links, 3)
    plant, hand = drake_kin.plant, drake_kin.hand
    for i, v in enumerate(states):
        drake_kin.set_state(HandState.from_vector(v))
        for li, name in enumerate(kin.link_names):
            X = plant.GetBodyByName(name, hand.instance).EvalPoseInWorld(drake_kin.context)
            np.testing.assert_allclose(p[i, li].numpy(), X.translation(), atol=1e-9, err_msg=name)
            np.testing.assert_allclose(R[i, li].numpy(), X.rotation().matrix(), atol=1e-5, err_msg=name)


def test_gradients_flow_to_joints_and_pose():
    kin = TorchHandKinematics(dtype=torch.float64)
    state = torch.as_tensor(_random_states(2, seed=3)).requires_grad_(True)
    pos, _ = kin.pad_poses(state)
    (grad,) = torch.autograd.grad(pos[:, 0, 0].sum(), state)  # index fingertip pad, x coordinate
    assert torch.all(torch.isfinite(grad))
    ff_joints = grad[:, 7:11]  # FFJ4..FFJ1 move the index pad
    assert torch.all(ff_joints.abs().sum(dim=1) > 1e-4)
    assert torch.all(grad[:, 0] == 1.0)  # d x / d p_x
    np.testing.assert_array_equal(grad[:, 11:].numpy(), 0.0)  # other fingers' joints do not move it
    # Full Jacobian check against finite differences on the whole pipeline.
    small = torch.as_tensor(_random_states(1, seed=4)).requires_grad_(True)

    def f(s):
        p, n = kin.pad_poses(s)
        c, _, _ = kin.collision_spheres(s)
        return torch.cat([p.reshape(-1), n.reshape(-1), c[:, ::7].reshape(-1)])

    assert torch.autograd.gradcheck(f, (small,), eps=1e-6, atol=1e-5)


def test_collision_spheres_lie_inside_their_primitives():
    spec = shadow_hand_spec()
    kin = TorchHandKinematics(spec, dtype=torch.float64)
    zero = torch.as_tensor(np.concatenate([[0, 0, 0, 1, 0, 0, 0], np.zeros(22)]))[None]
    centres, radii, links = kin.collision_spheres(zero)
    R, p = kin.link_poses(zero)
    assert centres.shape == (1, kin.num_spheres, 3) and radii.shape == (kin.num_spheres,)
    for k in range(kin.num_spheres):
        li = int(links[k])
        c_L = R[0, li].T @ (centres[0, k] - p[0, li])
        inside = False
        for g in spec.links[li].geometry:
            c_G = rpy_to_matrix(g.rpy).T @ (c_L.numpy() - np.asarray(g.xyz))
            if isinstance(g, Capsule):
                ok = (np.hypot(c_G[0], c_G[1]) + radii[k] <= g.radius + 1e-12
                      and abs(c_G[2]) <= g.length / 2 + 1e-12)
            else:
                ok = np.all(np.abs(c_G) + float(radii[k]) <= np.asarray(g.size) / 2 + 1e-12)
            inside |= bool(ok)
        assert inside, f"sphere {k} on {kin.link_names[li]} leaves its primitive"
    # Every link with geometry has spheres, and every pad's link is covered.
    with_geometry = {li for li, link in enumerate(spec.links) if link.geometry}
    assert set(links.tolist()) == with_geometry
    index, valid = kin.pad_sphere_table()
    for row, pad in enumerate(spec.pads):
        assert set(links[index[row][valid[row]]].tolist()) == {kin.link_index(pad.link)}
    # The palm box is tiled by a grid of spheres on its mid-plane, not one sphere.
    palm = kin.link_index(spec.root_link)
    assert isinstance(spec.links[palm].geometry[0], Box) and int((links == palm).sum()) > 10


def test_support_points_bound_the_surface_from_below():
    kin = TorchHandKinematics(dtype=torch.float64)
    samples = sample_hand_surface(kin.spec, 3000, seed=1)
    state = torch.as_tensor(_random_states(8, seed=5))
    pts, _ = kin.surface_points(state, samples)
    sup, sup_r = kin.support_points(state)
    lowest = (sup[..., 2] - sup_r).amin(-1)
    surface_lowest = pts[..., 2].amin(-1)
    # Exact extreme points: never above a surface sample, and dense samples come within a few mm.
    assert torch.all(lowest <= surface_lowest + 1e-9)
    assert torch.all(surface_lowest - lowest < 0.004)


def test_self_collision_mask_skips_adjacent_links_and_is_clear_when_open():
    kin = TorchHandKinematics(dtype=torch.float64)
    mask = kin.self_collision_mask()
    links = kin.sphere_link
    palm, ffprox, ffmid, mfprox = (kin.link_index(n) for n in ("palm", "ffproximal", "ffmiddle", "mfproximal"))
    pair = lambda a, b: mask[(links == a).nonzero()[0, 0], (links == b).nonzero()[0, 0]].item()  # noqa: E731
    assert not pair(palm, ffprox)  # joined through the geometry-free knuckle
    assert not pair(ffprox, ffmid)
    assert pair(palm, ffmid) and pair(ffprox, mfprox)
    assert not torch.any(torch.tril(mask))
    zero = torch.as_tensor(np.concatenate([[0, 0, 0, 1, 0, 0, 0], np.zeros(22)]))[None]
    c, r, _ = kin.collision_spheres(zero)
    overlap = (r[:, None] + r[None, :] - torch.cdist(c[0], c[0])) * mask
    assert float(overlap.max()) <= 0.0


def test_bad_state_shape_is_rejected():
    kin = TorchHandKinematics()
    with pytest.raises(ValueError, match="29"):
        kin.link_poses(torch.zeros(2, 28))
    with pytest.raises(ValueError, match="29"):
        kin.pad_poses(torch.zeros(29))
