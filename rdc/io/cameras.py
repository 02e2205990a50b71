"""camera.yaml files: one COLMAP camera model (model, params, width, height).

The export writes them beside each sequence; a user puts one beside a photo group
(`Pictures/<group>/camera.yaml`) or a video (`Videos/<stem>.camera.yaml`) to give known intrinsics,
with an optional `mode`: `fixed` (default: never refined) or `prior` (the starting guess, refined).
"""

from __future__ import annotations

from pathlib import Path

import pycolmap
import yaml

from rdc.errors import UserError
from rdc.geometry.camera import CameraModel

KNOWN_MODES = ("fixed", "prior")


def write_camera_yaml(path: Path, camera: CameraModel) -> None:
    Path(path).write_text(yaml.safe_dump(camera.to_dict(), sort_keys=False))


def read_camera_yaml(path: Path) -> CameraModel:
    return CameraModel.from_dict(yaml.safe_load(Path(path).read_text()))


def _param_count(model: str) -> int:
    return len(pycolmap.Camera.create_from_model_name(1, model, 1.0, 1, 1).params)


def read_known_camera(path: Path, width: int, height: int) -> tuple[CameraModel, str]:
    """(camera, mode) of a user's camera.yaml, checked against the images' size `width` x `height`."""
    try:
        data = yaml.safe_load(Path(path).read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        raise UserError(f"{path}: not readable YAML ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected the keys model, width, height, params (as the export writes)")
    missing = [key for key in ("model", "width", "height", "params") if key not in data]
    if missing:
        raise UserError(f"{path}: missing key '{missing[0]}' (model, width, height, params; mode optional)")
    model, mode = str(data["model"]), str(data.get("mode", "fixed"))
    try:
        expected = _param_count(model)
    except Exception:  # pycolmap raises its own error types for an unknown model name
        raise UserError(f"{path}: model {model!r} is not a COLMAP camera model (e.g. PINHOLE, OPENCV)") from None
    if mode not in KNOWN_MODES:
        raise UserError(f"{path}: mode {mode!r} must be one of {', '.join(KNOWN_MODES)}")
    try:
        params = [float(p) for p in data["params"]]
        size = int(data["width"]), int(data["height"])
    except (TypeError, ValueError):
        raise UserError(f"{path}: params must be a list of numbers, width and height integers") from None
    if len(params) != expected:
        raise UserError(f"{path}: model {model} takes {expected} params, got {len(params)}")
    if size != (width, height):
        raise UserError(f"{path}: the camera is {size[0]}x{size[1]} but the images are {width}x{height}")
    if params[0] <= 0:
        raise UserError(f"{path}: the focal length must be positive, got {params[0]:g}")
    return CameraModel(model, width, height, tuple(params)), mode


def known_camera_columns(table, path: Path) -> None:
    """Fill the metadata columns camera_model, camera_params, camera_mode from `path` when it exists."""
    if not Path(path).is_file():
        table["camera_mode"] = ""
        return
    camera, mode = read_known_camera(path, int(table.width.iloc[0]), int(table.height.iloc[0]))
    table["camera_model"] = camera.model
    table["camera_params"] = " ".join(repr(p) for p in camera.params)
    table["camera_mode"] = mode


def intrinsics_fixed(rows, known_intrinsics: str) -> bool:
    """Whether a sequence's metadata rows hold known intrinsics that must not be refined: its
    camera.yaml's mode, or sfm.known_intrinsics for intrinsics from a metadata CSV."""
    known = rows[(rows.camera_model != "") & (rows.camera_params != "")]
    if not len(known):
        return False
    mode = known.camera_mode.iloc[0] if "camera_mode" in known else ""
    return (mode or known_intrinsics) == "fixed"
