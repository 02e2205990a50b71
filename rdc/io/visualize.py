"""Resizing of image + depth pairs (depth by min-pooling) and the per-sequence visualization video."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from rdc.geometry.camera import CameraModel

ORANGE_RGB = (255, 140, 0)


def resized_camera(camera: CameraModel, width: int) -> CameraModel:
    height = int(round(camera.height * width / camera.width))
    colmap_camera = camera.to_pycolmap()
    colmap_camera.rescale(width, height)
    return replace(camera, width=width, height=height, params=tuple(float(p) for p in colmap_camera.params))


def min_pool_depth(depth_m: np.ndarray, width: int, height: int, invalid: float = np.inf) -> np.ndarray:
    """Each target pixel keeps the nearest valid depth among the source pixels whose centre falls in
    it: no averaging across depth edges, no value made up."""
    rows, cols = np.nonzero(np.isfinite(depth_m) & (depth_m > 0))
    target_row = np.minimum(((rows + 0.5) * height / depth_m.shape[0]).astype(int), height - 1)
    target_col = np.minimum(((cols + 0.5) * width / depth_m.shape[1]).astype(int), width - 1)
    out = np.full(height * width, np.inf, np.float32)
    np.minimum.at(out, target_row * width + target_col, depth_m[rows, cols].astype(np.float32))
    out[~np.isfinite(out)] = invalid
    return out.reshape(height, width)


def colorize(depth_m: np.ndarray, near_m: float, far_m: float, colormap: int, dilate_px: int = 0) -> np.ndarray:
    """RGB image of inverse depth between near and far; black where there is no depth."""
    valid = np.isfinite(depth_m) & (depth_m > 0)
    inverse = np.where(valid, 1.0 / np.maximum(depth_m, 1e-6), 0)
    scaled = (inverse - 1 / far_m) / (1 / near_m - 1 / far_m)
    gray = (np.clip(scaled, 0, 1) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(gray, colormap), cv2.COLOR_BGR2RGB)
    rgb[~valid] = 0
    if dilate_px:  # sparse ground truth is hard to see at video size
        kernel = np.ones((2 * dilate_px + 1,) * 2, np.uint8)
        grown = cv2.dilate(rgb, kernel)
        rgb = np.where(cv2.dilate(valid.astype(np.uint8), kernel)[..., None] > 0, np.where(valid[..., None], rgb, grown), 0)
    return rgb


def depth_range(occlusion_maps: list[np.ndarray]) -> tuple[float, float]:
    values = np.concatenate([m[m > 0].ravel()[::97] for m in occlusion_maps] + [np.array([1.0, 100.0])])
    near, far = np.quantile(values, [0.02, 0.98])
    return float(max(near, 1e-3)), float(max(far, near * 1.5))


def grid_frame(image_rgb: np.ndarray, depth_m: np.ndarray, occlusion_m: np.ndarray, near_m: float, far_m: float,
               interpolated: bool) -> np.ndarray:
    """2x2: image, ground truth (rainbow), blend, occlusion depth (bone); orange border if interpolated."""
    height, width = depth_m.shape
    half = (width // 2 // 2 * 2, height // 2 // 2 * 2)
    image = cv2.resize(image_rgb, (width, height), interpolation=cv2.INTER_AREA)
    gt = colorize(depth_m, near_m, far_m, cv2.COLORMAP_RAINBOW, dilate_px=max(1, width // 640))
    blend = np.where(gt.any(axis=2, keepdims=True), (0.4 * image + 0.6 * gt).astype(np.uint8), image)
    occlusion = colorize(occlusion_m, near_m, far_m, cv2.COLORMAP_BONE)
    cells = [cv2.resize(c, half, interpolation=cv2.INTER_AREA) for c in (image, gt, blend, occlusion)]
    frame = np.vstack([np.hstack(cells[:2]), np.hstack(cells[2:])])
    if interpolated:
        border = max(4, frame.shape[1] // 160)
        frame[:border], frame[-border:], frame[:, :border], frame[:, -border:] = (ORANGE_RGB,) * 4
    return frame


def read_rgb(path: Path) -> np.ndarray:
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(path)
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
