"""The `indoor` preset end to end: what real handheld captures do (rolled cameras, no ground plane
seen from above, plain walls, an EXIF focal 5-10 % off, a scan with shadows, no GPS)."""

from pathlib import Path

import numpy as np
import pycolmap
import pytest

from rdc.config import load_config
from rdc.geometry.poses import rotation_angle_deg
from rdc.geometry.sim3 import Sim3
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline


def _camera_errors(root: Path) -> np.ndarray:
    """(N, 2) centre error (scene metres) and rotation error (deg) of every registered image."""
    ws = root / "workspace"
    local_from_scene = Sim3(1.0, np.eye(3), -np.loadtxt(ws / "centroid.txt")).compose(
        Sim3.from_matrix(np.loadtxt(root / "truth" / "lidar_from_scene.txt")))
    lidar_from_model = Sim3.from_matrix(np.loadtxt(ws / "registration" / "lidar_from_model.txt"))
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    center = lambda pose: -pose[:, :3].T @ pose[:, 3]  # noqa: E731
    errors = []
    for sequence in ("phone_photos", "walk"):
        names = (root / "truth" / sequence / "frames.txt").read_text().split()
        for name, pose in zip(names, read_poses_txt(root / "truth" / sequence / "cam_from_world.txt")):
            for image_name in (f"pictures/{sequence}/{name}.jpg", f"videos/{sequence}/frames/{name}.jpg"):
                image = model.find_image_with_name(image_name)
                if image is None:
                    continue
                estimated = lidar_from_model.transform_cam_from_world(np.asarray(image.cam_from_world().matrix()))
                true = local_from_scene.transform_cam_from_world(pose)
                errors.append((np.linalg.norm(center(estimated) - center(true)) / local_from_scene.scale,
                               rotation_angle_deg(estimated[:, :3], true[:, :3])))
    return np.array(errors)


@pytest.mark.slow
def test_indoor_preset_end_to_end(tmp_path, capsys):
    from rdc.synth.generate import generate

    generate(tmp_path, preset="indoor", seed=0)
    Pipeline(load_config(tmp_path / "scene.yaml")).run()
    errors = _camera_errors(tmp_path)
    relative, coverage = [], []
    for produced in sorted((tmp_path / "workspace" / "depth").glob("*/*.npy")):
        true_m = np.load(tmp_path / "truth" / produced.parent.name / produced.name)
        depth_m = np.load(produced)
        both = np.isfinite(depth_m) & np.isfinite(true_m)
        relative.append((depth_m[both] - true_m[both]) / true_m[both])
        coverage.append(both.sum() / np.isfinite(true_m).sum())
    relative = np.concatenate(relative)
    figures = {"median": np.median(np.abs(relative)), "within_5pct": np.mean(np.abs(relative) <= 0.05),
               "within_1pct": np.mean(np.abs(relative) <= 0.01), "ghosts": np.mean(relative > 0.05)}
    with capsys.disabled():
        print(f"\nindoor: {len(errors)} images, centre error median {np.median(errors[:, 0]) * 1000:.1f} mm, "
              f"rotation median {np.median(errors[:, 1]):.3f} deg; GT median |rel| {figures['median']:.3%}, "
              f"within 5 % {figures['within_5pct']:.2%}, within 1 % {figures['within_1pct']:.2%}, ghosts "
              f"{figures['ghosts']:.3%}, GT on {np.mean(coverage):.1%} of the pixels that see a surface")
    assert np.median(errors[:, 0]) < 0.01 and np.median(errors[:, 1]) < 0.2
    assert figures["median"] <= 0.015 and figures["within_5pct"] >= 0.90 and figures["ghosts"] < 0.005
    assert np.mean(coverage) >= 0.30  # measured 31.0 % (1.5M-point scan; 9.6 % with 400k points)
