"""The depth renderer itself, fed the exact truth (mesh, poses, cameras): what it loses is its own."""

import tempfile
from collections import Counter
from pathlib import Path

import laspy
import numpy as np
import open3d as o3d
import pytest

from rdc.eval.truth import compare_depth
from rdc.io.cameras import read_camera_yaml
from rdc.io.poses import read_poses_txt
from rdc.steps.render_depth import FrameRenderer


@pytest.fixture(scope="module")
def exact_renderer(synth_small):
    las = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    lidar_from_scene = np.loadtxt(synth_small / "truth" / "lidar_from_scene.txt")
    xyz = np.stack([las.x, las.y, las.z], 1) - lidar_from_scene[:3, 3]
    mesh = o3d.io.read_triangle_mesh(str(synth_small / "truth" / "mesh.ply"))
    return FrameRenderer(xyz, [mesh], threshold_m=0.02)


@pytest.mark.parametrize("sequence", ["dslr", "flight_orbit", "flight_pass"])  # flight_pass: OPENCV
def test_ground_truth_from_exact_inputs(synth_small, exact_renderer, sequence, capsys):
    seq = synth_small / "truth" / sequence
    names = (seq / "frames.txt").read_text().split()
    poses = read_poses_txt(seq / "cam_from_world.txt")
    camera = read_camera_yaml(seq / "camera.yaml")
    totals = Counter()
    for index in range(0, len(names), 6):
        true_depth = np.load(seq / f"{names[index]}.npy")
        occlusion = exact_renderer.occlusion(camera, poses[index])
        hit = occlusion > 0
        # open3d intersects in float32: grazing rays are off by up to ~1e-4 of the depth
        assert (np.abs(occlusion[hit] - true_depth[hit]) / true_depth[hit]).max() < 5e-4
        depth = exact_renderer.ground_truth(camera, poses[index], occlusion)
        totals.update(compare_depth(depth, true_depth))
    within, ghost = totals["within_1pct"] / totals["compared"], totals["ghost"] / totals["gt"]
    over_empty = totals["over_empty"] / totals["gt"]
    with capsys.disabled():
        print(f"\n{sequence}: {totals['gt'] / totals['pixels']:.1%} of pixels with GT, {within:.3%} within 1 %, "
              f"{ghost:.3%} ghosts, {over_empty:.3%} over empty truth")
    assert within >= 0.995 and ghost < 0.001 and over_empty < 0.001


def test_frustum_culling_never_drops_a_point_of_the_view():
    from rdc.geometry.frustum import PointBlocks
    from rdc.geometry.poses import look_at

    rng = np.random.default_rng(0)
    xyz = rng.uniform(-50, 50, (200_000, 3)).astype(np.float32)
    blocks = PointBlocks(xyz, target_blocks=2000)
    for seed in range(5):
        center = rng.uniform(-30, 30, 3)
        rotation = look_at(center, rng.uniform(-30, 30, 3))
        pose = np.hstack([rotation, (-rotation @ center)[:, None]])
        cam = blocks.xyz.astype(float) @ rotation.T + pose[:, 3]
        x, y = cam[:, 0] / cam[:, 2] * 400 + 320, cam[:, 1] / cam[:, 2] * 400 + 240
        in_view = (cam[:, 2] > 0.05) & (x >= 0) & (x < 640) & (y >= 0) & (y < 480)  # brute force
        kept = np.zeros(len(xyz), bool)
        for part in blocks.chunks(blocks.visible(pose, (-0.801, 0.801), (-0.601, 0.601), 0.05), max_points=5000):
            kept[part] = True
        assert in_view.any() and (kept | ~in_view).all()
        assert kept.mean() < 0.6  # and it does cull


MODELS = [("SIMPLE_PINHOLE", [500.3, 320.1, 240.7]), ("PINHOLE", [500.3, 505.1, 320.1, 240.7]),
          ("SIMPLE_RADIAL", [500.3, 320.1, 240.7, -0.031]), ("RADIAL", [500.3, 320.1, 240.7, -0.031, 0.0123]),
          ("OPENCV", [500.3, 505.1, 320.1, 240.7, -0.031, 0.0123, 0.0011, -0.0007])]


@pytest.mark.parametrize("model, params", MODELS)
def test_the_one_pass_projection_is_colmaps_to_the_last_bit(model, params):
    """rdc.geometry.frustum's projection of the common models against pycolmap's img_from_cam, and its
    one-pass visibility against the path through pycolmap (points_in_view, img_from_cam, unoccluded):
    the same points, pixels and depths, bit for bit."""
    import pycolmap

    from rdc.geometry.frustum import PROJECTED_MODELS, img_from_cam, points_in_view, unoccluded, visible_in_view
    from rdc.geometry.poses import look_at

    rng = np.random.default_rng(1)
    camera_xyz = np.c_[rng.normal(0, 1, (200_000, 2)), rng.uniform(-1, 40, 200_000)]
    camera_xyz[:3, 2] = [0.0, 2.2e-16, 1e-12]  # on and just past COLMAP's limit
    colmap = pycolmap.Camera(model=model, width=640, height=480, params=params)
    expected = np.asarray(colmap.img_from_cam(camera_xyz))
    found = img_from_cam(camera_xyz, PROJECTED_MODELS[model], np.asarray(params, float))
    assert np.array_equal(found, expected, equal_nan=True)

    xyz = rng.uniform(-20, 20, (300_000, 3)).astype(np.float32)
    rotation = look_at(np.array([0.0, -30.0, 5.0]), np.zeros(3))
    translation = -rotation @ np.array([0.0, -30.0, 5.0])
    occlusion = rng.uniform(20, 45, (480, 640)).astype(np.float32)
    occlusion[rng.random((480, 640)) < 0.1] = 0.0  # no occluder there
    for keep in (False, True):
        index, points = points_in_view(xyz, rotation, translation, 0.05, 0.9)
        slow = unoccluded(np.asarray(colmap.img_from_cam(points)), points[:, 2], index, occlusion, 0.01, keep)
        fast = visible_in_view(xyz, rotation, translation, 0.05, 0.9, PROJECTED_MODELS[model],
                               np.asarray(params, float), occlusion, 0.01, keep)
        assert len(slow[0]) > 10_000 and all(np.array_equal(a, b) for a, b in zip(slow, fast))


@pytest.mark.parametrize("model, params", MODELS)
def test_the_views_of_the_scan_project_in_one_pass_as_through_pycolmap(model, params):
    """The scan rendered for the photos (rdc.geometry.scan_view: what register_lidar poses every image
    against) projects its points in one pass (frustum.pixels_in_image): the same points, pixels and
    depths as the camera transform, pycolmap's img_from_cam and the image bounds in numpy."""
    import pycolmap

    from rdc.geometry import scan_view
    from rdc.geometry.camera import CameraModel
    from rdc.geometry.frustum import points_in_view
    from rdc.geometry.poses import look_at

    rng = np.random.default_rng(2)
    xyz = np.r_[rng.uniform(-20, 20, (300_000, 3)), [[0.0, -29.9995, 5.0]]]  # one point just inside the near limit
    rotation = look_at(np.array([0.0, -30.0, 5.0]), np.zeros(3))
    pose = np.c_[rotation, -rotation @ np.array([0.0, -30.0, 5.0])]
    index, points = points_in_view(xyz, rotation, pose[:, 3], scan_view.MIN_DEPTH_M, np.inf)
    pixels = np.asarray(pycolmap.Camera(model=model, width=640, height=480, params=params).img_from_cam(points))
    inside = (pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < 640) & (pixels[:, 1] < 480)
    expected = (pixels[inside, 0].astype(np.int64), pixels[inside, 1].astype(np.int64),
                points[inside, 2].astype(np.float32), index[inside])
    found = scan_view._in_image(xyz, CameraModel(model, 640, 480, tuple(params)), pose)
    assert inside.sum() > 50_000 and all(np.array_equal(a, b) for a, b in zip(found, expected))


def test_the_depth_buffer_keeps_the_nearest_and_counts_every_point():
    from rdc.geometry.frustum import count_into, nearest_into

    rng = np.random.default_rng(2)
    flat = rng.integers(0, 1000, 50_000)
    z = rng.uniform(1, 50, 50_000).astype(np.float32)
    depth, expected = np.full(1000, np.inf, np.float32), np.full(1000, np.inf, np.float32)
    nearest_into(depth, flat, z)
    np.minimum.at(expected, flat, z)
    counts = np.zeros(1000, np.int32)
    count_into(counts, flat)
    assert np.array_equal(depth, expected) and np.array_equal(counts, np.bincount(flat, minlength=1000))


def test_confidence_counts_points_and_measures_the_distance_to_silhouettes(synth_small, exact_renderer):
    seq = synth_small / "truth" / "flight_orbit"
    pose = read_poses_txt(seq / "cam_from_world.txt")[10]
    camera = read_camera_yaml(seq / "camera.yaml")
    occlusion = exact_renderer.occlusion(camera, pose)
    counts = np.zeros((camera.height, camera.width), np.int32)
    depth = exact_renderer.ground_truth(camera, pose, occlusion, counts)
    assert (counts[np.isfinite(depth)] > 0).all() and counts.max() >= 2
    distance = exact_renderer.boundary_distance_px(occlusion)
    sky = occlusion == 0
    sky_beside_geometry = sky[1:-1] & (~sky[:-2] | ~sky[2:])  # a sky pixel under or over the scene
    assert sky_beside_geometry.any() and (distance[1:-1][sky_beside_geometry] == 0).all()
    # ground truth is never in the masked band just behind a silhouette: most of it lies farther
    assert np.median(distance[np.isfinite(depth)]) > exact_renderer.boundary_px


def test_colmap_vis_layout():
    import struct

    from rdc.io.colmap import write_fused_vis

    path = Path(tempfile.mkdtemp()) / "fused.ply.vis"
    write_fused_vis(path, np.array([0, 2, 3]), np.array([5, 7, 9]))
    assert path.read_bytes() == struct.pack("<QIIIII", 2, 2, 5, 7, 1, 9)
