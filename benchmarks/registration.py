"""Registration cost: the fine registration of register_lidar (multi-scale ICP with scale, then the
point-to-plane ICP with scale) of N points onto N points of the synthetic scene's surface, from a
perturbed start (2 deg, 0.3 m, 1 % scale). Prints the time of each stage and the recovered error,
for 1M vs 1M points by default.
--workspace: on a workspace done to georegister (its model's points onto lidar/cloud.ply, from the
georegistration, as register_lidar), the ICP on the whole cloud against it on the voxel subsample
(register_lidar.icp_voxel_factor): times and the difference of the two at the model points'
centroid and at the cameras; --copies N makes the scan N times denser (each point and N - 1 copies
with 5 mm of jitter).

    python benchmarks/registration.py [--points 1000000]
    python benchmarks/registration.py --workspace WS [--copies 10]
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np
import open3d as o3d
from scipy.spatial.transform import Rotation

from rdc.config import SCHEMA
from rdc.geometry.cloud_ops import to_open3d
from rdc.geometry.sim3 import Sim3


def surface_points(count: int, seed: int):
    from rdc.synth.scene import build_scene

    mesh = build_scene(np.random.default_rng(0)).to_open3d()
    o3d.utility.random.seed(seed)
    points = np.asarray(mesh.sample_points_uniformly(count).points)
    return points + np.random.default_rng(seed).normal(0, 0.003, points.shape)


def subsample_against_full(workspace: str, copies: int) -> None:
    import json
    from pathlib import Path

    import pycolmap

    from rdc.geometry.cloud_ops import median_spacing, registration_target
    from rdc.geometry.scan_registration import fine_registration
    from rdc.io.pointcloud import read_point_cloud
    from rdc.io.registration_files import model_points

    root = Path(workspace)
    reconstruction = pycolmap.Reconstruction(str(root / "georegistered" / "model"))
    source, _ = model_points(reconstruction)
    cameras = np.array([reconstruction.image(i).projection_center() for i in reconstruction.reg_image_ids()])
    probes = np.vstack([source.mean(axis=0), cameras])
    xyz = read_point_cloud(root / "lidar" / "cloud.ply").xyz
    spacing = json.loads((root / "lidar" / "summary.json").read_text())["median_spacing_m"]
    if copies > 1:
        rng = np.random.default_rng(0)
        xyz = np.vstack([xyz] + [xyz + rng.normal(0, 0.005, xyz.shape) for _ in range(copies - 1)])
        spacing = median_spacing(xyz)
    section = {key: option.default for key, option in SCHEMA["register_lidar"].items()}
    voxel = section["icp_voxel_factor"] * section["final_distance_m"]
    print(f"{len(source):,} model points onto {len(xyz):,} scan points ({spacing * 1000:.1f} mm apart)")
    found = {}
    for size in (0.0, voxel):
        start = time.perf_counter()
        target = registration_target(xyz, spacing, size)
        target_s = time.perf_counter() - start
        found[size], _ = fine_registration(source, target, np.eye(4), section, spacing)
        print(f"voxel {size * 1000:.0f} mm: {len(target.points):,} target points, target and normals "
              f"{target_s:.1f} s, with the ICP {time.perf_counter() - start:.1f} s", flush=True)
    moved = np.linalg.norm(Sim3.from_matrix(found[voxel]).apply(probes) - Sim3.from_matrix(found[0.0]).apply(probes),
                           axis=1)
    print(f"subsampled vs whole cloud: {moved[0] * 1000:.4f} mm at the centroid, {moved[1:].max() * 1000:.4f} mm "
          f"at the {len(cameras)} cameras (max)")


def main() -> None:
    from rdc.geometry.scan_registration import fine_registration

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=1_000_000)
    parser.add_argument("--workspace")
    parser.add_argument("--copies", type=int, default=1)
    args = parser.parse_args()
    if args.workspace:
        return subsample_against_full(args.workspace, args.copies)
    section = {key: option.default for key, option in SCHEMA["register_lidar"].items()}
    target_xyz, source_xyz = surface_points(args.points, 1), surface_points(args.points, 2)
    truth = Sim3(1.01, Rotation.from_rotvec(np.radians([1.2, -1.0, 1.1])).as_matrix(), np.array([0.2, -0.15, 0.1]))
    start = time.perf_counter()
    target = to_open3d(target_xyz)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=0.1, max_nn=30))
    normals_s = time.perf_counter() - start
    start = time.perf_counter()
    transform, details = fine_registration(truth.inverse().apply(source_xyz), target, np.eye(4), section, 0.01)
    icp_s = time.perf_counter() - start
    found = Sim3.from_matrix(transform)
    rotation_error = np.degrees(Rotation.from_matrix(found.rotation @ truth.rotation.T).magnitude())
    probe = np.array([[0.0, 0.0, 2.0]])  # the middle of the scene
    translation_error = np.linalg.norm(found.apply(probe) - truth.apply(probe))
    print(f"{args.points:,} vs {args.points:,} points: normals {normals_s:.1f} s, ICP {icp_s:.1f} s "
          f"({len(details['icp'])} stages); error {rotation_error:.4f} deg, "
          f"{translation_error * 1000:.2f} mm, scale {abs(found.scale / truth.scale - 1):.4%}; "
          f"peak {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6:.2f} GB")


if __name__ == "__main__":
    main()
