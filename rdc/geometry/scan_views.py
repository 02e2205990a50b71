"""Photos posed against the scan with no pose to start from (the SfM left them out, or made no model).

Candidate views of the scan are placed where a camera is likely to have looked from: where the
scanner stood (the points' sensor positions), looking along its lines of sight, and later where
photos already posed stand. Each view is rendered once and its features found; a photo is matched
against every view (all against all, Lowe's ratio both ways), the views it matches best are tried
by RANSAC PnP on the render's depth, and the best pose becomes the start of the windowed posing
that image_poses does for every image (whose held-out correspondences confirm it or not).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rdc.geometry import image_poses
from rdc.geometry import image_to_scan as its
from rdc.geometry.camera import CameraModel
from rdc.geometry.image_poses import lift_to_surface, lift_window_px
from rdc.geometry.poses import cam_from_world_matrix

VIEWPOINT_CELL = 0.05  # scanner positions closer than this share of the scan's extent are one viewpoint
MAX_POSITIONS = 24  # scanner positions kept as viewpoints (farthest-point sampled)
FOCUSED = 0.8  # a sensor whose lines of sight agree this much (mean resultant length) looks one way
DIRECTIONS_PER_POSITION = 6  # otherwise (a tripod scanner all around): this many directions
MIN_DIRECTION_SHARE = 0.05
TRIED_VIEWS = 3  # the views with the most feature matches that PnP is tried on
SEARCH_ERROR_PX = 8.0  # the first PnP's threshold: a render differs from its photo by a few pixels
FROM_VIEWS = "views of the scan"  # ImagePose.pose_from of a photo no model placed


@dataclass
class CandidateView:
    cam_from_lidar: np.ndarray  # 3x4
    source: str  # "scanner" or the name of the photo posed there
    keypoints: np.ndarray  # (N, 2) of the render
    descriptors: np.ndarray  # (N, 128)
    points3D: np.ndarray  # (N, 3) each render feature lifted to the scan's surface (nan: not lifted)


def scanner_viewpoints(sensor: np.ndarray, xyz: np.ndarray, cell_m: float, max_positions: int = MAX_POSITIONS
                       ) -> list[tuple[np.ndarray, np.ndarray]]:
    """[(position, viewing direction)]: the sensor positions gathered in cells of `cell_m` (their
    mean), farthest-point sampled, each looking along the mean line of sight of its points where
    they agree, else along up to six directions its points cluster in."""
    known = np.isfinite(sensor).all(axis=1)
    if not known.any():
        return []
    sensor, xyz = sensor[known], xyz[known]
    _, cell, counts = np.unique(np.floor(sensor / cell_m).astype(np.int64), axis=0, return_inverse=True,
                                return_counts=True)
    cell = cell.ravel()
    sums = np.stack([np.bincount(cell, sensor[:, k], len(counts)) for k in range(3)], axis=1)
    positions = sums / counts[:, None]
    keep = _farthest_points(positions, counts, max_positions)
    out = []
    for index in keep:
        rays = xyz[cell == index] - positions[index]
        rays = rays / np.maximum(np.linalg.norm(rays, axis=1, keepdims=True), 1e-9)
        out.extend((positions[index], direction) for direction in _directions(rays))
    return out


def scanner_views(xyz: np.ndarray, sensor: np.ndarray | None) -> list[tuple[np.ndarray, str]]:
    """[(cam_from_lidar, "scanner")]: the candidate views where the scanner stood, along its lines
    of sight (none where the scan does not say where that was)."""
    if sensor is None or not np.isfinite(sensor).all(axis=1).any():
        return []
    cell = VIEWPOINT_CELL * float(np.ptp(xyz, axis=0).max())
    return [(looking_along(p, d), "scanner") for p, d in scanner_viewpoints(sensor, xyz, cell)]


def _farthest_points(positions: np.ndarray, weights: np.ndarray, count: int) -> list[int]:
    """Indices of `count` positions spread out, starting from the one with most points."""
    chosen = [int(np.argmax(weights))]
    distance = np.linalg.norm(positions - positions[chosen[0]], axis=1)
    while len(chosen) < min(count, len(positions)):
        chosen.append(int(np.argmax(distance)))
        distance = np.minimum(distance, np.linalg.norm(positions - positions[chosen[-1]], axis=1))
    return chosen


def _directions(rays: np.ndarray) -> list[np.ndarray]:
    mean = rays.mean(axis=0)
    if np.linalg.norm(mean) >= FOCUSED:
        return [mean / np.linalg.norm(mean)]
    centres = np.concatenate([np.eye(3), -np.eye(3)])[:DIRECTIONS_PER_POSITION]
    for _ in range(5):  # spherical k-means from the six axes
        owner = np.argmax(rays @ centres.T, axis=1)
        sums = np.stack([rays[owner == k].sum(axis=0) for k in range(len(centres))])
        norms = np.linalg.norm(sums, axis=1, keepdims=True)
        centres = np.where(norms > 0, sums / np.maximum(norms, 1e-9), centres)
    shares = np.bincount(owner, minlength=len(centres)) / len(rays)
    return [centres[k] for k in np.argsort(-shares) if shares[k] >= MIN_DIRECTION_SHARE]


def looking_along(position: np.ndarray, direction: np.ndarray) -> np.ndarray:
    """cam_from_lidar of a camera at `position` whose optical axis is `direction` (its roll is
    arbitrary: SIFT does not mind it)."""
    z = direction / np.linalg.norm(direction)
    helper = np.eye(3)[int(np.argmin(np.abs(z)))]
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    world_from_cam = np.stack([x, np.cross(z, x), z], axis=1)
    return cam_from_world_matrix(world_from_cam, position)


def render_view(scan: tuple, camera: CameraModel, cam_from_lidar: np.ndarray, source: str) -> CandidateView:
    """The scan rendered at a candidate pose, its features and their points on the scan's surface."""
    xyz, rgb, spacing_m = scan
    view, keypoints, descriptors = its.render_and_sift(camera, xyz, rgb, spacing_m, cam_from_lidar)
    points3D = np.full((len(keypoints), 3), np.nan)
    if len(keypoints):
        lifted_xyz, lifted = lift_to_surface(view, xyz, keypoints, lift_window_px(view, camera, spacing_m))
        points3D[lifted] = lifted_xyz
    return CandidateView(np.asarray(cam_from_lidar, float)[:3], source, keypoints, descriptors, points3D)


def pose_from_views(photo: its.Photo, views: list[CandidateView], max_error_px: float, min_inliers: int
                    ) -> tuple[np.ndarray | None, dict]:
    """(cam_from_lidar or None, what was tried): the photo matched against every view, PnP on the
    few it matches best; the pose with the most inliers."""
    matched = []
    for index, view in enumerate(views):
        pairs = its.match(photo.descriptors, view.descriptors)
        lifted = pairs[np.isfinite(view.points3D[pairs[:, 1]]).all(axis=1)] if len(pairs) else pairs
        matched.append((len(lifted), index, lifted))
    matched.sort(key=lambda m: (-m[0], m[1]))
    tried, best, best_inliers = [], None, 0
    for count, index, pairs in matched[:TRIED_VIEWS]:
        pose, inliers = (None, None) if not count else its.pose_from_correspondences(
            photo.keypoints[pairs[:, 0]], views[index].points3D[pairs[:, 1]], photo.camera, max_error_px, min_inliers)
        found = 0 if inliers is None else int(inliers.sum())
        tried.append({"view": index, "from": views[index].source, "matches": count, "inliers": found})
        if pose is not None and found > best_inliers:
            best, best_inliers = pose, found
    return best, {"views": len(views), "tried": tried}


def render_views(scan: tuple, camera: CameraModel, poses: list[tuple[np.ndarray, str]],
                 progress=lambda items, *args, **kwargs: items) -> list[CandidateView]:
    """Candidate views rendered at the photos' matching size (`camera` scaled as their features are)."""
    small, _ = its.scaled_camera(camera)
    return [render_view(scan, small, pose, source)
            for pose, source in progress(poses, "views of the scan rendered", total=len(poses), unit="view")]


def views_state(scan: tuple, views: list[CandidateView]) -> tuple:
    """An executor setup's state: the scan and the candidate views every photo is matched against."""
    return scan, views


def pose_photo_unit(state: tuple, unit: tuple) -> tuple[image_poses.ImagePose, dict]:
    """An executor unit: (image path, name, CameraModel, options, its Photo with features or None)
    posed from the candidate views, then against the scan rendered at that pose (image_poses),
    confirmed by held-out correspondences."""
    scan, views = state
    path, name, camera, options, photo = unit
    try:
        photo = photo or its.load_photo(path, name, camera, np.eye(4)[:3])
    except OSError as error:
        return image_poses.not_posed(name, str(error), 0), {"views": len(views), "tried": []}
    start, tried = pose_from_views(photo, views, SEARCH_ERROR_PX, options["min_inliers"])
    if start is None:
        best = max((t["matches"] for t in tried["tried"]), default=0)
        reason = (f"no candidate view of the scan gives a pose with {options['min_inliers']} inliers (best: {best} "
                  "matches with a view)")
        return image_poses.not_posed(name, reason, best, status="no evidence"), tried
    posed = image_poses.pose_image(photo, scan, start, options, start_is_fitted=True)
    posed.pose_from = FROM_VIEWS
    return posed, tried
