"""prepare_pictures: one camera group per folder of Pictures/, with EXIF GPS converted like videos'.

Writes `pictures/<group>/`: the images (symbolic links to the input, RAW files developed to jpg)
and metadata.csv (rdc.io.metadata.COLUMNS; frame = index in the group's sorted order; qw..qz from a
DJI photo's gimbal angles, rdc.io.exif.dji_gimbal_attitude).
"""

from __future__ import annotations

import logging
import os
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError
from rdc.io.cameras import known_camera_columns
from rdc.io.exif import decoded_size, read_exif
from rdc.io.layout import RAW_SUFFIXES, check_unique_sequences, find_groups, group_source
from rdc.io.local_frame import origin_digest
from rdc.io.metadata import attitude_wxyz, local_positions, write_table
from rdc.step import Context, Step

log = logging.getLogger("rdc.prepare_pictures")


def usable_photos(group: str, images: list[Path]) -> list[Path]:
    """The group's photos that decode, of the group's size: a truncated photo is an error naming it; a
    photo of another size is left out with a warning (a group is one camera, COLMAP would drop it)."""
    sizes = {path: decoded_size(path) for path in images if path.suffix.lower() not in RAW_SUFFIXES}
    if not sizes:
        return images
    counts = Counter(sizes.values())
    group_size = max(counts, key=lambda size: (counts[size], -list(sizes.values()).index(size)))
    kept = []
    for path in images:
        size = sizes.get(path, group_size)
        if size != group_size:
            log.warning(f"{path}: {size[0]}x{size[1]} while the other photos of Pictures/{group} are "
                        f"{group_size[0]}x{group_size[1]}: left out (a group is one camera; put photos of "
                        "another camera or size in a folder of their own)")
            continue
        kept.append(path)
    return kept


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.symlink(source.resolve(), target)
    except OSError:  # file systems without symbolic links
        shutil.copy2(source, target)


def _develop_raw(source: Path, target: Path) -> None:
    try:
        import rawpy
    except ImportError:
        raise UserError(f"{source}: RAW photos need rawpy (pip install rawpy), or convert them to jpg") from None
    import cv2

    with rawpy.imread(str(source)) as raw:
        rgb = raw.postprocess(use_camera_wb=True)
    cv2.imwrite(str(target), rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])


def group_table(group: str, images: list[Path], out_dir: Path, crs: str,
                centroid: np.ndarray, camera_yaml: Path) -> pd.DataFrame:
    rows = []
    for index, source in enumerate(images):
        name = source.stem
        if source.suffix.lower() in RAW_SUFFIXES:
            target = out_dir / f"{name}.jpg"
            _develop_raw(source, target)
        else:
            target = out_dir / f"{name}{source.suffix.lower()}"
            _link_or_copy(source, target)
        try:
            exif = read_exif(target)
        except OSError as exc:
            raise UserError(f"{source}: not a readable image ({exc})") from None
        rows.append({"frame": index, "name": name, "image": f"pictures/{group}/{target.name}",
                     "time_us": exif.get("time_us", 0), "width": exif["width"], "height": exif["height"],
                     "latitude": exif.get("latitude", np.nan), "longitude": exif.get("longitude", np.nan),
                     "altitude": exif.get("altitude", np.nan),
                     **{angle: exif.get(angle, np.nan) for angle in ("yaw_deg", "pitch_deg", "roll_deg")}})
    table = pd.DataFrame(rows)
    names = table["name"].tolist()
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise UserError(f"Pictures/{group}: two photos named {duplicate!r} (e.g. a.jpg and a.png); rename one")
    table.insert(0, "sequence", group)
    local = local_positions(table, crs, centroid, f"Pictures/{group}")
    table["x"], table["y"], table["z"] = local[:, 0], local[:, 1], local[:, 2]
    table["location_valid"] = np.isfinite(local).all(axis=1)
    table[["qw", "qx", "qy", "qz"]] = attitude_wxyz(Path(f"Pictures/{group}"), table, crs, centroid)
    table["fps"] = 0.0
    table["camera_model"], table["camera_params"] = "", ""
    known_camera_columns(table, camera_yaml)
    table["indoor"], table["no_groundtruth"], table["lowfps"], table["chunk"] = False, False, True, 0
    return table


def run(ctx: Context) -> None:
    check_unique_sequences(ctx.input())
    groups = {group: usable_photos(group, images) for group, images in find_groups(ctx.input("Pictures")).items()}
    centroid = np.loadtxt(ctx.read("centroid.txt"), ndmin=1)
    out = ctx.output("pictures", directory=True)
    for group, images in groups.items():
        group_dir = out / group
        group_dir.mkdir()
        camera_yaml = group_source(ctx.input("Pictures"), group) / "camera.yaml"
        table = group_table(group, images, group_dir, ctx.config["crs"], centroid, camera_yaml)
        write_table(group_dir / "metadata.csv", table)
        oriented = int(table.qw.notna().sum())
        ctx.report[group] = {"photos": len(table), "located": int(table.location_valid.sum()), "oriented": oriented}
        log.info(f"Pictures/{group}: {len(table)} photos, {int(table.location_valid.sum())} with GPS"
                 + (f", {oriented} with the gimbal's attitude (DJI XMP)" if oriented else ""))
    if not groups:
        log.info("no photo in Pictures/")


STEP = Step(
    name="prepare_pictures",
    doc="register photo groups (a folder = a camera), read their EXIF GPS",
    run=run,
    config_keys=("crs",),
    inputs=("Pictures",),
    reads=("centroid.txt",),
    # its content only: prepare_lidar rerun for a new scan keeps the origin (rdc.io.local_frame)
    partial_reads=(("centroid.txt", origin_digest),),
    writes=("pictures",),
)
