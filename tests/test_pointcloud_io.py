import laspy
import numpy as np
import open3d as o3d
import pytest
from plyfile import PlyData, PlyElement

from rdc.errors import UserError
from rdc.io.pointcloud import read_point_cloud, write_ply


def test_real_las_and_laz_read_in_float64(shared_data):
    laz = read_point_cloud(shared_data / "lidar" / "autzen_trim.laz")
    assert len(laz) == 110000 and laz.xyz.dtype == np.float64
    raw = laspy.read(shared_data / "lidar" / "autzen_trim.laz")
    assert np.array_equal(laz.xyz[:, 0], np.asarray(raw.x))
    assert laz.rgb is not None and 0 <= laz.rgb.min() and laz.rgb.max() <= 1
    assert laz.linear_unit and "foot" in laz.linear_unit.lower()
    las, laz_simple = (read_point_cloud(shared_data / "lidar" / f"simple.{ext}") for ext in ("las", "laz"))
    assert len(las) == len(laz_simple) == 1065
    assert np.array_equal(las.xyz, laz_simple.xyz)
    geo = read_point_cloud(shared_data / "lidar" / "autzen_geo_proj.las")
    assert len(geo) == 106 and geo.crs_wkt


@pytest.mark.parametrize("text", [True, False])
@pytest.mark.parametrize("coord", ["f4", "f8"])
def test_ply_ascii_binary_float32_float64(tmp_path, text, coord):
    rng = np.random.default_rng(0)
    xyz = rng.uniform(-10, 10, (500, 3)) + (np.array([6.5e5, 6.86e6, 40.0]) if coord == "f8" else 0)
    data = np.empty(len(xyz), [("x", coord), ("y", coord), ("z", coord), ("intensity", "f4")])
    data["x"], data["y"], data["z"] = xyz.T
    data["intensity"] = 7.0
    path = tmp_path / "cloud.ply"
    PlyData([PlyElement.describe(data, "vertex")], text=text).write(str(path))
    cloud = read_point_cloud(path)
    tolerance = 1e-9 if coord == "f8" else 1e-5
    assert np.abs(cloud.xyz - xyz.astype(coord)).max() < tolerance
    assert (cloud.intensity == 7.0).all()


def test_ply_round_trip_with_colours(tmp_path):
    xyz = np.random.default_rng(1).normal(size=(100, 3))
    rgb = np.random.default_rng(2).uniform(0, 1, (100, 3))
    write_ply(tmp_path / "c.ply", xyz, rgb)
    cloud = read_point_cloud(tmp_path / "c.ply")
    assert np.abs(cloud.xyz - xyz).max() < 1e-6 and np.abs(cloud.rgb - rgb).max() < 1 / 255


def test_pcd_xyz_and_e57(tmp_path):
    xyz = np.random.default_rng(3).normal(size=(50, 3)) * 5
    o3d.io.write_point_cloud(str(tmp_path / "c.pcd"), o3d.geometry.PointCloud(o3d.utility.Vector3dVector(xyz)))
    assert np.abs(read_point_cloud(tmp_path / "c.pcd").xyz - xyz).max() < 1e-5
    np.savetxt(tmp_path / "c.xyz", xyz)
    assert np.abs(read_point_cloud(tmp_path / "c.xyz").xyz - xyz).max() < 1e-9
    pye57 = pytest.importorskip("pye57")
    e57 = pye57.E57(str(tmp_path / "c.e57"), mode="w")
    e57.write_scan_raw({"cartesianX": xyz[:, 0], "cartesianY": xyz[:, 1], "cartesianZ": xyz[:, 2]})
    e57.close()
    assert np.abs(read_point_cloud(tmp_path / "c.e57").xyz - xyz).max() < 1e-6  # pye57 writes float32


def test_truncated_las_is_a_user_error_naming_the_file(tmp_path, shared_data):
    data = (shared_data / "lidar" / "simple.las").read_bytes()
    broken = tmp_path / "broken.las"
    broken.write_bytes(data[: len(data) // 2])
    with pytest.raises(UserError, match="broken.las: cannot read"):
        read_point_cloud(broken)
    garbage = tmp_path / "garbage.ply"
    garbage.write_bytes(b"not a ply at all")
    with pytest.raises(UserError, match="garbage.ply: cannot read"):
        read_point_cloud(garbage)


def test_empty_and_nan_clouds(tmp_path, caplog):
    write_ply(tmp_path / "empty.ply", np.zeros((0, 3)))
    with pytest.raises(UserError, match="empty.ply: the point cloud is empty"):
        read_point_cloud(tmp_path / "empty.ply")
    xyz = np.random.default_rng(0).normal(size=(10, 3))
    xyz[[2, 5]] = np.nan
    xyz[7, 1] = np.inf
    write_ply(tmp_path / "nan.ply", xyz)
    with caplog.at_level("WARNING", logger="rdc"):
        assert len(read_point_cloud(tmp_path / "nan.ply")) == 7
    assert "dropped 3 points" in caplog.text
    write_ply(tmp_path / "allnan.ply", np.full((4, 3), np.nan))
    with pytest.raises(UserError, match="every point has NaN"):
        read_point_cloud(tmp_path / "allnan.ply")


def test_unsupported_suffix(tmp_path):
    (tmp_path / "c.obj").write_text("v 0 0 0\n")
    with pytest.raises(UserError, match="unsupported point cloud format"):
        read_point_cloud(tmp_path / "c.obj")
