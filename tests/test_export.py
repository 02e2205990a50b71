"""The exported dataset: KITTI poses against the truth's relative poses, files per frame."""

from pathlib import Path

import numpy as np
import pytest

from rdc.geometry.poses import rotation_angle_deg
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline
from rdc.io.cameras import read_camera_yaml
from rdc.io.visualize import ORANGE_RGB, grid_frame, min_pool_depth, resized_camera
from rdc.geometry.camera import CameraModel
from rdc.steps.export import kitti_png, relative_to_first


@pytest.fixture(scope="module")
def exported(synth_small_rendered):
    Pipeline(synth_small_rendered).run(until="eval_subset")
    return Path(synth_small_rendered["output"])


@pytest.mark.parametrize("sequence", ["flight_orbit", "flight_pass"])
def test_kitti_poses_match_the_truth_in_metres(synth_small, exported, sequence, capsys):
    ours = read_poses_txt(exported / sequence / "poses.txt")
    truth = relative_to_first(list(read_poses_txt(synth_small / "truth" / sequence / "cam_from_world.txt")))
    assert ours.shape == truth.shape == (60, 3, 4)
    valid = np.isfinite(ours).all(axis=(1, 2))
    assert valid.mean() >= 0.98
    translation = np.linalg.norm(ours[valid, :, 3] - truth[valid, :, 3], axis=1)
    rotation = [rotation_angle_deg(a[:, :3], b[:, :3]) for a, b in zip(ours[valid], truth[valid])]
    with capsys.disabled():
        print(f"\n{sequence} poses.txt vs truth (no alignment: metric, first-frame relative): translation "
              f"median {np.median(translation) * 1000:.1f} mm, rotation median {np.median(rotation):.3f} deg")
    # measured 16-33 mm over runs (multi-threaded SfM is not bit-reproducible); the first frame's own
    # error enters every relative pose
    assert np.median(translation) < 0.05 and np.median(rotation) < 0.3


def test_files_per_frame(exported):
    for sequence, count in (("flight_orbit", 60), ("dslr", 28)):
        folder = exported / sequence
        assert len(list(folder.glob("*.npy"))) == count and len(list(folder.glob("*.jpg"))) == count
        intrinsics = np.loadtxt(folder / "intrinsics.txt")
        assert intrinsics.shape == (3, 3) and intrinsics[2, 2] == 1
        assert (folder / "camera.yaml").is_file() and (folder / "not_registered.txt").is_file()
    assert (exported / "flight_orbit" / "metadata.csv").is_file()


def test_kitti_png_encoding():
    depth = np.array([[1.0, np.inf], [0.0, 80.25]], np.float32)
    png = kitti_png(depth)
    assert png.dtype == np.uint16 and png.tolist() == [[256, 0], [0, 20544]]


def test_min_pooling_keeps_the_nearest_depth_of_each_block():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1, 50, (48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.7] = np.inf
    pooled = min_pool_depth(depth, 32, 24)
    blocks = depth.reshape(24, 2, 32, 2).min(axis=(1, 3))  # an independent 2x2 block minimum
    assert np.array_equal(pooled, blocks)
    assert np.isinf(min_pool_depth(np.full((4, 4), np.inf), 2, 2)).all()


def test_resized_intrinsics_follow_the_image():
    camera = CameraModel("OPENCV", 640, 480, (500.0, 510.0, 320.5, 239.5, 0.1, -0.02, 0.001, 0.0))
    half = resized_camera(camera, 320)
    assert (half.width, half.height) == (320, 240)
    assert np.allclose(half.calibration_matrix(), np.diag([0.5, 0.5, 1]) @ camera.calibration_matrix())
    assert half.params[4:] == camera.params[4:]  # distortion acts on normalized coordinates


def test_visualization_grid_and_interpolated_border():
    image = np.full((48, 64, 3), 128, np.uint8)
    depth = np.full((48, 64), np.inf, np.float32)
    depth[10:20, 10:20] = 5.0
    occlusion = np.full((48, 64), 5.0, np.float32)
    plain = grid_frame(image, depth, occlusion, 1.0, 50.0, interpolated=False)
    marked = grid_frame(image, depth, occlusion, 1.0, 50.0, interpolated=True)
    assert plain.shape == (48, 64, 3)
    assert tuple(marked[0, 0]) == ORANGE_RGB and tuple(plain[0, 0]) != ORANGE_RGB
    assert plain[:24, 32:].any() and not plain[:3, 32:35].any()  # GT cell: colour only where GT is


def test_visualization_video_has_a_frame_per_exported_frame(exported):
    import cv2

    capture = cv2.VideoCapture(str(exported / "flight_pass" / "visualization.mp4"))
    assert capture.isOpened()
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == len(list((exported / "flight_pass").glob("*.npy")))
    ok, frame = capture.read()
    assert ok and frame.shape[:2] == (480, 640)


def test_flight_path_vectors_match_the_true_motion(synth_small, exported, capsys):
    """The pass flight moves forward: its FPV from poses.txt against the truth's own motion."""
    ours = {line.split()[0]: np.array(line.split()[1:], float)
            for line in (exported / "fpv.txt").read_text().splitlines()}
    listed = (exported / "test_files.txt").read_text().split()
    assert len(listed) >= 110 and all(name in listed for name in ours)
    seq = synth_small / "truth" / "flight_pass"
    poses = read_poses_txt(seq / "cam_from_world.txt")
    calibration = read_camera_yaml(seq / "camera.yaml").calibration_matrix()
    names = (seq / "frames.txt").read_text().split()
    errors = []
    for i in range(len(names) - 1):
        centers = [-p[:, :3].T @ p[:, 3] for p in (poses[i], poses[i + 1])]
        motion = poses[i][:, :3] @ (centers[1] - centers[0])
        true_pixel = (calibration @ motion)[:2] / motion[2]
        errors.append(np.linalg.norm(ours[f"flight_pass/{names[i]}.jpg"] - true_pixel))
    with capsys.disabled():
        print(f"\nflight_pass FPV vs truth: median {np.median(errors):.1f} px, p90 {np.quantile(errors, 0.9):.1f} px")
    assert len(errors) == 59 and np.median(errors) < 5


def test_evo_reads_poses_txt_and_matches_the_truth_after_alignment(synth_small, exported, tmp_path):
    from evo.core import metrics
    from evo.core.trajectory import PosePath3D
    from evo.tools import file_interface

    ours = file_interface.read_kitti_poses_file(str(exported / "flight_orbit" / "poses.txt"))
    truth_rows = relative_to_first(list(read_poses_txt(synth_small / "truth" / "flight_orbit" / "cam_from_world.txt")))
    np.savetxt(tmp_path / "truth.txt", truth_rows.reshape(-1, 12))
    truth = file_interface.read_kitti_poses_file(str(tmp_path / "truth.txt"))
    assert ours.num_poses == truth.num_poses == 60
    aligned = PosePath3D(poses_se3=ours.poses_se3)
    aligned.align(truth, correct_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((truth, aligned))
    assert ape.get_statistic(metrics.StatisticsType.rmse) < 0.03
