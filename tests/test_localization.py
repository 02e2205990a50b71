"""SfM, georegistration, localization and trajectory filtering against the synthetic truth."""

import json
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pycolmap
import pytest

from rdc.eval.poses import pose_errors
from rdc.io.colmap import model_poses
from rdc.pipeline import Pipeline
from rdc.steps.filter_trajectories import filter_video
from truth_poses import true_poses

VIDEOS = ("flight_orbit", "flight_pass")


def test_every_video_frame_localized_with_mm_accuracy(synth_small, synth_small_localized, capsys):
    ws = Path(synth_small_localized["workspace"])
    truth, estimated, frames, localized = {}, {}, 0, 0
    for video in VIDEOS:
        table = pd.read_csv(ws / "localized" / video / "localization.csv")
        frames += 60
        localized += int((table.source != "failed").sum())
        truth.update(true_poses(synth_small, video))
        estimated.update(model_poses(pycolmap.Reconstruction(str(ws / "trajectories" / video / "model"))))
    errors = pose_errors(estimated, truth)
    with capsys.disabled():
        print(f"\nlocalized {localized}/{frames}; after Sim3: median centre error "
              f"{errors['median_center_error_m'] * 1000:.1f} mm, rotation {errors['median_rotation_error_deg']:.3f} deg")
    assert localized >= 0.98 * frames
    assert errors["median_center_error_m"] < 0.01
    assert errors["median_rotation_error_deg"] < 0.1
    report = json.loads((ws / "georegistered" / "report.json").read_text())
    assert report["georegistered"] and report["inliers"] >= 0.9 * report["images_with_gps"]
    assert 0.3 < report["residual_median_m"] < 3.0  # metre-level GPS noise, really used


def test_the_model_is_in_the_geo_frame(synth_small, synth_small_localized):
    """After georegistration the model is metric and upright to GPS accuracy (ICP refines later)."""
    ws = Path(synth_small_localized["workspace"])
    estimated = model_poses(pycolmap.Reconstruction(str(ws / "georegistered" / "model")))
    errors = pose_errors(estimated, true_poses(synth_small, "dslr"))
    assert abs(errors["sim3"].scale - 1) < 0.05
    assert np.degrees(np.arccos((np.trace(errors["sim3"].rotation) - 1) / 2)) < 5.0


def test_outlier_poses_are_flagged_and_interpolated(synth_small, synth_small_localized):
    ws = Path(synth_small_localized["workspace"])
    video = "flight_orbit"
    truth = true_poses(synth_small, video)
    raw = model_poses(pycolmap.Reconstruction(str(ws / "localized" / video / "model")))
    names = sorted(truth)
    poses = [raw.get(n) for n in names]
    rng = np.random.default_rng(1)
    injected = [12, 25, 41]
    for k in injected:
        bad = poses[k].copy()
        axis = rng.normal(size=3)
        from scipy.spatial.transform import Rotation

        bad[:, :3] = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(3)).as_matrix() @ bad[:, :3]
        bad[:, 3] += rng.normal(size=3) * 0.3
        poses[k] = bad
    poses[33] = None  # a frame that never registered
    section = {"filter_time": 1.0, "polynomial_order": 2, "threshold_t": 0.1, "threshold_r": 0.02, "smooth": True}
    result = filter_video(np.arange(len(names)) / 10.0, poses, 10.0, section)
    assert sorted(np.flatnonzero(result["outliers"])) == injected
    assert sorted(np.flatnonzero(result["status"] == "interpolated")) == sorted(injected + [33])
    clean = {n: raw[n] for i, n in enumerate(names) if i not in injected + [33]}
    alignment = pose_errors(clean, truth)["sim3"]
    filled = {names[k]: result["poses"][k] for k in injected + [33]}
    errors = pose_errors(filled, truth, alignment=alignment)
    assert errors["center_error_m"].max() < 0.02


def test_trajectory_outputs(synth_small_localized):
    ws = Path(synth_small_localized["workspace"])
    for video in VIDEOS:
        table = pd.read_csv(ws / "trajectories" / video / "poses.csv")
        assert len(table) == 60 and set(table.status) <= {"registered", "interpolated", "not_registered"}
        assert (ws / "trajectories" / video / "trajectory.png").stat().st_size > 10_000
        assert (ws / "trajectories" / video / "interpolated.txt").exists()


def test_noisy_gps_falls_back_to_the_model_frame(synth_small_localized, tmp_path, caplog):
    ws = Path(synth_small_localized["workspace"])
    copy = tmp_path / "workspace"
    copy.mkdir()
    for item in ("sfm", "pictures", "videos", "sampling", "lidar", ".rdc"):
        shutil.copytree(ws / item, copy / item, symlinks=True)
    shutil.copy(ws / "centroid.txt", copy / "centroid.txt")
    rng = np.random.default_rng(0)
    for path in list((copy / "videos").glob("*/metadata.csv")) + list((copy / "pictures").glob("*/metadata.csv")):
        table = pd.read_csv(path)
        table[["x", "y", "z"]] += rng.normal(0, 40, (len(table), 3))
        table.to_csv(path, index=False)
    config = dict(synth_small_localized, workspace=str(copy))
    with caplog.at_level("WARNING", logger="rdc"):
        Pipeline(config).run(only="georegister")
    report = json.loads((copy / "georegistered" / "report.json").read_text())
    assert not report["georegistered"]
    assert "GPS too noisy" in caplog.text or "alignment failed" in caplog.text


def _herz_jesus_camera(path):
    rows = [list(map(float, line.split())) for line in path.read_text().splitlines() if line.strip()]
    rotation, center = np.array(rows[4:7]), np.array(rows[7])
    return np.hstack([rotation.T, (-rotation.T @ center)[:, None]])  # P = K [R^T | -R^T C]


def test_herz_jesus_real_photos_all_registered_within_2cm(shared_data, tmp_path, capsys):
    scene = tmp_path / "herz"
    (scene / "input" / "Pictures" / "facade").mkdir(parents=True)
    for image in sorted((shared_data / "herz-jesus-p8" / "images").glob("*.jpg")):
        (scene / "input" / "Pictures" / "facade" / image.name).symlink_to(image)
    (scene / "input" / "Lidar").mkdir()
    from rdc.io.pointcloud import write_ply

    write_ply(scene / "input" / "Lidar" / "placeholder.ply", np.random.default_rng(0).normal(size=(100, 3)))
    (scene / "scene.yaml").write_text("input: input\nsfm:\n  max_image_size: 1024\n  matcher: exhaustive\n"
                                      "  camera_model: SIMPLE_RADIAL\n")
    from rdc.config import load_config

    config = load_config(scene / "scene.yaml")
    Pipeline(config).run(until="sfm")
    estimated = model_poses(pycolmap.Reconstruction(str(scene / "workspace" / "sfm" / "model")))
    truth = {f"pictures/facade/{p.name.removesuffix('.camera')}": _herz_jesus_camera(p)
             for p in sorted((shared_data / "herz-jesus-p8" / "gt_dense_cameras").glob("*.camera"))}
    errors = pose_errors(estimated, truth)
    with capsys.disabled():
        print(f"\nherz-jesus-p8: {len(estimated)}/8 registered, median centre error "
              f"{errors['median_center_error_m'] * 100:.2f} cm, rotation {errors['median_rotation_error_deg']:.3f} deg")
    assert len(estimated) == 8
    assert errors["median_center_error_m"] < 0.02


def test_a_video_that_never_registers_is_named_and_the_rest_continues(synth_small_localized, tmp_path, caplog):
    ws = Path(synth_small_localized["workspace"])
    copy = tmp_path / "workspace"
    copy.mkdir()
    for item in ("sfm", "georegistered", "pictures", "videos", "sampling", "lidar", ".rdc"):
        shutil.copytree(ws / item, copy / item, symlinks=True)
    shutil.copy(ws / "centroid.txt", copy / "centroid.txt")
    import cv2

    noise_dir = copy / "videos" / "noise"
    (noise_dir / "frames").mkdir(parents=True)
    table = pd.read_csv(ws / "videos" / "flight_orbit" / "metadata.csv").iloc[:12].copy()
    rng = np.random.default_rng(0)
    for i in range(12):
        cv2.imwrite(str(noise_dir / "frames" / f"{i:06d}.jpg"), rng.integers(0, 255, (480, 640, 3), np.uint8))
    table["sequence"] = "noise"
    table["image"] = [f"videos/noise/frames/{i:06d}.jpg" for i in range(12)]
    table[["x", "y", "z"]] = np.nan
    table["location_valid"] = False
    table.to_csv(noise_dir / "metadata.csv", index=False)
    config = dict(synth_small_localized, workspace=str(copy))
    with caplog.at_level("WARNING", logger="rdc"):
        Pipeline(config).run(only="localize_videos")
    assert "noise: no frame could be registered" in caplog.text
    assert len((copy / "localized" / "noise" / "failed.txt").read_text().split()) == 12
    orbit = pd.read_csv(copy / "localized" / "flight_orbit" / "localization.csv")
    assert (orbit.source != "failed").sum() >= 58


def test_too_few_frames_is_a_clear_error(synth_small, tmp_path):
    from rdc.config import load_config
    from rdc.errors import UserError

    root = tmp_path / "scene"
    (root / "input").mkdir(parents=True)
    for sub in ("Lidar", "Videos"):
        shutil.copytree(synth_small / "input" / sub, root / "input" / sub)
    (root / "scene.yaml").write_text("input: input\nsample_frames:\n  total_frames: 2\n")
    with pytest.raises(UserError, match="only 2 frames were sampled"):
        Pipeline(load_config(root / "scene.yaml")).run(until="sfm")
