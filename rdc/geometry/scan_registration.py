"""Fitting and judging the similarity that takes a reconstruction onto a scan: multi-scale ICP with
scale, the photos' own correspondences with the rendered scan (rdc.geometry.image_to_scan), the
choice between them and the verdict from the photos, the residuals to the cloud and the areas the
cameras see that the scan lacks."""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

from rdc.errors import UserError
from rdc.geometry import image_to_scan as its
from rdc.geometry.cloud_ops import point_to_plane_icp_with_scale, to_open3d
from rdc.geometry.sim3 import Sim3

reg = o3d.pipelines.registration
log = logging.getLogger("rdc.register_lidar")


def check_similarity(matrix: np.ndarray, source: str) -> None:
    if not np.allclose(matrix[3], [0, 0, 0, 1], atol=1e-6):
        raise UserError(f"{source}: the last row must be 0 0 0 1, got {' '.join(f'{v:g}' for v in matrix[3])}")
    linear = matrix[:3, :3]
    det = np.linalg.det(linear)
    if det <= 0:
        raise UserError(f"{source}: not a similarity (determinant {det:.4g}: a reflection or degenerate)")
    scale = np.cbrt(det)
    deviation = np.abs(linear.T @ linear / scale ** 2 - np.eye(3)).max()
    if deviation > 1e-3:
        raise UserError(f"{source}: not a similarity: its linear part is not a scaled rotation "
                        f"(max deviation from orthogonality {deviation:.3g}; shear or unequal scales?)")


def _icp(source, target, distance, init, with_scaling, iterations):
    estimation = reg.TransformationEstimationPointToPoint(with_scaling=with_scaling)
    criteria = reg.ICPConvergenceCriteria(max_iteration=iterations, relative_fitness=1e-7, relative_rmse=1e-7)
    return reg.registration_icp(source, target, distance, init, estimation, criteria)


def halving(start: float, stop: float) -> list[float]:
    """`start`, halved down to `stop` (the last one), as the ICP's stages run."""
    distances = [start]
    while distances[-1] > stop:
        distances.append(max(distances[-1] / 2, stop))
    return distances


def fine_registration(source_xyz: np.ndarray, target, init: np.ndarray, section: dict,
                      spacing: float, progress=None) -> tuple[np.ndarray, dict]:
    """Multi-scale ICP with scale, then point-to-plane with a robust kernel at the finest scale.

    `target`: the scan with its normals (an open3d cloud), or a cloud_ops.ScanTarget (its voxel
    subsample, see registration_target): then every stage runs on a subsample (the point-to-point
    ones down to twice its voxel; each stage on the coarsest of its levels whose voxel is at most a
    quarter of its distance) but the point-to-plane ones within twice final_distance_m, which run
    on the full-resolution points within their reach of the reconstruction: the last stages
    converge where the whole cloud's do. `progress` (rdc.progress's signature): a bar over the stages."""
    levels = getattr(target, "level", None)  # a ScanTarget's coarser subsamples for the coarse stages
    source = to_open3d(source_xyz)
    transform = np.asarray(init, float)
    finest = max(section["final_distance_m"], 3 * spacing)
    # on a subsample the point-to-point stages stop at twice its voxel (a closer one finds too few)
    point_stages = halving(section["initial_distance_m"], max(finest, 2 * getattr(target, "voxel_m", 0.0)))
    # Point-to-plane with scale at the finer scales: the cloud's normals, not its sampling, decide.
    plane_stages = halving(min(section["initial_distance_m"], 8 * finest), section["final_distance_m"])
    bar = (progress or (lambda items, *a, **k: items))(None, "ICP stages", len(point_stages) + len(plane_stages),
                                                       "stage")
    history = []
    for distance in point_stages:
        cloud = levels(distance).points_only if levels else target
        result = _icp(source, cloud, distance, transform, True, section["max_iterations"])
        history.append({"distance_m": distance, "fitness": result.fitness, "rmse_m": result.inlier_rmse,
                        "scale": Sim3.from_matrix(result.transformation).scale})
        _stage_done(bar, history[-1])
        if result.fitness < 0.05:
            _close(bar)
            raise UserError(f"ICP lost the overlap at correspondence distance {distance:.3g} m (fitness "
                            f"{result.fitness:.3f}): no overlap between the cloud and the reconstruction? "
                            "Check registration/report.png, or give register_lidar.manual_matrix")
        transform = np.asarray(result.transformation)
    whole = None if levels else (np.asarray(target.points), np.asarray(target.normals),
                                 cKDTree(np.asarray(target.points)))
    full_within = 2 * section["final_distance_m"] if levels else -np.inf
    for distance in plane_stages:
        if distance <= full_within:
            transform, fitness, rmse = _point_to_plane_full(source_xyz, target, transform, distance,
                                                            section["max_iterations"])
        else:
            level = levels(distance) if levels else None
            target_xyz, normals, tree = (level.xyz, level.normals, level.tree) if level else whole
            transform, fitness, rmse = point_to_plane_icp_with_scale(source_xyz, target_xyz, normals, transform,
                                                                     distance, section["max_iterations"], tree)
        history.append({"distance_m": distance, "fitness": fitness, "rmse_m": rmse,
                        "scale": Sim3.from_matrix(transform).scale, "point_to_plane": True}
                       | ({"full_resolution": True} if distance <= full_within else {}))
        _stage_done(bar, history[-1])
    _close(bar)
    return transform, {"icp": history}


def _stage_done(bar, stage: dict) -> None:
    log.debug(f"ICP at {stage['distance_m']:.3g} m{' (point to plane)' if stage.get('point_to_plane') else ''}: "
              f"fitness {stage['fitness']:.3f}, rmse {stage['rmse_m']:.3g} m, scale {stage['scale']:.5f}")
    if hasattr(bar, "update"):
        bar.update()


def _close(bar) -> None:
    if hasattr(bar, "close"):
        bar.close()


def _point_to_plane_full(source_xyz, target, transform, distance, iterations):
    """One point-to-plane stage on the full-resolution points within 2 x `distance` of where the
    reconstruction starts it: every point its correspondences can reach while no point moves more
    than `distance` (else the stage runs again from where it got, a few times at most)."""
    for _ in range(5):
        start = Sim3.from_matrix(transform).apply(source_xyz)
        xyz, normals = target.near(start, 2 * distance)
        moved, fitness, rmse = point_to_plane_icp_with_scale(source_xyz, xyz, normals, transform, distance,
                                                             iterations, cKDTree(xyz))
        shift = np.linalg.norm(Sim3.from_matrix(moved).apply(source_xyz) - start, axis=1).max()
        transform = moved
        if shift <= distance:
            break
    return transform, fitness, rmse


def robust_radius(xyz: np.ndarray) -> float:
    return float(np.quantile(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1), 0.9))


def quality_report(source_xyz: np.ndarray, target_xyz: np.ndarray, transform: np.ndarray, section: dict,
                   spacing: float) -> dict:
    aligned = Sim3.from_matrix(transform).apply(source_xyz)
    to_lidar, _ = cKDTree(target_xyz).query(aligned, workers=-1)
    threshold = section["coverage_distance_m"]
    rng = np.random.default_rng(0)
    sample = target_xyz[rng.choice(len(target_xyz), min(200_000, len(target_xyz)), replace=False)]
    to_model, _ = cKDTree(aligned).query(sample, workers=-1)
    sim = Sim3.from_matrix(transform)
    return {
        "scale": sim.scale,
        "residual_median_m": float(np.median(to_lidar)),
        "residual_p90_m": float(np.quantile(to_lidar, 0.9)),
        "overlap_model_in_lidar": float((to_lidar <= threshold).mean()),
        "overlap_lidar_near_model": float((to_model <= section["lidar_overlap_radius_m"]).mean()),
        "median_lidar_spacing_m": spacing,
        "distances": to_lidar,
        "aligned": aligned,
    }


def uncovered_areas(aligned: np.ndarray, distances: np.ndarray, threshold: float, cell_m: float) -> list:
    """Top-view cells where most reconstruction points are far from any cloud point."""
    cells = np.floor(aligned[:, :2] / cell_m).astype(int)
    keys, inverse, counts = np.unique(cells, axis=0, return_inverse=True, return_counts=True)
    far = np.bincount(inverse.ravel(), weights=(distances > threshold).astype(float), minlength=len(keys))
    bad = (counts >= 10) & (far / counts > 0.5)
    return [{"x": float((k[0] + 0.5) * cell_m), "y": float((k[1] + 0.5) * cell_m), "points": int(c),
             "far_share": float(f / c)} for k, c, f in zip(keys[bad], counts[bad], far[bad])]


def refine(source_xyz, target, init, section, spacing, photos, scan, options, report,
           progress=None) -> dict[str, np.ndarray]:
    """{method: transform}: the ICP with scale where the reconstruction has points enough (on a
    dense reconstruction the most precise: 5 mm on the synthetic scenes where the photos' alone give
    2 cm), and the photos' own correspondences with the rendered scan (what holds on a sparse one)."""
    results = {}
    if len(source_xyz) >= section["icp_min_points"]:
        try:
            results["icp"], details = fine_registration(source_xyz, target, np.asarray(init, float), section, spacing,
                                                        progress)
            report.update(details)
            getattr(target, "release", lambda: None)()  # the photos render the scan next, not the ICP's target
        except UserError as error:
            if scan is None:
                raise
            report["icp"] = f"failed: {error}"
    else:
        report["icp"] = f"skipped: {len(source_xyz)} reconstruction points (icp_min_points {section['icp_min_points']})"
    if scan is not None and len(photos) >= 2:
        start = results.get("icp", np.asarray(init, float))
        sim, history = its.refine_with_photos(photos, scan, Sim3.from_matrix(start), options)
        report["photo_refinement"] = history
        if history and history[-1].get("photos_posed", 0) >= 2:
            results["photos"] = sim.matrix()
    if not results:
        results["start"] = np.asarray(init, float)
    return results


def choose(results: dict[str, np.ndarray], photos, scan, fitted: bool, options: dict):
    """(method, transform, verdict, per-photo rows): the ICP's result when the photos confirm it,
    else the best confirmed one (most photos confirming, then the smallest median error)."""
    judged = {method: judge(photos, scan, transform, fitted, options) for method, transform in results.items()}
    order = sorted(judged, key=lambda m: (judged[m][0]["status"] == "strong", m == "icp",
                                          judged[m][0].get("photos_confirmed") or 0,
                                          -(judged[m][0].get("median_error_px") or np.inf)), reverse=True)
    best = order[0]
    return best, results[best], judged[best][0], judged[best][1], {m: judged[m][0] for m in judged}


def judge(photos, scan, transform, fitted: bool, options: dict) -> tuple[dict, list[dict]]:
    """The verdict on `transform` from the photos (cross-validated when it was fitted on them)."""
    if scan is None:
        return ({"status": "unverified", "reasons": ["the scan has neither colour nor intensity, so no photo can "
                                                     "check the registration"]}, [])
    window = 12.0 if fitted else np.inf
    evidence = its.gather_evidence(photos, scan, Sim3.from_matrix(transform), window, options)
    rows = its.photo_scores(photos, evidence, Sim3.from_matrix(transform), fitted)
    return its.verdict(rows, options), rows


def without_runaway_scale(results: dict, max_change: float) -> dict:
    """The refinements of a georegistered model whose scale stayed within `max_change` of 1."""
    kept = {method: transform for method, transform in results.items()
            if abs(np.log(Sim3.from_matrix(transform).scale)) <= np.log(1 + max_change)}
    if not kept:
        scale = Sim3.from_matrix(next(iter(results.values()))).scale
        raise UserError(f"ICP diverged: the scale ran away to {scale:.4f} from the georegistered 1.0 "
                        f"(more than {max_change:.0%}); give register_lidar.manual_matrix")
    return kept
