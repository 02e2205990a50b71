"""EXIF of photos: GPS position and capture time (Pillow)."""

from __future__ import annotations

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
    """{'latitude', 'longitude', 'altitude'} when the photo has GPS, 'time_us' when it has a date."""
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
    stamp = exif.get_ifd(EXIF_IFD).get(DATETIME_ORIGINAL) or exif.get(0x0132)
    if stamp:
        try:
            moment = datetime.strptime(str(stamp).strip(), "%Y:%m:%d %H:%M:%S").replace(tzinfo=timezone.utc)
            out["time_us"] = int(moment.timestamp() * 1e6)
        except ValueError:
            pass
    return out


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
