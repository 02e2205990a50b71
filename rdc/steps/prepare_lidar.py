"""prepare_lidar: read every cloud in Lidar/, shift by one float64 origin, clean, align, merge.

The origin of the local frame (rdc.io.local_frame) is the scans' centroid rounded to 10 m, or the origin
of this workspace's previous run while the new scans' centroid stays within 1 km of it: a new or
re-cleaned scan keeps the frame, and the photos, videos, SfM and localization stay done.

Scanner positions (rdc.io.scan_origins: E57 poses, PCD viewpoints, the config, a trajectory with the
points' times) travel with the points as cloud.ply's sensor_x/y/z properties.

Writes `centroid.txt` (x y z of the origin, metres, in the input's CRS) and `lidar/`:
cloud.ply (merged, float32, local frame), scans/<name>.ply, scan_transforms/<name>.txt (4x4,
local frame, merged_from_scan), scans.mlp (MeshLab project of the scans), summary.json.
"""

from __future__ import annotations

import json
import logging

import numpy as np

from rdc.errors import UserError
from rdc.geometry.cloud_ops import median_spacing, multiscale_icp, outlier_mask, voxel_subsample_index
from rdc.io import scan_origins
from rdc.io.local_frame import ORIGIN_FILE, choose_origin, read_origin
from rdc.io.meshlab import write_mlp
from rdc.io.pointcloud import (CLOUD_SUFFIXES, PointCloud, find_clouds, read_point_cloud, suspected_unit,
                               write_cloud_ply)
from rdc.step import Context, Step

log = logging.getLogger("rdc.prepare_lidar")


def compute_centroid(clouds: list[PointCloud]) -> np.ndarray:
    total = sum(len(c) for c in clouds)
    return sum(c.xyz.sum(axis=0) for c in clouds) / total  # float64 sums: exact to well below 1 mm


def clean(cloud: PointCloud, section: dict) -> PointCloud:
    if section["voxel_size_m"] > 0:
        cloud = cloud.subset(voxel_subsample_index(cloud.xyz, section["voxel_size_m"]))
    keep = outlier_mask(cloud.xyz, section["outlier_removal"], section["outlier_neighbors"],
                        section["outlier_std_ratio"])
    return cloud.subset(keep)


def _warn_on_units(name: str, cloud: PointCloud) -> None:
    unit = (cloud.linear_unit or "").lower()
    if unit and unit not in ("metre", "meter", "m"):
        log.warning(f"{name}: its CRS unit is '{cloud.linear_unit}', rdc works in metres: reproject the "
                    "cloud to a metric CRS first (e.g. with PDAL or CloudCompare)")


def check_units(path, cloud: PointCloud) -> None:
    """A UserError when the cloud's own spacing and extent say millimetres (rdc works in metres)."""
    suspect = suspected_unit(cloud.xyz)
    if suspect:
        raise UserError(f"{path}: {suspect}; rdc needs metres: scale the cloud (x 0.001 for millimetres) "
                        "and export it again")


def gps_centroid(ctx: Context) -> np.ndarray:
    """No scan: the local frame is centred on the median GPS position of the photos and videos
    (zero when none has a position); computed once, so videos added later keep the same frame."""
    import pandas as pd

    from rdc.io.exif import read_exif
    from rdc.io.metadata import local_positions, read_user_csv

    tables = [read_user_csv(csv) for csv in sorted(ctx.input("Videos").glob("*_metadata.csv"))]
    photos = [p for p in sorted(ctx.input("Pictures").glob("*/*")) if p.suffix.lower() in (".jpg", ".jpeg", ".tif", ".tiff")]
    rows = [read_exif(p) for p in photos]
    tables.append(pd.DataFrame([{k: r.get(k, np.nan) for k in ("latitude", "longitude", "altitude")} for r in rows]))
    positions = [local_positions(t, ctx.config["crs"], np.zeros(3), "GPS") for t in tables
                 if len(t) and (all(c in t for c in ("x", "y", "z")) or all(c in t for c in ("latitude", "longitude", "altitude")))]
    xyz = np.concatenate(positions) if positions else np.zeros((0, 3))
    xyz = xyz[np.isfinite(xyz).all(axis=1)]
    return np.round(np.median(xyz, axis=0)) if len(xyz) else np.zeros(3)


def run_without_lidar(ctx: Context) -> None:
    centroid = gps_centroid(ctx)
    np.savetxt(ctx.output("centroid.txt"), centroid[None], fmt="%.6f",
               header="median GPS position (x y z, CRS units; no scan); local = original - centroid")
    out = ctx.output("lidar", directory=True)
    (out / "summary.json").write_text(json.dumps({"points": 0, "lidar": "none", "centroid": centroid.tolist()}))
    ctx.report["lidar"] = "none"
    log.info("no lidar: the reconstruction's points will be the ground-truth cloud")


def run(ctx: Context) -> None:
    section = ctx.section
    if ctx.config["lidar"] == "none":
        return run_without_lidar(ctx)
    paths = find_clouds(ctx.input("Lidar"))
    if not paths:
        raise UserError(f"{ctx.input('Lidar')}: no point cloud found (supported: {', '.join(CLOUD_SUFFIXES)})")
    clouds, sensor_sources = [], {}
    for path in ctx.progress(paths, "reading", unit="file"):
        cloud = read_point_cloud(path)
        _warn_on_units(path.name, cloud)
        check_units(path, cloud)
        cloud, sensor_sources[path.name] = scan_origins.resolve(path, cloud,
                                                                section["sensor_positions"].get(path.name))
        clouds.append(cloud)
    for name in set(section["sensor_positions"]) - {p.name for p in paths}:
        raise UserError(f"prepare_lidar.sensor_positions: '{name}' is not a cloud of {ctx.input('Lidar')} "
                        f"(found: {', '.join(p.name for p in paths)})")
    scans_centroid = compute_centroid(clouds)
    centroid = choose_origin(scans_centroid, read_origin(ctx.read(ORIGIN_FILE)))  # the local frame's origin
    log.info(f"origin of the local frame: {' '.join(f'{v:.3f}' for v in centroid)} (the scans' centroid is "
             f"{np.linalg.norm(scans_centroid - centroid):.2f} m from it)")
    np.savetxt(ctx.output(ORIGIN_FILE), centroid[None], fmt="%.6f",
               header="origin of the local frame (x y z, CRS units; rdc.io.local_frame); local = original - centroid")

    out = ctx.output("lidar", directory=True)
    (out / "scans").mkdir()
    (out / "scan_transforms").mkdir()
    names = _unique_names(paths)
    cleaned, files = [], []
    for index in ctx.progress(range(len(paths)), "cleaning", unit="scan"):
        name, path, cloud = names[index], paths[index], clouds[index]
        clouds[index] = None  # each scan's copies go as soon as done with: memory about 2 clouds at the peak
        sensor = None if cloud.sensor is None else cloud.sensor - centroid
        local = PointCloud(cloud.xyz - centroid, cloud.rgb, cloud.intensity, sensor=sensor)
        points_read = len(cloud)
        del cloud
        kept = clean(local, section)
        del local
        files.append({"file": path.name, "points_read": points_read, "points_kept": len(kept),
                      "sensor_positions": sensor_sources[path.name]})
        log.info(f"{path.name}: {points_read} points, {len(kept)} after cleaning")
        cleaned.append(kept)

    transforms = [np.eye(4) for _ in cleaned]
    if section["align_scans"] and len(cleaned) > 1:
        for i in ctx.progress(range(1, len(cleaned)), "aligning scans", unit="scan"):
            transforms[i], fitness, rmse = multiscale_icp(cleaned[i].xyz, cleaned[0].xyz,
                                                          section["align_max_distance_m"])
            files[i].update(icp_fitness=fitness, icp_rmse_m=rmse)
            if fitness < 0.3:
                log.warning(f"{names[i]}: scan alignment fitness {fitness:.2f} is low; check the scan overlap")
            move = lambda xyz: xyz @ transforms[i][:3, :3].T + transforms[i][:3, 3]  # noqa: E731
            sensor = None if cleaned[i].sensor is None else move(cleaned[i].sensor)
            cleaned[i] = PointCloud(move(cleaned[i].xyz), cleaned[i].rgb, cleaned[i].intensity, sensor=sensor)

    layers = []
    for name, cloud, transform in zip(names, cleaned, transforms):
        write_cloud_ply(out / "scans" / f"{name}.ply", cloud)
        np.savetxt(out / "scan_transforms" / f"{name}.txt", transform, fmt="%.12g")
        layers.append((name, f"scans/{name}.ply", np.eye(4)))  # the scans are saved already aligned
    write_mlp(out / "scans.mlp", layers)

    merged = cleaned[0] if len(cleaned) == 1 else PointCloud.concatenate(cleaned)
    del cleaned
    if len(merged) == 0:
        raise UserError("every point was removed by the cleaning: lower outlier_std_ratio's strictness")
    write_cloud_ply(out / "cloud.ply", merged)
    summary = summarize(merged, centroid)
    summary["scans_centroid"] = scans_centroid.tolist()
    summary["files"] = files
    summary["points_with_sensor_position"] = (int(np.isfinite(merged.sensor).all(axis=1).sum())
                                              if merged.sensor is not None else 0)
    if summary["points_with_sensor_position"]:
        log.info(f"scanner positions known for {summary['points_with_sensor_position']} of {len(merged)} points "
                 f"(from {', '.join(sorted({s for s in sensor_sources.values() if s}))})")
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    ctx.report.update({k: summary[k] for k in ("points", "median_spacing_m", "bbox_min", "bbox_max")})
    ctx.report["points_read"] = sum(f["points_read"] for f in files)


def summarize(cloud: PointCloud, centroid: np.ndarray) -> dict:
    return {
        "points": len(cloud),
        "centroid": centroid.tolist(),
        "bbox_min": cloud.xyz.min(axis=0).round(4).tolist(),
        "bbox_max": cloud.xyz.max(axis=0).round(4).tolist(),
        "median_spacing_m": round(median_spacing(cloud.xyz), 6),
        "has_rgb": cloud.rgb is not None,
        "has_intensity": cloud.intensity is not None,
    }


def _unique_names(paths) -> list[str]:
    names, seen = [], {}
    for path in paths:
        stem = path.stem
        seen[stem] = seen.get(stem, 0) + 1
        names.append(stem if seen[stem] == 1 else f"{stem}_{seen[stem]}")
    return names


STEP = Step(
    name="prepare_lidar",
    doc="read, shift to the local frame's origin (float64), clean, align and merge the point clouds of Lidar/",
    run=run,
    config_keys=("prepare_lidar", "lidar"),
    inputs=("Lidar",),
    writes=("centroid.txt", "lidar"),
)
