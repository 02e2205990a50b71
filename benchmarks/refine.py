"""Per-image refinement against the scan (rdc.geometry.image_poses.pose_image): seconds per image at
640x480 and 1920x1080 against a 1M- and a 10M-point coloured scan, at N and 10N images, and the
ratio t(10N) / t(N) (linear: about 10), and the N first images' time again inside the 10N run (the
10N views begin with the N views).

The scan is a textured wall (a real photograph, scikit-image's, mapped onto a 12 x 8 m plane with
some relief), the images are the scan rendered from poses 4-6 m in front of it, and each starts 3 cm
and 0.3 deg off. Run: python benchmarks/refine.py [--sizes 1,10] [--images 2] [--pooled-renders 8]
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from rdc.geometry import image_poses
from rdc.geometry import image_to_scan as its
from rdc.geometry.camera import CameraModel
from rdc.geometry.poses import cam_from_world_matrix, camera_center
from rdc.geometry.scan_view import render_scan

OPTIONS = {"pnp_max_error_px": 3.0, "min_inliers": 20, "min_held_out": 5}


def textured_wall(points: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, float]:
    from skimage import data

    texture = cv2.resize(data.astronaut(), (1200, 800), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    rng = np.random.default_rng(seed)
    uv = rng.uniform(0, 1, (points, 2))
    xyz = np.stack([12 * uv[:, 0] - 6, 8 * uv[:, 1] - 4, 0.2 * np.sin(3 * uv[:, 0]) * np.cos(2 * uv[:, 1])], axis=1)
    rgb = texture[(uv[:, 1] * 799).astype(int), (uv[:, 0] * 1199).astype(int)]
    spacing = float(np.sqrt(96.0 / points))
    return xyz, rgb, spacing


def camera_of(width: int, height: int) -> CameraModel:
    colmap = __import__("pycolmap").Camera(model="PINHOLE", width=width, height=height,
                                           params=[0.9 * width, 0.9 * width, width / 2, height / 2])
    return CameraModel.from_pycolmap(colmap)


def views(count: int, seed: int = 1) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    poses = []
    for _ in range(count):
        center = np.array([rng.uniform(-2, 2), rng.uniform(-1.5, 1.5), rng.uniform(4, 6)])
        forward = np.array([0, 0, 0.0]) - center
        forward /= np.linalg.norm(forward)
        right = np.cross(forward, [0, 1.0, 0])
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        poses.append(cam_from_world_matrix(np.stack([right, down, forward], axis=1), center))
    return poses


def time_images(scan, camera: CameraModel, poses: list[np.ndarray], folder) -> tuple[list[float], int]:
    """(CPU seconds of each image, images confirmed)."""
    xyz, rgb, spacing = scan
    seconds, confirmed = [], 0
    for k, pose in enumerate(poses):
        photo_path = folder / f"{camera.width}_{k}.png"
        view = render_scan(xyz, rgb, camera, pose, spacing)
        cv2.imwrite(str(photo_path), view.image[:, :, ::-1])
        turn = Rotation.from_rotvec(np.radians(0.3) * np.array([0, 1.0, 0])).as_matrix()
        start = cam_from_world_matrix(pose[:, :3].T @ turn, camera_center(pose) + [0.03, 0, 0])
        began = time.process_time()
        photo = its.load_photo(photo_path, photo_path.name, camera, start)
        confirmed += image_poses.pose_image(photo, scan, start, OPTIONS).status == "confirmed"
        seconds.append(time.process_time() - began)
    return seconds, confirmed


def main() -> None:
    import tempfile
    from pathlib import Path

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="1,10", help="scan sizes in millions of points")
    parser.add_argument("--images", type=int, default=2, help="N (10N is also timed)")
    parser.add_argument("--pooled-renders", type=int, default=1, help="register_lidar.image_pooled_renders")
    args = parser.parse_args()
    OPTIONS["pooled_renders"] = args.pooled_renders
    with tempfile.TemporaryDirectory() as folder:
        for millions in [float(s) for s in args.sizes.split(",")]:
            scan = textured_wall(int(millions * 1e6))
            for width, height in ((640, 480), (1920, 1080)):
                camera = camera_of(width, height)
                n = args.images
                at_n, ok_n = time_images(scan, camera, views(n), Path(folder))
                at_10n, ok_10n = time_images(scan, camera, views(10 * n), Path(folder))
                per_n, per_10n = np.mean(at_n), np.mean(at_10n)
                # the 10N views begin with the N views (one seed): the same images timed again in the 10N run
                # tell a cost that grows with the count from later images that cost more
                same = np.mean(at_10n[:n]) / per_n
                print(f"{millions:g}M points, {width}x{height}: {per_n:.2f} CPU s per image at N = {n}, "
                      f"{per_10n:.2f} at 10N = {10 * n}; t(10N) / t(N) = {10 * per_10n / per_n:.1f}; the N first "
                      f"images {same:.2f}x their time at N, the 9N others {np.mean(at_10n[n:]) / per_n:.2f}x; "
                      f"confirmed {ok_n + ok_10n} of {11 * n}")


if __name__ == "__main__":
    main()
