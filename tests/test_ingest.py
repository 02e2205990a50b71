"""Ingest steps on a synthetic scene and on bad input."""

import json
import shutil

import cv2
import laspy
import numpy as np
import pandas as pd
import pytest
import yaml

from rdc.config import load_config
from rdc.errors import UserError
from rdc.geometry.cloud_ops import outlier_mask
from rdc.io.pointcloud import read_point_cloud, write_ply
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline


def _truth_centres(root, sequence):
    poses = read_poses_txt(root / "truth" / sequence / "cam_from_world.txt")
    return np.array([-p[:, :3].T @ p[:, 3] for p in poses])


def _scene_copy(synth_small, tmp_path, extra_config=""):
    """A scene folder sharing the synthetic input by links, with its own workspace and config."""
    root = tmp_path / "scene"
    (root / "input").mkdir(parents=True)
    for sub in ("Lidar", "Pictures", "Videos"):
        shutil.copytree(synth_small / "input" / sub, root / "input" / sub, copy_function=_link)
    (root / "scene.yaml").write_text("input: input\ncrs: EPSG:2154\n" + extra_config)
    return root


def _link(src, dst):
    import os

    os.symlink(src, dst)


def test_centroid_round_trip_within_a_millimetre(synth_small, tmp_path):
    root = _scene_copy(synth_small, tmp_path, "prepare_lidar:\n  outlier_removal: none\n")
    config = load_config(root / "scene.yaml")
    Pipeline(config).run(only="prepare_lidar")
    centroid = np.loadtxt(root / "workspace" / "centroid.txt")
    assert np.abs(centroid[:2]).min() > 1e5
    local = read_point_cloud(root / "workspace" / "lidar" / "cloud.ply")
    assert local.xyz.dtype == np.float64 and np.abs(local.xyz).max() < 100  # stored float32, small values
    las = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    original = np.stack([las.x, las.y, las.z], 1)
    assert len(local) == len(original)
    assert np.abs(local.xyz + centroid - original).max() < 1e-3
    assert local.rgb is not None and local.intensity is not None


def test_cleaning_removes_outliers_and_reports_counts(synth_small_ingested):
    from pathlib import Path

    ws = Path(synth_small_ingested["workspace"])
    summary = json.loads((ws / "lidar" / "summary.json").read_text())
    read, kept = summary["files"][0]["points_read"], summary["files"][0]["points_kept"]
    assert read == 200_000 and 0.9 * read < kept < read
    assert summary["points"] == kept
    assert 0.003 < summary["median_spacing_m"] < 0.2
    assert (ws / "lidar" / "scans.mlp").read_text().startswith("<!DOCTYPE MeshLabDocument>")
    manifest = json.loads((ws / ".rdc" / "prepare_lidar.json").read_text())
    assert manifest["report"]["points_read"] == read and manifest["report"]["points"] == kept


def test_statistical_filter_removes_floating_points():
    rng = np.random.default_rng(0)
    plane = np.c_[rng.uniform(0, 10, (20000, 2)), rng.normal(0, 0.002, 20000)]
    outliers = np.c_[rng.uniform(0, 10, (200, 2)), rng.uniform(0.5, 3, 200)]
    keep = outlier_mask(np.vstack([plane, outliers]), "statistical", 16, 2.5)
    assert keep[20000:].mean() < 0.05
    assert keep[:20000].mean() > 0.95


def test_local_filter_keeps_sparse_far_range_and_removes_near_outliers():
    """A tripod scan's density falls with range: global statistics trade outliers against far points."""
    rng = np.random.default_rng(0)
    r = 1 + 29 * rng.uniform(0, 1, 60000) ** 2
    a = rng.uniform(0, 2 * np.pi, 60000)
    plane = np.c_[r * np.cos(a), r * np.sin(a), rng.normal(0, 0.003, 60000)]
    outliers = np.c_[rng.uniform(-4, 4, (60, 2)), rng.uniform(0.3, 1.0, 60)]
    cloud, far = np.vstack([plane, outliers]), r > 20
    local = outlier_mask(cloud, "local", 16, 2.5)
    statistical = outlier_mask(cloud, "statistical", 16, 2.5)
    assert local[60000:].mean() < 0.3 and local[:60000][far].mean() > 0.98
    assert statistical[60000:].mean() > 2 * local[60000:].mean()


def test_video_metadata_matches_the_truth_within_gps_noise(synth_small, synth_small_ingested):
    from pathlib import Path

    ws = Path(synth_small_ingested["workspace"])
    centroid = np.loadtxt(ws / "centroid.txt")
    geo = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())
    offset = np.array(geo["origin_m"]) - centroid  # local = scene + origin - centroid
    for sequence in ("flight_orbit", "flight_pass"):
        table = pd.read_csv(ws / "videos" / sequence / "metadata.csv")
        truth = _truth_centres(synth_small, sequence) + offset
        error = np.linalg.norm(table[["x", "y", "z"]].to_numpy() - truth, axis=1)
        assert len(table) == 60 and table.location_valid.all()
        assert np.median(error) < 3.0 and error.max() < 8.0
        assert len(list((ws / "videos" / sequence / "frames").glob("*.jpg"))) == 60
        lowfps = (ws / "videos" / sequence / "lowfps.txt").read_text().split()
        assert lowfps[:2] == ["000000", "000010"] and len(lowfps) == 6  # 10 fps video, 1 fps list
    photos = pd.read_csv(ws / "pictures" / "dslr" / "metadata.csv")
    truth = _truth_centres(synth_small, "dslr") + offset
    error = np.linalg.norm(photos[["x", "y", "z"]].to_numpy() - truth, axis=1)
    assert photos.location_valid.all() and np.median(error) < 3.0


def _prepared_scene(synth_small, tmp_path, extra=""):
    root = _scene_copy(synth_small, tmp_path, extra)
    config = load_config(root / "scene.yaml")
    Pipeline(config).run(only="prepare_lidar")
    return root, config


def _replace_metadata(root, name, table):
    target = root / "input" / "Videos" / f"{name}_metadata.csv"
    target.unlink()
    table.to_csv(target, index=False)


def test_metadata_errors_name_the_file_and_the_fix(synth_small, tmp_path):
    root, config = _prepared_scene(synth_small, tmp_path)
    table = pd.read_csv(synth_small / "input" / "Videos" / "flight_orbit_metadata.csv")
    _replace_metadata(root, "flight_orbit", table.drop(columns=["longitude"]))
    with pytest.raises(UserError, match="flight_orbit_metadata.csv: missing column 'longitude'"):
        Pipeline(config).run(only="prepare_videos")
    _replace_metadata(root, "flight_orbit", table.iloc[:-3])
    with pytest.raises(UserError, match="57 rows but the video has 60 frames"):
        Pipeline(config).run(only="prepare_videos")


def test_video_without_metadata_is_generic_and_broken_video_is_named(synth_small, tmp_path):
    root, config = _prepared_scene(synth_small, tmp_path, "prepare_videos:\n  save_space: true\n")
    (root / "input" / "Videos" / "flight_orbit_metadata.csv").unlink()
    Pipeline(config).run(only="prepare_videos")
    table = pd.read_csv(root / "workspace" / "videos" / "flight_orbit" / "metadata.csv")
    assert not table.location_valid.any() and table.time_us.iloc[1] == 100_000
    assert len(list((root / "workspace" / "videos" / "flight_orbit" / "frames").glob("*.jpg"))) == 6
    (root / "input" / "Videos" / "broken.mp4").write_bytes(b"\x00" * 4096)
    with pytest.raises(UserError, match="broken.mp4: (cannot open|no decodable frame)"):
        Pipeline(config).run(only="prepare_videos")


def test_wrong_crs_errors_and_far_away_warning(synth_small, tmp_path, caplog):
    root, config = _prepared_scene(synth_small, tmp_path)
    with pytest.raises(UserError, match="not a projected CRS"):
        Pipeline(dict(config, crs="EPSG:4326")).run(only="prepare_videos")
    with pytest.raises(UserError, match="unknown coordinate reference system"):
        Pipeline(dict(config, crs="EPSG:99999999")).run(only="prepare_videos")
    with caplog.at_level("WARNING", logger="rdc"):
        Pipeline(dict(config, crs="EPSG:32633")).run(only="prepare_videos")  # UTM 33N: ~1000 km east
    assert "km from the point cloud: wrong CRS" in caplog.text


def test_bad_cloud_stops_the_step_with_the_file_name(synth_small, tmp_path):
    root = _scene_copy(synth_small, tmp_path)
    write_ply(root / "input" / "Lidar" / "empty.ply", np.zeros((0, 3)))
    with pytest.raises(UserError, match="empty.ply: the point cloud is empty"):
        Pipeline(load_config(root / "scene.yaml")).run(only="prepare_lidar")


def test_multi_scan_alignment_recovers_a_shifted_scan(synth_small, tmp_path):
    root = _scene_copy(synth_small, tmp_path, "prepare_lidar:\n  align_scans: true\n")
    las = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    xyz = np.stack([las.x, las.y, las.z], 1)
    angle = np.radians(1.0)
    rotation = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    center = xyz.mean(axis=0)
    moved = (xyz[::2] - center) @ rotation.T + center + np.array([0.12, -0.08, 0.05])
    write_ply(root / "input" / "Lidar" / "second.ply", moved, double=True)
    Pipeline(load_config(root / "scene.yaml")).run(only="prepare_lidar")
    ws = root / "workspace"
    transform = np.loadtxt(ws / "lidar" / "scan_transforms" / "second.txt")
    names = sorted(p.stem for p in (ws / "lidar" / "scans").glob("*.ply"))
    assert names == ["scan", "second"]
    aligned = read_point_cloud(ws / "lidar" / "scans" / "second.ply").xyz
    reference = read_point_cloud(ws / "lidar" / "scans" / "scan.ply").xyz
    from scipy.spatial import cKDTree

    distance, _ = cKDTree(reference).query(aligned[::20])
    assert np.median(distance) < 0.02
    assert not np.allclose(transform, np.eye(4))


def test_sampling_beats_uniform_in_time_and_picks_exactly(synth_small, tmp_path, capsys):
    root = _scene_copy(synth_small, tmp_path, "sample_frames:\n  total_frames: 52\n")
    config = load_config(root / "scene.yaml")
    ws = root / "workspace"
    assert Pipeline(config).run(until="sample_frames")[-1] == "sample_frames"
    frames = (ws / "sampling" / "frames.txt").read_text().split()
    assert len(frames) == 52 and len(set(frames)) == 52
    assert sum(f.startswith("pictures/") for f in frames) == 28
    coverage = json.loads((ws / "sampling" / "coverage.json").read_text())["geo"]
    with capsys.disabled():
        print(f"\n6-D coverage, 24 of 120 video frames: K-means {coverage['coverage_kmeans']:.3f}, "
              f"uniform in time {coverage['coverage_uniform_time']:.3f}")
    assert coverage["picked"] == 24
    assert coverage["coverage_kmeans"] < coverage["coverage_uniform_time"]
    image = cv2.imread(str(ws / "sampling" / "top_view.png"))
    assert image is not None and image.shape[0] > 400
