"""Every image posed against the scan on its own (rdc.geometry.image_poses), and the poses the later
steps take from it (rdc.io.scan_poses)."""

import json
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml
from scipy.spatial.transform import Rotation

from rdc.geometry import image_poses
from rdc.geometry.camera import CameraModel
from rdc.geometry.poses import cam_from_world_matrix, camera_center, rotation_angle_deg
from rdc.io.pointcloud import read_point_cloud
from rdc.io.poses import read_poses_txt
from rdc.io.scan_poses import ScanPoses

OPTIONS = {"pnp_max_error_px": 3.0, "min_inliers": 20, "max_error_px": 3.0, "min_photos": 3, "min_share": 0.5,
           "min_held_out": 5}


def _write_registration(folder: Path, images: dict) -> Path:
    folder.mkdir(parents=True)
    np.savetxt(folder / "lidar_from_model.txt", np.eye(4))
    (folder / "image_poses.json").write_text(json.dumps({"images": images}))
    return folder


def _entry(status, pose):
    return {"status": status, "cam_from_lidar": None if pose is None else np.asarray(pose).tolist()}


def test_video_frames_follow_the_confirmed_frames_of_their_video(tmp_path):
    """Frames 0 and 10 confirmed 1 cm and 3 cm east of where the similarity put them (the same
    orientation): frame 5 moves 2 cm, frame 12 (after the last) 3 cm, the unconfirmed frame 4 like
    its neighbours; a photo checked and not confirmed has no pose, one never checked the similarity's."""
    level = np.diag([1.0, -1.0, -1.0])  # a camera looking down
    start = {k: cam_from_world_matrix(level, [0.5 * k, 0.0, 10.0]) for k in range(13)}
    moved = {k: cam_from_world_matrix(level, [0.5 * k + shift, 0.0, 10.0]) for k, shift in ((0, 0.01), (10, 0.03))}
    names = [f"videos/v/frames/{k:06d}.jpg" for k in range(13)]
    registration = _write_registration(tmp_path / "registration", {
        names[0]: _entry("confirmed", moved[0]), names[10]: _entry("confirmed", moved[10]),
        names[4]: _entry("unconfirmed", None), "pictures/p/a.jpg": _entry("unconfirmed", None)})
    poses = ScanPoses(registration)
    video = poses.video(names, [start[k] for k in range(13)])
    shifts = [camera_center(video[k])[0] - 0.5 * k for k in range(13)]
    assert shifts[5] == pytest.approx(0.02, abs=1e-9) and shifts[12] == pytest.approx(0.03, abs=1e-9)
    assert shifts[4] == pytest.approx(0.018, abs=1e-9) and shifts[0] == pytest.approx(0.01, abs=1e-9)
    assert all(rotation_angle_deg(video[k][:, :3], level.T) < 1e-6 for k in range(13))
    assert poses.photo("pictures/p/a.jpg", start[0]) is None
    np.testing.assert_allclose(poses.photo("pictures/p/b.jpg", start[3]), start[3])
    assert poses.unconfirmed() == ["pictures/p/a.jpg", names[4]]


def test_a_camera_refined_against_the_scan_is_every_frame_of_its_sequence(tmp_path):
    """A video frame whose intrinsics register_lidar refined gives them to every frame of its video
    that has the same camera model and size (the frames between the SfM's), not to another video's
    nor to an unconfirmed image's sequence; render_depth, render_flow and export read them here."""
    from rdc.steps.render_depth import _frames

    model = CameraModel("OPENCV", 640, 480, (480.0, 480.0, 320.0, 240.0, 0.0, 0.0, 0.0, 0.0))
    refined = CameraModel("OPENCV", 640, 480, (481.0, 482.0, 318.0, 243.0, -0.08, 0.01, 0.0, 0.0))
    entry = {**_entry("confirmed", np.eye(4)[:3]), "refined_camera": refined.to_dict()}
    registration = _write_registration(tmp_path / "registration", {
        "videos/street/frames/000010.jpg": entry,
        "videos/other/frames/000010.jpg": _entry("confirmed", np.eye(4)[:3]),
        "pictures/p/a.jpg": {**_entry("unconfirmed", None), "refined_camera": refined.to_dict()}})
    poses = ScanPoses(registration)
    assert poses.camera("videos/street/frames/000011.jpg", model) == refined
    assert poses.camera("videos/other/frames/000011.jpg", model) == model
    assert poses.camera("pictures/p/b.jpg", model) == model
    assert poses.camera("videos/street/frames/000011.jpg", CameraModel("PINHOLE", 320, 240, (240.0, 240.0, 160.0, 120.0))) \
        .model == "PINHOLE"
    reconstruction = pycolmap.Reconstruction()
    reconstruction.add_camera_with_trivial_rig(pycolmap.Camera(model="OPENCV", width=640, height=480,
                                                               params=list(model.params), camera_id=1))
    image = pycolmap.Image(name="videos/street/frames/000011.jpg", camera_id=1, image_id=1)
    reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d())
    frames = _frames(reconstruction, {image.name: np.eye(4)[:3]}, None, poses.camera)
    assert frames[0][0] == "000011" and frames[0][1] == refined


def test_a_rotation_correction_is_interpolated_along_the_video(tmp_path):
    """Frame 0 confirmed as the similarity put it, frame 8 turned 2 deg about the vertical: frame 4
    turns 1 deg and keeps its centre."""
    level = np.diag([1.0, -1.0, -1.0])
    start = [cam_from_world_matrix(level, [k, 0.0, 10.0]) for k in range(9)]
    turn = Rotation.from_euler("z", 2, degrees=True).as_matrix()
    names = [f"videos/v/frames/{k:06d}.jpg" for k in range(9)]
    registration = _write_registration(tmp_path / "registration", {
        names[0]: _entry("confirmed", start[0]),
        names[8]: _entry("confirmed", cam_from_world_matrix(turn @ level, [8, 0.0, 10.0]))})
    video = ScanPoses(registration).video(names, start)
    assert rotation_angle_deg(video[4][:, :3], start[4][:, :3]) == pytest.approx(1.0, abs=1e-6)
    np.testing.assert_allclose(camera_center(video[4]), [4, 0, 10], atol=1e-9)


@pytest.fixture(scope="module")
def small_scan_photo(synth_small, synth_small_registered):
    """A photo of the small scene, its true cam_from_lidar and the scan (xyz, colour, spacing)."""
    ws = Path(synth_small_registered["workspace"])
    names = (synth_small / "truth" / "dslr" / "frames.txt").read_text().split()
    truth = dict(zip(names, read_poses_txt(synth_small / "truth" / "dslr" / "cam_from_world.txt")))
    geo = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())
    scene_from_local = np.loadtxt(ws / "centroid.txt") - np.array(geo["origin_m"])  # local + this = scene
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    image = next(model.image(i) for i in sorted(model.reg_image_ids()) if model.image(i).name.startswith("pictures/"))
    name = Path(image.name).stem
    true_pose = truth[name].copy()
    true_pose[:, 3] += true_pose[:, :3] @ scene_from_local
    cloud = read_point_cloud(ws / "lidar" / "cloud.ply")
    spacing = json.loads((ws / "lidar" / "summary.json").read_text())["median_spacing_m"]
    return ws / image.name, CameraModel.from_pycolmap(image.camera), true_pose, (cloud.xyz, cloud.rgb, spacing)


def test_a_photo_of_another_place_is_not_confirmed(small_scan_photo, shared_data, tmp_path):
    """A real photo of another building, where the small scene's photo was: no pose against the scan."""
    path, camera, true_pose, scan = small_scan_photo
    other = cv2.imread(str(shared_data / "entry-p10" / "images" / "0004.jpg"))
    foreign = tmp_path / path.name
    cv2.imwrite(str(foreign), cv2.resize(other, (camera.width, camera.height), interpolation=cv2.INTER_AREA))
    posed = image_poses.pose_image_unit(scan, (foreign, "pictures/dslr/foreign.jpg", camera, true_pose, true_pose,
                                               OPTIONS, None))
    assert posed.status != "confirmed" and posed.reason
    registration = _write_registration(tmp_path / "registration", {"pictures/dslr/foreign.jpg": posed.as_dict()})
    assert ScanPoses(registration).photo("pictures/dslr/foreign.jpg", true_pose) is None  # no ground truth


def test_a_failed_global_search_says_what_it_tried(tmp_path):
    """No photo matches the scan at any hypothesis (here: no photo at all): the search raises with
    every hypothesis it judged, which register_lidar writes to registration.rejected/search.json."""
    from rdc.config import SCHEMA
    from rdc.geometry.cloud_ops import to_open3d
    from rdc.geometry.global_search import SearchFailed, global_registration
    from rdc.io.registration_files import json_default, write_failed_search

    rng = np.random.default_rng(0)
    xyz = np.concatenate([rng.uniform([-10, -10, 0], [10, 10, 0.1], (3000, 3)),
                          rng.uniform([-3, -3, 0], [3, 3, 4], (1000, 3))])
    target = to_open3d(xyz)
    target.estimate_normals()
    section = {key: option.default for key, option in SCHEMA["register_lidar"].items()}
    with pytest.raises(SearchFailed) as failure:
        global_registration(xyz[::7] * 0.5, [np.array([0, 0, 1.0])], target, section, 0.3, {},
                            (xyz, np.full_like(xyz, 0.5), 0.3), OPTIONS)
    tried = json.loads(json.dumps(failure.value.tried, default=json_default))
    assert tried["photos"] == [] and len(tried["hypotheses"]) == section["global_hypotheses"]
    assert all(len(h["matrix"]) == 4 and h["photos_posed"] == 0 for h in tried["hypotheses"])
    assert "no photo matches the scan" in str(failure.value)
    rejected = tmp_path / "registration.rejected"  # an earlier weak run's reports there go
    (rejected / "overlays").mkdir(parents=True)
    (rejected / "overlays" / "image_0.jpg").write_bytes(b"old")
    path = write_failed_search(rejected, failure.value.tried)
    assert path == rejected / "search.json" and json.loads(path.read_text())["photos"] == []
    assert not (rejected / "overlays").exists()


def test_the_weak_video_frames_are_the_flagged_and_their_neighbours():
    from rdc.io.registration_files import near

    flags = np.zeros(12, bool)
    flags[[0, 6]] = True
    assert np.flatnonzero(near(flags, 2)).tolist() == [0, 1, 2, 4, 5, 6, 7, 8]
    assert np.flatnonzero(near(flags, 0)).tolist() == [0, 6]


def test_without_a_model_a_photo_of_another_place_gets_no_pose(small_scan_photo, synth_small, shared_data,
                                                                tmp_path):
    """The path without an SfM model (rdc.geometry.scan_views: the photo matched against candidate views
    of the scan, PnP on the best, then confirmed against the scan rendered at that pose): from the same
    two views, 60 cm and 5 deg off, the small scene's own photo is confirmed within 10 cm of its true
    pose, while a real photo of another building in its place is not, says why, and gets no ground truth.
    The camera is the known one (the path poses only photos whose intrinsics are given), not the SfM's.
    A drone photo 16 m away at 640 px (a pixel is 3 cm there) posed alone against this sparse scan:
    measured 73 mm off with the true intrinsics, 54 mm with the SfM's (lean mapping), under 50 before."""
    from rdc.geometry import scan_views
    from rdc.io.cameras import read_camera_yaml

    path, _, true_pose, scan = small_scan_photo
    camera = read_camera_yaml(synth_small / "truth" / "dslr" / "camera.yaml")
    near = []
    for shift, axis in (([0.6, 0.0, 0.0], [0, 1.0, 0]), ([0.0, -0.6, 0.0], [1.0, 0, 0])):
        turn = Rotation.from_rotvec(np.radians(5.0) * np.array(axis)).as_matrix()
        near.append((cam_from_world_matrix(true_pose[:, :3].T @ turn, camera_center(true_pose) + shift), "near"))
    state = scan_views.views_state(scan, scan_views.render_views(scan, camera, near))
    own, _ = scan_views.pose_photo_unit(state, (path, "pictures/dslr/own.jpg", camera, OPTIONS, None))
    assert own.status == "confirmed"
    assert np.linalg.norm(camera_center(np.asarray(own.cam_from_lidar)) - camera_center(true_pose)) < 0.1
    other = cv2.imread(str(shared_data / "entry-p10" / "images" / "0004.jpg"))
    foreign = tmp_path / path.name
    cv2.imwrite(str(foreign), cv2.resize(other, (camera.width, camera.height), interpolation=cv2.INTER_AREA))
    posed, tried = scan_views.pose_photo_unit(state, (foreign, "pictures/dslr/foreign.jpg", camera, OPTIONS, None))
    assert posed.status != "confirmed" and posed.reason and tried["views"] == 2
    print(f"\nwithout a model: own photo {own.status}, "
          f"{1000 * np.linalg.norm(camera_center(np.asarray(own.cam_from_lidar)) - camera_center(true_pose)):.1f} mm "
          f"off; another place: {posed.status} ({posed.reason}; tried {tried['tried']})")
    registration = _write_registration(tmp_path / "registration", {"pictures/dslr/foreign.jpg": posed.as_dict()})
    assert ScanPoses(registration).photo("pictures/dslr/foreign.jpg", true_pose) is None  # no ground truth


def test_a_feature_is_lifted_onto_the_plane_of_the_scan_points_around_it():
    """A tilted plane's points, and a ledge 1.5 m above its middle, rendered from 6 m: each pixel's
    lifted point lies on the plane or on the ledge (within their 1 mm of noise) and on the pixel's ray."""
    from rdc.geometry.poses import look_at
    from rdc.geometry.scan_view import render_scan

    rng = np.random.default_rng(4)
    u, v = rng.uniform(-3, 3, (2, 120_000))
    plane = np.c_[u, v, 0.3 * u - 0.2 * v + rng.normal(0, 0.001, u.size)]  # z = 0.3 x - 0.2 y
    ledge = np.c_[rng.uniform(-0.8, 0.8, (20_000, 2)), 1.5 + rng.normal(0, 0.001, 20_000)]  # z = 1.5
    xyz = np.r_[plane, ledge]
    centre = np.array([0.5, -1.0, 6.0])
    rotation = look_at(centre, np.zeros(3))
    pose = np.c_[rotation, -rotation @ centre]
    camera = CameraModel("PINHOLE", 640, 480, (500.0, 500.0, 320.0, 240.0))
    view = render_scan(xyz, np.full((len(xyz), 3), 0.5), camera, pose, 0.017)
    pixels = np.c_[rng.uniform(100, 540, 400), rng.uniform(80, 400, 400)]
    lifted, ok = image_poses.lift_to_surface(view, xyz, pixels, 3)
    assert ok.mean() > 0.8
    off_plane = np.abs(lifted[:, 2] - (0.3 * lifted[:, 0] - 0.2 * lifted[:, 1]))
    off_ledge = np.abs(lifted[:, 2] - 1.5)
    on_a_surface = np.minimum(off_plane, off_ledge) < 2e-3
    # where the render's depth is smooth around the pixel, always; at the ledge's silhouette a window
    # of both surfaces can fit one plane through them, nearly along the ray (PnP's RANSAC drops those)
    ij = np.floor(pixels[ok]).astype(int)
    smooth = np.array([np.ptp(view.depth_m[r - 4:r + 5, c - 4:c + 5]) < 0.2 for c, r in ij])
    assert on_a_surface[smooth].all() and smooth.mean() > 0.8 and on_a_surface.mean() > 0.97
    assert (off_ledge < 2e-3).sum() > 10
    rays = np.asarray(camera.to_pycolmap().cam_from_img(pixels[ok]))
    cam = lifted @ rotation.T + pose[:, 3]
    np.testing.assert_allclose(cam[:, :2] / cam[:, 2:], rays, atol=1e-9)


def test_a_render_of_points_denser_than_its_pixels_does_not_move_their_texture():
    """The ground seen obliquely from 30 m, its points a third of a pixel apart: each pixel of the
    render shows the point nearest its centre (what a photo shows there), where the nearest in depth
    of the points around it lies below it (the texture moved up by up to a pixel, and every feature
    matched against it)."""
    from rdc.geometry import scan_view
    from rdc.geometry.poses import look_at

    rng = np.random.default_rng(5)
    xyz = np.c_[rng.uniform(-40, 40, (2, 1_500_000)).T, np.zeros(1_500_000)]
    centre = np.array([0.0, -30.0, 30.0])
    rotation = look_at(centre, np.zeros(3))
    pose = np.c_[rotation, -rotation @ centre]
    camera = CameraModel("PINHOLE", 320, 240, (250.0, 250.0, 160.0, 120.0))
    spacing = 80 / np.sqrt(1_500_000)

    def offset_px(winner):
        rows, cols = np.nonzero(winner >= 0)
        projected = camera.project(xyz[winner[rows, cols]] @ rotation.T + pose[:, 3])
        return projected - np.c_[cols + 0.5, rows + 0.5], len(rows) / winner.size

    view = scan_view.render_scan(xyz, np.full((len(xyz), 3), 0.5), camera, pose, spacing)
    offset, covered = offset_px(view.winner)
    # measured: 91 % covered (the far edge of the ground is beyond the image's top), mean offset
    # (-0.001, -0.008) px, 99 % within 0.47 px (the pixels filled between points up to 1.5 px)
    assert covered > 0.85 and np.abs(offset.mean(axis=0)).max() < 0.05
    assert np.percentile(np.abs(offset), 99, axis=0).max() <= 0.5
    _, wide, _ = scan_view._zbuffer(xyz, camera, pose, spacing, 0.05, radius_of=scan_view.splat_radius)
    wide_offset, _ = offset_px(wide)
    assert wide_offset[:, 1].mean() > 0.4  # the point of the row below, nearer, wins: its pixel is lower
