"""prepare_pictures: one camera group per folder of Pictures/, with EXIF GPS converted like videos'.

Writes `pictures/<group>/`: the images (symbolic links to the input, RAW files developed to jpg)
and metadata.csv (rdc.io.metadata.COLUMNS; frame = index in the group's sorted order).
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.errors import UserError
from rdc.io.cameras import known_camera_columns
from rdc.io.exif import read_exif
from rdc.io.metadata import local_positions, write_table
from rdc.step import Context, Step

log = logging.getLogger("rdc.prepare_pictures")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
RAW_SUFFIXES = (".dng", ".cr2", ".cr3", ".nef", ".arw", ".orf", ".rw2", ".raf")


def find_groups(folder: Path) -> dict[str, list[Path]]:
    """{group: images}: each sub-folder is a camera; loose images form the group 'pictures'."""
    groups: dict[str, list[Path]] = {}
    if not folder.is_dir():
        return groups
    for path in sorted(folder.rglob("*")):
        if not path.is_file() or path.suffix.lower() not in IMAGE_SUFFIXES + RAW_SUFFIXES:
            continue
        rel = path.relative_to(folder)
        group = rel.parts[0] if len(rel.parts) > 1 else "pictures"
        groups.setdefault(group, []).append(path)
    return groups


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
                     "altitude": exif.get("altitude", np.nan)})
    table = pd.DataFrame(rows)
    names = table["name"].tolist()
    if len(set(names)) != len(names):
        duplicate = next(n for n in names if names.count(n) > 1)
        raise UserError(f"Pictures/{group}: two photos named {duplicate!r} (e.g. a.jpg and a.png); rename one")
    table.insert(0, "sequence", group)
    local = local_positions(table, crs, centroid, f"Pictures/{group}")
    table["x"], table["y"], table["z"] = local[:, 0], local[:, 1], local[:, 2]
    table["location_valid"] = np.isfinite(local).all(axis=1)
    for column in ("qw", "qx", "qy", "qz"):
        table[column] = np.nan
    table["fps"] = 0.0
    table["camera_model"], table["camera_params"] = "", ""
    known_camera_columns(table, camera_yaml)
    table["indoor"], table["no_groundtruth"], table["lowfps"], table["chunk"] = False, False, True, 0
    return table


def run(ctx: Context) -> None:
    groups = find_groups(ctx.input("Pictures"))
    centroid = np.loadtxt(ctx.read("centroid.txt"), ndmin=1)
    out = ctx.output("pictures", directory=True)
    for group, images in groups.items():
        group_dir = out / group
        group_dir.mkdir()
        folder = ctx.input("Pictures") / group
        camera_yaml = (folder if folder.is_dir() else ctx.input("Pictures")) / "camera.yaml"
        table = group_table(group, images, group_dir, ctx.config["crs"], centroid, camera_yaml)
        write_table(group_dir / "metadata.csv", table)
        ctx.report[group] = {"photos": len(table), "located": int(table.location_valid.sum())}
        log.info(f"Pictures/{group}: {len(table)} photos, {int(table.location_valid.sum())} with GPS")
    if not groups:
        log.info("no photo in Pictures/")


STEP = Step(
    name="prepare_pictures",
    doc="register photo groups (a folder = a camera), read their EXIF GPS",
    run=run,
    config_keys=("crs",),
    inputs=("Pictures",),
    reads=("centroid.txt",),
    writes=("pictures",),
)
