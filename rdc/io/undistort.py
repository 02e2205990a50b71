"""Pinhole (undistorted) copies of an exported sequence: `export.undistort: true`.

`<output>/<sequence>_pinhole/` beside `<output>/<sequence>/`: the same frames resampled into a
PINHOLE camera of the same size, focal lengths and principal point (intrinsics.txt, camera.yaml),
the images bilinearly, the depth maps by nearest pixel (a depth is never blended across an edge;
it is the camera z of the point the pixel sees, which undistortion does not change), poses.txt and
the frame lists as they are. Pixels whose ray falls outside the original image are black, no depth.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np

from rdc.geometry.camera import CameraModel
from rdc.io.cameras import read_camera_yaml, write_camera_yaml

SUFFIX = "_pinhole"
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png")
COPIED = ("poses.txt", "metadata.csv", "interpolated.txt", "not_registered.txt")
DISTORTION_FREE = ("SIMPLE_PINHOLE", "PINHOLE")


def pinhole_of(camera: CameraModel) -> CameraModel:
    """PINHOLE with the camera's focal lengths and principal point, same size."""
    fx, fy, cx, cy = (float(v) for v in np.asarray(camera.calibration_matrix())[[0, 1, 0, 1], [0, 1, 2, 2]])
    return CameraModel("PINHOLE", camera.width, camera.height, (fx, fy, cx, cy))


def undistortion_maps(camera: CameraModel, pinhole: CameraModel) -> tuple[np.ndarray, np.ndarray]:
    """For every pinhole pixel, where its ray lands in the distorted image (cv2.remap's convention:
    pixel centres at integers)."""
    rays = pinhole.pixel_rays().reshape(-1, 3)
    landed = camera.project(rays) - 0.5
    shape = (pinhole.height, pinhole.width)
    return landed[:, 0].reshape(shape).astype(np.float32), landed[:, 1].reshape(shape).astype(np.float32)


def undistort_depth(depth: np.ndarray, map_x: np.ndarray, map_y: np.ndarray, invalid: float = np.inf) -> np.ndarray:
    out = cv2.remap(depth.astype(np.float32), map_x, map_y, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT,
                    borderValue=float(invalid))
    return out


def undistort_image(image: np.ndarray, map_x: np.ndarray, map_y: np.ndarray) -> np.ndarray:
    return cv2.remap(image, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def undistort_sequence(source: Path, target: Path | None = None) -> int:
    """Write the pinhole copy of the exported sequence folder `source`; returns the frames written."""
    source = Path(source)
    target = Path(target) if target else source.with_name(source.name + SUFFIX)
    camera = read_camera_yaml(source / "camera.yaml")
    pinhole = pinhole_of(camera)
    if target.exists():
        shutil.rmtree(target)
    target.mkdir(parents=True)
    map_x, map_y = undistortion_maps(camera, pinhole)
    np.savetxt(target / "intrinsics.txt", pinhole.calibration_matrix(), fmt="%.9g")
    write_camera_yaml(target / "camera.yaml", pinhole)
    for name in COPIED:
        if (source / name).is_file():
            shutil.copy2(source / name, target / name)
    frames = 0
    for depth_path in sorted(source.glob("*.npy")):
        image_path = next((source / f"{depth_path.stem}{s}" for s in IMAGE_SUFFIXES
                           if (source / f"{depth_path.stem}{s}").is_file()), None)
        np.save(target / depth_path.name, undistort_depth(np.load(depth_path), map_x, map_y))
        if image_path is not None:
            image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
            cv2.imwrite(str(target / f"{depth_path.stem}.jpg"), undistort_image(image, map_x, map_y),
                        [cv2.IMWRITE_JPEG_QUALITY, 95])
        frames += 1
    return frames
