"""Rigid poses as (R, t) with X_cam = R @ X_world + t (COLMAP's cam_from_world), and helpers."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def look_at(center: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Rotation cam_from_world of a camera at `center` looking at `target` (x right, y down, z ahead)."""
    forward = np.asarray(target, float) - np.asarray(center, float)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight up or down: any right vector will do
        right = np.cross(forward, (0.0, 1.0, 0.0))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])


def rigid_matrix(rotation: np.ndarray, translation: np.ndarray) -> np.ndarray:
    """4x4 matrix of the transform x -> rotation @ x + translation."""
    matrix = np.eye(4)
    matrix[:3, :3] = rotation
    matrix[:3, 3] = translation
    return matrix


def cam_from_world_matrix(world_from_cam_rotation: np.ndarray, center: np.ndarray) -> np.ndarray:
    """3x4 cam_from_world from the camera's orientation in the world and its centre."""
    rotation = np.asarray(world_from_cam_rotation).T
    return np.hstack([rotation, (-rotation @ np.asarray(center))[:, None]])


def camera_center(cam_from_world: np.ndarray) -> np.ndarray:
    return -cam_from_world[:3, :3].T @ cam_from_world[:3, 3]


def quaternion_wxyz(rotation: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix."""
    x, y, z, w = Rotation.from_matrix(rotation).as_quat()
    q = np.array([w, x, y, z])
    return q if q[0] >= 0 else -q


def rotation_from_wxyz(q) -> np.ndarray:
    w, x, y, z = np.asarray(q, float)
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def rotation_angle_deg(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    """Angle of the rotation between two orientations, in degrees."""
    cos = (np.trace(rotation_a.T @ rotation_b) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def motion_in_camera(first_from_cam: np.ndarray, step: int = 1):
    """For each frame i: the displacement to frame i + step in frame i's camera axes (metres), and the
    rotation angle between them (degrees); NaN where either pose is missing or i + step is past the end."""
    count = len(first_from_cam)
    displacement = np.full((count, 3), np.nan)
    angle_deg = np.full(count, np.nan)
    if count > step:
        rotation, center = first_from_cam[:, :, :3], first_from_cam[:, :, 3]
        delta = center[step:] - center[:-step]
        displacement[:-step] = np.einsum("nji,nj->ni", rotation[:-step], delta)  # R_i^T (c_j - c_i)
        relative = np.einsum("nji,njk->nik", rotation[:-step], rotation[step:])
        cosine = (np.trace(relative, axis1=1, axis2=2) - 1) / 2
        angle_deg[:-step] = np.degrees(np.arccos(np.clip(cosine, -1, 1)))
    return displacement, angle_deg


def flight_path_vectors(displacement_cam: np.ndarray, calibration: np.ndarray) -> np.ndarray:
    """The image point the camera moves towards (the focus of expansion), in pixels; NaN when the
    camera does not move forward."""
    with np.errstate(invalid="ignore", divide="ignore"):
        projected = displacement_cam @ calibration.T
        pixels = projected[:, :2] / projected[:, 2:3]
    pixels[~(displacement_cam[:, 2] > 0)] = np.nan
    return pixels
