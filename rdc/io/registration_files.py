"""register_lidar's inputs and outputs: the reconstruction's reliable points, a manual matrix
(CloudCompare text or MeshLab .mlp), the scan's appearance, the photos with their features, and the
report figure and the photo | render | blend overlays."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from rdc.errors import UserError
from rdc.geometry import image_to_scan as its
from rdc.geometry.camera import CameraModel
from rdc.geometry.scan_registration import check_similarity
from rdc.geometry.scan_view import render_scan
from rdc.geometry.sim3 import Sim3
from rdc.io.meshlab import read_mlp
from rdc.io.scan_poses import IMAGE_POSES
from rdc.plotting import pyplot
from rdc.workspace import remove_path

log = logging.getLogger("rdc.register_lidar")


def model_points(reconstruction: pycolmap.Reconstruction, min_track: int = 3, max_error_px: float = 2.0):
    xyz, rgb = [], []
    for point in reconstruction.points3D.values():
        if point.track.length() >= min_track and point.error <= max_error_px:
            xyz.append(point.xyz)
            rgb.append(point.color)
    return np.array(xyz).reshape(-1, 3), np.array(rgb, np.float32).reshape(-1, 3) / 255.0


def read_manual_matrix(path: Path) -> np.ndarray:
    """4x4 from a text file (16 numbers, CloudCompare's layout) or the first layer of a MeshLab .mlp."""
    if not path.is_file():
        raise UserError(f"register_lidar.manual_matrix: {path} not found")
    if path.suffix.lower() == ".mlp":
        layers = read_mlp(path)
        if not layers:
            raise UserError(f"{path}: no layer in this MeshLab project")
        matrix = layers[-1][2]
    else:
        try:
            values = np.array(path.read_text().split(), float)
        except ValueError:
            raise UserError(f"{path}: expected 16 numbers (a 4x4 matrix)") from None
        if values.size != 16:
            raise UserError(f"{path}: expected 16 numbers (a 4x4 matrix), got {values.size}")
        matrix = values.reshape(4, 4)
    check_similarity(matrix, str(path))
    return matrix


def scan_appearance(cloud) -> np.ndarray | None:
    """(N, 3) colours in [0, 1] to render the scan with: its RGB, else its intensity as grey."""
    if cloud.rgb is not None and np.ptp(cloud.rgb) > 0:
        return cloud.rgb
    if cloud.intensity is not None and np.ptp(cloud.intensity) > 0:
        low, high = np.quantile(cloud.intensity, [0.01, 0.99])
        grey = np.clip((cloud.intensity - low) / max(high - low, 1e-9), 0, 1).astype(np.float32)
        return np.repeat(grey[:, None], 3, axis=1)
    return None


def load_photos(root: Path, reconstruction: pycolmap.Reconstruction, count: int,
                progress=lambda items, *args, **kwargs: items) -> dict[str, its.Photo]:
    """Up to `count` registered images (paths relative to the workspace `root`), evenly spread over
    their sorted names (photo groups and video frames alike), with their SIFT features."""
    ids = sorted(reconstruction.reg_image_ids(), key=lambda i: reconstruction.image(i).name)
    picks = [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, min(count, len(ids))).astype(int))]
    photos = {}
    for image_id in progress(picks, "photo features", unit="photo"):
        image = reconstruction.image(image_id)
        path = Path(root) / image.name
        try:
            photos[image.name] = its.load_photo(path, image.name, CameraModel.from_pycolmap(image.camera),
                                                np.asarray(image.cam_from_world().matrix()))
        except OSError as exc:
            log.warning(f"{exc}: left out of the registration check")
    return photos


def _view_basis(aligned: np.ndarray) -> tuple[np.ndarray, str]:
    """Two axes to look at the aligned points along: the cloud's own x, y when its z spreads least
    (a site seen from above), else the two largest principal axes (a room or facade, seen from the front)."""
    centred = aligned - aligned.mean(axis=0)
    spread = centred.std(axis=0)
    if spread[2] <= spread.min() + 1e-12:
        return np.eye(3)[:2], "top view (x, y)"
    axes = np.linalg.svd(centred, full_matrices=False)[2][:2]
    return axes, "view along the points' thinnest principal axis"


def plot_report(path: Path, quality: dict, report: dict, section: dict) -> None:
    plt = pyplot()
    threshold = section["coverage_distance_m"]
    distances, aligned = quality["distances"], quality["aligned"]
    verdict = report["verdict"]
    fig, (hist, top, photos) = plt.subplots(1, 3, figsize=(19, 6))
    clipped = np.clip(distances, 0, 5 * threshold)
    hist.hist(clipped, bins=60, color="tab:blue")
    hist.axvline(threshold, color="tab:red", ls="--", label=f"coverage threshold {threshold:g} m")
    hist.set(xlabel="distance to the nearest cloud point (m, clipped)", ylabel="reconstruction points",
             title=f"scale {quality['scale']:.5f}, median {quality['residual_median_m'] * 1000:.1f} mm")
    hist.legend()
    axes, view_name = _view_basis(aligned)
    shown = (aligned - aligned.mean(axis=0)) @ axes.T
    sc = top.scatter(shown[:, 0], shown[:, 1], c=clipped, s=2, cmap="viridis", vmin=0, vmax=2 * threshold)
    top.set_aspect("equal", adjustable="datalim")
    top.set(xlabel="m", ylabel="m", title=f"reconstruction by distance to the cloud, {view_name}")
    fig.colorbar(sc, ax=top, label="distance to the cloud (m; yellow: unscanned)")
    rows = [r for r in report.get("photos", []) if r.get("error_px") is not None]
    if rows:
        errors = np.array([r["error_px"] for r in rows])
        order = np.argsort(errors)
        colours = np.where(errors[order] <= section["verify_max_error_px"], "tab:green", "tab:red")
        photos.bar(np.arange(len(rows)), errors[order], color=colours)
        photos.axhline(section["verify_max_error_px"], color="k", ls="--",
                       label=f"threshold {section['verify_max_error_px']:g} px")
        photos.set_ylim(0, 1.1 * max(errors.max(), 2 * section["verify_max_error_px"]))
        photos.xaxis.get_major_locator().set_params(integer=True)
        photos.legend()
    else:
        photos.text(0.5, 0.5, "no photo could be matched\nwith the rendered scan", ha="center", va="center",
                    transform=photos.transAxes)
    photos.set(xlabel="photos that matched the scan, sorted (green: confirm)",
               ylabel="median error against the scan (px)",
               title=f"verdict: {verdict['status'].upper()}"
               + (f" ({verdict.get('photos_confirmed')} of {verdict.get('photos_checked')} photos confirm)"
                  if verdict.get("photos_checked") is not None else ""))
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def write_overlays(folder: Path, photos: dict, scan: tuple, sim: Sim3, rows: list[dict], count: int = 3) -> None:
    """Photo | scan rendered at the registered pose | their blend, for the worst, median and best photo."""
    scored = sorted((r for r in rows if r.get("error_px") is not None), key=lambda r: r["error_px"])
    picks = [scored[-1], scored[len(scored) // 2], scored[0]] if scored else [{"photo": n} for n in list(photos)[:count]]
    folder.mkdir(parents=True, exist_ok=True)
    xyz, rgb, spacing = scan
    for rank, row in enumerate(dict.fromkeys(r["photo"] for r in picks)):
        photo = photos[row]
        view = render_scan(xyz, rgb, photo.camera, its.cam_from_lidar(photo.cam_from_model, sim), spacing)
        gray = cv2.cvtColor(photo.gray, cv2.COLOR_GRAY2RGB)
        blend = (0.5 * gray + 0.5 * view.image).astype(np.uint8)
        name = Path(row).stem
        cv2.imwrite(str(folder / f"{rank}_{name}.jpg"), np.hstack([gray, view.image, blend])[:, :, ::-1])


def json_default(value):
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"not JSON serializable: {type(value)}")


def model_cameras_and_poses(reconstruction: pycolmap.Reconstruction, sim: Sim3) -> tuple[dict, dict]:
    """({name: CameraModel}, {name: cam_from_lidar through `sim`}) of a model's registered images."""
    images = [reconstruction.image(i) for i in reconstruction.reg_image_ids()]
    return (full_size_cameras(reconstruction),
            {image.name: sim.transform_cam_from_world(np.asarray(image.cam_from_world().matrix())) for image in images})


def write_image_overlays(folder: Path, root: Path, images: list, scan: tuple, cameras: dict, starts: dict) -> None:
    """Photo | scan rendered at its pose | blend for the images posed against the scan: the worst,
    median and best confirmed (by the held-out correspondences' agreement) and up to three that
    were not confirmed, at the pose they were judged at (their own, else `starts`'; none: skipped)."""
    confirmed = sorted((p for p in images if p.status == "confirmed"), key=lambda p: p.held_out_agree)
    picks = [confirmed[0], confirmed[len(confirmed) // 2], confirmed[-1]] if confirmed else []
    picks += [p for p in images if p.status != "confirmed"][:3]
    folder.mkdir(parents=True, exist_ok=True)
    xyz, rgb, spacing = scan
    for rank, posed in enumerate({p.name: p for p in picks}.values()):
        pose = np.asarray(posed.cam_from_lidar) if posed.cam_from_lidar is not None else starts.get(posed.name)
        if pose is None or posed.name not in cameras:
            continue
        camera, _ = its.scaled_camera(cameras[posed.name])
        gray = cv2.imread(str(Path(root) / posed.name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            continue
        gray = cv2.cvtColor(cv2.resize(gray, (camera.width, camera.height), interpolation=cv2.INTER_AREA),
                            cv2.COLOR_GRAY2RGB)
        view = render_scan(xyz, rgb, camera, pose, spacing)
        blend = (0.5 * gray + 0.5 * view.image).astype(np.uint8)
        label = "confirmed" if posed.status == "confirmed" else "not_confirmed"
        cv2.imwrite(str(folder / f"image_{rank}_{label}_{Path(posed.name).stem}.jpg"),
                    np.hstack([gray, view.image, blend])[:, :, ::-1])


def left_out_cameras(reconstruction: pycolmap.Reconstruction, models: dict) -> dict[str, CameraModel]:
    """{name: camera} of the photos the SfM left out of its model (sfm/models.json) that can be
    posed on their own: their group's camera as the model refined it where another of its photos is
    registered, else their known intrinsics (a camera known only from EXIF is left out)."""
    refined = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        refined.setdefault(str(Path(image.name).parent), CameraModel.from_pycolmap(image.camera))
    out = {}
    for name, camera in models.get("not_registered_cameras", {}).items():
        group = str(Path(name).parent)
        if name.startswith("pictures/") and (group in refined or camera["known"]):
            out[name] = refined.get(group) or CameraModel.from_dict(camera)
    return out


def free_intrinsics(reconstruction: pycolmap.Reconstruction, models: dict) -> frozenset:
    """The images whose intrinsics the user did not fix (no camera.yaml, or its mode: prior)."""
    fixed = set(models.get("fixed_cameras", []))
    return frozenset(reconstruction.image(i).name for i in reconstruction.reg_image_ids()
                     if reconstruction.image(i).camera_id not in fixed)


def full_size_cameras(reconstruction: pycolmap.Reconstruction) -> dict:
    """{image name: its camera (CameraModel) at its image's size}."""
    return {reconstruction.image(i).name: CameraModel.from_pycolmap(reconstruction.image(i).camera)
            for i in reconstruction.reg_image_ids()}


def near(flags: np.ndarray, margin: int) -> np.ndarray:
    """Where `flags` (in frame order) or one of them at most `margin` frames away is set."""
    return np.convolve(flags.astype(float), np.ones(2 * margin + 1))[margin:margin + len(flags)] > 0.5


def weak_video_frames(trajectories: Path, margin: int) -> list[tuple[pycolmap.Reconstruction, list]]:
    """[(a video's trajectory model, its frames (pycolmap images) that filter_trajectories
    interpolated or that lie within `margin` frames of one)], videos with none left out."""
    out = []
    for model_dir in sorted(Path(trajectories).glob("*/model")):
        listed = model_dir.parent / "interpolated.txt"
        interpolated = set(listed.read_text().split()) if listed.is_file() else set()
        if not interpolated:
            continue
        reconstruction = pycolmap.Reconstruction(str(model_dir))
        ordered = sorted((reconstruction.image(i) for i in reconstruction.reg_image_ids()), key=lambda i: i.name)
        weak = near(np.array([Path(i.name).stem in interpolated for i in ordered]), margin)
        out.append((reconstruction, [image for image, is_weak in zip(ordered, weak) if is_weak]))
    return out


def write_image_poses(out: Path, images: list, transform: np.ndarray, cameras: dict | None = None) -> None:
    """image_poses.json; `cameras` ({name: CameraModel dict}) for the images no model holds."""
    entries = {p.name: {**p.as_dict(), **({"camera": cameras[p.name]} if cameras and p.name in cameras else {})}
               for p in images}
    (out / IMAGE_POSES).write_text(json.dumps({"lidar_from_model": np.asarray(transform).tolist(), "images": entries},
                                              indent=1, default=json_default))


def write_failed_search(rejected: Path, tried: dict) -> Path:
    """<rejected>/search.json (made afresh): the photos that judged and every hypothesis with its
    matrix, correlation and the photos' matches (the step's own output is never published)."""
    remove_path(rejected)
    rejected.mkdir(parents=True)
    path = rejected / "search.json"
    path.write_text(json.dumps(tried, indent=1, default=json_default))
    return path
