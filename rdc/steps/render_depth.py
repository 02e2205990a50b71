"""render_depth: per frame, the occlusion depth (mesh + splats) and the ground truth (cloud points the
mesh does not hide).

Cameras are taken into the cloud's metric frame by registration/lidar_from_model.txt. Occlusion
depth: one ray per pixel through the occlusion geometry, camera-space z, 0 where no geometry. Ground
truth: cloud points in front of the camera and inside the image's undistortion radius (so lens
fold-over never brings far points in), projected to the pixel they fall in, kept when
z <= occlusion z + `occlusion_depth_threshold_m`, the nearest per pixel; inf where none.

Writes `depth/<sequence>/<frame>.npy` (ground truth, float32) and
`depth/<sequence>/occlusion/<frame>.npy` (float32), and depth/report.json.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap

from rdc.geometry.camera import CameraModel
from rdc.geometry.sim3 import Sim3
from rdc.io.colmap import model_poses, photo_groups
from rdc.io.pointcloud import read_point_cloud
from rdc.step import Context, Step

log = logging.getLogger("rdc.render_depth")
MIN_DEPTH_M = 0.05


class FrameRenderer:
    def __init__(self, cloud_xyz: np.ndarray, meshes: list[o3d.geometry.TriangleMesh], threshold_m: float,
                 keep_without_occluder: bool = False, boundary_px: int = 3, boundary_relative: float = 0.02):
        self.cloud = np.asarray(cloud_xyz, float)
        self.threshold = threshold_m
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
            self._rays[camera] = (np.where(finite[:, None], rays, 0.0), finite, radius2 * 1.0001)
        return self._rays[camera]

    def occlusion(self, camera: CameraModel, cam_from_world: np.ndarray) -> np.ndarray:
        rays, finite, _ = self._camera_rays(camera)
        rotation, translation = cam_from_world[:, :3], cam_from_world[:, 3]
        center = -rotation.T @ translation
        directions = rays @ rotation  # camera-space z of each direction is 1: t_hit is the depth
        origins = np.broadcast_to(center, directions.shape)
        hits = self.scene.cast_rays(o3d.core.Tensor(np.hstack([origins, directions]).astype(np.float32)))
        depth = hits["t_hit"].numpy().astype(np.float32)
        depth[~np.isfinite(depth) | ~finite] = 0.0
        return depth.reshape(camera.height, camera.width)

    def ground_truth(self, camera: CameraModel, cam_from_world: np.ndarray, occlusion: np.ndarray) -> np.ndarray:
        _, _, radius2 = self._camera_rays(camera)
        points = self.cloud @ cam_from_world[:, :3].T + cam_from_world[:, 3]
        z = points[:, 2]
        front = z > MIN_DEPTH_M
        normalized = points[front, :2] / z[front, None]
        inside = (normalized ** 2).sum(axis=1) <= radius2
        points, z = points[front][inside], z[front][inside]
        pixels = camera.project(points)
        col, row = np.floor(pixels[:, 0]).astype(int), np.floor(pixels[:, 1]).astype(int)
        valid = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
        col, row, z = col[valid], row[valid], z[valid]
        occluder = occlusion[row, col]
        # Through a hole of the occlusion geometry a point may be hidden: trust it only if asked.
        visible = ((occluder <= 0) & self.keep_without_occluder) | ((occluder > 0) & (z <= occluder + self.threshold))
        flat = row[visible] * camera.width + col[visible]
        depth = np.full(camera.width * camera.height, np.inf, np.float32)
        np.minimum.at(depth, flat, z[visible].astype(np.float32))
        depth = depth.reshape(camera.height, camera.width)
        depth[self.boundary_mask(occlusion)] = np.inf
        depth[self.behind_visible_points(depth)] = np.inf
        return depth

    def behind_visible_points(self, depth: np.ndarray) -> np.ndarray:
        """Ground truth just behind a visible foreground point of a neighbouring pixel: the gap
        between the mesh's edge and the object's last scanned points, where the background shows."""
        if self.boundary_px <= 0:
            return np.zeros(depth.shape, bool)
        import cv2

        size = 2 * self.boundary_px + 1
        nearest = cv2.erode(depth, np.ones((size, size), np.uint8), borderType=cv2.BORDER_REPLICATE)
        with np.errstate(invalid="ignore"):
            return np.isfinite(depth) & ((depth - nearest) > self.boundary_relative * nearest)

    def boundary_mask(self, occlusion: np.ndarray) -> np.ndarray:
        """Pixels on the far side of a jump of the occlusion depth (just behind a silhouette), where
        points of the background show through the gap between the mesh's edge, which stops at the
        last sampled point, and the true edge (ETH3D masks silhouettes alike). The near side keeps
        its ground truth."""
        if self.boundary_px <= 0:
            return np.zeros(occlusion.shape, bool)
        import cv2

        size = 2 * self.boundary_px + 1
        kernel = np.ones((size, size), np.uint8)
        depth = np.where(occlusion > 0, occlusion, np.inf).astype(np.float32)
        nearest = cv2.erode(depth, kernel, borderType=cv2.BORDER_REPLICATE)
        with np.errstate(invalid="ignore"):
            return (depth - nearest) > self.boundary_relative * nearest

def sequences(ctx: Context, lidar_from_model: Sim3):
    """(sequence, [(frame name, camera, cam_from_world in the cloud frame)]) for videos and photos."""
    for model_dir in sorted(p / "model" for p in ctx.read("trajectories").iterdir() if (p / "model").is_dir()):
        yield model_dir.parent.name, _frames(pycolmap.Reconstruction(str(model_dir)), lidar_from_model, None)
    model = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    for group in photo_groups(model):
        yield group, _frames(model, lidar_from_model, f"pictures/{group}/")


def _frames(reconstruction, lidar_from_model: Sim3, prefix: str | None):
    cameras = {i: CameraModel.from_pycolmap(reconstruction.image(i).camera) for i in reconstruction.reg_image_ids()}
    poses = model_poses(reconstruction)
    frames = []
    for image_id in reconstruction.reg_image_ids():
        name = reconstruction.image(image_id).name
        if prefix is not None and not name.startswith(prefix):
            continue
        frames.append((Path(name).stem, cameras[image_id], lidar_from_model.transform_cam_from_world(poses[name])))
    return sorted(frames, key=lambda f: f[0])


def run(ctx: Context) -> None:
    section = ctx.section
    lidar_from_model = Sim3.from_matrix(np.loadtxt(ctx.read("registration") / "lidar_from_model.txt"))
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    meshes = [o3d.io.read_triangle_mesh(str(ctx.read("occlusion") / name)) for name in ("mesh.ply", "splats.ply")]
    renderer = FrameRenderer(cloud.xyz, meshes, section["occlusion_depth_threshold_m"],
                             section["without_occluder"] == "keep", section["boundary_mask_px"],
                             section["boundary_relative_depth"])
    out = ctx.output("depth", directory=True)
    report = {}
    for sequence, frames in sequences(ctx, lidar_from_model):
        (out / sequence / "occlusion").mkdir(parents=True)
        coverage = []
        for name, camera, pose in ctx.progress(frames, f"rendering {sequence}", unit="frame"):
            occlusion = renderer.occlusion(camera, pose)
            depth = renderer.ground_truth(camera, pose, occlusion)
            np.save(out / sequence / f"{name}.npy", depth)
            np.save(out / sequence / "occlusion" / f"{name}.npy", occlusion)
            coverage.append(float(np.isfinite(depth).mean()))
        report[sequence] = {"frames": len(frames), "mean_gt_pixel_share": float(np.mean(coverage)) if coverage else 0}
        log.info(f"{sequence}: {len(frames)} frames, {report[sequence]['mean_gt_pixel_share']:.1%} of pixels with GT")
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
