"""prepare_videos: frames and a per-frame metadata table for every video in Videos/.

Writes `videos/<stem>/`: frames/<000123>.jpg (all frames, or the low-fps ones with save_space),
metadata.csv (rdc.io.metadata.COLUMNS), source.txt (the video's path), decoding.json (constant frame rate:
seekable), lowfps.txt and chunks/chunk_NNN.txt (frame names).
Videos in Videos/no_groundtruth/ help the mapping but get no ground truth.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.config import section_hash
from rdc.io.cameras import known_camera_columns
from rdc.io.metadata import read_user_metadata, write_table
from rdc.io.layout import check_unique_sequences, find_videos
from rdc.io.local_frame import origin_digest
from rdc.io.video import VIDEO_SUFFIXES, extract_frames, frame_name, probe, write_decoding
from rdc.step import Context, Step, unit_key
from rdc.workspace import digest

log = logging.getLogger("rdc.prepare_videos")


def lowfps_indices(n_frames: int, fps: float, lowfps: float) -> np.ndarray:
    return np.arange(0, n_frames, max(1, int(round(fps / lowfps))))


def metadata_table(video: Path, info: dict, no_gt: bool, section: dict, crs: str,
                   centroid: np.ndarray) -> pd.DataFrame:
    n, fps = info["frames"], info["fps"]
    csv = video.with_name(f"{video.stem}_metadata.csv")
    missing_position = 0  # frames whose CSV position is a missing value (nan, NA, empty)
    if csv.is_file():
        table = read_user_metadata(csv, n, fps, crs, centroid)
        missing_position = table.attrs.get("missing_position", 0)
    else:
        log.info(f"{video.name}: no {csv.name}, a generic video (time from fps, position unknown)")
        table = pd.DataFrame({"time_us": np.round(np.arange(n) * 1e6 / fps).astype(np.int64)})
        for column in ("x", "y", "z", "qw", "qx", "qy", "qz"):
            table[column] = np.nan
        table["location_valid"], table["indoor"] = False, False
        table["camera_model"], table["camera_params"] = "", ""
    names = [frame_name(i) for i in range(n)]
    table.insert(0, "sequence", video.stem)
    table.insert(1, "frame", np.arange(n))
    table.insert(2, "name", names)
    table.insert(3, "image", [f"videos/{video.stem}/frames/{name}.jpg" for name in names])
    table["width"], table["height"], table["fps"] = info["width"], info["height"], fps
    table["no_groundtruth"] = no_gt
    known_camera_columns(table, video.with_name(f"{video.stem}.camera.yaml"))
    if table.camera_mode.iloc[0] == "" and (table.camera_model != "").any():
        table["camera_mode"] = ""  # intrinsics from the metadata CSV: sfm.known_intrinsics decides
    table["lowfps"] = False
    table.loc[lowfps_indices(n, fps, section["lowfps"]), "lowfps"] = True
    table["chunk"] = np.arange(n) // section["max_sequence_length"]
    table.attrs["missing_position"] = missing_position
    return table


def run(ctx: Context) -> None:
    section = ctx.section
    check_unique_sequences(ctx.input())
    videos = find_videos(ctx.input("Videos"))
    if not ctx.input("Videos").is_dir():
        log.info("no Videos/ folder: photos only")
    elif not videos:
        log.warning(f"{ctx.input('Videos')}: no video found ({', '.join(VIDEO_SUFFIXES)})")
    centroid = np.loadtxt(ctx.read("centroid.txt"), ndmin=1)
    out = ctx.output("videos", directory=True)
    summary = {}
    section_key = section_hash(ctx.config, ("prepare_videos", "crs"))
    for video, no_gt in videos:
        csv = video.with_name(f"{video.stem}_metadata.csv")
        camera_yaml = video.with_name(f"{video.stem}.camera.yaml")
        key = unit_key(digest(video), digest(csv), digest(camera_yaml),
                       no_gt, section_key, centroid.tolist())
        if ctx.reuse("videos", video.stem, key):
            log.info(f"{video.name}: unchanged, frames kept")
            continue
        info = probe(video)
        table = metadata_table(video, info, no_gt, section, ctx.config["crs"], centroid)
        video_dir = out / video.stem
        wanted = np.flatnonzero(table["lowfps"]) if section["save_space"] else None
        bar = ctx.progress(None, f"extracting {video.name}", total=info["frames"] if wanted is None
                           else len(wanted), unit="frame")
        extract_frames(video, video_dir / "frames", wanted, section["jpeg_quality"], lambda _: bar.update())
        bar.close()
        write_table(video_dir / "metadata.csv", table)
        (video_dir / "source.txt").write_text(str(video.resolve()) + "\n")
        write_decoding(video_dir, info)  # a constant-rate video's frames are read later from a seek
        (video_dir / "lowfps.txt").write_text("\n".join(table.loc[table.lowfps, "name"]) + "\n")
        ctx.mark("videos", video.stem, key)
        (video_dir / "chunks").mkdir()
        for chunk, rows in table.groupby("chunk"):
            (video_dir / "chunks" / f"chunk_{chunk:03d}.txt").write_text("\n".join(rows["name"]) + "\n")
        missing = int(table.attrs.get("missing_position", 0))
        summary[video.stem] = {"frames": info["frames"], "fps": info["fps"],
                               "located": int(table.location_valid.sum()), "missing_position": missing,
                               "lowfps": int(table.lowfps.sum()), "no_groundtruth": no_gt}
        log.info(f"{video.name}: {info['frames']} frames at {info['fps']:.2f} fps, "
                 f"{int(table.location_valid.sum())} with a position"
                 + (f", {missing} without (a missing value in {csv.name})" if missing else ""))
    ctx.report["videos"] = summary


STEP = Step(
    name="prepare_videos",
    doc="extract video frames and build per-frame metadata (time, GPS to local, attitude)",
    run=run,
    config_keys=("prepare_videos", "crs"),
    inputs=("Videos",),
    reads=("centroid.txt",),
    # its content only: prepare_lidar rerun for a new scan keeps the origin (rdc.io.local_frame)
    partial_reads=(("centroid.txt", origin_digest),),
    writes=("videos",),
)
