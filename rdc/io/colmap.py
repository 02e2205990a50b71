"""COLMAP databases and models through pycolmap: feature extraction per camera, pair matching,
models read and written, poses-only models."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from rdc.geometry.camera import CameraModel

log = logging.getLogger("rdc.io.colmap")
CPU = pycolmap.Device.cpu


DEFAULT_PEAK_THRESHOLD = pycolmap.FeatureExtractionOptions().sift.peak_threshold


def extraction_options(max_image_size: int, max_num_features: int, peak_threshold: float = DEFAULT_PEAK_THRESHOLD,
                       num_threads: int = 1) -> pycolmap.FeatureExtractionOptions:
    """SIFT options; one thread unless told: COLMAP writes a new image's row when its features are done,
    so with threads the database's image ids follow the finishing order (see extract_in_order)."""
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = num_threads
    options.max_image_size = max_image_size
    options.sift.max_num_features = max_num_features
    options.sift.peak_threshold = peak_threshold
    return options


def choose_peak_threshold(image_root: Path, names: list[str], camera: dict,
                          options: pycolmap.FeatureExtractionOptions, min_keypoints: int,
                          scratch: Path, probes: int = 3, features: dict | None = None) -> tuple[float, int]:
    """(SIFT peak threshold, median keypoints of the probe images at COLMAP's default): the default unless a few
    images of the group give fewer than `min_keypoints`, then a third of it, then a ninth (weakly
    textured rooms: 60-800 keypoints at the default, 2,400-3,800 at a ninth). `features`, when given,
    receives {image name: (keypoints, descriptors)} of the probes at the threshold returned."""
    probe = [names[i] for i in np.linspace(0, len(names) - 1, min(probes, len(names))).astype(int)]
    threshold, medians = options.sift.peak_threshold, []
    for attempt in range(3):
        database = scratch / f"probe_{attempt}.db"
        database.unlink(missing_ok=True)
        # every core: in a probe database the ids do not matter, each image's SIFT alone is deterministic
        trial = extraction_options(options.max_image_size, options.sift.max_num_features, threshold, num_threads=-1)
        extract_camera_group(database, image_root, probe, camera, trial)
        db = pycolmap.Database.open(str(database))
        images = db.read_all_images()
        medians.append(int(np.median([db.num_keypoints_for_image(im.image_id) for im in images])))
        chosen = medians[-1] >= min_keypoints or attempt == 2
        if chosen and features is not None:
            features.update({im.name: (db.read_keypoints(im.image_id), db.read_descriptors(im.image_id))
                             for im in images})
        db.close()
        database.unlink()
        if chosen:
            break
        threshold /= 3
    return threshold, medians[0]


def extract_camera_group(database: Path, image_root: Path, names: list[str], camera: dict,
                         options: pycolmap.FeatureExtractionOptions, camera_mask: Path | None = None,
                         existing_camera_id: int = -1) -> None:
    """SIFT for `names`, all sharing one camera (`camera`: model and optional params string)."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = camera["model"]
    if camera.get("params"):
        reader.camera_params = camera["params"]
    if camera_mask is not None:
        reader.camera_mask_path = str(camera_mask)
    if existing_camera_id >= 0:
        reader.existing_camera_id = existing_camera_id
    pycolmap.extract_features(database, image_root, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                              reader_options=reader, extraction_options=options, device=CPU)


@dataclass(frozen=True)
class CameraGroup:
    """Images sharing one camera, extracted with one SIFT peak threshold (and a camera mask)."""
    names: list[str]
    camera: dict  # model and optional params string
    peak_threshold: float = DEFAULT_PEAK_THRESHOLD
    mask: Path | None = None


REGISTER_IMAGE_SIZE = 160  # the first pass's thumbnails: decoding the image is all it costs


def register_in_order(database: Path, image_root: Path, groups: list[CameraGroup], max_num_features: int) -> None:
    """First of the two passes of extract_in_order: the groups' cameras, rigs, frames, pose priors and
    images written in the order given (one thread, SIFT on thumbnails, then those features cleared).
    Raises if the database held images already (its features would be cleared) or if an image is
    missing or out of order afterwards."""
    db = pycolmap.Database.open(str(database))
    held = db.num_images()
    db.close()
    if held:
        raise ValueError(f"{database}: holds {held} images already; register_in_order needs a new database")
    for group in groups:
        extract_camera_group(database, image_root, group.names, group.camera,
                             extraction_options(REGISTER_IMAGE_SIZE, max_num_features, group.peak_threshold),
                             group.mask)
    db = pycolmap.Database.open(str(database))
    try:
        by_id = [image.name for image in sorted(db.read_all_images(), key=lambda image: image.image_id)]
        db.clear_keypoints()
        db.clear_descriptors()
    finally:
        db.close()
    read = set(by_id)  # an unreadable image is left out, as by a one-thread extraction
    expected = [name for group in groups for name in group.names if name in read]
    if by_id != expected:
        raise RuntimeError(f"{database}: the images were registered as {len(by_id)} in another order or number "
                           f"than the {len(expected)} given (first: {expected[:1]})")


def write_features(database: Path, features: dict) -> None:
    """{image name: (keypoints, descriptors)} written for those registered images (an extraction then
    skips them: COLMAP leaves an image whose features exist as they are)."""
    db = pycolmap.Database.open(str(database))
    try:
        for name, (keypoints, descriptors) in features.items():
            image_id = db.read_image_with_name(name).image_id
            db.write_keypoints(image_id, keypoints)
            db.write_descriptors(image_id, descriptors)
    finally:
        db.close()


def extract_in_order(database: Path, image_root: Path, groups: list[CameraGroup], max_image_size: int,
                     max_num_features: int, num_threads: int = -1) -> None:
    """SIFT for every group on `num_threads` (-1: every core), a new database's rows the same as a
    one-thread extraction's: the images registered in order first (register_in_order), then COLMAP's
    threads fill in the features of those existing images (each image's SIFT alone is deterministic;
    an existing image keeps its id, camera and frame)."""
    register_in_order(database, image_root, groups, max_num_features)
    extract_registered(database, image_root, groups, max_image_size, max_num_features, num_threads)


def extract_registered(database: Path, image_root: Path, groups: list[CameraGroup], max_image_size: int,
                       max_num_features: int, num_threads: int = -1) -> None:
    """Second pass of extract_in_order: the features of the registered images, on `num_threads`."""
    for group in groups:
        extract_camera_group(database, image_root, group.names, group.camera,
                             extraction_options(max_image_size, max_num_features, group.peak_threshold, num_threads),
                             group.mask)
    db = pycolmap.Database.open(str(database))
    try:
        missing = [image.name for image in db.read_all_images() if not db.exists_keypoints(image.image_id)]
    finally:
        db.close()
    if missing:
        raise RuntimeError(f"{database}: no features written for {len(missing)} images (first: {missing[0]})")


# COLMAP's RANSAC seeds itself from the clock unless given a seed (random_seed -1): two runs then verify
# the same pairs with other inliers, and everything after differs. Every verification here is seeded.
RANSAC_SEED = 0


def verification_options(seed: int = RANSAC_SEED) -> pycolmap.TwoViewGeometryOptions:
    """Two-view geometric verification with a seeded RANSAC (each pair seeds its own sampler, so the
    result does not depend on which thread verifies which pair)."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.random_seed = seed
    return options


def match_pairs(database: Path, pairs: list[tuple[str, str]], pairs_file: Path, seed: int = RANSAC_SEED) -> None:
    """Match and verify exactly these image pairs (names as in the database)."""
    pairs_file.write_text("".join(f"{a} {b}\n" for a, b in pairs))
    options = pycolmap.ImportedPairingOptions()
    options.match_list_path = str(pairs_file)
    pycolmap.match_image_pairs(database, pairing_options=options, verification_options=verification_options(seed),
                               device=CPU)


def cam_from_world(image: pycolmap.Image) -> np.ndarray:
    return np.asarray(image.cam_from_world().matrix())


def model_poses(reconstruction: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """{image name: 3x4 cam_from_world} of the registered images."""
    return {reconstruction.image(i).name: cam_from_world(reconstruction.image(i))
            for i in reconstruction.reg_image_ids()}


def write_model(reconstruction: pycolmap.Reconstruction, folder: Path) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    reconstruction.write(str(folder))


def poses_only_model(camera: CameraModel, poses: dict[str, np.ndarray]) -> pycolmap.Reconstruction:
    """A model holding one camera and posed images without points (a video's trajectory)."""
    reconstruction = pycolmap.Reconstruction()
    colmap_camera = camera.to_pycolmap()
    colmap_camera.camera_id = 1
    reconstruction.add_camera_with_trivial_rig(colmap_camera)
    for image_id, (name, pose) in enumerate(sorted(poses.items()), start=1):
        image = pycolmap.Image(name=name, camera_id=1, image_id=image_id)
        reconstruction.add_image_with_trivial_frame(image, pycolmap.Rigid3d(np.asarray(pose)[:3, :4]))
    return reconstruction


def photo_groups(reconstruction: pycolmap.Reconstruction) -> dict[str, list[str]]:
    """{group: sorted image names} of the registered photos (names `pictures/<group>/<file>`)."""
    groups: dict[str, list[str]] = {}
    for image_id in reconstruction.reg_image_ids():
        name = reconstruction.image(image_id).name
        if name.startswith("pictures/"):
            groups.setdefault(name.split("/")[1], []).append(name)
    return {group: sorted(names) for group, names in sorted(groups.items())}


def write_fused_vis(path: Path, offsets: np.ndarray, image_ids: np.ndarray) -> None:
    """COLMAP's `fused.ply.vis`: uint64 point count, then per point a uint32 count and its uint32
    image ids (the visibility of each point of the PLY beside it, in order)."""
    counts = np.diff(offsets).astype(np.uint32)
    with open(path, "wb") as handle:
        handle.write(np.uint64(len(counts)).tobytes())
        for index, count in enumerate(counts):
            handle.write(count.tobytes())
            handle.write(np.asarray(image_ids[offsets[index]:offsets[index + 1]], np.uint32).tobytes())


def read_fused_vis(path: Path) -> list[np.ndarray]:
    data = np.fromfile(path, np.uint32)
    count, position, out = int(data[:2].view(np.uint64)[0]), 2, []
    for _ in range(count):
        n = int(data[position])
        out.append(data[position + 1:position + 1 + n])
        position += 1 + n
    return out
