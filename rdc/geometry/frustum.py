"""A point cloud sorted into cubic blocks, so that a frame only touches the points in its view and in
chunks of bounded size (a 100M-point cloud renders without a second copy of it per frame)."""

from __future__ import annotations

import numba
import numpy as np


class PointBlocks:
    def __init__(self, xyz: np.ndarray, target_blocks: int = 4096, sorted_xyz: bool = False):
        xyz = np.asarray(xyz)
        low = xyz.min(axis=0) if len(xyz) else np.zeros(3)
        extent = (xyz.max(axis=0) - low) if len(xyz) else np.ones(3)
        self.block_m = float(max(np.prod(np.maximum(extent, 1e-3)) / target_blocks, 1e-9) ** (1 / 3))
        cells = np.floor((xyz - low) / self.block_m).astype(np.int64)
        dims = cells.max(axis=0) + 1 if len(xyz) else np.ones(3, np.int64)
        keys = (cells[:, 0] * dims[1] + cells[:, 1]) * dims[2] + cells[:, 2]
        if sorted_xyz:
            self.xyz = xyz
        else:
            order = np.argsort(keys, kind="stable")
            self.xyz, keys = np.ascontiguousarray(xyz[order], np.float32), keys[order]
        boundaries = np.flatnonzero(np.diff(keys)) + 1
        self.starts = np.concatenate([[0], boundaries]).astype(np.int64)
        self.ends = np.concatenate([boundaries, [len(keys)]]).astype(np.int64)
        if len(keys):
            self.low = np.minimum.reduceat(self.xyz, self.starts, axis=0)
            self.high = np.maximum.reduceat(self.xyz, self.starts, axis=0)
        else:
            self.low = self.high = np.zeros((0, 3), np.float32)

    def visible(self, cam_from_world: np.ndarray, x_bounds, y_bounds, near_m: float) -> np.ndarray:
        """Blocks that may hold points inside the frustum: z >= near and x/z, y/z within the bounds
        of the image's normalized coordinates. A block is out when its 8 corners are all outside one
        of the five planes."""
        corners = np.stack([np.where(np.array(bits)[None, :], self.high, self.low)
                            for bits in np.ndindex(2, 2, 2)], axis=1)  # (B, 8, 3)
        cam = corners @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        x, y, z = cam[..., 0], cam[..., 1], cam[..., 2]
        outside = ((z < near_m).all(axis=1) | (x > x_bounds[1] * z).all(axis=1) | (x < x_bounds[0] * z).all(axis=1)
                   | (y > y_bounds[1] * z).all(axis=1) | (y < y_bounds[0] * z).all(axis=1))
        return np.flatnonzero(~outside)

    def chunks(self, blocks: np.ndarray, max_points: int = 4_000_000):
        """Slices of the sorted points covering `blocks`, each of at most ~max_points."""
        start, end, size = None, 0, 0
        for block in blocks:
            if start is not None and (self.starts[block] != end or size >= max_points):
                yield slice(start, end)
                start = None
            if start is None:
                start, size = self.starts[block], 0
            end = self.ends[block]
            size += end - self.starts[block]
        if start is not None:
            yield slice(start, end)


@numba.njit(cache=True)
def points_in_view(xyz, rotation, translation, min_depth, radius2):
    """Indices and camera coordinates (float64) of the points in front of the camera (z > min_depth)
    and inside the normalized radius sqrt(radius2): one pass, no temporary arrays of the chunk's size."""
    count = 0
    index = np.empty(len(xyz), np.int64)
    for i in range(len(xyz)):
        x = rotation[0, 0] * xyz[i, 0] + rotation[0, 1] * xyz[i, 1] + rotation[0, 2] * xyz[i, 2] + translation[0]
        y = rotation[1, 0] * xyz[i, 0] + rotation[1, 1] * xyz[i, 1] + rotation[1, 2] * xyz[i, 2] + translation[1]
        z = rotation[2, 0] * xyz[i, 0] + rotation[2, 1] * xyz[i, 1] + rotation[2, 2] * xyz[i, 2] + translation[2]
        if z > min_depth and x * x + y * y <= radius2 * z * z:
            index[count] = i
            count += 1
    index = index[:count]
    cam = np.empty((count, 3))
    for k in range(count):
        i = index[k]
        for row in range(3):
            cam[k, row] = (rotation[row, 0] * xyz[i, 0] + rotation[row, 1] * xyz[i, 1]
                           + rotation[row, 2] * xyz[i, 2] + translation[row])
    return index, cam


@numba.njit(cache=True)
def unoccluded(pixels, depth, index, occlusion, threshold, keep_without_occluder):
    """The projected points that fall in the image and lie at most `threshold` behind the occlusion
    depth of their pixel: (index, flat pixel, depth as float32)."""
    height, width = occlusion.shape
    out_index = np.empty(len(index), np.int64)
    out_flat = np.empty(len(index), np.int64)
    out_depth = np.empty(len(index), np.float32)
    count = 0
    for k in range(len(index)):
        col, row = np.floor(pixels[k, 0]), np.floor(pixels[k, 1])
        if not (0 <= col < width and 0 <= row < height):
            continue
        occluder = occlusion[int(row), int(col)]
        # Through a hole of the occlusion geometry a point may be hidden: trust it only if asked.
        if (occluder <= 0 and keep_without_occluder) or (occluder > 0 and depth[k] <= occluder + threshold):
            out_index[count], out_flat[count] = index[k], int(row) * width + int(col)
            out_depth[count] = depth[k]
            count += 1
    return out_index[:count], out_flat[:count], out_depth[:count]
