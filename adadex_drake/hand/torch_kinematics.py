"""Batched, differentiable forward kinematics of the hand in PyTorch.

Built from the same `HandSpec` as the Drake model (`adadex_drake.hand.sdf` writes each joint origin as the
child link's pose in its parent, the joint frame is the child frame, the axis is expressed in it), so for
every link L

    X_AL(s) = X_AP(p, q) * prod over the chain  [ X_PC0 (joint origin) * Rot(axis, theta) ]

where A is the frame the state is expressed in (world W in the station, object frame O in datasets: the
code never needs to know which) and P the palm (root link). A state is the 29-vector of
`adadex_drake.hand.state.HandState`: [p (3, m), q (4, w x y z; normalised here, so any non-zero
quaternion is accepted), j (22, rad, the spec's 22-DoF order)].

Everything is batched over a leading dimension B and differentiable w.r.t. the state. Units: metres,
radians.

The collision-sphere model (`collision_spheres`) approximates every capsule and box of the spec by
spheres *inside* the primitive, so it never reports a penetration that the primitive does not have:

- a capsule of radius r becomes spheres of radius r along its axis, spaced at most `sphere_spacing * r`
  apart (ends included). With spacing r the union leaves scallops of depth r (1 - sqrt(3)/2) = 0.13 r
  (~1.2 mm on a 9 mm finger) between spheres;
- a box becomes a grid of spheres of radius min(size) / 2 on its mid-plane, same spacing rule. Its edges
  and corners are rounded off by up to that radius: the box's exact extreme points are available from
  `support_points` (capsule end spheres and box corners), which is what a table-plane test needs.
"""

from __future__ import annotations

import math

import numpy as np
import torch

from adadex_drake.hand.spec import NUM_JOINTS, NUM_PADS, Box, Capsule, HandSpec, shadow_hand_spec

__all__ = ["TorchHandKinematics", "quat_to_matrix", "rpy_to_matrix"]

STATE_DIM = 3 + 4 + NUM_JOINTS


def rpy_to_matrix(rpy) -> np.ndarray:
    """Rotation matrix of SDFormat / Drake roll-pitch-yaw (extrinsic x, y, z): Rz(y) Ry(p) Rx(r)."""
    r, p, y = (float(v) for v in rpy)
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def _quat_to_matrix_np(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions (w x y z, any non-zero norm) -> (..., 3, 3) rotation matrices."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], dim=-1).reshape(*q.shape[:-1], 3, 3)


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _axis_samples(length: float, step: float) -> np.ndarray:
    """Evenly spaced positions in [-length/2, length/2], ends included, at most `step` apart."""
    if length <= 1e-12:
        return np.zeros(1)
    n = int(math.ceil(length / step - 1e-9)) + 1
    return np.linspace(-length / 2.0, length / 2.0, n)


class TorchHandKinematics:
    """Forward kinematics, pads, surface points and a sphere collision model of a `HandSpec`.

    Args:
      spec: the hand (default: the project's ShadowHand).
      dtype: torch dtype of every output (float32 for optimisation; float64 for tight checks).
      device: torch device.
      sphere_spacing: distance between neighbouring collision spheres as a multiple of their radius
        (1.0 keeps the scallops between spheres at 13 % of the radius, see the module docstring).

    Attributes:
      link_names: link names in `spec.links` order; every "link index" refers to this order.
      num_links, num_spheres.
      sphere_radius (S,), sphere_link (S,): the collision spheres' radii (m) and link indices.
    """

    def __init__(self, spec: HandSpec | None = None, dtype: torch.dtype = torch.float32,
                 device: torch.device | str = "cpu", *, sphere_spacing: float = 1.0):
        self.spec = spec or shadow_hand_spec()
        self.dtype = dtype
        self.device = torch.device(device)
        if sphere_spacing <= 0:
            raise ValueError(f"sphere_spacing must be positive, got {sphere_spacing}")
        spec = self.spec
        self.link_names: tuple[str, ...] = tuple(link.name for link in spec.links)
        self.num_links = len(self.link_names)
        index = {name: i for i, name in enumerate(self.link_names)}
        if spec.root_link not in index:
            raise ValueError(f"root link {spec.root_link!r} is not a link of the spec")
        self.root_index = index[spec.root_link]
        if len(spec.joints) != NUM_JOINTS or sorted(j.index for j in spec.joints) != list(range(NUM_JOINTS)):
            raise ValueError(f"the spec must have {NUM_JOINTS} joints with indices 0..{NUM_JOINTS - 1}")

        # ---- the kinematic tree ---------------------------------------------------------------------
        joint_of = {}
        for j in spec.joints:
            if j.child in joint_of:
                raise ValueError(f"link {j.child!r} is the child of two joints")
            if j.parent not in index or j.child not in index:
                raise ValueError(f"joint {j.name} connects unknown links {j.parent!r} -> {j.child!r}")
            joint_of[j.child] = j
        parent = [-1] * self.num_links
        for name, j in joint_of.items():
            parent[index[name]] = index[j.parent]
        if parent[self.root_index] != -1 or len(joint_of) != self.num_links - 1:
            raise ValueError("the spec's joints must form a tree rooted at the root link")
        depth = [0] * self.num_links
        for i in range(self.num_links):
            d, k = 0, i
            while parent[k] != -1:
                k, d = parent[k], d + 1
                if d > self.num_links:
                    raise ValueError("the spec's joints contain a cycle")
            depth[i] = d
        self.parent_index = tuple(parent)

        # Per non-root link: its joint's origin (R0, t0), axis (unit, child frame) and 22-DoF index.
        R0 = np.tile(np.eye(3), (self.num_links, 1, 1))
        t0 = np.zeros((self.num_links, 3))
        K = np.zeros((self.num_links, 3, 3))
        joint_index = np.zeros(self.num_links, dtype=np.int64)
        for name, j in joint_of.items():
            i = index[name]
            R0[i] = _quat_to_matrix_np(j.quat_wxyz)
            t0[i] = j.xyz
            axis = np.asarray(j.axis, dtype=float)
            K[i] = _skew(axis / np.linalg.norm(axis))
            joint_index[i] = j.index
        # Levels of the tree (depth 1, 2, ...), so the chain is composed one level at a time for all
        # fingers at once (5 levels on the ShadowHand) instead of link by link.
        self._levels = []  # (child link indices, parent positions in the running concatenation)
        order = [self.root_index]
        for d in range(1, max(depth) + 1):
            children = [i for i in range(self.num_links) if depth[i] == d]
            pos = {link: k for k, link in enumerate(order)}
            parents = [pos[parent[c]] for c in children]
            self._levels.append((self._long(children), self._long(parents)))
            order += children
        # link index -> position in `order`, to put the concatenated levels back into spec order.
        self._order_inverse = self._long(np.argsort(order))
        self._R0 = self._t(R0)
        self._t0 = self._t(t0)
        self._K = self._t(K)
        self._K2 = self._K @ self._K
        self._joint_index = self._long(joint_index)

        # ---- pads -----------------------------------------------------------------------------------
        if len(spec.pads) != NUM_PADS or [p.pad_id for p in spec.pads] != list(range(1, NUM_PADS + 1)):
            raise ValueError(f"the spec must list {NUM_PADS} pads with ids 1..{NUM_PADS} in order")
        self._pad_link = self._long([index[p.link] for p in spec.pads])
        self._pad_xyz = self._t([p.xyz for p in spec.pads])
        self._pad_normal = self._t([rpy_to_matrix(p.rpy)[:, 2] for p in spec.pads])  # +z of F in L

        # ---- collision spheres and support points ---------------------------------------------------
        centres, radii, links, prims = [], [], [], []
        sup_p, sup_r, sup_l = [], [], []
        for li, link in enumerate(spec.links):
            for gi, g in enumerate(link.geometry):
                R_LG = rpy_to_matrix(g.rpy)
                p_LG = np.asarray(g.xyz, dtype=float)
                if isinstance(g, Capsule):
                    z = _axis_samples(g.length, sphere_spacing * g.radius)
                    local = np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1)
                    r = g.radius
                    ends = np.array([[0.0, 0.0, -g.length / 2], [0.0, 0.0, g.length / 2]])
                    sup_p += list(ends @ R_LG.T + p_LG)
                    sup_r += [r, r]
                    sup_l += [li, li]
                elif isinstance(g, Box):
                    size = np.asarray(g.size, dtype=float)
                    thin = int(np.argmin(size))
                    r = float(size[thin]) / 2.0
                    axes = [np.zeros(1) if a == thin else _axis_samples(size[a] - 2 * r, sphere_spacing * r)
                            for a in range(3)]
                    local = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
                    corners = np.stack(np.meshgrid(*[[-s / 2, s / 2] for s in size], indexing="ij"),
                                       axis=-1).reshape(-1, 3)
                    sup_p += list(corners @ R_LG.T + p_LG)
                    sup_r += [0.0] * len(corners)
                    sup_l += [li] * len(corners)
                else:
                    raise TypeError(f"link {link.name}: unsupported primitive {type(g).__name__}")
                centres.append(local @ R_LG.T + p_LG)
                radii += [r] * len(local)
                links += [li] * len(local)
                prims += [gi] * len(local)
        if not centres:
            raise ValueError("the hand spec has no collision primitives")
        self._sphere_p_L = self._t(np.concatenate(centres))
        self.sphere_radius = self._t(radii)
        self.sphere_link = self._long(links)
        self.num_spheres = int(self.sphere_radius.shape[0])
        self._support_p_L = self._t(np.asarray(sup_p))
        self.support_radius = self._t(sup_r)
        self.support_link = self._long(sup_l)

        # Links joined through geometry-free links (knuckles, thumb base and hub) are "adjacent": their
        # primitives overlap at the joint by construction, exactly the pairs Drake's filter removes.
        has_geom = [bool(link.geometry) for link in spec.links]

        def geometric_parent(i: int) -> int:
            k = parent[i]
            while k != -1 and not has_geom[k]:
                k = parent[k]
            return k

        gp = [geometric_parent(i) for i in range(self.num_links)]
        adjacent = np.eye(self.num_links, dtype=bool)
        for i, k in enumerate(gp):
            if k >= 0:
                adjacent[i, k] = adjacent[k, i] = True
        self.adjacent_links = adjacent  # (L, L) numpy bool, diagonal True

    # ---- helpers -------------------------------------------------------------------------------------
    def _t(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=float), dtype=self.dtype, device=self.device)

    def _long(self, x) -> torch.Tensor:
        return torch.as_tensor(np.asarray(x, dtype=np.int64), dtype=torch.long, device=self.device)

    def link_index(self, name: str) -> int:
        """Index of link `name` in `link_names`."""
        try:
            return self.link_names.index(name)
        except ValueError:
            raise KeyError(f"hand {self.spec.hand_id} has no link {name!r}") from None

    def _check_state(self, state: torch.Tensor) -> torch.Tensor:
        if not isinstance(state, torch.Tensor):
            state = torch.as_tensor(np.asarray(state, dtype=float), dtype=self.dtype, device=self.device)
        if state.ndim != 2 or state.shape[1] != STATE_DIM:
            raise ValueError(f"state must be a (B, {STATE_DIM}) tensor [p, q wxyz, j], got {tuple(state.shape)}")
        return state

    # ---- kinematics ----------------------------------------------------------------------------------
    def link_poses(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Every link's pose in the state's frame A.

        Args:
          state: (B, 29) [p_AP (m), q_AP (w x y z, normalised here), j (rad)].
        Returns:
          R_AL (B, L, 3, 3) and p_AL (B, L, 3), links in `link_names` order.
        """
        state = self._check_state(state)
        B = state.shape[0]
        R_root = quat_to_matrix(state[:, 3:7])
        theta = state[:, 7:].index_select(1, self._joint_index)  # (B, L); the root's entry is unused
        s, c = torch.sin(theta)[..., None, None], torch.cos(theta)[..., None, None]
        # Rodrigues: Rot(axis, theta) = I + sin K + (1 - cos) K^2, for all joints at once.
        eye = torch.eye(3, dtype=state.dtype, device=state.device)
        R_local = self._R0 @ (eye + s * self._K + (1.0 - c) * self._K2)  # (B, L, 3, 3): R_parent,child
        Rs, ps = [R_root[:, None]], [state[:, None, :3]]
        for children, parents in self._levels:
            R_all, p_all = torch.cat(Rs, dim=1), torch.cat(ps, dim=1)
            R_par, p_par = R_all.index_select(1, parents), p_all.index_select(1, parents)
            Rs.append(R_par @ R_local.index_select(1, children))
            ps.append(p_par + (R_par @ self._t0[children][..., None])[..., 0])
        R = torch.cat(Rs, dim=1).index_select(1, self._order_inverse)
        p = torch.cat(ps, dim=1).index_select(1, self._order_inverse)
        assert R.shape == (B, self.num_links, 3, 3)
        return R, p

    def _points_on_links(self, R: torch.Tensor, p: torch.Tensor, link: torch.Tensor,
                         p_L: torch.Tensor) -> torch.Tensor:
        """p_A = R_AL p_L + p_AL for points fixed in links; (B, N, 3)."""
        # index_select rather than R[:, link]: its backward is an index_add, far cheaper on CPU than the
        # accumulating index_put of advanced indexing.
        R_n, p_n = R.index_select(1, link), p.index_select(1, link)
        return (R_n @ p_L[..., None])[..., 0] + p_n

    def pad_poses(self, state: torch.Tensor, *, poses=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Pad positions p_AF (B, 6, 3, m) and outward unit normals (B, 6, 3), pads 1..6 at 0..5.

        `poses` may pass the output of `link_poses(state)` to avoid recomputing it.
        """
        R, p = poses if poses is not None else self.link_poses(state)
        pos = self._points_on_links(R, p, self._pad_link, self._pad_xyz)
        normal = (R.index_select(1, self._pad_link) @ self._pad_normal[..., None])[..., 0]
        return pos, normal

    def surface_points(self, state: torch.Tensor, samples, *, poses=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Moves hand surface samples with the links.

        Args:
          state: (B, 29).
          samples: a `adadex_drake.systems.hand_point_cloud.HandSurfaceSamples` made from the same spec
            (link-frame points, link indices into `spec.links`).
        Returns:
          points (B, M, 3) in frame A (m) and part ids (M,) long (1..5 fingers/thumb, 6 palm).
        """
        if tuple(samples.link_names) != self.link_names:
            raise ValueError("the surface samples were made from a spec with other links")
        R, p = poses if poses is not None else self.link_poses(state)
        pts = self._points_on_links(R, p, self._long(samples.link_index), self._t(samples.p_LQ))
        return pts, self._long(samples.part_id)

    def collision_spheres(self, state: torch.Tensor, *,
                          poses=None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sphere model of the collision primitives: centres (B, S, 3) in A (m), radii (S,), link index (S,)."""
        R, p = poses if poses is not None else self.link_poses(state)
        centres = self._points_on_links(R, p, self.sphere_link, self._sphere_p_L)
        return centres, self.sphere_radius, self.sphere_link

    def support_points(self, state: torch.Tensor, *, poses=None) -> tuple[torch.Tensor, torch.Tensor]:
        """Extreme points of the primitives: capsule end-sphere centres (radius r) and box corners (radius 0).

        The lowest point of the hand along any direction u is min over k of (u . c_k - r_k): exact for the
        union of capsules and boxes. Returns centres (B, K, 3) in A (m) and radii (K,).
        """
        R, p = poses if poses is not None else self.link_poses(state)
        return self._points_on_links(R, p, self.support_link, self._support_p_L), self.support_radius

    def self_collision_mask(self) -> torch.Tensor:
        """(S, S) bool, True for sphere pairs (i < j) on links that are neither the same nor adjacent."""
        link = self.sphere_link.cpu().numpy()
        adj = self.adjacent_links[link[:, None], link[None, :]]
        mask = ~adj & np.triu(np.ones((self.num_spheres, self.num_spheres), dtype=bool), k=1)
        return torch.as_tensor(mask, device=self.device)

    def pad_sphere_table(self) -> tuple[torch.Tensor, torch.Tensor]:
        """The collision spheres of each pad's link (all of a link's geometry reports to its pad).

        Returns index (6, K) long into the spheres (padded with 0) and valid (6, K) bool, pads 1..6 at
        rows 0..5, K the largest count.
        """
        link = self.sphere_link.cpu().numpy()
        rows = [np.flatnonzero(link == int(li)) for li in self._pad_link.cpu().numpy()]
        if any(len(r) == 0 for r in rows):
            raise ValueError("a pad's link has no collision geometry")
        K = max(len(r) for r in rows)
        index = np.zeros((NUM_PADS, K), dtype=np.int64)
        valid = np.zeros((NUM_PADS, K), dtype=bool)
        for k, r in enumerate(rows):
            index[k, :len(r)], valid[k, :len(r)] = r, True
        return self._long(index), torch.as_tensor(valid, device=self.device)
