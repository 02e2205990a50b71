"""GPX 1.0/1.1 tracks (`<trk><trkseg><trkpt lat=".." lon=".."><ele>..</ele><time>..</time>`), from a
phone app, a GPS logger or a flight log converter. Times are absolute (UTC): the frames are put on
the track by the video's start time (`rdc metadata --start`, else the video's creation time)."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from rdc.errors import UserError
from rdc.io.telemetry import Track, parse_time_s


def _local(tag: str) -> str:
    return tag.rsplit("}", 1)[-1]


def _child_text(element, name: str) -> str | None:
    for child in element:
        if _local(child.tag) == name:
            return child.text
    return None


def read(path: Path, **_) -> Track:
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as exc:
        raise UserError(f"{path}: not a readable GPX file ({exc})") from None
    rows = []
    for point in root.iter():
        if _local(point.tag) not in ("trkpt", "rtept", "wpt"):
            continue
        when = _child_text(point, "time")
        if when is None:
            continue
        elevation = _child_text(point, "ele")
        rows.append((parse_time_s(when), float(point.get("lat")), float(point.get("lon")),
                     float(elevation) if elevation is not None else np.nan))
    if not rows:
        raise UserError(f"{path}: no track point with a <time>")
    time_s, latitude, longitude, altitude = np.array(rows).T
    return Track(time_s, latitude, longitude, altitude, absolute=True, source=str(path))
