"""An rdc input folder from the real Kinect frames of ../shared/data/tum-fr1-desk (see its README).

The sensor depth of some frames, lifted through the colour camera's distortion (the depth is
registered to the raw colour image) and placed by the motion capture at each depth frame's own time,
is fused into the "scan" (a coloured PLY with each point's sensor position); all nine colour images
are the photos, named 1..9 in time order, with the known intrinsics in camera.yaml; there is no GPS.
The frames left out of the scan are judged against their own sensor depth, and every pose against
the motion capture at its colour image's time.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import yaml
from scipy.spatial.transform import Rotation, Slerp

from rdc.io.pointcloud import write_ply

# TUM's fr1 colour camera in OpenCV's convention (pixel centres at integers): COLMAP's cx, cy are +0.5
FX, FY, CX, CY = 517.3, 516.5, 318.6, 255.3
DISTORTION = (0.2624, -0.9531, -0.0054, 0.0026, 1.1633)  # k1 k2 p1 p2 k3
DEPTH_SCALE = 5000.0
VOXEL_M = 0.004


def _listed(data: Path, name: str) -> list[tuple[float, str]]:
    rows = [line.split() for line in (data / name).read_text().splitlines() if line and not line.startswith("#")]
    return [(float(t), f) for t, f in rows]


def mocap_world_from_cam(data: Path, times: list[float]) -> list[np.ndarray]:
    """world_from_cam (4x4) of the colour camera at each time: the motion capture interpolated."""
    rows = np.loadtxt(data / "groundtruth.txt", comments="#")
    slerp = Slerp(rows[:, 0], Rotation.from_quat(rows[:, 4:8]))
    out = []
    for t in times:
        matrix = np.eye(4)
        matrix[:3, :3] = slerp([t])[0].as_matrix()
        matrix[:3, 3] = [np.interp(t, rows[:, 0], rows[:, k]) for k in (1, 2, 3)]
        out.append(matrix)
    return out


def colmap_camera() -> dict:
    k1, k2, p1, p2, k3 = DISTORTION
    return {"model": "FULL_OPENCV", "width": 640, "height": 480,
            "params": [FX, FY, CX + 0.5, CY + 0.5, k1, k2, p1, p2, k3, 0.0, 0.0, 0.0]}


def sensor_depth_m(data: Path, frame: int) -> np.ndarray:
    """Frame `frame`'s (1-based, time order) sensor depth in metres, 0 where none."""
    name = _listed(data, "depth.txt")[frame - 1][1]
    return cv2.imread(str(data / name), cv2.IMREAD_UNCHANGED).astype(np.float64) / DEPTH_SCALE


def _camera_points(data: Path, frame: int) -> tuple[np.ndarray, np.ndarray]:
    depth = sensor_depth_m(data, frame)
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    matrix = np.array([[FX, 0, CX], [0, FY, CY], [0, 0, 1]])
    undistorted = cv2.undistortPoints(np.stack([u, v], axis=1).astype(np.float64)[:, None], matrix,
                                      np.array(DISTORTION)).reshape(-1, 2)
    points = np.concatenate([undistorted, np.ones((len(z), 1))], axis=1) * z[:, None]
    colour = cv2.imread(str(data / _listed(data, "rgb.txt")[frame - 1][1]))[v, u, ::-1] / 255.0
    return points, colour


def _voxel_means(*arrays_and_voxel):
    """Each array averaged over the points of each voxel (of the first array's points)."""
    *arrays, voxel = arrays_and_voxel
    _, owner, counts = np.unique(np.floor(arrays[0] / voxel).astype(np.int64), axis=0, return_inverse=True,
                                 return_counts=True)
    owner = owner.ravel()
    return [np.stack([np.bincount(owner, a[:, k], len(counts)) for k in range(a.shape[1])], axis=1) / counts[:, None]
            for a in arrays]


def build_tum_scene(data: Path, out: Path, scan_frames=(1, 2, 3, 5, 6, 7, 8, 9)) -> dict:
    """Writes out/input (Pictures/desk + camera.yaml, Lidar/scan.ply with each point's sensor
    position) and out/scene.yaml; returns {'world_from_cam': {frame: 4x4 of its colour image},
    'depth_world_from_cam': {frame: 4x4 at its depth's time}, 'scan_frames', 'test_frames'}."""
    data, out = Path(data), Path(out)
    pictures, lidar = out / "input" / "Pictures" / "desk", out / "input" / "Lidar"
    pictures.mkdir(parents=True, exist_ok=True)
    lidar.mkdir(parents=True, exist_ok=True)
    colour, depth = _listed(data, "rgb.txt"), _listed(data, "depth.txt")
    frames = list(range(1, len(colour) + 1))
    colour_poses = dict(zip(frames, mocap_world_from_cam(data, [t for t, _ in colour])))
    depth_poses = dict(zip(frames, mocap_world_from_cam(data, [t for t, _ in depth])))
    xyz, rgb, sensor = [], [], []
    for frame in scan_frames:
        points, point_rgb = _camera_points(data, frame)
        pose = depth_poses[frame]
        xyz.append(points @ pose[:3, :3].T + pose[:3, 3])
        rgb.append(point_rgb)
        # the sensor's line of sight: every point was seen from its frame's camera centre
        sensor.append(np.broadcast_to(pose[:3, 3], points.shape))
    xyz, rgb, sensor = _voxel_means(np.concatenate(xyz), np.concatenate(rgb), np.concatenate(sensor), VOXEL_M)
    write_ply(lidar / "scan.ply", xyz, rgb, sensor_x=sensor[:, 0].astype(np.float32),
              sensor_y=sensor[:, 1].astype(np.float32), sensor_z=sensor[:, 2].astype(np.float32))
    for frame, (_, name) in zip(frames, colour):
        (pictures / f"{frame}.png").write_bytes((data / name).read_bytes())
    (pictures / "camera.yaml").write_text(yaml.safe_dump(colmap_camera(), sort_keys=False))
    config = {"input": "input", "workspace": "workspace", "output": "output", "crs": "EPSG:2154",
              "sample_frames": {"total_frames": len(frames)}}
    (out / "scene.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return {"world_from_cam": colour_poses, "depth_world_from_cam": depth_poses,
            "scan_frames": tuple(scan_frames), "test_frames": tuple(f for f in frames if f not in scan_frames)}
