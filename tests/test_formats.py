"""The export formats beside KITTI (export.formats), each read back by its own tools or checked against
its documented layout, and their geometry against the synthetic scene's true surface."""

import json
import os
import shutil
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap
import pytest
import yaml

from rdc.cli import main
from rdc.formats import eth3d, nerfstudio, tum
from rdc.formats.flow_files import read_flow
from rdc.io.cameras import read_camera_yaml
from rdc.io.poses import read_poses_txt

FORMATS = ["kitti", "colmap", "nerfstudio", "tum", "eth3d"]
VIDEOS = ("flight_orbit", "flight_pass")  # flight_pass: OPENCV distortion


@pytest.fixture(scope="module")
def exported(synth_small_rendered, module_folder):
    """The session's rendered workspace (hard links: every step replaces files, none edits one in
    place) exported with every format into its own output folder."""
    root = module_folder
    shutil.copytree(synth_small_rendered["workspace"], root / "workspace", copy_function=os.link,
                    ignore=shutil.ignore_patterns("logs", ".tmp-*", ".resume"))
    config = yaml.safe_load(Path(synth_small_rendered["_config_path"]).read_text())
    config.update(input=synth_small_rendered["input"], workspace=str(root / "workspace"), output=str(root / "output"))
    config.setdefault("export", {}).update(video=False, formats=FORMATS)
    (root / "scene.yaml").write_text(yaml.safe_dump(config))
    assert main(["run", "--config", str(root / "scene.yaml"), "--only", "export"]) == 0
    return root / "output"


@pytest.fixture(scope="module")
def distance_to_truth(synth_small, synth_small_rendered):
    """Distance (m) of dataset-frame points (the scan's local frame) to the true surface."""
    geo = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())
    local_from_scene = np.array(geo["origin_m"]) - np.loadtxt(Path(synth_small_rendered["workspace"]) / "centroid.txt")
    scene = o3d.t.geometry.RaycastingScene()
    mesh = o3d.io.read_triangle_mesh(str(synth_small / "truth" / "mesh.ply"))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return lambda points: scene.compute_distance(
        o3d.core.Tensor((np.asarray(points) - local_from_scene).astype(np.float32))).numpy()


def exported_frames(output, sequence):
    return sorted(p.stem for p in (output / sequence).glob("*.npy"))


def relative_to_first(cam_from_world):
    """first_from_cam of each pose (export's poses.txt convention)."""
    first = np.vstack([cam_from_world[0], [0, 0, 0, 1]])
    return np.array([(first @ np.linalg.inv(np.vstack([p, [0, 0, 0, 1]])))[:3] for p in cam_from_world])


def test_flow_in_the_dataset(exported):
    folder = exported / "flight_orbit" / "flow"
    pngs, npys = sorted(folder.glob("*.png")), sorted(folder.glob("*.npy"))
    assert len(pngs) == len(npys) == 59  # consecutive pairs of 60 frames
    from_png, from_npy = read_flow(pngs[10]), read_flow(npys[10])
    assert from_npy.shape == (480, 640, 2) and np.array_equal(np.isnan(from_png), np.isnan(from_npy))
    assert np.abs(from_png - from_npy)[np.isfinite(from_npy)].max() <= 1 / 128 + 1e-6
    described = yaml.safe_load((exported / "dataset.yaml").read_text())["optical_flow"]
    for video in VIDEOS:
        share = np.mean([np.isfinite(read_flow(p)[..., 0]).mean() for p in (exported / video / "flow").glob("*.npy")])
        assert described["sequences"][video][1]["pairs"] == len(list((exported / video / "flow").glob("*.png")))
        assert abs(described["sequences"][video][1]["pixel_share"] - share) < 1e-3
    assert "dslr" not in described["sequences"]


def test_colmap_model_reads_back_at_the_true_surface(exported, distance_to_truth, capsys):
    model = pycolmap.Reconstruction(str(exported / "colmap" / "sparse"))
    by_name = {model.image(i).name: model.image(i) for i in model.reg_image_ids()}
    for sequence in VIDEOS:
        frames = exported_frames(exported, sequence)
        names = [f"{sequence}/{f}.jpg" for f in frames]
        assert set(names) <= set(by_name) and all((exported / "colmap" / "images" / n).is_file() for n in names)
        poses = [np.asarray(by_name[n].cam_from_world().matrix()) for n in names]
        kitti = read_poses_txt(exported / sequence / "poses.txt")
        assert np.allclose(relative_to_first(poses), kitti[[int(f) for f in frames]], atol=1e-6)
    assert {model.camera(c).model.name for c in model.cameras} == {"PINHOLE"}
    assert len(by_name) == sum(len(exported_frames(exported, s)) for s in (*VIDEOS, "dslr"))
    xyz = np.array([p.xyz for p in model.points3D.values()])
    distance = distance_to_truth(xyz)
    with capsys.disabled():
        print(f"\ncolmap: {len(by_name)} images, {len(xyz)} ground-truth points, distance to the true surface "
              f"median {np.median(distance) * 1000:.1f} mm, "
              f"99th percentile {np.quantile(distance, 0.99) * 1000:.1f} mm")
    assert np.median(distance) < 0.03
    cfg = (exported / "colmap" / "stereo" / "patch-match.cfg").read_text().splitlines()
    assert cfg[0] in by_name and cfg[1] == "__auto__, 20"


def test_tum_trajectory_read_by_evo_and_depth_layout(exported):
    from evo.tools import file_interface

    for sequence in VIDEOS:
        folder = exported / "tum" / sequence
        trajectory = file_interface.read_tum_trajectory_file(str(folder / "groundtruth.txt"))
        frames = exported_frames(exported, sequence)
        assert trajectory.num_poses == len(frames)
        assert np.allclose(np.diff(trajectory.timestamps), 0.1, atol=1e-6)  # the videos' 10 fps
        world_from_cam = np.array(trajectory.poses_se3)
        cam_from_world = np.array([np.linalg.inv(p)[:3] for p in world_from_cam])
        kitti = read_poses_txt(exported / sequence / "poses.txt")
        assert np.allclose(relative_to_first(cam_from_world), kitti[[int(f) for f in frames]], atol=1e-6)
        associations = [line.split() for line in (folder / "associations.txt").read_text().splitlines()]
        depth_names = [line.split()[1] for line in (folder / "depth.txt").read_text().splitlines()
                       if not line.startswith("#")]
        assert [a[3] for a in associations] == depth_names and len(depth_names) == len(frames)
        depth_m = np.load(exported / sequence / f"{frames[5]}.npy")
        png = cv2.imread(str(folder / associations[5][3]), cv2.IMREAD_UNCHANGED)
        assert png.dtype == np.uint16 and (folder / associations[5][1]).is_file()
        fits = np.isfinite(depth_m) & (np.round(depth_m * tum.DEPTH_FACTOR) <= 65535)
        assert np.allclose(png[fits] / tum.DEPTH_FACTOR, depth_m[fits], atol=0.5 / tum.DEPTH_FACTOR)
        assert (png[~fits] == 0).all()


def test_nerfstudio_transforms_follow_the_documented_schema(exported, distance_to_truth):
    """docs.nerf.studio's data conventions: camera_model, fl_x, fl_y, cx, cy, w, h and the distortion
    at the top; per frame file_path, depth_file_path and transform_matrix (camera-to-world, OpenGL
    axes: +x right, +y up, looking along -z); depth in millimetres (depth_unit_scale_factor 1e-3)."""
    for sequence in VIDEOS:
        folder = exported / "nerfstudio" / sequence
        transforms = json.loads((folder / "transforms.json").read_text())
        assert transforms["camera_model"] == "OPENCV"
        camera = read_camera_yaml(exported / sequence / "camera.yaml")
        assert (transforms["w"], transforms["h"]) == (camera.width, camera.height)
        assert {"fl_x", "fl_y", "cx", "cy", "k1", "k2", "p1", "p2"} <= set(transforms)
        points = []
        for frame in transforms["frames"][::10]:
            assert (folder / frame["file_path"]).is_file()
            c2w = np.array(frame["transform_matrix"])
            assert c2w.shape == (4, 4) and np.allclose(c2w[3], [0, 0, 0, 1])
            assert np.allclose(c2w[:3, :3] @ c2w[:3, :3].T, np.eye(3), atol=1e-9)
            depth_mm = cv2.imread(str(folder / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
            # pixels near the principal point (distortion negligible there), through nerfstudio's
            # pinhole ray convention, into the world
            rows, cols = np.nonzero(depth_mm > 0)
            near = (np.abs(cols + 0.5 - transforms["cx"]) < 40) & (np.abs(rows + 0.5 - transforms["cy"]) < 40)
            rows, cols = rows[near], cols[near]
            rays = np.stack([(cols + 0.5 - transforms["cx"]) / transforms["fl_x"],
                             -(rows + 0.5 - transforms["cy"]) / transforms["fl_y"], -np.ones(len(rows))], axis=1)
            points.append(rays * depth_mm[rows, cols, None] / 1000 @ c2w[:3, :3].T + c2w[:3, 3])
        distance = distance_to_truth(np.concatenate(points))
        assert len(distance) > 100 and np.median(distance) < 0.03


def test_eth3d_depth_bin_reads_back_at_the_true_surface(exported, distance_to_truth):
    for sequence in VIDEOS:
        folder = exported / "eth3d" / sequence
        model = pycolmap.Reconstruction(str(folder / "calibration"))
        camera = next(iter(model.cameras.values()))
        assert camera.model.name == "PINHOLE"
        points = []
        for image_id in sorted(model.reg_image_ids())[::10]:
            image = model.image(image_id)
            assert (folder / "images" / image.name).is_file()
            path = folder / "ground_truth_depth" / f"{Path(image.name).stem}.bin"
            assert path.stat().st_size == camera.width * camera.height * 4
            depth_m = eth3d.read_depth_bin(path, camera.width, camera.height)
            rows, cols = np.nonzero(np.isfinite(depth_m))
            rays = np.asarray(camera.cam_from_img(np.stack([cols + 0.5, rows + 0.5], axis=1)))
            points_cam = np.hstack([rays, np.ones((len(rays), 1))]) * depth_m[rows, cols, None]
            pose = np.asarray(image.cam_from_world().matrix())
            points.append((points_cam - pose[:, 3]) @ pose[:, :3])
        distance = distance_to_truth(np.concatenate(points))
        assert np.median(distance) < 0.03 and np.mean(distance < 0.1) > 0.99


def test_nerfstudio_refuses_a_camera_it_cannot_describe():
    from rdc.errors import UserError
    from rdc.geometry.camera import CameraModel

    fov = CameraModel("FOV", 64, 48, (50.0, 50.0, 32.0, 24.0, 0.9))
    with pytest.raises(UserError, match="export.formats: nerfstudio has no camera model for COLMAP's FOV"):
        nerfstudio.intrinsics(fov)
    radial = nerfstudio.intrinsics(CameraModel("SIMPLE_RADIAL", 64, 48, (50.0, 32.0, 24.0, -0.1)))
    assert radial["camera_model"] == "OPENCV" and radial["k1"] == -0.1 and radial["fl_y"] == 50.0


def test_the_disk_check_counts_the_flow_and_the_formats(synth_small, exported):
    """rdc check's disk estimate grows, with the flow (stride 1) and the four formats, by about what this
    export and render_flow actually wrote (within 25 %)."""
    from rdc.preflight import _photo_groups, _videos, estimate, photo_group_info, video_info

    source = synth_small / "input"
    groups = [photo_group_info(name, images) for name, images in _photo_groups(source / "Pictures").items()]
    videos = [video_info(path) for path in _videos(source / "Videos")]
    base = {"workspace": str(exported.parent / "workspace")}
    plain = estimate([], groups, videos, {**base, "render_flow": {"strides": []}, "export": {"formats": ["kitti"]}})
    full = estimate([], groups, videos, {**base, "render_flow": {"strides": [1]}, "export": {"formats": FORMATS}})
    folders = [exported / name for name in FORMATS[1:]] + [exported / video / "flow" for video in VIDEOS]
    folders.append(exported.parent / "workspace" / "flow")
    # each file once, the KITTI part's images that the formats link to left out
    kitti = {p.stat().st_ino for p in exported.rglob("*") if p.is_file() and p.parts[len(exported.parts)]
             not in FORMATS and "flow" not in p.parts}
    sizes = {p.stat().st_ino: p.stat().st_size for folder in folders for p in folder.rglob("*") if p.is_file()}
    written_gb = sum(size for inode, size in sizes.items() if inode not in kitti) / 1e9
    predicted_gb = full["disk_gb"] - plain["disk_gb"]
    print(f"\nflow and formats: predicted {predicted_gb:.3f} GB, written {written_gb:.3f} GB")
    assert abs(predicted_gb / written_gb - 1) < 0.25


def test_depth_too_far_for_16_bits_is_counted_and_said(tmp_path, caplog):
    """TUM's 1/5000 m steps end at 13.107 m: a farther ground-truth pixel is 0 in the PNG, and the
    export says which share of the ground truth that is."""
    from rdc.formats.common import Uint16DepthPngs

    depth_m = np.array([[1.0, 13.0, 20.0, np.nan]], np.float32)
    pngs = Uint16DepthPngs(tum.DEPTH_FACTOR)
    pngs.write(tmp_path / "depth" / "0.png", depth_m)
    written = cv2.imread(str(tmp_path / "depth" / "0.png"), cv2.IMREAD_UNCHANGED)
    assert written.dtype == np.uint16 and written.tolist() == [[5000, 65000, 0, 0]]
    with caplog.at_level("WARNING", logger="rdc"):
        pngs.warn("tum/seq")
    assert "tum/seq: 33.3% of the ground-truth pixels lie beyond 13.107 m" in caplog.text


def test_flow_files_png_only(synth_small_rendered, tmp_path):
    """export.flow_files: [png] writes the KITTI PNGs alone, and rdc eval --flow takes them as ground
    truth: render_flow's exact float flow as the prediction scores within the PNG's rounding (1/64 px
    steps: at most 1/128 px a component), every pixel predicted, no outlier."""
    from rdc.eval.flow import evaluate_flow
    from rdc.formats.flow_files import export_flow, read_sparse
    from rdc.steps.export import flow_block

    workspace = Path(synth_small_rendered["workspace"])
    target, prediction = tmp_path / "dataset" / "flight_orbit", tmp_path / "pred" / "flight_orbit"
    pairs = export_flow(target, workspace / "flow" / "flight_orbit", workspace / "depth" / "flight_orbit", 640, 480,
                        ("png",))
    assert pairs == 59 and len(list((target / "flow").glob("*.png"))) == 59
    assert not list((target / "flow").glob("*.npy"))
    prediction.mkdir(parents=True)
    for exact in (workspace / "flow" / "flight_orbit" / "stride_1").glob("*.npz"):
        np.save(prediction / f"{exact.stem}.npy", read_sparse(exact))
    scores = evaluate_flow(tmp_path / "dataset", {"exact": tmp_path / "pred"}, tmp_path / "eval")["exact"]
    assert 0 < scores["EPE"] <= np.sqrt(2) / 128 and scores["Fl-all"] == 0 and scores["density"] == 1
    block = flow_block(workspace / "flow" / "report.json", ["flight_orbit"], ["png"])
    assert block["files"].startswith("<sequence>/flow/<t>.png (k = 1)")
    assert flow_block(workspace / "flow" / "report.json", ["flight_orbit"], []) == "none"
