"""A known length that gives the reconstruction metric scale without GPS or scan (config `scale_reference`).

Three kinds, from the easiest to measure:
- `baseline`: two photos and the true distance between their camera centres (a tripod moved by a
  measured step, a stereo rig);
- `image_points`: two scene points (the ends of a scale bar, two marks on a wall), each marked by
  its pixel in two or more photos and triangulated with the reconstruction's poses, and their true
  distance;
- `model_points`: two points given in sfm/model's own frame (read off in the COLMAP GUI), for
  advanced users.

`measure` returns the distance in the current (georegistered) model frame, the factor to metres and
a simple, stated estimate of its relative uncertainty; `scale_about_centroid` is the similarity that
applies it. Bad values are one-line UserErrors naming the key.
"""

from __future__ import annotations

from pathlib import PurePosixPath

import numpy as np
import pycolmap

from rdc.errors import UserError
from rdc.geometry.sim3 import Sim3

KEY = "scale_reference"
CLICK_ACCURACY_PX = 0.5  # a pixel marked by hand is rarely better than this
MIN_RAY_ANGLE_DEG = 1.0
MAX_DISAGREEMENT_PX = 10.0
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp", ".webp")


def frame_key(image_name: str) -> str | None:
    """`<sequence>/<frame>` of a workspace image name (pictures/<group>/<file>, videos/<stem>/frames/<frame>.jpg)."""
    parts = PurePosixPath(image_name).parts
    if len(parts) == 3 and parts[0] == "pictures":
        return f"{parts[1]}/{PurePosixPath(parts[2]).stem}"
    if len(parts) == 4 and parts[0] == "videos" and parts[2] == "frames":
        return f"{parts[1]}/{PurePosixPath(parts[3]).stem}"
    return None


def _user_key(name) -> str:
    """What a user wrote (dslr/IMG_0001, dslr/IMG_0001.jpg, Pictures/dslr/IMG_0001.JPG) as a frame key."""
    path = PurePosixPath(str(name).replace("\\", "/"))
    if path.parts and path.parts[0].lower() == "pictures":
        path = PurePosixPath(*path.parts[1:])
    return str(path.with_suffix("")) if path.suffix.lower() in IMAGE_SUFFIXES else str(path)


def registered_images(reconstruction: pycolmap.Reconstruction) -> dict[str, pycolmap.Image]:
    images = (reconstruction.image(i) for i in reconstruction.reg_image_ids())
    return {key: image for image in images if (key := frame_key(image.name)) is not None}


def find_image(images: dict, name, key: str) -> pycolmap.Image:
    found = images.get(_user_key(name))
    if found is None:
        example = next(iter(sorted(images)), "dslr/IMG_0001")
        raise UserError(f"{key}: {name!r} is not a registered image of the reconstruction (names are "
                        f"<sequence>/<frame>, e.g. {example})")
    return found


def check_form(section: dict) -> None:
    """The checks that need no reconstruction: the kind's keys are there and of the right shape."""
    kind = section["kind"]
    if kind == "none":
        return
    if section["distance_m"] <= 0:
        raise UserError(f"{KEY}.distance_m: the true distance in metres, must be > 0 for kind {kind}, "
                        f"got {section['distance_m']:g}")
    if kind == "baseline":
        images = section["images"]
        if len(images) != 2:
            raise UserError(f"{KEY}.images: kind baseline needs two photo names, got {len(images)}")
        if _user_key(images[0]) == _user_key(images[1]):
            raise UserError(f"{KEY}.images: the two photos are the same ({images[0]!r})")
    for end in ("point_a", "point_b"):
        value = section[end]
        if kind == "image_points":
            _check_pixels(value, f"{KEY}.{end}")
        elif kind == "model_points":
            _model_point(value, f"{KEY}.{end}")


def _check_pixels(value, key: str) -> None:
    if not isinstance(value, dict):
        raise UserError(f"{key}: expected a mapping {{<sequence>/<frame>: [x, y]}} for kind image_points, got {value!r}")
    if len(value) < 2:
        raise UserError(f"{key}: marked in {len(value)} photo(s), need two or more ({{<sequence>/<frame>: [x, y], ...}})")
    for name, pixel in value.items():
        _pixel(pixel, f"{key}.{name}")


def _pixel(value, key: str) -> np.ndarray:
    try:
        pixel = np.asarray(value, float)
    except (TypeError, ValueError):
        pixel = np.array([])
    if pixel.shape != (2,) or not np.isfinite(pixel).all():
        raise UserError(f"{key}: expected [x, y] pixel coordinates, got {value!r}")
    return pixel


def _model_point(value, key: str) -> np.ndarray:
    try:
        point = np.asarray(value, float)
    except (TypeError, ValueError):
        point = np.array([])
    if point.shape != (3,) or not np.isfinite(point).all():
        raise UserError(f"{key}: expected [x, y, z] in sfm/model's frame for kind model_points, got {value!r}")
    return point


def depth_in(image: pycolmap.Image, reconstruction: pycolmap.Reconstruction) -> float:
    """Median depth of the 3D points the image sees."""
    cam_from_world = np.asarray(image.cam_from_world().matrix())
    xyz = np.array([reconstruction.points3D[p.point3D_id].xyz for p in image.points2D if p.has_point3D()])
    if not len(xyz):
        return float("nan")
    return float(np.median(xyz @ cam_from_world[:3, :3].T[:, 2] + cam_from_world[2, 3]))


def centre_sigma(image: pycolmap.Image, reconstruction: pycolmap.Reconstruction, error_px: float) -> float:
    """A camera centre's uncertainty, conservatively: the reprojection error at the scene's depth."""
    return max(error_px, 0.05) * depth_in(image, reconstruction) / image.camera.mean_focal_length()


def baseline(reconstruction: pycolmap.Reconstruction, section: dict) -> dict:
    images = registered_images(reconstruction)
    a, b = (find_image(images, name, f"{KEY}.images") for name in section["images"])
    distance = float(np.linalg.norm(a.projection_center() - b.projection_center()))
    error_px = reconstruction.compute_mean_reprojection_error()
    sigma = float(np.hypot(centre_sigma(a, reconstruction, error_px), centre_sigma(b, reconstruction, error_px)))
    return {"model_distance": distance, "model_sigma": sigma,
            "images": [frame_key(a.name), frame_key(b.name)],
            "uncertainty_from": f"each camera centre within the mean reprojection error ({error_px:.2f} px) "
                                "times the median scene depth over the focal length (conservative)"}


def triangulate(observations: list[tuple[pycolmap.Image, np.ndarray]], key: str) -> tuple[np.ndarray, dict]:
    """Midpoint least squares of the rays through the marked pixels; (point, figures)."""
    centres, directions = [], []
    for image, pixel in observations:
        camera = image.camera
        if not (0 <= pixel[0] <= camera.width and 0 <= pixel[1] <= camera.height):
            raise UserError(f"{key}.{frame_key(image.name)}: pixel ({pixel[0]:g}, {pixel[1]:g}) is outside the "
                            f"{camera.width}x{camera.height} image")
        ray = np.append(np.asarray(camera.cam_from_img(pixel[None]))[0], 1.0)
        rotation = np.asarray(image.cam_from_world().matrix())[:3, :3]
        centres.append(image.projection_center())
        directions.append(rotation.T @ ray / np.linalg.norm(ray))
    centres, directions = np.array(centres), np.array(directions)
    projectors = np.eye(3)[None] - directions[:, :, None] * directions[:, None, :]
    # the angle first: rays from one photo marked twice are parallel, and their system singular
    angle = max(np.degrees(np.arccos(np.clip(d1 @ d2, -1, 1))) for i, d1 in enumerate(directions)
                for d2 in directions[i + 1:])
    if angle < MIN_RAY_ANGLE_DEG:
        raise UserError(f"{key}: the photos see it from nearly the same direction (rays {angle:.2f} deg apart, "
                        f"need {MIN_RAY_ANGLE_DEG:g}): mark it in photos taken farther apart")
    point = np.linalg.solve(projectors.sum(axis=0), np.einsum("nij,nj->i", projectors, centres))
    errors, depths = [], []
    for image, pixel in observations:
        cam_from_world = np.asarray(image.cam_from_world().matrix())
        in_camera = cam_from_world[:, :3] @ point + cam_from_world[:, 3]
        if in_camera[2] <= 0:
            raise UserError(f"{key}: the rays meet behind {frame_key(image.name)}: check that the pixels mark the same point")
        depths.append(in_camera[2])
        errors.append(np.linalg.norm(np.asarray(image.camera.img_from_cam(in_camera[None]))[0] - pixel))
    rms = float(np.sqrt(np.mean(np.square(errors))))
    if rms > MAX_DISAGREEMENT_PX:
        raise UserError(f"{key}: the pixels do not mark one point (they miss the triangulated point by {rms:.1f} px "
                        f"rms, allowed {MAX_DISAGREEMENT_PX:g}): check each photo's pixel")
    focal = np.median([image.camera.mean_focal_length() for image, _ in observations])
    sigma = max(rms, CLICK_ACCURACY_PX) * float(np.median(depths)) / focal / np.sin(np.radians(angle))
    return point, {"photos": len(observations), "residual_px": rms, "ray_angle_deg": float(angle), "sigma": float(sigma)}


def image_points(reconstruction: pycolmap.Reconstruction, section: dict) -> dict:
    images = registered_images(reconstruction)
    points, figures = [], []
    for end in ("point_a", "point_b"):
        key = f"{KEY}.{end}"
        observations = [(find_image(images, name, key), _pixel(pixel, f"{key}.{name}"))
                        for name, pixel in section[end].items()]
        point, detail = triangulate(observations, key)
        points.append(point)
        figures.append(detail)
    return {"model_distance": _distance(points), "model_sigma": float(np.hypot(*(f["sigma"] for f in figures))),
            "points": figures,
            "uncertainty_from": f"each end's triangulation: max(residual, {CLICK_ACCURACY_PX:g} px) times its depth "
                                "over the focal length, over the sine of the widest ray angle"}


def model_points(section: dict, model_from_sfm: Sim3) -> dict:
    points = [model_from_sfm.apply(_model_point(section[end], f"{KEY}.{end}")) for end in ("point_a", "point_b")]
    return {"model_distance": _distance(points), "model_sigma": 0.0,
            "uncertainty_from": "distance_m's accuracy_m only (the points are taken as given)"}


def _distance(points) -> float:
    distance = float(np.linalg.norm(points[0] - points[1]))
    if distance <= 1e-12:
        raise UserError(f"{KEY}: point_a and point_b are the same point")
    return distance


def measure(reconstruction: pycolmap.Reconstruction, section: dict, model_from_sfm: Sim3) -> dict | None:
    """The scale reference in the current model frame: {kind, distance_m, model_distance, factor,
    relative_uncertainty, ...}; None for kind none. `model_from_sfm`: what was applied to sfm/model."""
    check_form(section)
    kind = section["kind"]
    if kind == "none":
        return None
    if kind == "baseline":
        found = baseline(reconstruction, section)
    elif kind == "image_points":
        found = image_points(reconstruction, section)
    else:
        found = model_points(section, model_from_sfm)
    true = section["distance_m"]
    relative = float(np.hypot(found["model_sigma"] / found["model_distance"], section["accuracy_m"] / true))
    return {"kind": kind, "distance_m": true, "accuracy_m": section["accuracy_m"], **found,
            "factor": true / found["model_distance"], "relative_uncertainty": relative}


def scale_about_centroid(reconstruction: pycolmap.Reconstruction, factor: float) -> Sim3:
    """The similarity scaling the model by `factor` about its registered camera centres' centroid."""
    centres = np.array([reconstruction.image(i).projection_center() for i in reconstruction.reg_image_ids()])
    centroid = centres.mean(axis=0)
    return Sim3(float(factor), np.eye(3), centroid - factor * centroid)
