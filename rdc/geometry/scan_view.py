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
from rdc.geometry.frustum import PROJECTED_MODELS, pixels_in_blocks, pixels_in_image, point_index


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
def _splat(columns, rows, depth, index, radius, width, height, zbuffer, winner):
    """The nearest point wins each pixel; of two at the same depth, the lower index (whatever the
    order the points come in)."""
    for i in range(len(depth)):
        c0, r0, z = columns[i], rows[i], depth[i]
        for r in range(max(r0 - radius, 0), min(r0 + radius + 1, height)):
            for c in range(max(c0 - radius, 0), min(c0 + radius + 1, width)):
                nearer = z < zbuffer[r, c]
                if nearer or (z == zbuffer[r, c] and winner[r, c] >= 0 and index[i] < index[winner[r, c]]):
                    zbuffer[r, c] = z
                    winner[r, c] = i


@numba.njit(cache=True)
def _centre_wins(columns, rows, depth, u_px, v_px, index, radius, relative_tolerance, zbuffer, winner):
    """After _splat: each pixel shown by the point nearest its centre of those on its visible surface
    (within `relative_tolerance` behind its nearest point), not by the nearest in depth: of the many
    points in a pixel of a receding surface, the nearest lies at the pixel's near edge, and the
    texture would move by up to half a pixel (the squares' half-size more). Of two as near, the lower
    index wins, as in _splat (whatever the order the points come in)."""
    height, width = zbuffer.shape
    nearest = zbuffer.copy()
    best = np.full((height, width), np.inf)
    for i in range(len(depth)):
        c0, r0, z = columns[i], rows[i], depth[i]
        for r in range(max(r0 - radius, 0), min(r0 + radius + 1, height)):
            for c in range(max(c0 - radius, 0), min(c0 + radius + 1, width)):
                if z > nearest[r, c] * (1.0 + relative_tolerance):
                    continue
                d2 = (c + 0.5 - u_px[i]) ** 2 + (r + 0.5 - v_px[i]) ** 2
                if d2 < best[r, c] or (d2 == best[r, c] and index[i] < index[winner[r, c]]):
                    best[r, c] = d2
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


def cover_radius(spacing_m: float, focal_px: float, depth_m: float, max_radius: int = 4) -> int:
    """splat_radius, but none where the points lie half a pixel apart or closer (four a pixel or
    more: they cover it without squares). There a wider square lets the nearest of many points win a
    pixel that another point's centre falls in: on a surface receding from the camera (the ground
    seen from a drone) the texture then moves towards the far side by up to the half-size, and
    every feature matched against the render with it (1-3 px at 40 m: the camera's focal length and
    principal point drift to follow it). Closer to a pixel apart, squares stay: without them the
    gaps of a scan that sparse let too much through (a photo of the small scene, 0.8 px: 48 PnP
    inliers with squares, none without)."""
    if focal_px * spacing_m / max(depth_m, 1e-6) <= 0.5:
        return 0
    return splat_radius(spacing_m, focal_px, depth_m, max_radius)


MIN_DEPTH_M = 1e-3
CENTRE_MAX_RADIUS = 0  # the centre's rule where squares are at most this wide (_zbuffer)


def normalized_view(camera: CameraModel, margin: float = 1e-3):
    """(x bounds, y bounds, squared radius) of the normalized coordinates that the image's border
    undistorts to, widened by `margin`: the frustum of the camera (a PointIndex's blocks are tested
    against its bounds, its points against its radius). None where the border does not undistort
    (a lens beyond what its model inverts: its border's rays do not project back onto it)."""
    width, height = camera.width, camera.height
    along_x, along_y = np.linspace(0, width, 4 * width + 1), np.linspace(0, height, 4 * height + 1)
    border = np.concatenate([np.stack([along_x, np.zeros_like(along_x)], 1),
                             np.stack([along_x, np.full_like(along_x, height)], 1),
                             np.stack([np.zeros_like(along_y), along_y], 1),
                             np.stack([np.full_like(along_y, width), along_y], 1)])
    colmap_camera = camera.to_pycolmap()
    rays = np.asarray(colmap_camera.cam_from_img(border))
    if not np.isfinite(rays).all():
        return None
    back = np.asarray(colmap_camera.img_from_cam(np.c_[rays, np.ones(len(rays))]))
    if np.abs(back - border).max() > 0.5:
        return None
    x_bounds = (rays[:, 0].min() - margin, rays[:, 0].max() + margin)
    y_bounds = (rays[:, 1].min() - margin, rays[:, 1].max() + margin)
    return x_bounds, y_bounds, float(max(x * x for x in x_bounds) + max(y * y for y in y_bounds))


def _in_image(xyz: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray, indexed: bool = True,
              subpixel: bool = False):
    """(columns, rows, depth float32, index into xyz) of the points in front of the camera, inside
    the cone of its image's corners, whose pixel lies in the image: in one numba pass for the models
    it projects as pycolmap does (over the blocks of the view's frustum where the cloud is indexed);
    with `subpixel`, their (u, v) pixel coordinates too."""
    rotation = np.ascontiguousarray(cam_from_world[:, :3], np.float64)
    translation = np.ascontiguousarray(cam_from_world[:, 3], np.float64)
    view = normalized_view(camera)
    radius2 = view[2] if view is not None else np.inf
    if camera.model in PROJECTED_MODELS:
        kind, params = PROJECTED_MODELS[camera.model], np.asarray(camera.params, np.float64)
        blocks = point_index(xyz) if view is not None and indexed else None
        if blocks is None:
            index, columns, rows, depth, u_px, v_px = pixels_in_image(xyz, rotation, translation, MIN_DEPTH_M,
                                                                      radius2, kind, params, camera.width,
                                                                      camera.height)
        else:
            seen = blocks.visible(cam_from_world, view[0], view[1], MIN_DEPTH_M)
            index, columns, rows, depth, u_px, v_px = pixels_in_blocks(
                blocks.xyz, blocks.order, blocks.starts, blocks.ends, seen, rotation, translation, MIN_DEPTH_M,
                radius2, kind, params, camera.width, camera.height)
        return (columns, rows, depth, index) + ((u_px, v_px) if subpixel else ())
    points_cam = xyz @ rotation.T + translation
    depth = points_cam[:, 2]
    in_cone = points_cam[:, 0] ** 2 + points_cam[:, 1] ** 2 <= radius2 * depth ** 2
    front = np.flatnonzero((depth > MIN_DEPTH_M) & in_cone)
    pixels = camera.project(points_cam[front]) if len(front) else np.zeros((0, 2))
    inside = ((pixels[:, 0] >= 0) & (pixels[:, 1] >= 0) & (pixels[:, 0] < camera.width)
              & (pixels[:, 1] < camera.height))
    pixels, index = pixels[inside], front[inside]
    return (pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64), points_cam[index, 2].astype(np.float32),
            index) + ((pixels[:, 0].astype(np.float32), pixels[:, 1].astype(np.float32)) if subpixel else ())


def _zbuffer(xyz: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray, spacing_m: float,
             leak_ratio: float, leak_window_factor: int = 2, smooth_only: bool = False, indexed: bool = True,
             radius_of=splat_radius, centred: bool = False):
    """(depth (H, W), index into xyz of the point seen at each pixel or -1, splat radius); with
    `centred`, the point of the visible surface nearest each pixel's centre wins it (_centre_wins)."""
    columns, rows, depth, index, *subpixel = _in_image(xyz, camera, cam_from_world, indexed, subpixel=centred)
    zbuffer = np.full((camera.height, camera.width), np.inf, np.float32)
    winner = np.full((camera.height, camera.width), -1, np.int64)
    radius = 0
    if len(depth):
        focal = float(camera.calibration_matrix()[0, 0])
        radius = radius_of(spacing_m, focal, float(np.median(depth)))
        _splat(columns, rows, depth, index, radius, camera.width, camera.height, zbuffer, winner)
        if centred and radius <= CENTRE_MAX_RADIUS:
            # where points are sparser than pixels the nearest keeps one coherent layer of a noisy scan
            # (TUM's fused Kinect frames: 9 of 9 photos posed from the scanner's views, 0 of 9 with the
            # centre's rule); the depth a surface spans over a pixel, seen 70 deg off its normal
            u_px, v_px = subpixel
            _centre_wins(columns, rows, depth, u_px, v_px, index, radius, 3.0 / focal, zbuffer, winner)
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
    # not indexed: occlusion_mesh's tiles are sized by its memory budget, which a copy of them would break
    _, winner, _ = _zbuffer(xyz, camera, cam_from_world, spacing_m, leak_ratio, leak_window_factor, smooth_only,
                            indexed=False)
    return np.unique(winner[winner >= 0])


def render_scan(xyz: np.ndarray, rgb: np.ndarray, camera: CameraModel, cam_from_world: np.ndarray,
                spacing_m: float, leak_ratio: float = 0.05) -> ScanView:
    """Splat the points in front of the camera; a pixel whose depth lies more than `leak_ratio`
    behind the nearest depth around it is a point seen through a gap, and is emptied; gaps between
    points are filled from their nearest neighbour. The squares only cover (cover_radius) and, where
    points are denser than pixels, a pixel shows the surface's point nearest its centre
    (_centre_wins): what is matched against a photo must not move its texture."""
    zbuffer, winner, radius = _zbuffer(xyz, camera, cam_from_world, spacing_m, leak_ratio, radius_of=cover_radius,
                                       centred=True)
    if (winner >= 0).any():
        zbuffer, winner = _fill_holes(zbuffer, winner, radius + 3)
    image = np.full((camera.height, camera.width, 3), 127, np.uint8)
    hit = winner >= 0
    image[hit] = np.clip(rgb[winner[hit]] * 255.0, 0, 255).astype(np.uint8)
    return ScanView(image, zbuffer, np.asarray(cam_from_world, float)[:3], camera, winner)
