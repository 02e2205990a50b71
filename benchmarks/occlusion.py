"""Occlusion mesh cost: the Delaunay graph cut (and Poisson, for comparison) on N points sampled on
the synthetic scene's true surface, each seen by up to 3 of 40 cameras above the scene (line of
sight checked against the true mesh). Prints each stage's time and the peak memory, for 100k and 1M
points by default (goal: 1M under 10 minutes on 2 cores), before (camera rays only) and after
issue 14 (plus one scanner line of sight per point, from the nearest of 5 tripod stations that
sees it), with the ratios. Each run is its own process so that the peak memory is its own.

    python benchmarks/occlusion.py [--points 100000 1000000] [--poisson]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

import numpy as np
import open3d as o3d


STATIONS = np.array([(-9.0, -9.5, 1.8), (9.5, -9.0, 1.8), (9.0, 9.5, 1.8), (-9.5, 8.5, 1.8), (0.5, -2.5, 1.5)])


def _free(scene, points, targets):
    """Whether the segment from each point to its target crosses no true surface."""
    direction = targets - points
    distance = np.linalg.norm(direction, axis=1)
    origin = points + 0.01 * direction / distance[:, None]
    rays = np.hstack([origin, direction / distance[:, None]]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() >= distance - 0.02


def scanner_rays(points, seed: int = 0):
    """Each point's line of sight to the nearest station that sees it (the scanner's own rays)."""
    from rdc.synth.scene import build_scene

    mesh = build_scene(np.random.default_rng(seed)).to_open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    best = np.full(len(points), -1)
    best_distance = np.full(len(points), np.inf)
    for index, station in enumerate(STATIONS):
        distance = np.linalg.norm(points - station, axis=1)
        closer = (distance < best_distance) & _free(scene, points, np.broadcast_to(station, points.shape))
        best[closer], best_distance[closer] = index, distance[closer]
    seen = np.flatnonzero(best >= 0)
    return seen, STATIONS[best[seen]]


def seen_points(count: int, seed: int = 0):
    from rdc.synth.scene import build_scene

    rng = np.random.default_rng(seed)
    mesh = build_scene(np.random.default_rng(seed)).to_open3d()
    o3d.utility.random.seed(seed)
    points = np.asarray(mesh.sample_points_uniformly(count).points)
    points += rng.normal(0, 0.003, points.shape)
    angle = rng.uniform(0, 2 * np.pi, 40)
    cameras = np.c_[14 * np.cos(angle), 14 * np.sin(angle), rng.uniform(3, 15, 40)]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    ray_point, ray_camera = [], []
    for index, camera in enumerate(cameras):
        direction = camera - points
        distance = np.linalg.norm(direction, axis=1)
        origin = points + 0.01 * direction / distance[:, None]
        rays = np.hstack([origin, direction / distance[:, None]]).astype(np.float32)
        free = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() >= distance - 0.02
        chosen = np.flatnonzero(free & (rng.random(count) < 3 / 40 * 4))
        ray_point.append(chosen)
        ray_camera.append(np.full(len(chosen), index))
    return points, np.concatenate(ray_point), cameras[np.concatenate(ray_camera)]


def one_size(count: int, poisson: bool, scanner: bool = False) -> dict:
    from rdc.geometry.delaunay_mesh import delaunay_graph_cut

    points, ray_point, ray_end = seen_points(count)
    if scanner:
        scanned, stations = scanner_rays(points)
        ray_point, ray_end = np.concatenate([ray_point, scanned]), np.vstack([ray_end, stations])
    resolution = 2 * np.sqrt(1500 / count)  # ~1500 m2 of surface in the scene
    start = time.perf_counter()
    vertices, triangles, report = delaunay_graph_cut(points, ray_point, ray_end, resolution)
    result = {"points": count, "rays": len(ray_point), "delaunay_graph_cut_s": time.perf_counter() - start,
              "triangles": len(triangles), **{k: v for k, v in report.items() if k.endswith("_s")}}
    if poisson:
        pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
        pcd.estimate_normals()
        start = time.perf_counter()
        o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=10)
        result["poisson_depth10_s"] = time.perf_counter() - start
    result["peak_rss_gb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--poisson", action="store_true", help="also time open3d's Poisson (depth 10)")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--scanner", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print(json.dumps(one_size(args.one, args.poisson, args.scanner)))
        return
    for count in args.points:
        results = {}
        for label, extra in (("before (cameras)", []), ("after (+ scanner)", ["--scanner"])):
            command = [sys.executable, __file__, "--one", str(count), *extra] + (["--poisson"] if args.poisson else [])
            run = subprocess.run(command, check=True, capture_output=True, text=True)
            result = results[label] = json.loads(run.stdout.splitlines()[-1])
            stages = ", ".join(f"{k[:-2]} {v:.1f} s" for k, v in result.items() if k.endswith("_s"))
            print(f"{count:>9} points, {label}: {result['rays']} rays: {stages}; {result['triangles']} triangles; "
                  f"peak {result['peak_rss_gb']:.2f} GB")
        before, after = results.values()
        time_ratio = after["delaunay_graph_cut_s"] / before["delaunay_graph_cut_s"]
        print(f"{count:>9} points, after / before: time {time_ratio:.2f}x, "
              f"peak memory {after['peak_rss_gb'] / before['peak_rss_gb']:.2f}x")


if __name__ == "__main__":
    main()
