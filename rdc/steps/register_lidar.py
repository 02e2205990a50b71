"""register_lidar: the similarity taking the reconstruction into the point cloud's (metric) frame.

The reconstruction's sparse points are aligned onto the cleaned cloud: from identity when the model
is georegistered, else from a global search (candidate scales from robust extents, FPFH + RANSAC,
each refined by ICP, the best kept). Then multi-scale ICP with scale (point-to-point with scaling,
correspondence distance halving per scale), and a robust point-to-plane refinement at the finest.
A manual matrix (`manual_matrix`: 4x4 text as CloudCompare writes it, or a MeshLab .mlp) replaces
all of it; it maps the reconstruction (registration/reconstruction.ply) onto the cloud.

Writes `registration/`: lidar_from_model.txt (4x4), reconstruction.ply (model points, model frame),
reconstruction_in_lidar.ply, aligned.mlp (MeshLab: cloud + aligned reconstruction),
report.json and report.png.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
from scipy.spatial import cKDTree

from rdc.errors import UserError
from rdc.geometry.cloud_ops import median_spacing, point_to_plane_icp_with_scale, to_open3d
from rdc.geometry.sim3 import Sim3
from rdc.io.meshlab import read_mlp, write_mlp
from rdc.io.pointcloud import read_point_cloud, write_ply
from rdc.plotting import pyplot
from rdc.step import Context, Step

log = logging.getLogger("rdc.register_lidar")
reg = o3d.pipelines.registration


def model_points(reconstruction: pycolmap.Reconstruction, min_track: int = 3, max_error_px: float = 2.0):
    xyz, rgb = [], []
    for point in reconstruction.points3D.values():
        if point.track.length() >= min_track and point.error <= max_error_px:
            xyz.append(point.xyz)
            rgb.append(point.color)
    return np.array(xyz).reshape(-1, 3), np.array(rgb, np.float32).reshape(-1, 3) / 255.0


def read_manual_matrix(path: Path) -> np.ndarray:
    """4x4 from a text file (16 numbers, CloudCompare's layout) or the first layer of a MeshLab .mlp."""
    if not path.is_file():
        raise UserError(f"register_lidar.manual_matrix: {path} not found")
    if path.suffix.lower() == ".mlp":
        layers = read_mlp(path)
        if not layers:
            raise UserError(f"{path}: no layer in this MeshLab project")
        matrix = layers[-1][2]
    else:
        try:
            values = np.array(path.read_text().split(), float)
        except ValueError:
            raise UserError(f"{path}: expected 16 numbers (a 4x4 matrix)") from None
        if values.size != 16:
            raise UserError(f"{path}: expected 16 numbers (a 4x4 matrix), got {values.size}")
        matrix = values.reshape(4, 4)
    check_similarity(matrix, str(path))
    return matrix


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


def fine_registration(source_xyz: np.ndarray, target: o3d.geometry.PointCloud, init: np.ndarray,
                      section: dict, spacing: float) -> tuple[np.ndarray, dict]:
    """Multi-scale ICP with scale, then point-to-plane with a robust kernel at the finest scale."""
    source = to_open3d(source_xyz)
    transform = np.asarray(init, float)
    distance = section["initial_distance_m"]
    finest = max(section["final_distance_m"], 3 * spacing)
    history = []
    while True:
        result = _icp(source, target, distance, transform, True, section["max_iterations"])
        scale = Sim3.from_matrix(result.transformation).scale
        history.append({"distance_m": distance, "fitness": result.fitness, "rmse_m": result.inlier_rmse,
                        "scale": scale})
        if result.fitness < 0.05:
            raise UserError(f"ICP lost the overlap at correspondence distance {distance:.3g} m (fitness "
                            f"{result.fitness:.3f}): no overlap between the cloud and the reconstruction? "
                            "Check registration/report.png, or give register_lidar.manual_matrix")
        transform = np.asarray(result.transformation)
        if distance <= finest:
            break
        distance = max(distance / 2, finest)
    # Point-to-plane with scale at the finer scales: the cloud's normals, not its sampling, decide.
    target_xyz, normals = np.asarray(target.points), np.asarray(target.normals)
    tree = cKDTree(target_xyz)
    distance, finest = min(section["initial_distance_m"], 8 * finest), section["final_distance_m"]
    while True:
        transform, fitness, rmse = point_to_plane_icp_with_scale(source_xyz, target_xyz, normals, transform,
                                                                 distance, section["max_iterations"], tree)
        history.append({"distance_m": distance, "fitness": fitness, "rmse_m": rmse,
                        "scale": Sim3.from_matrix(transform).scale, "point_to_plane": True})
        if distance <= finest:
            break
        distance = max(distance / 2, finest)
    return transform, {"icp": history}


def robust_radius(xyz: np.ndarray) -> float:
    return float(np.quantile(np.linalg.norm(xyz - np.median(xyz, axis=0), axis=1), 0.9))


def _fpfh(cloud: o3d.geometry.PointCloud, voxel: float):
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
    return reg.compute_fpfh_feature(cloud, o3d.geometry.KDTreeSearchParamHybrid(radius=5 * voxel, max_nn=100))


def global_registration(source_xyz: np.ndarray, target_xyz: np.ndarray, section: dict) -> np.ndarray:
    """No GPS: search scale, rotation and translation (FPFH + RANSAC per candidate scale + ICP)."""
    base_scale = robust_radius(target_xyz) / max(robust_radius(source_xyz), 1e-12)
    voxel = robust_radius(target_xyz) / section["global_voxels"]
    target = to_open3d(target_xyz).voxel_down_sample(voxel)
    target_features = _fpfh(target, voxel)
    best, best_score = None, -np.inf
    source_center = np.median(source_xyz, axis=0)
    for factor in section["global_scale_factors"]:
        scale = base_scale * factor
        pre = Sim3(scale, np.eye(3), -scale * source_center + np.median(target_xyz, axis=0))
        source = to_open3d(pre.apply(source_xyz)).voxel_down_sample(voxel)
        if len(source.points) < 10:
            continue
        features = _fpfh(source, voxel)
        ransac = reg.registration_ransac_based_on_feature_matching(
            source, target, features, target_features, True, 1.5 * voxel,
            reg.TransformationEstimationPointToPoint(True), 3,
            [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(1.5 * voxel)],
            reg.RANSACConvergenceCriteria(section["global_ransac_iterations"], 0.999))
        if not np.isfinite(ransac.transformation).all() or np.linalg.det(ransac.transformation[:3, :3]) <= 1e-9:
            continue  # RANSAC can return a degenerate (zero-scale) estimate
        refined = _icp(source, target, 1.5 * voxel, ransac.transformation, True, 50)
        if np.linalg.det(np.asarray(refined.transformation)[:3, :3]) <= 1e-9:
            continue
        score = refined.fitness - refined.inlier_rmse / voxel
        log.info(f"global search: scale x{factor:g}: fitness {refined.fitness:.3f}, rmse {refined.inlier_rmse:.3g}")
        if score > best_score:
            best_score, best = score, np.asarray(refined.transformation) @ pre.matrix()
    if best is None:
        raise UserError("the global registration found no candidate: the reconstruction has too few points")
    return best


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


def plot_report(path: Path, report: dict, threshold: float) -> None:
    plt = pyplot()

    distances, aligned = report["distances"], report["aligned"]
    fig, (hist, top) = plt.subplots(1, 2, figsize=(13, 6))
    clipped = np.clip(distances, 0, 5 * threshold)
    hist.hist(clipped, bins=60, color="tab:blue")
    hist.axvline(threshold, color="tab:red", ls="--", label=f"coverage threshold {threshold:g} m")
    hist.set(xlabel="distance to the nearest cloud point (m, clipped)", ylabel="reconstruction points",
             title=f"scale {report['scale']:.5f}, median {report['residual_median_m'] * 1000:.1f} mm")
    hist.legend()
    sc = top.scatter(aligned[:, 0], aligned[:, 1], c=clipped, s=2, cmap="viridis", vmin=0, vmax=2 * threshold)
    top.set_aspect("equal", adjustable="datalim")
    top.set(xlabel="x (m)", ylabel="y (m)", title="reconstruction points by distance to the cloud (yellow: unscanned)")
    fig.colorbar(sc, ax=top, label="distance (m)")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def run_without_lidar(ctx: Context, source_xyz, source_rgb, georegistered: bool) -> None:
    """No scan: the reconstruction's reliable points become the ground-truth cloud, as they are."""
    out = ctx.output("registration", directory=True)
    np.savetxt(out / "lidar_from_model.txt", np.eye(4), fmt="%.12g")
    write_ply(out / "cloud.ply", source_xyz, source_rgb)
    summary = {"lidar": "none", "points": len(source_xyz), "median_spacing_m": median_spacing(source_xyz),
               "georegistered": georegistered, "method": "none"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    ctx.report.update(summary)
    log.info(f"no lidar: {len(source_xyz)} reconstruction points are the ground-truth cloud")


def run(ctx: Context) -> None:
    section = ctx.section
    reconstruction = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    georegistered = json.loads((ctx.read("georegistered") / "report.json").read_text())["georegistered"]
    source_xyz, source_rgb = model_points(reconstruction)
    if ctx.config["lidar"] == "none":
        return run_without_lidar(ctx, source_xyz, source_rgb, georegistered)
    if len(source_xyz) < 20:
        raise UserError(f"the reconstruction has {len(source_xyz)} reliable points: too few to register")
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    spacing = json.loads((ctx.read("lidar") / "summary.json").read_text())["median_spacing_m"]
    target = to_open3d(cloud.xyz)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(10 * spacing, 0.05), max_nn=30))
    report = {"georegistered": georegistered}
    if section["manual_matrix"]:
        transform = read_manual_matrix(Path(section["manual_matrix"]))
        report["method"] = "manual"
        log.info(f"manual registration from {section['manual_matrix']}")
    else:
        init = np.eye(4) if georegistered else global_registration(source_xyz, cloud.xyz, section)
        report["method"] = "icp_from_gps" if georegistered else "global"
        transform, details = fine_registration(source_xyz, target, init, section, spacing)
        report.update(details)
        scale = Sim3.from_matrix(transform).scale
        if georegistered and abs(np.log(scale)) > np.log(1 + section["max_scale_change"]):
            raise UserError(f"ICP diverged: the scale ran away to {scale:.4f} from the georegistered 1.0 "
                            f"(more than {section['max_scale_change']:.0%}); give register_lidar.manual_matrix")
    quality = quality_report(source_xyz, cloud.xyz, transform, section, spacing)
    holes = uncovered_areas(quality["aligned"], quality["distances"], section["coverage_distance_m"],
                            section["coverage_cell_m"])
    for hole in holes[:10]:
        log.warning(f"seen by the cameras but not scanned: around x={hole['x']:.1f} y={hole['y']:.1f} "
                    f"({hole['far_share']:.0%} of {hole['points']} reconstruction points far from the cloud)")
    if quality["overlap_model_in_lidar"] < 0.5:
        log.warning(f"only {quality['overlap_model_in_lidar']:.0%} of the reconstruction lies on the cloud: "
                    "check registration/report.png before trusting the ground truth")
    out = ctx.output("registration", directory=True)
    np.savetxt(out / "lidar_from_model.txt", transform, fmt="%.12g")
    write_ply(out / "reconstruction.ply", source_xyz, source_rgb)
    write_ply(out / "reconstruction_in_lidar.ply", quality["aligned"], source_rgb)
    cloud_path = Path(ctx.workspace.path("lidar")) / "cloud.ply"
    write_mlp(out / "aligned.mlp", [("cloud", str(cloud_path), np.eye(4)),
                                    ("reconstruction", "reconstruction.ply", transform)])
    plot_report(out / "report.png", quality, section["coverage_distance_m"])
    summary = {k: v for k, v in quality.items() if k not in ("distances", "aligned")}
    report.update(summary, uncovered_areas=holes)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    ctx.report.update({k: report[k] for k in ("method", "scale", "residual_median_m", "overlap_model_in_lidar")})
    log.info(f"registration ({report['method']}): scale {report['scale']:.5f}, median residual "
             f"{report['residual_median_m'] * 1000:.1f} mm, {report['overlap_model_in_lidar']:.0%} of the "
             "reconstruction on the cloud")


STEP = Step(
    name="register_lidar",
    doc="register the reconstruction to the point cloud (ICP with scale; global search without GPS)",
    run=run,
    config_keys=("register_lidar", "lidar"),
    config_files=("register_lidar.manual_matrix",),
    reads=("georegistered", "lidar"),
    writes=("registration",),
)
