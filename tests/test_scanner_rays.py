"""The scanner's lines of sight: sensor positions read from every format that carries them, carried
through prepare_lidar, and refused with one line when they cannot be right."""

import subprocess
import sys

import cv2
import laspy
import numpy as np
import pytest
import yaml

from rdc.errors import UserError
from rdc.io import scan_origins
from rdc.io.las import write_las
from rdc.io.pointcloud import read_point_cloud, write_ply

STATION = np.array([652000.0, 6862000.0, 41.5])


def _sphere(rng, n=2000, radius=5.0):
    direction = rng.normal(size=(n, 3))
    return radius * direction / np.linalg.norm(direction, axis=1, keepdims=True)


def test_ply_sensor_properties_are_read(tmp_path):
    rng = np.random.default_rng(0)
    xyz = _sphere(rng)
    sensor = np.tile([1.0, 2.0, 3.0], (len(xyz), 1))
    write_ply(tmp_path / "s.ply", xyz, sensor_x=sensor[:, 0].astype(np.float32),
              sensor_y=sensor[:, 1].astype(np.float32), sensor_z=sensor[:, 2].astype(np.float32))
    assert np.array_equal(read_point_cloud(tmp_path / "s.ply").sensor, sensor)


def test_pcd_viewpoint_is_the_sensor(tmp_path):
    rng = np.random.default_rng(1)
    xyz = _sphere(rng, 500) + [10.0, -4.0, 2.0]
    header = ("# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
              f"WIDTH {len(xyz)}\nHEIGHT 1\nVIEWPOINT 10 -4 2 1 0 0 0\nPOINTS {len(xyz)}\nDATA ascii\n")
    (tmp_path / "v.pcd").write_text(header + "\n".join(" ".join(f"{v:.5f}" for v in p) for p in xyz) + "\n")
    cloud = read_point_cloud(tmp_path / "v.pcd")
    assert np.allclose(cloud.sensor, [10.0, -4.0, 2.0])
    default = header.replace("VIEWPOINT 10 -4 2 1 0 0 0", "VIEWPOINT 0 0 0 1 0 0 0")
    (tmp_path / "d.pcd").write_text(default + "\n".join(" ".join(f"{v:.5f}" for v in p) for p in xyz) + "\n")
    assert read_point_cloud(tmp_path / "d.pcd").sensor is None  # PCL's "unknown"


def test_e57_scan_poses_are_the_sensor_positions(tmp_path):
    pye57 = pytest.importorskip("pye57")
    rng = np.random.default_rng(2)
    stations = [np.array([3.0, 1.0, 1.5]), np.array([-2.0, 4.0, 1.2])]
    e57 = pye57.E57(str(tmp_path / "two.e57"), mode="w")
    for station in stations:
        local = _sphere(rng, 800, 6.0)  # in the scanner's own frame
        data = {"cartesianX": local[:, 0], "cartesianY": local[:, 1], "cartesianZ": local[:, 2]}
        e57.write_scan_raw(data, rotation=np.array([1.0, 0, 0, 0]), translation=station)
    e57.close()
    cloud = read_point_cloud(tmp_path / "two.e57")
    ranges = np.linalg.norm(cloud.xyz - cloud.sensor, axis=1)
    assert np.allclose(ranges, 6.0, atol=1e-6)
    assert {tuple(s) for s in np.unique(cloud.sensor, axis=0)} == {tuple(s) for s in stations}


def _mobile_scan(tmp_path, rng, with_time=True):
    """A sensor flying along x at 5 m/s, 20 m up; each point seen straight below, with its time."""
    time = np.sort(rng.uniform(0, 10, 3000))
    sensor = STATION + np.c_[5 * time, np.zeros_like(time), np.full_like(time, 20.0)]
    xyz = sensor + np.c_[rng.normal(0, 3, len(time)), rng.normal(0, 3, len(time)), np.full_like(time, -20.0)]
    write_las(tmp_path / "flight.las", xyz, gps_time=time if with_time else None)
    samples = np.arange(0, 10.01, 0.5)
    trajectory = STATION + np.c_[5 * samples, np.zeros_like(samples), np.full_like(samples, 20.0)]
    (tmp_path / "flight_trajectory.csv").write_text(
        "time,x,y,z\n" + "\n".join(f"{t},{x:.4f},{y:.4f},{z:.4f}" for t, (x, y, z) in zip(samples, trajectory)))
    return sensor


def test_trajectory_beside_a_las_places_each_point_by_its_gps_time(tmp_path):
    sensor = _mobile_scan(tmp_path, np.random.default_rng(3))
    cloud, source = scan_origins.resolve(tmp_path / "flight.las", read_point_cloud(tmp_path / "flight.las"), None)
    assert source == "flight_trajectory.csv"
    assert np.abs(cloud.sensor - sensor).max() < 1e-3  # LAS stores gps_time as a double: exact


def test_a_fixed_station_from_the_config(tmp_path):
    xyz = STATION + _sphere(np.random.default_rng(4))
    write_las(tmp_path / "tripod.las", xyz)
    cloud, source = scan_origins.resolve(tmp_path / "tripod.las", read_point_cloud(tmp_path / "tripod.las"),
                                         STATION.tolist())
    assert source == "the config" and np.allclose(cloud.sensor, STATION)


@pytest.mark.parametrize("case, expected", [
    ("no_time", "the points have no time"),
    ("far", "give them in the cloud's CRS"),
    ("other_clock", "same clock"),
    ("bad_columns", "needs the columns time"),
])
def test_sensor_positions_that_cannot_be_right_are_refused(tmp_path, case, expected):
    rng = np.random.default_rng(5)
    _mobile_scan(tmp_path, rng, with_time=case != "no_time")
    trajectory = tmp_path / "flight_trajectory.csv"
    rows = np.loadtxt(trajectory, delimiter=",", skiprows=1)
    if case == "far":  # a trajectory in geographic degrees next to a projected cloud
        rows[:, 1:3] = [2.35, 48.85]
    if case == "other_clock":
        rows[:, 0] += 1e6
    header = "time,x,y,z" if case != "bad_columns" else "t_s,east,north,up"
    trajectory.write_text(header + "\n" + "\n".join(",".join(f"{v:.6f}" for v in r) for r in rows))
    with pytest.raises(UserError, match=expected) as error:
        scan_origins.resolve(tmp_path / "flight.las", read_point_cloud(tmp_path / "flight.las"), None)
    assert "flight" in str(error.value) and "\n" not in str(error.value)


def _rdc(*args):
    return subprocess.run([sys.executable, "-m", "rdc.cli", *args], capture_output=True, text=True)


def _scene_with_a_photo(root):
    """An input folder a config check accepts: the scan comes from the test, one photo beside it."""
    (root / "input" / "Lidar").mkdir(parents=True)
    (root / "input" / "Pictures" / "group").mkdir(parents=True)
    image = np.random.default_rng(0).integers(0, 255, (48, 64, 3), dtype=np.uint8)
    cv2.imwrite(str(root / "input" / "Pictures" / "group" / "a.jpg"), image)


def test_prepare_lidar_carries_the_sensor_positions_into_the_local_frame(tmp_path):
    _scene_with_a_photo(tmp_path)
    sensor = _mobile_scan(tmp_path / "input" / "Lidar", np.random.default_rng(6))
    config = {"input": "input", "workspace": "ws", "output": "out", "prepare_lidar": {"outlier_removal": "none"}}
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(config))
    result = _rdc("run", "--config", str(tmp_path / "scene.yaml"), "--only", "prepare_lidar")
    assert result.returncode == 0, result.stderr
    centroid = np.loadtxt(tmp_path / "ws" / "centroid.txt")
    cloud = read_point_cloud(tmp_path / "ws" / "lidar" / "cloud.ply")
    las = laspy.read(tmp_path / "input" / "Lidar" / "flight.las")
    order = np.argsort(np.asarray(las.gps_time))
    # cleaning off, no subsampling: the same points in the same order, float32 in the local frame
    assert np.abs(cloud.sensor - (sensor[order] - centroid)).max() < 5e-3
    summary = yaml.safe_load((tmp_path / "ws" / "lidar" / "summary.json").read_text())
    assert summary["points_with_sensor_position"] == len(sensor)


def test_a_sensor_position_for_a_file_that_is_not_there_is_one_line(tmp_path):
    _scene_with_a_photo(tmp_path)
    write_las(tmp_path / "input" / "Lidar" / "tripod.las", STATION + _sphere(np.random.default_rng(7)))
    config = {"input": "input", "workspace": "ws", "output": "out",
              "prepare_lidar": {"sensor_positions": {"tripd.las": STATION.tolist()}}}
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(config))
    result = _rdc("run", "--config", str(tmp_path / "scene.yaml"), "--only", "prepare_lidar")
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and "'tripd.las' is not a cloud" in result.stderr
    assert [line for line in result.stderr.splitlines() if "error" in line] == [result.stderr.strip().splitlines()[-1]]
    assert not (tmp_path / "ws" / "lidar").exists()


@pytest.mark.parametrize("given", [[1.0, 2.0], ["a", 1, 2], 5])
def test_a_config_station_that_is_not_three_numbers_is_one_line(tmp_path, given):
    write_las(tmp_path / "tripod.las", STATION + _sphere(np.random.default_rng(8)))
    with pytest.raises(UserError, match=r"sensor_positions\['tripod.las'\].*give \[x, y, z\]"):
        scan_origins.resolve(tmp_path / "tripod.las", read_point_cloud(tmp_path / "tripod.las"), given)
