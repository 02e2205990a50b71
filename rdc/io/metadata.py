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
from rdc.io.geo import wgs84_to_projected

log = logging.getLogger("rdc.io.metadata")

COLUMNS = ["sequence", "frame", "name", "image", "time_us", "width", "height", "fps", "camera_model",
           "camera_params", "camera_mode", "x", "y", "z", "qw", "qx", "qy", "qz", "location_valid", "indoor",
           "no_groundtruth", "lowfps", "chunk"]

# Column groups a user CSV may have; a group present in part is an error naming what is missing.
POSITION_PROJECTED = ("x", "y", "z")
POSITION_WGS84 = ("latitude", "longitude", "altitude")
ATTITUDE = ("qw", "qx", "qy", "qz")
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


def read_user_metadata(path: Path, n_frames: int, fps: float, crs: str, centroid: np.ndarray) -> pd.DataFrame:
    """Parse `<stem>_metadata.csv`; returns time_us, x, y, z, qw..qz, location_valid, indoor per frame."""
    try:
        table = pd.read_csv(path)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not a readable CSV ({exc})") from None
    table.columns = [str(c).strip() for c in table.columns]
    if "time_us" not in table and "frame" not in table:
        raise UserError(f"{path}: missing column 'time_us' (or at least 'frame')")
    if len(table) != n_frames:
        raise UserError(f"{path}: {len(table)} rows but the video has {n_frames} frames; "
                        "give exactly one row per frame")
    if "frame" in table:
        table = table.sort_values("frame").reset_index(drop=True)
    out = pd.DataFrame(index=range(n_frames))
    out["time_us"] = (table["time_us"].to_numpy(np.int64) if "time_us" in table
                      else np.round(np.arange(n_frames) * 1e6 / fps).astype(np.int64))
    has_xyz = _check_group(path, table.columns, POSITION_PROJECTED)
    has_gps = _check_group(path, table.columns, POSITION_WGS84)
    if has_xyz or has_gps:
        out[["x", "y", "z"]] = local_positions(table, crs, centroid, str(path))
        valid = np.isfinite(out[["x", "y", "z"]].to_numpy()).all(axis=1)
        if "location_valid" in table:
            valid &= table["location_valid"].astype(bool).to_numpy()
        out["location_valid"] = valid
    else:
        out[["x", "y", "z"]] = np.nan
        out["location_valid"] = False
    if _check_group(path, table.columns, ATTITUDE):
        quat = table[list(ATTITUDE)].to_numpy(float)
        out[list(ATTITUDE)] = quat / np.linalg.norm(quat, axis=1, keepdims=True)
    else:
        out[list(ATTITUDE)] = np.nan
    out["indoor"] = table["indoor"].astype(bool).to_numpy() if "indoor" in table else False
    for column in ("camera_model", "camera_params"):
        out[column] = table[column].astype(str).to_numpy() if column in table else ""
    return out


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


def sampled_videos_digest(workspace_root: Path) -> str:
    """Content digest of the metadata of the videos the frame sampling used (all of them before the
    first sampling): what the SfM depends on, so that adding a video does not redo it."""
    import hashlib

    from rdc.workspace import digest

    root = Path(workspace_root)
    used = root / "sampling" / "videos.txt"
    if used.is_file():
        videos = used.read_text().split()
    else:
        videos = sorted(p.parent.name for p in (root / "videos").glob("*/metadata.csv"))
    parts = [f"{v}:{digest(root / 'videos' / v / 'metadata.csv')}" for v in videos]
    return hashlib.blake2b("\n".join(parts).encode(), digest_size=16).hexdigest()
