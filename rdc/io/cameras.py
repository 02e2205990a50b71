"""camera.yaml files: one COLMAP camera model (model, params, width, height)."""

from __future__ import annotations

from pathlib import Path

import yaml

from rdc.geometry.camera import CameraModel


def write_camera_yaml(path: Path, camera: CameraModel) -> None:
    Path(path).write_text(yaml.safe_dump(camera.to_dict(), sort_keys=False))


def read_camera_yaml(path: Path) -> CameraModel:
    return CameraModel.from_dict(yaml.safe_load(Path(path).read_text()))
