"""A camera's attitude as drones log it (yaw, pitch, roll in degrees) -> the world_from_cam quaternion
of the metadata tables (docs/formats.md).

The angles are DJI's gimbal angles: NED frame (x north, y east, z down), rotation order ZYX, i.e.
`ned_from_body = Rz(yaw) Ry(pitch) Rx(roll)` with the body x forward, y right, z down. Yaw is the
heading, clockwise from true north; pitch 0 is horizontal, -90 straight down (nadir), positive up;
roll positive lowers the image's right side. The camera looks along the body's x axis, the image's
x to the right (body y), its y down (body z): COLMAP's camera axes.

The world is the projected CRS (x east, y north, z up), whose grid north differs from true north by
the meridian convergence: `north_bearing_deg` (the grid bearing of true north, rdc.io.geo) is added
to the yaw.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

# Columns of these matrices: the second frame's axes in the first one.
ENU_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
BODY_FROM_CAM = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # cam x = right, y = down, z = ahead


def world_from_cam_wxyz(yaw_deg, pitch_deg, roll_deg, north_bearing_deg=0.0) -> np.ndarray:
    """(N, 4) unit quaternions (w, x, y, z), w >= 0, of the camera's world_from_cam rotation in the
    projected frame; NaN rows where an angle is missing (not finite)."""
    yaw, pitch, roll, bearing = np.broadcast_arrays(*(np.atleast_1d(np.asarray(v, float))
                                                      for v in (yaw_deg, pitch_deg, roll_deg, north_bearing_deg)))
    out = np.full((len(yaw), 4), np.nan)
    known = np.isfinite(yaw) & np.isfinite(pitch) & np.isfinite(roll) & np.isfinite(bearing)
    if not known.any():
        return out
    angles = np.stack([yaw[known] + bearing[known], pitch[known], roll[known]], axis=1)
    grid_ned_from_body = Rotation.from_euler("ZYX", angles, degrees=True).as_matrix()  # intrinsic z, y', x''
    rotations = ENU_FROM_NED @ grid_ned_from_body @ BODY_FROM_CAM
    xyzw = Rotation.from_matrix(rotations).as_quat()
    wxyz = np.concatenate([xyzw[:, 3:], xyzw[:, :3]], axis=1)
    out[known] = np.where(wxyz[:, :1] < 0, -wxyz, wxyz)
    return out
