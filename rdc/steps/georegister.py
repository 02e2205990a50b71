"""georegister: bring the reconstruction into the local geo frame (projected CRS minus centroid), in metres.

A robust Sim3 between the registered frames' camera centres and their GPS positions (pycolmap's
alignment to locations, RANSAC). Without usable GPS the model keeps its own frame and scale, and
`report.json` says so (`georegistered: false`), so that register_lidar starts a global search when
there is a scan. A `scale_reference` (a known length, rdc.geometry.scale_reference) then scales the
model about its cameras' centroid, so every later step sees metres. The step decides the run's metric
reference (rdc.units: scan, scale_reference, GPS or none) and warns when there is none.

Writes `georegistered/`: model/ (COLMAP), geo_from_sfm.txt (4x4 similarity), report.json,
metric_reference.json.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pandas as pd
import pycolmap

from rdc import units
from rdc.geometry import scale_reference
from rdc.geometry.sim3 import Sim3
from rdc.io.colmap import write_model
from rdc.io.metadata import read_tables, sampled_videos_digest
from rdc.step import Context, Step

log = logging.getLogger("rdc.georegister")


def gps_of_registered(reconstruction: pycolmap.Reconstruction, metadata: pd.DataFrame):
    located = metadata[metadata.location_valid.astype(bool)].set_index("image")
    names, locations = [], []
    for image_id in reconstruction.reg_image_ids():
        name = reconstruction.image(image_id).name
        if name in located.index:
            names.append(name)
            locations.append(located.loc[name, ["x", "y", "z"]].to_numpy(float))
    return names, np.array(locations).reshape(-1, 3)


def align(reconstruction, names, locations, section) -> Sim3 | None:
    options = pycolmap.RANSACOptions()
    options.max_error = section["max_error_m"]
    sim = pycolmap.align_reconstruction_to_locations(reconstruction, names, locations,
                                                     section["min_common_images"], options)
    if sim is None:
        return None
    matrix = np.asarray(sim.matrix())
    return Sim3.from_matrix(np.vstack([matrix, [0, 0, 0, 1]]))


def georegister_with_gps(reconstruction, names, locations, section, report, consequence: str) -> Sim3 | None:
    """The GPS similarity when the frames' GPS supports one (its figures into `report`), else None."""
    need = section["min_common_images"]
    sim = align(reconstruction, names, locations, section) if len(names) >= need else None
    if sim is not None:
        centers = np.array([reconstruction.find_image_with_name(n).projection_center() for n in names])
        residual = np.linalg.norm(sim.apply(centers) - locations, axis=1)
        inliers = residual <= section["max_error_m"]
        rms = float(np.sqrt(np.mean(residual[inliers] ** 2)))
        spread = float(np.sqrt((np.square(locations[inliers] - locations[inliers].mean(axis=0))).sum()))
        report.update(scale=sim.scale, inliers=int(inliers.sum()),
                      residual_median_m=float(np.median(residual)), residual_max_m=float(residual.max()),
                      inlier_residual_rms_m=rms, scale_relative_uncertainty=rms / max(spread, 1e-12))
        if inliers.mean() < section["min_inlier_ratio"]:
            log.warning(f"GPS too noisy to georegister: {inliers.sum()}/{len(names)} inliers within "
                        f"{section['max_error_m']} m (median residual {np.median(residual):.2f} m); {consequence}")
            return None
        return sim
    if len(names) >= need:
        log.warning(f"the GPS alignment failed: {consequence}")
    elif names:
        log.warning(f"{len(names)} registered frames have GPS (need {need}): {consequence}")
    else:
        log.info(f"no registered frame has GPS: {consequence}")
    return None


def without_gps(lidar: str, kind: str) -> str:
    """What happens to a model that GPS does not georegister, in this configuration."""
    if lidar != "none":
        return "the model keeps its own frame and scale; register_lidar will search the scan's frame and scale globally"
    if kind != "none":
        return f"the model keeps its own frame (lidar: none, the registration is the identity); scale_reference ({kind}) gives its scale"
    return "the model keeps its own frame and scale (lidar: none, the registration is the identity)"


def apply_scale_reference(reconstruction, sim: Sim3, section: dict, report: dict) -> Sim3:
    """Scale the (georegistered) model to the scale reference's metres about its cameras' centroid."""
    measured = scale_reference.measure(reconstruction, section, sim)
    if measured is None:
        return sim
    scaling = scale_reference.scale_about_centroid(reconstruction, measured["factor"])
    reconstruction.transform(pycolmap.Sim3d(scaling.matrix()[:3, :4]))
    if report["georegistered"]:
        measured["gps_scale_error"] = 1.0 / measured["factor"] - 1.0
    report["scale_reference"] = measured
    log.info(f"scale_reference ({measured['kind']}): {measured['distance_m']:g} m measured as "
             f"{measured['model_distance']:.4g} in the model, scaled by {measured['factor']:.5g} "
             f"(uncertainty {measured['relative_uncertainty']:.2%})"
             + (f"; the GPS scale was {measured['gps_scale_error']:+.2%} off it" if report["georegistered"] else ""))
    return scaling.compose(sim)


def announce(reference: dict, report: dict, config: dict) -> None:
    """Say once, at the step that decides it, what gives the run its unit (loudly when nothing does)."""
    kind = config["scale_reference"]["kind"]
    if reference["source"] == "none":
        need = config["georegister"]["min_common_images"]
        gps = (f"{report['images_with_gps']} registered frames have GPS, need {need}"
               if report["images_with_gps"] < need else "the GPS did not fit, see above")
        log.warning(units.no_reference_warning(f"no scan (lidar: none), no GPS georegistration ({gps}) and "
                                               "no scale_reference"))
    elif reference["source"] == "scan" and kind != "none":
        log.info("the scan sets the scale (register_lidar); dataset.yaml compares it with scale_reference's")
    else:
        log.info(f"metric reference: {reference['detail']}")


def warn_ignored(section: dict) -> None:
    given = [key for key in ("distance_m", "images", "point_a", "point_b") if section[key]]
    if section["kind"] == "none" and given:
        log.warning(f"scale_reference.kind is none: scale_reference.{given[0]} is ignored (set kind: baseline, "
                    "image_points or model_points)")


def run(ctx: Context) -> None:
    section, reference_section = ctx.section, ctx.config["scale_reference"]
    scale_reference.check_form(reference_section)
    warn_ignored(reference_section)
    reconstruction = pycolmap.Reconstruction(str(ctx.read("sfm") / "model"))
    metadata = read_tables(ctx.workspace.root)
    names, locations = gps_of_registered(reconstruction, metadata)
    report = {"georegistered": False, "images_with_gps": len(names)}
    sim = georegister_with_gps(reconstruction, names, locations, section, report,
                               without_gps(ctx.config["lidar"], reference_section["kind"]))
    if sim is None:
        sim = Sim3.identity()
    else:
        report["georegistered"] = True
        reconstruction.transform(pycolmap.Sim3d(sim.matrix()[:3, :4]))
        log.info(f"georegistered: scale {sim.scale:.4f}, {report['inliers']}/{len(names)} inliers, "
                 f"median residual {report['residual_median_m']:.2f} m")
    sim = apply_scale_reference(reconstruction, sim, reference_section, report)
    reference = units.metric_reference(report, ctx.config["lidar"])
    announce(reference, report, ctx.config)
    out = ctx.output("georegistered", directory=True)
    write_model(reconstruction, out / "model")
    np.savetxt(out / "geo_from_sfm.txt", sim.matrix(), fmt="%.12g")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    (out / units.FILE).write_text(json.dumps(reference, indent=2))
    ctx.report.update(report, units=reference["units"], scale_source=reference["source"])


STEP = Step(
    name="georegister",
    doc="align the reconstruction to the frames' GPS (robust Sim3) and to a scale_reference; decide the units",
    run=run,
    config_keys=("georegister", "scale_reference", "lidar"),
    reads=("sfm", "pictures", "videos"),
    partial_reads=(("videos", sampled_videos_digest),),
    writes=("georegistered",),
)
