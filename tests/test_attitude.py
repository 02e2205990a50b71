"""The camera's attitude from the user's files (a DJI photo's XMP, a flight log's gimbal columns) as
the metadata's world_from_cam quaternion (qw qx qy qz, projected frame: x east, y north, z up;
camera x right, y down, z ahead), checked against quaternions worked out by hand."""

import numpy as np
import pandas as pd
import pytest
from PIL import Image
from pyproj import Geod

from rdc.cli import main
from rdc.geometry.attitude import world_from_cam_wxyz
from rdc.geometry.poses import rotation_from_wxyz
from rdc.io.exif import gps_exif
from rdc.io.geo import wgs84_to_projected
from rdc.io.metadata import read_user_metadata
from rdc.steps.prepare_pictures import group_table
from rdc.steps.sample_frames import features_6d

H = np.sqrt(0.5)
# By hand. Yaw 0, pitch 0: the camera looks north, its x (right) is east, its y (down) is down: the
# world_from_cam rotation is -90 deg about x, q = (cos 45, -sin 45, 0, 0).
LEVEL_NORTH = (H, -H, 0.0, 0.0)
# Yaw 0, pitch -90 (nadir): z ahead = down, x = east, y = south (the image's top towards north): 180
# deg about x, q = (0, 1, 0, 0).
NADIR = (0.0, 1.0, 0.0, 0.0)
# Yaw 90, pitch 0 (looking east): -90 deg about the vertical (clockwise seen from above) after
# LEVEL_NORTH: q = (H, 0, 0, -H) * (H, -H, 0, 0) = (1/2, -1/2, 1/2, -1/2); its axes x = south, y = down,
# z = east.
LEVEL_EAST = (0.5, -0.5, 0.5, -0.5)
# On UTM zone 31's central meridian (3 deg E) grid north is true north.
UTM31, ON_MERIDIAN = "EPSG:32631", (45.0, 3.0)


def same_rotation(q, expected) -> bool:
    """Equal quaternions up to sign (q and -q are one rotation)."""
    q, expected = np.asarray(q, float), np.asarray(expected, float)
    return min(np.abs(q - expected).max(), np.abs(q + expected).max()) < 1e-9


def test_hand_computed_cases():
    cases = {(0.0, 0.0, 0.0): LEVEL_NORTH, (0.0, -90.0, 0.0): NADIR, (90.0, 0.0, 0.0): LEVEL_EAST}
    for (yaw, pitch, roll), expected in cases.items():
        assert same_rotation(world_from_cam_wxyz(yaw, pitch, roll)[0], expected), (yaw, pitch, roll)
    axes = rotation_from_wxyz(LEVEL_EAST)
    assert np.allclose(axes.T, [[0, -1, 0], [0, 0, -1], [1, 0, 0]])  # the hand-made quaternion's axes
    # Roll 30 looking north: the image's right side goes down, x = (cos 30, 0, -sin 30), z still north.
    rolled = rotation_from_wxyz(world_from_cam_wxyz(0.0, 0.0, 30.0)[0])
    assert np.allclose(rolled[:, 0], [np.cos(np.radians(30)), 0, -0.5]) and np.allclose(rolled[:, 2], [0, 1, 0])
    assert np.isnan(world_from_cam_wxyz([np.nan, 10.0], [0.0, 0.0], [0.0, 0.0])[0]).all()


def test_the_yaw_is_from_true_north_in_any_projection():
    """Far from a projection's central meridian grid north is not true north (Lambert 93 at 7.7 E:
    3.4 deg): the camera's heading in the grid is that of a point straight ahead on the ellipsoid."""
    lat, lon, yaw, crs = 48.6, 7.7, 30.0, "EPSG:2154"
    table = pd.DataFrame({"frame": [0], "time_us": [0], "latitude": [lat], "longitude": [lon], "altitude": [0.0],
                          "yaw_deg": [yaw], "pitch_deg": [0.0]})
    path = _write(table)
    here = wgs84_to_projected(lat, lon, 0.0, crs)
    parsed = read_user_metadata(path, 1, 1.0, crs, here)
    ahead = rotation_from_wxyz(parsed[["qw", "qx", "qy", "qz"]].to_numpy()[0])[:, 2]
    lon_b, lat_b, _ = Geod(ellps="GRS80").fwd(lon, lat, yaw, 100.0)
    towards = wgs84_to_projected(lat_b, lon_b, 0.0, crs) - here
    expected_deg = np.degrees(np.arctan2(towards[0], towards[1]))
    assert abs(expected_deg - yaw) > 3  # the case is one where the convergence matters
    assert np.degrees(np.arctan2(ahead[0], ahead[1])) == pytest.approx(expected_deg, abs=0.01)
    assert abs(ahead[2]) < 1e-12


def _write(table: pd.DataFrame):
    import tempfile
    from pathlib import Path

    path = Path(tempfile.mkdtemp()) / "clip_metadata.csv"
    table.to_csv(path, index=False)
    return path


DJI_XMP = ('<?xpacket begin="" id="W5M0MpCehiHzreSzNTczkc9d"?><x:xmpmeta xmlns:x="adobe:ns:meta/">'
           '<rdf:RDF xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#"><rdf:Description rdf:about="" '
           'xmlns:drone-dji="http://www.dji.com/drone-dji/1.0/" drone-dji:AbsoluteAltitude="+152.48" '
           'drone-dji:GimbalRollDegree="+0.00" drone-dji:GimbalYawDegree="{yaw}" drone-dji:GimbalPitchDegree="{pitch}" '
           'drone-dji:FlightRollDegree="+3.10" drone-dji:FlightYawDegree="-12.40" drone-dji:FlightPitchDegree="+8.00"/>'
           '</rdf:RDF></x:xmpmeta><?xpacket end="w"?>')
DJI_XMP_ELEMENTS = ('<x:xmpmeta xmlns:x="adobe:ns:meta/"><rdf:RDF><rdf:Description>'
                    '<drone-dji:GimbalYawDegree>{yaw}</drone-dji:GimbalYawDegree>'
                    '<drone-dji:GimbalPitchDegree>{pitch}</drone-dji:GimbalPitchDegree>'
                    '</rdf:Description></rdf:RDF></x:xmpmeta>')


def test_dji_photos_xmp_gives_the_cameras_quaternion(tmp_path):
    """The gimbal's angles, not the aircraft's (Flight*Degree, set here to other values)."""
    source, out = tmp_path / "DJI", tmp_path / "pictures"
    source.mkdir()
    out.mkdir()
    photos = {"DJI_0001": (DJI_XMP, "+90.00", "+0.00"), "DJI_0002": (DJI_XMP, "+0.00", "-90.00"),
              "DJI_0003": (DJI_XMP_ELEMENTS, "0.0", "0.0"), "IMG_0004": (None, None, None)}
    for name, (xmp, yaw, pitch) in photos.items():
        extra = {"xmp": xmp.format(yaw=yaw, pitch=pitch).encode()} if xmp else {}
        Image.new("RGB", (64, 48), (90, 110, 130)).save(source / f"{name}.jpg", exif=gps_exif(*ON_MERIDIAN, 150.0),
                                                        **extra)
    centroid = wgs84_to_projected(*ON_MERIDIAN, 0.0, UTM31)
    table = group_table("DJI", sorted(source.glob("*.jpg")), out, UTM31, centroid, source / "camera.yaml")
    quats = table[["qw", "qx", "qy", "qz"]].to_numpy()
    assert same_rotation(quats[0], LEVEL_EAST) and same_rotation(quats[1], NADIR)
    assert same_rotation(quats[2], LEVEL_NORTH)
    assert np.isnan(quats[3]).all()  # no XMP: no attitude
    # sample_frames' orientation feature is the viewing direction: east for the first photo
    assert np.allclose(features_6d(table, 2.0)[0, 3:], [2.0, 0.0, 0.0])


FLIGHT_LOG = """time(millisecond),latitude,longitude,altitude(m),gimbal_heading(degrees),gimbal_pitch(degrees),compass_heading(degrees)
0,45.0,3.0,150.0,0.0,-90.0,45.0
1000,45.0,3.0,150.0,90.0,0.0,45.0
2000,45.0,3.0,150.0,,,45.0
"""


def test_flight_log_gimbal_columns_give_the_quaternion(tmp_path):
    """`rdc metadata --from csv` maps the log's gimbal columns to yaw_deg / pitch_deg; prepare_videos's
    reader turns them into qw..qz. A frame past the last sample with an attitude (empty cells) has
    none, and keeps its position."""
    log_csv, out = tmp_path / "flight.csv", tmp_path / "clip_metadata.csv"
    log_csv.write_text(FLIGHT_LOG)
    code = main(["metadata", "--from", "csv", str(log_csv), "--frames", "3", "--fps", "1", "--time-unit", "ms",
                 "--columns", "time=time(millisecond),latitude=latitude,longitude=longitude,altitude=altitude(m),"
                 "yaw=gimbal_heading(degrees),pitch=gimbal_pitch(degrees)", "--out", str(out)])
    assert code == 0
    written = pd.read_csv(out)
    assert written.yaw_deg.tolist()[:2] == [0.0, 90.0] and written.pitch_deg.tolist()[:2] == [-90.0, 0.0]
    parsed = read_user_metadata(out, 3, 1.0, UTM31, wgs84_to_projected(*ON_MERIDIAN, 150.0, UTM31))
    quats = parsed[["qw", "qx", "qy", "qz"]].to_numpy()
    assert same_rotation(quats[0], NADIR) and same_rotation(quats[1], LEVEL_EAST)
    assert np.isnan(quats[2]).all() and parsed.location_valid.all()


def test_a_log_with_yaw_and_no_pitch_is_one_line(tmp_path):
    from rdc.errors import UserError
    from rdc.io.telemetry import convert

    log_csv = tmp_path / "flight.csv"
    log_csv.write_text(FLIGHT_LOG)
    with pytest.raises(UserError, match="give pitch=<its column in flight.csv> too"):
        convert("csv", log_csv, frames=2, fps=1.0, time_unit="ms", columns="time=time(millisecond),"
                "latitude=latitude,longitude=longitude,yaw=gimbal_heading(degrees)")


ENTERPRISE_SRT = """1
00:00:00,000 --> 00:00:00,033
<font size="28">FrameCnt: 1, DiffTime: 33ms
[latitude: 45.000000] [longitude: 3.000000] [rel_alt: 52.300 abs_alt: 120.450] [gb_yaw: 179.0 gb_pitch: -90.0 gb_roll: 0.0] </font>

2
00:00:01,000 --> 00:00:01,033
<font size="28">FrameCnt: 31, DiffTime: 33ms
[latitude: 45.000100] [longitude: 3.000000] [rel_alt: 52.300 abs_alt: 120.450] [gb_yaw: -179.0 gb_pitch: -80.0 gb_roll: 0.0] </font>
"""


def test_enterprise_srt_gimbal_angles_turn_the_shorter_way(tmp_path):
    """Half-way between yaw 179 and -179 is 180 (not 0); consumer captions have no gb_yaw: no column."""
    from rdc.io.telemetry import convert

    srt = tmp_path / "DJI_0001.SRT"
    srt.write_text(ENTERPRISE_SRT)
    _, table = convert("dji-srt", srt, frames=3, fps=2.0, out=tmp_path / "a.csv")
    assert table.yaw_deg.tolist() == pytest.approx([179.0, 180.0, -179.0])
    assert table.pitch_deg.tolist() == pytest.approx([-90.0, -85.0, -80.0])
    srt.write_text(ENTERPRISE_SRT.replace(" [gb_yaw: 179.0 gb_pitch: -90.0 gb_roll: 0.0]", "")
                   .replace(" [gb_yaw: -179.0 gb_pitch: -80.0 gb_roll: 0.0]", ""))
    _, table = convert("dji-srt", srt, frames=3, fps=2.0, out=tmp_path / "b.csv")
    assert "yaw_deg" not in table
