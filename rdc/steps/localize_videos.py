"""localize_videos: every frame of every video localized against the geo-registered model.

Per video, linear in its number of frames and without global re-mapping:
1. its low-fps frames not yet in the model are added by continued mapping (COLMAP's incremental
   mapper registering and triangulating new images, the existing images fixed), each matched only
   with its low-fps neighbours and its nearest model images in time and space;
2. every other frame, in time order, is matched with a few registered neighbour frames (2D-3D from
   their points), and its pose estimated by RANSAC PnP + refinement; a localized frame passes its
   inlier 3D points on to the next frames. Only a sliding window of neighbours is kept in memory.

Every frame of a video is extracted at one SIFT peak threshold, chosen once per video from a few of
its low-fps frames by the SfM's weak-texture rule (rdc.io.colmap.choose_peak_threshold: COLMAP's
default, else a third, else a ninth of it).

Writes `localized/<video>/`: model/ (COLMAP: that video's camera and poses only), localization.csv
(frame, name, source, inliers), failed.txt (frames that could not be localized), report.json (frames,
localized, failed, sift_peak_threshold, probe_keypoints).
"""

from __future__ import annotations

import json
import logging
import shutil
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pycolmap

from rdc.config import section_hash
from rdc.errors import UserError
from rdc.geometry.camera import CameraModel
from rdc.geometry.refine import refine_camera, refine_pose
from rdc.io.cameras import intrinsics_fixed
from rdc.io.colmap import (CPU, DEFAULT_PEAK_THRESHOLD, cam_from_world, choose_peak_threshold, extract_camera_group,
                           extraction_options, match_pairs)
from rdc.io.colmap import poses_only_model, write_model
from rdc.io.metadata import read_table
from rdc.io.video import open_frames
from rdc.log import human, labelled
from rdc.progress import progress
from rdc.executor import Setup, seed_random_generators
from rdc.step import Context, Step, unit_key
from rdc.workspace import digest

log = logging.getLogger("rdc.localize_videos")
UNIT_VERSION = "sift-threshold-per-video"  # in each video's unit key: units made before it are redone


@dataclass
class Reference:
    """What a registered frame offers to its neighbours: keypoints with a known 3D point."""
    xy: np.ndarray  # (n, 2)
    descriptors: np.ndarray  # (n, 128) float32
    points3D: np.ndarray  # (n, 3)


class ObservationLog:
    """Each localized frame's 2D-3D inliers, on disk by chunk: memory does not grow with the video."""

    def __init__(self, folder: Path, chunk_frames: int, max_per_frame: int = 256):
        self.folder, self.chunk_frames, self.max_per_frame = folder, chunk_frames, max_per_frame
        self.folder.mkdir(parents=True, exist_ok=True)
        self.buffer: list = []
        self.chunks = 0
        self.rng = np.random.default_rng(0)

    def add(self, image_name: str, pose: np.ndarray, reference: Reference) -> None:
        keep = np.arange(len(reference.xy))
        if len(keep) > self.max_per_frame:
            keep = np.sort(self.rng.choice(keep, self.max_per_frame, replace=False))
        self.buffer.append((image_name, pose, reference.xy[keep], reference.points3D[keep]))
        if len(self.buffer) >= self.chunk_frames:
            self.flush()

    def add_arrays(self, image_name: str, pose: np.ndarray, xy: np.ndarray, xyz: np.ndarray) -> None:
        """An observation already sampled (read back from another log)."""
        self.buffer.append((image_name, pose, xy, xyz))
        if len(self.buffer) >= self.chunk_frames:
            self.flush()

    def flush(self) -> None:
        if not self.buffer:
            return
        names, poses, xys, xyzs = zip(*self.buffer)
        counts = np.array([len(x) for x in xys])
        np.savez(self.folder / f"chunk_{self.chunks:05d}.npz", names=np.array(names), poses=np.array(poses),
                 counts=counts, xy=np.concatenate(xys), xyz=np.concatenate(xyzs))
        self.chunks += 1
        self.buffer = []

    def __iter__(self):
        self.flush()
        for k in range(self.chunks):
            data = np.load(self.folder / f"chunk_{k:05d}.npz")
            splits = np.cumsum(data["counts"])[:-1]
            for name, pose, xy, xyz in zip(data["names"], data["poses"], np.split(data["xy"], splits),
                                           np.split(data["xyz"], splits)):
                yield str(name), pose, xy, xyz


def model_reference(reconstruction: pycolmap.Reconstruction, database: pycolmap.Database,
                    name: str) -> Reference:
    image = reconstruction.find_image_with_name(name)
    keypoints = database.read_keypoints(image.image_id)[:, :2]
    descriptors = database.read_descriptors(image.image_id).data.astype(np.float32)
    index, xyz = [], []
    for i, point2D in enumerate(image.points2D):
        if point2D.has_point3D():
            index.append(i)
            xyz.append(reconstruction.point3D(point2D.point3D_id).xyz)
    index = np.array(index, int)
    return Reference(keypoints[index], descriptors[index], np.array(xyz).reshape(-1, 3))


class FrameLocalizer:
    def __init__(self, camera: CameraModel, section: dict, sfm_section: dict,
                 peak_threshold: float = DEFAULT_PEAK_THRESHOLD):
        self.camera = camera.to_pycolmap()
        self.section = section
        self.extractor = pycolmap.FeatureExtractor.create(
            extraction_options(sfm_section["max_image_size"], sfm_section["max_num_features"], peak_threshold), CPU)
        self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self.estimation = pycolmap.AbsolutePoseEstimationOptions()
        self.estimation.ransac.max_error = section["pnp_max_error_px"]
        # Seeded per call: a frame's pose never depends on the process or thread that localized it
        self.estimation.ransac.random_seed = 0

    def features(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        keypoints, descriptors = self.extractor.extract_from_uint8_array(gray)
        xy = np.array([[k.x, k.y] for k in keypoints], float).reshape(-1, 2)
        return xy, descriptors.data.astype(np.float32)

    def correspondences(self, descriptors: np.ndarray, references: list[Reference]):
        """(frame keypoint index, 3D point) pairs from ratio-tested matches, one per keypoint."""
        seen, index, xyz = set(), [], []
        for ref in references:
            if len(ref.descriptors) < 2 or len(descriptors) < 2:
                continue
            for pair in self.matcher.knnMatch(descriptors, ref.descriptors, k=2):
                if len(pair) == 2 and pair[0].distance < self.section["ratio_test"] * pair[1].distance:
                    if pair[0].queryIdx not in seen:
                        seen.add(pair[0].queryIdx)
                        index.append(pair[0].queryIdx)
                        xyz.append(ref.points3D[pair[0].trainIdx])
        return np.array(index, int), np.array(xyz).reshape(-1, 3)

    def localize(self, gray: np.ndarray, references: list[Reference]):
        """(3x4 cam_from_world, inliers, Reference of this frame) or None."""
        xy, descriptors = self.features(gray)
        index, xyz = self.correspondences(descriptors, references)
        if len(index) < self.section["min_inliers"]:
            return None
        result = pycolmap.estimate_and_refine_absolute_pose(xy[index], xyz, self.camera, self.estimation)
        if result is None or result["num_inliers"] < self.section["min_inliers"]:
            return None
        inliers = np.asarray(result["inlier_mask"], bool)
        pose = np.asarray(result["cam_from_world"].matrix())
        keep = index[inliers]
        return pose, int(inliers.sum()), Reference(xy[keep], descriptors[keep], xyz[inliers])


def register_lowfps(database_path: Path, reconstruction: pycolmap.Reconstruction, new_names: list[str]) -> set:
    """Continued mapping: register and triangulate new images, the existing ones untouched."""
    database = pycolmap.Database.open(str(database_path))
    cache = pycolmap.DatabaseCache.create(database, pycolmap.DatabaseCacheOptions())
    mapper = pycolmap.IncrementalMapper(cache)  # `cache` must outlive the mapper's use
    mapper.begin_reconstruction(reconstruction)
    options, triangulation = pycolmap.IncrementalMapperOptions(), pycolmap.IncrementalTriangulatorOptions()
    registered, pending = set(), list(new_names)
    for _ in range(3):  # frames far from the model may register once their neighbours have
        still = []
        for name in pending:
            image = reconstruction.find_image_with_name(name)
            if image is None:  # no verified match at all: the database cache leaves it out
                continue
            image_id = image.image_id
            if mapper.register_next_image(options, image_id):
                mapper.triangulate_image(triangulation, image_id)
                registered.add(name)
            else:
                still.append(name)
        if len(still) == len(pending):
            break
        pending = still
    mapper.end_reconstruction(False)
    database.close()
    return registered


def lowfps_pairs(new: pd.DataFrame, in_model: pd.DataFrame, model_centers: dict, neighbours: int,
                 georegistered: bool) -> list[tuple[str, str]]:
    pairs = set()
    names = new.image.tolist()
    for i, name in enumerate(names):
        pairs.update((name, other) for other in names[i + 1:i + 3])
        if len(in_model):
            nearest = in_model.iloc[np.argsort(np.abs(in_model.frame.to_numpy() - new.frame.iloc[i]))[:neighbours]]
            pairs.update((name, other) for other in nearest.image)
    if georegistered and model_centers:
        model_names = list(model_centers)
        centers = np.array([model_centers[n] for n in model_names])
        for _, row in new[new.location_valid.astype(bool)].iterrows():
            distance = np.linalg.norm(centers - row[["x", "y", "z"]].to_numpy(float), axis=1)
            pairs.update((row.image, model_names[j]) for j in np.argsort(distance)[:neighbours])
    return sorted({tuple(sorted(p)) for p in pairs if p[0] != p[1]})


def video_peak_threshold(ws: Path, lowfps: pd.DataFrame, sfm: dict, scratch: Path) -> tuple[float, int]:
    """The SfM's weak-texture rule (rdc.io.colmap.choose_peak_threshold) on a few of the video's
    low-fps frames: (SIFT peak threshold for all its frames, median keypoints at the default)."""
    options = extraction_options(sfm["max_image_size"], sfm["max_num_features"])
    threshold, keypoints = choose_peak_threshold(ws, lowfps.sort_values("frame").image.tolist(),
                                                 {"model": sfm["camera_model"]}, options, sfm["min_keypoints"],
                                                 scratch)
    return threshold, keypoints


def localize_video(ctx: Context, table: pd.DataFrame, reconstruction: pycolmap.Reconstruction,
                   database_path: Path, georegistered: bool, out: Path) -> dict:
    section, ws = ctx.section, ctx.workspace.root
    video = table.sequence.iloc[0]
    seed_random_generators()  # the continued mapping's RANSACs, whatever ran before in this process
    names_in_model = {reconstruction.image(i).name for i in reconstruction.reg_image_ids()}
    in_model = table[table.image.isin(names_in_model)]
    lowfps_new = table[table.lowfps.astype(bool) & ~table.image.isin(names_in_model)]
    _ensure_frames(ws, table[table.lowfps.astype(bool)], video)
    camera_id = reconstruction.find_image_with_name(in_model.image.iloc[0]).camera_id if len(in_model) else -1
    sfm = ctx.config["sfm"]
    sift = {"sift_peak_threshold": DEFAULT_PEAK_THRESHOLD, "probe_keypoints": None}
    if table.lowfps.astype(bool).any():
        threshold, keypoints = video_peak_threshold(ws, table[table.lowfps.astype(bool)], sfm, out)
        sift = {"sift_peak_threshold": threshold, "probe_keypoints": keypoints}
        if threshold != DEFAULT_PEAK_THRESHOLD:
            log.info(f"{video}: weak texture ({keypoints} SIFT keypoints per frame at the default threshold), "
                     f"extracting with peak threshold {threshold:.4g}")
    if len(lowfps_new):
        extract_camera_group(database_path, ws, lowfps_new.image.tolist(), {"model": sfm["camera_model"]},
                             extraction_options(sfm["max_image_size"], sfm["max_num_features"],
                                                sift["sift_peak_threshold"]),
                             existing_camera_id=camera_id)
        centers = {reconstruction.image(i).name: reconstruction.image(i).projection_center()
                   for i in reconstruction.reg_image_ids()}
        pairs = lowfps_pairs(lowfps_new, in_model, centers, section["model_neighbors"], georegistered)
        match_pairs(database_path, pairs, out / f"pairs_{video}.txt")
        register_lowfps(database_path, reconstruction, lowfps_new.image.tolist())
    registered = {reconstruction.image(i).name: reconstruction.image(i) for i in reconstruction.reg_image_ids()
                  if reconstruction.image(i).name in set(table.image)}
    if not registered:
        log.warning(f"{video}: no frame could be registered to the model; the video is skipped")
        return {"video": video, "poses": {}, "camera": None, "rows": [], **sift}
    camera = CameraModel.from_pycolmap(next(iter(registered.values())).camera)
    poses = {name: cam_from_world(image) for name, image in registered.items()}
    rows = [{"frame": int(f), "name": n, "source": "model" if img in names_in_model else "lowfps", "inliers": -1}
            for f, n, img in table[table.image.isin(poses)][["frame", "name", "image"]].itertuples(index=False)]
    observations = ObservationLog(out / "work" / video, int(table.groupby("chunk").size().max()))
    rows += sequential_pass(ctx, table, reconstruction, database_path, camera, poses, observations,
                            ctx.resume_dir() / video, sift["sift_peak_threshold"])
    if section["refine_intrinsics"] and not intrinsics_fixed(table, ctx.config["sfm"]["known_intrinsics"]):
        camera = refine_video_camera(camera, observations, poses, section)
    shutil.rmtree(out / "work" / video)
    return {"video": video, "poses": poses, "camera": camera, "rows": rows, **sift}


def refine_video_camera(camera: CameraModel, observations: ObservationLog, poses: dict, section: dict):
    """The video's intrinsics from an even spread of its localized frames (the model's points held
    fixed), then every frame's pose refined with them: one consistent camera for the whole video."""
    total = len(poses)
    step = max(1, int(np.ceil(total / section["intrinsics_frames"])))
    sample = [(pose, xy, xyz) for k, (_, pose, xy, xyz) in enumerate(observations) if k % step == 0]
    if len(sample) < 5:
        return camera
    refined, _ = refine_camera(camera, sample, section["refine_principal_point"])
    colmap_camera = refined.to_pycolmap()
    for name, pose, xy, xyz in observations:
        poses[name] = refine_pose(colmap_camera, pose, xy, xyz)
    changes = (f"{human(before, 6)} -> {human(after, 6)}" for before, after in zip(camera.params, refined.params))
    log.info(f"camera refined on {len(sample)} frames ({refined.model}): "
             f"{labelled(colmap_camera.params_info.split(', '), changes)}")
    return refined


def sequential_pass(ctx, table, reconstruction, database_path, camera, poses, observations, work: Path,
                    peak_threshold: float = DEFAULT_PEAK_THRESHOLD) -> list[dict]:
    """Localize the frames not registered yet, in time order, against nearby registered frames: each
    chunk of the video (prepare_videos' `chunk`) an executor's unit, starting from the anchors alone.
    A chunk's result is kept in `work` as it completes: an interrupted run resumes at the others."""
    anchors = table[table.image.isin(poses)].sort_values("frame")
    database = pycolmap.Database.open(str(database_path))
    for anchor in anchors.image:
        observations.add(anchor, poses[anchor], model_reference(reconstruction, database, anchor))
    database.close()
    todo = table[~table.image.isin(poses)].sort_values("frame")
    if todo.empty:
        return []
    model_dir = work / "model"
    shutil.rmtree(model_dir, ignore_errors=True)
    write_model(reconstruction, model_dir)  # with this video's low-fps frames: what every chunk reads
    units = [ChunkUnit(work / f"chunk_{chunk:05d}", rows[["frame", "name", "image"]], str(ctx.workspace.root), camera,
                       anchors.frame.to_numpy(), anchors.image.to_numpy(), ctx.section, ctx.config["sfm"],
                       peak_threshold)
             for chunk, rows in todo.groupby("chunk")]
    setup = Setup(open_model, (str(model_dir), str(database_path)))  # its own token: never a stale model
    pending = [u for u in units if not (u.folder / "rows.csv").is_file()]
    if len(pending) < len(units):
        log.info(f"{table.sequence.iloc[0]}: {len(units) - len(pending)} of {len(units)} chunks kept from an "
                 "earlier run")
    done = ctx.executor.map(localize_chunk, pending, setup, ctx.section["workers"])
    for _ in ctx.progress(done, f"localizing {table.sequence.iloc[0]}", total=len(pending), unit="chunk"):
        pass
    rows = []
    for unit in units:  # in time order, whatever order they completed in
        chunk_rows = pd.read_csv(unit.folder / "rows.csv", dtype={"name": str})
        chunk_log = ObservationLog(unit.folder / "observations", 1 << 30)
        chunk_log.chunks = len(list((unit.folder / "observations").glob("chunk_*.npz")))
        for name, pose, xy, xyz in chunk_log:
            poses[name] = pose
            observations.add_arrays(name, pose, xy, xyz)
        rows += chunk_rows.to_dict("records")
    return rows


@dataclass(frozen=True)
class ChunkUnit:
    """One chunk of a video to localize: its frames, the video's anchors and the options."""
    folder: Path
    rows: pd.DataFrame  # frame, name, image of the frames to localize, in time order
    workspace: str
    camera: CameraModel
    anchor_frames: np.ndarray
    anchor_images: np.ndarray
    section: dict
    sfm_section: dict
    peak_threshold: float = DEFAULT_PEAK_THRESHOLD  # the video's SIFT threshold (video_peak_threshold)


def open_model(model_dir: str, database_path: str):
    """A worker's setup: the model with the video's low-fps frames, and the features' database."""
    return pycolmap.Reconstruction(model_dir), pycolmap.Database.open(database_path)


def localize_chunk(state, unit: ChunkUnit) -> int:
    """Localize a chunk's frames in time order (an executor's unit); writes rows.csv last (done)."""
    reconstruction, database = state
    section = unit.section
    localizer = FrameLocalizer(unit.camera, section, unit.sfm_section, unit.peak_threshold)
    cache: OrderedDict[str, Reference] = OrderedDict()
    partial = unit.folder.with_name(f".{unit.folder.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    observations = ObservationLog(partial / "observations", 1000)
    reader = _frame_source(Path(unit.workspace), unit.rows)
    rows, last = [], None
    frames = progress(unit.rows.itertuples(index=False), f"localize_videos: {unit.folder.parent.name} "
                      f"{unit.folder.name}", total=len(unit.rows), unit="frame", logger="rdc.localize_videos")
    for frame, name, image_name in frames:
        gray = reader(int(frame), image_name)
        result = None
        if gray is not None:
            position = np.searchsorted(unit.anchor_frames, frame)
            # The previous frame and the nearest anchor on each side; on failure, more anchors.
            for width in sorted({1, section["reference_frames"]}):
                picks = [unit.anchor_images[i] for i in range(position - width, position + width)
                         if 0 <= i < len(unit.anchor_images)]
                references = ([last] if last is not None else []) + [
                    _cached(cache, anchor, reconstruction, database, 4 * section["reference_frames"])
                    for anchor in picks]
                result = localizer.localize(gray, references)
                if result is not None:
                    break
        if result is None:
            rows.append({"frame": int(frame), "name": name, "source": "failed", "inliers": 0})
            last = None
            continue
        pose, inliers, reference = result
        observations.add(image_name, pose, reference)
        last = reference
        rows.append({"frame": int(frame), "name": name, "source": "sequential", "inliers": inliers})
    observations.flush()
    pd.DataFrame(rows, columns=["frame", "name", "source", "inliers"]).to_csv(partial / "rows.csv", index=False)
    shutil.rmtree(unit.folder, ignore_errors=True)
    partial.rename(unit.folder)
    return len(rows)


def _cached(cache: OrderedDict, anchor: str, reconstruction, database, size: int) -> Reference:
    if anchor not in cache:
        cache[anchor] = model_reference(reconstruction, database, anchor)
        while len(cache) > size:
            cache.popitem(last=False)
    cache.move_to_end(anchor)
    return cache[anchor]


def _frame_source(ws: Path, table: pd.DataFrame):
    """gray image by (frame, image path): the extracted jpg, else decoded from the video."""
    video_dir = ws / Path(table.image.iloc[0]).parent.parent
    state = {"reader": None}

    def read(frame: int, image_name: str):
        path = ws / image_name
        if path.is_file():
            return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        if state["reader"] is None:
            state["reader"] = open_frames(video_dir)  # from a seek to the chunk's first frame
        image = state["reader"].read(frame)
        return None if image is None else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)

    return read


def _ensure_frames(ws: Path, rows: pd.DataFrame, video: str) -> None:
    missing = [r for r in rows.itertuples() if not (ws / r.image).is_file()]
    if missing:
        raise UserError(f"{video}: {len(missing)} low-fps frames missing from the workspace (first: "
                        f"{missing[0].image}); rerun: rdc run --only prepare_videos")


def run(ctx: Context) -> None:
    georegistered_dir = ctx.read("georegistered")
    reconstruction = pycolmap.Reconstruction(str(georegistered_dir / "model"))
    georegistered = json.loads((georegistered_dir / "report.json").read_text())["georegistered"]
    out = ctx.output("localized", directory=True)
    database_path = out / "database.db"
    shutil.copy(ctx.read("sfm") / "database.db", database_path)
    report = {}
    model_run = (ctx.workspace.read_manifest("georegister") or {}).get("run_id")
    section_key = section_hash(ctx.config, ("localize_videos", "sfm"))
    for metadata_path in sorted(ctx.read("videos").glob("*/metadata.csv")):
        table = read_table(metadata_path)
        video = table.sequence.iloc[0]
        if table.no_groundtruth.astype(bool).all():
            continue
        if not reconstruction.num_reg_images():
            log.warning(f"{video}: the SfM made no model to localize it against: its frames get no ground truth")
            report[video] = {"frames": len(table), "localized": 0, "failed": len(table), "no_model": True}
            continue
        key = unit_key(digest(metadata_path), model_run, section_key, UNIT_VERSION)
        if ctx.reuse("localized", video, key):  # localized against this same model before
            report[video] = {**json.loads((out / video / "report.json").read_text()), "reused": True}
            log.info(f"{video}: localized before against the same model, kept")
            continue
        result = localize_video(ctx, table, reconstruction, database_path, georegistered, out)
        video_dir = out / video
        video_dir.mkdir()
        ctx.mark("localized", video, key)
        rows = pd.DataFrame(result["rows"], columns=["frame", "name", "source", "inliers"]).sort_values("frame")
        rows.to_csv(video_dir / "localization.csv", index=False)
        failed = sorted(set(table.name) - set(rows[rows.source != "failed"].name))
        (video_dir / "failed.txt").write_text("".join(f"{n}\n" for n in failed))
        if result["camera"] is not None:
            write_model(poses_only_model(result["camera"], result["poses"]), video_dir / "model")
        report[video] = {"frames": len(table), "localized": len(table) - len(failed), "failed": len(failed),
                         "sift_peak_threshold": result["sift_peak_threshold"],
                         "probe_keypoints": result["probe_keypoints"]}
        (video_dir / "report.json").write_text(json.dumps(report[video], indent=2))
        level = logging.WARNING if failed else logging.INFO
        log.log(level, f"{video}: {len(table) - len(failed)}/{len(table)} frames localized"
                + (f", failed: {', '.join(failed[:5])}{'...' if len(failed) > 5 else ''}" if failed else ""))
    shutil.rmtree(out / "work", ignore_errors=True)
    if not ctx.section["keep_database"]:
        database_path.unlink()
        for pairs in out.glob("pairs_*.txt"):
            pairs.unlink()
    ctx.report["videos"] = report


STEP = Step(
    name="localize_videos",
    doc="localize every video frame against the model, linear in frames, without global re-mapping",
    run=run,
    config_keys=("localize_videos", "sfm"),
    reads=("georegistered", "sfm", "videos"),
    writes=("localized",),
)
