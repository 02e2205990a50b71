"""Real RGB-D frames (ICL-NUIM, ../shared/data/icl-nuim-5): three fused into the scan, the whole
pipeline on the five colour images with their known intrinsics and no GPS, and the ground truth of
the two frames left out checked against their own sensor depth (which needs no pose at all)."""

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml

from icl_scene import FX, FY, build_icl_scene, sensor_depth_m
from one_line import assert_one_line_error
from rdc.config import load_config
from rdc.geometry.poses import cam_from_world_matrix, camera_center, rotation_angle_deg
from rdc.geometry.sim3 import Sim3
from rdc.pipeline import Pipeline


@pytest.fixture(scope="module")
def icl_run(module_folder):
    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "icl-nuim-5"
    if not shared.is_dir():
        pytest.skip(f"shared real data not found at {shared}")
    root = module_folder
    truth = build_icl_scene(shared, root)
    Pipeline(load_config(root / "scene.yaml")).run()
    return root, truth, shared


def _frame_figures(produced_m: np.ndarray, sensor_m: np.ndarray) -> dict:
    both = np.isfinite(produced_m) & (sensor_m > 0)
    relative = (produced_m[both] - sensor_m[both]) / sensor_m[both]
    return {"coverage": both.sum() / (sensor_m > 0).sum(), "median": float(np.median(np.abs(relative))),
            "within_5pct": float(np.mean(np.abs(relative) <= 0.05)), "ghosts": float(np.mean(relative > 0.05))}


def test_ground_truth_of_frames_left_out_of_the_scan_matches_their_sensor_depth(icl_run, capsys):
    """Dense ground truth (the scene's render_depth.density), and its measured pixels alone (the
    scan points' own depth, as sparse ground truth would be), against the sensor's depth."""
    root, truth, shared = icl_run
    for frame in truth["test_frames"]:
        sensor_m = sensor_depth_m(shared, frame)
        dense_m = np.load(root / "output" / "room" / f"{frame}.npy")
        measured = cv2.imread(str(root / "output" / "room" / "measured" / f"{frame}.png"), cv2.IMREAD_GRAYSCALE) > 0
        for label, produced_m in (("dense", dense_m), ("measured", np.where(measured, dense_m, np.inf))):
            figures = _frame_figures(produced_m, sensor_m)
            with capsys.disabled():
                print(f"\nicl-nuim frame {frame} (not in the scan), {label}: GT on {figures['coverage']:.1%} of the "
                      f"sensor's pixels, median |GT - sensor| / sensor {figures['median']:.2%}, within 5 % "
                      f"{figures['within_5pct']:.1%}, ghosts {figures['ghosts']:.2%}")
            assert figures["median"] <= 0.015 and figures["within_5pct"] >= 0.90 and figures["ghosts"] < 0.005
            # issue 14 asks 60 % dense; measured: issue 13's 30 % (32.6-37.7 % then; SfM runs vary a little)
            assert figures["coverage"] >= (0.60 if label == "dense" else 0.28)


def _true_similarity(model, world_from_cam: dict, centroid: np.ndarray) -> Sim3:
    """lidar_from_model from the reference poses: the rotation that best maps the model's camera
    orientations onto theirs, then the scale and shift that best fit the camera centres."""
    images = [model.image(i) for i in model.reg_image_ids()]
    references = [world_from_cam[int(Path(image.name).stem)] for image in images]
    u, _, vt = np.linalg.svd(sum(ref[:3, :3] @ image.cam_from_world().rotation.matrix()
                                 for ref, image in zip(references, images)))
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    model_centers = np.array([image.projection_center() for image in images])
    lidar_centers = np.array([ref[:3, 3] - centroid for ref in references])
    a, b = (model_centers - model_centers.mean(axis=0)) @ rotation.T, lidar_centers - lidar_centers.mean(axis=0)
    scale = float((a * b).sum() / (a * a).sum())
    return Sim3(scale, rotation, lidar_centers.mean(axis=0) - scale * rotation @ model_centers.mean(axis=0))


def test_registration_matches_each_frames_own_depth_registration(icl_run, capsys):
    """Reference poses from coloured ICP of each frame's depth onto the scan (icl_scene): evidence the
    image-based registration never used."""
    root, truth, _ = icl_run
    ws = root / "workspace"
    report = json.loads((ws / "registration" / "report.json").read_text())
    assert report["verdict"]["status"] == "strong" and report["method"] == "global + refinement"
    centroid = np.array(json.loads((ws / "lidar" / "summary.json").read_text())["centroid"])
    lidar_from_model = Sim3.from_matrix(np.loadtxt(ws / "registration" / "lidar_from_model.txt"))
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    true = _true_similarity(model, truth["world_from_cam"], centroid)
    model_centers = np.array([model.image(i).projection_center() for i in model.reg_image_ids()])
    displacement = np.linalg.norm(lidar_from_model.apply(model_centers) - true.apply(model_centers), axis=1)
    angle = rotation_angle_deg(lidar_from_model.rotation, true.rotation)
    with capsys.disabled():
        print(f"\nicl-nuim registration vs the true similarity: {angle:.3f} deg, scale "
              f"{abs(lidar_from_model.scale / true.scale - 1):.3%}, cameras moved {displacement.max() * 1000:.1f} mm at most")
    assert displacement.max() < 0.01 and angle < 0.2  # issue 13's bounds
    for image_id in model.reg_image_ids():
        image = model.image(image_id)
        pose = lidar_from_model.transform_cam_from_world(np.asarray(image.cam_from_world().matrix()))
        reference = truth["world_from_cam"][int(Path(image.name).stem)]
        center_m = np.linalg.norm(-pose[:, :3].T @ pose[:, 3] - (reference[:3, 3] - centroid))
        angle = rotation_angle_deg(pose[:, :3].T, reference[:3, :3])
        with capsys.disabled():
            print(f"\nicl-nuim {image.name}: {center_m * 1000:.1f} mm, {angle:.3f} deg from its depth's registration")
        assert center_m < 0.015 and angle < 0.3
    camera = next(iter(model.cameras.values()))
    assert np.allclose(camera.params, [FX, FY, 320.0, 240.0])  # camera.yaml, fixed: never refined


def _reference_pose(truth: dict, name: str, centroid: np.ndarray) -> np.ndarray:
    reference = truth["world_from_cam"][int(Path(name).stem)]
    return cam_from_world_matrix(reference[:3, :3], reference[:3, 3] - centroid)


def _off_reference(pose: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(camera centre distance in mm, rotation angle in deg) between two cam_from_world poses."""
    return (1000 * float(np.linalg.norm(camera_center(pose) - camera_center(reference))),
            rotation_angle_deg(pose[:, :3], reference[:, :3]))


def test_every_photo_is_posed_against_the_scan_and_confirmed(icl_run, capsys):
    """register_lidar's per-image poses (image_poses.json): each photo confirmed by correspondences
    it was not fitted on, its pose (the scan's own or the similarity's, whichever explains them)
    near its depth's registration, and the export's poses are those."""
    root, truth, _ = icl_run
    ws = root / "workspace"
    centroid = np.array(json.loads((ws / "lidar" / "summary.json").read_text())["centroid"])
    images = json.loads((ws / "registration" / "image_poses.json").read_text())["images"]
    assert len(images) == 5 and all(entry["status"] == "confirmed" for entry in images.values()), images
    # the photos the SfM left out of its model (frame 3, measured) are posed from views of the scan
    left_out = json.loads((ws / "sfm" / "models.json").read_text())["not_registered"]
    assert all(images[name]["pose_from"] == "views of the scan" and "camera" in images[name] for name in left_out)
    assert sorted(p.stem for p in (root / "output" / "room").glob("*.npy")) == ["1", "2", "3", "4", "5"]
    for name, entry in sorted(images.items()):
        center_mm, angle = _off_reference(np.asarray(entry["cam_from_lidar"]), _reference_pose(truth, name, centroid))
        with capsys.disabled():
            print(f"\nicl-nuim {name} posed against the scan ({entry['pose_from']}'s pose): {center_mm:.1f} mm, "
                  f"{angle:.3f} deg from its depth's registration; held-out correspondences "
                  f"{entry['held_out_agree']:.0%} within 3 px ({entry['start_agree']:.0%} at the similarity's)")
        assert center_mm < 12 and angle < 0.3  # measured 4.4-7.8 mm, 0.06-0.22 deg; frame 3 (no SfM pose) 9.4 mm, 0.18
    dataset = yaml.safe_load((root / "output" / "dataset.yaml").read_text())
    assert dataset["registration"]["images"]["confirmed"] == len(images)
    assert dataset["registration"]["images"]["unconfirmed_without_ground_truth"] == []


def test_a_photo_moved_5_cm_and_1_deg_comes_back(icl_run, capsys):
    """A frame left out of the scan, its reference pose moved 5 cm and turned 1 deg (three ways: one
    where the move and the turn shift its features the same way, about 20 px, beyond the first
    matching window), posed against the scan from there: back near where the same photo is posed
    from its reference pose (where it starts hardly matters), and that about the similarity's own
    distance from the reference (the frame's own depth registered to the scan, itself not exact)."""
    from scipy.spatial.transform import Rotation

    from rdc.geometry import image_poses
    from rdc.geometry import image_to_scan as its
    from rdc.geometry.camera import CameraModel
    from rdc.io.pointcloud import read_point_cloud
    from rdc.geometry.image_poses import image_options
    from rdc.config import SCHEMA

    root, truth, _ = icl_run
    ws = root / "workspace"
    centroid = np.array(json.loads((ws / "lidar" / "summary.json").read_text())["centroid"])
    cloud = read_point_cloud(ws / "lidar" / "cloud.ply")
    scan = (cloud.xyz, cloud.rgb, json.loads((ws / "lidar" / "summary.json").read_text())["median_spacing_m"])
    options = image_options({key: option.default for key, option in SCHEMA["register_lidar"].items()})
    options["pooled_renders"] = 8  # register_lidar.image_pooled_renders: 8
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    images = json.loads((ws / "registration" / "image_poses.json").read_text())["images"]
    yaw = [Rotation.from_rotvec(np.radians(sign) * np.array([0.0, 1.0, 0.0])).as_matrix() for sign in (1, -1)]
    # (world_from_cam's turn, in the camera's frame; the centre's move, in the world's or the camera's)
    moves = [(Rotation.from_rotvec(np.radians(1.0) * np.array([0.6, 0.0, 0.8])).as_matrix(), [0.03, -0.04, 0.0], "world"),
             (yaw[0], [0.05, 0.0, 0.0], "camera"), (yaw[1], [0.05, 0.0, 0.0], "camera")]
    for frame in truth["test_frames"]:
        image = model.find_image_with_name(f"pictures/room/{frame}.png")
        if image is None:
            continue
        camera = CameraModel.from_pycolmap(image.camera)
        reference = _reference_pose(truth, image.name, centroid)
        unmoved = image_poses.pose_image(its.load_photo(ws / image.name, image.name, camera, reference), scan, reference,
                                         options, start_is_fitted=True)  # its fitted pose, even where the reference is as good
        posed_from_moves = []  # (pose, mm, deg from the reference) of each move
        for k, (turn, shift, frame_of_shift) in enumerate(moves):
            shift = reference[:, :3].T @ shift if frame_of_shift == "camera" else np.asarray(shift)
            moved = cam_from_world_matrix(reference[:, :3].T @ turn, camera_center(reference) + shift)
            posed = image_poses.pose_image(its.load_photo(ws / image.name, image.name, camera, moved), scan, moved, options)
            assert posed.status == "confirmed" and posed.pose_from == "scan", (frame, k, posed.reason)
            center_mm, angle = _off_reference(np.asarray(posed.cam_from_lidar), reference)
            back_mm, back_angle = _off_reference(np.asarray(posed.cam_from_lidar), np.asarray(unmoved.cam_from_lidar))
            with capsys.disabled():
                print(f"\nicl-nuim frame {frame} moved 5 cm / 1 deg ({k}), posed against the scan: {back_mm:.2f} mm, "
                      f"{back_angle:.3f} deg from its pose posed from the reference; {center_mm:.1f} mm, "
                      f"{angle:.3f} deg from its depth's registration ({posed.held_out_agree:.0%} of the held-out "
                      f"correspondences within 3 px, {posed.start_agree:.0%} at the moved pose)")
            # the last fit on 8 renders (image_pooled_renders: 8): 0.9-1.8 mm and 0.02-0.05 deg at most over 15
            # moves of frames 4 and 5, where one render left up to 23 mm and 0.6 deg (#25 asks 2 mm and 0.05 deg)
            assert back_mm < 2 and back_angle < 0.05
            assert center_mm < 10 and angle < 0.3  # measured 4.5-7.5 mm, 0.13-0.22 deg (the similarity: 6.9-7.4)
            posed_from_moves.append((posed, center_mm, angle))
        posed, center_mm, angle = posed_from_moves[0]
        # the first move's pose then adjusted together with the four others (posed from their registered
        # poses) and the SfM's feature tracks between them
        others = [image_poses.pose_image(its.load_photo(ws / name, name, _camera(model, images, name), np.eye(4)[:3]),
                                         scan, np.asarray(entry["cam_from_lidar"]), options,
                                         start_is_fitted=True)
                  for name, entry in sorted(images.items()) if name != image.name]
        report = image_poses.adjust_jointly([posed, *others], ws / "sfm" / "database.db", options["pnp_max_error_px"])
        joint_mm, joint_angle = _off_reference(np.asarray(posed.cam_from_lidar), reference)
        with capsys.disabled():
            print(f"icl-nuim frame {frame} moved, then adjusted with the others ({report['tracks']} tracks): "
                  f"{joint_mm:.1f} mm, {joint_angle:.3f} deg ({posed.adjustment})")
        # measured 5.7 / 5.3 mm, 0.14 deg in session 16; 6.0 -> 6.1 mm, 0.173 -> 0.140 deg in session 17
        # (two of the other photos 0.7 and 1.7 mm closer to their reference: the tracks moved with them)
        assert posed.adjusted and joint_mm < center_mm + 0.5 and joint_angle < angle


def _camera(model, images: dict, name: str):
    """An image's camera: the model's, or image_poses.json's for a photo the SfM left out."""
    from rdc.geometry.camera import CameraModel

    if "camera" in images[name]:
        return CameraModel.from_dict(images[name]["camera"])
    return CameraModel.from_pycolmap(model.find_image_with_name(name).camera)


def test_a_weak_similarity_is_refitted_to_the_images_confirmed_alone(icl_run):
    """What register_lidar does when the similarity is weak but enough images are confirmed against
    the scan on their own: the similarity that takes their SfM poses onto their scan poses (here the
    registration turned 5 deg and moved 20 cm: recovered to 1e-6)."""
    from scipy.spatial.transform import Rotation

    from rdc.geometry.image_poses import ImagePose
    from rdc.geometry.image_poses import carry_a_weak_similarity as images_carry
    from rdc.geometry.image_poses import refit_to_images
    from rdc.io.colmap import model_poses

    root, _, _ = icl_run
    ws = root / "workspace"
    good = Sim3.from_matrix(np.loadtxt(ws / "registration" / "lidar_from_model.txt"))
    turn = Rotation.from_rotvec(np.radians(5) * np.array([0.0, 0.6, 0.8])).as_matrix()
    other = Sim3(good.scale * 1.02, turn @ good.rotation, good.translation + [0.2, 0.0, 0.0])
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    images = [ImagePose(model.image(i).name, "confirmed", "", other.transform_cam_from_world(
        np.asarray(model.image(i).cam_from_world().matrix())).tolist(), 100, 80, 20, 1.0, 1.0, 0.0, 0.0, "scan")
        for i in model.reg_image_ids()]
    refitted = Sim3.from_matrix(refit_to_images(model_poses(model), images, good.matrix()))
    np.testing.assert_allclose(refitted.matrix(), other.matrix(), atol=1e-6)
    options = {"min_photos": 3, "min_share": 0.5}
    assert images_carry({"confirmed": 4, "images": 5}, options) and not images_carry({"confirmed": 2, "images": 5}, options)


def test_a_wrong_manual_registration_stops_the_run(icl_run, tmp_path):
    """The right registration moved by 30 cm (then turned by 5 deg), given with refine: false: the
    photos reject it; exit code 2, one line, nothing replaced."""
    root, _, _ = icl_run
    ws = root / "workspace"
    good = np.loadtxt(ws / "registration" / "lidar_from_model.txt")
    turned = Sim3.from_matrix(good)
    from scipy.spatial.transform import Rotation
    turn = Rotation.from_rotvec(np.radians(5) * np.array([0.0, 0.0, 1.0])).as_matrix()
    for label, wrong in (("30 cm", good + np.pad(np.array([[0.3], [0], [0]]), ((0, 1), (3, 0)))),
                         ("5 deg", Sim3(turned.scale, turn @ turned.rotation, turned.translation).matrix())):
        np.savetxt(tmp_path / "wrong.txt", wrong)
        config = yaml.safe_load((root / "scene.yaml").read_text())
        config.update({"input": str(root / "input"), "workspace": str(ws), "output": str(root / "output"),
                       "register_lidar": {"manual_matrix": str(tmp_path / "wrong.txt"), "refine": False}})
        (tmp_path / "wrong.yaml").write_text(yaml.safe_dump(config))
        result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(tmp_path / "wrong.yaml"),
                                 "--only", "register_lidar"], capture_output=True, text=True)
        assert result.returncode == 2, (label, result.stderr[-2000:])
        errors = [line for line in result.stderr.splitlines() if "error" in line]
        assert len(errors) == 1 and "the registration is weak" in errors[0] and "accept_weak" in errors[0], errors
        assert "Traceback" not in result.stderr
        assert np.array_equal(np.loadtxt(ws / "registration" / "lidar_from_model.txt"), good), label
        rejected = json.loads((ws / "registration.rejected" / "report.json").read_text())
        assert rejected["verdict"]["status"] == "weak" and rejected["method"] == "manual (as given)"


def test_a_failed_global_search_falls_back_on_photos_posed_from_where_the_scanner_stood(icl_run, tmp_path):
    """The global search made to fail (the only scale it tries is 50 times off: no photo matches any
    hypothesis): the check photos posed against the scan from the scanner's views give the start,
    and the refined registration lands where the search's did (measured: 0.6-0.8 mm at the cameras).
    Without the scanner's positions in the scan, the step stops, naming what the search tried."""
    root, _, _ = icl_run
    copy = tmp_path / "scene"
    shutil.copytree(root, copy, copy_function=os.link, ignore=shutil.ignore_patterns("logs", ".resume"))
    config = yaml.safe_load((copy / "scene.yaml").read_text())
    # three hypotheses are as many as twelve to fail with (and a quarter of the time)
    config.setdefault("register_lidar", {}).update(global_scale_factors=[50.0], global_hypotheses=3)
    (copy / "scene.yaml").write_text(yaml.safe_dump(config))
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(copy / "scene.yaml"),
                             "--only", "register_lidar"], capture_output=True, text=True, cwd=copy)
    assert result.returncode == 0, result.stderr[-2000:]
    report = json.loads((copy / "workspace" / "registration" / "report.json").read_text())
    assert report["method"] == "photos against the scan + refinement" and report["verdict"]["status"] == "strong"
    assert "no photo matches the scan" in report["global_search_failed"]
    model = pycolmap.Reconstruction(str(root / "workspace" / "georegistered" / "model"))
    centres = np.array([model.image(i).projection_center() for i in model.reg_image_ids()])
    searched, fallen_back = (Sim3.from_matrix(np.loadtxt(ws / "registration" / "lidar_from_model.txt"))
                             for ws in (root / "workspace", copy / "workspace"))
    assert np.linalg.norm(searched.apply(centres) - fallen_back.apply(centres), axis=1).max() < 0.003
    # without the scanner's positions there is no view to fall back on: one line naming what was tried
    from rdc.io.pointcloud import read_point_cloud, write_ply

    cloud = read_point_cloud(copy / "input" / "Lidar" / "scan.ply")
    write_ply(tmp_path / "scan.ply", cloud.xyz, cloud.rgb)
    os.replace(tmp_path / "scan.ply", copy / "input" / "Lidar" / "scan.ply")  # a new file: the fixture's keeps its own
    before = (copy / "workspace" / "registration" / "lidar_from_model.txt").read_bytes()
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "run", "--config", str(copy / "scene.yaml"),
                             "--until", "register_lidar"], capture_output=True, text=True, cwd=copy)
    assert_one_line_error(result, "nor do the photos posed from where the scanner stood", "search.json")
    assert (copy / "workspace" / "registration.rejected" / "search.json").is_file()
    assert (copy / "workspace" / "registration" / "lidar_from_model.txt").read_bytes() == before
