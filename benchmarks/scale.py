"""The paper's scale (issue 18), printed in one run; benchmarks, never timed asserts.

--part memory: peak memory (and time) of each scan-heavy step at 2M and 20M points, each step in its
own process so that its peak is its own, on the `large` synthetic preset's scan (the 2M cloud: a
random 10 % of it). prepare_lidar runs as the pipeline's step on a Lidar/ folder; register_lidar's
scan-sized part (its ICP target: the voxel subsample and its normals, register_lidar.icp_voxel_factor;
and the fine ICP of 100k reconstruction-like points from a perturbed start); occlusion_mesh as the step builds it (footprint subsample, visibility from the
cameras, oriented normals, the tiled Delaunay graph cut, splats) with the preset's true cameras in
place of an SfM; render_depth's FrameRenderer on the cloud and that mesh over true video poses,
with the ground truth's quality against the true depth.
--part frames: per-frame cost of localize_videos and render_depth at N and 10N video frames
(benchmarks/scale_frames.py: two small-preset scenes alike but for their videos' length).
--part dask: on the 10N scene, localize_videos and render_depth on the local executor and on a Dask
LocalCluster of 1 and 2 workers, as throughput and ratios.
Then (two sizes given) the paper's case, 100M points and 65,000 frames, projected from the measured
rates per stage on this machine and on 8 workers (print_projection).

    python benchmarks/scale.py --part memory [--scene /tmp/rdc_large] [--points 2000000 20000000]
    python benchmarks/scale.py --part frames [--frames 20]    # or --part dask, or --part all, or several
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

STEPS = ("prepare_lidar", "occlusion_mesh", "render_depth", "register_lidar")  # render_depth: occlusion_mesh's mesh


def peak_gb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6


def ensure_scene(scene: Path) -> None:
    if not (scene / "input" / "Lidar" / "scan.las").is_file():
        from rdc.synth.generate import generate

        print(f"generating the large preset into {scene} (about 20 min)...", flush=True)
        print(generate(scene, preset="large", seed=0), flush=True)


def subset_las(source: Path, target: Path, count: int, seed: int = 0) -> int:
    """A random `count` of the source's points (each kept with probability count / total), written
    chunk by chunk: memory bounded by the chunk."""
    import laspy

    target.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    written = 0
    with laspy.open(str(source)) as reader, laspy.open(str(target), mode="w", header=reader.header) as writer:
        share = count / reader.header.point_count
        for chunk in reader.chunk_iterator(2_000_000):
            keep = rng.random(len(chunk)) < share
            writer.write_points(chunk[keep])
            written += int(keep.sum())
    return written


def input_folder(scene: Path, work: Path, points: int) -> Path:
    """work/<points>/input/Lidar/ with the scan (all of it, or a random subset) and its trajectory."""
    import laspy
    import shutil

    lidar = work / str(points) / "input" / "Lidar"
    source = scene / "input" / "Lidar" / "scan.las"
    if not (lidar / "scan.las").is_file():
        lidar.mkdir(parents=True, exist_ok=True)
        total = laspy.open(str(source)).header.point_count
        if points >= total:
            (lidar / "scan.las").symlink_to(source)
        else:
            subset_las(source, lidar / "scan.las", points)
        shutil.copy(scene / "input" / "Lidar" / "scan_trajectory.csv", lidar / "scan_trajectory.csv")
    return lidar.parent.parent


def _run_prepare_lidar(scene: Path, folder: Path) -> dict:
    from rdc.config import validate
    from rdc.pipeline import Pipeline

    config = validate({"input": "input", "workspace": "workspace"}, folder)
    Pipeline(config).run(only="prepare_lidar")
    summary = json.loads((folder / "workspace" / "lidar" / "summary.json").read_text())
    return {"points_read": sum(f["points_read"] for f in summary["files"]), "points": summary["points"],
            "median_spacing_m": summary["median_spacing_m"]}


def _cloud(folder: Path):
    from rdc.io.pointcloud import read_point_cloud

    return read_point_cloud(folder / "workspace" / "lidar" / "cloud.ply")


def _local_offset(scene: Path, folder: Path) -> np.ndarray:
    """Scene frame -> the workspace's local frame (the scan's CRS shifted by its centroid)."""
    lidar_from_scene = np.loadtxt(scene / "truth" / "lidar_from_scene.txt")
    return lidar_from_scene[:3, 3] - np.loadtxt(folder / "workspace" / "centroid.txt")


def _run_register_lidar(scene: Path, folder: Path) -> dict:
    from scipy.spatial.transform import Rotation

    from rdc.config import SCHEMA
    from rdc.geometry.cloud_ops import registration_target
    from rdc.geometry.sim3 import Sim3
    from rdc.geometry.scan_registration import fine_registration

    section = {key: option.default for key, option in SCHEMA["register_lidar"].items()}
    cloud = _cloud(folder)
    spacing = json.loads((folder / "workspace" / "lidar" / "summary.json").read_text())["median_spacing_m"]
    voxel = section["icp_voxel_factor"] * section["final_distance_m"]  # as register_lidar.run
    target = registration_target(cloud.xyz, spacing, voxel)
    rng = np.random.default_rng(1)
    count = min(100_000, len(cloud.xyz))
    source = cloud.xyz[rng.choice(len(cloud.xyz), count, replace=False)] + rng.normal(0, 0.02, (count, 3))
    truth = Sim3(1.005, Rotation.from_rotvec(np.radians([0.3, -0.2, 0.4])).as_matrix(), np.array([0.3, -0.2, 0.1]))
    transform, details = fine_registration(truth.inverse().apply(source), target, np.eye(4), section, spacing)
    probe = cloud.xyz.mean(axis=0, keepdims=True)
    error = float(np.linalg.norm(Sim3.from_matrix(transform).apply(probe) - truth.apply(probe)))
    return {"points": len(cloud.xyz), "target_points": len(target.points), "voxel_m": voxel,
            "icp_stages": len(details["icp"]), "error_m": error}


def _views(scene: Path, offset: np.ndarray, count: int, depth_only: bool = False) -> list:
    """(sequence, frame, camera, local cam_from_world) of `count` true views spread over the sequences
    (with a true depth map only, when `depth_only`)."""
    from rdc.io.cameras import read_camera_yaml
    from rdc.io.poses import read_poses_txt

    views = []
    for seq in sorted(p for p in (scene / "truth").iterdir() if p.is_dir()):
        names = (seq / "frames.txt").read_text().split()
        camera = read_camera_yaml(seq / "camera.yaml")
        for name, pose in zip(names, read_poses_txt(seq / "cam_from_world.txt")):
            if not depth_only or (seq / f"{name}.npy").is_file():
                views.append((seq.name, name, camera, np.hstack([pose[:, :3], (pose[:, 3] - pose[:, :3] @ offset)[:, None]])))
    return [views[i] for i in np.unique(np.linspace(0, len(views) - 1, min(count, len(views))).astype(int))]


def _run_occlusion_mesh(scene: Path, folder: Path) -> dict:
    import open3d as o3d

    from rdc.config import SCHEMA
    from rdc.geometry.tiled_mesh import footprint_subsample_index
    from rdc.steps.occlusion_mesh import direct_visibility, graph_cut_mesh, oriented_normals, splats

    section = {key: option.default for key, option in SCHEMA["occlusion_mesh"].items()}
    summary = json.loads((folder / "workspace" / "lidar" / "summary.json").read_text())
    resolution = max(2 * summary["median_spacing_m"], 0.005)  # the step's default mesh_resolution_m
    start = stage = time.perf_counter()
    stages = {}

    def lap(name: str) -> None:  # each stage's seconds: where the time goes
        nonlocal stage
        stages[f"{name}_s"] = time.perf_counter() - stage
        stage = time.perf_counter()

    cloud = _cloud(folder)
    offset = _local_offset(scene, folder)
    sfm = _views(scene, offset, 400)  # as many cameras as the preset's SfM (sample_frames.total_frames)
    views = [(i, view[2], view[3], -view[3][:, :3].T @ view[3][:, 3], view[1]) for i, view in enumerate(sfm)]
    centers = np.array([view[3] for view in views])
    focal = np.array([np.diag(view[1].calibration_matrix())[:2].max() for view in views])
    lap("read")
    keep = footprint_subsample_index(cloud.xyz, resolution, centers, focal, section["footprint_px"],
                                     section["max_coarsening"])
    points = cloud.xyz[keep]
    sensor = cloud.sensor[keep] if cloud.sensor is not None else None
    del cloud
    lap("footprint")
    spread = views[:: max(1, len(views) // section["camera_visibility_images"])]
    offsets, ids = direct_visibility(points, spread, resolution)
    center_of = {view[0]: view[3] for view in views}
    lap("visibility")
    normals, seen = oriented_normals(points, offsets, ids, center_of, resolution, sensor)
    lap("normals")
    mesh, report = graph_cut_mesh(points, offsets, ids, center_of, normals, seen, section, resolution, sensor)
    lap("cut")
    splat_mesh, _ = splats(points, mesh, section, resolution)
    lap("splats")
    o3d.io.write_triangle_mesh(str(folder / "mesh.ply"), mesh)
    o3d.io.write_triangle_mesh(str(folder / "splats.ply"), splat_mesh)
    return {"cloud_points": int(summary["points"]), "mesh_points": len(points), "resolution_m": resolution,
            "tiles": report["tiles"], "tile_points_max": report["tile_points_max"],
            "triangles": len(mesh.triangles), "seen_share": float(seen.mean()),
            "total_s": time.perf_counter() - start, **stages,
            **{k: v for k, v in report.items() if k in ("delaunay_s", "rays_s", "graph_cut_s")}}


def _run_render_depth(scene: Path, folder: Path, frames: int = 12) -> dict:
    import open3d as o3d

    from rdc.eval.truth import compare_depth
    from rdc.steps.render_depth import FrameRenderer

    cloud = _cloud(folder)
    meshes = [o3d.io.read_triangle_mesh(str(folder / name)) for name in ("mesh.ply", "splats.ply")]
    start = time.perf_counter()
    renderer = FrameRenderer(cloud.xyz, meshes, 0.01)
    setup_s = time.perf_counter() - start
    del cloud
    totals, times = {}, []
    for sequence, name, camera, pose in _views(scene, _local_offset(scene, folder), frames, depth_only=True):
        start = time.perf_counter()
        depth = renderer.ground_truth(camera, pose, renderer.occlusion(camera, pose))
        times.append(time.perf_counter() - start)
        depth = depth[0] if isinstance(depth, tuple) else depth
        counts = compare_depth(depth, np.load(scene / "truth" / sequence / f"{name}.npy"))
        for key, value in counts.items():
            totals[key] = totals.get(key, 0) + value
    return {"frames": len(times), "setup_s": setup_s, "frame_s": float(np.median(times)),
            "within_1pct_share": totals["within_1pct"] / max(totals["compared"], 1),
            "ghost_share": totals["ghost"] / max(totals["gt"], 1), "gt_share": totals["gt"] / max(totals["pixels"], 1)}


RUNNERS = {"prepare_lidar": _run_prepare_lidar, "register_lidar": _run_register_lidar,
           "occlusion_mesh": _run_occlusion_mesh, "render_depth": _run_render_depth}


def one_step(step: str, scene: Path, folder: Path) -> dict:
    start = time.perf_counter()
    result = RUNNERS[step](scene, folder)
    return {"step": step, "wall_s": time.perf_counter() - start, "peak_rss_gb": peak_gb(), **result}


def memory_part(scene: Path, work: Path, sizes: list[int]) -> dict:
    """Each step's result at each size, keyed (points, step); prints them, and their ratios."""
    ensure_scene(scene)
    results = {}
    for points in sizes:
        folder = input_folder(scene, work, points)
        for step in STEPS:
            command = [sys.executable, __file__, "--one", step, "--scene", str(scene), "--folder", str(folder)]
            run = subprocess.run(command, capture_output=True, text=True)
            if run.returncode:
                print(f"{points:>10,} points, {step}: failed\n{run.stderr[-2000:]}", flush=True)
                continue
            result = results[points, step] = json.loads(run.stdout.splitlines()[-1])
            extra = {k: v for k, v in result.items() if k not in ("step", "wall_s", "peak_rss_gb")}
            print(f"{points:>10,} points, {step:<15} {result['wall_s']:8.1f} s, peak {result['peak_rss_gb']:6.2f} GB; "
                  + ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in extra.items()),
                  flush=True)
    if len(sizes) == 2:
        small, large = sizes
        for step in STEPS:
            if (small, step) in results and (large, step) in results:
                a, b = results[small, step], results[large, step]
                print(f"{step:<15} {large / 1e6:g}M / {small / 1e6:g}M points: time "
                      f"{b['wall_s'] / a['wall_s']:.2f}x, peak memory {b['peak_rss_gb'] / a['peak_rss_gb']:.2f}x")
    return results


PAPER_POINTS, PAPER_FRAMES, PAPER_WORKERS = 100e6, 65_000, 8  # the paper's case: a UAV survey, its videos


def _grown(seconds_at: dict[float, float], size: float) -> tuple[float, float]:
    """(seconds at `size`, exponent): the power law through the two measured sizes, t = a * n^e."""
    (n1, t1), (n2, t2) = sorted(seconds_at.items())
    exponent = float(np.log(t2 / t1) / np.log(n2 / n1)) if t1 > 0 and t2 > 0 else 1.0
    return t2 * (size / n2) ** exponent, exponent


def projection_rows(points: dict, sizes: list[int], frames: dict | None) -> list[tuple]:
    """(stage, measured rate at each size, exponent, seconds at the paper's case on one machine and on
    PAPER_WORKERS workers) from the memory part's `points` results and the frames part's `frames` rows.
    A point stage grows by the power law through its two sizes; a frame stage is linear in frames at
    its rate of the larger run. What spreads over workers: the occlusion mesh's tiles (its cut; what
    comes before it does not), render_depth's and localize_videos' frames; the rest runs on one."""
    small, large = sorted(sizes)
    rows = []

    def at(step: str, key: str) -> dict[float, float]:
        return {n: points[n, step][key] for n in (small, large) if (n, step) in points}

    for step in ("prepare_lidar", "register_lidar"):
        seconds = at(step, "wall_s")
        if len(seconds) == 2:
            total, exponent = _grown(seconds, PAPER_POINTS)
            rows.append((step if step == "prepare_lidar" else "register_lidar (scan part)",
                         [seconds[n] / n * 1e6 for n in (small, large)], "s per M points", exponent, total, total))
    mesh = at("occlusion_mesh", "total_s")
    if len(mesh) == 2:
        cut = at("occlusion_mesh", "cut_s")
        before, before_exponent = _grown({n: mesh[n] - cut[n] for n in mesh}, PAPER_POINTS)
        tiles, tiles_exponent = _grown(cut, PAPER_POINTS)
        rows.append(("occlusion_mesh, before the tiles", [(mesh[n] - cut[n]) / n * 1e6 for n in (small, large)],
                     "s per M points", before_exponent, before, before))
        rows.append(("occlusion_mesh, the tiles", [cut[n] / n * 1e6 for n in (small, large)], "s per M points",
                     tiles_exponent, tiles, tiles / PAPER_WORKERS))
    frame_s = at("render_depth", "frame_s")
    if len(frame_s) == 2:
        per_frame, exponent = _grown(frame_s, PAPER_POINTS)
        setup, _ = _grown(at("render_depth", "setup_s"), PAPER_POINTS)
        rows.append(("render_depth (frames of the large scan)", [frame_s[n] * 1e3 for n in (small, large)],
                     "s per k frames", exponent, setup + PAPER_FRAMES * per_frame,
                     setup + PAPER_FRAMES * per_frame / PAPER_WORKERS))
    if frames:
        rate = {n: row["localize_s"] / max(row["sequential"], 1) for n, row in sorted(frames.items())}
        per_frame = rate[max(frames)]
        rows.append(("localize_videos", [v * 1e3 for v in rate.values()], "s per k frames", 1.0,
                     PAPER_FRAMES * per_frame, PAPER_FRAMES * per_frame / PAPER_WORKERS))
    return rows


def print_projection(points: dict, sizes: list[int], frames: dict | None) -> None:
    rows = projection_rows(points, sizes, frames)
    if not rows:
        return
    small, large = sorted(sizes)
    print(f"\nthe paper's case ({PAPER_POINTS / 1e6:.0f}M points, {PAPER_FRAMES:,} frames of 640x480), projected "
          f"from rates at {small / 1e6:g}M and {large / 1e6:g}M points"
          + (f" and {min(frames)} / {max(frames)} frames per video" if frames else "") + " on this machine (the two "
          "sizes are one site at two densities: a frame of the denser sees more points; a larger site at the same "
          "density keeps the per-frame costs, and its mesh grows with its area):")
    print(f"{'stage':<45} {'rate at the two sizes':>30} {'exponent':>9} {'1 machine':>11} "
          f"{f'{PAPER_WORKERS} workers':>11}")
    for stage, rates, unit, exponent, one, many in rows:
        text = " / ".join(f"{r:.3g}" for r in rates) + f" {unit}"
        print(f"{stage:<45} {text:>30} {exponent:>9.2f} {one / 3600:>10.2f}h {many / 3600:>10.2f}h")
    one, many = sum(r[4] for r in rows), sum(r[5] for r in rows)
    print(f"{'the stages above':<45} {'':>30} {'':>9} {one / 3600:>10.2f}h {many / 3600:>10.2f}h "
          f"(not counted: the SfM of the sampled frames, the photos, export, flow)")
    for step in STEPS:
        if (small, step) in points and (large, step) in points:
            gb = [points[n, step]["peak_rss_gb"] for n in (small, large)]
            grown, exponent = _grown(dict(zip((small, large), gb)), PAPER_POINTS)
            print(f"{step:<15} peak memory {gb[0]:.2f} / {gb[1]:.2f} GB: {gb[0] / small * 1e6:.3f} / "
                  f"{gb[1] / large * 1e6:.3f} GB per M points; at {PAPER_POINTS / 1e6:.0f}M points {grown:.1f} GB "
                  f"(exponent {exponent:.2f})")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--part", choices=("memory", "frames", "dask", "all"), nargs="+", default=["all"],
                        help="one or more parts (all: the three)")
    parser.add_argument("--scene", type=Path, default=Path("/tmp/rdc_large"), help="the large preset (generated "
                        "there when absent)")
    parser.add_argument("--work", type=Path, default=Path("/tmp/rdc_scale"), help="workspaces of the memory part")
    parser.add_argument("--points", type=int, nargs="+", default=[2_000_000, 20_000_000])
    parser.add_argument("--frames", type=int, default=20, help="frames part: N, the short videos' frames (the long "
                        "ones have FACTOR x N)")
    parser.add_argument("--frames-factor", type=int, default=10, help="frames part: the long videos' frames over the "
                        "short ones' (2: t(2N) / t(N))")
    parser.add_argument("--chunk-frames", type=int, default=50, help="frames and dask parts: frames per "
                        "localization chunk (prepare_videos.max_sequence_length), the units Dask spreads")
    parser.add_argument("--one", choices=STEPS, help=argparse.SUPPRESS)
    parser.add_argument("--folder", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    parts = {"memory", "frames", "dask"} if "all" in args.part else set(args.part)
    if args.one:
        print(json.dumps(one_step(args.one, args.scene, args.folder)))
        return
    points, frames = {}, None
    if "memory" in parts:
        points = memory_part(args.scene, args.work, args.points)
    if parts & {"frames", "dask"}:
        from scale_frames import _scene, dask_part, frames_part

        root = args.work / "frames"
        if "frames" in parts:
            large, frames = frames_part(root, args.frames, args.chunk_frames, args.frames_factor)
        else:
            large = _scene(root, args.frames_factor * args.frames, args.chunk_frames)
            _run_until_render(large)
        if "dask" in parts:
            dask_part(large)
    if len(args.points) == 2 and (points or frames):
        print_projection(points, args.points, frames)


def _run_until_render(config_path: Path) -> None:
    from scale_frames import _run

    _run(config_path, until="render_depth")


if __name__ == "__main__":
    main()
