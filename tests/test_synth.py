"""The synthetic scene's truth is self-consistent: depth, poses, mesh, lidar and GPS agree."""

import cv2
import laspy
import numpy as np
import open3d as o3d
import pandas as pd
import pytest
import yaml

from rdc.io.cameras import read_camera_yaml
from rdc.io.geo import wgs84_to_projected
from rdc.io.poses import read_poses_txt


def _mesh_distance(mesh_path):
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
    return lambda pts: scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def _segment_distance(points, p, q):
    pq = q - p
    s = np.clip(np.sum((points - p) * pq, -1) / np.sum(pq * pq, -1), 0, 1)
    return np.linalg.norm(points - (p + s[..., None] * pq), axis=-1)


def _exact_mesh_distance(mesh_path):
    """Brute-force float64 point-to-triangle distance to every triangle (open3d's is float32)."""
    mesh = o3d.io.read_triangle_mesh(str(mesh_path))
    tri = np.asarray(mesh.vertices)[np.asarray(mesh.triangles)]  # (T, 3, 3)
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)

    def distance(points):
        out = []
        for chunk in np.array_split(points, max(1, len(points) // 200)):
            pts = chunk[:, None, :]  # (N, 1, 3) against (T, 3)
            plane = np.sum((pts - a) * normal, -1)
            foot = pts - plane[..., None] * normal
            inside = np.ones(plane.shape, bool)
            for p, q in ((a, b), (b, c), (c, a)):  # the foot is on the inner side of every edge
                inside &= np.sum(np.cross(q - p, foot - p) * normal, -1) >= 0
            edges = np.min([_segment_distance(pts, p, q) for p, q in ((a, b), (b, c), (c, a))], axis=0)
            out.append(np.where(inside, np.abs(plane), edges).min(axis=1))
        return np.concatenate(out)

    return distance


def _sequence(root, name):
    seq = root / "truth" / name
    frames = seq.joinpath("frames.txt").read_text().split()
    return seq, frames, read_poses_txt(seq / "cam_from_world.txt"), read_camera_yaml(seq / "camera.yaml")


def test_layout_is_what_a_user_brings(synth_small):
    root = synth_small
    config = yaml.safe_load((root / "scene.yaml").read_text())
    assert config["input"] == "input" and config["crs"] == "EPSG:2154"
    photos = sorted((root / "input" / "Pictures" / "dslr").glob("*.jpg"))
    assert len(photos) >= 20
    videos = sorted((root / "input" / "Videos").glob("*.mp4"))
    assert [v.stem for v in videos] == ["flight_orbit", "flight_pass"]
    for video in videos:
        table = pd.read_csv(video.with_name(video.stem + "_metadata.csv"))
        capture = cv2.VideoCapture(str(video))
        assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == len(table)
        assert {"frame", "time_us", "latitude", "longitude", "altitude", "qw", "qx", "qy", "qz"} <= set(table)
    assert read_camera_yaml(root / "truth" / "flight_pass" / "camera.yaml").model == "OPENCV"


@pytest.mark.parametrize("name", ["dslr", "flight_orbit", "flight_pass"])
def test_lifted_pixels_land_on_the_mesh(synth_small, name):
    seq, frames, poses, camera = _sequence(synth_small, name)
    assert len(frames) == len(poses)
    distance = _exact_mesh_distance(synth_small / "truth" / "mesh.ply")
    rays = camera.pixel_rays().reshape(-1, 3)
    rng = np.random.default_rng(0)
    for index in rng.choice(len(frames), 4, replace=False):
        depth_m = np.load(seq / f"{frames[index]}.npy").ravel()
        assert depth_m.dtype == np.float32
        valid = np.flatnonzero(np.isfinite(depth_m))
        assert len(valid) > 0.3 * depth_m.size
        pick = rng.choice(valid, 2000, replace=False)
        points_cam = rays[pick] * depth_m[pick, None]
        rotation, translation = poses[index][:, :3], poses[index][:, 3]
        points_world = (points_cam - translation) @ rotation
        assert distance(points_world).max() < 1e-4


def test_sky_pixels_are_inf(synth_small):
    seq, frames, _, _ = _sequence(synth_small, "flight_orbit")
    depth_m = np.load(seq / f"{frames[0]}.npy")
    assert np.isinf(depth_m).any() and not np.isnan(depth_m).any() and (depth_m[np.isfinite(depth_m)] > 0).all()


def test_lidar_lies_on_the_mesh_within_noise_in_projected_coordinates(synth_small):
    las = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    xyz = np.stack([las.x, las.y, las.z], 1)
    assert xyz[:, :2].min() > 1e5  # real-world projected coordinates: float32 would lose cm
    lidar_from_scene = np.loadtxt(synth_small / "truth" / "lidar_from_scene.txt")
    scene_pts = (xyz - lidar_from_scene[:3, 3]) @ np.linalg.inv(lidar_from_scene[:3, :3]).T
    noise_m = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())["lidar_noise_m"]
    d = _mesh_distance(synth_small / "truth" / "mesh.ply")(scene_pts)
    assert len(d) >= 150_000
    assert np.median(d) < noise_m
    assert np.quantile(d, 0.999) < 5 * noise_m
    assert np.median(d) > 0.3 * noise_m  # the noise is really there


def test_gps_converts_back_to_the_true_centres_within_noise(synth_small):
    geo = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())
    for name in ("flight_orbit", "flight_pass"):
        _, frames, poses, _ = _sequence(synth_small, name)
        table = pd.read_csv(synth_small / "input" / "Videos" / f"{name}_metadata.csv")
        xyz = wgs84_to_projected(table.latitude, table.longitude, table.altitude, geo["crs"])
        local = xyz - np.array(geo["origin_m"])
        centers = np.array([-p[:, :3].T @ p[:, 3] for p in poses])
        error = np.linalg.norm(local - centers, axis=1)
        assert np.median(error) < 3.0 and error.max() < 8.0
        assert np.median(error) > 0.1  # consumer-grade GPS, not the truth


def test_no_two_faces_share_a_texture(synth_small):
    from rdc.synth.scene import build_scene

    scene = build_scene(np.random.default_rng(3))
    textures = [t for t in scene.textures]
    small = [cv2.resize(t, (16, 16)).ravel() for t in textures]
    for i in range(len(small)):
        for j in range(i + 1, len(small)):
            assert np.abs(small[i] - small[j]).mean() > 0.01


def test_no_gps_scene_has_no_position_and_a_random_similarity_scan(synth_small_no_gps):
    from rdc.io.exif import read_exif

    scene = synth_small_no_gps
    for csv in (scene / "input" / "Videos").glob("*_metadata.csv"):
        assert set(pd.read_csv(csv).columns) == {"frame", "time_us"}
    photo = next((scene / "input" / "Pictures" / "dslr").glob("*.jpg"))
    assert "latitude" not in read_exif(photo)
    lidar_from_scene = np.loadtxt(scene / "truth" / "lidar_from_scene.txt")
    scale = np.cbrt(np.linalg.det(lidar_from_scene[:3, :3]))
    rotation = lidar_from_scene[:3, :3] / scale
    assert 0.2 <= scale <= 5 and np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-12)
    las = laspy.read(scene / "input" / "Lidar" / "scan.las")
    scanned = np.stack([las.x, las.y, las.z], 1)
    in_scene = (scanned - lidar_from_scene[:3, 3]) @ rotation / scale
    mesh = o3d.t.geometry.RaycastingScene()
    mesh.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(scene / "truth" / "mesh.ply"))))
    distance = mesh.compute_distance(o3d.core.Tensor(in_scene[::50].astype(np.float32))).numpy()
    assert np.quantile(distance, 0.99) < 0.03 / min(scale, 1)  # the 5 mm noise, scaled back


def test_texture_lookup_is_bilinear_wrapping_columns_and_clamping_rows():
    """The renderer's texel lookup: a texel centre gives the texel, halfway between two gives their
    mean, columns wrap around (a pole's texture), rows clamp at the edges."""
    from rdc.synth.render import _bilinear

    texture = np.arange(2 * 4 * 3, dtype=np.float32).reshape(2, 4, 3)
    u = np.array([0.5, 1.0, 3.5, 4.0, 4.5, 0.5, 2.5])
    v = np.array([0.5, 0.5, 1.5, 1.5, 0.5, -3.0, 9.0])
    got = _bilinear(texture, u, v)
    expected = [texture[0, 0], (texture[0, 0] + texture[0, 1]) / 2, texture[1, 3], (texture[1, 3] + texture[1, 0]) / 2,
                texture[0, 0], texture[0, 0], texture[1, 2]]
    assert np.array_equal(got, np.array(expected, np.float64))
