"""Each image posed against the scan on its own, after the similarity has placed the model (ETH3D
refines every image against its laser scan; LaMAR renders the scan, matches and poses).

The scan is rendered where the image is thought to be, features are matched between image and
render inside a window, and each match is lifted to the scan's surface: the image ray meets the
plane through the scan points splatted around the render's feature (the z-buffer's depth alone is
the nearest point of a splat, biased towards the camera on slanted surfaces). The pose is fitted by
RANSAC PnP on four fifths of the correspondences; the other fifth, never fitted, is the evidence:
its reprojection error under the fitted pose confirms the image or not. Two rounds, the window
shrinking as the pose improves; the scan is rendered again for the second only where the first
moved the pose by more than its.REUSE_RENDER_PX.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

import numba
import numpy as np
from scipy.spatial.transform import Rotation

from rdc.geometry import image_to_scan as its
from rdc.geometry import joint_adjustment
from rdc.geometry.joint_adjustment import Evidence
from rdc.geometry.poses import cam_from_world_matrix, camera_center, rotation_angle_deg
from rdc.geometry.scan_view import ScanView

HELD_OUT_EVERY = 5  # one correspondence in five is never fitted
# The first window again this wide where it finds no pose: a start 5 cm and 1 deg off moves an ICL
# frame's features 10-20 px (at 16 px, 3 of 10 such starts found no pose; at 32, none of 10)
WIDE_WINDOW_PX = 32.0


@dataclass
class ImagePose:
    name: str
    status: str  # "confirmed", "unconfirmed" (its evidence disagrees) or "no evidence" (too little)
    reason: str  # why not confirmed ("" when confirmed)
    cam_from_lidar: list | None  # 3x4, the pose fitted against the scan (None: no fit)
    correspondences: int  # matches lifted to the scan, last round
    inliers: int  # PnP inliers among the fitted four fifths
    held_out: int  # correspondences never fitted
    held_out_error_px: float | None  # median reprojection error of those that agree with its pose
    start_error_px: float | None  # the same under the similarity's pose
    moved_m: float | None  # camera centre, its pose against the similarity's
    moved_deg: float | None
    pose_from: str | None = None  # "scan": fitted against it; "similarity": the similarity's, as good
    held_out_agree: float | None = None  # share of the held-out correspondences within pnp_max_error_px
    start_agree: float | None = None  # the same under the similarity's pose
    move_sigma: float | None = None  # the fitted pose's distance from the similarity's, in its own standard deviations
    adjusted: bool | None = None  # its pose adjusted jointly with the other images (None: not tried)
    adjustment: str = ""  # why its adjusted pose was not taken, or that it was
    unadjusted_error_px: float | None = None  # held_out_error_px at the pose it had before the adjustment
    adjustment_moved_m: float | None = None  # the camera centre's move by the adjustment
    adjustment_moved_deg: float | None = None
    refined_camera: dict | None = None  # its camera (full size) where the adjustment refined its intrinsics
    video_frame: bool = False  # a video frame beyond the SfM's, posed after them: its own pose, no anchor of others
    evidence: Evidence | None = field(default=None, repr=False, compare=False)  # its correspondences (not written)

    def as_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "evidence"}


def lift_to_surface(view: ScanView, xyz: np.ndarray, pixels: np.ndarray, half_px: int) -> tuple[np.ndarray, np.ndarray]:
    """(scan-frame points (M, 3), mask (N,)): where each pixel's ray meets the plane through the scan
    points seen within `half_px` of it. Pixels near a depth edge or with too few points are dropped."""
    rotation = np.ascontiguousarray(view.cam_from_world[:, :3], np.float64)
    translation = np.ascontiguousarray(view.cam_from_world[:, 3], np.float64)
    rays = np.asarray(view.camera.to_pycolmap().cam_from_img(np.asarray(pixels, float)))
    rays = np.ascontiguousarray(np.concatenate([rays, np.ones((len(rays), 1))], axis=1))
    ij = np.floor(pixels).astype(np.int64).reshape(-1, 2)
    points, ok = _lift(view.winner, np.asarray(xyz, np.float64), rotation, translation, rays, ij, int(half_px))
    return (points[ok] - translation) @ rotation, ok


@numba.njit(cache=True)
def _lift(winner, xyz, rotation, translation, rays, ij, half_px):
    """lift_to_surface's loop: camera-frame points and their mask."""
    height, width = winner.shape
    points, ok = np.zeros((len(ij), 3)), np.zeros(len(ij), np.bool_)
    seen = np.empty((2 * half_px + 1) ** 2, np.int64)
    for k in range(len(ij)):
        u, v = ij[k, 0], ij[k, 1]
        if not (0 <= u < width and 0 <= v < height):
            continue
        count = 0
        for row in range(max(v - half_px, 0), min(v + half_px + 1, height)):
            for col in range(max(u - half_px, 0), min(u + half_px + 1, width)):
                if winner[row, col] >= 0:
                    seen[count] = winner[row, col]
                    count += 1
        index = np.unique(seen[:count])
        if len(index) < 4:
            continue
        near = np.empty((len(index), 3))
        for j in range(len(index)):
            for axis in range(3):
                near[j, axis] = (rotation[axis, 0] * xyz[index[j], 0] + rotation[axis, 1] * xyz[index[j], 1]
                                 + rotation[axis, 2] * xyz[index[j], 2] + translation[axis])
        centre = np.array([near[:, 0].mean(), near[:, 1].mean(), near[:, 2].mean()])
        _, singular, vt = np.linalg.svd(near - centre, full_matrices=False)
        normal = vt[2]
        along = normal[0] * rays[k, 0] + normal[1] * rays[k, 1] + normal[2] * rays[k, 2]
        if singular[1] < 1e-9 or singular[2] > 0.3 * singular[1] or abs(along) < 1e-6:
            continue  # a depth edge, a corner or a line of points: no one plane
        scale = (normal[0] * centre[0] + normal[1] * centre[1] + normal[2] * centre[2]) / along
        if scale <= 0 or not (near[:, 2].min() * 0.97 <= scale <= near[:, 2].max() * 1.03):
            continue
        points[k] = scale * rays[k]
        ok[k] = True
    return points, ok


def correspondences(photo: its.Photo, scan: tuple, rendered: tuple, window_px: float):
    """(points2D (M, 2) of the photo, points3D (M, 3) of the scan, the photo features' indices (M,))
    from a render's features (its.render_and_sift), matched with the photo's within `window_px`."""
    view, keypoints, descriptors = rendered
    pairs = its.match_near(photo.keypoints, photo.descriptors, keypoints, descriptors, window_px)
    if not len(pairs):
        return np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, int)
    xyz, _, spacing_m = scan
    points3D, lifted = lift_to_surface(view, xyz, keypoints[pairs[:, 1]], lift_window_px(view, photo.camera, spacing_m))
    return photo.keypoints[pairs[:, 0]][lifted], points3D, pairs[:, 0][lifted]


def lift_window_px(view: ScanView, camera, spacing_m: float) -> int:
    """The half window of scan points a feature is lifted from: about a point spacing, 2-5 px."""
    focal = float(camera.calibration_matrix()[0, 0])
    seen = np.isfinite(view.depth_m)
    depth = max(float(np.median(view.depth_m[seen])), 1e-6) if seen.any() else 1.0
    return int(np.clip(np.ceil(0.5 * focal * spacing_m / depth), 1, 4)) + 1


def _fit_in_window(photo: its.Photo, scan: tuple, rendered: tuple, window_px: float, options: dict):
    """(points2D, points3D, the fitted four fifths' mask, pose or None, its inliers among them)."""
    points2D, points3D, _ = correspondences(photo, scan, rendered, window_px)
    fit = np.arange(len(points2D)) % HELD_OUT_EVERY != 0
    fitted, inliers = its.pose_from_correspondences(points2D[fit], points3D[fit], photo.camera,
                                                    options["pnp_max_error_px"], options["min_inliers"])
    return points2D, points3D, fit, fitted, inliers


# A pose fitted against the scan, where it is taken over the similarity's, is fitted once more on the
# correspondences of several renders of the scan at that pose, each turned about the camera's centre by a
# fraction of a pixel: one render's features carry its rasterization's error, the same over much of the
# image. On ICL-NUIM (a photo moved 5 cm / 1 deg, two frames) one render left the photo up to 23 mm and
# 0.6 deg (median 1.1-1.9 mm; 19 starts) from where it ends posed from its registered pose; 8 renders,
# 0.9-1.8 mm and 0.02-0.05 deg at most (15 starts). The held-out features of the first render are kept out
# of every render's share: they stay evidence the pose was not fitted on. One render by default
# (register_lidar.image_pooled_renders): on the small scene's sparse scan a drone frame posed alone, a
# problem where rotation trades for translation, came out 25-35 mm or 80 mm off in two runs with 8.
POOLED_TURN_PX = 0.2


def _turns(camera, count: int) -> list[np.ndarray]:
    """`count` rotations of a camera about its centre, each moving its image by about POOLED_TURN_PX."""
    angle = POOLED_TURN_PX / float(camera.calibration_matrix()[0, 0])
    axes = np.random.default_rng(0).normal(size=(count, 3))
    return [Rotation.from_rotvec(angle * axis / np.linalg.norm(axis)).as_matrix() for axis in axes]


def _pooled_fit(photo: its.Photo, scan: tuple, pose: np.ndarray, window_px: float, options: dict, renders: int):
    """_fit_in_window's tuple for the render at `pose`, its pose fitted on the correspondences of
    `renders` renders around it; None where that fit finds no pose."""
    points2D, points3D, features = correspondences(photo, scan, its.render_and_sift(photo.camera, *scan, pose),
                                                   window_px)
    fit = np.arange(len(points2D)) % HELD_OUT_EVERY != 0
    pooled2D, pooled3D = [points2D[fit]], [points3D[fit]]
    for turn in _turns(photo.camera, renders - 1):
        turned = np.hstack([turn @ pose[:, :3], turn @ pose[:, 3:]])
        more2D, more3D, more = correspondences(photo, scan, its.render_and_sift(photo.camera, *scan, turned), window_px)
        kept = ~np.isin(more, features[~fit])
        pooled2D.append(more2D[kept])
        pooled3D.append(more3D[kept])
    threshold = options["pnp_max_error_px"]
    fitted, _ = its.pose_from_correspondences(np.vstack(pooled2D), np.vstack(pooled3D), photo.camera, threshold,
                                              options["min_inliers"])
    if fitted is None:
        return None
    inliers = its.reprojection_px(photo.camera, fitted, points2D[fit], points3D[fit]) <= threshold
    return points2D, points3D, fit, fitted, inliers


def pose_image(photo: its.Photo, scan: tuple, start: np.ndarray, options: dict,
               windows: tuple[float, ...] = (16.0, 8.0), start_is_fitted: bool = False) -> ImagePose:
    """One image against the scan, from `start` (its cam_from_lidar through the similarity, or a
    rough pose against the scan itself where `start_is_fitted`: the fitted pose is then taken)."""
    start = np.asarray(start, float)[:3]
    pose, fit_inliers, points2D, points3D = start, 0, np.zeros((0, 2)), np.zeros((0, 3))
    rendered, rendered_at = None, None
    queue, widened = list(windows), False
    while queue:
        window = queue.pop(0)
        if rendered is None or its.image_shift_px(photo.camera, rendered_at, pose, inlier3D) > its.REUSE_RENDER_PX:
            rendered, rendered_at = its.render_and_sift(photo.camera, *scan, pose), pose
        points2D, points3D, fit, fitted, inliers = _fit_in_window(photo, scan, rendered, window, options)
        if fitted is None and not widened and window < WIDE_WINDOW_PX:
            widened = True
            points2D, points3D, fit, fitted, inliers = _fit_in_window(photo, scan, rendered, WIDE_WINDOW_PX, options)
            queue.insert(0, window)  # then this window again, from the wide window's pose
            window = WIDE_WINDOW_PX
        if fitted is None:
            return not_posed(photo.name, f"{fit.sum()} correspondences with the scan rendered at its pose "
                             f"({window:g} px window), no pose with {options['min_inliers']} inliers",
                             len(points2D), status="no evidence")
        pose, fit_inliers = fitted, int(inliers.sum())
        inlier2D, inlier3D = points2D[fit][inliers], points3D[fit][inliers]
    held = np.arange(len(points2D)) % HELD_OUT_EVERY == 0
    if held.sum() < options["min_held_out"]:
        return not_posed(photo.name, f"{held.sum()} held-out correspondences (need {options['min_held_out']})",
                         len(points2D), status="no evidence")
    threshold = options["pnp_max_error_px"]
    fitted_errors, start_errors, significance = _judged(photo.camera, pose, start, points2D[held], points3D[held],
                                                        inlier2D, inlier3D)
    from_scan = start_is_fitted or (clearly_better(fitted_errors, start_errors, threshold)
                                    and significance > SIGNIFICANT_MOVE)
    renders = options.get("pooled_renders", 1)
    pooled = _pooled_fit(photo, scan, pose, windows[-1], options, renders) if from_scan and renders > 1 else None
    if pooled is not None and (~pooled[2]).sum() >= options["min_held_out"]:  # the pose taken: fitted on more renders
        points2D, points3D, fit, pose, inliers = pooled
        fit_inliers, held = int(inliers.sum()), ~fit
        inlier2D, inlier3D = points2D[fit][inliers], points3D[fit][inliers]
        fitted_errors, start_errors, significance = _judged(photo.camera, pose, start, points2D[held],
                                                            points3D[held], inlier2D, inlier3D)
    fit_share = fit_inliers / max(int((~held).sum()), 1)
    if not from_scan:
        pose, fitted_errors = start, start_errors  # the similarity's pose is as good
    agree = fitted_errors <= threshold
    moved_m = float(np.linalg.norm(camera_center(pose) - camera_center(start)))
    moved_deg = rotation_angle_deg(pose[:, :3], start[:, :3])
    reason = ""
    if agree.sum() < options["min_held_out"]:
        reason = f"{agree.sum()} of {held.sum()} held-out correspondences within {threshold:g} px of its pose"
    elif agree.mean() < 0.5 * fit_share:
        reason = (f"{agree.mean():.0%} of the held-out correspondences within {threshold:g} px of its pose, where "
                  f"{fit_share:.0%} of those it was fitted on are (a pose fitted to chance matches)")
    return ImagePose(photo.name, "unconfirmed" if reason else "confirmed", reason, pose.tolist(), len(points2D),
                     fit_inliers, int(held.sum()), _median(fitted_errors[agree]), _median(start_errors[start_errors <= threshold]),
                     moved_m, moved_deg, "scan" if from_scan else "similarity",
                     float(agree.mean()), float((start_errors <= threshold).mean()), significance,
                     evidence=Evidence(photo.camera, inlier2D, inlier3D, points2D[held], points3D[held]))


def _judged(camera, pose: np.ndarray, start: np.ndarray, held2D: np.ndarray, held3D: np.ndarray,
            inlier2D: np.ndarray, inlier3D: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """(the held-out correspondences' errors at `pose`, at `start`, the move's significance)."""
    return (its.reprojection_px(camera, pose, held2D, held3D), its.reprojection_px(camera, start, held2D, held3D),
            move_significance(camera, pose, start, inlier2D, inlier3D))


# A pose fitted alone is taken over the similarity's only where the move between them is far beyond
# its own uncertainty, in sigmas. The reprojection covariance is optimistic (the correspondences'
# errors are not independent: they come from one render): on the small scene the fitted poses that
# are 4-5 cm worse than the similarity's lie 2-16 sigmas from it; a photo moved 5 cm / 1 deg, 120.
SIGNIFICANT_MOVE = 20.0


def move_significance(camera, fitted: np.ndarray, start: np.ndarray, points2D: np.ndarray,
                      points3D: np.ndarray) -> float:
    """The distance from the fitted pose to `start` in the fitted pose's own standard deviations
    (Mahalanobis, from the reprojection Jacobian of its inliers). Far, narrow views of a flat scene
    leave a rotation traded for a translation almost free (a drone photo 18 m above a sparse scan:
    1-2 deg and decimetres at under a pixel): such a move is not significant however well it fits."""
    def residuals(params):
        turn = Rotation.from_rotvec(params[:3]).as_matrix()
        world_from_cam = turn @ fitted[:, :3].T
        pose = cam_from_world_matrix(world_from_cam, camera_center(fitted) + params[3:])
        points_cam = points3D @ pose[:, :3].T + pose[:, 3]
        return (camera.project(points_cam) - points2D).ravel()

    base = residuals(np.zeros(6))
    dof = max(len(base) - 6, 1)
    variance = max(float(base @ base) / dof, 1e-6)
    depth = float(np.median((points3D @ fitted[:, :3].T + fitted[:, 3])[:, 2]))
    steps = np.r_[np.full(3, 1e-5), np.full(3, 1e-5 * max(depth, 1e-3))]
    jacobian = np.stack([(residuals(np.eye(6)[k] * steps[k]) - base) / steps[k] for k in range(6)], axis=1)
    turn_back = Rotation.from_matrix(start[:, :3].T @ fitted[:, :3]).as_rotvec()  # start_wc = exp(w) fitted_wc
    move = np.r_[turn_back, camera_center(start) - camera_center(fitted)]
    return float(np.sqrt(max(move @ (jacobian.T @ jacobian) @ move / variance, 0.0)))


def _median(values: np.ndarray) -> float | None:
    return float(np.median(values)) if len(values) else None


def clearly_better(fitted_errors: np.ndarray, start_errors: np.ndarray, threshold_px: float) -> bool:
    """Whether the pose fitted against the scan explains the held-out correspondences clearly better
    than the similarity's (15 points more of them within the threshold): on a sparse scan's render
    the correspondences are only good to about 2 px, and a pose fitted on ~100 of them is then
    worse than the similarity fitted on the whole model (40 mm against 13 mm on the small scene),
    though both explain the held-out correspondences equally well."""
    return float((fitted_errors <= threshold_px).mean()) > float((start_errors <= threshold_px).mean()) + 0.15


def not_posed(name: str, reason: str, count: int, status: str = "unconfirmed") -> ImagePose:
    """An image with no pose: why, and how many correspondences there were."""
    return ImagePose(name, status, reason, None, count, 0, 0, None, None, None, None)


# A camera's intrinsics are refined against the scan only where the adjustment lowers its images'
# held-out correspondences' median error by this share, together: the SfM's intrinsics then
# contradict the scan (the large preset's three cameras, 0.1-0.5 % off: 42-56 %, and their images
# came 85 -> 18 mm from the truth); where they agree with it, the scan's correspondences are
# no better evidence than the SfM's (the small scene's: 2-18 %, and freed they got worse, 9 -> 15 mm)
MIN_INTRINSICS_GAIN = 0.3


def adjust_jointly(images: list[ImagePose], database_path, threshold_px: float,
                   free: frozenset = frozenset(), only_free: bool = False) -> dict:
    """The confirmed images' poses adjusted jointly (rdc.geometry.joint_adjustment), the intrinsics of
    the images named in `free` with them (one camera per set of equal intrinsics). A camera keeps its
    refined intrinsics where its images' held-out correspondences, all together, agree with them
    about as well as before and their median error is MIN_INTRINSICS_GAIN lower; else the
    adjustment is made again with that camera fixed. Then each image takes its adjusted pose where
    its own held-out correspondences agree about as well (within 0.5 px in median and 5 points in
    share: their own noise on ~50 correspondences); an image whose camera changed and that disagrees
    is no longer confirmed (its old pose was fitted with the old intrinsics). With `only_free`, only
    the images of the cameras refined are tried, the others keep their poses untried. The images are
    changed in place (`evidence.camera`: the refined one). Returns the adjustment's figures for the
    report, with `cameras` ({name: CameraModel at the matching size}) of the images whose
    intrinsics changed."""
    posed = {p.name: p for p in images if p.status == "confirmed" and p.evidence is not None}
    if len(posed) < 2:
        return {"images": len(posed), "skipped": "fewer than two confirmed images"}
    names = sorted(posed)
    cameras = {n: posed[n].evidence.camera for n in names}
    poses = {n: np.asarray(posed[n].cam_from_lidar, float) for n in names}
    with joint_adjustment.read_only(database_path) as database:  # one copy for both reads
        sizes = joint_adjustment.database_sizes(database, names)
        database_tracks = joint_adjustment.tracks_from_database(database, names)
    scale = {n: np.array([cameras[n].width / sizes[n][0], cameras[n].height / sizes[n][1]]) for n in sizes}
    tracks = [[(n, xy * scale[n]) for n, xy in track] for track in database_tracks]
    points, tracks = joint_adjustment.triangulate(tracks, cameras, poses)
    evidence = {n: posed[n].evidence for n in names}
    free_cameras = {cameras[n] for n in names if n in free}
    rejected = {}
    while True:
        adjusted, refined = joint_adjustment.adjust(cameras, poses, evidence, tracks, points, frozenset(free_cameras))
        refused = {camera: why for camera in free_cameras
                   if (why := _intrinsics_refused([posed[n] for n in names if cameras[n] == camera], adjusted,
                                                  refined, threshold_px))}
        rejected.update({_camera_label(c): why for c, why in refused.items()})
        free_cameras -= set(refused)
        if not refused or (only_free and not free_cameras):
            break
    tried = [n for n in names if cameras[n] in free_cameras] if only_free else names
    changed = {n: refined[n] for n in tried if cameras[n] in free_cameras and refined[n] != cameras[n]}
    for name in tried:
        _take_if_as_good(posed[name], adjusted[name], refined[name], threshold_px, name in changed)
    taken = [posed[n] for n in names if posed[n].adjusted]
    return {"images": len(names), "tracks": len(tracks), "observations": int(sum(len(t) for t in tracks)),
            "tried": len(tried), "taken": len(taken),
            "moved_m_median": _median(np.array([p.adjustment_moved_m for p in taken])),
            "moved_deg_median": _median(np.array([p.adjustment_moved_deg for p in taken])),
            "held_out_error_px_median": _median(np.array([p.held_out_error_px for p in taken])),
            "unadjusted_error_px_median": _median(np.array([p.unadjusted_error_px for p in taken])),
            "intrinsics_refined": sorted({_camera_label(cameras[n]) for n in changed}),
            "intrinsics_kept": rejected,
            "cameras": {n: camera for n, camera in changed.items() if posed[n].status == "confirmed"}}


def _camera_label(camera) -> str:
    return f"{camera.model} {camera.width}x{camera.height} f={camera.params[0]:.1f}"


def _agreement(errors: list[np.ndarray], threshold_px: float) -> tuple[float, float | None]:
    """(share within the threshold, median of those) over the images' held-out errors together."""
    every = np.concatenate(errors) if errors else np.zeros(0)
    return float((every <= threshold_px).mean()) if len(every) else 0.0, _median(every[every <= threshold_px])


def _intrinsics_refused(images: list[ImagePose], adjusted: dict, refined: dict, threshold_px: float) -> str:
    """Why a camera's refined intrinsics are not taken ("" where they are)."""
    before = [joint_adjustment.held_out_errors(p.evidence, np.asarray(p.cam_from_lidar)) for p in images]
    after = [joint_adjustment.held_out_errors(replace(p.evidence, camera=refined[p.name]), adjusted[p.name])
             for p in images]
    (share_before, median_before), (share_after, median_after) = (_agreement(e, threshold_px) for e in (before, after))
    figures = (f"{share_after:.0%} of its {len(images)} images' held-out correspondences within {threshold_px:g} px, "
               f"median {median_after or float('nan'):.2f} px, against {share_before:.0%}, "
               f"{median_before or float('nan'):.2f} px")
    if median_after is None or median_before is None or share_after < share_before - 0.05:
        return f"they agree worse with its refined intrinsics ({figures})"
    if median_after > (1 - MIN_INTRINSICS_GAIN) * median_before:
        return f"the scan does not contradict its intrinsics: refined, {figures}"
    return ""


def _take_if_as_good(image: ImagePose, adjusted: np.ndarray, camera, threshold_px: float,
                     camera_changed: bool) -> None:
    pose = np.asarray(image.cam_from_lidar, float)
    before = joint_adjustment.held_out_errors(image.evidence, pose)
    after = joint_adjustment.held_out_errors(replace(image.evidence, camera=camera), adjusted)
    agree_before, agree_after = float((before <= threshold_px).mean()), float((after <= threshold_px).mean())
    median_before = _median(before[before <= threshold_px])
    median_after = _median(after[after <= threshold_px])
    image.unadjusted_error_px = median_before
    image.adjustment_moved_m = float(np.linalg.norm(camera_center(adjusted) - camera_center(pose)))
    image.adjustment_moved_deg = rotation_angle_deg(adjusted[:, :3], pose[:, :3])
    worse = (median_after is None or agree_after < agree_before - 0.05
             or (median_before is not None and median_after > median_before + 0.5))
    image.adjusted = not worse
    if worse:
        image.adjustment = (f"not taken: its held-out correspondences agree worse with it ({agree_after:.0%} within "
                            f"{threshold_px:g} px, median {median_after or float('nan'):.2f} px, against "
                            f"{agree_before:.0%}, {median_before or float('nan'):.2f} px)")
        if camera_changed:
            image.status = "unconfirmed"
            image.reason = (f"{image.adjustment.removeprefix('not taken: ')} after its camera's intrinsics were "
                            "refined: its pose, fitted with the old ones, no longer holds")
        return
    image.adjustment = "taken" + (" (with its camera's refined intrinsics)" if camera_changed else "")
    image.cam_from_lidar = adjusted[:3].tolist()
    image.held_out_error_px, image.held_out_agree = median_after, agree_after
    image.evidence = replace(image.evidence, camera=camera)


def summary(poses: list[ImagePose]) -> dict:
    """Counts and medians over the images, and the unconfirmed images by name."""
    confirmed = [p for p in poses if p.status == "confirmed"]
    median = lambda values: float(np.median(values)) if values else None  # noqa: E731
    return {"images": len(poses), "confirmed": len(confirmed),
            "no_evidence": sum(p.status == "no evidence" for p in poses),
            "posed_from_the_scan": sum(p.pose_from == "scan" for p in confirmed),
            "held_out_error_px_median": median([p.held_out_error_px for p in confirmed]),
            "start_error_px_median": median([p.start_error_px for p in confirmed if p.start_error_px is not None]),
            "moved_m_median": median([p.moved_m for p in confirmed if p.pose_from == "scan"]),
            "moved_deg_median": median([p.moved_deg for p in confirmed if p.pose_from == "scan"]),
            "sfm_contradicted": contradicted(confirmed),
            "adjusted_jointly": sum(bool(p.adjusted) for p in confirmed),
            "unconfirmed": {p.name: p.reason for p in poses if p.status == "unconfirmed"},
            "without_evidence": {p.name: p.reason for p in poses if p.status == "no evidence"}}


def image_options(section: dict) -> dict:
    """The posing and judging options of register_lidar's config section."""
    return {"pnp_max_error_px": section["pnp_max_error_px"], "min_inliers": section["verify_min_inliers"],
            "max_error_px": section["verify_max_error_px"], "min_photos": section["verify_min_photos"],
            "min_share": section["verify_min_share"], "min_held_out": section["image_min_held_out"],
            "pooled_renders": section["image_pooled_renders"]}


def refit_to_images(cam_from_model: dict, images: list[ImagePose], transform: np.ndarray) -> np.ndarray:
    """lidar_from_model that best takes the confirmed images' model poses (`cam_from_model`, by name)
    onto their poses against the scan: what places the rest (the SfM points for the occlusion mesh,
    the videos' frames); `transform` where no similarity fits."""
    confirmed = [p for p in images if p.status == "confirmed"]
    sim = its.similarity_between_poses([cam_from_model[p.name] for p in confirmed],
                                       [np.asarray(p.cam_from_lidar) for p in confirmed])
    return transform if sim is None else sim.matrix()


def verdict_of_images(summary: dict, options: dict) -> dict:
    """The run-level verdict where the images posed on their own are all the evidence (no model)."""
    carried = carry_a_weak_similarity(summary, options)
    needed = images_needed(summary["images"], options)
    return {"status": "strong" if carried else "weak", "photos_checked": summary["images"],
            "photos_confirmed": summary["confirmed"], "median_error_px": summary["held_out_error_px_median"],
            "reasons": [] if carried else [f"{summary['confirmed']} of {summary['images']} photos confirmed against "
                                           f"the scan on their own (need {needed})"]}


def carry_a_weak_similarity(summary: dict, options: dict) -> bool:
    """Whether the images confirmed on their own are enough to go on when the similarity is weak."""
    return summary["confirmed"] >= images_needed(summary["images"], options)


def images_needed(count: int, options: dict) -> int:
    """How many of `count` images must be confirmed on their own to carry a weak similarity."""
    return max(options["min_photos"], int(np.ceil(options["min_share"] * count)))


def contradicted(confirmed: list[ImagePose]) -> bool:
    """Whether the scan contradicts the SfM model: at least three, and half, of the confirmed images
    are posed clearly better by the scan than where the model (through the similarity) puts them."""
    from_scan = sum(p.pose_from == "scan" for p in confirmed)
    return from_scan >= max(3, len(confirmed) / 2)


def scan_state(xyz: np.ndarray, rgb: np.ndarray, spacing_m: float) -> tuple:
    """An executor setup's state: the scan every image is posed against."""
    return xyz, rgb, spacing_m


def pose_image_unit(scan: tuple, unit: tuple) -> ImagePose:
    """An executor unit: (image path, name, CameraModel, cam_from_model, start cam_from_lidar, options,
    its Photo with features or None)."""
    path, name, camera, cam_from_model, start, options, photo = unit
    try:
        photo = photo or its.load_photo(path, name, camera, cam_from_model)
    except OSError as error:
        return not_posed(name, str(error), 0)
    return pose_image(photo, scan, np.asarray(start, float)[:3], options)  # a pose holds at any image size
