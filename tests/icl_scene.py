"""An rdc input folder from the real RGB-D frames of ../shared/data/icl-nuim-5 (see its README).

Some frames' sensor depth is fused into the "scan" (a coloured PLY, as an RGB-D scanner would give,
with the camera centre each point was seen from as its sensor position);
all five colour images are the photos, with their known intrinsics in camera.yaml; there is no GPS.
The distributed poses disagree with the images by 0.4-1.4 deg (rendering one frame's depth at
another's pose is 3-12 px off its photo), so each frame's pose is first refined by coloured ICP of
its own depth onto the first frame's (0.4-0.7 deg corrections; then 0.4-1 px): the scan is
consistent, and every frame gets a reference pose in the scan's frame that owes nothing to its
colour image. Frames left out of the scan are checked against their own sensor depth, which needs
no pose at all.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import yaml
from scipy.spatial.transform import Rotation

from rdc.io.pointcloud import write_ply

FX, FY, CX, CY = 481.2, 480.0, 319.5, 239.5
DEPTH_SCALE = 5000.0
MIRROR = np.diag([1.0, -1.0, 1.0])  # the data's negative fy, turned into COLMAP's convention


def sensor_depth_m(data: Path, frame: int) -> np.ndarray:
    return cv2.imread(str(data / "depth" / f"{frame}.png"), cv2.IMREAD_UNCHANGED).astype(np.float64) / DEPTH_SCALE


def _given_world_from_cam(data: Path) -> dict[int, np.ndarray]:
    poses = np.loadtxt(data / "pose.txt")
    out = {}
    for frame, row in enumerate(poses, start=1):
        matrix = np.eye(4)
        matrix[:3, :3] = MIRROR @ Rotation.from_quat(row[3:]).as_matrix() @ MIRROR
        matrix[:3, 3] = MIRROR @ row[:3]
        out[frame] = matrix
    return out


def _camera_points(data: Path, frame: int) -> tuple[np.ndarray, np.ndarray]:
    depth = sensor_depth_m(data, frame)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    # pixel (u, v) has its centre at (u + 0.5, v + 0.5) in COLMAP's convention; the data's cx, cy
    # (319.5, 239.5) are in the integer-centre convention, so (u - CX) is the same offset
    points = np.stack([(u - CX) * z / FX, (v - CY) * z / FY, z], axis=1)
    colour = cv2.imread(str(data / "color" / f"{frame}.png"))[v, u, ::-1] / 255.0
    return points, colour


def _open3d_cloud(points, colour, world_from_cam) -> o3d.geometry.PointCloud:
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points @ world_from_cam[:3, :3].T + world_from_cam[:3, 3]))
    cloud.colors = o3d.utility.Vector3dVector(colour)
    cloud = cloud.voxel_down_sample(0.01)
    cloud.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.05, max_nn=30))
    return cloud


def _refine(source: o3d.geometry.PointCloud, target: o3d.geometry.PointCloud) -> np.ndarray:
    registration = o3d.pipelines.registration
    correction = np.eye(4)
    for distance in (0.08, 0.04, 0.02):
        correction = registration.registration_colored_icp(
            source, target, distance, correction, registration.TransformationEstimationForColoredICP(),
            registration.ICPConvergenceCriteria(max_iteration=50)).transformation
    return correction


def build_icl_scene(data: Path, out: Path, scan_frames=(1, 2, 3), density: str = "dense") -> dict:
    """Writes out/input (Pictures/room + camera.yaml, Lidar/scan.ply with each point's sensor
    position) and out/scene.yaml; returns
    {'world_from_cam': {frame: 4x4 in the scan's frame}, 'scan_frames', 'test_frames'}."""
    data, out = Path(data), Path(out)
    pictures, lidar = out / "input" / "Pictures" / "room", out / "input" / "Lidar"
    pictures.mkdir(parents=True, exist_ok=True)
    lidar.mkdir(parents=True, exist_ok=True)
    given = _given_world_from_cam(data)
    frames = sorted(given)
    camera_points = {frame: _camera_points(data, frame) for frame in frames}
    reference = _open3d_cloud(*camera_points[scan_frames[0]], given[scan_frames[0]])
    world_from_cam = {scan_frames[0]: given[scan_frames[0]]}
    for frame in scan_frames[1:]:
        cloud = _open3d_cloud(*camera_points[frame], given[frame])
        correction = _refine(cloud, reference)
        world_from_cam[frame] = correction @ given[frame]
        reference += cloud.transform(correction)
    for frame in frames:
        if frame not in world_from_cam:
            world_from_cam[frame] = _refine(_open3d_cloud(*camera_points[frame], given[frame]), reference) @ given[frame]
    xyz = np.concatenate([p @ world_from_cam[f][:3, :3].T + world_from_cam[f][:3, 3]
                          for f, (p, _) in camera_points.items() if f in scan_frames])
    rgb = np.concatenate([c for f, (_, c) in camera_points.items() if f in scan_frames])
    # the sensor's lines of sight: every point was seen from its frame's camera centre
    sensor = np.concatenate([np.broadcast_to(world_from_cam[f][:3, 3], p.shape)
                             for f, (p, _) in camera_points.items() if f in scan_frames]).astype(np.float32)
    write_ply(lidar / "scan.ply", xyz, rgb, sensor_x=sensor[:, 0], sensor_y=sensor[:, 1], sensor_z=sensor[:, 2])
    for frame in frames:
        (pictures / f"{frame}.png").write_bytes((data / "color" / f"{frame}.png").read_bytes())
    camera = {"model": "PINHOLE", "width": 640, "height": 480, "params": [FX, FY, CX + 0.5, CY + 0.5]}
    (pictures / "camera.yaml").write_text(yaml.safe_dump(camera, sort_keys=False))
    config = {"input": "input", "workspace": "workspace", "output": "output", "crs": "EPSG:2154",
              "sample_frames": {"total_frames": len(frames)}, "render_depth": {"density": density}}
    (out / "scene.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return {"world_from_cam": world_from_cam, "scan_frames": tuple(scan_frames),
            "test_frames": tuple(f for f in frames if f not in scan_frames)}
