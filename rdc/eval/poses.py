"""Pose accuracy against a reference: Sim3-aligned camera centre and rotation errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError
from rdc.geometry.poses import camera_center, rotation_angle_deg
from rdc.geometry.sim3 import Sim3, umeyama
from rdc.io.poses import read_poses_txt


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


def odometry_scales(dataset, poses_root, frames: list[str]) -> dict[str, float]:
    """Per frame `<sequence>/<name>`: |true displacement| / |predicted displacement| to the next frame
    (the previous one for a sequence's last frame), true from `<dataset>/<sequence>/poses.txt`,
    predicted from `<poses_root>/<sequence>/poses.txt` (KITTI layout, the same rows)."""
    dataset, poses_root = Path(dataset), Path(poses_root)
    scales = {}
    for sequence in sorted({f.split("/")[0] for f in frames}):
        table = dataset / sequence / "metadata.csv"
        predicted_file = poses_root / sequence / "poses.txt"
        if not table.is_file():
            raise UserError(f"--scale odometry: {sequence} has no metadata.csv (not a video sequence)")
        if not predicted_file.is_file():
            raise UserError(f"--scale odometry: {predicted_file} not found (the predictor's own poses, "
                            "KITTI layout, one row per frame of the dataset's poses.txt)")
        names = pd.read_csv(table, dtype={"name": str})["name"].tolist()
        true_centers = read_poses_txt(dataset / sequence / "poses.txt")[:, :, 3]
        predicted_centers = read_poses_txt(predicted_file)[:, :, 3]
        if len(predicted_centers) != len(true_centers):
            raise UserError(f"{predicted_file}: {len(predicted_centers)} poses for {len(true_centers)} frames")
        true_step = np.linalg.norm(np.diff(true_centers, axis=0), axis=1)
        predicted_step = np.linalg.norm(np.diff(predicted_centers, axis=0), axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            ratio = true_step / predicted_step
        ratio = np.append(ratio, ratio[-1:]) if len(ratio) else np.array([np.nan])
        for index, name in enumerate(names):
            scales[f"{sequence}/{name}"] = float(ratio[index])
    return scales
