"""The `indoor` preset end to end: what real handheld captures do (rolled cameras, no ground plane
seen from above, plain walls, an EXIF focal 5-10 % off, a scan with shadows, no GPS)."""

from pathlib import Path

import cv2
import numpy as np
import pycolmap
import pytest
import yaml

from rdc.config import load_config
from rdc.geometry.poses import rotation_angle_deg
from rdc.geometry.sim3 import Sim3
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline


def _camera_errors(root: Path, rendered: bool = False) -> np.ndarray:
    """(N, 2) centre error (scene metres) and rotation error (deg) of every SfM image through the
    similarity, or (`rendered`) of every frame at the pose its ground truth was rendered at."""
    from rdc.report_summary import rendered_poses

    ws = root / "workspace"
    local_from_scene = Sim3(1.0, np.eye(3), -np.loadtxt(ws / "centroid.txt")).compose(
        Sim3.from_matrix(np.loadtxt(root / "truth" / "lidar_from_scene.txt")))
    lidar_from_model = Sim3.from_matrix(np.loadtxt(ws / "registration" / "lidar_from_model.txt"))
    model = pycolmap.Reconstruction(str(ws / "georegistered" / "model"))
    at_render = rendered_poses(ws) if rendered else {}
    center = lambda pose: -pose[:, :3].T @ pose[:, 3]  # noqa: E731
    errors = []
    for sequence in ("phone_photos", "walk"):
        names = (root / "truth" / sequence / "frames.txt").read_text().split()
        for name, pose in zip(names, read_poses_txt(root / "truth" / sequence / "cam_from_world.txt")):
            if rendered:
                estimated = at_render.get(sequence, {}).get(name)
            else:
                image = next(filter(None, (model.find_image_with_name(n) for n in (
                    f"pictures/{sequence}/{name}.jpg", f"videos/{sequence}/frames/{name}.jpg"))), None)
                estimated = None if image is None else lidar_from_model.transform_cam_from_world(
                    np.asarray(image.cam_from_world().matrix()))
            if estimated is None:
                continue
            true = local_from_scene.transform_cam_from_world(pose)
            errors.append((np.linalg.norm(center(estimated) - center(true)) / local_from_scene.scale,
                           rotation_angle_deg(estimated[:, :3], true[:, :3])))
    return np.array(errors)


def _depth_figures(root: Path, measured_only: bool) -> dict:
    relative, coverage = [], []
    for produced in sorted((root / "workspace" / "depth").glob("*/*.npy")):
        true_m = np.load(root / "truth" / produced.parent.name / produced.name)
        depth_m = np.load(produced)
        if measured_only:
            mask = cv2.imread(str(produced.parent / "measured" / f"{produced.stem}.png"), cv2.IMREAD_GRAYSCALE) > 0
            depth_m = np.where(mask, depth_m, np.inf)
        both = np.isfinite(depth_m) & np.isfinite(true_m)
        relative.append((depth_m[both] - true_m[both]) / true_m[both])
        coverage.append(both.sum() / np.isfinite(true_m).sum())
    relative = np.concatenate(relative)
    return {"median": np.median(np.abs(relative)), "within_5pct": np.mean(np.abs(relative) <= 0.05),
            "within_1pct": np.mean(np.abs(relative) <= 0.01), "ghosts": np.mean(relative > 0.05),
            "coverage": np.mean(coverage)}


@pytest.mark.slow
def test_indoor_preset_end_to_end(tmp_path, capsys):
    """Dense ground truth (issue 14: the scan's three stations give the mesh their lines of sight),
    and its measured pixels alone (what sparse ground truth is)."""
    from rdc.synth.generate import generate

    generate(tmp_path, preset="indoor", seed=0)
    config = yaml.safe_load((tmp_path / "scene.yaml").read_text())
    config["render_depth"] = {**config.get("render_depth", {}), "density": "dense"}
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    Pipeline(load_config(tmp_path / "scene.yaml")).run()
    errors, rendered = _camera_errors(tmp_path), _camera_errors(tmp_path, rendered=True)
    with capsys.disabled():
        print(f"\nindoor: {len(errors)} SfM images through the similarity, centre error median "
              f"{np.median(errors[:, 0]) * 1000:.1f} mm, rotation median {np.median(errors[:, 1]):.3f} deg; "
              f"{len(rendered)} frames at their ground truth's pose: {np.median(rendered[:, 0]) * 1000:.1f} mm, "
              f"{np.median(rendered[:, 1]):.3f} deg")
    assert np.median(errors[:, 0]) < 0.01 and np.median(errors[:, 1]) < 0.2
    assert np.median(rendered[:, 0]) < 0.01 and np.median(rendered[:, 1]) < 0.2
    for label, measured_only in (("dense", False), ("measured", True)):
        figures = _depth_figures(tmp_path, measured_only)
        with capsys.disabled():
            print(f"indoor {label}: GT median |rel| {figures['median']:.3%}, within 5 % {figures['within_5pct']:.2%}, "
                  f"within 1 % {figures['within_1pct']:.2%}, ghosts {figures['ghosts']:.3%}, GT on "
                  f"{figures['coverage']:.1%} of the pixels that see a surface")
        assert figures["median"] <= 0.015 and figures["within_5pct"] >= 0.90
    dense, measured = _depth_figures(tmp_path, False), _depth_figures(tmp_path, True)
    # at the pipeline's poses (5.7 mm, 0.064 deg median): 72.9 % dense, 96.1 % within 1 %, ghosts
    # 0.024 %; measured 31.5 %, 97.5 %, 0.013 % (indoors 1 % is 2-3 cm: millimetres of pose error count)
    assert dense["coverage"] >= 0.60 and dense["within_1pct"] >= 0.94 and dense["ghosts"] < 0.002
    assert measured["within_1pct"] >= 0.96 and measured["ghosts"] < 0.001
    assert measured["coverage"] >= 0.30  # issue 13: measured 31.0 % (1.5M-point scan; 9.6 % with 400k points)
    # the same cloud and mesh at the true poses: issue 14's bounds for the ground truth itself
    true_dense, true_measured = _true_pose_figures(tmp_path)
    with capsys.disabled():
        print(f"indoor at the true poses: dense {true_dense['within_1pct']:.2%} within 1 %, ghosts "
              f"{true_dense['ghosts']:.3%}, on {true_dense['coverage']:.1%}; measured "
              f"{true_measured['within_1pct']:.2%}")
    assert true_dense["coverage"] >= 0.60 and true_dense["within_1pct"] >= 0.99 and true_dense["ghosts"] < 0.002
    assert true_measured["within_1pct"] >= 0.995


def _true_pose_figures(root: Path) -> tuple[dict, dict]:
    """Dense and measured ground truth of every 5th walk frame from the workspace's own cloud and
    occlusion mesh, rendered at the true poses (what is left is the ground truth's own error)."""
    import open3d as o3d

    from rdc.io.cameras import read_camera_yaml
    from rdc.io.pointcloud import read_point_cloud
    from rdc.steps.render_depth import FrameRenderer

    ws = root / "workspace"
    local_from_scene = Sim3(1.0, np.eye(3), -np.loadtxt(ws / "centroid.txt")).compose(
        Sim3.from_matrix(np.loadtxt(root / "truth" / "lidar_from_scene.txt")))
    meshes = [o3d.io.read_triangle_mesh(str(ws / "occlusion" / name)) for name in ("mesh.ply", "splats.ply")]
    renderer = FrameRenderer(read_point_cloud(ws / "lidar" / "cloud.ply").xyz, meshes, 0.01, dense_support=2.0)
    seq = root / "truth" / "walk"
    names, camera = (seq / "frames.txt").read_text().split(), read_camera_yaml(seq / "camera.yaml")
    out = {True: ([], []), False: ([], [])}
    for index, pose in list(enumerate(read_poses_txt(seq / "cam_from_world.txt")))[::5]:
        local_pose = local_from_scene.transform_cam_from_world(pose)
        depth_m, measured = renderer.dense_ground_truth(camera, local_pose, renderer.occlusion(camera, local_pose))
        true_m = np.load(seq / f"{names[index]}.npy")
        for measured_only in (True, False):
            shown = np.where(measured, depth_m, np.inf) if measured_only else depth_m
            both = np.isfinite(shown) & np.isfinite(true_m)
            out[measured_only][0].append((shown[both] - true_m[both]) / true_m[both])
            out[measured_only][1].append(both.sum() / np.isfinite(true_m).sum())
    figures = {}
    for measured_only, (relative, coverage) in out.items():
        relative = np.concatenate(relative)
        figures[measured_only] = {"within_1pct": np.mean(np.abs(relative) <= 0.01), "ghosts": np.mean(relative > 0.05),
                                  "coverage": np.mean(coverage)}
    return figures[False], figures[True]
