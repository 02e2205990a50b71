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
