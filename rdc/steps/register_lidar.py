"""register_lidar: the similarity taking the reconstruction into the point cloud's (metric) frame,
and a verdict on it from evidence it did not optimize.

Start: identity when the model is georegistered, `manual_matrix` (4x4 text as CloudCompare writes
it, or a MeshLab .mlp) when given, else a global search: up hypotheses for the model (its cameras'
x axes, its cameras' mean up) and for the cloud (dominant plane, principal directions of its
normals), each pair swept in yaw x scale with the shift from an FFT correlation of occupancy in
height bands, every hypothesis judged by a few photos against the scan rendered where it puts
them. (FPFH + RANSAC, tried first, failed on sparse SfM points against a dense scan.) Refinement:
multi-scale ICP with scale and a robust point-to-plane ICP with scale where the reconstruction has
points enough, and the photos' own correspondences with the rendered scan (rdc.geometry.
image_to_scan); the ICP's result when the photos confirm it, else theirs. Verdict: each checked
photo against the similarity fitted on the others; a weak one stops the run (accept_weak).

Writes `registration/`: lidar_from_model.txt (4x4), reconstruction.ply (model points, model frame),
reconstruction_in_lidar.ply, aligned.mlp (MeshLab: cloud + aligned reconstruction), report.json,
report.png and overlays/ (photo | render | blend); a weak registration's reports go to
`registration.rejected/` instead.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rdc.errors import UserError
from rdc.geometry import image_to_scan as its
from rdc.geometry.camera import CameraModel
from rdc.geometry.cloud_ops import median_spacing, point_to_plane_icp_with_scale, to_open3d
from rdc.geometry.poses import rigid_matrix, rotation_angle_deg
from rdc.geometry.scan_view import render_scan
from rdc.geometry.sim3 import Sim3
from rdc.io.meshlab import read_mlp, write_mlp
from rdc.io.pointcloud import read_point_cloud, write_ply
from rdc.plotting import pyplot
from rdc.step import Context, Step
from rdc.workspace import remove_path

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


def camera_ups(reconstruction: pycolmap.Reconstruction, points_xyz: np.ndarray) -> list[np.ndarray]:
    """Up hypotheses of the model: orthogonal to every camera's x axis (level cameras: drones,
    tripods), and the cameras' mean up (-y: handheld cameras, rolled and pitched but held upright
    on average); one of them when they agree within 10 deg."""
    images = [reconstruction.image(i) for i in reconstruction.reg_image_ids()]
    rotations = np.array([image.cam_from_world().rotation.matrix() for image in images])
    centers = np.array([image.projection_center() for image in images])
    level = np.linalg.svd(rotations[:, 0, :])[2][-1]
    level = level if np.median((centers - np.median(points_xyz, axis=0)) @ level) > 0 else -level
    mean_up = -rotations[:, 1, :].mean(axis=0)
    mean_up /= max(np.linalg.norm(mean_up), 1e-12)
    return [level] if level @ mean_up > np.cos(np.radians(10)) else [level, mean_up]


def cloud_ups(target: o3d.geometry.PointCloud, radius: float) -> list[np.ndarray]:
    """Up hypotheses of the cloud: its dominant plane's normal and the principal directions of its
    normals (a room's walls, floor and ceiling; a site's ground), both signs, without repeats."""
    o3d.utility.random.seed(0)
    plane, _ = target.segment_plane(radius / 100, 3, 1000)
    normals = np.asarray(target.normals)
    axes = [np.asarray(plane[:3]) / np.linalg.norm(plane[:3])]
    if len(normals):
        axes += list(np.linalg.eigh(normals.T @ normals)[1].T[::-1])
    ups = []
    for axis in axes:
        for up in (axis, -axis):
            if all(up @ other < np.cos(np.radians(10)) for other in ups):
                ups.append(up)
    return ups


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


def candidates_for_up(source_xyz, source_up, target_xyz, up, section) -> list[tuple[float, np.ndarray]]:
    """(score, target_from_source) for one pair of up directions: the model turned up onto the
    cloud's, then for each yaw step and scale factor (around the ratio of the top-view extents) the
    horizontal shift from the FFT cross-correlation of top-view occupancy maps in height bands; the
    score is their normalized correlation."""
    basis = _horizontal_basis(up)  # rows: two horizontal axes, up
    level_source = source_xyz @ _rotation_between(source_up, up).T
    local_target = target_xyz @ basis.T
    cell = robust_radius(local_target[:, :2]) / section["global_cells"]
    origin = local_target[:, :2].min(axis=0) - 20 * cell
    shape = tuple(int(n) for n in np.ceil((local_target[:, :2].max(axis=0) - origin) / cell) + 20)
    bottom = np.quantile(local_target[:, 2], 0.02)
    band = max(np.quantile(local_target[:, 2], 0.98) - bottom, 1e-9) / HEIGHT_BANDS
    grid = _occupancy(local_target[:, :2], local_target[:, 2], cell, origin, shape, bottom, band)
    padded = (2 * shape[0], 2 * shape[1])
    target_fft = np.fft.rfft2(grid, s=padded)
    base_scale = robust_radius(local_target[:, :2]) / max(robust_radius((level_source @ basis.T)[:, :2]), 1e-12)
    center = origin + np.array(shape) * cell / 2
    candidates = []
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


def global_candidates(source_xyz, source_ups, target: o3d.geometry.PointCloud, section) -> list[dict]:
    """Hypotheses for every pair of model and cloud up directions, the best of each pair first,
    then the next best of each, and so on: no single assumption about which way is up decides."""
    target_xyz = np.asarray(target.points)
    radius = robust_radius(target_xyz[:, :2])
    sparse = target.voxel_down_sample(radius / 200)
    sparse_xyz = np.asarray(sparse.points)
    per_pair = []
    for i, source_up in enumerate(source_ups):
        for j, up in enumerate(cloud_ups(sparse, radius)):
            found = candidates_for_up(source_xyz, source_up, sparse_xyz, up, section)
            per_pair.append([{"score": score, "matrix": matrix, "model_up": i, "cloud_up": j}
                             for score, matrix in found[:section["global_candidates"]]])
    ranked = []
    for rank in range(section["global_candidates"]):
        ranked += sorted((pair[rank] for pair in per_pair if len(pair) > rank), key=lambda c: -c["score"])
    return ranked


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


def _view_basis(aligned: np.ndarray) -> tuple[np.ndarray, str]:
    """Two axes to look at the aligned points along: the cloud's own x, y when its z spreads least
    (a site seen from above), else the two largest principal axes (a room or facade, seen from the front)."""
    centred = aligned - aligned.mean(axis=0)
    spread = centred.std(axis=0)
    if spread[2] <= spread.min() + 1e-12:
        return np.eye(3)[:2], "top view (x, y)"
    axes = np.linalg.svd(centred, full_matrices=False)[2][:2]
    return axes, "view along the points' thinnest principal axis"


def plot_report(path: Path, quality: dict, report: dict, section: dict) -> None:
    plt = pyplot()
    threshold = section["coverage_distance_m"]
    distances, aligned = quality["distances"], quality["aligned"]
    verdict = report["verdict"]
    fig, (hist, top, photos) = plt.subplots(1, 3, figsize=(19, 6))
    clipped = np.clip(distances, 0, 5 * threshold)
    hist.hist(clipped, bins=60, color="tab:blue")
    hist.axvline(threshold, color="tab:red", ls="--", label=f"coverage threshold {threshold:g} m")
    hist.set(xlabel="distance to the nearest cloud point (m, clipped)", ylabel="reconstruction points",
             title=f"scale {quality['scale']:.5f}, median {quality['residual_median_m'] * 1000:.1f} mm")
    hist.legend()
    axes, view_name = _view_basis(aligned)
    shown = (aligned - aligned.mean(axis=0)) @ axes.T
    sc = top.scatter(shown[:, 0], shown[:, 1], c=clipped, s=2, cmap="viridis", vmin=0, vmax=2 * threshold)
    top.set_aspect("equal", adjustable="datalim")
    top.set(xlabel="m", ylabel="m", title=f"reconstruction by distance to the cloud, {view_name}")
    fig.colorbar(sc, ax=top, label="distance to the cloud (m; yellow: unscanned)")
    rows = [r for r in report.get("photos", []) if r.get("error_px") is not None]
    if rows:
        errors = np.array([r["error_px"] for r in rows])
        order = np.argsort(errors)
        colours = np.where(errors[order] <= section["verify_max_error_px"], "tab:green", "tab:red")
        photos.bar(np.arange(len(rows)), errors[order], color=colours)
        photos.axhline(section["verify_max_error_px"], color="k", ls="--",
                       label=f"threshold {section['verify_max_error_px']:g} px")
        photos.set_ylim(0, 1.1 * max(errors.max(), 2 * section["verify_max_error_px"]))
        photos.xaxis.get_major_locator().set_params(integer=True)
        photos.legend()
    else:
        photos.text(0.5, 0.5, "no photo could be matched\nwith the rendered scan", ha="center", va="center",
                    transform=photos.transAxes)
    photos.set(xlabel="photos that matched the scan, sorted (green: confirm)",
               ylabel="median error against the scan (px)",
               title=f"verdict: {verdict['status'].upper()}"
               + (f" ({verdict.get('photos_confirmed')} of {verdict.get('photos_checked')} photos confirm)"
                  if verdict.get("photos_checked") is not None else ""))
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


def scan_appearance(cloud) -> np.ndarray | None:
    """(N, 3) colours in [0, 1] to render the scan with: its RGB, else its intensity as grey."""
    if cloud.rgb is not None and np.ptp(cloud.rgb) > 0:
        return cloud.rgb
    if cloud.intensity is not None and np.ptp(cloud.intensity) > 0:
        low, high = np.quantile(cloud.intensity, [0.01, 0.99])
        grey = np.clip((cloud.intensity - low) / max(high - low, 1e-9), 0, 1).astype(np.float32)
        return np.repeat(grey[:, None], 3, axis=1)
    return None


def load_photos(root: Path, reconstruction: pycolmap.Reconstruction, count: int,
                progress=lambda items, *args, **kwargs: items) -> dict[str, its.Photo]:
    """Up to `count` registered images (paths relative to the workspace `root`), evenly spread over
    their sorted names (photo groups and video frames alike), with their SIFT features."""
    ids = sorted(reconstruction.reg_image_ids(), key=lambda i: reconstruction.image(i).name)
    picks = [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, min(count, len(ids))).astype(int))]
    photos = {}
    for image_id in progress(picks, "photo features", unit="photo"):
        image = reconstruction.image(image_id)
        path = Path(root) / image.name
        try:
            photos[image.name] = its.load_photo(path, image.name, CameraModel.from_pycolmap(image.camera),
                                                np.asarray(image.cam_from_world().matrix()))
        except OSError as exc:
            log.warning(f"{exc}: left out of the registration check")
    return photos


def image_options(section: dict) -> dict:
    return {"pnp_max_error_px": section["pnp_max_error_px"], "min_inliers": section["verify_min_inliers"],
            "max_error_px": section["verify_max_error_px"], "min_photos": section["verify_min_photos"],
            "min_share": section["verify_min_share"]}


def hypothesis_score(photos: dict, scan: tuple, matrix: np.ndarray, options: dict) -> dict:
    """How well the scan, rendered where a hypothesis puts the photos, explains them: the photos that
    could be posed against their render, and their correspondences."""
    sim = Sim3.from_matrix(matrix)
    evidence = its.gather_evidence(photos, scan, sim, np.inf, options)
    posed = [e for e in evidence if e.inliers]
    return {"photos_posed": len(posed), "correspondences": int(sum(e.inliers for e in posed))}


def _same_registration(a: np.ndarray, b: np.ndarray, source_xyz: np.ndarray) -> bool:
    """Two hypotheses that place the reconstruction within 2 % of its size and 2 deg of each other."""
    sa, sb = Sim3.from_matrix(a), Sim3.from_matrix(b)
    moved = np.linalg.norm(sa.apply(source_xyz) - sb.apply(source_xyz), axis=1)
    size = robust_radius(sa.apply(source_xyz))
    return np.median(moved) < 0.02 * size and rotation_angle_deg(sa.rotation, sb.rotation) < 2.0


def _icp_hypothesis(matrix, source_xyz, target, section, spacing):
    """(matrix, ICP fitness) of a hypothesis refined by the ICP, or (None, None) where the ICP lost
    the overlap, collapsed the model or blew it up."""
    if len(source_xyz) < section["icp_min_points"]:
        return None, None
    try:
        refined, details = fine_registration(source_xyz, target, matrix, section, spacing)
    except UserError:
        return None, None
    ratio = Sim3.from_matrix(refined).scale / Sim3.from_matrix(matrix).scale
    if ratio <= 0 or abs(np.log(ratio)) > np.log(2):
        return None, None
    return refined, details["icp"][-1]["fitness"]


def global_registration(source_xyz, source_ups, target, section, spacing, photos, scan, options):
    """No GPS: hypotheses for every pair of up directions, judged by a few photos against the scan
    rendered where each hypothesis puts them; the best `global_refined` go through the ICP (where the
    reconstruction has points enough) and are judged again. A scan without colour or intensity
    leaves the ICP's fitness as the only judge. Returns (matrix, report)."""
    candidates = global_candidates(source_xyz, source_ups, target, section)[:section["global_hypotheses"]]
    if not candidates:
        raise UserError("the global registration found no candidate: the reconstruction has too few points")
    if scan is None:
        judged = []
        for candidate in candidates:
            refined, fitness = _icp_hypothesis(candidate["matrix"], source_xyz, target, section, spacing)
            judged.append({"matrix": refined if refined is not None else candidate["matrix"],
                           "correlation": candidate["score"], "icp_fitness": fitness})
        judged.sort(key=lambda h: h["icp_fitness"] or -1.0, reverse=True)
        return judged[0]["matrix"], {"hypotheses": len(judged),
                                     "best": {k: v for k, v in judged[0].items() if k != "matrix"}}
    scouts = {name: photos[name] for name in list(photos)[::max(1, len(photos) // section["global_photos"])]}
    key = lambda h: (h["correspondences"], h["photos_posed"])  # noqa: E731
    judged = sorted(({"matrix": c["matrix"], "correlation": c["score"], "icp_fitness": None,
                      **hypothesis_score(scouts, scan, c["matrix"], options)} for c in candidates), key=key, reverse=True)
    for hypothesis in judged[:section["global_refined"]]:
        refined, fitness = _icp_hypothesis(hypothesis["matrix"], source_xyz, target, section, spacing)
        if refined is not None:
            score = hypothesis_score(scouts, scan, refined, options)
            if key(score) >= key(hypothesis):
                hypothesis.update(matrix=refined, icp_fitness=fitness, **score)
    judged.sort(key=key, reverse=True)
    best = judged[0]
    if best["photos_posed"] == 0:
        raise UserError("the global registration failed: no photo matches the scan rendered at any hypothesis; "
                        "give register_lidar.manual_matrix (see registration/aligned.mlp)")
    rival = next((h for h in judged[1:] if not _same_registration(h["matrix"], best["matrix"], source_xyz)), None)
    report = {"hypotheses": len(judged), "best": {k: v for k, v in best.items() if k != "matrix"},
              "second_distinct": {k: v for k, v in rival.items() if k != "matrix"} if rival else None,
              "margin": (1.0 - rival["correspondences"] / max(best["correspondences"], 1)) if rival else 1.0}
    return best["matrix"], report


def refine(source_xyz, target, init, section, spacing, photos, scan, options, report) -> dict[str, np.ndarray]:
    """{method: transform}: the ICP with scale where the reconstruction has points enough (on a
    dense reconstruction the most precise: 5 mm on the synthetic scenes where the photos' alone give
    2 cm), and the photos' own correspondences with the rendered scan (what holds on a sparse one)."""
    results = {}
    if len(source_xyz) >= section["icp_min_points"]:
        try:
            results["icp"], details = fine_registration(source_xyz, target, np.asarray(init, float), section, spacing)
            report.update(details)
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


def weak_message(verdict: dict, report_dir: Path) -> str:
    return (f"register_lidar: the registration is {verdict['status']}: {'; '.join(verdict['reasons'])}. "
            f"See {report_dir}/report.png; add photos that see scanned surfaces, give "
            "register_lidar.manual_matrix, or rescan; register_lidar.accept_weak: true uses it anyway")


def run(ctx: Context) -> None:
    section = ctx.section
    reconstruction = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    georegistered = json.loads((ctx.read("georegistered") / "report.json").read_text())["georegistered"]
    source_xyz, source_rgb = model_points(reconstruction)
    if ctx.config["lidar"] == "none":
        return run_without_lidar(ctx, source_xyz, source_rgb, georegistered)
    if len(source_xyz) < 20:
        raise UserError(f"the reconstruction has {len(source_xyz)} reliable points: too few to register")
    manual = read_manual_matrix(Path(section["manual_matrix"])) if section["manual_matrix"] else None
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    spacing = json.loads((ctx.read("lidar") / "summary.json").read_text())["median_spacing_m"]
    target = to_open3d(cloud.xyz)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(10 * spacing, 0.05), max_nn=30))
    appearance = scan_appearance(cloud)
    scan = (cloud.xyz, appearance, spacing) if appearance is not None else None
    photos = load_photos(ctx.workspace.root, reconstruction, section["verify_photos"], ctx.progress) \
        if scan is not None else {}
    options = image_options(section)
    report = {"georegistered": georegistered, "photos_checked": len(photos)}
    fitted = section["refine"] or manual is None
    if manual is not None:
        report["method"] = "manual" + (" + refinement" if section["refine"] else " (as given)")
        log.info(f"manual registration from {section['manual_matrix']}" + (", refined" if section["refine"] else ""))
        results = refine(source_xyz, target, manual, section, spacing, photos, scan, options, report) \
            if section["refine"] else {"as given": manual}
    else:
        if georegistered:
            init = np.eye(4)
            report["method"] = "gps + refinement"
        else:
            log.info("no georegistration: searching the registration globally")
            init, report["global_search"] = global_registration(
                source_xyz, camera_ups(reconstruction, source_xyz), target, section, spacing, photos, scan, options)
            report["method"] = "global + refinement"
        results = refine(source_xyz, target, init, section, spacing, photos, scan, options, report)
        for method, transform in list(results.items()):
            scale = Sim3.from_matrix(transform).scale
            if georegistered and abs(np.log(scale)) > np.log(1 + section["max_scale_change"]):
                if len(results) == 1:
                    raise UserError(f"ICP diverged: the scale ran away to {scale:.4f} from the georegistered 1.0 "
                                    f"(more than {section['max_scale_change']:.0%}); give register_lidar.manual_matrix")
                del results[method]
    chosen, transform, verdict, photo_rows, alternatives = choose(results, photos, scan, fitted, options)
    report["refinement_chosen"] = chosen
    report["refinement_verdicts"] = alternatives
    margin = report.get("global_search", {}).get("margin")
    if margin is not None and margin < section["global_min_margin"]:
        verdict["status"] = "weak"
        verdict["reasons"].append(f"a different registration explains the photos almost as well (margin "
                                  f"{margin:.0%} < {section['global_min_margin']:.0%})")
    quality = quality_report(source_xyz, cloud.xyz, transform, section, spacing)
    holes = uncovered_areas(quality["aligned"], quality["distances"], section["coverage_distance_m"],
                            section["coverage_cell_m"])
    report.update({k: v for k, v in quality.items() if k not in ("distances", "aligned")},
                  uncovered_areas=holes, verdict=verdict, photos=photo_rows)
    out = ctx.output("registration", directory=True)
    write_outputs(ctx, out, transform, report, quality, source_xyz, source_rgb, photos, scan)
    if verdict["status"] != "strong":
        message = weak_message(verdict, ctx.read("registration").parent / REJECTED)
        if not section["accept_weak"]:
            rejected = ctx.workspace.root / REJECTED
            remove_path(rejected)
            shutil.copytree(out, rejected)
            raise UserError(message.replace(str(ctx.read("registration").parent / REJECTED), str(rejected)))
        log.warning(message.split(". See")[0] + "; used anyway (register_lidar.accept_weak)")
    else:
        remove_path(ctx.workspace.root / REJECTED)
    for hole in holes[:10]:
        log.warning(f"seen by the cameras but not scanned: around x={hole['x']:.1f} y={hole['y']:.1f} "
                    f"({hole['far_share']:.0%} of {hole['points']} reconstruction points far from the cloud)")
    ctx.report.update({"method": report["method"], "scale": report["scale"], "verdict": verdict["status"],
                       "photos_confirmed": verdict.get("photos_confirmed"),
                       "median_error_px": verdict.get("median_error_px"),
                       "residual_median_m": report["residual_median_m"]})
    log.info(f"registration ({report['method']}): scale {report['scale']:.5f}, verdict {verdict['status']}"
             + (f": {verdict['photos_confirmed']} of {verdict['photos_checked']} photos confirm it, median "
                f"{verdict['median_error_px']:.2f} px" if verdict.get("median_error_px") is not None else ""))


REJECTED = "registration.rejected"


def write_outputs(ctx, out, transform, report, quality, source_xyz, source_rgb, photos, scan) -> None:
    np.savetxt(out / "lidar_from_model.txt", transform, fmt="%.12g")
    write_ply(out / "reconstruction.ply", source_xyz, source_rgb)
    write_ply(out / "reconstruction_in_lidar.ply", quality["aligned"], source_rgb)
    cloud_path = Path(ctx.workspace.path("lidar")) / "cloud.ply"
    write_mlp(out / "aligned.mlp", [("cloud", str(cloud_path), np.eye(4)),
                                    ("reconstruction", "reconstruction.ply", transform)])
    plot_report(out / "report.png", quality, report, ctx.section)
    if scan is not None and photos:
        write_overlays(out / "overlays", photos, scan, Sim3.from_matrix(transform), report["photos"])
    (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default))


def _json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value)}")


def write_overlays(folder: Path, photos: dict, scan: tuple, sim: Sim3, rows: list[dict], count: int = 3) -> None:
    """Photo | scan rendered at the registered pose | their blend, for the worst, median and best photo."""
    scored = sorted((r for r in rows if r.get("error_px") is not None), key=lambda r: r["error_px"])
    picks = [scored[-1], scored[len(scored) // 2], scored[0]] if scored else [{"photo": n} for n in list(photos)[:count]]
    folder.mkdir(parents=True, exist_ok=True)
    xyz, rgb, spacing = scan
    for rank, row in enumerate(dict.fromkeys(r["photo"] for r in picks)):
        photo = photos[row]
        view = render_scan(xyz, rgb, photo.camera, its.cam_from_lidar(photo.cam_from_model, sim), spacing)
        gray = cv2.cvtColor(photo.gray, cv2.COLOR_GRAY2RGB)
        blend = (0.5 * gray + 0.5 * view.image).astype(np.uint8)
        name = Path(row).stem
        cv2.imwrite(str(folder / f"{rank}_{name}.jpg"), np.hstack([gray, view.image, blend])[:, :, ::-1])

STEP = Step(
    name="register_lidar",
    doc="register the reconstruction to the point cloud (ICP with scale; global search without GPS)",
    run=run,
    config_keys=("register_lidar", "lidar"),
    config_files=("register_lidar.manual_matrix",),
    reads=("georegistered", "lidar"),
    writes=("registration",),
)
