"""export: the dataset, per video and per photo group, under the config's `output` folder.

`<output>/<sequence>/`: poses.txt (KITTI odometry layout: 12 numbers per line, the pose of each frame
in the first frame's camera, in dataset.yaml's units; NaN rows for frames without a pose), intrinsics.txt (3x3 K),
camera.yaml (COLMAP model and params), `<frame>.jpg` and `<frame>.npy` (float32 depth, inf invalid),
optional `<frame>.png` (KITTI: uint16 depth * 256, 0 invalid), metadata.csv, interpolated.txt,
not_registered.txt, visualization.mp4 (2x2: image, ground truth, blend, occlusion depth; an orange
border on interpolated frames). Dense ground truth (render_depth.density: dense) adds
`measured/<frame>.png` (255: the pixel holds a scan point's own depth; 0: the occlusion surface's).
With `output_width`, images are resized (area), depth min-pooled
(the nearest point of each output pixel) and the intrinsics scaled to match. `<output>/dataset.yaml`
(also in the workspace's export/) says the unit of every length, where the scale comes from, and the
registration's verdict overall and per sequence (rdc.io.dataset_yaml).
"""

from __future__ import annotations

import errno
import json
import logging
import shutil
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap

from rdc.errors import UserError, os_error_line
from rdc.formats import write_formats
from rdc.formats.common import exported_sequence
from rdc.formats.flow_files import export_flow, flow_bytes
from rdc.geometry.camera import CameraModel
from rdc.geometry.sim3 import Sim3
from rdc.io.cameras import read_camera_yaml, write_camera_yaml
from rdc.io.dataset_yaml import FILE as DATASET_YAML, describe, write_dataset_yaml
from rdc.io.metadata import read_table
from rdc.io.poses import write_poses_txt
from rdc.io.scan_poses import ScanPoses
from rdc.io.video import VideoWriter
from rdc.io.undistort import undistort_sequence
from rdc.io.visualize import depth_range, grid_frame, min_pool_depth, read_rgb, resized_camera
from rdc.progress import progress
from rdc.step import Context, Step
from rdc.units import read_metric_reference
from rdc.workspace import StagedFolder

log = logging.getLogger("rdc.export")


PHOTO_VIDEO_FPS = 2.0


def video_fps(table: pd.DataFrame) -> float:
    fps = table["fps"].to_numpy(float) if "fps" in table else np.array([])
    fps = fps[np.isfinite(fps) & (fps > 0)]
    return float(np.clip(fps[0], 1, 60)) if len(fps) else 10.0


def relative_to_first(poses: list[np.ndarray | None]) -> np.ndarray:
    """(N, 3, 4) first_from_cam of every frame (KITTI's poses), NaN where a frame has no pose."""
    first = next(p for p in poses if p is not None)
    first_4 = np.vstack([first, [0, 0, 0, 1]])
    out = np.full((len(poses), 3, 4), np.nan)
    for i, pose in enumerate(poses):
        if pose is not None:
            world_from_cam = np.linalg.inv(np.vstack([pose, [0, 0, 0, 1]]))
            out[i] = (first_4 @ world_from_cam)[:3]
    return out


def kitti_png(depth_m: np.ndarray) -> np.ndarray:
    valid = np.isfinite(depth_m) & (depth_m > 0)
    return np.where(valid, np.clip(np.round(depth_m * 256), 1, 65535), 0).astype(np.uint16)


def imwrite(path: Path, image: np.ndarray, params=()) -> None:
    """cv2.imwrite that raises: it returns False on a full disk, which would leave a frame missing."""
    if not cv2.imwrite(str(path), image, list(params)):
        raise OSError(errno.EIO, "the image could not be written (disk full?)", str(path))


def save_npy(path: Path, array: np.ndarray) -> None:
    """np.save, its OSError naming the file (numpy's does not)."""
    try:
        np.save(path, array)
    except OSError as exc:
        reason = exc.strerror or f"written only in part ({exc}): the disk is full or a file-size limit was hit"
        raise OSError(exc.errno, reason, str(path)) from None


def read_measured(path: Path) -> np.ndarray | None:
    """render_depth's dense mask (scan points' pixels), None for sparse ground truth."""
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE) > 0 if path.is_file() else None


def pooled_measured(depth_m: np.ndarray, measured: np.ndarray, out_camera: CameraModel) -> np.ndarray:
    """The mask at the output size: a pooled pixel is measured when the depth it keeps (the block's
    nearest) is a measured one."""
    pooled = min_pool_depth(depth_m, out_camera.width, out_camera.height)
    pooled_measured_depth = min_pool_depth(np.where(measured, depth_m, np.inf), out_camera.width, out_camera.height)
    return np.isfinite(pooled) & (pooled_measured_depth == pooled)


def kitti_png_path(target: Path, name: str, image_suffix: str) -> Path:
    """`<frame>.png`, or `kitti_depth/<frame>.png` where the frame's own image is a PNG already."""
    return target / ("kitti_depth" if image_suffix == ".png" else "") / f"{name}.png"


def export_sequence(target: Path, names: list[str], images: list[Path], poses: list, camera: CameraModel,
                    depth_dir: Path, table: pd.DataFrame | None, status: np.ndarray | None, section: dict,
                    fps: float) -> int:
    target.mkdir(parents=True)
    status = np.asarray(status if status is not None else ["registered"] * len(names))
    width = section["output_width"]
    out_camera = resized_camera(camera, width) if width and width != camera.width else camera
    write_poses_txt(target / "poses.txt", relative_to_first(poses))
    np.savetxt(target / "intrinsics.txt", out_camera.calibration_matrix(), fmt="%.9g")
    write_camera_yaml(target / "camera.yaml", out_camera)
    rendered = [(n, i, s) for n, i, s in zip(names, images, status) if (depth_dir / f"{n}.npy").is_file()]
    video = None
    if section["video"] and rendered:
        near, far = depth_range([np.load(depth_dir / "occlusion" / f"{n}.npy") for n, _, _ in rendered[::10]])
        video = VideoWriter(target / "visualization.mp4", fps, out_camera.width // 2 * 2, out_camera.height // 2 * 2)
    try:
        for name, image, frame_status in progress(rendered, f"export: {target.name}", unit="frame", logger="rdc.export"):
            depth = np.load(depth_dir / f"{name}.npy")
            occlusion = np.load(depth_dir / "occlusion" / f"{name}.npy") if video else None
            measured = read_measured(depth_dir / "measured" / f"{name}.png")
            if out_camera is camera:
                shutil.copy(image, target / f"{name}{image.suffix.lower()}")
                rgb = read_rgb(image) if video else None
            else:
                rgb = cv2.resize(read_rgb(image), (out_camera.width, out_camera.height), interpolation=cv2.INTER_AREA)
                imwrite(target / f"{name}.jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 95])
                measured = None if measured is None else pooled_measured(depth, measured, out_camera)
                depth = min_pool_depth(depth, out_camera.width, out_camera.height)
                if video:
                    occlusion = min_pool_depth(occlusion, out_camera.width, out_camera.height, invalid=0.0)
            save_npy(target / f"{name}.npy", depth)
            if measured is not None:  # dense ground truth: which pixels are the scan points' own
                (target / "measured").mkdir(exist_ok=True)
                imwrite(target / "measured" / f"{name}.png", measured.astype(np.uint8) * 255)
            if section["kitti_png"]:
                png = kitti_png_path(target, name, image.suffix.lower() if out_camera is camera else ".jpg")
                png.parent.mkdir(exist_ok=True)
                imwrite(png, kitti_png(depth))
            if video:
                frame = grid_frame(rgb, depth, occlusion, near, far, frame_status == "interpolated", f"{target.name}/{name}")
                video.write_rgb(frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2])
    finally:
        if video:
            video.close()
    if table is not None:
        table.to_csv(target / "metadata.csv", index=False)
    names_array = np.asarray(names)
    (target / "interpolated.txt").write_text("".join(f"{n}\n" for n in names_array[status == "interpolated"]))
    (target / "not_registered.txt").write_text("".join(f"{n}\n" for n in names_array[status == "not_registered"]))
    return len(rendered)


def video_sequences(ctx: Context, scan_poses: ScanPoses) -> list[dict]:
    """export_sequence's arguments for every localized video."""
    ws, sequences = ctx.workspace.root, []
    for video_dir in sorted(p for p in ctx.read("trajectories").iterdir() if (p / "model").is_dir()):
        video = video_dir.name
        table = read_table(ctx.read("videos") / video / "metadata.csv").sort_values("frame")
        frames = pd.read_csv(video_dir / "poses.csv", dtype={"name": str})
        reconstruction = pycolmap.Reconstruction(str(video_dir / "model"))
        camera = CameraModel.from_pycolmap(next(iter(reconstruction.cameras.values())))
        if reconstruction.reg_image_ids():
            camera = scan_poses.camera(reconstruction.image(min(reconstruction.reg_image_ids())).name, camera)
        in_scan = scan_poses.of_model(reconstruction, video=True)
        poses = [in_scan.get(image) for image in table.image]
        sequences.append(dict(name=video, names=table.name.tolist(), images=[ws / i for i in table.image],
                              poses=poses, camera=camera, depth_dir=ctx.read("depth") / video, table=table,
                              status=frames.status.to_numpy(), fps=video_fps(table)))
    return sequences


def photo_sequences(ctx: Context, model: pycolmap.Reconstruction, scan_poses: ScanPoses) -> list[dict]:
    """export_sequence's arguments for every photo group of the model, without the photos that
    register_lidar could not confirm against the scan (dataset.yaml names them)."""
    ws = ctx.workspace.root
    return [dict(name=group, names=[Path(n).stem for n, _, _ in frames], images=[ws / n for n, _, _ in frames],
                 poses=[pose for _, _, pose in frames], camera=frames[0][1],
                 depth_dir=ctx.read("depth") / group, table=None, status=None, fps=PHOTO_VIDEO_FPS)
            for group, frames in scan_poses.photo_groups(model).items()]


def estimated_bytes(sequence: dict, section: dict) -> int:
    """About what export_sequence writes for a sequence: images, depth maps, KITTI PNGs, the video."""
    camera = sequence["camera"]
    width = section["output_width"] or camera.width
    pixels = width * round(camera.height * width / camera.width)
    rendered = [i for n, i in zip(sequence["names"], sequence["images"]) if (sequence["depth_dir"] / f"{n}.npy").is_file()]
    images = sum(i.stat().st_size for i in rendered if i.exists())
    per_frame = pixels * (4 + (2 if section["kitti_png"] else 0) + (0.2 if section["video"] else 0))
    return int(images + len(rendered) * per_frame) + 1_000_000


def check_free_space(output: Path, needed: int) -> None:
    free = shutil.disk_usage(output).free
    if needed > free:
        raise UserError(f"export: the dataset needs about {_mb(needed)} in {output} and {_mb(free)} are free; "
                        "nothing was written (the previous dataset is intact): free some space or set output "
                        "to another disk")


def _mb(size: float) -> str:
    return f"{size / 1e6:.0f} MB" if size < 1e10 else f"{size / 1e9:.1f} GB"


def _export_unit(_, unit) -> tuple[str, int]:
    """One sequence into the staging folder (an executor's unit): its name and frames exported."""
    stage, sequence, section = unit
    count = export_sequence(stage / sequence["name"], sequence["names"], sequence["images"], sequence["poses"],
                            sequence["camera"], sequence["depth_dir"], sequence["table"], sequence["status"],
                            section, sequence["fps"])
    if section.get("undistort"):  # <sequence>_pinhole/ beside it (rdc.io.undistort)
        undistort_sequence(stage / sequence["name"])
    return sequence["name"], count


def run(ctx: Context) -> None:
    scan_poses = ScanPoses(ctx.read("registration"))
    lidar_from_model = scan_poses.lidar_from_model
    out = ctx.output("export", directory=True)
    output = Path(ctx.config["output"])
    output.mkdir(parents=True, exist_ok=True)
    model = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    sequences = video_sequences(ctx, scan_poses) + photo_sequences(ctx, model, scan_poses)
    names = [s["name"] for s in sequences]
    clash = next((n for n in names if names.count(n) > 1), None)
    if clash:
        raise UserError(f"export: a video and a photo group are both named {clash!r}: rename one (Videos/ or "
                        "Pictures/) so that neither replaces the other")
    needed = sum(estimated_bytes(s, ctx.section) for s in sequences)
    needed += sum(flow_bytes(ctx.read("flow") / s["name"], s["camera"].width * s["camera"].height,
                             ctx.section["flow_files"]) for s in sequences)
    check_free_space(output, needed)
    exported = {}
    try:
        with StagedFolder(output) as stage:
            units = [(stage, sequence, ctx.section) for sequence in sequences]
            exported.update(ctx.executor.map(_export_unit, units, workers=1, ordered=True))
            groups = {s["name"]: s["names"] for s in sequences if s["table"] is None}
            flow_and_formats(ctx, stage, sequences, groups)
            kinds = {name: ("photos" if name in groups else "video", count) for name, count in exported.items()}
            description = describe_dataset(ctx, kinds, lidar_from_model)
            for folder in (stage, out):
                write_dataset_yaml(folder / DATASET_YAML, description)
    except OSError as exc:
        raise UserError(f"export: {os_error_line(exc)}; the dataset needs about {_mb(needed)}, "
                        f"{_mb(shutil.disk_usage(output).free)} free now; nothing was replaced: the previous "
                        f"dataset in {output} is intact") from None
    (out / "exported.txt").write_text("".join(f"{name} {count}\n" for name, count in exported.items()))
    ctx.report.update(sequences=exported, units=description["units"], verdict=description["registration"]["verdict"])
    log.info(f"exported to {output} (units: {description['units']}): "
             + ", ".join(f"{k} ({v} frames)" for k, v in exported.items()))


def flow_and_formats(ctx: Context, stage: Path, sequences: list[dict], groups: dict) -> None:
    """Into the staged dataset: each video's flow (render_flow's, at the exported size) in
    <sequence>/flow[_<k>]/, and the formats of export.formats beside kitti (rdc.formats)."""
    records = []
    for sequence in sequences:
        folder = stage / sequence["name"]
        camera = read_camera_yaml(folder / "camera.yaml")
        pairs = export_flow(folder, ctx.read("flow") / sequence["name"], sequence["depth_dir"], camera.width,
                            camera.height, tuple(ctx.section["flow_files"]))
        if pairs:
            log.info(f"{sequence['name']}: flow of {pairs} frame pairs")
        table = sequence["table"]
        times_us = table["time_us"].tolist() if table is not None and "time_us" in table else None
        kind = "photos" if sequence["name"] in groups else "video"
        records.append(exported_sequence(folder, kind, sequence["names"], sequence["poses"], times_us))
    for folder in write_formats(stage, records, ctx.section["formats"]):
        log.info(f"{folder.name}: written ({folder})")


def describe_dataset(ctx: Context, sequences: dict, lidar_from_model: Sim3) -> dict:
    """dataset.yaml: georegister's metric reference, the registration's verdict, per sequence."""
    reference = read_metric_reference(ctx.read("georegistered"))
    report_path = ctx.read("registration") / "report.json"
    registration = json.loads(report_path.read_text()) if report_path.is_file() else {}
    description = describe(reference, registration, sequences, lidar_from_model.scale)
    description["ground_truth"] = ground_truth_block(ctx.read("depth") / "report.json")
    description["optical_flow"] = flow_block(ctx.read("flow") / "report.json", list(sequences),
                                             ctx.section["flow_files"])
    return description


def flow_block(flow_report_path: Path, exported: list[str], files: list[str]) -> dict | str:
    """dataset.yaml's word on the optical flow: what it is, where, and per video and stride its pairs
    and the share of pixels that have flow; `none` when render_flow wrote none (or export.flow_files
    is empty)."""
    report = json.loads(flow_report_path.read_text()) if flow_report_path.is_file() else {}
    per_sequence = {name: {int(k): {"pairs": v["pairs"], "pixel_share": round(v["mean_flow_pixel_share"], 4)}
                           for k, v in strides.items() if isinstance(v, dict) and v.get("pairs")}
                    for name, strides in report.items() if name in exported and isinstance(strides, dict)}
    per_sequence = {name: strides for name, strides in per_sequence.items() if strides}
    if not per_sequence or not files:
        return "none"
    suffixes = " and ".join(f".{f}" for f in ("png", "npy") if f in files)
    return {"kind": "non-occluded (KITTI flow_noc): ground-truth pixels of frame t seen in frame t + k",
            "files": f"<sequence>/flow/<t>{suffixes} (k = 1), <sequence>/flow_<k>/ (k > 1)",
            "sequences": per_sequence}


def ground_truth_block(depth_report_path: Path) -> dict:
    """dataset.yaml's word on the depth maps: sparse (every GT pixel a scan point's own depth) or
    dense (measured/<frame>.png marks those; the other GT pixels are the occlusion surface's)."""
    report = json.loads(depth_report_path.read_text()) if depth_report_path.is_file() else {}
    dense = any(isinstance(v, dict) and v.get("density") == "dense" for v in report.values())
    block = {"density": "dense" if dense else "sparse"}
    if dense:
        block["measured_pixels"] = "<sequence>/measured/<frame>.png (255: a scan point's own depth)"
        block["measured_share"] = {name: round(v["mean_measured_pixel_share"], 4) for name, v in report.items()
                                   if isinstance(v, dict) and "mean_measured_pixel_share" in v}
    return block


STEP = Step(
    name="export",
    doc="write the dataset: KITTI-style poses, intrinsics, images, depth maps, per sequence",
    run=run,
    config_keys=("export", "output"),
    reads=("trajectories", "videos", "georegistered", "registration", "depth", "flow"),
    writes=("export",),
)
