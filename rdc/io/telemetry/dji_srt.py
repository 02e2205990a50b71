"""DJI's per-frame `.SRT` subtitles (written beside the video by DJI drones when "video captions" is on).

Each block is a number, a `start --> end` time (relative to the video's start) and the telemetry
text. Two published layouts are read:

- current drones (Mavic 2/3, Air 2S, Mini, Phantom 4 RTK): `[latitude: 48.856613] [longitude: 2.352222]
  [rel_alt: 52.300 abs_alt: 120.450]` (older firmware: `[latitude : ...]`, `[altitude: ...]`);
- Phantom 3/4, Mavic Pro: `GPS(2.352222,48.856613,19) BAROMETER:52.3` (longitude first; the third
  number is the GPS fix's satellite count or altitude, BAROMETER the height above take-off).

Consumer drones' captions carry no attitude; enterprise ones (Mavic 3E/3T, Matrice 30) add the
gimbal's `[gb_yaw: .. gb_pitch: .. gb_roll: ..]`, read when present (rdc.geometry.attitude's angles).

`altitude`: `abs` (abs_alt, or the GPS altitude) or `rel` (rel_alt or BAROMETER, height above the take-off
point; add the take-off point's altitude with `altitude_offset_m`).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from rdc.errors import UserError
from rdc.io.telemetry import Track

_TIME = re.compile(r"(\d+):(\d+):(\d+)[,.](\d+)\s*-->")
_NUMBER = r"([-+]?\d+(?:\.\d+)?)"


def _field(text: str, *names: str) -> float | None:
    for name in names:
        found = re.search(rf"\b{name}\s*:\s*{_NUMBER}", text)
        if found:
            return float(found.group(1))
    return None


def _block_position(text: str, altitude: str) -> tuple[float, float, float] | None:
    latitude, longitude = _field(text, "latitude"), _field(text, "longitude", "longtitude")
    if latitude is not None and longitude is not None:
        height = (_field(text, "rel_alt") if altitude == "rel"
                  else _field(text, "abs_alt", "altitude"))
        return latitude, longitude, np.nan if height is None else height
    legacy = re.search(rf"GPS\s*\(\s*{_NUMBER}\s*,\s*{_NUMBER}\s*,\s*{_NUMBER}\s*\)", text)
    if legacy:
        height = _field(text, "BAROMETER") if altitude == "rel" else float(legacy.group(3))
        return float(legacy.group(2)), float(legacy.group(1)), np.nan if height is None else height
    return None


def _block_time_s(text: str) -> float | None:
    found = _TIME.search(text)
    if not found:
        return None
    hours, minutes, seconds, fraction = found.groups()
    return int(hours) * 3600 + int(minutes) * 60 + int(seconds) + int(fraction) / 10 ** len(fraction)


def read(path: Path, altitude: str = "abs", **_) -> Track:
    path = Path(path)
    if altitude not in ("abs", "rel"):
        raise UserError(f"--altitude {altitude!r}: expected abs or rel")
    text = path.read_text(encoding="utf-8", errors="replace").replace("\r\n", "\n")
    rows = []
    for block in re.split(r"\n\s*\n", text):
        time_s, position = _block_time_s(block), _block_position(block, altitude)
        if time_s is not None and position is not None and not (position[0] == 0 and position[1] == 0):
            rows.append((time_s, *position, *_block_attitude(block)))  # (0, 0): DJI's "no GPS fix"
    if not rows:
        raise UserError(f"{path}: no subtitle block with a position (expected DJI's "
                        "'[latitude: ..] [longitude: ..]' or 'GPS(lon,lat,alt)' layout)")
    time_s, latitude, longitude, height, yaw, pitch, roll = np.array(rows, float).T
    attitude = ({"yaw_deg": yaw, "pitch_deg": pitch, "roll_deg": np.nan_to_num(roll)}
                if np.isfinite(yaw).any() else {})
    return Track(time_s, latitude, longitude, height, absolute=False, source=str(path), **attitude)


def _block_attitude(text: str) -> tuple[float, float, float]:
    """The gimbal's (yaw, pitch, roll) of an enterprise drone's caption, NaN where absent."""
    angles = [_field(text, name) for name in ("gb_yaw", "gb_pitch", "gb_roll")]
    if angles[0] is None or angles[1] is None:
        return np.nan, np.nan, np.nan
    return angles[0], angles[1], np.nan if angles[2] is None else angles[2]
