"""Pose text files: 12 numbers per line, a row-major 3x4 matrix (KITTI's layout)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def write_poses_txt(path: Path, matrices: np.ndarray) -> None:
    rows = np.asarray(matrices, float).reshape(-1, 12)
    np.savetxt(path, rows, fmt="%.9g")


def read_poses_txt(path: Path) -> np.ndarray:
    """(N, 3, 4) matrices; NaN rows stay NaN (unregistered frames)."""
    rows = np.loadtxt(path, ndmin=2)
    if rows.shape[1] != 12:
        raise ValueError(f"{path}: expected 12 numbers per line, got {rows.shape[1]}")
    return rows.reshape(-1, 3, 4)
