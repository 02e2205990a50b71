"""sfm: the thorough reconstruction of the sampled frames (pycolmap, CPU).

One camera per photo group and per video (shared intrinsics); known intrinsics from the metadata as
priors or fixed. Writes `sfm/`: database.db, model/ (the largest model, COLMAP binary), models.json
(size of every model found), pairs.txt when pairs were chosen by rdc.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import pandas as pd
import pycolmap
from scipy.spatial import cKDTree

from rdc.errors import UserError
from rdc.geometry.camera import CameraModel
from rdc.io.cameras import intrinsics_fixed
from rdc.io.colmap import (CPU, CameraGroup, choose_peak_threshold, extract_registered, extraction_options,
                           match_pairs, register_in_order, verification_options, write_features, write_model)
from rdc.io.metadata import read_tables, sampled_videos_digest
from rdc.progress import sqlite_rows
from rdc.step import Context, Step
from rdc.workspace import remove_path

log = logging.getLogger("rdc.sfm")


def camera_for(rows: pd.DataFrame, default_model: str, known_intrinsics: str) -> dict:
    """{'model', 'params', 'known', 'fixed'} of a sequence: its camera.yaml or metadata intrinsics when
    known (a camera.yaml says fixed or prior itself, metadata follow sfm.known_intrinsics), else the
    config's model, started from the EXIF focal length where the photos have one (COLMAP reads it)."""
    known = rows[(rows.camera_model != "") & (rows.camera_params != "")]
    if len(known):
        params = ",".join(str(known.camera_params.iloc[0]).split())
        return {"model": known.camera_model.iloc[0], "params": params, "known": True,
                "fixed": intrinsics_fixed(rows, known_intrinsics)}
    return {"model": default_model, "params": "", "known": False, "fixed": False}


def mask_for(ctx: Context, sequence: str, is_video: bool) -> Path | None:
    """A user mask for a whole camera: Masks/Videos/<stem>.png or Masks/Pictures/<group>.png."""
    path = ctx.input("Masks") / ("Videos" if is_video else "Pictures") / f"{sequence}.png"
    return path if path.is_file() else None


def spatial_pairs(frames: pd.DataFrame, neighbours: int, sequential: int) -> list[tuple[str, str]]:
    """Each image with its nearest by GPS position and its neighbours in its own sequence."""
    pairs = set()
    located = frames[frames.location_valid.astype(bool)]
    if len(located) > 1:
        tree = cKDTree(located[["x", "y", "z"]].to_numpy(float))
        _, nearest = tree.query(located[["x", "y", "z"]].to_numpy(float), k=min(neighbours + 1, len(located)))
        names = located.image.to_numpy()
        for i, row in enumerate(nearest):
            pairs.update(tuple(sorted((names[i], names[j]))) for j in row if j != i)
    for _, rows in frames.groupby("sequence"):
        names = rows.sort_values("frame").image.to_numpy()
        for i in range(len(names)):
            pairs.update(tuple(sorted((names[i], names[j]))) for j in range(i + 1, min(i + 1 + sequential, len(names))))
    return sorted(pairs)


def choose_matcher(section: dict, frames: pd.DataFrame) -> str:
    if section["matcher"] != "auto":
        return section["matcher"]
    if len(frames) <= section["exhaustive_max_images"]:
        return "exhaustive"
    return "spatial" if frames.location_valid.astype(bool).mean() > 0.5 else "sequential"


def match(ctx: Context, database: Path, frames: pd.DataFrame, out: Path) -> str:
    section = ctx.section
    matcher = choose_matcher(section, frames)
    log.info(f"matching {len(frames)} images ({matcher})")
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, verification_options=verification_options(section["seed"]), device=CPU)
    elif matcher == "sequential":
        options = pycolmap.SequentialPairingOptions()
        options.overlap = section["sequential_overlap"]
        pycolmap.match_sequential(database, pairing_options=options,
                                  verification_options=verification_options(section["seed"]), device=CPU)
    elif matcher == "spatial":
        pairs = spatial_pairs(frames, section["spatial_neighbors"], section["sequential_overlap"])
        match_pairs(database, pairs, out / "pairs.txt", section["seed"])
    elif matcher == "vocab_tree":
        if not section["vocab_tree_path"] or not Path(section["vocab_tree_path"]).is_file():
            raise UserError("sfm.vocab_tree_path: give the vocabulary tree file for matcher vocab_tree")
        options = pycolmap.VocabTreePairingOptions()
        options.vocab_tree_path = section["vocab_tree_path"]
        pycolmap.match_vocabtree(database, pairing_options=options,
                                 verification_options=verification_options(section["seed"]), device=CPU)
    return matcher


def map_images(ctx: Context, database: Path, fixed_camera_ids: set[int], out: Path, relaxed: bool = False,
               on_image=None) -> dict:
    """The models COLMAP finds; `relaxed`: an initial pair with fewer inliers and a smaller
    triangulation angle (weakly textured scenes where the default initialization finds none)."""
    section = ctx.section
    models_dir = out / "models"
    remove_path(models_dir)
    models_dir.mkdir()
    if section["mapper"] == "global":
        options = pycolmap.GlobalPipelineOptions()
        options.random_seed, options.num_threads = section["seed"], 1  # reproducible, as below
        return pycolmap.global_mapping(database, ctx.workspace.root, models_dir, options)
    options = pycolmap.IncrementalPipelineOptions()
    options.min_model_size = min(section["min_model_size"], 3)
    options.random_seed = section["seed"]
    options.num_threads = 1  # Ceres sums under locks in thread order: one thread gives the same model every run
    if fixed_camera_ids:
        options.constant_cameras = set(fixed_camera_ids)  # pycolmap 4 takes a set, not a list
    if section["lean_mapping"]:
        lean(options)
    if relaxed:
        options.mapper.init_min_num_inliers = 30
        options.mapper.init_min_tri_angle = 4.0
        options.mapper.abs_pose_min_num_inliers = 15
        options.min_num_matches = 10
    return pycolmap.incremental_mapping(database, ctx.workspace.root, models_dir, options=options,
                                        next_image_callback=on_image)


def lean(options: pycolmap.IncrementalPipelineOptions) -> None:
    """Fewer bundle adjustments while the model grows: the mapper's one thread is most of what stays
    sequential. Measured on the same databases (mapping alone, one thread): the indoor preset's 59
    images 25.3 -> 9.4 s, the small scene's 60 23.2 -> 14.1 s, the cameras as far from the truth after
    a similarity (2.9 -> 2.9 mm, 15.1 -> 15.3 mm median; 0.127 -> 0.128 deg, 0.098 -> 0.098)."""
    options.ba_global_frames_ratio = options.ba_global_points_ratio = 1.3  # COLMAP: 1.1
    options.ba_local_max_refinements = 1  # COLMAP: 2
    options.ba_global_max_refinements = 2  # COLMAP: 5
    options.mapper.ba_global_ignore_redundant_points3D = True


def _largest_sizes(models: dict) -> list[tuple[int, int]]:
    return sorted(((int(i), rec.num_reg_images()) for i, rec in models.items()), key=lambda x: -x[1])


def final_bundle_adjustment(reconstruction: pycolmap.Reconstruction, fixed_camera_ids: set[int],
                            refine_principal_point: bool) -> None:
    """A global bundle adjustment; cameras with fixed known intrinsics stay as given."""
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_principal_point = refine_principal_point
    options.print_summary = False
    options.ceres.solver_options.num_threads = 1  # reproducible (see map_images)
    config = pycolmap.BundleAdjustmentConfig()
    for image_id in reconstruction.reg_image_ids():
        config.add_image(image_id)
    for camera_id in fixed_camera_ids & set(reconstruction.cameras):
        config.set_constant_cam_intrinsics(camera_id)
    config.fix_gauge(pycolmap.BundleAdjustmentGauge.THREE_POINTS)
    pycolmap.create_default_bundle_adjuster(options, config, reconstruction).solve()


def camera_groups(ctx: Context, frames: pd.DataFrame, scratch: Path) -> tuple[dict[str, CameraGroup], list[str], dict]:
    """{sequence: CameraGroup} in the frames' order, the sequences whose intrinsics are fixed, and the
    features of the probe images where they are the extraction's own (no mask); each group's SIFT
    threshold from a few of its images (rdc.io.colmap.choose_peak_threshold)."""
    section, ws = ctx.section, ctx.workspace.root
    options = extraction_options(section["max_image_size"], section["max_num_features"])
    groups, fixed, probed = {}, [], {}
    for sequence, rows in frames.groupby("sequence", sort=False):
        camera = camera_for(rows, section["camera_model"], section["known_intrinsics"])
        features: dict = {}
        threshold, keypoints = choose_peak_threshold(ws, rows.image.tolist(), camera, options,
                                                     section["min_keypoints"], scratch, features=features)
        if threshold != options.sift.peak_threshold:
            log.info(f"{sequence}: weak texture ({keypoints} SIFT keypoints per image at the default "
                     f"threshold), extracting with peak threshold {threshold:.4g}")
        mask = mask_for(ctx, sequence, bool((rows.fps > 0).any()))
        groups[sequence] = CameraGroup(rows.image.tolist(), camera, threshold, mask)
        if mask is None:  # the probes' SIFT had no mask: with one, the extraction's differs
            probed.update(features)
        if camera["fixed"]:
            fixed.append(sequence)
    return groups, fixed, probed


def run(ctx: Context) -> None:
    section = ctx.section
    ws = ctx.workspace.root
    sampled = pd.read_csv(ctx.read("sampling") / "sampled.csv", dtype={"name": str, "sequence": str})
    metadata = read_tables(ws)
    frames = metadata.merge(sampled[["image"]], on="image")
    if len(frames) < 3:
        raise UserError(f"only {len(frames)} frames were sampled: the reconstruction needs at least 3")
    out = ctx.output("sfm", directory=True)
    database = out / "database.db"
    groups, fixed_groups, probed = camera_groups(ctx, frames, out)
    thresholds = {sequence: group.peak_threshold for sequence, group in groups.items()}
    # SIFT on every core, the database's ids in the groups' order: the same rows as one thread gives
    register_in_order(database, ws, list(groups.values()), section["max_num_features"])
    write_features(database, probed)  # the probes' SIFT is not done twice
    with ctx.watch("features", len(frames), lambda: sqlite_rows(database, "keypoints"), unit="image"):
        extract_registered(database, ws, list(groups.values()), section["max_image_size"],
                           section["max_num_features"], num_threads=-1)
    fixed = {_camera_id_of(database, groups[sequence].names[0]) for sequence in fixed_groups}
    pairs = len(frames) * (len(frames) - 1) // 2 if choose_matcher(section, frames) == "exhaustive" else None
    with ctx.watch("matching", pairs, lambda: sqlite_rows(database, "two_view_geometries"), unit="pair"):
        matcher = match(ctx, database, frames, out)
    with ctx.progress(None, "mapping", total=len(frames), unit="image") as bar:
        models = map_images(ctx, database, fixed, out, on_image=bar.update)
    sizes = _largest_sizes(models)
    relaxed = not sizes or sizes[0][1] < min(max(3, 0.8 * len(frames)), len(frames))
    if relaxed:
        log.info(f"the default initialization registered {sizes[0][1] if sizes else 0} of {len(frames)} "
                 "images: mapping again with a relaxed initialization")
        retry = map_images(ctx, database, fixed, out, relaxed=True)
        retry_sizes = _largest_sizes(retry)
        if retry_sizes and (not sizes or retry_sizes[0][1] > sizes[0][1]):
            models, sizes = retry, retry_sizes
        else:
            relaxed = False
    if not sizes or sizes[0][1] < min(section["min_model_size"], max(3, len(frames) // 2)):
        failure = (f"the reconstruction failed ({sizes[0][1] if sizes else 0} images registered of "
                   f"{len(frames)})")
        if ctx.config["lidar"] == "none" or not section["pose_against_scan"]:
            raise UserError(f"{failure}: the frames may not overlap; try more photos, matcher exhaustive, "
                            "or a larger sample_frames.total_frames")
        return write_without_model(ctx, out, database, frames, groups, failure, matcher, thresholds)
    best = models[sizes[0][0]]
    registered = best.num_reg_images()
    if registered < 0.5 * len(frames):
        log.warning(f"the largest model holds {registered} of {len(frames)} images (other models: "
                    f"{[s for _, s in sizes[1:]]}); the scene may be cut in parts: add photos that link them")
    if section["final_bundle_adjustment"]:
        final_bundle_adjustment(best, fixed, section["refine_principal_point"])
    write_model(best, out / "model")
    remove_path(out / "models")
    report = {"images": len(frames), "registered": registered, "matcher": matcher,
              "relaxed_initialization": relaxed, "fixed_cameras": sorted(fixed),
              "sift_peak_threshold": thresholds,
              "models": [s for _, s in sizes], "points3D": best.num_points3D(),
              "mean_reprojection_error_px": float(best.compute_mean_reprojection_error()),
              "not_registered": sorted(set(frames.image) - {best.image(i).name for i in best.reg_image_ids()})}
    report["not_registered_cameras"] = unregistered_cameras(database, report["not_registered"], groups)
    (out / "models.json").write_text(json.dumps(report, indent=2))
    ctx.report.update({k: v for k, v in report.items() if k not in ("not_registered", "not_registered_cameras")})
    log.info(f"sfm: {registered}/{len(frames)} images, {best.num_points3D()} points, "
             f"{report['mean_reprojection_error_px']:.2f} px")


def unregistered_cameras(database: Path, names: list[str], groups: dict[str, CameraGroup]) -> dict:
    """{image name: camera (CameraModel.to_dict) and whether its intrinsics are known} of the images
    the model left out: what register_lidar needs to pose them against the scan on their own."""
    known = {name: bool(group.camera["known"]) for group in groups.values() for name in group.names}
    db = pycolmap.Database.open(str(database))
    try:
        out = {}
        for name in names:
            camera = CameraModel.from_pycolmap(db.read_camera(db.read_image_with_name(name).camera_id))
            out[name] = {**camera.to_dict(), "known": known.get(name, False)}
        return out
    finally:
        db.close()


def write_without_model(ctx: Context, out: Path, database: Path, frames: pd.DataFrame, groups: dict,
                        failure: str, matcher: str, thresholds: dict) -> None:
    """An empty model and every image left out, with its camera: register_lidar then poses the
    photos against the scan on their own (sfm.pose_against_scan), where the scan carries colour."""
    write_model(pycolmap.Reconstruction(), out / "model")
    remove_path(out / "models")
    names = sorted(frames.image)
    report = {"images": len(frames), "registered": 0, "matcher": matcher, "failed": failure,
              "sift_peak_threshold": thresholds, "models": [], "points3D": 0, "not_registered": names,
              "not_registered_cameras": unregistered_cameras(database, names, groups)}
    (out / "models.json").write_text(json.dumps(report, indent=2))
    ctx.report.update({k: v for k, v in report.items() if k not in ("not_registered", "not_registered_cameras")})
    log.warning(f"{failure}: register_lidar will pose the photos against the scan on their own "
                "(sfm.pose_against_scan); the videos need a model and get no ground truth")


def _camera_id_of(database: Path, image_name: str) -> int:
    db = pycolmap.Database.open(str(database))
    try:
        return int(db.read_image_with_name(image_name).camera_id)
    finally:
        db.close()


STEP = Step(
    name="sfm",
    doc="structure from motion of the sampled frames (SIFT, matching, incremental or global mapping)",
    run=run,
    config_keys=("sfm", "lidar"),
    inputs=("Masks",),
    reads=("sampling", "pictures", "videos"),
    partial_reads=(("videos", sampled_videos_digest),),
    writes=("sfm",),
)
