"""The occlusion mesh in bounded memory: spatial tiles with an overlap, each meshed alone, merged.

The Delaunay graph cut's peak memory grows with its points (measured: 1.42 GB at 200k points with 6
rays each, 5.1 GB at 1M). Above what a memory budget allows, the points are cut into tiles (a k-d
split at the median of the longest side, so tiles hold about the same number of points); each tile
takes its core's points plus those within `overlap_m` around it, and the rays of those points. Each
tile is cut alone; only its triangles whose centroid lies in its core are kept (the tile's own hull
walls, at the far side of the overlap, never are). The cores partition space, so every triangle
of the merged surface comes from exactly one tile; the vertices are the input points themselves,
so triangles of neighbouring tiles that agree share their vertices and edges: no seam where the
tiles agree, and the overlap makes them agree (measured in tests/test_tiled_mesh.py).

Beside the tiles, the adaptive subsample: one point per voxel whose size follows the pixel
footprint of the nearest camera (never finer than the mesh resolution), so that detail stays where
cameras look closely and the far, coarsely seen parts of a large scan cost few points.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy.spatial import cKDTree

from rdc.executor import LocalExecutor, Setup
from rdc.geometry.cloud_ops import voxel_subsample_index
from rdc.geometry.delaunay_mesh import graph_cut_triangles

log = logging.getLogger("rdc.tiled_mesh")

# Peak bytes of the graph cut per mesh point (benchmarks/occlusion.py: 1.42 GB at 200k points and
# 5.1 GB at 1M, 6 rays per point, the interpreter's ~0.3 GB included): 5.6 KB, rounded up.
GRAPH_CUT_BYTES_PER_POINT = 6000
BASE_MEMORY_GB = 0.5  # the interpreter, numpy, open3d and the step's own arrays besides the cut


def tile_point_budget(memory_gb: float) -> int:
    """Mesh points one tile may hold for the graph cut to stay within `memory_gb`."""
    return max(1000, int((memory_gb - BASE_MEMORY_GB) * 1e9 / GRAPH_CUT_BYTES_PER_POINT))


def _inside(points: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    return np.all((points >= low) & (points < high), axis=1)


def tile_cores(points: np.ndarray, max_points: int, overlap_m: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """(low, high) boxes partitioning space (the outer ones open to infinity), each holding at most
    `max_points` points once grown by `overlap_m`: a k-d split at the median along the box's longest
    side (measured on the points it holds)."""
    infinite = np.full(3, np.inf)
    pending, cores = [(-infinite, infinite, np.arange(len(points)))], []
    while pending:
        low, high, index = pending.pop()
        grown = _inside(points, low - overlap_m, high + overlap_m).sum() if len(index) else 0
        if grown <= max_points or len(index) < 2:
            cores.append((low, high))
            continue
        held = points[index]
        extent = np.ptp(held, axis=0)
        axis = int(np.argmax(extent))
        cut = float(np.median(held[:, axis]))
        left = held[:, axis] < cut
        if extent[axis] < overlap_m or left.all() or not left.any():
            # the overlap alone holds more than the budget (or the points lie on one plane): a
            # smaller core would not make a smaller tile
            log.warning(f"a tile of {grown} points exceeds the budget of {max_points}: the overlap "
                        f"({overlap_m:.3g} m) holds too many points; lower occlusion_mesh.tile_overlap")
            cores.append((low, high))
            continue
        left_high, right_low = high.copy(), low.copy()
        left_high[axis] = right_low[axis] = cut
        pending += [(low, left_high, index[left]), (right_low, high, index[~left])]
    return cores


def tiled_graph_cut(points: np.ndarray, ray_point: np.ndarray, ray_end: np.ndarray, resolution_m: float,
                    max_points: int, overlap_m: float, progress=lambda items, *a, **k: items, executor=None,
                    parallel_tiles: int = 1, **cut_options):
    """The Delaunay graph cut's surface (triangles indexing `points`) built tile by tile, at most
    `max_points` points per tile; and a report (tiles, points per tile, each tile's timings).

    The tiles are units of `executor` (rdc.executor; default: one after another in this process),
    `parallel_tiles` at a time whatever the executor's workers (each tile's cut takes the memory
    budget): each worker holds the points and rays once, and one tile's graph cut at a time. Tiles
    cut one at a time in this process show their own stages' bars (qhull, ray votes, graph cut)
    under the tiles' bar."""
    points = np.ascontiguousarray(points, np.float64)
    cores = tile_cores(points, max_points, overlap_m)
    if len(cores) == 1:
        triangles, report = graph_cut_triangles(points, ray_point, ray_end, resolution_m, progress=progress,
                                                **cut_options)
        return triangles, {**report, "tiles": 1, "tile_points_max": len(points)}
    log.info(f"occlusion mesh in {len(cores)} tiles of at most {max_points} points ({overlap_m:.3g} m overlap)")
    ray_point, ray_end = np.asarray(ray_point, np.int64), np.asarray(ray_end, np.float64)
    executor = executor if executor is not None else LocalExecutor()
    in_process = executor.kind == "local" and parallel_tiles == 1  # a tile's own bars can reach the terminal
    inner = {"progress": progress} if in_process else {}
    setup = Setup(_tile_state, (points, ray_point, ray_end, resolution_m, overlap_m, {**cut_options, **inner}))
    # in order: the merged triangles are the same, in the same order, on any executor
    results = executor.map(_cut_tile, cores, setup, workers=parallel_tiles, ordered=True, at_once=parallel_tiles)
    kept, tile_reports = [], []
    for triangles, tile_report in progress(results, "occlusion mesh: tiles", total=len(cores), unit="tile"):
        kept.append(triangles)
        tile_reports.append(tile_report)
    triangles = np.concatenate(kept) if kept else np.zeros((0, 3), np.int64)
    return triangles, {"tiles": len(cores), "tile_points_max": max(t["points"] for t in tile_reports),
                       "tile_overlap_m": overlap_m, "rays": len(ray_point), "tile_reports": tile_reports,
                       **{key: round(sum(t.get(key, 0.0) for t in tile_reports), 2)
                          for key in ("delaunay_s", "rays_s", "graph_cut_s")}}


def _tile_state(points, ray_point, ray_end, resolution_m, overlap_m, cut_options) -> dict:
    return dict(points=points, ray_point=ray_point, ray_end=ray_end, resolution_m=resolution_m,
                overlap_m=overlap_m, cut_options=cut_options)


def _cut_tile(state: dict, core: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, dict]:
    """One tile (an executor's unit): the triangles of its cut whose centroid lies in its core."""
    points, ray_point, overlap_m = state["points"], state["ray_point"], state["overlap_m"]
    low, high = core
    members = np.flatnonzero(_inside(points, low - overlap_m, high + overlap_m))
    local = np.full(len(points), -1, np.int64)
    local[members] = np.arange(len(members))
    rays = np.flatnonzero(local[ray_point] >= 0)
    triangles, report = graph_cut_triangles(points[members], local[ray_point[rays]], state["ray_end"][rays],
                                            state["resolution_m"], **state["cut_options"])
    triangles = members[triangles]  # back to the indices of `points`
    centroids = points[triangles].mean(axis=1)
    return triangles[_inside(centroids, low, high)], {"points": len(members), "rays": len(rays),
                                                      **{k: v for k, v in report.items() if k.endswith("_s")}}


def footprint_subsample_index(xyz: np.ndarray, resolution_m: float, camera_centers: np.ndarray,
                              focal_px: np.ndarray, footprint_px: float, max_factor: float) -> np.ndarray:
    """Index of one point per voxel, the voxel `footprint_px` pixels of the nearest camera where the
    point is (its distance over that camera's focal length), clipped to [1, max_factor] times
    `resolution_m`, in steps of a factor 2; in input order. Without cameras: the uniform subsample."""
    if footprint_px <= 0 or len(camera_centers) == 0 or max_factor <= 1:
        return voxel_subsample_index(xyz, resolution_m)
    distance, nearest = cKDTree(camera_centers).query(xyz, workers=-1)
    footprint = footprint_px * distance / np.asarray(focal_px, float)[nearest]
    level = np.floor(np.log2(np.clip(footprint / resolution_m, 1.0, max_factor))).astype(int)
    picked = []
    for k in np.unique(level):
        members = np.flatnonzero(level == k)
        picked.append(members[voxel_subsample_index(xyz[members], resolution_m * 2.0 ** k)])
    return np.sort(np.concatenate(picked))
