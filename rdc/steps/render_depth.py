"""render_depth: per frame, the occlusion depth (mesh + splats) and the ground truth (cloud points the
mesh does not hide).

Cameras are taken into the cloud's metric frame by registration/lidar_from_model.txt. Occlusion
depth: one ray per pixel through the occlusion geometry, camera-space z, 0 where no geometry. Ground
truth: cloud points in front of the camera and inside the image's undistortion radius (so lens
fold-over never brings far points in), projected to the pixel they fall in, kept when
z <= occlusion z + `occlusion_depth_threshold_m`, the nearest per pixel; inf where none.

A first pass counts the frames that see each point unoccluded; points fewer than `min_views` frames
see give no ground truth (one frame alone often sees a point through a gap of the occlusion mesh).
The cloud is sorted into blocks: a frame only projects the points of the blocks in its frustum, in
chunks of bounded size, tested in threads (one per core, up to 8). Frames render in `workers`
processes; an interrupted run resumes at the frames it had not written, and a sequence whose inputs
did not change (a video added later) is kept.

With `density: dense`, pixels without a visible point take the occlusion surface's depth where the
points support it (rdc.geometry.dense_depth), and `depth/<sequence>/measured/<frame>.png` (255: a
scan point's own depth) says which are measured.

Writes `depth/<sequence>/<frame>.npy` (ground truth, float32) and
`depth/<sequence>/occlusion/<frame>.npy` (float32), with `confidence` also
`depth/<sequence>/confidence/<frame>.npz` (`points`: visible cloud points per pixel, uint16;
`boundary_distance_px`: distance to the nearest occlusion depth jump, float16), and depth/report.json.
"""

from __future__ import annotations

import errno
import json
import logging
import os
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pycolmap

from rdc.config import section_hash
from rdc.executor import Setup
from rdc.geometry.camera import CameraModel
from rdc.geometry.dense_depth import local_spacing, nearest_point_per_pixel, normals_and_noise, supported_surface
from rdc.geometry.frustum import (PROJECTED_MODELS, PointBlocks, count_into, nearest_into, points_in_view,
                                  unoccluded, visible_in_slices)
from rdc.io.scan_poses import ScanPoses
from rdc.io.pointcloud import ground_truth_cloud_dir, read_point_cloud
from rdc.step import Context, Step, unit_key
from rdc.workspace import content_digest

log = logging.getLogger("rdc.render_depth")
MIN_DEPTH_M = 0.05
DENSE_PLANE_SIGMAS = 3.0  # dense: a surface point on its scan point's tangent plane within 3 noise sigmas


def scan_surface(xyz: np.ndarray, plane_sigmas: float) -> tuple:
    """What dense ground truth checks the occlusion surface against: the points' local spacing,
    their normals and the tolerance off their tangent plane (the scan's noise times `plane_sigmas`)."""
    normals, noise_m = normals_and_noise(xyz)
    log.debug(f"dense ground truth: scan noise {noise_m * 1000:.1f} mm, tangent-plane tolerance "
              f"{plane_sigmas * noise_m * 1000:.1f} mm")
    return local_spacing(xyz), normals, plane_sigmas * noise_m


class FrameRenderer:
    def __init__(self, cloud_xyz: np.ndarray, meshes: list[o3d.geometry.TriangleMesh], threshold_m: float,
                 keep_without_occluder: bool = False, boundary_px: int = 4, boundary_relative: float = 0.02,
                 dense_support: float = 0.0, surface: tuple | None = None):
        self.blocks = cloud_xyz if isinstance(cloud_xyz, PointBlocks) else PointBlocks(cloud_xyz)
        self.threshold = threshold_m
        self.dense_support = dense_support  # > 0: dense ground truth (rdc.geometry.dense_depth)
        if dense_support > 0 and surface is None:
            surface = scan_surface(self.blocks.xyz, DENSE_PLANE_SIGMAS)
        self.spacing_m, self.normals, self.plane_tolerance_m = surface or (None, None, None)
        self.keep_without_occluder = keep_without_occluder
        self.boundary_px, self.boundary_relative = boundary_px, boundary_relative
        self.scene = o3d.t.geometry.RaycastingScene()
        for mesh in meshes:
            if len(mesh.triangles):
                self.scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        self._rays: dict = {}

    def _camera_rays(self, camera: CameraModel):
        if camera not in self._rays:
            rays = camera.pixel_rays().reshape(-1, 3)
            finite = np.isfinite(rays).all(axis=1)
            radius2 = (rays[finite, 0] ** 2 + rays[finite, 1] ** 2).max()
            margin = 1e-3  # normalized units: the frustum test stays conservative at the image's edge
            x_bounds = (rays[finite, 0].min() - margin, rays[finite, 0].max() + margin)
            y_bounds = (rays[finite, 1].min() - margin, rays[finite, 1].max() + margin)
            self._rays[camera] = (np.where(finite[:, None], rays, 0.0), finite, radius2 * 1.0001, x_bounds, y_bounds)
        return self._rays[camera]

    def occlusion(self, camera: CameraModel, cam_from_world: np.ndarray) -> np.ndarray:
        rays, finite = self._camera_rays(camera)[:2]
        rotation, translation = cam_from_world[:, :3], cam_from_world[:, 3]
        center = -rotation.T @ translation
        directions = rays @ rotation  # camera-space z of each direction is 1: t_hit is the depth
        origins = np.broadcast_to(center, directions.shape)
        hits = self.scene.cast_rays(o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32)))
        depth = hits["t_hit"].numpy().astype(np.float32)
        depth[~np.isfinite(depth) | ~finite] = 0.0
        return depth.reshape(camera.height, camera.width)

    def ground_truth(self, camera: CameraModel, cam_from_world: np.ndarray, occlusion: np.ndarray,
                     counts: np.ndarray | None = None) -> np.ndarray:
        """Ground-truth depth; `counts` (H x W, zeros) receives the visible points per pixel."""
        return self._measured_depth(camera, cam_from_world, occlusion, counts, False)[0]

    def dense_ground_truth(self, camera: CameraModel, cam_from_world: np.ndarray, occlusion: np.ndarray,
                           counts: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(depth, measured): the measured ground truth, and the occlusion surface's depth where
        scan points support it (rdc.geometry.dense_depth); `measured` marks the scan points' pixels."""
        depth, owner = self._measured_depth(camera, cam_from_world, occlusion, counts, True)
        measured = np.isfinite(depth)
        rays = self._camera_rays(camera)[0]
        supported = supported_surface(occlusion, measured, owner, self.blocks.xyz, self.spacing_m, self.normals,
                                      self.plane_tolerance_m, rays, cam_from_world, self.dense_support)
        supported &= ~self.boundary_mask(occlusion)
        depth[supported] = occlusion[supported]
        return depth, measured

    def _measured_depth(self, camera, cam_from_world, occlusion, counts, with_owner: bool):
        depth = np.full(camera.width * camera.height, np.inf, np.float32)
        parts = []
        for index, flat, z in self._visible_parts(camera, cam_from_world, occlusion):
            nearest_into(depth, flat, z)
            if counts is not None:
                count_into(counts.reshape(-1), flat)
            if with_owner:
                parts.append((index, flat, z))
        owner = None
        if with_owner:
            index, flat, z = (np.concatenate(a) for a in zip(*parts)) if parts else (np.zeros(0, np.int64),) * 3
            owner = nearest_point_per_pixel(flat, z, index, depth.size)
        depth = depth.reshape(camera.height, camera.width)
        depth[self.boundary_mask(occlusion)] = np.inf
        depth[self.behind_visible_points(depth)] = np.inf
        return depth, owner

    def visible_point_indices(self, camera: CameraModel, cam_from_world: np.ndarray,
                              occlusion: np.ndarray) -> np.ndarray:
        """Indices (into self.blocks.xyz) of the points the occlusion geometry does not hide."""
        parts = [index for index, _, _ in self._visible_parts(camera, cam_from_world, occlusion)]
        return np.concatenate(parts) if parts else np.zeros(0, np.int64)

    def _visible_parts(self, camera, cam_from_world, occlusion):
        """Per piece of the frustum's blocks, in order: index, flat pixel index and depth of the
        points the occlusion geometry does not hide."""
        _, _, radius2, x_bounds, y_bounds = self._camera_rays(camera)
        chunks = self.blocks.chunks(self.blocks.visible(cam_from_world, x_bounds, y_bounds, MIN_DEPTH_M))
        rotation = np.ascontiguousarray(cam_from_world[:, :3], np.float64)
        translation = np.ascontiguousarray(cam_from_world[:, 3], np.float64)
        occlusion = np.ascontiguousarray(occlusion, np.float32)
        if camera.model in PROJECTED_MODELS:  # one pass: the same points, pixels and depths as below
            yield from visible_in_slices(self.blocks.xyz, list(chunks), rotation, translation, MIN_DEPTH_M, radius2,
                                         PROJECTED_MODELS[camera.model], np.asarray(camera.params, np.float64),
                                         occlusion, self.threshold, self.keep_without_occluder)
            return
        for part in chunks:
            index, points = points_in_view(self.blocks.xyz[part], rotation, translation, MIN_DEPTH_M, radius2)
            index, flat, z = unoccluded(camera.project(points), points[:, 2], index, occlusion, self.threshold,
                                        self.keep_without_occluder)
            yield index + part.start, flat, z

    def behind_visible_points(self, depth: np.ndarray) -> np.ndarray:
        """Ground truth just behind a visible foreground point of a neighbouring pixel: the gap
        between the mesh's edge and the object's last scanned points, where the background shows."""
        if self.boundary_px <= 0:
            return np.zeros(depth.shape, bool)
        return np.isfinite(depth) & _behind_neighbours(depth, self.boundary_px, self.boundary_relative)[0]

    def boundary_distance_px(self, occlusion: np.ndarray) -> np.ndarray:
        """Distance of every pixel to the nearest jump of the occlusion depth (a confidence cue)."""
        depth = _occlusion_depth(occlusion)
        behind, nearest = _behind_neighbours(depth, 1, self.boundary_relative)
        jump = behind | (np.isinf(depth) & np.isfinite(nearest))
        return cv2.distanceTransform((~jump).astype(np.uint8), cv2.DIST_L2, 3)

    def boundary_mask(self, occlusion: np.ndarray) -> np.ndarray:
        """Pixels on the far side of a jump of the occlusion depth (just behind a silhouette), where
        points of the background show through the gap between the mesh's edge, which stops at the
        last sampled point, and the true edge (ETH3D masks silhouettes alike). The near side keeps
        its ground truth."""
        if self.boundary_px <= 0:
            return np.zeros(occlusion.shape, bool)
        return _behind_neighbours(_occlusion_depth(occlusion), self.boundary_px, self.boundary_relative)[0]


def _occlusion_depth(occlusion: np.ndarray) -> np.ndarray:
    """The occlusion depth with inf where no geometry was hit (0 in the maps)."""
    return np.where(occlusion > 0, occlusion, np.inf).astype(np.float32)


def _behind_neighbours(depth: np.ndarray, radius_px: int, relative: float) -> tuple[np.ndarray, np.ndarray]:
    """Pixels more than `relative` farther than the nearest depth within `radius_px` (a square
    window), and that nearest depth."""
    size = 2 * radius_px + 1
    nearest = cv2.erode(depth, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
    with np.errstate(invalid="ignore"):
        return (depth - nearest) > relative * nearest, nearest


def sequences(ctx: Context, scan_poses: ScanPoses):
    """(sequence, [(frame name, camera, cam_from_world in the cloud frame)]) for videos and photos;
    an image register_lidar could not confirm against the scan has no frame (no ground truth)."""
    for model_dir in sorted(p / "model" for p in ctx.read("trajectories").iterdir() if (p / "model").is_dir()):
        reconstruction = pycolmap.Reconstruction(str(model_dir))
        yield model_dir.parent.name, _frames(reconstruction, scan_poses.of_model(reconstruction, video=True), None,
                                             scan_poses.camera)
    model = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    for group, frames in scan_poses.photo_groups(model).items():
        yield group, sorted((Path(name).stem, camera, pose) for name, camera, pose in frames)


def _frames(reconstruction, poses: dict, prefix: str | None, camera_of=lambda name, camera: camera):
    """[(frame name, camera, cam_from_world)] of the model's images that have a pose, by name;
    `camera_of(image name, the model's camera)`: the camera it is rendered with."""
    frames = []
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.image(image_id)
        if (prefix is not None and not image.name.startswith(prefix)) or image.name not in poses:
            continue
        frames.append((Path(image.name).stem, camera_of(image.name, CameraModel.from_pycolmap(image.camera)),
                       poses[image.name]))
    return sorted(frames, key=lambda f: f[0])


def seen_by_enough_frames(ctx, blocks: PointBlocks, mesh_paths, options, all_frames: list, min_views: int,
                          tasks: list):
    """The cloud without the points fewer than `min_views` frames see unoccluded: a point only one
    frame sees is often one seen through a gap of the occlusion geometry. The occlusion depth of the
    frames still to render is saved on the way, so that rendering does not cast those rays again."""
    counts = np.zeros(len(blocks.xyz), np.uint16)
    pending = {(folder.name, name): folder for folder, name, _, _ in tasks}
    units = [(camera, pose, pending[sequence, name] / "occlusion" / f"{name}.npy" if (sequence, name) in pending
              else None) for sequence, sequence_frames in all_frames for name, camera, pose in sequence_frames]
    setup = Setup(start_renderer, (blocks, mesh_paths, options))
    seen_per_frame = ctx.executor.map(_visible_in_frame, units, setup, ctx.section["workers"])
    for seen in ctx.progress(seen_per_frame, "counting the frames that see each point", total=len(units),
                             unit="frame"):
        counts[seen] = np.minimum(counts[seen].astype(np.int64) + 1, 65535)
    keep = counts >= min_views
    log.info(f"{keep.sum()} of {len(keep)} cloud points seen by at least {min_views} frames")
    return PointBlocks(blocks.xyz[keep])


def _visible_in_frame(state, unit) -> np.ndarray:
    """Indices of the cloud points one frame sees unoccluded (its occlusion depth saved on the way)."""
    renderer = state[0]
    camera, pose, occlusion_path = unit
    occlusion = renderer.occlusion(camera, pose)
    if occlusion_path is not None:
        _save_npy(occlusion_path, occlusion)
    seen = renderer.visible_point_indices(camera, pose, occlusion)
    return seen.astype(np.int32) if len(renderer.blocks.xyz) < 2 ** 31 else seen


def sequence_key(ctx: Context, sequence: str) -> str:
    """What a sequence's depth maps are made from: its poses and cameras, the cloud, the occlusion
    geometry, the registration and this step's config (adding a video re-renders only that one)."""
    trajectory = ctx.read("trajectories") / sequence
    poses = content_digest(trajectory) if trajectory.is_dir() else ctx.workspace.read_manifest("georegister")["run_id"]
    runs = [(ctx.workspace.read_manifest(step) or {}).get("run_id")
            for step in ("prepare_lidar", "register_lidar", "occlusion_mesh")]
    return unit_key(poses, *runs, section_hash(ctx.config, ctx.step.config_keys))


def start_renderer(blocks: PointBlocks, mesh_paths: list[str], options: tuple, confidence: bool = False):
    """What a worker renders with (built once per worker): the renderer, and whether to write confidence."""
    meshes = [o3d.io.read_triangle_mesh(path) for path in mesh_paths]
    return FrameRenderer(blocks, meshes, *options), confidence


def _render_frame(state, task) -> None:
    """Render one frame into the resume folder (atomic renames: a killed run leaves no torn file)."""
    renderer, confidence = state
    folder, name, camera, pose = task
    occlusion_path = folder / "occlusion" / f"{name}.npy"
    if occlusion_path.is_file():  # cast by the frames-seen count, or by an interrupted run
        occlusion = np.load(occlusion_path)
    else:
        occlusion = renderer.occlusion(camera, pose)
        _save_npy(occlusion_path, occlusion)
    counts = np.zeros((camera.height, camera.width), np.int32) if confidence else None
    if renderer.dense_support > 0:
        depth, measured = renderer.dense_ground_truth(camera, pose, occlusion, counts)
        _save_png(folder / "measured" / f"{name}.png", measured.astype(np.uint8) * 255)
    else:
        depth = renderer.ground_truth(camera, pose, occlusion, counts)
    if counts is not None:
        target = folder / "confidence" / f"{name}.npz"
        target.parent.mkdir(exist_ok=True)
        partial = target.with_name(f".{target.stem}.partial.npz")
        np.savez_compressed(partial, points=np.minimum(counts, 65535).astype(np.uint16),
                            boundary_distance_px=renderer.boundary_distance_px(occlusion).astype(np.float16))
        os.replace(partial, target)
    _save_npy(folder / f"{name}.npy", depth)  # last: its presence marks the frame done


def _save_png(target: Path, image: np.ndarray) -> None:
    target.parent.mkdir(exist_ok=True)
    partial = target.with_name(f".{target.stem}.partial.png")
    if not cv2.imwrite(str(partial), image):  # False, not an exception, on a full disk
        raise OSError(errno.EIO, "the image could not be written (disk full?)", str(target))
    os.replace(partial, target)


def _save_npy(target: Path, array: np.ndarray) -> None:
    partial = target.with_name(f".{target.stem}.partial.npy")
    np.save(partial, array)
    os.replace(partial, target)


def plan(ctx: Context, scratch: Path, all_frames: list) -> tuple[dict, list]:
    """Each sequence's key, and the frames to render: not those of a sequence kept from the last run
    (same key) nor those an interrupted run already wrote into `scratch`."""
    keys, tasks = {}, []
    for sequence, frames in all_frames:
        keys[sequence] = sequence_key(ctx, sequence)
        if ctx.reuse("depth", sequence, keys[sequence]):
            log.info(f"{sequence}: rendered before from the same inputs, kept")
            continue
        (scratch / sequence / "occlusion").mkdir(parents=True, exist_ok=True)
        tasks += [(scratch / sequence, name, camera, pose) for name, camera, pose in frames
                  if not (scratch / sequence / f"{name}.npy").is_file()]
    return keys, tasks


def render_all(ctx: Context, tasks: list, blocks: PointBlocks, mesh_paths: list[str], options: tuple) -> None:
    setup = Setup(start_renderer, (blocks, mesh_paths, options, ctx.section["confidence"]))
    rendered = ctx.executor.map(_render_frame, tasks, setup, ctx.section["workers"])
    for _ in ctx.progress(rendered, "rendering", total=len(tasks), unit="frame"):
        pass


def run(ctx: Context) -> None:
    section = ctx.section
    scratch = ctx.resume_dir()  # frames of an interrupted run with the same inputs are kept
    all_frames = list(sequences(ctx, ScanPoses(ctx.read("registration"))))
    keys, tasks = plan(ctx, scratch, all_frames)
    done = sum(len(frames) for _, frames in all_frames) - len(tasks)
    if done:
        log.info(f"{done} frames kept from an earlier run, {len(tasks)} to render")
    if tasks:
        cloud = read_point_cloud(ground_truth_cloud_dir(ctx.read("lidar"), ctx.read("registration")) / "cloud.ply")
        blocks = PointBlocks(cloud.xyz)
        del cloud
        mesh_paths = [str(ctx.read("occlusion") / name) for name in ("mesh.ply", "splats.ply")]
        options = (section["occlusion_depth_threshold_m"], section["without_occluder"] == "keep",
                   section["boundary_mask_px"], section["boundary_relative_depth"])
        if section["min_views"] > 1:
            blocks = seen_by_enough_frames(ctx, blocks, mesh_paths, options, all_frames, section["min_views"],
                                           tasks)
        if section["density"] == "dense":  # computed once here, not in every worker
            options += (section["dense_support"], scan_surface(blocks.xyz, DENSE_PLANE_SIGMAS))
        render_all(ctx, tasks, blocks, mesh_paths, options)
    out = ctx.output("depth", directory=True)
    report = {}
    for sequence, frames in all_frames:
        if (scratch / sequence).is_dir():
            os.replace(scratch / sequence, out / sequence)
            ctx.mark("depth", sequence, keys[sequence])
        coverage = [float(np.isfinite(np.load(out / sequence / f"{name}.npy")).mean()) for name, _, _ in frames]
        report[sequence] = {"frames": len(frames), "density": section["density"],
                            "mean_gt_pixel_share": float(np.mean(coverage)) if coverage else 0}
        measured_share = ""
        if section["density"] == "dense":
            masks = [cv2.imread(str(out / sequence / "measured" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
                     for name, _, _ in frames]
            shares = [float(np.mean(mask > 0)) for mask in masks]
            report[sequence]["mean_measured_pixel_share"] = float(np.mean(shares)) if shares else 0
            measured_share = f" ({report[sequence]['mean_measured_pixel_share']:.1%} measured)"
        log.info(f"{sequence}: {len(frames)} frames, {report[sequence]['mean_gt_pixel_share']:.1%} of pixels with "
                 f"GT{measured_share}")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    ctx.report.update(report)


STEP = Step(
    name="render_depth",
    doc="render per frame the ground-truth depth (visible cloud points) and the occlusion depth",
    run=run,
    config_keys=("render_depth",),
    reads=("trajectories", "georegistered", "registration", "lidar", "occlusion"),
    writes=("depth",),
)
