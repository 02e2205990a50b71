"""Visibility-aware Delaunay meshing (Labatut, Pons and Keriven 2009).

The points are tetrahedralized; every point-camera ray says that the tetrahedra it crosses are free
space (outside) and that the one just behind the point is matter (inside). A minimum s-t cut
(PyMaxflow) labels the tetrahedra, trading those votes against a surface-quality term per facet;
the surface is the set of facets between an inside and an outside tetrahedron, so it is closed and
has no holes for a camera to see through. The ray walks are numba loops over the tetrahedra.
"""

from __future__ import annotations

import logging
import os
import time

import maxflow
import numba
import numpy as np
from scipy.spatial import Delaunay

log = logging.getLogger("rdc.delaunay")
# numba tries TBB first and warns when the installed one is too old; OpenMP or its own pool serve.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

_FACE = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # face j: the vertices but j


@numba.njit(cache=True, inline="always")
def _cross(a, b):
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@numba.njit(cache=True)
def _walk(points, simplices, neighbors, origins, targets, start_tets, weight, facet_cap, source_cap,
          first, last, max_steps):
    """Walk rays origin -> target through the tetrahedra, voting the crossed facets free.

    facet_cap[t, j] accumulates the capacity of the edge from t's neighbour across face j into t
    (the ray comes from the neighbour's side); source_cap[t] where the ray leaves the hull or ends
    in t (the camera's cell).
    """
    lost = 0
    for r in range(first, last):
        tet = start_tets[r]
        if tet < 0:
            continue
        x = origins[r].copy()
        direction = targets[r] - x
        remaining = np.sqrt(np.sum(direction * direction))
        if remaining == 0.0:
            continue
        direction /= remaining
        entry = -1
        for _ in range(max_steps):
            best_t, best_j = np.inf, -1
            for j in range(4):
                if j == entry:
                    continue
                a = points[simplices[tet, (j + 1) % 4]]
                b = points[simplices[tet, (j + 2) % 4]]
                c = points[simplices[tet, (j + 3) % 4]]
                normal = _cross(b - a, c - a)
                if np.dot(normal, points[simplices[tet, j]] - a) > 0:
                    normal = -normal  # outward
                speed = np.dot(normal, direction)
                if speed <= 0:
                    continue
                t = np.dot(normal, a - x) / speed
                if t < best_t:
                    best_t, best_j = t, j
            if best_j < 0:
                lost += 1
                break
            best_t = max(best_t, 0.0)
            if best_t >= remaining:
                source_cap[tet] += weight
                break
            neighbour = neighbors[tet, best_j]
            if neighbour < 0:
                source_cap[tet] += weight
                break
            facet_cap[tet, best_j] += weight
            x += best_t * direction
            remaining -= best_t
            entry = -1
            for k in range(4):
                if neighbors[neighbour, k] == tet:
                    entry = k
            tet = neighbour
        else:
            lost += 1
    return lost


@numba.njit(parallel=True, cache=True)
def _walk_all(points, simplices, neighbors, origins, targets, start_tets, weight, n_chunks, max_steps):
    n_tets = len(simplices)
    facet_caps = np.zeros((n_chunks, n_tets, 4), np.float32)
    source_caps = np.zeros((n_chunks, n_tets), np.float32)
    lost = np.zeros(n_chunks, np.int64)
    bounds = np.linspace(0, len(origins), n_chunks + 1).astype(np.int64)
    for chunk in numba.prange(n_chunks):
        lost[chunk] = _walk(points, simplices, neighbors, origins, targets, start_tets, weight,
                            facet_caps[chunk], source_caps[chunk], bounds[chunk], bounds[chunk + 1], max_steps)
    return facet_caps.sum(axis=0), source_caps.sum(axis=0), lost.sum()


@numba.njit(cache=True)
def _facet_pairs(neighbors):
    """Each interior facet once: (t, j, u, k) with u = neighbors[t, j], t = neighbors[u, k], t < u."""
    n = 0
    for t in range(len(neighbors)):
        for j in range(4):
            if neighbors[t, j] > t:
                n += 1
    out = np.empty((n, 4), np.int64)
    i = 0
    for t in range(len(neighbors)):
        for j in range(4):
            u = neighbors[t, j]
            if u > t:
                for k in range(4):
                    if neighbors[u, k] == t:
                        out[i] = (t, j, u, k)
                i += 1
    return out


def circumspheres(points: np.ndarray, simplices: np.ndarray):
    """Circumcentres and radii; flat tetrahedra get a centre at infinity."""
    a = points[simplices[:, 0]]
    edges = points[simplices[:, 1:]] - a[:, None, :]
    rhs = 0.5 * np.einsum("nij,nij->ni", edges, edges)
    det = np.linalg.det(edges)
    ok = np.abs(det) > 1e-12 * np.einsum("nij,nij->n", edges, edges) ** 1.5
    centers = np.full_like(a, np.inf)
    centers[ok] = a[ok] + np.linalg.solve(edges[ok], rhs[ok][..., None])[..., 0]
    radii = np.linalg.norm(centers - a, axis=1)
    return centers, radii


def facet_quality(points, simplices, pairs):
    """Labatut's surface-quality weight 1 - min(cos phi, cos psi) of each facet, in [0, 2]:
    low where both tetrahedra's circumspheres lie on their own side (a facet on a sampled surface)."""
    centers, radii = circumspheres(points, simplices)
    cosines = []
    for tet, face in ((pairs[:, 0], pairs[:, 1]), (pairs[:, 2], pairs[:, 3])):
        corners = points[simplices[tet[:, None], _FACE[face]]]
        normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        normal /= np.linalg.norm(normal, axis=1, keepdims=True) + 1e-300
        towards_tet = np.einsum("ij,ij->i", normal, points[simplices[tet, face]] - corners[:, 0]) > 0
        normal[~towards_tet] *= -1
        with np.errstate(invalid="ignore"):
            cosine = np.einsum("ij,ij->i", normal, centers[tet] - corners[:, 0]) / radii[tet]
        cosines.append(np.where(np.isfinite(cosine), np.clip(cosine, -1, 1), 1.0))
    return 1.0 - np.minimum(*cosines)


def rays_of(points, offsets, image_ids, centers_by_id, max_rays_per_point: int):
    """Point index and camera centre of every point-camera ray (at most max_rays_per_point per point,
    spread over the point's list)."""
    counts = np.diff(offsets)
    keep_counts = np.minimum(counts, max_rays_per_point)
    owner = np.repeat(np.arange(len(points)), keep_counts)
    rank = np.arange(len(owner)) - np.repeat(np.cumsum(keep_counts) - keep_counts, keep_counts)
    position = offsets[owner] + (rank * counts[owner]) // np.maximum(keep_counts[owner], 1)
    table = np.full((max(centers_by_id) + 1, 3), np.nan)
    for image_id, center in centers_by_id.items():
        table[image_id] = center
    cameras = table[image_ids[position]]
    known = np.isfinite(cameras).all(axis=1)
    return owner[known], cameras[known]


def delaunay_graph_cut(points: np.ndarray, ray_point: np.ndarray, ray_end: np.ndarray, resolution_m: float,
                       quality_weight: float = 0.01, behind_m: float | None = None):
    """Closed surface (vertices, triangles) of the points, from rays points[ray_point] -> ray_end
    (the cameras that see each point); and a report."""
    timings, report = {}, {}
    start = time.perf_counter()
    points = np.ascontiguousarray(points, np.float64)
    tetrahedralization = Delaunay(points, qhull_options="Qbb Qc Qz Q12")
    simplices = tetrahedralization.simplices.astype(np.int64)
    neighbors = tetrahedralization.neighbors.astype(np.int64)
    timings["delaunay_s"] = time.perf_counter() - start

    start = time.perf_counter()
    owner, cameras = ray_point, ray_end
    direction = cameras - points[owner]
    direction /= np.linalg.norm(direction, axis=1, keepdims=True)
    step = 1e-3 * resolution_m
    origins = points[owner] + step * direction
    start_tets = tetrahedralization.find_simplex(origins).astype(np.int64)
    behind = behind_m if behind_m is not None else resolution_m
    behind_tets = tetrahedralization.find_simplex(points[owner] - behind * direction)
    n_chunks = max(1, min(numba.get_num_threads(), os.cpu_count() or 1, 4))
    facet_cap, source_cap, lost = _walk_all(points, simplices, neighbors, origins, cameras, start_tets,
                                            1.0, n_chunks, 100_000)
    sink_cap = np.zeros(len(simplices), np.float32)
    np.add.at(sink_cap, behind_tets[behind_tets >= 0], 1.0)
    timings["rays_s"] = time.perf_counter() - start

    start = time.perf_counter()
    pairs = _facet_pairs(neighbors)
    quality = quality_weight * facet_quality(points, simplices, pairs)
    graph = maxflow.Graph[float](len(simplices), len(pairs))
    nodes = graph.add_nodes(len(simplices))
    t, j, u, k = pairs.T
    # t -> u is crossed by rays coming from t's side into u: recorded as facet_cap[u, k]
    graph.add_edges(t, u, facet_cap[u, k] + quality, facet_cap[t, j] + quality)
    graph.add_grid_tedges(nodes, source_cap.astype(np.float64), sink_cap.astype(np.float64))
    flow = graph.maxflow()
    inside = graph.get_grid_segments(nodes)
    timings["graph_cut_s"] = time.perf_counter() - start

    triangles = surface_triangles(points, simplices, neighbors, inside)
    used = np.unique(triangles)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    report.update({"tetrahedra": len(simplices), "rays": len(owner), "rays_lost": int(lost),
                   "rays_starting_outside": int((start_tets < 0).sum()), "inside_tetrahedra": int(inside.sum()),
                   "cut_cost": float(flow), **{key: round(value, 2) for key, value in timings.items()}})
    return points[used], remap[triangles], report


def surface_triangles(points, simplices, neighbors, inside):
    """Facets of inside tetrahedra whose neighbour is outside (or beyond the hull), facing out."""
    neighbour_inside = np.where(neighbors >= 0, inside[np.maximum(neighbors, 0)], False)
    tet, face = np.nonzero(inside[:, None] & ~neighbour_inside)
    triangles = simplices[tet[:, None], _FACE[face]]
    corner = points[triangles[:, 0]]
    normal = np.cross(points[triangles[:, 1]] - corner, points[triangles[:, 2]] - corner)
    flip = np.einsum("ij,ij->i", normal, points[simplices[tet, face]] - corner) > 0
    triangles[flip] = triangles[flip][:, ::-1]
    return triangles
