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
def test_the_one_pass_projection_is_colmaps_to_the_last_bit(model, params, monkeypatch):
    """rdc.geometry.frustum's projection of the common models against pycolmap's img_from_cam, and its
    one-pass visibility against the path through pycolmap (points_in_view, img_from_cam, unoccluded):
    the same points, pixels and depths, bit for bit."""
    import pycolmap

    from rdc.geometry import frustum
    from rdc.geometry.frustum import (PROJECTED_MODELS, img_from_cam, points_in_view, unoccluded, visible_in_slices,
                                      visible_in_view)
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
        # in threads, over two slices cut into pieces of 50,000 points, joined in order: the same arrays
        monkeypatch.setattr(frustum, "PIECE_POINTS", 50_000)
        monkeypatch.setattr(frustum, "MIN_THREADED_POINTS", 0)
        parts = list(visible_in_slices(xyz, [slice(0, 120_000), slice(120_000, 300_000)], rotation, translation,
                                       0.05, 0.9, PROJECTED_MODELS[model], np.asarray(params, float), occlusion,
                                       0.01, keep, threads=3))
        threaded = [np.concatenate(arrays) for arrays in zip(*parts)]
        assert len(parts) == 3 + 4 and all(a.dtype == b.dtype and np.array_equal(a, b) for a, b in zip(fast, threaded))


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
    camera = CameraModel(model, 640, 480, tuple(params))
    radius2 = scan_view.normalized_view(camera)[2]  # the image's corners, undistorted
    index, points = points_in_view(xyz, rotation, pose[:, 3], scan_view.MIN_DEPTH_M, radius2)
    pixels = np.asarray(pycolmap.Camera(model=model, width=640, height=480, params=params).img_from_cam(points))
    inside = (pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < 640) & (pixels[:, 1] < 480)
    expected = (pixels[inside, 0].astype(np.int64), pixels[inside, 1].astype(np.int64),
                points[inside, 2].astype(np.float32), index[inside])
    found = scan_view._in_image(xyz, camera, pose)
    assert inside.sum() > 50_000 and all(np.array_equal(a, b) for a, b in zip(found, expected))


def test_a_point_far_outside_the_view_is_not_folded_into_it_by_the_lens_polynomial():
    """With k1 < 0, OPENCV's distortion polynomial maps a ray 1.9 units off the axis (62 deg, far
    beyond a 640 px image at f = 1000) back into the image: the scan's views do not render it."""
    import pycolmap

    from rdc.geometry import scan_view
    from rdc.geometry.camera import CameraModel

    params = [1000.0, 1000.0, 320.0, 240.0, -0.3, 0.0, 0.0, 0.0]
    folded = np.asarray(pycolmap.Camera(model="OPENCV", width=640, height=480, params=params)
                        .img_from_cam(np.array([[1.9, 0.0, 1.0]])))[0]
    assert 0 <= folded[0] < 640 and 0 <= folded[1] < 480  # where the polynomial alone would put it
    xyz = np.array([[1.9, 0.0, 1.0], [0.1, 0.05, 1.0]])
    columns, rows, depth, index = scan_view._in_image(xyz, CameraModel("OPENCV", 640, 480, tuple(params)),
                                                      np.c_[np.eye(3), np.zeros(3)])
    assert index.tolist() == [1]


@pytest.mark.parametrize("model, params", MODELS)
def test_a_view_of_an_indexed_scan_renders_exactly_the_whole_scans_view(model, params, monkeypatch):
    """A cloud of at least frustum.INDEX_MIN_POINTS is indexed in blocks and a view projects only the
    blocks its frustum may see: the same points, pixels and depths as the whole pass (as sets: the
    blocks come in their own order), and the same render, colour, depth and winning point per pixel."""
    from rdc.geometry import frustum, scan_view
    from rdc.geometry.camera import CameraModel
    from rdc.geometry.poses import look_at

    rng = np.random.default_rng(5)
    ground = np.c_[rng.uniform(-60, 60, (250_000, 2)), rng.normal(0, 0.05, 250_000)]
    boxes = rng.uniform(-20, 20, (50_000, 3)) * [1, 1, 0.2] + [0, 0, 4]
    xyz, rgb = np.r_[ground, boxes], rng.uniform(0, 1, (300_000, 3))
    centre = np.array([-25.0, -30.0, 12.0])
    rotation = look_at(centre, np.array([0.0, 0.0, 0.0]))
    pose = np.c_[rotation, -rotation @ centre]
    camera = CameraModel(model, 640, 480, tuple(params))
    whole_pass = scan_view._in_image(xyz, camera, pose)
    whole_view = scan_view.render_scan(xyz, rgb, camera, pose, 0.2)
    whole_fine = scan_view.render_scan(xyz, rgb, camera, pose, 0.02)  # no squares: the centre's point wins
    monkeypatch.setattr(frustum, "INDEX_MIN_POINTS", 1000)
    blocks = frustum.point_index(xyz)
    seen = blocks.visible(pose, *scan_view.normalized_view(camera)[:2], scan_view.MIN_DEPTH_M)
    indexed_pass = scan_view._in_image(xyz, camera, pose)
    indexed_view = scan_view.render_scan(xyz, rgb, camera, pose, 0.2)
    indexed_fine = scan_view.render_scan(xyz, rgb, camera, pose, 0.02)
    assert 0 < len(seen) < 0.7 * len(blocks.starts) and len(whole_pass[3]) > 20_000
    assert set(zip(*(a.tolist() for a in whole_pass))) == set(zip(*(a.tolist() for a in indexed_pass)))
    assert all(np.array_equal(getattr(whole_view, name), getattr(indexed_view, name))
               and np.array_equal(getattr(whole_fine, name), getattr(indexed_fine, name))
               for name in ("image", "depth_m", "winner"))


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
