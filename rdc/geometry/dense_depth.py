"""Dense ground truth: the occlusion surface's depth where scan points support it.

A pixel without a visible scan point takes the occlusion surface's depth when the surface point its
ray hits lies within `support` local point spacings (in 3-D) of the visible scan point nearest to it
in the image, and on that point's tangent plane (within `plane_sigmas` times the scan's noise).
Holes of the scan (the surface closed over nothing) are farther than that from every point, and the
slanted facets that bridge a depth jump or cut a concave corner leave the tangent plane, so they get
nothing: no interpolation across them. The measured pixels keep their scan point's own depth.
"""

from __future__ import annotations

import cv2
import numpy as np
from scipy.spatial import cKDTree

NEIGHBOUR_FOR_SPACING = 4  # the local spacing: distance to the 4th nearest neighbour


def local_spacing(xyz: np.ndarray, chunk: int = 1_000_000) -> np.ndarray:
    """(N,) float32 distance of every point to its 4th nearest neighbour (itself excluded)."""
    tree = cKDTree(xyz)
    out = np.empty(len(xyz), np.float32)
    for start in range(0, len(xyz), chunk):
        distance, _ = tree.query(xyz[start:start + chunk], k=NEIGHBOUR_FOR_SPACING + 1, workers=-1)
        out[start:start + chunk] = distance[:, -1]
    return out


def normals_and_noise(xyz: np.ndarray, neighbours: int = 16, sample: int = 20_000, seed: int = 0):
    """(N, 3) float32 unit normals (PCA of `neighbours` points), and the scan's noise: the median
    distance of points to their neighbourhood's plane (on a sample; planar patches are the majority,
    so edges and corners, where the plane fits badly, do not raise it)."""
    import open3d as o3d

    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(xyz, np.float64)))
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(neighbours))
    normals = np.asarray(cloud.normals, np.float32)
    pick = np.random.default_rng(seed).choice(len(xyz), min(sample, len(xyz)), replace=False)
    _, index = cKDTree(xyz).query(xyz[pick], k=min(neighbours, len(xyz)), workers=-1)
    local = xyz[index] - xyz[index].mean(axis=1, keepdims=True)
    smallest = np.linalg.eigvalsh(np.einsum("nki,nkj->nij", local, local) / index.shape[1])[:, 0]
    return normals, float(np.median(np.sqrt(np.maximum(smallest, 0))))


def nearest_point_per_pixel(flat: np.ndarray, z: np.ndarray, index: np.ndarray, n_pixels: int) -> np.ndarray:
    """(n_pixels,) index of the nearest visible point in each pixel, -1 where none."""
    owner = np.full(n_pixels, -1, np.int64)
    if len(flat):
        order = np.lexsort((z, flat))
        first = np.ones(len(order), bool)
        first[1:] = flat[order[1:]] != flat[order[:-1]]
        owner[flat[order[first]]] = index[order[first]]
    return owner


def supported_surface(occlusion: np.ndarray, measured: np.ndarray, owner: np.ndarray, xyz: np.ndarray,
                      spacing_m: np.ndarray, normals: np.ndarray, plane_tolerance_m: float, rays: np.ndarray,
                      cam_from_world: np.ndarray, support: float) -> np.ndarray:
    """(H, W) bool: pixels without a measurement whose occlusion-surface point lies within `support`
    local spacings of the measured point nearest in the image and within `plane_tolerance_m` of its
    tangent plane. `rays`: (H*W, 3) camera-space directions with z = 1; `owner`: (H*W,) point index
    of every measured pixel."""
    height, width = occlusion.shape
    candidates = (occlusion > 0) & ~measured
    if not measured.any() or not candidates.any():
        return np.zeros(occlusion.shape, bool)
    _, labels = cv2.distanceTransformWithLabels((~measured).astype(np.uint8), cv2.DIST_L2, 5,
                                                labelType=cv2.DIST_LABEL_PIXEL)
    measured_flat = np.flatnonzero(measured.reshape(-1))
    pixel = np.flatnonzero(candidates.reshape(-1))
    nearest_pixel = measured_flat[labels.reshape(-1)[pixel] - 1]
    point = owner[nearest_pixel]
    point_cam = xyz[point] @ cam_from_world[:, :3].T + cam_from_world[:, 3]
    surface_cam = rays[pixel] * occlusion.reshape(-1)[pixel, None]
    gap = surface_cam - point_cam
    normal_cam = normals[point] @ cam_from_world[:, :3].T
    off_plane = np.abs(np.einsum("ij,ij->i", gap, normal_cam))
    near = np.linalg.norm(gap, axis=1) <= support * spacing_m[point]
    supported = np.zeros(height * width, bool)
    supported[pixel[near & (off_plane <= plane_tolerance_m)]] = True
    return supported.reshape(height, width)
