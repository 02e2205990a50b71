"""Every confirmed image adjusted jointly against the scan and the other images, after each was posed
on its own (rdc.geometry.image_poses): the registration is then no longer one rigid similarity.

One robust bundle adjustment (COLMAP's) over two kinds of evidence: the tracks
between the images (the SfM's verified feature matches, triangulated at the images' current poses,
points free) and each image's correspondences with the scan (the scan points fixed), those the image
was posed on. The tracks hold the images together to the SfM's precision (under a pixel); the scan
holds the whole in place. The intrinsics of the cameras named free (those the user did not fix) are
adjusted too: the SfM's own are off by a few tenths of a percent, which a pose alone can only
follow by moving along its axis (decimetres from a drone). Each image's held-out correspondences,
which neither its posing nor this adjustment saw, judge the adjusted pose against the one it had.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from rdc.geometry.camera import CameraModel
from rdc.geometry.image_to_scan import reprojection_px

LOSS_SCALE_PX = 3.0
MAX_TRACK_ERROR_PX = 3.0  # a triangulated track's observations kept within this of its point
MIN_TRACK_ANGLE_DEG = 0.5  # a track seen along nearly one ray only constrains the rotation: kept above this
WITNESS_ID = 2**30  # image and camera id of the fixed witness (see _witness)


@dataclass
class Evidence:
    """An image's correspondences with the scan, at its matching size (rdc.geometry.image_to_scan)."""
    camera: CameraModel  # at the matching size
    fit2D: np.ndarray  # (M, 2) the PnP inliers it was posed on
    fit3D: np.ndarray  # (M, 3) their scan points
    held2D: np.ndarray  # (K, 2) held out: never fitted
    held3D: np.ndarray


@contextlib.contextmanager
def read_only(database_path):
    """The SfM's database opened on a copy: COLMAP's open writes to the file (its schema), even to
    read it, and the database is the sfm step's output (changed, every step after it would rerun)."""
    with tempfile.TemporaryDirectory(prefix="rdc-database-") as folder:
        copy = Path(folder) / "database.db"
        shutil.copyfile(database_path, copy)
        database = pycolmap.Database.open(str(copy))
        try:
            yield database
        finally:
            database.close()


def tracks_from_database(database, names: list[str]) -> list[list[tuple[str, np.ndarray]]]:
    """The tracks between `names` that the SfM's database (open: read_only) holds: verified matches
    joined across image pairs ([(name, xy at the database camera's size)] per track); a track that
    meets one image twice is dropped (a chain of wrong matches)."""
    images = {image.image_id: image for image in database.read_all_images() if image.name in set(names)}
    keypoints = {i: np.asarray(database.read_keypoints(i))[:, :2] for i in images}
    pair_ids, geometries = database.read_two_view_geometries()
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def root(node):
        while parent.setdefault(node, node) != node:
            parent[node] = parent[parent[node]]
            node = parent[node]
        return node

    for pair_id, geometry in sorted(zip(pair_ids, geometries), key=lambda pg: pg[0]):
        first, second = pycolmap.pair_id_to_image_pair(pair_id)
        if first not in images or second not in images:
            continue
        for a, b in np.asarray(geometry.inlier_matches).reshape(-1, 2):
            ra, rb = root((first, int(a))), root((second, int(b)))
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    members: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in sorted(parent):
        members.setdefault(root(node), []).append(node)
    tracks = []
    for nodes in members.values():
        seen = [image_id for image_id, _ in nodes]
        if len(nodes) >= 2 and len(set(seen)) == len(seen):
            tracks.append([(images[i].name, keypoints[i][k]) for i, k in nodes])
    return tracks


def database_sizes(database, names: list[str]) -> dict[str, tuple[int, int]]:
    """{name: (width, height)} of each image's camera in the SfM's database (open: read_only; its
    keypoints' frame)."""
    sizes = {}
    for image in database.read_all_images():
        if image.name in set(names):
            camera = database.read_camera(image.camera_id)
            sizes[image.name] = (camera.width, camera.height)
    return sizes


def triangulate(tracks: list, cameras: dict, poses: dict) -> tuple[np.ndarray, list]:
    """(points (T, 3), tracks kept): each track's point nearest its rays (the images' current poses),
    its worst observation dropped while beyond MAX_TRACK_ERROR_PX (twice at most), the rest within it,
    seen from rays MIN_TRACK_ANGLE_DEG apart."""
    if not tracks:
        return np.zeros((0, 3)), []
    owner = np.concatenate([np.full(len(track), k) for k, track in enumerate(tracks)])
    observations = [obs for track in tracks for obs in track]
    centres, rays = _rays(observations, cameras, poses)
    active = np.ones(len(observations), bool)
    for _ in range(3):
        points = _nearest_to_rays(centres, rays, owner, active, len(tracks))
        errors = _reprojection_errors(observations, points[owner], cameras, poses)
        bad = active & (errors > MAX_TRACK_ERROR_PX)
        if not bad.any():
            break
        worst = np.full(len(tracks), -1.0)
        np.maximum.at(worst, owner[bad], errors[bad])
        active &= ~(bad & (errors >= worst[owner]))
    active &= errors <= MAX_TRACK_ERROR_PX
    kept_tracks, kept_points = [], []
    for k in range(len(tracks)):
        rows = np.flatnonzero((owner == k) & active)
        if len(rows) < 2 or not np.isfinite(points[k]).all():
            continue
        directions = points[k] - centres[rows]
        directions /= np.linalg.norm(directions, axis=1, keepdims=True)
        widest = np.degrees(np.arccos(np.clip((directions @ directions.T).min(), -1, 1)))
        if widest >= MIN_TRACK_ANGLE_DEG:
            kept_tracks.append([observations[r] for r in rows])
            kept_points.append(points[k])
    return np.array(kept_points).reshape(-1, 3), kept_tracks


def _nearest_to_rays(centres, rays, owner, active, count) -> np.ndarray:
    """Each track's point nearest (least squares) to its active rays; NaN where they are parallel."""
    projector = np.eye(3) - rays[:, :, None] * rays[:, None, :]  # onto the plane across each ray
    projector[~active] = 0.0
    normal, right = np.zeros((count, 3, 3)), np.zeros((count, 3))
    np.add.at(normal, owner, projector)
    np.add.at(right, owner, np.einsum("nij,nj->ni", projector, centres))
    solvable = np.linalg.cond(normal) < 1e8
    points = np.full((count, 3), np.nan)
    points[solvable] = np.linalg.solve(normal[solvable], right[solvable][:, :, None])[:, :, 0]
    return points


def _rows_by_name(observations) -> dict[str, np.ndarray]:
    by_name: dict[str, list[int]] = {}
    for k, (name, _) in enumerate(observations):
        by_name.setdefault(name, []).append(k)
    return {name: np.array(rows) for name, rows in by_name.items()}


def _rays(observations, cameras: dict, poses: dict) -> tuple[np.ndarray, np.ndarray]:
    centres, rays = np.zeros((len(observations), 3)), np.zeros((len(observations), 3))
    for name, rows in _rows_by_name(observations).items():
        pose = poses[name]
        xy = np.array([observations[r][1] for r in rows], float)
        normalized = np.asarray(cameras[name].to_pycolmap().cam_from_img(xy))
        directions = np.c_[normalized, np.ones(len(rows))] @ pose[:, :3]  # lidar_from_cam rotation applied
        rays[rows] = directions / np.linalg.norm(directions, axis=1, keepdims=True)
        centres[rows] = -pose[:, :3].T @ pose[:, 3]
    return centres, rays


def _reprojection_errors(observations, points: np.ndarray, cameras: dict, poses: dict) -> np.ndarray:
    errors = np.full(len(observations), np.inf)
    for name, rows in _rows_by_name(observations).items():
        xy = np.array([observations[r][1] for r in rows], float)
        errors[rows] = reprojection_px(cameras[name], poses[name], xy, points[rows])
    return errors


def adjust(cameras: dict, poses: dict, evidence: dict, tracks: list, points: np.ndarray,
           free: frozenset = frozenset()) -> tuple[dict, dict]:
    """({name: cam_from_lidar 3x4}, {name: CameraModel}) after one bundle adjustment of the images'
    poses and the tracks' points, the scan's correspondences (`evidence[name].fit2D/fit3D`) fixed;
    the intrinsics of the cameras in `free` (CameraModels, shared by every image that has one)
    adjusted, the others fixed. `cameras`, `poses`, `tracks` ([(name, xy)] at the images' matching
    size) as triangulate's."""
    names = sorted(poses)
    reconstruction, config = pycolmap.Reconstruction(), pycolmap.BundleAdjustmentConfig()
    keypoints, scan_rows, scan_xyz = _keypoints(names, tracks, evidence)
    image_ids = _add_images(reconstruction, config, names, cameras, poses, keypoints, free)
    counters = {name: 0 for name in names}
    for point, track in zip(points, tracks):
        colmap_track = pycolmap.Track()
        for name, _ in track:
            colmap_track.add_element(image_ids[name], counters[name])
            counters[name] += 1
        config.add_variable_point(reconstruction.add_point3D(np.asarray(point, float), colmap_track))
    witness = _witness(reconstruction, config, scan_xyz)
    for k, ((name, row), xyz) in enumerate(zip(scan_rows, scan_xyz)):
        colmap_track = pycolmap.Track()
        colmap_track.add_element(image_ids[name], row)
        colmap_track.add_element(witness, k)
        config.add_constant_point(reconstruction.add_point3D(xyz, colmap_track))
    options = pycolmap.BundleAdjustmentOptions()
    options.print_summary = False
    # a camera set constant in the config keeps all of its intrinsics whatever these say
    options.refine_focal_length = options.refine_principal_point = options.refine_extra_params = True
    options.ceres.loss_function_type = pycolmap.LossFunctionType.CAUCHY
    options.ceres.loss_function_scale = LOSS_SCALE_PX
    options.ceres.solver_options.num_threads = 1  # the same poses every run (see rdc.geometry.refine)
    pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()
    images = {name: reconstruction.image(image_ids[name]) for name in names}
    return ({name: np.asarray(image.cam_from_world().matrix()) for name, image in images.items()},
            {name: CameraModel.from_pycolmap(reconstruction.camera(image.camera_id)) for name, image in images.items()})


def _keypoints(names: list, tracks: list, evidence: dict) -> tuple[dict, list, np.ndarray]:
    """({name: (K, 2) keypoints: its track observations in track order, then its scan
    correspondences}, [(name, keypoint row)] of each scan correspondence, their scan points)."""
    rows: dict[str, list] = {name: [] for name in names}
    for track in tracks:
        for name, xy in track:
            rows[name].append(np.asarray(xy, float))
    scan_rows, scan_xyz = [], []
    for name in names:
        scan_rows.extend((name, len(rows[name]) + k) for k in range(len(evidence[name].fit3D)))
        rows[name].extend(np.asarray(evidence[name].fit2D, float))
        scan_xyz.append(np.asarray(evidence[name].fit3D, float).reshape(-1, 3))
    keypoints = {name: np.array(rows[name], float).reshape(-1, 2) for name in names}
    return keypoints, scan_rows, np.concatenate(scan_xyz) if scan_xyz else np.zeros((0, 3))


def _add_images(reconstruction, config, names: list, cameras: dict, poses: dict, keypoints: dict,
                free: frozenset = frozenset()) -> dict:
    """{name: image id}: each image with its keypoints at its pose, its camera's intrinsics fixed
    unless the camera is in `free`."""
    camera_ids: dict[CameraModel, int] = {}
    image_ids = {}
    for image_id, name in enumerate(names, start=1):
        camera = cameras[name]
        if camera not in camera_ids:
            colmap_camera = camera.to_pycolmap()
            colmap_camera.camera_id = len(camera_ids) + 1
            reconstruction.add_camera_with_trivial_rig(colmap_camera)
            camera_ids[camera] = colmap_camera.camera_id
            if camera not in free:
                config.set_constant_cam_intrinsics(colmap_camera.camera_id)
        image = pycolmap.Image(name=name, keypoints=keypoints[name], camera_id=camera_ids[camera], image_id=image_id)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(poses[name], float)[:3]))
        config.add_image(image_id)
        image_ids[name] = image_id
    return image_ids


def _witness(reconstruction: pycolmap.Reconstruction, config: pycolmap.BundleAdjustmentConfig,
             xyz: np.ndarray) -> int:
    """A fixed image far away that sees every fixed scan point exactly where it projects: COLMAP's
    adjustment wants two observations per point, and this one's residual is zero with every one of its
    parameters constant, so it weighs nothing."""
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=1, height=1, params=[1.0, 0.0, 0.0], camera_id=WITNESS_ID)
    reconstruction.add_camera_with_trivial_rig(camera)
    config.set_constant_cam_intrinsics(WITNESS_ID)
    centre = xyz.mean(axis=0) if len(xyz) else np.zeros(3)
    far = 1e3 * max(float(np.ptp(xyz, axis=0).max()) if len(xyz) else 1.0, 1.0)
    pose = np.c_[np.eye(3), np.array([0.0, 0.0, far]) - centre]
    in_camera = xyz @ pose[:, :3].T + pose[:, 3]
    keypoints = in_camera[:, :2] / in_camera[:, 2:]
    image = pycolmap.Image(name="witness", keypoints=keypoints.reshape(-1, 2), camera_id=WITNESS_ID,
                           image_id=WITNESS_ID)
    reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(pose))
    config.add_image(WITNESS_ID)
    config.set_constant_rig_from_world_pose(reconstruction.image(WITNESS_ID).frame_id)
    return WITNESS_ID


def held_out_errors(evidence: Evidence, cam_from_lidar: np.ndarray) -> np.ndarray:
    """Each held-out correspondence's reprojection error (px) under a pose (inf behind the camera)."""
    return reprojection_px(evidence.camera, cam_from_lidar, evidence.held2D, evidence.held3D)
