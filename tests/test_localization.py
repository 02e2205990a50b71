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


def test_end_windows_are_as_exact_as_the_centred_ones():
    """A centred window of degree 2 reproduces a cubic (its odd term cancels); the one-sided end
    windows, fitted with degree 3, do too, so no frame is biased by the cubic term."""
    from scipy.signal import savgol_filter

    from rdc.steps.filter_trajectories import end_order, savgol

    x = np.linspace(-1.0, 2.0, 40)
    cubic = np.stack([0.3 - x + 0.7 * x ** 2 - 0.9 * x ** 3, 2.0 * x ** 3 + x], axis=1)
    assert end_order(2) == 3 and end_order(3) == 3
    assert np.abs(savgol(cubic, 11, 2, end_order(2)) - cubic).max() < 1e-9
    degree_2_everywhere = savgol_filter(cubic, 11, 2, axis=0, mode="interp")
    assert np.abs(degree_2_everywhere[5:-5] - cubic[5:-5]).max() < 1e-9  # the inside: exact already
    assert np.abs(degree_2_everywhere[:5] - cubic[:5]).max() > 1e-3  # the ends: not
    assert np.array_equal(savgol(cubic, 11, 2, end_order(2))[5:-5], degree_2_everywhere[5:-5])


def test_a_motion_too_fast_for_the_window_is_a_clear_error():
    """20 frames going once round a circle at 10 fps: the 1 s window spans half the turn, most
    frames lie off its fit, and the step says so instead of interpolating from almost nothing."""
    from rdc.config import SCHEMA
    from rdc.errors import UserError
    from rdc.geometry.poses import look_at

    section = {key: option.default for key, option in SCHEMA["filter_trajectories"].items()}
    poses = []
    for angle in np.linspace(0, 2 * np.pi, 20, endpoint=False):
        center = np.array([10 * np.cos(angle), 10 * np.sin(angle), 5.0])
        rotation = look_at(center, np.zeros(3))
        poses.append(np.hstack([rotation, (-rotation @ center)[:, None]]))
    with pytest.raises(UserError, match="lie off the smoothed trajectory.*lower filter_trajectories.filter_time"):
        filter_video(np.arange(20) / 10.0, poses, 10.0, section)
    slow = dict(section, filter_time=0.3)  # a 3-frame window follows the turn
    assert (filter_video(np.arange(20) / 10.0, poses, 10.0, slow)["status"] == "registered").all()


def test_outliers_on_the_first_and_last_frames_are_flagged(synth_small, synth_small_localized):
    """The end windows cannot be centred; the outlier search still finds a bad first or last pose: its
    end fits keep degree p (with degree 3 there, 6-8 of 20 such poses were found: a cubic's end value
    follows its own sample)."""
    from scipy.spatial.transform import Rotation

    ws = Path(synth_small_localized["workspace"])
    raw = model_poses(pycolmap.Reconstruction(str(ws / "localized" / "flight_pass" / "model")))
    names = sorted(true_poses(synth_small, "flight_pass"))
    poses = [raw.get(n) for n in names]
    rng = np.random.default_rng(2)
    injected = [0, len(names) - 1]
    for k in injected:
        axis = rng.normal(size=3)
        poses[k] = poses[k].copy()
        turn = Rotation.from_rotvec(axis / np.linalg.norm(axis) * np.radians(3)).as_matrix()
        poses[k][:, :3] = turn @ poses[k][:, :3]
        poses[k][:, 3] += rng.normal(size=3) * 0.3
    section = {"filter_time": 1.0, "polynomial_order": 2, "threshold_t": 0.1, "threshold_r": 0.02, "smooth": True}
    result = filter_video(np.arange(len(names)) / 10.0, poses, 10.0, section)
    assert sorted(np.flatnonzero(result["outliers"])) == injected


def _relative_rotation_errors_deg(poses: dict, truth: dict, names: list[str]) -> np.ndarray:
    """Per consecutive pair, the angle between the estimated and the true relative rotation (frame
    independent: no alignment needed); NaN where a frame has no pose."""
    from rdc.geometry.flow import b_from_a
    from rdc.geometry.poses import rotation_angle_deg

    return np.array([rotation_angle_deg(b_from_a(poses[a], poses[b])[:, :3], b_from_a(truth[a], truth[b])[:, :3])
                     if a in poses and b in poses else np.nan for a, b in zip(names[:-1], names[1:])])


@pytest.mark.parametrize("video", VIDEOS)
def test_smoothed_ends_are_no_worse_than_the_raw_poses(synth_small, synth_small_localized, video, capsys):
    """Within half a window of a video's ends the Savitzky-Golay window is one-sided. Against the
    truth, the smoothed poses there are at least as good as the raw localized ones (relative rotation
    of consecutive frames, which the optical flow needs, and centres), and better inside."""
    ws = Path(synth_small_localized["workspace"])
    truth = true_poses(synth_small, video)
    names = sorted(truth)
    raw = model_poses(pycolmap.Reconstruction(str(ws / "localized" / video / "model")))
    smoothed = model_poses(pycolmap.Reconstruction(str(ws / "trajectories" / video / "model")))
    assert len(raw) >= 0.95 * len(names) and set(smoothed) == set(names)
    fps = pd.read_csv(ws / "videos" / video / "metadata.csv")["fps"].iloc[0]
    half = (int(round(synth_small_localized["filter_trajectories"]["filter_time"] * fps)) | 1) // 2
    n = len(names)
    end_pairs, inner_pairs = np.r_[0:half, n - 1 - half:n - 1], np.arange(half, n - 1 - half)
    end_frames = np.r_[0:half, n - half:n]
    rel = {label: _relative_rotation_errors_deg(p, truth, names) for label, p in (("raw", raw), ("smoothed", smoothed))}
    compared = np.isfinite(rel["raw"])  # pairs the raw poses have: the same pairs for both
    end_pairs, inner_pairs = end_pairs[compared[end_pairs]], inner_pairs[compared[inner_pairs]]
    end_frames = np.array([k for k in end_frames if names[k] in raw])
    alignment = pose_errors(raw, truth)["sim3"]  # one frame for both: the Sim3 of the raw centres
    centre_mm = {label: pose_errors({names[k]: p[names[k]] for k in end_frames}, truth,
                                    alignment=alignment)["center_error_m"] * 1000
                 for label, p in (("raw", raw), ("smoothed", smoothed))}
    with capsys.disabled():
        for label in ("raw", "smoothed"):
            print(f"\n{video} {label}: relative rotation, end pairs mean {rel[label][end_pairs].mean():.4f} max "
                  f"{rel[label][end_pairs].max():.4f} deg, inner pairs mean {rel[label][inner_pairs].mean():.4f} deg; "
                  f"end centres mean {centre_mm[label].mean():.1f} mm")
    # Measured (seed 3), raw -> smoothed: end pairs mean 0.019 -> 0.005 deg (orbit), 0.028 -> 0.013 (pass),
    # max 0.030 -> 0.011, 0.053 -> 0.023; inner mean 0.021 -> 0.007, 0.032 -> 0.012; end centres 4.2 -> 3.8,
    # 9.0 -> 9.1 mm. With degree p at the ends (before): end pairs max 0.072 / 0.065 deg, centres 9.3 / 12.2 mm.
    assert rel["smoothed"][end_pairs].mean() <= rel["raw"][end_pairs].mean()
    assert rel["smoothed"][end_pairs].max() <= rel["raw"][end_pairs].max()
    assert rel["smoothed"][end_pairs].max() < 0.04
    assert rel["smoothed"][inner_pairs].mean() < 0.6 * rel["raw"][inner_pairs].mean()
    assert centre_mm["smoothed"].mean() <= centre_mm["raw"].mean() + 1.0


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
    # the session's localization comes too: the step keeps the two videos localized against this model
    # (as a rerun after adding a video does) and localizes the new one, which fails
    for item in ("sfm", "georegistered", "pictures", "videos", "sampling", "lidar", "localized", ".rdc"):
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
    with caplog.at_level("INFO", logger="rdc"):
        Pipeline(config).run(only="localize_videos")
    assert "noise: no frame could be registered" in caplog.text
    assert "flight_orbit: localized before against the same model, kept" in caplog.text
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


def test_a_weakly_textured_video_gets_the_sfms_lower_sift_threshold(synth_small, synth_small_localized, tmp_path):
    """flight_pass's frames 40-51 with a fifth of their contrast (what a dim, plain scene gives): at
    COLMAP's default SIFT threshold, as localize_videos extracted before, most frames find too few
    keypoints to localize (measured: 3 of 12, the model's own); with the SfM's rule, chosen once from
    the video's low-fps frames, every frame localizes, and the reports say at which threshold."""
    import os

    import cv2

    from rdc.io.colmap import DEFAULT_PEAK_THRESHOLD
    from rdc.steps import localize_videos

    ws = Path(synth_small_localized["workspace"])
    copy = tmp_path / "workspace"
    for item in ("sfm", "georegistered", ".rdc", "videos/flight_pass"):
        shutil.copytree(ws / item, copy / item, copy_function=os.link, ignore=shutil.ignore_patterns("*.running"))
    video = copy / "videos" / "flight_pass"
    table = pd.read_csv(video / "metadata.csv", dtype={"name": str}).iloc[40:52]
    (video / "metadata.csv").unlink()  # hard links: replaced, never written through
    table.to_csv(video / "metadata.csv", index=False)
    for name in table.name:
        path = video / "frames" / f"{name}.jpg"
        image = cv2.imread(str(path)).astype(float)
        path.unlink()
        cv2.imwrite(str(path), np.clip(128 + (image - image.mean()) / 5, 0, 255).astype(np.uint8))
    config = dict(synth_small_localized, workspace=str(copy))
    step = localize_videos.STEP

    real_rule = localize_videos.choose_peak_threshold
    localize_videos.choose_peak_threshold = lambda *args, **kwargs: (DEFAULT_PEAK_THRESHOLD, -1)
    try:
        before = Pipeline(config).run_step(step)["report"]["videos"]["flight_pass"]
    finally:
        localize_videos.choose_peak_threshold = real_rule
    shutil.rmtree(copy / "localized")
    after = Pipeline(config).run_step(step)["report"]["videos"]["flight_pass"]

    assert before["sift_peak_threshold"] == DEFAULT_PEAK_THRESHOLD
    assert after["localized"] >= before["localized"] and after["localized"] == len(table)
    # the rule: under sfm.min_keypoints at the default, a third, and a ninth when a third is not enough
    assert after["probe_keypoints"] < synth_small_localized["sfm"]["min_keypoints"]
    assert any(after["sift_peak_threshold"] == pytest.approx(DEFAULT_PEAK_THRESHOLD / k) for k in (3, 9))
    saved = json.loads((copy / "localized" / "flight_pass" / "report.json").read_text())
    assert saved["sift_peak_threshold"] == after["sift_peak_threshold"]
    estimated = model_poses(pycolmap.Reconstruction(str(copy / "localized" / "flight_pass" / "model")))
    errors = pose_errors(estimated, true_poses(synth_small, "flight_pass"))
    assert len(estimated) == len(table) and errors["median_center_error_m"] < 0.02
    with_default = before["localized"]
    print(f"\nweak texture: {with_default}/{len(table)} frames localized at the default SIFT threshold, "
          f"{after['localized']}/{len(table)} at {after['sift_peak_threshold']:.5f}")
