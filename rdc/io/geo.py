"""GPS (WGS84 latitude, longitude, altitude) to and from a projected CRS, with pyproj."""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from pyproj import CRS, Transformer
from pyproj.exceptions import CRSError

from rdc.errors import UserError


def projected_crs(name: str) -> CRS:
    """The CRS named `name`, which must be projected (metres on a plane), else a UserError."""
    try:
        crs = CRS.from_user_input(name)
    except CRSError:
        raise UserError(f"crs: unknown coordinate reference system {name!r} (try e.g. 'EPSG:2154')") from None
    if not crs.is_projected:
        raise UserError(f"crs: {name!r} is not a projected CRS; give one in metres, e.g. a UTM zone "
                        "('EPSG:326NN') or a national grid ('EPSG:2154')")
    return crs


@lru_cache(maxsize=8)
def _transformer(source: str, target: str) -> Transformer:
    return Transformer.from_crs(CRS.from_user_input(source), CRS.from_user_input(target), always_xy=True)


def wgs84_to_projected(lat_deg, lon_deg, alt_m, crs: str) -> np.ndarray:
    """(N, 3) easting, northing, altitude in `crs` from WGS84 degrees and metres."""
    projected_crs(crs)
    east, north = _transformer("EPSG:4326", crs).transform(np.asarray(lon_deg, float),
                                                            np.asarray(lat_deg, float))
    return np.stack([east, north, np.asarray(alt_m, float)], axis=-1)


def projected_to_wgs84(xyz: np.ndarray, crs: str) -> np.ndarray:
    """(N, 3) latitude, longitude (degrees), altitude (m) from projected coordinates."""
    xyz = np.asarray(xyz, float)
    lon, lat = _transformer(crs, "EPSG:4326").transform(xyz[:, 0], xyz[:, 1])
    return np.stack([lat, lon, xyz[:, 2]], axis=-1)


def north_bearing_deg(lat_deg, lon_deg, crs: str) -> np.ndarray:
    """The grid bearing of true north (degrees, clockwise from the grid's north, the meridian
    convergence) at each WGS84 position: a heading from true north plus it is a bearing in `crs`.
    From the grid direction of a step of 1e-5 degree north; NaN where the position is unknown."""
    lat, lon = np.broadcast_arrays(np.asarray(lat_deg, float), np.asarray(lon_deg, float))
    here = wgs84_to_projected(lat, lon, np.zeros(lat.shape), crs)
    north = wgs84_to_projected(lat + 1e-5, lon, np.zeros(lat.shape), crs)
    step = north - here
    return np.degrees(np.arctan2(step[..., 0], step[..., 1]))
