"""Resizing of image + depth pairs (depth by min-pooling) and the per-sequence visualization video."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from rdc.geometry.camera import CameraModel

ORANGE_RGB = (255, 140, 0)


def resized_camera(camera: CameraModel, width: int) -> CameraModel:
    return camera.rescaled(width, int(round(camera.height * width / camera.width)))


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


LABELS = ("image", "ground truth", "blend", "occlusion depth")


def _font_scale(cell_width: int) -> float:
    return max(0.35, cell_width / 700)


def put_label(image: np.ndarray, text: str, corner: tuple[int, int], scale: float) -> None:
    """White text on a dark box, its top-left corner at `corner` (in place)."""
    thickness = max(1, int(round(scale * 1.6)))
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    x, y = corner
    pad = max(2, h // 4)
    cv2.rectangle(image, (x, y), (min(x + w + 2 * pad, image.shape[1] - 1), min(y + h + base + 2 * pad, image.shape[0] - 1)),
                  (0, 0, 0), -1)
    cv2.putText(image, text, (x + pad, y + pad + h), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thickness, cv2.LINE_AA)


def colour_bar(width: int, height: int, near_m: float, far_m: float, colormap: int) -> np.ndarray:
    """The depth colour scale as an RGB strip: far on the left, near on the right (inverse depth)."""
    t = np.linspace(0.0, 1.0, width)
    depth = 1.0 / (1 / far_m + t * (1 / near_m - 1 / far_m))
    return np.repeat(colorize(depth[None, :], near_m, far_m, colormap), height, axis=0)


def _metres(value: float) -> str:
    return f"{value:.3g} m" if value < 1000 else f"{value:,.0f} m"


def draw_colour_bar(cell: np.ndarray, near_m: float, far_m: float, colormap: int) -> None:
    """A colour bar with its far, middle and near depths along the bottom of `cell` (in place)."""
    height, width = cell.shape[:2]
    bar_h, margin = max(6, height // 24), max(4, width // 20)
    scale = _font_scale(width) * 0.8
    bar_w = width - 2 * margin
    top = height - bar_h - margin
    cell[top:top + bar_h, margin:margin + bar_w] = colour_bar(bar_w, bar_h, near_m, far_m, colormap)
    middle = 1.0 / (0.5 / far_m + 0.5 / near_m)
    (_, text_h), _ = cv2.getTextSize("0", cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    for fraction, value in ((0.0, far_m), (0.5, middle), (1.0, near_m)):
        text = _metres(value)
        (text_w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        x = int(np.clip(margin + fraction * bar_w - text_w / 2, 0, width - text_w - 6))
        put_label(cell, text, (x, max(0, top - 2 * text_h - 6)), scale)


def grid_frame(image_rgb: np.ndarray, depth_m: np.ndarray, occlusion_m: np.ndarray, near_m: float, far_m: float,
               interpolated: bool, name: str | None = None) -> np.ndarray:
    """2x2: image, ground truth (rainbow), blend, occlusion depth (bone); each cell labelled, the frame
    name on the image, a colour bar in metres on the ground truth; orange border if interpolated."""
    height, width = depth_m.shape
    half = (width // 2 // 2 * 2, height // 2 // 2 * 2)
    image = cv2.resize(image_rgb, (width, height), interpolation=cv2.INTER_AREA)
    gt = colorize(depth_m, near_m, far_m, cv2.COLORMAP_RAINBOW, dilate_px=max(1, width // 640))
    blend = np.where(gt.any(axis=2, keepdims=True), (0.4 * image + 0.6 * gt).astype(np.uint8), image)
    occlusion = colorize(occlusion_m, near_m, far_m, cv2.COLORMAP_BONE)
    cells = [cv2.resize(c, half, interpolation=cv2.INTER_AREA) for c in (image, gt, blend, occlusion)]
    scale = _font_scale(half[0])
    for cell, label in zip(cells, LABELS):
        put_label(cell, label + (" (interpolated pose)" if interpolated and label == "image" else ""), (4, 4), scale)
    if name:
        (_, text_h), _ = cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
        put_label(cells[0], name, (4, half[1] - 2 * text_h - 12), scale)
    draw_colour_bar(cells[1], near_m, far_m, cv2.COLORMAP_RAINBOW)
    draw_colour_bar(cells[3], near_m, far_m, cv2.COLORMAP_BONE)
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
