"""Point cloud operations shared by steps: outlier removal, subsampling, spacing, ICP, the ICP's
target (a voxel subsample of the scan standing in for it, the full resolution where the last
stages reach)."""

from __future__ import annotations

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree


def to_open3d(xyz: np.ndarray) -> o3d.geometry.PointCloud:
    return o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))


def outlier_mask(xyz: np.ndarray, method: str, k: int, std_ratio: float) -> np.ndarray:
    """True for the points to keep.

    statistical: mean neighbour distance within global mean + std_ratio * std (PCL's filter).
    local: the same test against the statistics of the point's own neighbours, which keeps sparse
    but regular far-range scan areas that a global threshold would strip (ETH3D's variant)."""
    if method == "none" or len(xyz) <= k + 1:
        return np.ones(len(xyz), bool)
    if method not in ("statistical", "local"):
        raise ValueError(f"unknown outlier method {method!r}")
    tree = cKDTree(xyz)
    mean_distance = np.empty(len(xyz))
    for chunk in _chunks(len(xyz)):  # the k neighbours of a chunk at a time: memory bounded at any size
        mean_distance[chunk] = tree.query(xyz[chunk], k=k + 1, workers=-1)[0][:, 1:].mean(axis=1)
    if method == "statistical":
        return mean_distance <= mean_distance.mean() + std_ratio * mean_distance.std()
    keep = np.empty(len(xyz), bool)
    for chunk in _chunks(len(xyz)):
        around = mean_distance[tree.query(xyz[chunk], k=k + 1, workers=-1)[1][:, 1:]]
        keep[chunk] = mean_distance[chunk] <= around.mean(axis=1) + std_ratio * around.std(axis=1)
    return keep


def _chunks(count: int, size: int = 1_000_000) -> list[slice]:
    return [slice(start, min(start + size, count)) for start in range(0, count, size)]


def voxel_keys(xyz: np.ndarray, voxel_m: float, origin: np.ndarray) -> np.ndarray:
    """One integer per voxel of size `voxel_m` on the grid from `origin`, for each point: the three
    cell indices packed into one int64 (a 1-D sort is several times faster than np.unique's axis=0)."""
    cells = np.floor((xyz - origin) / voxel_m).astype(np.int64)
    cells -= cells.min(axis=0)
    dims = cells.max(axis=0) + 1
    if float(np.prod(dims.astype(float))) >= 2.0 ** 62:  # beyond one int64: the rows themselves
        return np.unique(cells, axis=0, return_inverse=True)[1].ravel()
    return (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]


def voxel_subsample_index(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """Index of one point per occupied voxel (the first one met), in input order."""
    _, first = np.unique(voxel_keys(xyz, voxel_m, xyz.min(axis=0)), return_index=True)
    return np.sort(first)


def voxel_centroids(xyz: np.ndarray, voxel_m: float) -> np.ndarray:
    """The centroid of each occupied voxel's points (open3d's voxel_down_sample, its grid from the
    points' lower bound less half a voxel; 13x faster at 20M points), in the order of the voxels."""
    return weighted_voxel_centroids(xyz, None, voxel_m, xyz.min(axis=0) - 0.5 * voxel_m)[0]


def weighted_voxel_centroids(xyz: np.ndarray, weights: np.ndarray | None, voxel_m: float,
                             origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(centroids, total weights) of the occupied voxels of the grid from `origin`: of points that
    each stand for `weights` points (None: one each), so that the centroids of a grid's voxels give
    those of a grid of twice the voxel, on the same origin, exactly."""
    _, inverse, counts = np.unique(voxel_keys(xyz, voxel_m, origin), return_inverse=True, return_counts=True)
    inverse = inverse.ravel()
    totals = counts.astype(np.float64) if weights is None else np.bincount(inverse, weights, minlength=len(counts))
    sums = np.stack([np.bincount(inverse, xyz[:, axis] if weights is None else xyz[:, axis] * weights,
                                 minlength=len(counts)) for axis in range(3)], axis=1)
    return sums / totals[:, None], totals


def normal_radius(spacing: float) -> float:
    """The search radius of a scan's normals (up to 30 neighbours within it)."""
    return max(10 * spacing, 0.05)


class ScanTarget:
    """The ICP's target: the scan voxel-subsampled (`cloud`, an open3d cloud with its normals, whose
    attributes this stands in for: what only needs the scan's shape reads the subsample), coarser
    subsamples of it for the coarse stages (`level`), and the full-resolution points (`full_xyz`),
    which the last point-to-plane stages read near the reconstruction only (`near`), their normals
    estimated there from their full-resolution neighbourhoods: what the whole cloud's normals would
    give them."""

    def __init__(self, full_xyz: np.ndarray, spacing: float, voxel_m: float, max_nn: int = 30):
        self.full_xyz, self.spacing, self.voxel_m, self.max_nn = full_xyz, spacing, voxel_m, max_nn
        self.radius = normal_radius(spacing)
        self.origin = full_xyz.min(axis=0) - 0.5 * voxel_m
        self._levels, self._tree = {}, None
        self._base()

    def _base(self) -> "TargetLevel":
        if 0 not in self._levels:
            self._levels[0] = TargetLevel(*weighted_voxel_centroids(self.full_xyz, None, self.voxel_m, self.origin),
                                          normal_radius(max(self.spacing, self.voxel_m)))
        return self._levels[0]

    def release(self) -> None:
        """Frees the subsamples and the search tree (made again if asked for): the ICP's, which at 20M
        points hold about 2.7 GB that the photos' renders after it do not need."""
        self._levels, self._tree = {}, None

    @property
    def cloud(self) -> o3d.geometry.PointCloud:
        return self._base().cloud

    def __getattr__(self, name):
        if name.startswith("_"):
            raise AttributeError(name)
        return getattr(self.cloud, name)

    def level(self, distance_m: float) -> "TargetLevel":
        """The subsample a stage of that correspondence distance runs on: voxels of voxel_m x 2^k, the
        largest at most a quarter of the distance (as open3d's multi-scale ICP samples its stages)."""
        k = max(int(np.floor(np.log2(max(distance_m / (LEVEL_DISTANCE_VOXELS * self.voxel_m), 1.0)))), 0)
        if k == 0:
            return self._base()
        if k not in self._levels:
            finer = self.level(distance_m / 2) if k > 1 else self._base()
            voxel = self.voxel_m * 2 ** k
            self._levels[k] = TargetLevel(*weighted_voxel_centroids(finer.xyz, finer.weights, voxel, self.origin),
                                          normal_radius(max(self.spacing, voxel)))
        return self._levels[k]

    def near(self, xyz: np.ndarray, reach: float) -> tuple[np.ndarray, np.ndarray]:
        """(points, normals) of the full-resolution points within `reach` of any of `xyz`."""
        if self._tree is None:
            self._tree = cKDTree(self.full_xyz)
        balls = self._tree.query_ball_point(xyz, reach, workers=-1, return_sorted=False)
        index = np.unique(np.concatenate([np.asarray(b, np.int64) for b in balls] or [np.zeros(0, np.int64)]))
        return self.full_xyz[index], self.normals_at(index)

    def normals_at(self, index: np.ndarray) -> np.ndarray:
        """As open3d's estimate_normals with a hybrid search (the max_nn nearest within the radius):
        the covariance's least eigenvector (unoriented: the point-to-plane ICP ignores the sign)."""
        normals = np.zeros((len(index), 3))
        normals[:, 2] = 1.0  # fewer than 3 neighbours, as open3d
        for chunk in _chunks(len(index), 100_000):
            distance, neighbour = self._tree.query(self.full_xyz[index[chunk]], k=self.max_nn,
                                                   distance_upper_bound=self.radius, workers=-1)
            valid = np.isfinite(distance)
            points = self.full_xyz[np.where(valid, neighbour, 0)]
            count = valid.sum(axis=1)
            mean = (points * valid[..., None]).sum(axis=1) / count[:, None]
            centered = (points - mean[:, None]) * valid[..., None]
            covariance = np.einsum("nki,nkj->nij", centered, centered)
            _, vectors = np.linalg.eigh(covariance)
            block = normals[chunk]  # a view
            block[count >= 3] = vectors[count >= 3, :, 0]
        return normals


def registration_target(xyz: np.ndarray, spacing: float, voxel_m: float):
    """The ICP's target: with voxel_m > 0 a ScanTarget (one point per voxel of that size, the
    centroid of the voxel's points, normals on the subsample), else the whole cloud with its
    normals (an open3d cloud)."""
    if voxel_m <= 0:
        cloud = to_open3d(xyz)
        cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius(spacing), max_nn=30))
        return cloud
    return ScanTarget(np.asarray(xyz, np.float64), spacing, voxel_m)


LEVEL_DISTANCE_VOXELS = 4  # a stage's subsample: voxels of at most a quarter of its correspondence distance


class TargetLevel:
    """One subsample of a ScanTarget: its points (each the centroid of `weights` scan points), their
    normals and search tree made when first asked for."""

    def __init__(self, xyz: np.ndarray, weights: np.ndarray, normal_radius_m: float):
        self.xyz, self.weights, self.normal_radius_m = xyz, weights, normal_radius_m
        self._cloud, self._tree = None, None

    @property
    def points_only(self) -> o3d.geometry.PointCloud:
        """An open3d cloud of the points, without normals (what a point-to-point ICP reads)."""
        return self._cloud if self._cloud is not None else to_open3d(self.xyz)

    @property
    def cloud(self) -> o3d.geometry.PointCloud:
        if self._cloud is None:
            self._cloud = to_open3d(self.xyz)
            self._cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=self.normal_radius_m, max_nn=30))
        return self._cloud

    @property
    def normals(self) -> np.ndarray:
        return np.asarray(self.cloud.normals)

    @property
    def tree(self) -> cKDTree:
        if self._tree is None:
            self._tree = cKDTree(self.xyz)
        return self._tree


def median_spacing(xyz: np.ndarray, sample: int = 100_000, seed: int = 0) -> float:
    """Median distance from a point to its nearest neighbour (on a random sample of points)."""
    if len(xyz) < 2:
        return 0.0
    pick = np.random.default_rng(seed).choice(len(xyz), min(sample, len(xyz)), replace=False)
    distances, _ = cKDTree(xyz).query(xyz[pick], k=2, workers=-1)
    return float(np.median(distances[:, 1]))


def multiscale_icp(source: np.ndarray, target: np.ndarray, max_distance_m: float, scales: int = 3,
                   init: np.ndarray | None = None, iterations: int = 30) -> tuple[np.ndarray, float, float]:
    """Rigid point-to-plane ICP, coarse to fine: (target_from_source 4x4, fitness, inlier rmse)."""
    transform = np.eye(4) if init is None else np.asarray(init, float)
    result = None
    for level in range(scales):
        distance = max_distance_m / 2 ** level
        voxel = distance / 4
        src = to_open3d(source).voxel_down_sample(voxel)
        tgt = to_open3d(target).voxel_down_sample(voxel)
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel * 2, max_nn=30))
        result = o3d.pipelines.registration.registration_icp(
            src, tgt, distance, transform,
            o3d.pipelines.registration.TransformationEstimationPointToPlane(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations))
        transform = np.asarray(result.transformation)
    return transform, float(result.fitness), float(result.inlier_rmse)


def _rotation_from_vector(omega: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(omega).as_matrix()


def point_to_plane_icp_with_scale(source: np.ndarray, target: np.ndarray, target_normals: np.ndarray,
                                  init: np.ndarray, max_distance: float, iterations: int = 30,
                                  tree: cKDTree | None = None) -> tuple[np.ndarray, float, float]:
    """Similarity ICP minimizing point-to-plane distances with Tukey weights: (4x4, fitness, rmse).

    open3d's point-to-plane estimation is rigid only; point-to-point with scale is biased by the
    target's sampling (a sparse scan pulls the source towards its points). Gauss-Newton on
    n . (s R p + t - q) with the update expressed about the source centroid keeps scale well posed."""
    tree = tree or cKDTree(target)
    transform = np.asarray(init, float).copy()
    fitness, rmse = 0.0, np.inf
    for _ in range(iterations):
        moved = source @ transform[:3, :3].T + transform[:3, 3]
        distance, index = tree.query(moved, distance_upper_bound=max_distance, workers=-1)
        valid = np.isfinite(distance)
        fitness = float(valid.mean())
        if valid.sum() < 10:
            break
        p, q, n = moved[valid], target[index[valid]], target_normals[index[valid]]
        center = p.mean(axis=0)
        rel = p - center
        residual = np.einsum("ij,ij->i", n, p - q)
        weight = np.clip(1 - (residual / max_distance) ** 2, 0, None) ** 2
        jacobian = np.hstack([np.cross(rel, n), n, np.einsum("ij,ij->i", n, rel)[:, None]])
        lhs = (jacobian * weight[:, None]).T @ jacobian
        rhs = -(jacobian * weight[:, None]).T @ residual
        step = np.linalg.solve(lhs + 1e-9 * np.eye(7), rhs)
        update_linear = (1 + step[6]) * _rotation_from_vector(step[:3])
        update = np.eye(4)
        update[:3, :3] = update_linear
        update[:3, 3] = center + step[3:6] - update_linear @ center
        transform = update @ transform
        rmse = float(np.sqrt(np.average(residual ** 2, weights=weight + 1e-12)))
        if np.abs(step).max() < 1e-7:
            break
    return transform, fitness, rmse
