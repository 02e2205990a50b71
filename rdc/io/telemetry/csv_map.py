"""A generic telemetry CSV (a flight log export, a phone sensor logger) with a column map.

`columns` maps our names to the file's: `time`, `latitude`, `longitude`, `altitude` (required:
time, latitude, longitude), e.g. `time=GPS Time,latitude=Lat,longitude=Lon,altitude=Alt (m)`; and
the camera's attitude in degrees when the log has it: `yaw`, `pitch` (together) and `roll` (else 0),
the gimbal's absolute angles as DJI logs them (rdc.geometry.attitude: yaw from true north clockwise,
pitch 0 horizontal, -90 straight down), e.g. `yaw=gimbal_heading(degrees),pitch=gimbal_pitch(degrees)`.
`time_unit`: `s`, `ms` or `us` (numbers: relative to the video's start unless `absolute`, then
since the Unix epoch) or `iso` (date-times, always absolute).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError
from rdc.io.telemetry import Track, parse_time_s

REQUIRED = ("time", "latitude", "longitude")
OPTIONAL = ("altitude", "yaw", "pitch", "roll")
UNIT_S = {"s": 1.0, "ms": 1e-3, "us": 1e-6}


def parse_columns(text: str) -> dict[str, str]:
    """`time=t,latitude=lat` -> {'time': 't', 'latitude': 'lat'}."""
    mapping = {}
    for part in (text or "").split(","):
        ours, sep, theirs = part.partition("=")
        if not sep or not ours.strip() or not theirs.strip():
            raise UserError(f"--columns {text!r}: expected OURS=THEIRS pairs separated by commas, "
                            "e.g. time=t,latitude=lat,longitude=lon,altitude=alt")
        if ours.strip() not in REQUIRED + OPTIONAL:
            raise UserError(f"--columns: unknown name {ours.strip()!r} (known: {', '.join(REQUIRED + OPTIONAL)})")
        mapping[ours.strip()] = theirs.strip()
    return mapping


def _times_s(values: pd.Series, unit: str, absolute: bool) -> tuple[np.ndarray, bool]:
    if unit == "iso":
        return np.array([parse_time_s(v) for v in values]), True
    if unit not in UNIT_S:
        raise UserError(f"--time-unit {unit!r}: expected s, ms, us or iso")
    return values.to_numpy(float) * UNIT_S[unit], absolute


def read(path: Path, columns: str | dict = "", time_unit: str = "s", absolute: bool = False, **_) -> Track:
    path = Path(path)
    mapping = parse_columns(columns) if isinstance(columns, str) else dict(columns)
    missing = [name for name in REQUIRED if name not in mapping]
    if missing:
        raise UserError(f"--columns: give {missing[0]}=<its column in {path.name}>")
    try:
        table = pd.read_csv(path, skipinitialspace=True)
    except (pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not a readable CSV ({exc})") from None
    table.columns = [str(c).strip() for c in table.columns]
    for ours, theirs in mapping.items():
        if theirs not in table:
            raise UserError(f"{path}: no column {theirs!r} (for {ours}); columns: {', '.join(table.columns)}")
    table = table.dropna(subset=[mapping[n] for n in REQUIRED])
    time_s, is_absolute = _times_s(table[mapping["time"]], time_unit, absolute)
    altitude = table[mapping["altitude"]].to_numpy(float) if "altitude" in mapping else np.full(len(table), np.nan)
    return Track(time_s, table[mapping["latitude"]].to_numpy(float), table[mapping["longitude"]].to_numpy(float),
                 altitude, absolute=is_absolute, source=str(path), **_attitude(path, table, mapping))


def _attitude(path: Path, table: pd.DataFrame, mapping: dict) -> dict:
    """yaw_deg, pitch_deg, roll_deg of the Track (degrees, NaN where a cell is empty), {} without."""
    if "yaw" not in mapping and "pitch" not in mapping:
        if "roll" in mapping:
            raise UserError("--columns: roll without yaw and pitch: give yaw=<column>,pitch=<column> too")
        return {}
    if "yaw" not in mapping or "pitch" not in mapping:
        missing = "pitch" if "yaw" in mapping else "yaw"
        raise UserError(f"--columns: give {missing}=<its column in {path.name}> too (yaw and pitch go together)")
    angles = {}
    for ours in ("yaw", "pitch", "roll"):
        if ours not in mapping:
            angles[f"{ours}_deg"] = np.zeros(len(table))
            continue
        values = pd.to_numeric(table[mapping[ours]], errors="coerce")
        bad = values.isna() & table[mapping[ours]].notna()
        if bad.any():
            index = bad.idxmax()
            raise UserError(f"{path}: line {index + 2}: column {mapping[ours]!r} ({ours}): "
                            f"{table[mapping[ours]][index]!r} is not a number")
        angles[f"{ours}_deg"] = values.to_numpy(float)
    return angles
