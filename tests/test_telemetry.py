"""Telemetry importers (rdc metadata --from ...) on small samples written in each format's published layout."""

import numpy as np
import pandas as pd
import pytest

from rdc.cli import main
from rdc.errors import UserError
from rdc.io.metadata import read_user_metadata
from rdc.io.telemetry import convert

# DJI Mavic 3 / Air 2S layout: one block per frame at 30 fps.
DJI_SRT = """1
00:00:00,000 --> 00:00:00,033
<font size="28">FrameCnt: 1, DiffTime: 33ms
2023-05-12 14:23:05.123
[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 48.856613] [longitude: 2.352222] [rel_alt: 52.300 abs_alt: 120.450] [ct: 5500] </font>

2
00:00:00,033 --> 00:00:00,066
<font size="28">FrameCnt: 2, DiffTime: 33ms
2023-05-12 14:23:05.156
[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 48.856623] [longitude: 2.352242] [rel_alt: 52.400 abs_alt: 120.550] [ct: 5500] </font>

3
00:00:00,066 --> 00:00:00,100
<font size="28">FrameCnt: 3, DiffTime: 34ms
2023-05-12 14:23:05.190
[iso: 100] [shutter: 1/1000.0] [fnum: 2.8] [ev: 0] [color_md: default] [focal_len: 24.00] [latitude: 48.856633] [longitude: 2.352262] [rel_alt: 52.500 abs_alt: 120.650] [ct: 5500] </font>
"""

# Phantom 4 / Mavic Pro layout: GPS(longitude, latitude, altitude), one block per second.
DJI_SRT_LEGACY = """1
00:00:00,000 --> 00:00:01,000
HOME(149.0251,-20.2532) 2017.08.05 14:11:51
GPS(149.0251,-20.2533,16) BAROMETER:1.9
ISO:100 Shutter:60 EV: Fnum:F2.2

2
00:00:01,000 --> 00:00:02,000
HOME(149.0251,-20.2532) 2017.08.05 14:11:52
GPS(149.0261,-20.2543,18) BAROMETER:3.9
ISO:100 Shutter:60 EV: Fnum:F2.2
"""

GPX = """<?xml version="1.0" encoding="UTF-8"?>
<gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">
  <trk><name>walk</name><trkseg>
    <trkpt lat="48.000000" lon="2.000000"><ele>100.0</ele><time>2023-05-12T14:23:05Z</time></trkpt>
    <trkpt lat="48.001000" lon="2.002000"><ele>102.0</ele><time>2023-05-12T14:23:06Z</time></trkpt>
    <trkpt lat="48.002000" lon="2.004000"><ele>104.0</ele><time>2023-05-12T14:23:07Z</time></trkpt>
  </trkseg></trk>
</gpx>
"""

LOGGER_CSV = """Time (ms),Lat,Lon,Alt (m),Speed
0,45.100000,6.200000,300.0,1.0
500,45.100500,6.200500,301.0,1.0
1000,45.101000,6.201000,302.0,1.0
"""


def test_dji_srt_one_block_per_frame(tmp_path):
    srt = tmp_path / "DJI_0001.SRT"
    srt.write_text(DJI_SRT)
    target, table = convert("dji-srt", srt, frames=3, fps=30.0)
    assert target == tmp_path / "DJI_0001_metadata.csv"
    written = pd.read_csv(target)
    # DJI's block times are rounded to the millisecond (0.033 s for frame 1 at 1/30 s): within 1 % of
    # a frame's motion, 5e-7 degree and 2 mm here.
    assert written.latitude.tolist() == pytest.approx([48.856613, 48.856623, 48.856633], abs=5e-7)
    assert written.longitude.tolist() == pytest.approx([2.352222, 2.352242, 2.352262], abs=5e-7)
    assert written.altitude.tolist() == pytest.approx([120.45, 120.55, 120.65], abs=2e-3)
    assert written.time_us.tolist() == [0, 33333, 66667]


def test_dji_srt_relative_altitude_plus_takeoff(tmp_path):
    srt = tmp_path / "DJI_0001.SRT"
    srt.write_text(DJI_SRT)
    _, table = convert("dji-srt", srt, frames=3, fps=30.0, altitude="rel", altitude_offset_m=68.0)
    assert table.altitude.tolist() == pytest.approx([120.3, 120.4, 120.5], abs=2e-3)


def test_dji_srt_legacy_layout_is_longitude_first_and_interpolated(tmp_path):
    srt = tmp_path / "DJI_0002.SRT"
    srt.write_text(DJI_SRT_LEGACY)
    _, table = convert("dji-srt", srt, frames=3, fps=2.0)  # frames at 0, 0.5, 1.0 s
    assert table.latitude.tolist() == pytest.approx([-20.2533, -20.2538, -20.2543])
    assert table.longitude.tolist() == pytest.approx([149.0251, 149.0256, 149.0261])
    assert table.altitude.tolist() == pytest.approx([16, 17, 18])


def test_gpx_synchronised_by_the_video_start(tmp_path):
    gpx = tmp_path / "track.gpx"
    gpx.write_text(GPX)
    # The video starts half a second into the track; 4 frames at 2 fps: 0.5, 1.0, 1.5, 2.0 s, then
    # a frame past the end of the track gets no position.
    _, table = convert("gpx", gpx, frames=5, fps=2.0, start="2023-05-12T14:23:05.5Z",
                       out=tmp_path / "clip_metadata.csv")
    assert table.latitude.tolist()[:4] == pytest.approx([48.0005, 48.001, 48.0015, 48.002])
    assert table.altitude.tolist()[:4] == pytest.approx([101, 102, 103, 104])
    assert table.location_valid.tolist() == [1, 1, 1, 1, 0]


def test_gpx_without_a_start_time_is_one_line_error(tmp_path):
    gpx = tmp_path / "track.gpx"
    gpx.write_text(GPX)
    with pytest.raises(UserError, match="start time"):
        convert("gpx", gpx, frames=3, fps=2.0)


def test_a_missing_telemetry_or_video_file_is_one_line_error_without_a_crash_log(tmp_path):
    import subprocess
    import sys

    from one_line import assert_one_line_error

    gpx = tmp_path / "track.gpx"
    gpx.write_text(GPX)
    for args, named in ((["--from", "gpx", str(tmp_path / "missing.gpx"), "--frames", "2", "--fps", "1"], "missing.gpx"),
                        (["--from", "gpx", str(gpx), "--video", str(tmp_path / "gone.mp4")], "gone.mp4")):
        result = subprocess.run([sys.executable, "-m", "rdc.cli", "metadata", *args], capture_output=True, text=True)
        assert_one_line_error(result, named)
        assert "full trace" not in result.stderr  # the user's mistake, not a crash
    assert sorted(p.name for p in tmp_path.iterdir()) == ["track.gpx"]


def test_csv_with_a_column_map_and_read_back_by_prepare_videos(tmp_path):
    log_csv = tmp_path / "flight.csv"
    log_csv.write_text(LOGGER_CSV)
    out = tmp_path / "clip_metadata.csv"
    code = main(["metadata", "--from", "csv", str(log_csv), "--frames", "5", "--fps", "4",
                 "--columns", "time=Time (ms),latitude=Lat,longitude=Lon,altitude=Alt (m)",
                 "--time-unit", "ms", "--out", str(out)])
    assert code == 0
    table = pd.read_csv(out)
    assert table.latitude.tolist() == pytest.approx([45.1, 45.10025, 45.1005, 45.10075, 45.101])
    assert table.altitude.tolist() == pytest.approx([300, 300.5, 301, 301.5, 302])
    # The consumer: prepare_videos's reader takes it as one row per frame with valid positions.
    parsed = read_user_metadata(out, n_frames=5, fps=4.0, crs="EPSG:32632", centroid=np.zeros(3))
    assert parsed.location_valid.all()
    steps = np.linalg.norm(np.diff(parsed[["x", "y"]].to_numpy(), axis=0), axis=1)
    # 0.00025 deg of latitude and longitude at 45.1 N: about 27.8 m north and 19.7 m east per frame
    assert steps == pytest.approx(np.full(4, 34.0), rel=0.01)


def test_csv_unknown_column_names_the_columns(tmp_path):
    log_csv = tmp_path / "flight.csv"
    log_csv.write_text(LOGGER_CSV)
    with pytest.raises(UserError, match="no column 'lat'"):
        convert("csv", log_csv, frames=2, fps=1.0, columns="time=Time (ms),latitude=lat,longitude=Lon")
