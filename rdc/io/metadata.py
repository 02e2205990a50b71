"""Per-frame metadata tables: what users bring (`<stem>_metadata.csv`) and what the workspace holds.

The workspace table (`metadata.csv`) has one row per frame and the columns of `COLUMNS`; positions
are local (projected CRS minus the centroid), orientations are world_from_cam quaternions.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError
from rdc.geometry.attitude import world_from_cam_wxyz
from rdc.io.geo import north_bearing_deg, projected_to_wgs84, wgs84_to_projected
from rdc.workspace import sampled_videos_digest  # noqa: F401 (the steps import it from here)

log = logging.getLogger("rdc.io.metadata")

COLUMNS = ["sequence", "frame", "name", "image", "time_us", "width", "height", "fps", "camera_model",
           "camera_params", "camera_mode", "x", "y", "z", "qw", "qx", "qy", "qz", "location_valid", "indoor",
           "no_groundtruth", "lowfps", "chunk"]

# Column groups a user CSV may have; a group present in part is an error naming what is missing.
POSITION_PROJECTED = ("x", "y", "z")
POSITION_WGS84 = ("latitude", "longitude", "altitude")
ATTITUDE = ("qw", "qx", "qy", "qz")
# The attitude as drones log it (rdc.geometry.attitude; degrees), turned into ATTITUDE here; roll
# optional (0). ATTITUDE wins when a CSV has both.
ATTITUDE_ANGLES = ("yaw_deg", "pitch_deg")
ROLL = "roll_deg"
FAR_AWAY_M = 1_000_000.0


def _check_group(path: Path, columns, group) -> bool:
    present = [c for c in group if c in columns]
    if present and len(present) < len(group):
        missing = next(c for c in group if c not in columns)
        raise UserError(f"{path}: missing column '{missing}' (the columns {', '.join(group)} go together)")
    return bool(present)


def local_positions(table: pd.DataFrame, crs: str, centroid: np.ndarray, source: str) -> np.ndarray:
    """(N, 3) local positions from projected x/y/z or WGS84 latitude/longitude/altitude columns."""
    if all(c in table for c in POSITION_PROJECTED):
        xyz = table[list(POSITION_PROJECTED)].to_numpy(float)
    else:
        xyz = wgs84_to_projected(table["latitude"].to_numpy(float), table["longitude"].to_numpy(float),
                                 table["altitude"].to_numpy(float), crs)
    local = xyz - centroid
    finite = np.isfinite(local).all(axis=1)
    if finite.any():
        distance = np.median(np.linalg.norm(local[finite], axis=1))
        if distance > FAR_AWAY_M:
            log.warning(f"{source}: GPS positions are {distance / 1000:.0f} km from the point cloud: "
                        f"wrong CRS (crs: {crs})?")
    return local


NUMERIC_COLUMNS = ("frame", "time_us") + POSITION_PROJECTED + POSITION_WGS84 + ATTITUDE + ATTITUDE_ANGLES + (ROLL,)
REQUIRED_VALUES = ("frame", "time_us")  # a cell of these may not be empty
BOOLEAN_COLUMNS = ("location_valid", "indoor")
BOOLEAN_DEFAULTS = {"location_valid": True, "indoor": False}  # location_valid: and the position finite
BOOLEAN_WORDS = {"true": True, "false": False, "1": True, "0": False, "yes": True, "no": False,
                 "1.0": True, "0.0": False}
DEGREE_RANGES = {"latitude": 90.0, "longitude": 180.0}


def _line(index) -> int:
    return int(index) + 2  # the file's line: the header is line 1


# What pandas, numpy, R and spreadsheets write for a missing value (compared in lower case): such a
# cell is no value, as an empty one (a frame without a GPS fix keeps its image and has no position).
MISSING_MARKERS = ("", "nan", "-nan", "na", "n/a", "#n/a", "<na>", "null", "none")


def _missing(raw: pd.Series) -> pd.Series:
    return raw.isna() | raw.astype(str).str.strip().str.lower().isin(MISSING_MARKERS)


def _numeric_column(path: Path, table: pd.DataFrame, column: str) -> pd.Series:
    raw = table[column]
    empty = _missing(raw)
    values = pd.to_numeric(raw.where(~empty), errors="coerce")
    bad = values.isna() & ~empty
    if bad.any():
        index = bad.idxmax()
        raise UserError(f"{path}: line {_line(index)}: column '{column}': {raw[index]!r} is not a number")
    if column in REQUIRED_VALUES and empty.any():
        index = empty.idxmax()
        what = "is empty" if pd.isna(raw[index]) or not str(raw[index]).strip() else f"has no value ({raw[index]!r})"
        raise UserError(f"{path}: line {_line(index)}: column '{column}' {what}")
    finite = np.isfinite(values) | values.isna()
    if not finite.all():
        index = (~finite).idxmax()
        raise UserError(f"{path}: line {_line(index)}: column '{column}': {raw[index]!r} is not a finite number")
    return values.astype(float)


def _boolean_column(path: Path, table: pd.DataFrame, column: str) -> pd.Series:
    """True / False per row; a missing value (MISSING_MARKERS) is the column's default."""
    words = table[column].astype(str).str.strip().str.lower()
    missing = _missing(table[column])
    bad = ~words.isin(list(BOOLEAN_WORDS)) & ~missing
    if bad.any():
        index = bad.idxmax()
        raise UserError(f"{path}: line {_line(index)}: column '{column}': {table[column][index]!r} is not "
                        "true or false")
    return words.map(BOOLEAN_WORDS).where(~missing, BOOLEAN_DEFAULTS[column]).astype(bool)


def _check_degrees(path: Path, table: pd.DataFrame) -> None:
    for column, limit in DEGREE_RANGES.items():
        if column not in table:
            continue
        outside = table[column].abs() > limit
        if outside.any():
            index = outside.idxmax()
            value = table[column][index]
            hint = (" (integers scaled by 1e7, as some flight logs write them? divide by 1e7)"
                    if abs(value) / 1e7 <= limit else "")
            raise UserError(f"{path}: line {_line(index)}: {column} {value:g} is outside [-{limit:g}, {limit:g}]: "
                            f"decimal degrees expected{hint}")


def _check_frames_and_times(path: Path, table: pd.DataFrame) -> None:
    """Frame numbers unique; times strictly increasing with the frame (the table is in frame order)."""
    if "frame" in table:
        duplicated = table["frame"].duplicated()
        if duplicated.any():
            index = duplicated.idxmax()
            raise UserError(f"{path}: line {_line(index)}: frame {table['frame'][index]:g} appears twice")
    if "time_us" in table and len(table) > 1:
        times = table["time_us"].to_numpy(float)
        back = np.flatnonzero(np.diff(times) <= 0)
        if len(back):
            index = table.index[back[0] + 1]
            raise UserError(f"{path}: line {_line(index)}: time_us {times[back[0] + 1]:.0f} is not after the "
                            f"previous frame's {times[back[0]]:.0f}: times must increase with the frame")


def read_user_csv(path: Path) -> pd.DataFrame:
    """A user's metadata CSV with every known column checked (a UserError names the file, the line
    and the column), sorted by frame; the index keeps each row's position in the file."""
    try:
        table = pd.read_csv(path, dtype=str, keep_default_na=False, na_values=[""])
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not a readable CSV ({' '.join(str(exc).split())})") from None
    table.columns = [str(c).strip() for c in table.columns]
    for column in NUMERIC_COLUMNS:
        if column in table:
            table[column] = _numeric_column(path, table, column)
    for column in BOOLEAN_COLUMNS:
        if column in table:
            table[column] = _boolean_column(path, table, column)
    _check_degrees(path, table)
    if "frame" in table:
        table = table.sort_values("frame", kind="stable")
    _check_frames_and_times(path, table)
    return table


def read_user_metadata(path: Path, n_frames: int, fps: float, crs: str, centroid: np.ndarray) -> pd.DataFrame:
    """Parse `<stem>_metadata.csv`; returns time_us, x, y, z, qw..qz, location_valid, indoor per frame."""
    table = read_user_csv(path)
    if "time_us" not in table and "frame" not in table:
        raise UserError(f"{path}: missing column 'time_us' (or at least 'frame')")
    if len(table) != n_frames:
        raise UserError(f"{path}: {len(table)} rows but the video has {n_frames} frames; "
                        "give exactly one row per frame")
    table = table.reset_index(drop=True)
    out = pd.DataFrame(index=range(n_frames))
    out["time_us"] = (np.round(table["time_us"].to_numpy(float)).astype(np.int64) if "time_us" in table
                      else np.round(np.arange(n_frames) * 1e6 / fps).astype(np.int64))
    has_xyz = _check_group(path, table.columns, POSITION_PROJECTED)
    has_gps = _check_group(path, table.columns, POSITION_WGS84)
    if has_xyz or has_gps:
        out[["x", "y", "z"]] = local_positions(table, crs, centroid, str(path))
        valid = np.isfinite(out[["x", "y", "z"]].to_numpy()).all(axis=1)
        out.attrs["missing_position"] = int((~valid).sum())  # a missing value (nan, NA, empty) in the group
        if out.attrs["missing_position"]:
            log.info(f"{path.name}: {out.attrs['missing_position']} of {n_frames} frames without a position "
                     "(a missing value: nan, NA or empty)")
        if "location_valid" in table:
            valid &= table["location_valid"].to_numpy(bool)
        out["location_valid"] = valid
    else:
        out[["x", "y", "z"]] = np.nan
        out["location_valid"] = False
    out[list(ATTITUDE)] = attitude_wxyz(path, table, crs, centroid)
    out["indoor"] = table["indoor"].to_numpy(bool) if "indoor" in table else False
    for column in ("camera_model", "camera_params"):
        out[column] = table[column].fillna("").astype(str).to_numpy() if column in table else ""
    return out


def attitude_wxyz(path: Path, table: pd.DataFrame, crs: str, centroid: np.ndarray) -> np.ndarray:
    """(N, 4) world_from_cam quaternions in the projected frame: the CSV's qw..qz (normalized), else
    its yaw_deg / pitch_deg / roll_deg, else NaN; NaN rows where a value is missing."""
    if _check_group(path, table.columns, ATTITUDE):
        quat = table[list(ATTITUDE)].to_numpy(float)
        norm = np.linalg.norm(quat, axis=1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(norm > 0, quat / norm, np.nan)
    if not _check_group(path, table.columns, ATTITUDE_ANGLES):
        if ROLL in table:
            raise UserError(f"{path}: missing column 'yaw_deg' (roll_deg goes with yaw_deg and pitch_deg)")
        return np.full((len(table), 4), np.nan)
    roll = table[ROLL].to_numpy(float) if ROLL in table else np.zeros(len(table))
    return world_from_cam_wxyz(table["yaw_deg"].to_numpy(float), table["pitch_deg"].to_numpy(float), roll,
                               _north_bearings(table, crs, centroid))


def _north_bearings(table: pd.DataFrame, crs: str, centroid: np.ndarray) -> np.ndarray:
    """Per row the grid bearing of true north (rdc.io.geo.north_bearing_deg) at the frame's position,
    at the scene's centroid where the frame has none (indoor positions are relative: the centroid)."""
    shift = np.zeros((1, 3))
    shift[0, :min(3, np.size(centroid))] = np.ravel(centroid)[:3]
    lat_c, lon_c, _ = projected_to_wgs84(shift, crs)[0]
    bearings = np.full(len(table), float(north_bearing_deg(lat_c, lon_c, crs)))
    indoor = table["indoor"].to_numpy(bool) if "indoor" in table else np.zeros(len(table), bool)
    if all(c in table for c in POSITION_WGS84):
        lat, lon = table["latitude"].to_numpy(float), table["longitude"].to_numpy(float)
    elif all(c in table for c in POSITION_PROJECTED):  # the CSV's own projected x, y (not yet local)
        geo = projected_to_wgs84(table[list(POSITION_PROJECTED)].to_numpy(float), crs)
        lat, lon = geo[:, 0], geo[:, 1]
    else:
        return bearings
    here = north_bearing_deg(lat, lon, crs)
    use = np.isfinite(here) & ~indoor
    bearings[use] = here[use]
    return bearings


def write_table(path: Path, table: pd.DataFrame) -> None:
    table[COLUMNS].to_csv(path, index=False)


def read_table(path: Path) -> pd.DataFrame:
    table = pd.read_csv(path, keep_default_na=True, dtype={"name": str, "camera_params": str,
                                                           "camera_model": str, "camera_mode": str,
                                                           "sequence": str})
    for column in ("camera_params", "camera_model", "camera_mode"):
        table[column] = table[column].fillna("") if column in table else ""
    return table


def read_tables(workspace: Path, folders=("pictures", "videos")) -> pd.DataFrame:
    """Every `<folder>/<sequence>/metadata.csv` of the workspace in one table (empty if none)."""
    tables = [read_table(p) for folder in folders for p in sorted((Path(workspace) / folder).glob("*/metadata.csv"))]
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame(columns=COLUMNS)
