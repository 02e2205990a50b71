"""The global registration search, for a reconstruction with no georegistration: up hypotheses for
the model (its cameras' x axes, its cameras' mean up) and for the cloud (dominant plane, principal
directions of its normals), each pair swept in yaw x scale with the shift from an FFT correlation of
occupancy in height bands, every hypothesis judged by a few photos against the scan rendered where it
puts them. (FPFH + RANSAC, tried first, failed on sparse SfM points against a dense scan.)"""

from __future__ import annotations

import logging

import numpy as np
import open3d as o3d
import pycolmap
from scipy.spatial.transform import Rotation

from rdc.errors import UserError
from rdc.geometry import image_to_scan as its
from rdc.geometry.poses import rigid_matrix, rotation_angle_deg
from rdc.geometry.scan_registration import fine_registration, robust_radius
from rdc.geometry.sim3 import Sim3

log = logging.getLogger("rdc.register_lidar")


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


class SearchFailed(UserError):
    """No hypothesis the photos confirm; `tried` holds the photos and the hypotheses judged."""

    def __init__(self, message: str, tried: dict):
        super().__init__(message)
        self.tried = tried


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
    log.info(f"global search: {len(judged)} hypotheses judged by {len(scouts)} photos; the best posed "
             f"{best['photos_posed']} photos with {best['correspondences']} correspondences"
             + (f", the next {judged[1]['photos_posed']} with {judged[1]['correspondences']}" if len(judged) > 1 else ""))
    if best["photos_posed"] == 0:
        raise SearchFailed("the global registration failed: no photo matches the scan rendered at any of the "
                           f"{len(judged)} hypotheses", {"photos": list(scouts), "hypotheses": judged})
    rival = next((h for h in judged[1:] if not _same_registration(h["matrix"], best["matrix"], source_xyz)), None)
    report = {"hypotheses": len(judged), "best": {k: v for k, v in best.items() if k != "matrix"},
              "second_distinct": {k: v for k, v in rival.items() if k != "matrix"} if rival else None,
              "margin": (1.0 - rival["correspondences"] / max(best["correspondences"], 1)) if rival else 1.0}
    return best["matrix"], report
