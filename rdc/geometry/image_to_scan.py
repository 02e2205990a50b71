"""Photos registered directly against the scan, and a verdict on a registration from that evidence.

For each photo, the scan is rendered where the photo is thought to be (its SfM pose through the
current `lidar_from_model`), SIFT features are matched between the photo and the render, and the
render's depth lifts the matches to scan points: 2D-3D correspondences that owe nothing to the
sparse SfM cloud. Each photo is posed alone against them (PnP + RANSAC); the similarity is the one
that best reprojects every photo's inlier correspondences through the SfM poses; and each photo's
agreement with the similarity fitted on the *other* photos is the verdict's evidence.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np
import pycolmap
from scipy.optimize import least_squares
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from rdc.geometry.camera import CameraModel
from rdc.geometry.poses import rotation_angle_deg
from rdc.geometry.scan_view import render_scan
from rdc.geometry.sim3 import Sim3

MAX_MATCH_SIZE = 1024  # photos and renders are matched at most this large (pixels, longer side)


@dataclass
class Photo:
    name: str
    gray: np.ndarray  # (H, W) uint8, at the matching size
    camera: CameraModel  # at the matching size
    cam_from_model: np.ndarray  # 3x4, the SfM pose
    keypoints: np.ndarray = field(default=None)  # (N, 2) COLMAP pixel coordinates
    descriptors: np.ndarray = field(default=None)
    render: "RenderedFeatures | None" = field(default=None, repr=False)  # its last render (photo_evidence)


@dataclass
class RenderedFeatures:
    """The scan rendered at a photo's pose: the render's features and the scan point under each."""
    cam_from_lidar: np.ndarray  # 3x4, where it was rendered
    keypoints: np.ndarray  # (N, 2)
    descriptors: np.ndarray  # (N, 128)
    points3D: np.ndarray  # (N, 3), NaN where the render has no depth
    covered: float  # share of the render that the scan covers


# A render is used again where the pose it is wanted at moves its points less than this in the image
# (the registration's passes and alternatives differ by a pixel or so; a pose fitted on the render):
# rendered there, the scan would look the same.
REUSE_RENDER_PX = 2.0


@dataclass
class PhotoEvidence:
    name: str
    points2D: np.ndarray  # (M, 2) pixels of the photo at the matching size
    points3D: np.ndarray  # (M, 3) scan points (lidar frame)
    matches: int  # feature matches with the render inside the search window
    inliers: int  # of the photo's own PnP
    cam_from_lidar: np.ndarray | None  # the photo's own PnP pose
    covered: float  # share of the render that the scan covers


def scaled_camera(camera: CameraModel, max_size: int = MAX_MATCH_SIZE) -> tuple[CameraModel, float]:
    factor = min(1.0, max_size / max(camera.width, camera.height))
    if factor == 1.0:
        return camera, 1.0
    return camera.rescaled(int(round(camera.width * factor)), int(round(camera.height * factor))), factor


def load_photo(path, name: str, camera: CameraModel, cam_from_model: np.ndarray) -> Photo:
    small, _ = scaled_camera(camera)
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if gray is None:
        raise OSError(f"{path}: not a readable image")
    if gray.shape != (small.height, small.width):
        gray = cv2.resize(gray, (small.width, small.height), interpolation=cv2.INTER_AREA)
    photo = Photo(name, gray, small, np.asarray(cam_from_model, float)[:3])
    photo.keypoints, photo.descriptors = sift(gray)
    return photo


def sift(gray: np.ndarray, max_features: int = 4000, mask: np.ndarray | None = None):
    """(N, 2) keypoints in COLMAP pixel coordinates and (N, 128) RootSIFT descriptors. The contrast
    threshold is low: weakly textured rooms give a few dozen features at OpenCV's default."""
    detector = cv2.SIFT_create(max_features, contrastThreshold=0.005)
    keypoints, descriptors = detector.detectAndCompute(gray, mask)
    if descriptors is None or not len(keypoints):
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    descriptors = np.sqrt(descriptors / (np.abs(descriptors).sum(axis=1, keepdims=True) + 1e-9))
    # OpenCV's keypoint at integer (u, v) is the centre of pixel (u, v): COLMAP puts it at u + 0.5
    return np.array([k.pt for k in keypoints]) + 0.5, descriptors.astype(np.float32)


def match(descriptors_a: np.ndarray, descriptors_b: np.ndarray, ratio: float = 0.85) -> np.ndarray:
    """(K, 2) index pairs passing Lowe's ratio test both ways."""
    if len(descriptors_a) < 2 or len(descriptors_b) < 2:
        return np.zeros((0, 2), int)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(descriptors_a, descriptors_b, k=2)
    backward = matcher.knnMatch(descriptors_b, descriptors_a, k=1)
    back = {m[0].queryIdx: m[0].trainIdx for m in backward if m}
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in forward
             if len(m) == 2 and m[0].distance < ratio * m[1].distance and back.get(m[0].trainIdx) == m[0].queryIdx]
    return np.array(pairs, int).reshape(-1, 2)


def match_near(xy_a: np.ndarray, descriptors_a: np.ndarray, xy_b: np.ndarray, descriptors_b: np.ndarray,
               window_px: float, ratio: float = 0.85, max_distance: float = 0.7) -> np.ndarray:
    """(K, 2) index pairs for features less than `window_px` apart: the nearest descriptor among
    those, passing the ratio test against the second nearest there (or `max_distance` when alone;
    RootSIFT descriptors have unit length). Far cheaper than matching all against all."""
    if not len(xy_a) or not len(xy_b):
        return np.zeros((0, 2), int)
    candidates = cKDTree(xy_b).query_ball_point(xy_a, window_px)
    counts = np.fromiter(map(len, candidates), int, len(candidates))
    if not counts.sum():
        return np.zeros((0, 2), int)
    rows = np.repeat(np.arange(len(xy_a)), counts)
    columns = np.fromiter(itertools.chain.from_iterable(candidates), int, int(counts.sum()))
    distances = np.linalg.norm(descriptors_b[columns] - descriptors_a[rows], axis=1)
    order = np.lexsort((distances, rows))  # each photo feature's candidates, nearest descriptor first
    rows, columns, distances = rows[order], columns[order], distances[order]
    first = np.flatnonzero(np.r_[True, rows[1:] != rows[:-1]])
    best = distances[first]
    alone = counts[rows[first]] == 1
    second = np.where(alone, np.inf, distances[np.minimum(first + 1, len(distances) - 1)])
    keep = (best < max_distance) & (alone | (best < ratio * second))
    pairs = np.stack([rows[first][keep], columns[first][keep]], axis=1).reshape(-1, 2)
    # one photo feature per render feature: the closest in descriptor space
    if len(pairs):
        cost = np.linalg.norm(descriptors_a[pairs[:, 0]] - descriptors_b[pairs[:, 1]], axis=1)
        order = np.lexsort((cost, pairs[:, 1]))
        first = np.r_[True, pairs[order[1:], 1] != pairs[order[:-1], 1]]
        pairs = pairs[np.sort(order[first])]
    return pairs


def pose_from_correspondences(points2D, points3D, camera: CameraModel, max_error_px: float, min_inliers: int):
    """(cam_from_world 3x4, inlier mask) by LO-RANSAC PnP and refinement, or (None, None)."""
    if len(points2D) < max(min_inliers, 6):
        return None, None
    options = pycolmap.AbsolutePoseEstimationOptions()
    options.ransac.max_error = max_error_px
    options.ransac.min_inlier_ratio = 0.05
    options.ransac.max_num_trials = 5000
    options.ransac.random_seed = 0  # COLMAP seeds from the clock otherwise: the same pose every run
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = False
    refinement.refine_extra_params = False
    refinement.print_summary = False
    result = pycolmap.estimate_and_refine_absolute_pose(np.asarray(points2D, float), np.asarray(points3D, float),
                                                        camera.to_pycolmap(), options, refinement)
    if result is None or result["num_inliers"] < min_inliers:
        return None, None
    return np.asarray(result["cam_from_world"].matrix()), np.asarray(result["inlier_mask"], bool)


def cam_from_lidar(cam_from_model: np.ndarray, lidar_from_model: Sim3) -> np.ndarray:
    return lidar_from_model.transform_cam_from_world(cam_from_model)


def photo_evidence(photo: Photo, xyz: np.ndarray, rgb: np.ndarray, spacing_m: float,
                   lidar_from_model: Sim3, window_px: float, max_error_px: float,
                   min_inliers: int) -> PhotoEvidence:
    """The photo against the scan rendered at its pose through `lidar_from_model`: matches whose
    positions differ by less than `window_px` between photo and render, then the photo's own PnP."""
    pose = cam_from_lidar(photo.cam_from_model, lidar_from_model)
    if photo.render is None or render_shift_px(photo.camera, photo.render, pose) > REUSE_RENDER_PX:
        photo.render = render_features(photo.camera, xyz, rgb, spacing_m, pose)
    keypoints, descriptors, covered = photo.render.keypoints, photo.render.descriptors, photo.render.covered
    if np.isfinite(window_px):
        pairs = match_near(photo.keypoints, photo.descriptors, keypoints, descriptors, window_px)
    else:
        pairs = match(photo.descriptors, descriptors)
    empty = PhotoEvidence(photo.name, np.zeros((0, 2)), np.zeros((0, 3)), 0, 0, None, covered)
    if not len(pairs):
        return empty
    xy_photo, xy_render = photo.keypoints[pairs[:, 0]], keypoints[pairs[:, 1]]
    near = np.linalg.norm(xy_photo - xy_render, axis=1) <= window_px
    points3D = photo.render.points3D[pairs[near, 1]]
    lifted = np.isfinite(points3D).all(axis=1)
    points3D, points2D = points3D[lifted], xy_photo[near][lifted]
    cam_pose, inliers = pose_from_correspondences(points2D, points3D, photo.camera, max_error_px, min_inliers)
    if cam_pose is None:
        return PhotoEvidence(photo.name, np.zeros((0, 2)), np.zeros((0, 3)), int(near.sum()), 0, None, covered)
    return PhotoEvidence(photo.name, points2D[inliers], points3D[inliers], int(near.sum()), int(inliers.sum()),
                         cam_pose, covered)


def render_and_sift(camera: CameraModel, xyz: np.ndarray, rgb: np.ndarray, spacing_m: float,
                    cam_from_lidar: np.ndarray) -> tuple:
    """(view, keypoints, descriptors): the scan rendered at `cam_from_lidar` and its features where
    the scan covers it."""
    view = render_scan(xyz, rgb, camera, cam_from_lidar, spacing_m)
    render_mask = np.isfinite(view.depth_m).astype(np.uint8) * 255
    keypoints, descriptors = sift(cv2.cvtColor(view.image, cv2.COLOR_RGB2GRAY), mask=render_mask)
    return view, keypoints, descriptors


def render_features(camera: CameraModel, xyz: np.ndarray, rgb: np.ndarray, spacing_m: float,
                    cam_from_lidar: np.ndarray) -> RenderedFeatures:
    view, keypoints, descriptors = render_and_sift(camera, xyz, rgb, spacing_m, cam_from_lidar)
    points3D = np.full((len(keypoints), 3), np.nan)
    if len(keypoints):
        lifted_xyz, lifted = view.points_at(keypoints)
        points3D[lifted] = lifted_xyz
    return RenderedFeatures(np.asarray(cam_from_lidar, float)[:3], keypoints, descriptors, points3D, view.covered)


def render_shift_px(camera: CameraModel, rendered: RenderedFeatures, cam_from_lidar: np.ndarray) -> float:
    """How far a render's points (up to 500 of them) move in the image from where it was rendered
    to `cam_from_lidar` (image_shift_px)."""
    points = rendered.points3D[np.isfinite(rendered.points3D).all(axis=1)][:500]
    return image_shift_px(camera, rendered.cam_from_lidar, cam_from_lidar, points)


def image_shift_px(camera: CameraModel, before: np.ndarray, after: np.ndarray, points3D: np.ndarray) -> float:
    """The largest move in the image of `points3D` from one pose to another (inf where none is in
    front of both)."""
    ahead = [points3D @ pose[:3, :3].T + pose[:3, 3] for pose in (np.asarray(before), np.asarray(after))]
    front = (ahead[0][:, 2] > 1e-6) & (ahead[1][:, 2] > 1e-6)
    if not front.any():
        return np.inf
    return float(np.linalg.norm(camera.project(ahead[1][front]) - camera.project(ahead[0][front]), axis=1).max())


def _normalized(photo: Photo, points2D: np.ndarray) -> np.ndarray:
    return np.asarray(photo.camera.to_pycolmap().cam_from_img(np.asarray(points2D, float)))


def _residuals(params, problems) -> np.ndarray:
    """Reprojection residuals (pixels, approximately) of every photo's correspondences through the
    SfM poses and lidar_from_model = (exp(params[6]), rotvec params[:3], translation params[3:6])."""
    rotation = Rotation.from_rotvec(params[:3]).as_matrix()
    translation, scale = params[3:6], np.exp(params[6])
    out = []
    for cam_from_model, normalized, points3D, focal in problems:
        # cam = Rc * (R^T (X - t) / s) + tc, times s (the projection does not change)
        points_cam = (points3D - translation) @ rotation @ cam_from_model[:, :3].T + scale * cam_from_model[:, 3]
        z = np.maximum(points_cam[:, 2:3], 1e-6)
        out.append(((points_cam[:, :2] / z - normalized) * focal).ravel())
    return np.concatenate(out) if out else np.zeros(0)


def _problem(photo: Photo, evidence: PhotoEvidence):
    return (photo.cam_from_model, _normalized(photo, evidence.points2D), evidence.points3D,
            float(photo.camera.calibration_matrix()[0, 0]))


def fit_similarity(photos: dict[str, Photo], evidence: list[PhotoEvidence], init: Sim3,
                   huber_px: float = 2.0) -> Sim3:
    """The lidar_from_model reprojecting all photos' correspondences best (robust least squares)."""
    problems = [_problem(photos[e.name], e) for e in evidence if e.inliers]
    if not problems:
        return init
    x0 = np.concatenate([Rotation.from_matrix(init.rotation).as_rotvec(), init.translation, [np.log(init.scale)]])
    result = least_squares(_residuals, x0, args=(problems,), loss="huber", f_scale=huber_px, x_scale="jac",
                           max_nfev=200)
    return Sim3(float(np.exp(result.x[6])), Rotation.from_rotvec(result.x[:3]).as_matrix(), result.x[3:6])


def reprojection_errors(photo: Photo, evidence: PhotoEvidence, lidar_from_model: Sim3) -> np.ndarray:
    """Pixel distances of the photo's correspondences reprojected through `lidar_from_model`."""
    if not evidence.inliers:
        return np.zeros(0)
    pose = cam_from_lidar(photo.cam_from_model, lidar_from_model)
    return reprojection_px(photo.camera, pose, evidence.points2D, evidence.points3D)


def reprojection_px(camera: CameraModel, cam_from_lidar: np.ndarray, points2D: np.ndarray,
                    points3D: np.ndarray) -> np.ndarray:
    """Each point's distance (px) from where the pose projects its scan point (inf behind the
    camera or where the point is not finite)."""
    points_cam = np.asarray(points3D) @ cam_from_lidar[:3, :3].T + cam_from_lidar[:3, 3]
    front = points_cam[:, 2] > 1e-6  # False for NaN
    errors = np.full(len(points_cam), np.inf)
    errors[front] = np.linalg.norm(camera.project(points_cam[front]) - np.asarray(points2D)[front], axis=1)
    return errors


def similarity_from_poses(photos: dict[str, Photo], evidence: list[PhotoEvidence]) -> Sim3 | None:
    """lidar_from_model from photos posed alone (two spread-out photos are enough)."""
    posed = [e for e in evidence if e.cam_from_lidar is not None]
    return similarity_between_poses([photos[e.name].cam_from_model for e in posed], [e.cam_from_lidar for e in posed])


def similarity_between_poses(cam_from_model: list[np.ndarray], cam_from_lidar: list[np.ndarray]) -> Sim3 | None:
    """lidar_from_model taking each camera's model pose onto its lidar pose: the mean of the
    rotations, then the scale and the translation that best fit the camera centres."""
    if len(cam_from_lidar) < 2:
        return None
    model_centers = np.array([_center(pose) for pose in cam_from_model])
    lidar_centers = np.array([_center(pose) for pose in cam_from_lidar])
    u, _, vt = np.linalg.svd(sum(lidar[:, :3].T @ model[:, :3] for model, lidar in zip(cam_from_model, cam_from_lidar)))
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    model_offsets = (model_centers - model_centers.mean(axis=0)) @ rotation.T
    lidar_offsets = lidar_centers - lidar_centers.mean(axis=0)
    if (model_offsets ** 2).sum() < 1e-12:
        return None
    scale = float((model_offsets * lidar_offsets).sum() / (model_offsets ** 2).sum())
    if scale <= 0:
        return None
    return Sim3(scale, rotation, lidar_centers.mean(axis=0) - scale * rotation @ model_centers.mean(axis=0))


def _center(cam_from_world: np.ndarray) -> np.ndarray:
    return -cam_from_world[:, :3].T @ cam_from_world[:, 3]


def median_error(photos: dict[str, Photo], evidence: list[PhotoEvidence], lidar_from_model: Sim3) -> float:
    errors = [reprojection_errors(photos[e.name], e, lidar_from_model) for e in evidence if e.inliers]
    errors = np.concatenate(errors) if errors else np.zeros(0)
    return float(np.median(errors)) if len(errors) else np.inf


def gather_evidence(photos: dict[str, Photo], scan: tuple, lidar_from_model: Sim3, window_px: float,
                    options: dict) -> list[PhotoEvidence]:
    xyz, rgb, spacing_m = scan
    return [photo_evidence(photo, xyz, rgb, spacing_m, lidar_from_model, window_px, options["pnp_max_error_px"],
                           options["min_inliers"]) for photo in photos.values()]


def refine_with_photos(photos: dict[str, Photo], scan: tuple, init: Sim3, options: dict,
                       windows=(np.inf, 12.0)) -> tuple[Sim3, list[dict]]:
    """lidar_from_model refined on the photos' correspondences with the scan, the search window
    shrinking as the estimate improves; the first pass, unbounded, also tries the similarity of the
    photos posed alone (which needs no good start)."""
    sim, history = init, []
    for window in windows:
        evidence = [e for e in gather_evidence(photos, scan, sim, window, options) if e.inliers]
        if len(evidence) < 2:  # one photo alone does not fix the scale
            history.append({"window_px": float(window), "photos_posed": len(evidence)})
            break
        starts = [sim] + [s for s in [similarity_from_poses(photos, evidence)] if s is not None]
        fits = [fit_similarity(photos, evidence, start) for start in starts]
        sim = min(fits, key=lambda fit: median_error(photos, evidence, fit))
        history.append({"window_px": float(window), "photos_posed": len(evidence),
                        "correspondences": int(sum(e.inliers for e in evidence)),
                        "median_error_px": median_error(photos, evidence, sim)})
    return sim, history


def photo_scores(photos: dict[str, Photo], evidence: list[PhotoEvidence], lidar_from_model: Sim3,
                 fitted: bool) -> list[dict]:
    """Per photo: its correspondences, its error under the similarity fitted on the *other* photos
    (`fitted`: the similarity was fitted on these photos; else it was given and is judged as it is),
    and how far its own PnP pose is from the one the similarity gives it."""
    rows = []
    usable = [e for e in evidence if e.inliers]
    for e in evidence:
        row = {"photo": e.name, "matches": e.matches, "inliers": e.inliers, "render_covered": round(e.covered, 3)}
        if e.inliers:
            others = [o for o in usable if o.name != e.name]
            judgeable = bool(others) or not fitted  # a fitted similarity needs other photos to judge it
            judge = fit_similarity(photos, others, lidar_from_model) if fitted and others else lidar_from_model
            predicted = cam_from_lidar(photos[e.name].cam_from_model, lidar_from_model)
            row.update({"error_px": float(np.median(reprojection_errors(photos[e.name], e, judge))) if judgeable else None,
                        "cross_validated": bool(fitted and others),
                        "pnp_center_offset": float(np.linalg.norm(_center(predicted) - _center(e.cam_from_lidar))),
                        "pnp_rotation_offset_deg": rotation_angle_deg(predicted[:, :3], e.cam_from_lidar[:, :3])})
        rows.append(row)
    return rows


def verdict(rows: list[dict], options: dict) -> dict:
    """strong / weak, with the reasons, from the per-photo scores."""
    checked = len(rows)
    judged = [r for r in rows if r.get("error_px") is not None]
    confirmed = [r for r in judged if r["error_px"] <= options["max_error_px"]]
    errors = [r["error_px"] for r in judged]
    reasons = []
    if len(confirmed) < options["min_photos"]:
        reasons.append(f"{len(confirmed)} of {checked} photos confirm the registration against the scan "
                       f"(need {options['min_photos']})")
    rejected = [r for r in judged if r["error_px"] > options["max_error_px"]]
    if judged and len(confirmed) < options["min_share"] * len(judged):
        reasons.append(f"{len(rejected)} of the {len(judged)} photos that match the scan see it "
                       f"{np.median([r['error_px'] for r in rejected]):.1f} px from where the registration puts it "
                       f"(allowed {options['max_error_px']:g} px)")
    return {"status": "weak" if reasons else "strong", "reasons": reasons, "photos_checked": checked,
            "photos_with_evidence": len(judged), "photos_confirmed": len(confirmed),
            "median_error_px": float(np.median(errors)) if errors else None,
            "thresholds": {k: options[k] for k in ("max_error_px", "min_photos", "min_share", "min_inliers")}}
