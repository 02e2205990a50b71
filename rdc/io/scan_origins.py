"""Where the scanner stood for each point: the lines of sight that say the space between is empty.

Sources, first found wins: the file itself (E57 scan poses, PCD `VIEWPOINT`, PLY `sensor_x/y/z`
properties); `prepare_lidar.sensor_positions` in the config (per file name: a fixed `[x, y, z]` for a
tripod scan, or the name of a trajectory file); a trajectory file beside the cloud,
`<cloud stem>_trajectory.csv` (or `.txt`), for mobile, SLAM or airborne lidar: rows of time and x y
z of the sensor, in the cloud's CRS, the points' own time (LAS `gps_time`, PLY `time`) placing each
point on it. Positions are in the cloud's CRS, like its points.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from rdc.errors import UserError
from rdc.io.pointcloud import PointCloud

log = logging.getLogger("rdc.io.scan_origins")

TRAJECTORY_SUFFIXES = ("_trajectory.csv", "_trajectory.txt")
TIME_COLUMNS = ("time", "gps_time", "timestamp", "t")
# A sensor this many times farther from its points than the cloud is wide is in another frame.
MAX_RANGE_OVER_EXTENT = 20.0


def trajectory_beside(cloud_path: Path) -> Path | None:
    for suffix in TRAJECTORY_SUFFIXES:
        candidate = cloud_path.with_name(cloud_path.stem + suffix)
        if candidate.is_file():
            return candidate
    return None


def read_trajectory(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(time (K,), position (K, 3)) sorted by time. CSV with a header naming time and x, y, z, or
    whitespace text whose first four columns are time x y z (TUM's layout; the rest is ignored)."""
    import pandas as pd

    try:
        if path.suffix.lower() == ".csv":
            table = pd.read_csv(path)
            columns = {c.strip().lower(): c for c in table.columns}
            time_key = next((columns[k] for k in TIME_COLUMNS if k in columns), None)
            if time_key is None or not all(k in columns for k in ("x", "y", "z")):
                raise UserError(f"{path}: a trajectory needs the columns time (or gps_time, timestamp), x, y, z; "
                                f"found {', '.join(table.columns)}")
            rows = table[[time_key, columns["x"], columns["y"], columns["z"]]].to_numpy(np.float64)
        else:
            rows = np.loadtxt(path, ndmin=2, comments="#")[:, :4]
    except UserError:
        raise
    except (ValueError, OSError, pd.errors.ParserError) as exc:
        raise UserError(f"{path}: cannot read the trajectory ({exc}); expected rows of time x y z") from None
    if rows.shape[1] < 4 or len(rows) < 2:
        raise UserError(f"{path}: a trajectory needs at least 2 rows of time x y z")
    if not np.isfinite(rows).all():
        bad = int(np.flatnonzero(~np.isfinite(rows).all(axis=1))[0])
        raise UserError(f"{path}: row {bad + 1} of the trajectory is not a number")
    order = np.argsort(rows[:, 0], kind="stable")
    return rows[order, 0], rows[order, 1:4]


def positions_on_trajectory(point_time: np.ndarray, time: np.ndarray, position: np.ndarray) -> np.ndarray:
    """(N, 3) sensor position at each point's time, linear between samples; NaN outside the trajectory."""
    out = np.stack([np.interp(point_time, time, position[:, axis]) for axis in range(3)], axis=1)
    out[(point_time < time[0]) | (point_time > time[-1]) | ~np.isfinite(point_time)] = np.nan
    return out


def resolve(path: Path, cloud: PointCloud, given) -> tuple[PointCloud, str | None]:
    """The cloud with `sensor` filled from the first source found, and that source's description."""
    if cloud.sensor is not None and np.isfinite(cloud.sensor).any():
        return cloud, "the file"
    source = None
    if given is not None and not isinstance(given, (list, tuple, str)):
        raise UserError(f"prepare_lidar.sensor_positions['{path.name}']: {given!r}: give [x, y, z] or a "
                        "trajectory file")
    if isinstance(given, (list, tuple)):
        try:
            station = np.asarray(given, np.float64)
        except (TypeError, ValueError):
            station = np.full(0, np.nan)
        if station.shape != (3,) or not np.isfinite(station).all():
            raise UserError(f"prepare_lidar.sensor_positions['{path.name}']: {given!r}: give [x, y, z] (numbers, "
                            "the cloud's CRS) or a trajectory file")
        cloud.sensor = np.broadcast_to(station, cloud.xyz.shape).copy()
        source = "the config"
    else:
        trajectory = (path.parent / given) if isinstance(given, str) else trajectory_beside(path)
        if trajectory is None:
            return cloud, None
        if not trajectory.is_file():
            raise UserError(f"prepare_lidar.sensor_positions['{path.name}']: {trajectory} not found")
        if cloud.time is None:
            raise UserError(f"{path}: a trajectory ({trajectory.name}) is given but the points have no time "
                            "(LAS gps_time or a PLY time property): export the cloud with its times")
        time, position = read_trajectory(trajectory)
        cloud.sensor = positions_on_trajectory(cloud.time, time, position)
        source = trajectory.name
    check_ranges(path, cloud)
    return cloud, source


def check_ranges(path: Path, cloud: PointCloud) -> None:
    known = np.isfinite(cloud.sensor).all(axis=1)
    if not known.any():
        raise UserError(f"{path}: no point's time falls within its trajectory: are the point times and the "
                        "trajectory's on the same clock (GPS seconds of week vs adjusted standard time)?")
    if not known.all():
        log.warning(f"{path.name}: {int((~known).sum())} of {len(known)} points outside the trajectory's time "
                    "span have no sensor position (they give no line of sight)")
    extent = float(np.linalg.norm(np.ptp(cloud.xyz, axis=0))) or 1.0
    rng = np.random.default_rng(0)
    sample = rng.choice(np.flatnonzero(known), min(10_000, int(known.sum())), replace=False)
    median_range = float(np.median(np.linalg.norm(cloud.xyz[sample] - cloud.sensor[sample], axis=1)))
    if median_range > MAX_RANGE_OVER_EXTENT * extent:
        raise UserError(f"{path}: the sensor positions are {median_range:.0f} m from their points for a cloud "
                        f"{extent:.0f} m across: give them in the cloud's CRS")
