"""Camera models: COLMAP's (through pycolmap), so every model COLMAP estimates is handled the same."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pycolmap


@dataclass(frozen=True)
class CameraModel:
    model: str  # a COLMAP model name: SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, ...
    width: int
    height: int
    params: tuple[float, ...]

    def to_pycolmap(self) -> pycolmap.Camera:
        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=list(self.params))

    @classmethod
    def from_pycolmap(cls, camera: pycolmap.Camera) -> "CameraModel":
        return cls(camera.model.name, int(camera.width), int(camera.height),
                   tuple(float(p) for p in camera.params))

    def to_dict(self) -> dict:
        return {"model": self.model, "width": self.width, "height": self.height,
                "params": [float(p) for p in self.params]}

    @classmethod
    def from_dict(cls, data: dict) -> "CameraModel":
        return cls(str(data["model"]), int(data["width"]), int(data["height"]),
                   tuple(float(p) for p in data["params"]))

    def rescaled(self, width: int, height: int) -> "CameraModel":
        """The same camera for the image resized to width x height (COLMAP's rescale: the focal
        lengths and principal point scaled, the distortion kept)."""
        if (width, height) == (self.width, self.height):
            return self
        camera = self.to_pycolmap()
        camera.rescale(int(width), int(height))
        return replace(self, width=int(width), height=int(height), params=tuple(float(p) for p in camera.params))

    def calibration_matrix(self) -> np.ndarray:
        return np.asarray(self.to_pycolmap().calibration_matrix())

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) camera-space directions with z = 1 through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width) + 0.5, np.arange(self.height) + 0.5)
        pixels = np.stack([u.ravel(), v.ravel()], axis=1)
        normalized = np.asarray(self.to_pycolmap().cam_from_img(pixels))
        rays = np.concatenate([normalized, np.ones((len(normalized), 1))], axis=1)
        return rays.reshape(self.height, self.width, 3)

    def project(self, points_cam: np.ndarray) -> np.ndarray:
        """Pixel coordinates (N, 2), COLMAP convention (top-left pixel centre at 0.5, 0.5)."""
        return np.asarray(self.to_pycolmap().img_from_cam(np.asarray(points_cam, float)))
