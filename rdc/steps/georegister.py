"""georegister: bring the reconstruction into the local geo frame (projected CRS minus centroid).

A robust Sim3 between the registered frames' camera centres and their GPS positions (pycolmap's
alignment to locations, RANSAC). Without usable GPS the model keeps its own frame and scale, and
`report.json` says so (`georegistered: false`), so that register_lidar starts a global search.

Writes `georegistered/`: model/ (COLMAP), geo_from_sfm.txt (4x4 similarity), report.json.
"""

from __future__ import annotations

import json
import logging

import numpy as np
import pandas as pd
import pycolmap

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


def run(ctx: Context) -> None:
    section = ctx.section
    reconstruction = pycolmap.Reconstruction(str(ctx.read("sfm") / "model"))
    metadata = read_tables(ctx.workspace.root)
    names, locations = gps_of_registered(reconstruction, metadata)
    report = {"georegistered": False, "images_with_gps": len(names)}
    sim = None
    if len(names) >= section["min_common_images"]:
        sim = align(reconstruction, names, locations, section)
    if sim is not None:
        centers = np.array([reconstruction.find_image_with_name(n).projection_center() for n in names])
        residual = np.linalg.norm(sim.apply(centers) - locations, axis=1)
        inliers = residual <= section["max_error_m"]
        report.update(scale=sim.scale, inliers=int(inliers.sum()),
                      residual_median_m=float(np.median(residual)), residual_max_m=float(residual.max()),
                      inlier_residual_rms_m=float(np.sqrt(np.mean(residual[inliers] ** 2))))
        if inliers.mean() < section["min_inlier_ratio"]:
            log.warning(f"GPS too noisy to georegister: {inliers.sum()}/{len(names)} inliers within "
                        f"{section['max_error_m']} m (median residual {np.median(residual):.2f} m); "
                        "the model keeps its own frame and scale")
            sim = None
    elif len(names) < section["min_common_images"]:
        log.warning(f"{len(names)} registered frames have GPS (need {section['min_common_images']}): "
                    "the model keeps its own frame and scale; register_lidar will search globally")
    else:
        log.warning("the GPS alignment failed: the model keeps its own frame and scale")
    if sim is None:
        sim = Sim3.identity()
    else:
        report["georegistered"] = True
        reconstruction.transform(pycolmap.Sim3d(sim.matrix()[:3, :4]))
        log.info(f"georegistered: scale {sim.scale:.4f}, {report['inliers']}/{len(names)} inliers, "
                 f"median residual {report['residual_median_m']:.2f} m")
    out = ctx.output("georegistered", directory=True)
    write_model(reconstruction, out / "model")
    np.savetxt(out / "geo_from_sfm.txt", sim.matrix(), fmt="%.12g")
    (out / "report.json").write_text(json.dumps(report, indent=2))
    ctx.report.update(report)


STEP = Step(
    name="georegister",
    doc="align the reconstruction to the frames' GPS positions (robust Sim3), when they have any",
    run=run,
    config_keys=("georegister",),
    reads=("sfm", "pictures", "videos"),
    partial_reads=(("videos", sampled_videos_digest),),
    writes=("georegistered",),
)
