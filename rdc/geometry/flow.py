"""Optical flow of a rigid scene: the pixels of frame a with a depth, moved by the relative pose into
frame b through b's camera model (distortion included), kept where b sees them.

Flow is the displacement of a pixel centre: a pixel (col, row) of a lands at (col + 0.5 + u,
row + 0.5 + v) in b, COLMAP's pixel convention (the top-left pixel's centre at 0.5, 0.5).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from rdc.geometry.camera import CameraModel

MIN_DEPTH_M = 0.05


def b_from_a(cam_from_world_a: np.ndarray, cam_from_world_b: np.ndarray) -> np.ndarray:
    """(3, 4) the rigid transform taking a's camera coordinates into b's."""
    rotation_a, translation_a = cam_from_world_a[:3, :3], cam_from_world_a[:3, 3]
    rotation_b, translation_b = cam_from_world_b[:3, :3], cam_from_world_b[:3, 3]
    rotation = rotation_b @ rotation_a.T
    return np.hstack([rotation, (translation_b - rotation @ translation_a)[:, None]])


@lru_cache(maxsize=8)
def _rays_and_radius(camera: CameraModel) -> tuple[np.ndarray, np.ndarray, float]:
    """Every pixel centre's ray (H, W, 3, z = 1), where it is finite (H, W), and the largest squared
    normalized radius they reach: beyond it a lens model folds back, so points out there must not
    be projected into the image."""
    rays = camera.pixel_rays()
    finite = np.isfinite(rays).all(axis=2)
    radius2 = float((rays[finite, 0] ** 2 + rays[finite, 1] ** 2).max())
    return rays, finite, radius2 * 1.0001


def pixel_centres(height: int, width: int) -> np.ndarray:
    """(H, W, 2) the (x, y) of every pixel centre."""
    cols, rows = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)
    return np.stack([cols, rows], axis=2)


def rigid_flow(depth_m: np.ndarray, camera_a: CameraModel, camera_b: CameraModel, b_from_a_pose: np.ndarray,
               occlusion_b: np.ndarray | None, relative_tolerance: float) -> np.ndarray:
    """(H, W, 2) float32 flow in pixels from a to b, NaN where a has no depth or the moved point
    falls behind b, outside its image, or does not agree within `relative_tolerance` with b's
    occlusion depth (`occlusion_b`: camera z, 0 = nothing: then unknown, dropped; None: no check)."""
    rays, finite, _ = _rays_and_radius(camera_a)
    has_depth = np.isfinite(depth_m) & (depth_m > 0) & finite
    rows, cols = np.nonzero(has_depth)
    points_a = rays[rows, cols] * depth_m[rows, cols, None].astype(np.float64)
    points_b = points_a @ b_from_a_pose[:, :3].T + b_from_a_pose[:, 3]
    landed, seen = project_seen(points_b, camera_b, occlusion_b, relative_tolerance)
    flow_px = np.full((*depth_m.shape, 2), np.nan, np.float32)
    centres = np.stack([cols + 0.5, rows + 0.5], axis=1)
    flow_px[rows[seen], cols[seen]] = landed[seen] - centres[seen]
    return flow_px


def project_seen(points_b: np.ndarray, camera_b: CameraModel, occlusion_b: np.ndarray | None,
                 relative_tolerance: float) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) pixel positions in b (NaN where not projected) and which points b sees there."""
    *_, radius2 = _rays_and_radius(camera_b)
    z = points_b[:, 2]
    in_front = z > MIN_DEPTH_M
    safe_z = np.where(in_front, z, 1.0)
    normalized2 = (points_b[:, 0] ** 2 + points_b[:, 1] ** 2) / safe_z ** 2
    projectable = in_front & (normalized2 <= radius2)
    landed = np.full((len(points_b), 2), np.nan)
    if projectable.any():
        landed[projectable] = camera_b.project(points_b[projectable])
    with np.errstate(invalid="ignore"):
        seen = projectable & (landed[:, 0] >= 0) & (landed[:, 0] < camera_b.width) & (landed[:, 1] >= 0) \
            & (landed[:, 1] < camera_b.height)
    if occlusion_b is not None:
        cols, rows = landed[seen, 0].astype(int), landed[seen, 1].astype(int)
        surface_m = occlusion_b[rows, cols]
        agrees = (surface_m > 0) & (np.abs(z[seen] - surface_m) <= relative_tolerance * surface_m)
        seen[np.flatnonzero(seen)[~agrees]] = False
    return landed, seen


def sample_nearest(flow_px: np.ndarray, positions_px: np.ndarray) -> np.ndarray:
    """(N, 2) the flow of the pixels containing `positions_px` (x, y), NaN outside the image."""
    height, width = flow_px.shape[:2]
    out = np.full((len(positions_px), 2), np.nan, np.float32)
    with np.errstate(invalid="ignore"):
        inside = (positions_px[:, 0] >= 0) & (positions_px[:, 0] < width) & (positions_px[:, 1] >= 0) \
            & (positions_px[:, 1] < height)
    cols, rows = positions_px[inside, 0].astype(int), positions_px[inside, 1].astype(int)
    out[inside] = flow_px[rows, cols]
    return out


def resize_flow(flow_px: np.ndarray, depth_m: np.ndarray, width: int, height: int) -> np.ndarray:
    """The flow at another image size, pooled as export pools depth (rdc.io.visualize.min_pool_depth):
    each target pixel keeps the flow of the nearest-depth source pixel whose centre falls in it
    (NaN when that one has no flow), scaled to the target's pixels."""
    rows, cols = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
    target_row = np.minimum(((rows + 0.5) * height / depth_m.shape[0]).astype(int), height - 1)
    target_col = np.minimum(((cols + 0.5) * width / depth_m.shape[1]).astype(int), width - 1)
    target = target_row * width + target_col
    order = np.lexsort((depth_m[rows, cols], target))  # by target pixel, nearest first
    first = order[np.unique(target[order], return_index=True)[1]]
    scale = np.array([width / depth_m.shape[1], height / depth_m.shape[0]], np.float32)
    out = np.full((height * width, 2), np.nan, np.float32)
    out[target[first]] = flow_px[rows[first], cols[first]] * scale
    return out.reshape(height, width, 2)
