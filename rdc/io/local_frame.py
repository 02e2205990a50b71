"""The local frame's origin (`centroid.txt`): local = CRS coordinates - origin, so that float32 keeps
sub-millimetre precision (a projected coordinate such as 6862170.123 does not fit float32).

The origin is chosen once and then kept: a new or re-cleaned scan moves the scan's centroid by
millimetres to metres, and a moved origin would move every photo's and video's local position and redo
the SfM, the localization and everything after them. prepare_lidar keeps the origin of its previous run
while the new scan's centroid lies within ORIGIN_REUSE_M of it; a first run takes the centroid rounded to
ORIGIN_GRID_M, so that a run from scratch on a re-cleaned scan finds the same origin too (unless the
centroid crossed a multiple of the grid). The steps reading the origin depend on its content
(`origin_digest`), not on prepare_lidar having rerun.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

ORIGIN_FILE = "centroid.txt"  # the workspace artifact (its historical name): x y z, CRS units
ORIGIN_GRID_M = 10.0
ORIGIN_REUSE_M = 1000.0  # float32 still resolves 0.1 mm at this distance


def choose_origin(centroid: np.ndarray, previous: np.ndarray | None) -> np.ndarray:
    """The origin for a scan of this `centroid` (float64, CRS units): `previous` (the origin an earlier
    run of the workspace recorded) while within ORIGIN_REUSE_M, else the centroid rounded to the grid."""
    centroid = np.asarray(centroid, float)
    if previous is not None and previous.shape == centroid.shape and \
            np.linalg.norm(centroid - previous) <= ORIGIN_REUSE_M:
        return np.asarray(previous, float)
    return np.round(centroid / ORIGIN_GRID_M) * ORIGIN_GRID_M


def read_origin(path: Path) -> np.ndarray | None:
    """The origin recorded in `path` (centroid.txt), None when there is none (or it is unreadable)."""
    try:
        origin = np.loadtxt(path, ndmin=1)
    except (OSError, ValueError):
        return None
    return origin if origin.shape == (3,) and np.isfinite(origin).all() else None


def origin_digest(workspace_root: Path) -> str:
    """Content digest of the workspace's origin: what a step shifting positions by it depends on, so that
    a rerun of prepare_lidar that keeps the origin does not make it stale."""
    from rdc.workspace import content_digest

    return content_digest(Path(workspace_root) / ORIGIN_FILE)
