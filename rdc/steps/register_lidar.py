"""register_lidar: the similarity taking the reconstruction into the point cloud's (metric) frame.

The reconstruction's sparse points are aligned onto the cleaned cloud: from identity when the model
is georegistered, else from a global search: the model's up from its level cameras, the cloud's from
its dominant plane, then yaw steps x scale factors with the horizontal shift from an FFT correlation
of top-view occupancy in height bands; the best hypotheses are refined by the ICP with scale and
the fittest kept. (FPFH + RANSAC, tried first, failed on sparse SfM points against a dense scan.) Then multi-scale ICP with scale (point-to-point with scaling,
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
from scipy.spatial.transform import Rotation

from rdc.errors import UserError
from rdc.geometry.cloud_ops import median_spacing, point_to_plane_icp_with_scale, to_open3d
from rdc.geometry.poses import rigid_matrix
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


HEIGHT_BANDS = 6


def up_from_cameras(reconstruction: pycolmap.Reconstruction, points_xyz: np.ndarray) -> np.ndarray:
    """The model's up direction: photos and video frames are taken level, so every camera's x axis
    is horizontal; up is the direction orthogonal to all of them, on the cameras' side of the points."""
    images = [reconstruction.image(i) for i in reconstruction.reg_image_ids()]
    x_axes = np.array([image.cam_from_world().rotation.matrix()[0] for image in images])
    centers = np.array([image.projection_center() for image in images])
    up = np.linalg.svd(x_axes)[2][-1]
    return up if np.median((centers - np.median(points_xyz, axis=0)) @ up) > 0 else -up


def _rotation_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The smallest rotation taking unit vector a onto unit vector b."""
    axis, cosine = np.cross(a, b), float(a @ b)
    if np.linalg.norm(axis) < 1e-12:
        return np.eye(3) if cosine > 0 else Rotation.from_rotvec(np.pi * _horizontal_basis(a)[0]).as_matrix()
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + cross + cross @ cross / (1 + cosine)


def _horizontal_basis(up: np.ndarray) -> np.ndarray:
    first = np.cross(up, [1.0, 0, 0] if abs(up[0]) < 0.9 else [0, 1.0, 0])
    first /= np.linalg.norm(first)
    return np.stack([first, np.cross(up, first), up])


def _occupancy(plane_xy, height, cell, origin, shape, bottom, band) -> np.ndarray:
    """Top-view occupancy in height bands above the lowest points: (bands, rows, cols)."""
    ij = np.floor((plane_xy - origin) / cell).astype(int)
    level = np.floor((height - bottom) / band).astype(int)
    ok = (ij >= 0).all(1) & (ij[:, 0] < shape[0]) & (ij[:, 1] < shape[1]) & (level >= 0) & (level < HEIGHT_BANDS)
    grid = np.zeros((HEIGHT_BANDS,) + shape)
    grid[level[ok], ij[ok, 0], ij[ok, 1]] = 1.0
    return grid


def global_candidates(source_xyz, source_up, target_xyz, section) -> list[tuple[float, np.ndarray]]:
    """(score, target_from_source) hypotheses, best first. The cloud's up is its dominant plane's
    normal (either sign); the model is turned up onto it, then for each yaw step and scale factor
    (around the ratio of the top-view extents) the horizontal shift comes from the FFT
    cross-correlation of top-view occupancy maps in height bands; the score is their normalized
    correlation."""
    target = to_open3d(target_xyz).voxel_down_sample(robust_radius(target_xyz[:, :2]) / 200)
    o3d.utility.random.seed(0)
    plane, _ = target.segment_plane(robust_radius(target_xyz[:, :2]) / 100, 3, 1000)
    target_xyz = np.asarray(target.points)
    candidates = []
    for sign in (1.0, -1.0):
        up = sign * np.asarray(plane[:3]) / np.linalg.norm(plane[:3])
        basis = _horizontal_basis(up)  # rows: two horizontal axes, up
        level_source = source_xyz @ _rotation_between(source_up, up).T
        local_target = target_xyz @ basis.T
        cell = robust_radius(local_target[:, :2]) / section["global_cells"]
        origin = local_target[:, :2].min(axis=0) - 20 * cell
        shape = tuple(int(n) for n in np.ceil((local_target[:, :2].max(axis=0) - origin) / cell) + 20)
        bottom = np.quantile(local_target[:, 2], 0.02)
        band = (np.quantile(local_target[:, 2], 0.98) - bottom) / HEIGHT_BANDS
        grid = _occupancy(local_target[:, :2], local_target[:, 2], cell, origin, shape, bottom, band)
        padded = (2 * shape[0], 2 * shape[1])
        target_fft = np.fft.rfft2(grid, s=padded)
        base_scale = robust_radius(local_target[:, :2]) / robust_radius((level_source @ basis.T)[:, :2])
        center = origin + np.array(shape) * cell / 2
        for factor in section["global_scale_factors"]:
            for yaw in np.radians(np.arange(0, 360, section["global_yaw_step_deg"])):
                linear = base_scale * factor * Rotation.from_rotvec(up * yaw).as_matrix() @ _rotation_between(source_up, up)
                local = (source_xyz @ linear.T) @ basis.T
                offset_xy = center - np.median(local[:, :2], axis=0)
                source_bottom = np.quantile(local[:, 2], 0.02)
                model = _occupancy(local[:, :2] + offset_xy, local[:, 2], cell, origin, shape, source_bottom, band)
                if not model.any():
                    continue
                correlation = np.fft.irfft2((target_fft * np.conj(np.fft.rfft2(model, s=padded))).sum(axis=0), s=padded)
                peak = np.unravel_index(np.argmax(correlation), correlation.shape)
                shift = np.array([p if p < n else p - 2 * n for p, n in zip(peak, shape)]) * cell
                score = correlation[peak] / np.sqrt(model.sum() * grid.sum())
                translation = basis.T @ np.array([*(offset_xy + shift), bottom - source_bottom])
                candidates.append((float(score), rigid_matrix(linear, translation)))
    return sorted(candidates, key=lambda c: -c[0])


def global_registration(source_xyz: np.ndarray, source_up: np.ndarray, target: o3d.geometry.PointCloud,
                        section: dict, spacing: float) -> np.ndarray:
    """No GPS: the best of the top global hypotheses once each is refined by the ICP with scale."""
    candidates = global_candidates(source_xyz, source_up, np.asarray(target.points), section)
    if not candidates:
        raise UserError("the global registration found no candidate: the reconstruction has too few points")
    best, best_fitness = None, -1.0
    for score, init in candidates[:section["global_candidates"]]:
        try:
            transform, details = fine_registration(source_xyz, target, init, section, spacing)
        except UserError:
            continue  # this hypothesis lost the overlap
        initial_scale, scale = Sim3.from_matrix(init).scale, Sim3.from_matrix(transform).scale
        fitness = details["icp"][-1]["fitness"]
        log.info(f"global hypothesis (correlation {score:.3f}): ICP fitness {fitness:.3f}, scale {scale:.4g}")
        if abs(np.log(scale / initial_scale)) > np.log(2):
            continue  # the ICP collapsed or blew the model up
        if fitness > best_fitness:
            best, best_fitness = transform, fitness
    if best is None:
        raise UserError("the global registration failed: no hypothesis survived the ICP; give "
                        "register_lidar.manual_matrix (see registration/aligned.mlp)")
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
        if georegistered:
            init = np.eye(4)
        else:
            log.info("no georegistration: searching the registration globally")
            init = global_registration(source_xyz, up_from_cameras(reconstruction, source_xyz), target, section, spacing)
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
