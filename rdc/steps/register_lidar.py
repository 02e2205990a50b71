"""register_lidar: the similarity taking the reconstruction into the point cloud's (metric) frame,
every image then posed against the scan on its own, and a verdict on both from evidence they did not
optimize.

Start: identity when the model is georegistered, `manual_matrix` (4x4 text as CloudCompare writes
it, or a MeshLab .mlp) when given, else the global search (rdc.geometry.global_search). Refinement
(rdc.geometry.scan_registration): multi-scale ICP with scale where the reconstruction has points
enough, and the photos' own correspondences with the rendered scan; the ICP's result when the photos
confirm it, else theirs. Verdict: each checked photo against the similarity fitted on the others.
Then each image (photos and the videos' SfM frames) is posed against the scan rendered at its pose
through the similarity (rdc.geometry.image_poses), and confirmed or not by correspondences it was
not fitted on; a weak similarity stops the run (accept_weak) unless enough images confirm on their own.

Writes `registration/`: lidar_from_model.txt (4x4), image_poses.json (per image: cam_from_lidar and
its evidence), reconstruction.ply (model points, model frame), reconstruction_in_lidar.ply,
aligned.mlp (MeshLab: cloud + aligned reconstruction), report.json, report.png and overlays/
(photo | render | blend); a weak registration's reports go to `registration.rejected/` instead.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap

from rdc.errors import UserError
from rdc.geometry.cloud_ops import median_spacing, to_open3d
from rdc.geometry.global_search import camera_ups, global_registration
from rdc.geometry.scan_registration import choose, quality_report, refine, uncovered_areas
from rdc.geometry.sim3 import Sim3
from rdc.io.meshlab import write_mlp
from rdc.io.pointcloud import read_point_cloud, write_ply
from rdc.io.registration_files import (json_default, load_photos, model_points, plot_report, read_manual_matrix,
                                       scan_appearance, write_overlays)
from rdc.step import Context, Step
from rdc.workspace import remove_path

log = logging.getLogger("rdc.register_lidar")


def weak_message(verdict: dict, report_dir: Path) -> str:
    return (f"register_lidar: the registration is {verdict['status']}: {'; '.join(verdict['reasons'])}. "
            f"See {report_dir}/report.png; add photos that see scanned surfaces, give "
            "register_lidar.manual_matrix, or rescan; register_lidar.accept_weak: true uses it anyway")


def run(ctx: Context) -> None:
    section = ctx.section
    reconstruction = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    georegistered = json.loads((ctx.read("georegistered") / "report.json").read_text())["georegistered"]
    source_xyz, source_rgb = model_points(reconstruction)
    if ctx.config["lidar"] == "none":
        return run_without_lidar(ctx, source_xyz, source_rgb, georegistered)
    if len(source_xyz) < 20:
        raise UserError(f"the reconstruction has {len(source_xyz)} reliable points: too few to register")
    manual = read_manual_matrix(Path(section["manual_matrix"])) if section["manual_matrix"] else None
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    spacing = json.loads((ctx.read("lidar") / "summary.json").read_text())["median_spacing_m"]
    target = to_open3d(cloud.xyz)
    target.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(10 * spacing, 0.05), max_nn=30))
    appearance = scan_appearance(cloud)
    scan = (cloud.xyz, appearance, spacing) if appearance is not None else None
    photos = load_photos(ctx.workspace.root, reconstruction, section["verify_photos"], ctx.progress) \
        if scan is not None else {}
    options = image_options(section)
    report = {"georegistered": georegistered, "photos_checked": len(photos)}
    fitted = section["refine"] or manual is None
    if manual is not None:
        report["method"] = "manual" + (" + refinement" if section["refine"] else " (as given)")
        log.info(f"manual registration from {section['manual_matrix']}" + (", refined" if section["refine"] else ""))
        results = refine(source_xyz, target, manual, section, spacing, photos, scan, options, report) \
            if section["refine"] else {"as given": manual}
    else:
        if georegistered:
            init = np.eye(4)
            report["method"] = "gps + refinement"
        else:
            log.info("no georegistration: searching the registration globally")
            init, report["global_search"] = global_registration(
                source_xyz, camera_ups(reconstruction, source_xyz), target, section, spacing, photos, scan, options)
            report["method"] = "global + refinement"
        results = refine(source_xyz, target, init, section, spacing, photos, scan, options, report)
        for method, transform in list(results.items()):
            scale = Sim3.from_matrix(transform).scale
            if georegistered and abs(np.log(scale)) > np.log(1 + section["max_scale_change"]):
                if len(results) == 1:
                    raise UserError(f"ICP diverged: the scale ran away to {scale:.4f} from the georegistered 1.0 "
                                    f"(more than {section['max_scale_change']:.0%}); give register_lidar.manual_matrix")
                del results[method]
    chosen, transform, verdict, photo_rows, alternatives = choose(results, photos, scan, fitted, options)
    report["refinement_chosen"] = chosen
    report["refinement_verdicts"] = alternatives
    margin = report.get("global_search", {}).get("margin")
    if margin is not None and margin < section["global_min_margin"]:
        verdict["status"] = "weak"
        verdict["reasons"].append(f"a different registration explains the photos almost as well (margin "
                                  f"{margin:.0%} < {section['global_min_margin']:.0%})")
    quality = quality_report(source_xyz, cloud.xyz, transform, section, spacing)
    holes = uncovered_areas(quality["aligned"], quality["distances"], section["coverage_distance_m"],
                            section["coverage_cell_m"])
    report.update({k: v for k, v in quality.items() if k not in ("distances", "aligned")},
                  uncovered_areas=holes, verdict=verdict, photos=photo_rows)
    out = ctx.output("registration", directory=True)
    write_outputs(ctx, out, transform, report, quality, source_xyz, source_rgb, photos, scan)
    if verdict["status"] != "strong":
        message = weak_message(verdict, ctx.read("registration").parent / REJECTED)
        if not section["accept_weak"]:
            rejected = ctx.workspace.root / REJECTED
            remove_path(rejected)
            shutil.copytree(out, rejected)
            raise UserError(message.replace(str(ctx.read("registration").parent / REJECTED), str(rejected)))
        log.warning(message.split(". See")[0] + "; used anyway (register_lidar.accept_weak)")
    else:
        remove_path(ctx.workspace.root / REJECTED)
    for hole in holes[:10]:
        log.warning(f"seen by the cameras but not scanned: around x={hole['x']:.1f} y={hole['y']:.1f} "
                    f"({hole['far_share']:.0%} of {hole['points']} reconstruction points far from the cloud)")
    ctx.report.update({"method": report["method"], "scale": report["scale"], "verdict": verdict["status"],
                       "photos_confirmed": verdict.get("photos_confirmed"),
                       "median_error_px": verdict.get("median_error_px"),
                       "residual_median_m": report["residual_median_m"]})
    log.info(f"registration ({report['method']}): scale {report['scale']:.5f}, verdict {verdict['status']}"
             + (f": {verdict['photos_confirmed']} of {verdict['photos_checked']} photos confirm it, median "
                f"{verdict['median_error_px']:.2f} px" if verdict.get("median_error_px") is not None else ""))


REJECTED = "registration.rejected"


def write_outputs(ctx, out, transform, report, quality, source_xyz, source_rgb, photos, scan) -> None:
    np.savetxt(out / "lidar_from_model.txt", transform, fmt="%.12g")
    write_ply(out / "reconstruction.ply", source_xyz, source_rgb)
    write_ply(out / "reconstruction_in_lidar.ply", quality["aligned"], source_rgb)
    cloud_path = Path(ctx.workspace.path("lidar")) / "cloud.ply"
    write_mlp(out / "aligned.mlp", [("cloud", str(cloud_path), np.eye(4)),
                                    ("reconstruction", "reconstruction.ply", transform)])
    plot_report(out / "report.png", quality, report, ctx.section)
    if scan is not None and photos:
        write_overlays(out / "overlays", photos, scan, Sim3.from_matrix(transform), report["photos"])
    (out / "report.json").write_text(json.dumps(report, indent=2, default=json_default))


def run_without_lidar(ctx: Context, source_xyz, source_rgb, georegistered: bool) -> None:
    """No scan: the reconstruction's reliable points become the ground-truth cloud, as they are."""
    out = ctx.output("registration", directory=True)
    np.savetxt(out / "lidar_from_model.txt", np.eye(4), fmt="%.12g")
    write_ply(out / "cloud.ply", source_xyz, source_rgb)
    summary = {"lidar": "none", "points": len(source_xyz), "median_spacing_m": median_spacing(source_xyz),
               "georegistered": georegistered, "method": "none"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    (out / "report.json").write_text(json.dumps(summary, indent=2))
    ctx.report.update(summary)
    log.info(f"no lidar: {len(source_xyz)} reconstruction points are the ground-truth cloud")


def image_options(section: dict) -> dict:
    return {"pnp_max_error_px": section["pnp_max_error_px"], "min_inliers": section["verify_min_inliers"],
            "max_error_px": section["verify_max_error_px"], "min_photos": section["verify_min_photos"],
            "min_share": section["verify_min_share"]}


STEP = Step(
    name="register_lidar",
    doc="register the reconstruction to the point cloud (ICP with scale; global search without GPS)",
    run=run,
    config_keys=("register_lidar", "lidar"),
    config_files=("register_lidar.manual_matrix",),
    reads=("georegistered", "lidar"),
    writes=("registration",),
)
