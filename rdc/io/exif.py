"""EXIF of photos: GPS position and capture time (Pillow); a DJI photo's gimbal attitude (its XMP)."""

from __future__ import annotations

import re
from datetime import datetime, timezone
from pathlib import Path

from PIL import Image

from rdc.errors import UserError

GPS_IFD = 0x8825
EXIF_IFD = 0x8769
DATETIME_ORIGINAL = 0x9003


def _degrees(dms, ref) -> float:
    degrees, minutes, seconds = (float(v) for v in dms)
    value = degrees + minutes / 60 + seconds / 3600
    return -value if ref in ("S", "W", b"S", b"W") else value


def read_exif(path: Path) -> dict:
    """{'latitude', 'longitude', 'altitude'} when the photo has GPS, 'time_us' when it has a date,
    'yaw_deg', 'pitch_deg', 'roll_deg' when it is a DJI photo with its gimbal's attitude."""
    with Image.open(path) as image:
        exif = image.getexif()
        size = image.size
    out = {"width": size[0], "height": size[1]}
    gps = exif.get_ifd(GPS_IFD)
    if gps and 2 in gps and 4 in gps:
        out["latitude"] = _degrees(gps[2], gps.get(1, "N"))
        out["longitude"] = _degrees(gps[4], gps.get(3, "E"))
        altitude = float(gps.get(6, 0.0))
        below = gps.get(5, 0)
        out["altitude"] = -altitude if below in (1, b"\x01") else altitude
    out.update(dji_gimbal_attitude(path))
    stamp = exif.get_ifd(EXIF_IFD).get(DATETIME_ORIGINAL) or exif.get(0x0132)
    if stamp:
        try:
            moment = datetime.strptime(str(stamp).strip(), "%Y:%m:%d %H:%M:%S").replace(tzinfo=timezone.utc)
            out["time_us"] = int(moment.timestamp() * 1e6)
        except ValueError:
            pass
    return out


# DJI's XMP fields of the camera's attitude (drone-dji namespace, degrees): the gimbal's angles are
# absolute, in the NED frame with rotation order ZYX (DJI's manuals: yaw from true north clockwise,
# pitch 0 horizontal and -90 straight down, roll), i.e. the camera's own attitude, what
# rdc.geometry.attitude converts. The Flight{Yaw,Pitch,Roll}Degree fields are the aircraft's body,
# which the gimbal turns away from: not the camera's, not used.
DJI_GIMBAL = {"yaw_deg": "GimbalYawDegree", "pitch_deg": "GimbalPitchDegree", "roll_deg": "GimbalRollDegree"}
XMP_BYTES = 1 << 20  # the XMP packet sits in the file's first segments
_NUMBER = r"\s*([-+]?\d+(?:\.\d*)?)\s*"


def dji_gimbal_attitude(path: Path) -> dict:
    """{'yaw_deg', 'pitch_deg', 'roll_deg'} of a DJI photo's XMP (attribute or element form), {} when
    it has no gimbal yaw and pitch (roll alone missing: 0)."""
    with open(path, "rb") as f:
        head = f.read(XMP_BYTES)
    start, end = head.find(b"<x:xmpmeta"), head.find(b"</x:xmpmeta>")
    if start < 0 or end < start:
        return {}
    xmp = head[start:end].decode("utf-8", errors="replace")
    angles = {}
    for ours, field in DJI_GIMBAL.items():
        found = (re.search(rf'drone-dji:{field}\s*=\s*"{_NUMBER}"', xmp)
                 or re.search(rf"<drone-dji:{field}>{_NUMBER}</drone-dji:{field}>", xmp))
        if found:
            angles[ours] = float(found.group(1))
    if "yaw_deg" not in angles or "pitch_deg" not in angles:
        return {}
    return {"roll_deg": 0.0, **angles}


def decoded_size(path: Path) -> tuple[int, int]:
    """(width, height) of an image that decodes completely, else a UserError naming the file (a
    truncated JPEG opens and has a size: only decoding all of it shows that its end is missing)."""
    try:
        with Image.open(path) as image:
            size = image.size
            if image.format == "JPEG":
                image.draft("RGB", (max(1, size[0] // 8), max(1, size[1] // 8)))  # DCT scaling: 1/8 of the work
            image.load()
    except (OSError, SyntaxError, ValueError) as exc:  # Pillow raises these for damaged files
        raise UserError(f"{path}: not a complete image ({exc}); copy it again or remove it") from None
    return size


def gps_exif(latitude: float, longitude: float, altitude: float) -> Image.Exif:
    """An Exif block carrying a GPS position (what a camera with GPS writes)."""
    def dms(value):
        value = abs(value)
        degrees, minutes = int(value), int((abs(value) - int(value)) * 60)
        return (float(degrees), float(minutes), round((value - degrees - minutes / 60) * 3600, 6))

    exif = Image.Exif()
    exif[GPS_IFD] = {1: "N" if latitude >= 0 else "S", 2: dms(latitude),
                     3: "E" if longitude >= 0 else "W", 4: dms(longitude),
                     5: 0 if altitude >= 0 else 1, 6: abs(float(altitude))}
    return exif


FOCAL_35MM = 0xA405


def focal_exif(exif: Image.Exif, focal_35mm: float) -> Image.Exif:
    """Add a 35 mm-equivalent focal length (what phones write, and what COLMAP starts from)."""
    exif.get_ifd(EXIF_IFD)[FOCAL_35MM] = int(round(focal_35mm))
    return exif
