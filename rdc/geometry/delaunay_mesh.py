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

from rdc.progress import estimated

log = logging.getLogger("rdc.delaunay")
RAY_BATCHES = 20  # the rays walk in this many batches at most, for progress
# the time bars of the two calls that report nothing, from measured rates (benchmarks/occlusion.py
# on 2 cores: qhull 33 s for 1M points; quality weights, graph and max-flow 19 s for 6.2M tetrahedra)
QHULL_S_PER_POINT = 33e-6
GRAPH_CUT_S_PER_TETRAHEDRON = 3.1e-6
# numba tries TBB first and warns when the installed one is too old; OpenMP or its own pool serve.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "workqueue", "tbb"]

_FACE = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])  # face j: the vertices but j


@numba.njit(parallel=True, cache=True)
def face_planes(points, simplices):
    """Each tetrahedron's four faces as outward planes (n, n . a): planes[t, j] for the face without
    vertex j, n not normalized. Computed once, they spare the ray walk its cross products and its
    random reads of the vertices (measured at 200k points: the walk 1.4x faster); 128 bytes a tetrahedron."""
    planes = np.empty((len(simplices), 4, 4))
    for tet in numba.prange(len(simplices)):
        for j in range(4):
            a, b, c, o = (simplices[tet, (j + 1) % 4], simplices[tet, (j + 2) % 4], simplices[tet, (j + 3) % 4],
                          simplices[tet, j])
            ax, ay, az = points[a, 0], points[a, 1], points[a, 2]
            ux, uy, uz = points[b, 0] - ax, points[b, 1] - ay, points[b, 2] - az
            vx, vy, vz = points[c, 0] - ax, points[c, 1] - ay, points[c, 2] - az
            nx, ny, nz = uy * vz - uz * vy, uz * vx - ux * vz, ux * vy - uy * vx
            if nx * (points[o, 0] - ax) + ny * (points[o, 1] - ay) + nz * (points[o, 2] - az) > 0:
                nx, ny, nz = -nx, -ny, -nz  # outward
            planes[tet, j, 0], planes[tet, j, 1], planes[tet, j, 2] = nx, ny, nz
            planes[tet, j, 3] = nx * ax + ny * ay + nz * az
    return planes


@numba.njit(cache=True, inline="always")
def _exit(planes, tet, entry, x0, x1, x2, d0, d1, d2):
    """(t, face) of the first face the ray x + t d leaves `tet` through (moving outwards through
    it), the entry face excluded; face -1 when none. Scalar code: no allocation."""
    best_t, best_j = np.inf, -1
    for j in range(4):
        if j != entry:
            nx, ny, nz = planes[tet, j, 0], planes[tet, j, 1], planes[tet, j, 2]
            speed = nx * d0 + ny * d1 + nz * d2
            if speed > 0:
                t = (planes[tet, j, 3] - (nx * x0 + ny * x1 + nz * x2)) / speed
                if t < best_t:
                    best_t, best_j = t, j
    return best_t, best_j


@numba.njit(cache=True, inline="always")
def _face_towards(neighbors, tet, other):
    """The face of `tet` shared with `other` (-1 if they are not neighbours)."""
    for k in range(4):
        if neighbors[tet, k] == other:
            return k
    return -1


@numba.njit(cache=True)
def _locate(points, simplices, planes, neighbors, tet, q0, q1, q2, max_steps):
    """The tetrahedron containing q, walking from `tet` along the segment from its centroid to q;
    -1 when q is outside the hull."""
    x0 = x1 = x2 = 0.0
    for k in range(4):
        x0 += 0.25 * points[simplices[tet, k], 0]
        x1 += 0.25 * points[simplices[tet, k], 1]
        x2 += 0.25 * points[simplices[tet, k], 2]
    d0, d1, d2 = q0 - x0, q1 - x1, q2 - x2
    remaining = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if remaining == 0.0:
        return tet
    d0, d1, d2 = d0 / remaining, d1 / remaining, d2 / remaining
    entry = -1
    for _ in range(max_steps):
        best_t, best_j = _exit(planes, tet, entry, x0, x1, x2, d0, d1, d2)
        if best_j < 0 or best_t >= remaining:
            return tet
        best_t = max(best_t, 0.0)
        neighbour = neighbors[tet, best_j]
        if neighbour < 0:
            return -1
        x0, x1, x2 = x0 + best_t * d0, x1 + best_t * d1, x2 + best_t * d2
        remaining -= best_t
        entry = _face_towards(neighbors, neighbour, tet)
        tet = neighbour
    return tet


@numba.njit(cache=True)
def _walk(points, simplices, planes, neighbors, vertex_tets, ray_point, targets, offset, behind, weight,
          facet_cap, source_cap, sink_cap, first, last, max_steps):
    """Walk the rays from points[ray_point] + offset towards their targets through the tetrahedra.

    facet_cap[t, j] accumulates the capacity of the edge from t's neighbour across face j into t
    (the ray comes from the neighbour's side); source_cap[t] where the ray leaves the hull or ends
    in t (the camera's cell); sink_cap for the cell `behind` the point, on the far side from the camera.
    """
    lost = 0
    for r in range(first, last):
        p = ray_point[r]
        p0, p1, p2 = points[p, 0], points[p, 1], points[p, 2]
        d0, d1, d2 = targets[r, 0] - p0, targets[r, 1] - p1, targets[r, 2] - p2
        length = np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
        if length <= offset:
            continue
        d0, d1, d2 = d0 / length, d1 / length, d2 / length
        start = vertex_tets[p]
        if start < 0:  # a duplicate point qhull left out of the tetrahedra
            continue
        back = _locate(points, simplices, planes, neighbors, start, p0 - behind * d0, p1 - behind * d1,
                       p2 - behind * d2, max_steps)
        if back >= 0:
            sink_cap[back] += weight
        x0, x1, x2 = p0 + offset * d0, p1 + offset * d1, p2 + offset * d2
        tet = _locate(points, simplices, planes, neighbors, start, x0, x1, x2, max_steps)
        if tet < 0:
            continue
        remaining = length - offset
        entry = -1
        for _ in range(max_steps):
            best_t, best_j = _exit(planes, tet, entry, x0, x1, x2, d0, d1, d2)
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
            x0, x1, x2 = x0 + best_t * d0, x1 + best_t * d1, x2 + best_t * d2
            remaining -= best_t
            entry = _face_towards(neighbors, neighbour, tet)
            tet = neighbour
        else:
            lost += 1
    return lost


@numba.njit(parallel=True, cache=True)
def _walk_all(points, simplices, planes, neighbors, vertex_tets, ray_point, targets, offset, behind, weight,
              facet_caps, source_caps, sink_caps, max_steps):
    """The rays in len(facet_caps) chunks on the threads, each chunk adding to its own caps; the rays lost."""
    n_chunks = len(facet_caps)
    lost = np.zeros(n_chunks, np.int64)
    bounds = np.linspace(0, len(ray_point), n_chunks + 1).astype(np.int64)
    for chunk in numba.prange(n_chunks):
        lost[chunk] = _walk(points, simplices, planes, neighbors, vertex_tets, ray_point, targets, offset, behind,
                            weight, facet_caps[chunk], source_caps[chunk], sink_caps[chunk], bounds[chunk],
                            bounds[chunk + 1], max_steps)
    return lost.sum()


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
                out[i] = (t, j, u, _face_towards(neighbors, u, t))
                i += 1
    return out


@numba.njit(parallel=True, cache=True)
def circumspheres(points: np.ndarray, simplices: np.ndarray):
    """Circumcentres and radii (Cramer's rule); flat tetrahedra get a centre and radius at infinity."""
    centers = np.full((len(simplices), 3), np.inf)
    radii = np.full(len(simplices), np.inf)
    for tet in numba.prange(len(simplices)):
        a = points[simplices[tet, 0]]
        e0, e1, e2 = points[simplices[tet, 1]] - a, points[simplices[tet, 2]] - a, points[simplices[tet, 3]] - a
        c12, c20, c01 = np.cross(e1, e2), np.cross(e2, e0), np.cross(e0, e1)
        det = np.dot(e0, c12)
        scale = np.dot(e0, e0) + np.dot(e1, e1) + np.dot(e2, e2)
        if abs(det) > 1e-12 * scale ** 1.5:
            offset = (0.5 * np.dot(e0, e0) * c12 + 0.5 * np.dot(e1, e1) * c20 + 0.5 * np.dot(e2, e2) * c01) / det
            centers[tet] = a + offset
            radii[tet] = np.sqrt(np.dot(offset, offset))
    return centers, radii


@numba.njit(cache=True, inline="always")
def _facet_cosine(points, simplices, centers, radii, tet, face):
    """cos of the angle at the facet between its normal towards `tet` and the direction to tet's
    circumcentre, scaled: the facet-to-centre distance over the radius, in [-1, 1]; 1 for a flat tet."""
    c0 = points[simplices[tet, (face + 1) % 4]]
    normal = np.cross(points[simplices[tet, (face + 2) % 4]] - c0, points[simplices[tet, (face + 3) % 4]] - c0)
    normal = normal / (np.sqrt(np.dot(normal, normal)) + 1e-300)
    if np.dot(normal, points[simplices[tet, face]] - c0) <= 0:
        normal = -normal
    cosine = np.dot(normal, centers[tet] - c0) / radii[tet]
    if not np.isfinite(cosine):
        return 1.0
    return min(max(cosine, -1.0), 1.0)


@numba.njit(parallel=True, cache=True)
def facet_quality(points, simplices, pairs):
    """Labatut's surface-quality weight 1 - min(cos phi, cos psi) of each facet, in [0, 2]:
    low where both tetrahedra's circumspheres lie on their own side (a facet on a sampled surface)."""
    centers, radii = circumspheres(points, simplices)
    quality = np.empty(len(pairs))
    for i in numba.prange(len(pairs)):
        quality[i] = 1.0 - min(_facet_cosine(points, simplices, centers, radii, pairs[i, 0], pairs[i, 1]),
                               _facet_cosine(points, simplices, centers, radii, pairs[i, 2], pairs[i, 3]))
    return quality


def morton_codes(xyz: np.ndarray, bits: int = 10) -> np.ndarray:
    """Z-order curve index of each point on a 2^bits grid over the points' bounding cube."""
    low = xyz.min(axis=0)
    grid = ((xyz - low) / (np.ptp(xyz, axis=0).max() + 1e-300) * (2 ** bits - 1)).astype(np.uint64)
    codes = np.zeros(len(xyz), np.uint64)
    for bit in range(bits):
        for axis in range(3):
            codes |= ((grid[:, axis] >> np.uint64(bit)) & np.uint64(1)) << np.uint64(3 * bit + axis)
    return codes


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
                       quality_weight: float = 0.01, behind_m: float | None = None,
                       unseen_matter_weight: float = 0.0, progress=lambda items, *a, **k: items):
    """Closed surface (vertices, triangles) of the points, from rays points[ray_point] -> ray_end
    (the cameras that see each point); and a report."""
    triangles, report = graph_cut_triangles(points, ray_point, ray_end, resolution_m, quality_weight, behind_m,
                                            unseen_matter_weight, progress)
    used = np.unique(triangles)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    return np.asarray(points, np.float64)[used], remap[triangles], report


def graph_cut_triangles(points: np.ndarray, ray_point: np.ndarray, ray_end: np.ndarray, resolution_m: float,
                        quality_weight: float = 0.01, behind_m: float | None = None,
                        unseen_matter_weight: float = 0.0, progress=lambda items, *a, **k: items):
    """delaunay_graph_cut's surface as triangles (T, 3) indexing `points` itself; and the report."""
    timings = {}
    start = time.perf_counter()
    points = np.ascontiguousarray(points, np.float64)
    with estimated(progress, "occlusion mesh: tetrahedra (qhull)", QHULL_S_PER_POINT * len(points)):
        tetrahedralization = Delaunay(points, qhull_options="Qbb Qc Qz Q12")
    simplices = tetrahedralization.simplices.astype(np.int64)
    neighbors = tetrahedralization.neighbors.astype(np.int64)
    vertex_tets = tetrahedralization.vertex_to_simplex.astype(np.int64)
    del tetrahedralization  # its float64 equations and int32 copies: ~60 B per tetrahedron
    timings["delaunay_s"] = time.perf_counter() - start

    start = time.perf_counter()
    behind = behind_m if behind_m is not None else resolution_m
    votes = ray_votes(points, simplices, neighbors, vertex_tets, ray_point, ray_end, 1e-3 * resolution_m, behind,
                      progress)
    timings["rays_s"] = time.perf_counter() - start

    start = time.perf_counter()
    with estimated(progress, "occlusion mesh: graph cut", GRAPH_CUT_S_PER_TETRAHEDRON * len(simplices)):
        inside, flow = min_cut_inside(points, simplices, neighbors, *votes[:3], quality_weight, unseen_matter_weight)
    timings["graph_cut_s"] = time.perf_counter() - start

    triangles = surface_triangles(points, simplices, neighbors, inside)
    report = {"tetrahedra": len(simplices), "rays": len(ray_point), "rays_lost": int(votes[3]),
              "inside_tetrahedra": int(inside.sum()), "cut_cost": float(flow),
              **{key: round(value, 2) for key, value in timings.items()}}
    return triangles, report


def ray_votes(points, simplices, neighbors, vertex_tets, ray_point, ray_end, offset_m: float, behind_m: float,
              progress=lambda items, *a, **k: items):
    """(facet_cap, source_cap, sink_cap, rays lost) of the rays points[ray_point] -> ray_end (_walk)."""
    n_chunks = max(1, min(numba.get_num_threads(), os.cpu_count() or 1, 4))
    # rays from nearby points cross the same tetrahedra: walked one after another they find them in
    # the cache (measured at 200k points: the walk 2.8x faster than in the callers' order; with the
    # planes, 108 s -> 23 s at 1M); the votes are sums of whole numbers: the order does not change them
    order = np.argsort(morton_codes(points)[ray_point], kind="stable")
    ray_point = np.asarray(ray_point, np.int64)[order]
    ray_end = np.ascontiguousarray(np.asarray(ray_end, np.float64)[order])
    facet_caps = np.zeros((n_chunks, len(simplices), 4), np.float32)  # a set of caps per thread
    source_caps, sink_caps = np.zeros((2, n_chunks, len(simplices)), np.float32)
    planes = face_planes(points, simplices)
    lost = 0
    batches = np.array_split(np.arange(len(ray_point)), max(1, min(RAY_BATCHES, len(ray_point) // 10_000)))
    for batch in progress(batches, "occlusion mesh: ray votes", unit="batch"):
        lost += _walk_all(points, simplices, planes, neighbors, vertex_tets, ray_point[batch], ray_end[batch],
                          offset_m, behind_m, 1.0, facet_caps, source_caps, sink_caps, 100_000)
    return facet_caps.sum(axis=0), source_caps.sum(axis=0), sink_caps.sum(axis=0), lost


def min_cut_inside(points, simplices, neighbors, facet_cap, source_cap, sink_cap, quality_weight: float,
                   unseen_matter_weight: float):
    """Which tetrahedra are matter (the minimum s-t cut of the votes and the facets' quality); the cut's cost."""
    pairs = _facet_pairs(neighbors)
    quality = quality_weight * facet_quality(points, simplices, pairs)
    graph = maxflow.Graph[float](len(simplices), len(pairs))
    nodes = graph.add_nodes(len(simplices))
    t, j, u, k = pairs.T
    # Graph source = matter, sink = free space: tetrahedra no vote reaches either way (behind scan
    # holes, where neither the scan nor the reconstruction has a point) are left on the source side
    # by the solver, so they occlude rather than let a camera see through the hole. The edge
    # t -> u (free space) is cut when u is free and t matter; the ray votes against it come from
    # u's side into t: facet_cap[t, j].
    graph.add_edges(t, u, facet_cap[t, j] + quality, facet_cap[u, k] + quality)
    matter_cap = sink_cap.astype(np.float64)
    if unseen_matter_weight > 0:
        never_crossed = (facet_cap.sum(axis=1) + source_cap) == 0
        matter_cap[never_crossed] += unseen_matter_weight
    graph.add_grid_tedges(nodes, matter_cap, source_cap.astype(np.float64))
    flow = graph.maxflow()
    return ~graph.get_grid_segments(nodes), flow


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
