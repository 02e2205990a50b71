"""The scan seen from a camera: its points splatted into a colour image and a depth map, the nearest
point per pixel winning, with the points that leak through gaps between nearer points removed.

What the image-to-scan registration matches photos against (ETH3D and LaMAR register images to the
scan the same way: render it where the camera is thought to be, match, and pose the camera)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numba
import numpy as np

from rdc.geometry.camera import CameraModel
from rdc.geometry.frustum import PROJECTED_MODELS, pixels_in_image


@dataclass
class ScanView:
    image: np.ndarray  # (H, W, 3) uint8, grey where no point landed
    depth_m: np.ndarray  # (H, W) float32, z in the camera frame; inf where no point landed
    cam_from_world: np.ndarray  # 3x4
    camera: CameraModel
    winner: np.ndarray | None = None  # (H, W) int64: index of the scan point seen at each pixel, -1 where none

    @property
    def covered(self) -> float:
        return float(np.isfinite(self.depth_m).mean())

    def points_at(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(world points (M, 3), mask (N,)) under `pixels` (N, 2), COLMAP pixel coordinates."""
        ij = np.floor(pixels).astype(int)
        inside = (ij[:, 0] >= 0) & (ij[:, 1] >= 0) & (ij[:, 0] < self.depth_m.shape[1]) & (ij[:, 1] < self.depth_m.shape[0])
        depth = np.full(len(pixels), np.inf)
        depth[inside] = self.depth_m[ij[inside, 1], ij[inside, 0]]
        ok = np.isfinite(depth)
        rays = np.asarray(self.camera.to_pycolmap().cam_from_img(np.asarray(pixels[ok], float)))
        points_cam = np.concatenate([rays, np.ones((len(rays), 1))], axis=1) * depth[ok, None]
        rotation, translation = self.cam_from_world[:, :3], self.cam_from_world[:, 3]
        return (points_cam - translation) @ rotation, ok


@numba.njit(cache=True)
def _splat(columns, rows, depth, radius, width, height, zbuffer, winner):
    for i in range(len(depth)):
        c0, r0, z = columns[i], rows[i], depth[i]
        for r in range(max(r0 - radius, 0), min(r0 + radius + 1, height)):
            for c in range(max(c0 - radius, 0), min(c0 + radius + 1, width)):
                if z < zbuffer[r, c]:
                    zbuffer[r, c] = z
                    winner[r, c] = i


@numba.njit(cache=True)
def _fill_holes(zbuffer, winner, reach):
    """Empty pixels take the nearest point within `reach` pixels (the scan's gaps, not its edges:
    a pixel fills only when points surround it on both sides along a row or a column)."""
    height, width = zbuffer.shape
    out_z, out_w = zbuffer.copy(), winner.copy()
    for r in range(height):
        for c in range(width):
            if winner[r, c] >= 0:
                continue
            sides = 0
            for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
                for k in range(1, reach + 1):
                    rr, cc = r + dr * k, c + dc * k
                    if 0 <= rr < height and 0 <= cc < width and winner[rr, cc] >= 0:
                        sides += 1
                        break
            if sides < 3:
                continue
            best, best_d = -1, 1 << 30
            for rr in range(max(r - reach, 0), min(r + reach + 1, height)):
                for cc in range(max(c - reach, 0), min(c + reach + 1, width)):
                    d = (rr - r) ** 2 + (cc - c) ** 2
                    if winner[rr, cc] >= 0 and d < best_d:
                        best, best_d = winner[rr, cc], d
                        out_z[r, c] = zbuffer[rr, cc]
            out_w[r, c] = best
    return out_z, out_w


def splat_radius(spacing_m: float, focal_px: float, depth_m: float, max_radius: int = 4) -> int:
    """Half-size in pixels of a point's square so that neighbouring points touch at that depth."""
    return int(np.clip(np.ceil(0.5 * focal_px * spacing_m / max(depth_m, 1e-6)), 0, max_radius))


MIN_DEPTH_M = 1e-3


def _in_image(xyz: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray):
    """(columns, rows, depth float32, index into xyz) of the points in front of the camera whose
    pixel lies in the image: in one numba pass for the models it projects as pycolmap does."""
    rotation = np.ascontiguousarray(cam_from_world[:, :3], np.float64)
    translation = np.ascontiguousarray(cam_from_world[:, 3], np.float64)
    if camera.model in PROJECTED_MODELS:
        index, columns, rows, depth = pixels_in_image(xyz, rotation, translation, MIN_DEPTH_M,
                                                      PROJECTED_MODELS[camera.model],
                                                      np.asarray(camera.params, np.float64), camera.width, camera.height)
        return columns, rows, depth, index
    points_cam = xyz @ rotation.T + translation
    front = np.flatnonzero(points_cam[:, 2] > MIN_DEPTH_M)
    pixels = camera.project(points_cam[front]) if len(front) else np.zeros((0, 2))
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < camera.width)
              & (pixels[:, 1] < camera.height))
    pixels, index = pixels[inside], front[inside]
    return (pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64), points_cam[index, 2].astype(np.float32),
            index)


def _zbuffer(xyz: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray, spacing_m: float,
             leak_ratio: float, leak_window_factor: int = 2, smooth_only: bool = False):
    """(depth (H, W), index into xyz of the point seen at each pixel or -1, splat radius)."""
    columns, rows, depth, index = _in_image(xyz, camera, cam_from_world)
    zbuffer = np.full((camera.height, camera.width), np.inf, np.float32)
    winner = np.full((camera.height, camera.width), -1, np.int64)
    radius = 0
    if len(depth):
        focal = float(camera.calibration_matrix()[0, 0])
        radius = splat_radius(spacing_m, focal, float(np.median(depth)))
        _splat(columns, rows, depth, radius, camera.width, camera.height, zbuffer, winner)
        window = leak_window_factor * (radius + 1) + 3
        nearest = cv2.erode(zbuffer, np.ones((window, window), np.uint8))
        with np.errstate(invalid="ignore"):
            leaked = np.isfinite(zbuffer) & (zbuffer - nearest > leak_ratio * nearest)
        if smooth_only:  # also empty pixels near a depth jump: the silhouettes' neighbours
            farthest = cv2.dilate(np.where(np.isfinite(zbuffer), zbuffer, 0).astype(np.float32),
                                  np.ones((window, window), np.uint8))
            with np.errstate(invalid="ignore"):
                leaked |= np.isfinite(zbuffer) & (farthest - nearest > leak_ratio * nearest)
        zbuffer[leaked], winner[leaked] = np.inf, -1
        winner = np.where(winner >= 0, index[np.maximum(winner, 0)], -1)
    return zbuffer, winner, radius


def visible_points(xyz: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray, spacing_m: float,
                   leak_ratio: float = 0.02, leak_window_factor: int = 4, smooth_only: bool = False) -> np.ndarray:
    """Indices of the points the camera sees: the nearest in their pixel, and not behind a nearer
    surface anywhere in a wide window (a point seen through a gap would carve a hole in the
    occlusion surface, so this errs on the side of seeing less); with `smooth_only`, pixels near a
    depth jump see nothing either (a ray grazing a silhouette erodes it)."""
    _, winner, _ = _zbuffer(xyz, camera, cam_from_world, spacing_m, leak_ratio, leak_window_factor, smooth_only)
    return np.unique(winner[winner >= 0])


def render_scan(xyz: np.ndarray, rgb: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray,
                spacing_m: float, leak_ratio: float = 0.05) -> ScanView:
    """Splat the points in front of the camera; a pixel whose depth lies more than `leak_ratio`
    behind the nearest depth around it is a point seen through a gap, and is emptied; gaps between
    points are filled from their nearest neighbour."""
    zbuffer, winner, radius = _zbuffer(xyz, camera, cam_from_world, spacing_m, leak_ratio)
    if (winner >= 0).any():
        zbuffer, winner = _fill_holes(zbuffer, winner, radius + 3)
    image = np.full((camera.height, camera.width, 3), 127, np.uint8)
    hit = winner >= 0
    image[hit] = np.clip(rgb[winner[hit]] * 255.0, 0, 255).astype(np.uint8)
    return ScanView(image, zbuffer, np.asarray(cam_from_world, float)[:3], camera, winner)
