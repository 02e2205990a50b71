"""render_flow: optical-flow ground truth between the frames of each video, from render_depth's maps.

For each stride k of `strides` and each frame t of a video whose frame t + k has a depth map too:
every ground-truth pixel of t is back-projected with its depth, moved by the relative pose (the
trajectories' poses in the cloud's metric frame, as render_depth used them), projected into t + k
through its camera model (distortion included) and kept where it lands inside the image and t + k's
occlusion depth agrees with its depth within `occlusion_relative_tolerance` (it is not hidden
there). Photo groups have no frame order, hence no flow.

Writes `flow/<sequence>/stride_<k>/<frame>.npz` (rdc.formats.flow_files' sparse layout: the pixels
of frame t with flow) and flow/report.json (per sequence and stride: pairs, mean share of pixels with
flow). A sequence whose depth maps and this step's config did not change is kept.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pycolmap

from rdc.config import section_hash
from rdc.errors import ConfigError
from rdc.formats.flow_files import write_sparse
from rdc.geometry.camera import CameraModel
from rdc.geometry.flow import b_from_a, rigid_flow
from rdc.io.scan_poses import ScanPoses
from rdc.step import UNIT_KEY, Context, Step, unit_key
from rdc.workspace import content_digest

log = logging.getLogger("rdc.render_flow")


def stride_folder(stride: int) -> str:
    return f"stride_{stride}"


def checked_strides(section: dict) -> list[int]:
    strides = section["strides"]
    if not all(isinstance(k, int) and not isinstance(k, bool) and k >= 1 for k in strides):
        raise ConfigError(f"render_flow.strides: expected whole numbers >= 1 (frames apart), got {strides!r}")
    return sorted(set(strides))


def video_frames(ctx: Context, scan_poses: ScanPoses) -> list[tuple[str, dict]]:
    """(video, {frame index: (frame name, camera, cam_from_world in the cloud frame)}) of every
    trajectory whose frames have a depth map."""
    out = []
    for model_dir in sorted(p / "model" for p in ctx.read("trajectories").iterdir() if (p / "model").is_dir()):
        video = model_dir.parent.name
        depth_dir = ctx.read("depth") / video
        reconstruction = pycolmap.Reconstruction(str(model_dir))
        poses = scan_poses.of_model(reconstruction, video=True)
        frames = {}
        for image_id in reconstruction.reg_image_ids():
            image = reconstruction.image(image_id)
            name = Path(image.name).stem
            if name.isdigit() and image.name in poses and (depth_dir / f"{name}.npy").is_file():
                frames[int(name)] = (name, scan_poses.camera(image.name, CameraModel.from_pycolmap(image.camera)),
                                     poses[image.name])
        out.append((video, frames))
    return out


def sequence_key(ctx: Context, video: str) -> str:
    """What a video's flow is made from: its depth maps (render_depth's own key digests their poses,
    cloud, mesh and registration) and this step's config."""
    depth_dir = ctx.read("depth") / video
    depth_key = (depth_dir / UNIT_KEY).read_text() if (depth_dir / UNIT_KEY).is_file() else content_digest(depth_dir)
    return unit_key(depth_key, section_hash(ctx.config, ctx.step.config_keys))


def flow_of_pair(depth_dir: Path, frame_a: tuple, frame_b: tuple, tolerance: float) -> np.ndarray:
    name_a, camera_a, pose_a = frame_a
    name_b, camera_b, pose_b = frame_b
    depth_m = np.load(depth_dir / f"{name_a}.npy")
    occlusion_b = np.load(depth_dir / "occlusion" / f"{name_b}.npy")
    return rigid_flow(depth_m, camera_a, camera_b, b_from_a(pose_a, pose_b), occlusion_b, tolerance)


def _flow_unit(_, unit) -> float:
    """One pair's flow written (an executor's unit); the share of pixels with flow."""
    depth_dir, frame_a, frame_b, tolerance, folder = unit
    flow_px = flow_of_pair(depth_dir, frame_a, frame_b, tolerance)
    write_sparse(folder / f"{frame_a[0]}.npz", flow_px)
    return float(np.isfinite(flow_px[..., 0]).mean())


def render_sequence(ctx: Context, video: str, frames: dict, strides: list[int], target: Path) -> dict:
    """Write one video's flow for every stride; {stride: (pairs, mean share of pixels with flow)}."""
    depth_dir = ctx.read("depth") / video
    tolerance = ctx.section["occlusion_relative_tolerance"]
    pairs = [(k, t) for k in strides for t in sorted(frames) if t + k in frames]
    for stride in sorted({k for k, _ in pairs}):
        (target / stride_folder(stride)).mkdir(parents=True, exist_ok=True)
    units = [(depth_dir, frames[index], frames[index + stride], tolerance, target / stride_folder(stride))
             for stride, index in pairs]
    shares_in_order = ctx.executor.map(_flow_unit, units, workers=1, ordered=True)
    shares: dict[int, list[float]] = {k: [] for k in strides}
    for (stride, _), share in zip(pairs, ctx.progress(shares_in_order, f"{video}", total=len(pairs), unit="pair")):
        shares[stride].append(share)
    return {str(k): {"pairs": len(v), "mean_flow_pixel_share": float(np.mean(v)) if v else 0.0}
            for k, v in shares.items()}


def run(ctx: Context) -> None:
    strides = checked_strides(ctx.section)
    out = ctx.output("flow", directory=True)
    report = {}
    for video, frames in video_frames(ctx, ScanPoses(ctx.read("registration"))):
        key = sequence_key(ctx, video)
        if ctx.reuse("flow", video, key):
            log.info(f"{video}: flow rendered before from the same depth maps, kept")
            report[video] = json.loads((out / video / "report.json").read_text())
            continue
        report[video] = render_sequence(ctx, video, frames, strides, out / video)
        (out / video).mkdir(parents=True, exist_ok=True)
        (out / video / "report.json").write_text(json.dumps(report[video], indent=2))
        ctx.mark("flow", video, key)
        for stride, entry in report[video].items():
            log.info(f"{video}: stride {stride}, {entry['pairs']} pairs, {entry['mean_flow_pixel_share']:.1%} of "
                     "pixels with flow")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    ctx.report.update(report)


STEP = Step(
    name="render_flow",
    doc="optical-flow ground truth from frame t to t+k of each video (depth maps moved by the poses)",
    run=run,
    config_keys=("render_flow",),
    reads=("depth", "trajectories", "georegistered", "registration"),
    writes=("flow",),
)
