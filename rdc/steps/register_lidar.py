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
not fitted on; the confirmed images are then adjusted together with the SfM's feature tracks between
them (rdc.geometry.joint_adjustment), the intrinsics the user did not fix with them where the scan
contradicts the SfM's (where the ICP placed the model, only those cameras' images); a weak
similarity stops the run (accept_weak) unless enough images confirm on their own.

Writes `registration/`: lidar_from_model.txt (4x4), image_poses.json (per image: cam_from_lidar and
its evidence), reconstruction.ply (model points, model frame), reconstruction_in_lidar.ply,
aligned.mlp (MeshLab: cloud + aligned reconstruction), report.json, report.png and overlays/
(photo | render | blend); a weak registration's reports go to `registration.rejected/` instead.
"""

from __future__ import annotations

import json
import logging
import shutil
from dataclasses import replace
from pathlib import Path

import numpy as np
import pycolmap

from rdc.errors import UserError
from rdc.executor import Setup
from rdc.geometry import image_poses, scan_views
from rdc.geometry import image_to_scan as its
from rdc.geometry.camera import CameraModel
from rdc.geometry.cloud_ops import median_spacing, registration_target
from rdc.geometry.global_search import SearchFailed, camera_ups, global_registration
from rdc.geometry.scan_registration import choose, quality_report, refine, uncovered_areas, without_runaway_scale
from rdc.geometry.sim3 import Sim3
from rdc.io.colmap import model_poses
from rdc.io.meshlab import write_mlp
from rdc.io.pointcloud import read_point_cloud, write_ply
from rdc.io.scan_poses import ScanPoses
from rdc.io.registration_files import (free_intrinsics, full_size_cameras, json_default, left_out_cameras,
                                       load_photos, model_cameras_and_poses, model_points, plot_report,
                                       read_manual_matrix, scan_appearance, weak_video_frames, write_failed_search,
                                       write_image_overlays, write_image_poses, write_overlays)
from rdc.step import Context, Step
from rdc.workspace import interpolated_frames_digest, remove_path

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
    models = json.loads((ctx.read("sfm") / "models.json").read_text())
    if models.get("failed"):
        return run_without_model(ctx, models)
    if len(source_xyz) < 20:
        raise UserError(f"the reconstruction has {len(source_xyz)} reliable points: too few to register")
    manual = read_manual_matrix(Path(section["manual_matrix"])) if section["manual_matrix"] else None
    cloud, spacing, target, scan = read_scan(ctx)
    photos = load_photos(ctx.workspace.root, reconstruction, section["verify_photos"], ctx.progress) \
        if scan is not None else {}
    options = image_poses.image_options(section)
    report = {"georegistered": georegistered, "photos_checked": len(photos)}

    fitted = section["refine"] or manual is None
    results = candidate_similarities(ctx, reconstruction, source_xyz, target, spacing, photos, scan, cloud.sensor,
                                     options, manual, report)
    chosen, transform, verdict, photo_rows, alternatives = choose(results, photos, scan, fitted, options)
    report.update(refinement_chosen=chosen, refinement_verdicts=alternatives)
    margin = report.get("global_search", {}).get("margin")
    if margin is not None and margin < section["global_min_margin"]:
        verdict["status"] = "weak"
        verdict["reasons"].append(f"a different registration explains the photos almost as well (margin "
                                  f"{margin:.0%} < {section['global_min_margin']:.0%})")

    images, left_out = None, {}
    if section["image_poses"] and scan is not None and fitted:
        images, left_out, transform = images_against_the_scan(ctx, reconstruction, models, scan, cloud.sensor,
                                                              transform, verdict, chosen, options, photos, report)

    frames = []
    if images is not None and section["pose_weak_frames"]:
        frames = pose_weak_frames(ctx, scan, transform, images, options)
        report["video_frames"] = image_poses.summary(frames)

    quality = quality_report(source_xyz, cloud.xyz, transform, section, spacing)
    holes = uncovered_areas(quality["aligned"], quality["distances"], section["coverage_distance_m"],
                            section["coverage_cell_m"])
    report.update({k: v for k, v in quality.items() if k not in ("distances", "aligned")},
                  uncovered_areas=holes, verdict=verdict, photos=photo_rows)
    out = ctx.output("registration", directory=True)
    write_outputs(ctx, out, transform, report, quality, source_xyz, source_rgb, photos, scan)
    if images is not None:
        write_image_poses(out, images + frames, transform, {n: c.to_dict() for n, c in left_out.items()})
        cameras, starts = model_cameras_and_poses(reconstruction, Sim3.from_matrix(transform))
        write_image_overlays(out / "overlays", ctx.workspace.root, images, scan, {**cameras, **left_out}, starts)
    stop_or_warn_if_weak(ctx, out, verdict, report.get("images") if images is not None else None)
    for hole in holes[:10]:
        log.warning(f"seen by the cameras but not scanned: around x={hole['x']:.1f} y={hole['y']:.1f} "
                    f"({hole['far_share']:.0%} of {hole['points']} reconstruction points far from the cloud)")
    if images is not None:
        log_image_poses(report["images"])
    if frames:
        log_weak_frames(report["video_frames"])
    ctx.report.update({"method": report["method"], "scale": report["scale"], "verdict": verdict["status"],
                       "photos_confirmed": verdict.get("photos_confirmed"),
                       "median_error_px": verdict.get("median_error_px"),
                       "residual_median_m": report["residual_median_m"]})
    log.info(f"registration ({report['method']}): scale {report['scale']:.5f}, verdict {verdict['status']}"
             + (f": {verdict['photos_confirmed']} of {verdict['photos_checked']} photos confirm it, median "
                f"{verdict['median_error_px']:.2f} px" if verdict.get("median_error_px") is not None else ""))


def read_scan(ctx: Context) -> tuple:
    """(cloud, median spacing, the ICP's target, the photos' scan (xyz, appearance, spacing) or None
    without colour or intensity). The ICP's target: a voxel subsample, full resolution near the
    reconstruction at the end; the photos see cloud.xyz."""
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    spacing = json.loads((ctx.read("lidar") / "summary.json").read_text())["median_spacing_m"]
    target = registration_target(cloud.xyz, spacing, ctx.section["icp_voxel_factor"] * ctx.section["final_distance_m"])
    appearance = scan_appearance(cloud)
    return cloud, spacing, target, (cloud.xyz, appearance, spacing) if appearance is not None else None


def candidate_similarities(ctx: Context, reconstruction, source_xyz, target, spacing: float, photos: dict, scan,
                           sensor, options: dict, manual: np.ndarray | None, report: dict) -> dict:
    """{refinement: lidar_from_model} to choose from: refined (or as given) from the manual matrix,
    the identity when the model is georegistered, else the global search, and where that finds
    nothing, the photos posed from where the scanner stood. Notes the method in `report`."""
    section = ctx.section
    if manual is not None:
        report["method"] = "manual" + (" + refinement" if section["refine"] else " (as given)")
        log.info(f"manual registration from {section['manual_matrix']}" + (", refined" if section["refine"] else ""))
        if not section["refine"]:
            return {"as given": manual}
        return refine(source_xyz, target, manual, section, spacing, photos, scan, options, report, ctx.progress)
    if report["georegistered"]:
        init = np.eye(4)
        report["method"] = "gps + refinement"
    else:
        log.info("no georegistration: searching the registration globally")
        try:
            init, report["global_search"] = global_registration(
                source_xyz, camera_ups(reconstruction, source_xyz), target, section, spacing, photos, scan, options)
            report["method"] = "global + refinement"
        except SearchFailed as failure:
            init = similarity_from_scanner_views(ctx, photos, scan, sensor, options)
            if init is None:
                tried = write_failed_search(ctx.workspace.root / REJECTED, failure.tried)
                raise UserError(f"{failure}, nor do the photos posed from where the scanner stood; what was "
                                f"tried is in {tried}: give register_lidar.manual_matrix (a 4x4 text file or a "
                                "MeshLab .mlp)") from None
            report["method"] = "photos against the scan + refinement"
            report["global_search_failed"] = str(failure)
    results = refine(source_xyz, target, init, section, spacing, photos, scan, options, report, ctx.progress)
    if report["georegistered"]:
        results = without_runaway_scale(results, section["max_scale_change"])
    return results


def images_against_the_scan(ctx: Context, reconstruction, models: dict, scan: tuple, sensor, transform: np.ndarray,
                            verdict: dict, chosen: str, options: dict, photos: dict, report: dict):
    """(images, left-out cameras, lidar_from_model): every image posed against the scan on its own,
    the similarity refitted to those confirmed where it is weak and they carry it, the photos the
    SfM left out posed from views of the scan, then the confirmed images adjusted together."""
    images = pose_images(ctx, reconstruction, scan, Sim3.from_matrix(transform), options, photos)
    carried = image_poses.carry_a_weak_similarity(image_poses.summary(images), options)
    if verdict["status"] != "strong" and carried:
        refitted = image_poses.refit_to_images(model_poses(reconstruction), images, transform)
        report["similarity_refitted_to_the_images"] = refitted is not transform
        if refitted is not transform:
            log.info("the similarity refitted to the images confirmed against the scan")
        transform = refitted
    left_out = left_out_cameras(reconstruction, models)
    if left_out:
        images += pose_left_out(ctx, scan, sensor, images, left_out, options)
    report["joint_adjustment"] = adjust_jointly(ctx, images, options, free_intrinsics(reconstruction, models),
                                                full_size_cameras(reconstruction),
                                                placed_by_icp=chosen == "icp" and verdict["status"] == "strong")
    report["images"] = {**image_poses.summary(images), "left_out_by_the_sfm": sorted(left_out),
                        "carry_a_weak_similarity": carried}
    return images, left_out, transform


def pose_weak_frames(ctx: Context, scan: tuple, transform: np.ndarray, images: list,
                     options: dict) -> list[image_poses.ImagePose]:
    """The video frames where the localization is weakest: those filter_trajectories interpolated (no
    pose from the localization, or one off their neighbours') and those within weak_frame_margin
    frames of one, each posed against the scan on its own from where its video's confirmed images
    put it; a confirmed one takes that pose where clearly better (ScanPoses.video). SfM frames have
    their pose as SfM images already. In the turns of the large preset's grid flight, the
    interpolated poses were 0.6-1.8 deg off the truth and every localized frame more than 0.3 deg
    off lay within 15 frames of one (up to 1.07 deg; beyond 15 frames at most 0.16); posed so,
    0.01-0.10 deg."""
    scan_poses = ScanPoses.of(transform, {p.name: p.as_dict() for p in images})
    units = []
    for reconstruction, frames in weak_video_frames(ctx.read("trajectories"), ctx.section["weak_frame_margin"]):
        starts = scan_poses.of_model(reconstruction, video=True)
        for image in frames:
            if image.name in starts and image.name not in scan_poses.images:
                camera = scan_poses.camera(image.name, CameraModel.from_pycolmap(image.camera))
                units.append((ctx.workspace.root / image.name, image.name, camera,
                              np.asarray(image.cam_from_world().matrix()), starts[image.name], options, None))
    return [replace(pose, video_frame=True) for pose in
            pose_units(ctx, scan, units, "weak video frames posed against the scan", "frame")]


def log_weak_frames(summary: dict) -> None:
    log.info(f"{summary['confirmed']} of {summary['images']} video frames where the localization is weakest "
             f"(interpolated, or near one) confirmed against the scan, {summary['posed_from_the_scan']} of them posed by it"
             + (f" ({summary['moved_m_median'] * 1000:.1f} mm, {summary['moved_deg_median']:.3f} deg median from "
                "their pose before)" if summary["posed_from_the_scan"] else ""))


def stop_or_warn_if_weak(ctx: Context, out: Path, verdict: dict, images: dict | None) -> None:
    """A weak similarity stops the run (its reports copied to registration.rejected/) unless the
    images confirmed on their own carry it or the user accepts it; a strong one clears old rejects."""
    if verdict["status"] == "strong":
        remove_path(ctx.workspace.root / REJECTED)
        return
    message = weak_message(verdict, ctx.read("registration").parent / REJECTED)
    carried = images is not None and images["carry_a_weak_similarity"]
    if not carried and not ctx.section["accept_weak"]:
        rejected = ctx.workspace.root / REJECTED
        remove_path(rejected)
        shutil.copytree(out, rejected)
        raise UserError(message.replace(str(ctx.read("registration").parent / REJECTED), str(rejected)))
    log.warning(message.split(". See")[0] + (
        f"; but {images['confirmed']} of {images['images']} images are confirmed against the "
        "scan on their own: the similarity is refitted to them, and only they (and the videos' frames) get "
        "ground truth" if carried else "; used anyway (register_lidar.accept_weak)"))


REJECTED = "registration.rejected"


def pose_images(ctx: Context, reconstruction: pycolmap.Reconstruction, scan: tuple, sim: Sim3,
                options: dict, photos: dict) -> list[image_poses.ImagePose]:
    """Every registered image (photos and the videos' SfM frames) posed against the scan on its own,
    from where the similarity puts it; the images are the executor's units (those of `photos`, the
    registration's check, with the features already found)."""
    units = []
    for image_id in sorted(reconstruction.reg_image_ids(), key=lambda i: reconstruction.image(i).name):
        image = reconstruction.image(image_id)
        cam_from_model = np.asarray(image.cam_from_world().matrix())
        units.append((ctx.workspace.root / image.name, image.name, CameraModel.from_pycolmap(image.camera),
                      cam_from_model, sim.transform_cam_from_world(cam_from_model), options,
                      photos.get(image.name)))
    return pose_units(ctx, scan, units, "images posed against the scan", "image")


def pose_units(ctx: Context, scan: tuple, units: list, description: str, unit: str) -> list[image_poses.ImagePose]:
    """image_poses.pose_image_unit over `units`, in the executor's image_workers, with a progress bar."""
    if not units:
        return []
    setup = Setup(image_poses.scan_state, scan)
    results = ctx.executor.map(image_poses.pose_image_unit, units, setup, ctx.section["image_workers"], ordered=True)
    return list(ctx.progress(results, description, total=len(units), unit=unit))


def adjust_jointly(ctx: Context, images: list, options: dict, free: frozenset = frozenset(),
                   full_size: dict | None = None, placed_by_icp: bool = False) -> dict:
    """The confirmed images adjusted together (image_poses.adjust_jointly) with the SfM's feature
    tracks between them: its database's verified matches, there even where it made no model; the
    intrinsics of the cameras the user did not fix (`free`) with them. Where the ICP placed the
    model and the photos confirmed it, the SfM's points on the scan are stronger evidence than the
    photos' correspondences with its renders (on the small scene, drone photos 15 m away at 640 px,
    a pixel is 3 cm there: adjusted with its intrinsics fixed, the cameras were 14 mm from the truth,
    median, against 12 mm, and 62 mm at worst against 28): there only the images of the cameras whose
    intrinsics the scan contradicts take it (image_poses.MIN_INTRINSICS_GAIN; the large preset's,
    0.1-0.5 % off: its images 85 -> 18 mm from the truth, median)."""
    database = ctx.read("sfm") / "database.db"
    if not ctx.section["joint_adjustment"]:
        return {"skipped": "register_lidar.joint_adjustment: false"}
    if placed_by_icp and not free:
        return {"skipped": "the ICP placed the model and the photos confirm it"}
    if not database.is_file():
        return {"skipped": f"no {database}"}
    adjustment = image_poses.adjust_jointly(images, database, options["pnp_max_error_px"], free,
                                            only_free=placed_by_icp)
    by_name = {p.name: p for p in images}
    for name, camera in adjustment.pop("cameras", {}).items():
        full = (full_size or {}).get(name, camera)
        by_name[name].refined_camera = camera.rescaled(full.width, full.height).to_dict()
    if adjustment.get("intrinsics_refined"):
        log.info(f"intrinsics refined against the scan: {', '.join(adjustment['intrinsics_refined'])}")
    for camera, why in adjustment.get("intrinsics_kept", {}).items():
        log.warning(f"the intrinsics of {camera} kept as the SfM gave them: {why}")
    if "taken" in adjustment:
        log.info(f"{adjustment['images']} confirmed images adjusted together ({adjustment['tracks']} feature tracks "
                 f"between them): {adjustment['taken']} take the adjusted pose"
                 + (f", moved {adjustment['moved_m_median'] * 1000:.1f} mm, {adjustment['moved_deg_median']:.3f} deg "
                    f"median; held-out correspondences {adjustment['unadjusted_error_px_median']:.2f} -> "
                    f"{adjustment['held_out_error_px_median']:.2f} px" if adjustment["taken"] else ""))
    return adjustment


def log_image_poses(summary: dict) -> None:
    log.info(f"{summary['confirmed']} of {summary['images']} images confirmed against the scan on their own, "
             f"{summary['posed_from_the_scan']} of them better posed by it than by the similarity"
             + (f" (those moved {summary['moved_m_median'] * 1000:.1f} mm, {summary['moved_deg_median']:.3f} deg "
                "median)" if summary["posed_from_the_scan"] else "")
             + (f"; held-out correspondences {summary['held_out_error_px_median']:.2f} px median"
                if summary["confirmed"] else ""))
    if summary["sfm_contradicted"]:
        log.warning(f"the scan contradicts the SfM model: {summary['posed_from_the_scan']} of {summary['confirmed']} "
                    f"confirmed images are posed clearly better by it ({summary['moved_m_median'] * 1000:.0f} mm, "
                    f"{summary['moved_deg_median']:.2f} deg median from where the model puts them); their poses "
                    "against the scan replace the model's")
    unconfirmed = {**summary["unconfirmed"], **summary["without_evidence"]}
    photos = sorted(name for name in unconfirmed if not name.startswith("videos/"))
    if photos:
        names = ", ".join(photos[:5]) + (f" and {len(photos) - 5} more" if len(photos) > 5 else "")
        log.warning(f"{len(photos)} photos not confirmed against the scan get no ground truth: {names} "
                    "(registration/image_poses.json says why)")
    if len(unconfirmed) > len(photos):
        log.info(f"{len(unconfirmed) - len(photos)} video frames of the SfM not confirmed against the scan: their "
                 "videos follow the confirmed frames")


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


def run_without_model(ctx: Context, models: dict) -> None:
    """The SfM made no model: each photo posed against the scan on its own, from candidate views
    where the scanner stood, then from where the photos confirmed stand (rdc.geometry.scan_views).
    The images' poses are in the scan's frame: the similarity is the identity."""
    section, options = ctx.section, image_poses.image_options(ctx.section)
    cloud, scan = scan_to_pose_alone(ctx, f"sfm: {models['failed']}")
    cameras = {n: c for n, c in models["not_registered_cameras"].items() if n.startswith("pictures/")}
    known = {n: CameraModel.from_dict(c) for n, c in cameras.items() if c["known"]}
    images = {n: image_poses.not_posed(n, "its intrinsics are unknown: give its group a camera.yaml", 0, "no evidence")
              for n in cameras if n not in known}
    scanner = scan_views.scanner_views(cloud.xyz, cloud.sensor)
    log.info(f"no model to start from: {len(known)} photos posed against {len(scanner)} views of the scan from where "
             "the scanner stood")
    posed, tried = pose_from_scanner_then_confirmed(ctx, scan, known, scanner, options)
    images.update(posed)
    ordered = [images[n] for n in sorted(images)]
    adjustment = adjust_jointly(ctx, ordered, options)
    summary = image_poses.summary(ordered)
    verdict = image_poses.verdict_of_images(summary, options)
    report = {"method": "photos against the scan (no SfM model)", "georegistered": False,
              "sfm_failed": models["failed"], "scale": 1.0, "images": summary, "joint_adjustment": adjustment,
              "verdict": verdict,
              "views": {"scanner": len(scanner)}, "tried": tried}
    out = ctx.output("registration", directory=True)
    np.savetxt(out / "lidar_from_model.txt", np.eye(4), fmt="%.12g")
    write_image_poses(out, ordered, np.eye(4), {n: c.to_dict() for n, c in known.items()})
    write_image_overlays(out / "overlays", ctx.workspace.root, ordered, scan, known, {})
    (out / "report.json").write_text(json.dumps(report, indent=2, default=json_default))
    log.info(f"{summary['confirmed']} of {len(ordered)} photos posed against the scan on their own and confirmed"
             + (f", held-out correspondences {summary['held_out_error_px_median']:.2f} px median"
                if summary["confirmed"] else ""))
    unconfirmed = sorted({**summary["unconfirmed"], **summary["without_evidence"]})
    if unconfirmed:
        log.warning(f"{len(unconfirmed)} photos not confirmed against the scan get no ground truth: "
                    f"{', '.join(unconfirmed[:5])}{' and more' if len(unconfirmed) > 5 else ''} "
                    "(registration/image_poses.json says why)")
    if verdict["status"] != "strong" and not section["accept_weak"]:
        rejected = ctx.workspace.root / REJECTED
        remove_path(rejected)
        shutil.copytree(out, rejected)
        raise UserError(f"register_lidar: {verdict['reasons'][0]}, the SfM having made no model. See "
                        f"{rejected}/overlays and image_poses.json; add photos, give camera.yaml, or "
                        "register_lidar.accept_weak: true to keep the photos confirmed")
    remove_path(ctx.workspace.root / REJECTED)
    ctx.report.update({"method": report["method"], "scale": 1.0, "verdict": verdict["status"],
                       "photos_confirmed": summary["confirmed"], "median_error_px": summary["held_out_error_px_median"],
                       "residual_median_m": None})


def scan_to_pose_alone(ctx: Context, failure: str) -> tuple:
    """(cloud, (xyz, appearance, spacing)) of a scan the photos can be posed against with no model:
    one with colour or intensity that says where the scanner stood."""
    cloud = read_point_cloud(ctx.read("lidar") / "cloud.ply")
    appearance = scan_appearance(cloud)
    if appearance is None:
        raise UserError(f"{failure}, and the scan has neither colour nor intensity to pose the photos against: "
                        "add photos that overlap more, or give a coloured scan")
    if cloud.sensor is None or not np.isfinite(cloud.sensor).all(axis=1).any():
        raise UserError(f"{failure}, and the scan does not say where the scanner stood (sensor_x/y/z, a trajectory "
                        "or prepare_lidar.sensor_positions): there is no view of it to pose the photos from")
    spacing = json.loads((ctx.read("lidar") / "summary.json").read_text())["median_spacing_m"]
    return cloud, (cloud.xyz, appearance, spacing)


def pose_from_scanner_then_confirmed(ctx: Context, scan: tuple, cameras: dict, scanner: list,
                                     options: dict) -> tuple[dict, dict]:
    """pose_from_views from the scanner's views, then, for the photos not confirmed, from the views
    of those confirmed (a photo keeps its second pose where confirmed, or where the first had no
    evidence)."""
    posed, tried = pose_from_views(ctx, scan, cameras, scanner, options)
    anchors = [(np.asarray(p.cam_from_lidar), n) for n, p in sorted(posed.items()) if p.status == "confirmed"]
    retry = {n: cameras[n] for n, p in posed.items() if p.status != "confirmed"}
    if retry and anchors:
        log.info(f"{len(retry)} photos not confirmed: posed again from the views of the {len(anchors)} confirmed")
        again, tried_again = pose_from_views(ctx, scan, retry, anchors, options)
        for name, pose in again.items():
            tried[name] = [tried[name], tried_again[name]]
            if pose.status == "confirmed" or posed[name].status == "no evidence":
                posed[name] = pose
    return posed, tried


def similarity_from_scanner_views(ctx: Context, photos: dict, scan: tuple | None, sensor: np.ndarray | None,
                                  options: dict) -> np.ndarray | None:
    """lidar_from_model from the check photos posed against the scan on their own from where the
    scanner stood, which owes nothing to the SfM cloud's geometry: what a failed global search
    falls back on (None: too few photos confirmed)."""
    views = scan_views.scanner_views(scan[0], sensor) if scan is not None else []
    if not views or not photos:
        return None
    log.warning(f"the global search found no registration: posing {len(photos)} photos against {len(views)} views of "
                "the scan from where the scanner stood")
    posed, _ = pose_from_views(ctx, scan, {name: photo.camera for name, photo in photos.items()}, views, options,
                               photos)
    confirmed = sorted(name for name, pose in posed.items() if pose.status == "confirmed")
    log.info(f"{len(confirmed)} of {len(photos)} photos confirmed against the scan from those views")
    if len(confirmed) < max(3, options["min_photos"]):
        return None
    sim = its.similarity_between_poses([photos[n].cam_from_model for n in confirmed],
                                       [np.asarray(posed[n].cam_from_lidar) for n in confirmed])
    return None if sim is None else sim.matrix()


MAX_ANCHOR_VIEWS = 12  # views at confirmed images' poses that a left-out photo is matched against


def pose_left_out(ctx: Context, scan: tuple, sensor: np.ndarray | None, images: list, cameras: dict,
                  options: dict) -> list[image_poses.ImagePose]:
    """The photos the SfM left out, posed against the scan on their own from views where the
    confirmed images stand (spread over them) and where the scanner stood."""
    confirmed = [(np.asarray(p.cam_from_lidar), p.name) for p in images if p.status == "confirmed"]
    views = [confirmed[i] for i in np.unique(np.linspace(0, len(confirmed) - 1, min(MAX_ANCHOR_VIEWS, len(confirmed)))
                                             .astype(int))] if confirmed else []
    views += scan_views.scanner_views(scan[0], sensor)
    if not views:
        reason = "left out by the SfM, and no view of the scan to pose it from"
        return [image_poses.not_posed(n, reason, 0, "no evidence") for n in sorted(cameras)]
    log.info(f"{len(cameras)} photos left out by the SfM: posed against {len(views)} views of the scan")
    posed, _ = pose_from_views(ctx, scan, cameras, views, options)
    return [posed[n] for n in sorted(posed)]


def pose_from_views(ctx: Context, scan: tuple, cameras: dict, poses: list, options: dict,
                    photos: dict | None = None) -> tuple[dict, dict]:
    """({name: ImagePose}, {name: what was tried}) of the photos posed from candidate views at
    `poses` ([(cam_from_lidar, source)]), the views rendered once per camera; `photos` those
    already loaded with their features (the registration's check)."""
    posed, tried = {}, {}
    for camera in sorted(set(cameras.values()), key=str):
        names = sorted(n for n, c in cameras.items() if c == camera)
        views = scan_views.render_views(scan, camera, poses, ctx.progress)
        units = [(ctx.workspace.root / name, name, camera, options, (photos or {}).get(name)) for name in names]
        setup = Setup(scan_views.views_state, (scan, views))
        results = ctx.executor.map(scan_views.pose_photo_unit, units, setup, ctx.section["image_workers"], ordered=True)
        for name, (pose, attempt) in zip(names, ctx.progress(results, "photos posed from the views", total=len(units),
                                                             unit="photo")):
            posed[name], tried[name] = pose, attempt
    return posed, tried


STEP = Step(
    name="register_lidar",
    doc="register the reconstruction to the point cloud (ICP with scale; global search without GPS)",
    run=run,
    config_keys=("register_lidar", "lidar"),
    config_files=("register_lidar.manual_matrix",),
    reads=("georegistered", "lidar", "sfm"),
    optional_reads=(("trajectories", "register_lidar.pose_weak_frames"),),
    partial_reads=(("trajectories", interpolated_frames_digest),),
    writes=("registration",),
)
