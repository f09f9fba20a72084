"""A differentiable signed distance to an object seen only as a point cloud (no mesh).

The grasp fitter (`planning.contact_fit`) needs what the synthesizer gets from a mesh's distance grid
(`data.synthesis.ObjectSDF`): a signed distance and an outward normal at any point, differentiable in
torch. From a camera cloud it is the point-set surface: normals estimated from each point's neighbours
(open3d) and oriented consistently over the surface, outward on the whole; the distance at x is the
Gaussian-weighted mean over the k nearest cloud points p_i of the plane distance (x - p_i) . n_i, which is
smooth across points and signed (negative inside). Thin walls (a mug's, a bowl's: thinner than the cloud's
spacing) are its weak point: the propagation may orient both sides alike, so the cavity can read as solid
(as with a convex hull: the hand then grasps from outside). Far from the cloud (beyond `far`) it becomes the
Euclidean distance to the nearest point with the plane's sign, so it keeps pulling a distant hand in.

Frame: whatever frame the cloud is in (the records' C); metres.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.spatial import cKDTree

__all__ = ["CloudSDF", "HullSDF"]


class CloudSDF:
    """Signed distance (m) and outward normal to the surface a point cloud samples.

    Args:
      points: (N, 3) cloud, N >= 16, finite.
      k: neighbours averaged per query (those whose normal agrees with the nearest's).
      normal_neighbours: neighbours of each cloud point for its normal.
      dtype: torch dtype of the results.
    Attributes:
      points (N, 3), normals (N, 3) torch tensors; spacing: the median nearest-neighbour distance (m);
      resolution: the same (the name `GraspEnergy` reads for its culling margin).
    Raises:
      ValueError: too few or non-finite points.
    """

    def __init__(self, points: np.ndarray, *, k: int = 8, normal_neighbours: int = 16,
                 dtype: torch.dtype = torch.float32):
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 16:
            raise ValueError(f"CloudSDF needs an (N >= 16, 3) cloud, got shape {pts.shape}")
        if not np.all(np.isfinite(pts)):
            raise ValueError("CloudSDF: the cloud has NaN or infinite points")
        normals = _oriented_normals(pts, normal_neighbours)
        self.points = torch.as_tensor(pts, dtype=dtype)
        self.normals = torch.as_tensor(normals, dtype=dtype)
        self._tree = cKDTree(pts)  # the neighbours (no gradient needed): 3x faster than cdist + topk here
        self.spacing = float(np.median(self._tree.query(pts, k=2)[0][:, 1]))
        self.resolution = self.spacing
        self.k = int(min(k, len(pts)))
        self.sigma = 1.5 * self.spacing
        self.far = 3.0 * self.spacing

    def query(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (...,) in m and outward unit normal (..., 3) at points x (..., 3)."""
        shape = x.shape[:-1]
        q = x.reshape(-1, 3)
        _, idx = self._tree.query(q.detach().cpu().numpy().astype(np.float64), k=self.k)
        idx = torch.as_tensor(np.asarray(idx, dtype=np.int64).reshape(len(q), self.k))  # (P, k), nearest first
        p = self.points[idx]  # (P, k, 3)
        n = self.normals[idx]
        diff = q[:, None, :] - p
        dist2 = (diff * diff).sum(-1)
        # The nearest dominate; neighbours facing the other way (the far side of a thin wall) do not count.
        same_side = (n * n[:, :1]).sum(-1) > 0.5
        logits = torch.where(same_side, -dist2 / (2.0 * self.sigma**2), torch.full_like(dist2, -torch.inf))
        w = torch.softmax(logits, dim=1)
        plane = (w * (diff * n).sum(-1)).sum(-1)
        normal = (w[..., None] * n).sum(1)
        normal = normal / normal.norm(dim=-1, keepdim=True).clamp_min(1e-9)
        nearest = dist2[:, 0].clamp_min(1e-18).sqrt()  # column 0 is the nearest point
        sign = torch.where(plane >= 0, 1.0, -1.0).to(plane.dtype)
        sdf = torch.where(nearest > self.far, sign * nearest, plane)
        return sdf.view(shape), normal.reshape(*shape, 3)


def _oriented_normals(points: np.ndarray, neighbours: int) -> np.ndarray:
    """Unit normals, consistent over the surface (open3d's tangent-plane propagation) and outward on the
    whole (most point away from the centroid)."""
    import open3d as o3d
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(knn=int(neighbours)))
    centre = points.mean(axis=0)
    normals = np.asarray(cloud.normals).copy()
    # Seed the propagation with "away from the centroid", then make the orientation consistent.
    flip = ((points - centre) * normals).sum(axis=1) < 0
    normals[flip] *= -1.0
    cloud.normals = o3d.utility.Vector3dVector(normals)
    try:
        cloud.orient_normals_consistent_tangent_plane(int(min(neighbours, len(points) - 1)))
    except RuntimeError:  # a degenerate neighbourhood graph: keep the centroid orientation
        pass
    normals = np.asarray(cloud.normals).copy()
    if ((points - centre) * normals).sum() < 0:
        normals *= -1.0
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)


class HullSDF:
    """Signed distance (m) to the convex hull of a point cloud: max over the hull's facets of n_f . x - d_f.

    Exact inside the hull and on the facets' side of it; outside near an edge or a vertex it is a lower
    bound (the distance to the facet's plane). Cavities, holes and thin walls are filled: a mug reads as a
    solid cylinder, so the hand grasps it from outside. One (P, F) product per query, F ~ 100-300 facets.

    Args:
      points: (N, 3) cloud, N >= 16, finite, not flat.
    Attributes:
      resolution: a nominal 3 mm (the name `GraspEnergy` reads for its culling margin).
    """

    def __init__(self, points: np.ndarray, *, dtype: torch.dtype = torch.float32):
        import trimesh
        pts = np.asarray(points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 16 or not np.all(np.isfinite(pts)):
            raise ValueError(f"HullSDF needs a finite (N >= 16, 3) cloud, got shape {pts.shape}")
        with np.errstate(invalid="ignore", divide="ignore"):  # a flat hull has no centre of mass
            try:
                hull = trimesh.convex.convex_hull(pts)
            except Exception as e:  # qhull raises its own error types on degenerate clouds
                raise ValueError(f"HullSDF: no convex hull of the cloud: {e}") from e
            flat = not hull.is_watertight or hull.volume <= 1e-9
        if flat:
            raise ValueError("HullSDF: the cloud's convex hull is flat")
        normals = np.array(hull.face_normals, dtype=np.float64)
        offsets = (normals * np.asarray(hull.triangles_center)).sum(axis=1)
        self.normals = torch.as_tensor(normals, dtype=dtype)
        self.offsets = torch.as_tensor(offsets, dtype=dtype)
        self.points = torch.as_tensor(pts, dtype=dtype)
        self.resolution = 0.003

    def query(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Signed distance (...,) in m and outward unit normal (..., 3) at points x (..., 3)."""
        shape = x.shape[:-1]
        q = x.reshape(-1, 3)
        d = q @ self.normals.T - self.offsets  # (P, F)
        sdf, k = d.max(dim=1)
        return sdf.view(shape), self.normals[k].reshape(*shape, 3)
