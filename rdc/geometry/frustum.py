"""A point cloud sorted into cubic blocks, so that a frame only touches the points in its view and in
chunks of bounded size (a 100M-point cloud renders without a second copy of it per frame)."""

from __future__ import annotations

import os
import weakref
from collections import deque
from concurrent.futures import ThreadPoolExecutor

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


class PointIndex:
    """A cloud's points grouped into cubic blocks, for views that project only the blocks their
    frustum may see: `xyz` the points in block order (a copy: read in place through an index, the
    blocks cost more than the whole cloud read in order), `order` their index in the cloud. Block b
    holds xyz[starts[b]:ends[b]] (in increasing index), within low[b]..high[b]."""

    def __init__(self, xyz: np.ndarray, target_blocks: int = 16384):
        low = xyz.min(axis=0)
        extent = np.maximum(xyz.max(axis=0) - low, 1e-3)
        block_m = float(max(np.prod(extent) / target_blocks, 1e-9) ** (1 / 3))
        dims = np.floor(extent / block_m).astype(np.int64) + 1
        keys = _block_keys(xyz, low.astype(np.float64), block_m, dims)
        self.order = np.argsort(keys, kind="stable")
        keys = keys[self.order]
        boundaries = np.flatnonzero(np.diff(keys)) + 1
        del keys
        self.xyz = np.ascontiguousarray(xyz[self.order])
        self.starts = np.concatenate([[0], boundaries]).astype(np.int64)
        self.ends = np.concatenate([boundaries, [len(xyz)]]).astype(np.int64)
        self.low = np.minimum.reduceat(self.xyz, self.starts, axis=0)
        self.high = np.maximum.reduceat(self.xyz, self.starts, axis=0)

    visible = PointBlocks.visible


@numba.njit(cache=True)
def _block_keys(xyz, low, block_m, dims):
    keys = np.empty(len(xyz), np.int64)
    for i in range(len(xyz)):
        cx = min(int((xyz[i, 0] - low[0]) / block_m), dims[0] - 1)
        cy = min(int((xyz[i, 1] - low[1]) / block_m), dims[1] - 1)
        cz = min(int((xyz[i, 2] - low[2]) / block_m), dims[2] - 1)
        keys[i] = (cx * dims[1] + cy) * dims[2] + cz
    return keys


# Clouds this large are indexed on their first view (a view of 20M points costs 0.6 s unindexed, 0.2 s
# indexed on the large preset, and registering a large site renders it hundreds of times; the index
# holds a copy of the points, 32 bytes a point); smaller ones are projected whole.
INDEX_MIN_POINTS = 1_000_000
_INDEXES: dict = {}


def point_index(xyz: np.ndarray) -> PointIndex | None:
    """The PointIndex of `xyz` (built once per array and kept while it lives; a forked worker
    inherits its parent's), or None for a cloud too small to gain from one."""
    if len(xyz) < INDEX_MIN_POINTS:
        return None
    key = id(xyz)
    entry = _INDEXES.get(key)
    if entry is None or entry[0]() is not xyz:
        entry = (weakref.ref(xyz, lambda _, key=key: _INDEXES.pop(key, None)), PointIndex(xyz))
        _INDEXES[key] = entry
    return entry[1]


@numba.njit(cache=True, inline="always")
def _to_camera(xyz, i, rotation, translation):
    """Camera coordinates (float64) of point i."""
    x = rotation[0, 0] * xyz[i, 0] + rotation[0, 1] * xyz[i, 1] + rotation[0, 2] * xyz[i, 2] + translation[0]
    y = rotation[1, 0] * xyz[i, 0] + rotation[1, 1] * xyz[i, 1] + rotation[1, 2] * xyz[i, 2] + translation[1]
    z = rotation[2, 0] * xyz[i, 0] + rotation[2, 1] * xyz[i, 1] + rotation[2, 2] * xyz[i, 2] + translation[2]
    return x, y, z


@numba.njit(cache=True)
def points_in_view(xyz, rotation, translation, min_depth, radius2):
    """Indices and camera coordinates (float64) of the points in front of the camera (z > min_depth)
    and inside the normalized radius sqrt(radius2): one pass, no temporary arrays of the chunk's size."""
    count = 0
    index = np.empty(len(xyz), np.int64)
    for i in range(len(xyz)):
        x, y, z = _to_camera(xyz, i, rotation, translation)
        if z > min_depth and x * x + y * y <= radius2 * z * z:
            index[count] = i
            count += 1
    index = index[:count]
    cam = np.empty((count, 3))
    for k in range(count):
        cam[k, 0], cam[k, 1], cam[k, 2] = _to_camera(xyz, index[k], rotation, translation)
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


# COLMAP models projected here as pycolmap's img_from_cam does, to the last bit (tested): the other
# models go through pycolmap.
PROJECTED_MODELS = {"SIMPLE_PINHOLE": 0, "PINHOLE": 1, "SIMPLE_RADIAL": 2, "RADIAL": 3, "OPENCV": 4}


@numba.njit(cache=True, inline="always")
def _img_from_cam(x, y, w, kind, p):
    """Pixel (col, row) of the camera-space point (x, y, w), w > 0, by COLMAP's formulas and in their order."""
    if kind == 0:
        return (p[0] * x) / w + p[1], (p[0] * y) / w + p[2]
    if kind == 1:
        return (p[0] * x) / w + p[2], (p[1] * y) / w + p[3]
    u, v = x / w, y / w
    u2, v2 = u * u, v * v
    r2 = u2 + v2
    if kind == 2 or kind == 3:
        radial = p[3] * r2 if kind == 2 else p[3] * r2 + p[4] * r2 * r2
        return p[0] * (u + u * radial) + p[1], p[0] * (v + v * radial) + p[2]
    uv = u * v
    radial = p[4] * r2 + p[5] * r2 * r2
    du = u * radial + 2.0 * p[6] * uv + p[7] * (r2 + 2.0 * u2)
    dv = v * radial + 2.0 * p[7] * uv + p[6] * (r2 + 2.0 * v2)
    return p[0] * (u + du) + p[2], p[1] * (v + dv) + p[3]


@numba.njit(cache=True)
def img_from_cam(points, kind, params):
    """(N, 2) pixels of camera-space points (NaN where z is not positive), as pycolmap's img_from_cam."""
    out = np.empty((len(points), 2))
    for i in range(len(points)):
        if points[i, 2] >= 2.220446049250313e-16:
            out[i, 0], out[i, 1] = _img_from_cam(points[i, 0], points[i, 1], points[i, 2], kind, params)
        else:
            out[i, 0] = out[i, 1] = np.nan
    return out


def visible_in_slices(xyz, slices, rotation, translation, min_depth, radius2, kind, params, occlusion, threshold,
                      keep_without_occluder, threads: int | None = None):
    """visible_in_view over `slices` of `xyz` (a frame's chunks of blocks), cut into pieces of at
    most PIECE_POINTS, `threads` pieces at a time (it releases the GIL): per piece, in order, (index
    into xyz, flat pixel, depth), the same arrays as one call per slice (in one thread where few points
    are in view). Threads, not numba's parallel loops: frames render in forked processes, and GNU
    OpenMP (numba's threading layer here) aborts a forked child that uses it."""
    pieces = [slice(start, min(start + PIECE_POINTS, part.stop))
              for part in slices for start in range(part.start, part.stop, PIECE_POINTS)]

    def visible(piece: slice):
        index, flat, depth = visible_in_view(xyz[piece], rotation, translation, min_depth, radius2, kind, params,
                                             occlusion, threshold, keep_without_occluder)
        return index + piece.start, flat, depth

    threads = min(threads or os.cpu_count() or 1, MAX_THREADS, len(pieces))
    if threads <= 1 or sum(piece.stop - piece.start for piece in pieces) < MIN_THREADED_POINTS:
        yield from map(visible, pieces)
        return
    with ThreadPoolExecutor(threads) as pool:
        running = deque()
        for piece in pieces:
            running.append(pool.submit(visible, piece))
            if len(running) > 2 * threads:  # a few pieces in flight: memory stays bounded
                yield running.popleft().result()
        while running:
            yield running.popleft().result()


PIECE_POINTS = 500_000
MAX_THREADS = 8
MIN_THREADED_POINTS = 400_000  # fewer in view: the threads cost more than they save (the small scene: 0.7x)


@numba.njit(cache=True, nogil=True)
def visible_in_view(xyz, rotation, translation, min_depth, radius2, kind, params, occlusion, threshold,
                    keep_without_occluder):
    """points_in_view, the projection and unoccluded in one pass over `xyz` (no array of the chunk's
    size but the results): (index, flat pixel, depth as float32) of the points in front of the camera,
    inside the normalized radius, in the image and at most `threshold` behind its occlusion depth."""
    height, width = occlusion.shape
    out_index = np.empty(len(xyz), np.int64)
    out_flat = np.empty(len(xyz), np.int64)
    out_depth = np.empty(len(xyz), np.float32)
    count = 0
    for i in range(len(xyz)):
        x, y, z = _to_camera(xyz, i, rotation, translation)
        if not (z > min_depth and x * x + y * y <= radius2 * z * z):
            continue
        u, v = _img_from_cam(x, y, z, kind, params)
        # unoccluded's test, written out: as a helper returning a pixel or -1 the loop ran 30 % slower
        col, row = np.floor(u), np.floor(v)
        if not (0 <= col < width and 0 <= row < height):
            continue
        occluder = occlusion[int(row), int(col)]
        if (occluder <= 0 and keep_without_occluder) or (occluder > 0 and z <= occluder + threshold):
            out_index[count], out_flat[count] = i, int(row) * width + int(col)
            out_depth[count] = z
            count += 1
    return out_index[:count], out_flat[:count], out_depth[:count]


@numba.njit(cache=True, inline="always")
def _pixel_in_image(xyz, i, rotation, translation, min_depth, radius2, kind, params, width, height):
    """(whether point i is in front (z > min_depth), inside the normalized radius sqrt(radius2) and
    its pixel in the image, column, row, depth). Without the radius, a lens's distortion polynomial
    folds points far outside the field of view back into the image."""
    x, y, z = _to_camera(xyz, i, rotation, translation)
    in_view = z > min_depth and x * x + y * y <= radius2 * z * z
    u, v = _img_from_cam(x, y, z, kind, params) if in_view else (-1.0, -1.0)
    return 0 <= u < width and 0 <= v < height, u, v, z


@numba.njit(cache=True)
def pixels_in_image(xyz, rotation, translation, min_depth, radius2, kind, params, width, height):
    """(index, column, row, depth as float32, u, v as float32) of the points in front of the camera
    (z > min_depth), inside the normalized radius sqrt(radius2), whose pixel (floored: column, row;
    u, v the point's own) lies in the image: one pass
    to count, one to fill, so that a scan of 20M points needs no array of its size (a view of it
    then costs 0.1 s, not 2 s)."""
    return _pixels_in_ranges(xyz, np.zeros(0, np.int64), np.zeros(1, np.int64), np.full(1, len(xyz), np.int64),
                             rotation, translation, min_depth, radius2, kind, params, width, height)


@numba.njit(cache=True)
def pixels_in_blocks(xyz, order, starts, ends, blocks, rotation, translation, min_depth, radius2, kind, params,
                     width, height):
    """pixels_in_image over `blocks` of a PointIndex (`xyz` and `order` its own), the index into the
    cloud: the same points, pixels and depths as pixels_in_image of the cloud where the blocks cover
    every point in view, in block order."""
    return _pixels_in_ranges(xyz, order, starts[blocks], ends[blocks], rotation, translation, min_depth, radius2,
                             kind, params, width, height)


@numba.njit(cache=True)
def _pixels_in_ranges(xyz, order, starts, ends, rotation, translation, min_depth, radius2, kind, params, width,
                      height):
    """The points xyz[starts[r]:ends[r]] of each range r that project into the image, their index
    order[k] (k itself where `order` is empty)."""
    count = 0
    for r in range(len(starts)):
        for k in range(starts[r], ends[r]):
            inside, _, _, _ = _pixel_in_image(xyz, k, rotation, translation, min_depth, radius2, kind, params,
                                              width, height)
            if inside:
                count += 1
    index = np.empty(count, np.int64)
    columns = np.empty(count, np.int64)
    rows = np.empty(count, np.int64)
    depth = np.empty(count, np.float32)
    u_px = np.empty(count, np.float32)
    v_px = np.empty(count, np.float32)
    n = 0
    for r in range(len(starts)):
        for k in range(starts[r], ends[r]):
            inside, u, v, z = _pixel_in_image(xyz, k, rotation, translation, min_depth, radius2, kind, params,
                                              width, height)
            if inside:
                index[n] = order[k] if len(order) else k
                columns[n], rows[n], depth[n], u_px[n], v_px[n] = int(u), int(v), z, u, v
                n += 1
    return index, columns, rows, depth, u_px, v_px


@numba.njit(cache=True)
def nearest_into(depth, flat, z):
    """depth[flat] = min(depth[flat], z), repeated indices included (np.minimum.at, without its cost)."""
    for k in range(len(flat)):
        if z[k] < depth[flat[k]]:
            depth[flat[k]] = z[k]


@numba.njit(cache=True)
def count_into(counts, flat):
    """counts[flat] += 1 for every entry, repeated indices included (np.add.at)."""
    for k in range(len(flat)):
        counts[flat[k]] += 1
