"""Pose accuracy against a reference: Sim3-aligned camera centre and rotation errors."""

from __future__ import annotations

import numpy as np

from rdc.geometry.poses import camera_center, rotation_angle_deg
from rdc.geometry.sim3 import Sim3, umeyama


def pose_errors(estimated: dict[str, np.ndarray], reference: dict[str, np.ndarray],
                alignment: Sim3 | None = None) -> dict:
    """Errors of the common poses (3x4 cam_from_world) after a Sim3 of estimated onto reference.

    The Sim3 is fitted on the camera centres unless `alignment` is given."""
    names = sorted(set(estimated) & set(reference))
    if len(names) < 3:
        raise ValueError(f"only {len(names)} poses in common: at least 3 are needed to align")
    est_centers = np.array([camera_center(estimated[n]) for n in names])
    ref_centers = np.array([camera_center(reference[n]) for n in names])
    sim = alignment or umeyama(est_centers, ref_centers)
    center_error = np.linalg.norm(sim.apply(est_centers) - ref_centers, axis=1)
    rotation_error = np.array([rotation_angle_deg(sim.transform_cam_from_world(estimated[n])[:, :3],
                                                  reference[n][:, :3]) for n in names])
    return {"names": names, "sim3": sim, "center_error_m": center_error, "rotation_error_deg": rotation_error,
            "median_center_error_m": float(np.median(center_error)),
            "median_rotation_error_deg": float(np.median(rotation_error))}
