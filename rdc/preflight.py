"""`rdc check`: what the input holds and what a run will need, before any heavy step.

Reads headers only (LAS/PLY headers, video containers, EXIF): a few seconds on any input. Reports
the clouds (points, CRS, extent), the photo groups (photos, size, GPS), the videos (frames, fps,
size, metadata CSV and its GPS coverage), the config's problems (rdc.validate), and estimates of
the disk, memory and time a full run takes on this machine (`estimate`; the constants are
measured, see COST). `rdc run` runs it first and stops when the disk cannot hold the run.
"""

from __future__ import annotations

import logging
import os
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from rdc.errors import UserError
from rdc.log import duration, human

log = logging.getLogger("rdc.check")

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".tif", ".tiff")
GB = 1e9

# Costs measured on the `small` synthetic scene (`rdc run` on 2 idle cores, 148 frames of 640x480, a
# 200k-point scan; docs/guide.md, "What a 4K video costs"; the times per second were 1.5-4x these on
# cores shared with two other jobs, the first measurement). They scale
# with the pixels each step works on: SIFT at most sfm.max_image_size, the registration's renders at
# most 1024 px, the depth maps and the export at full size.
COST = {
    "jpeg_bytes_per_px": 0.27,          # an extracted frame at jpeg_quality 95 (workspace/videos)
    "depth_bytes_per_px": 7.7,          # render_depth: ground truth + occlusion depth, float32 each
    "export_bytes_per_px": 4.4,         # export: the image again + float32 depth (+ the video)
    "flow_workspace_bytes_per_px": 2.5,  # a video frame's flow per stride, render_flow's npz: its mask (1/8 byte) and
                                         # 8 bytes a pixel with flow, on 30 % of the pixels (the small scene's 5 %, the
                                         # large preset's flights 27 and 53 %: as dense as its ground truth)
    "flow_npy_bytes_per_px": 8.0,       # the export's .npy (float32 u, v)
    "flow_png_bytes_per_px": 0.4,       # the export's KITTI flow PNG, mostly empty
    "cloud_bytes_per_point": 60.0,      # prepare_lidar's float32 copies (+ colours, normals)
    "process_bytes": 0.5e9,             # rdc's own process with its libraries loaded, before any data
    "memory_bytes_per_cloud_point": 150.0,   # prepare_lidar: chunks, cleaning (10M points 1.98 GB, 20M 3.5 GB)
    "sfm_s_per_image_mpx": 2.5,         # SIFT + matching + mapping, per sampled image of a 60-image SfM
    "localize_s_per_frame_mpx": 1.14,   # extraction + matching + PnP of a video frame
    "register_s_per_image_mpx": 2.03,   # register_lidar: an image's renders + matching (the 30 checked photos,
                                        # then every image of the model posed on its own: the small scene's 57 s)
    "register_s_per_image_point": 1.7e-8,  # ... and its renders' pass over the scan's blocks in view (the large
                                           # preset's 400 images posed in 6.5 min at 20M points)
    "register_s_per_adjusted_image": 0.82,  # ... the joint adjustment of the posed images, intrinsics free (the
                                            # large preset's 400 images of 640x480, 208k tracks: 326 s, one thread)
    "register_weak_frame_share": 0.037,  # ... the video frames it poses as images too, where the localization is
                                         # weakest (pose_weak_frames): the large preset's 186 of 5,000, the small
                                         # scene's none; about 1 s each at 640x480 and 20M points
    "register_s_per_check_point": 9.8e-8,  # ... a checked photo's renders of the scan, one per similarity judged
                                           # (the large preset: 30 photos checked in 78 s at 20M points)
    "render_s_per_frame_mpx": 0.30,     # occlusion + ground-truth depth of a frame
    "render_s_per_frame_point": 1.16e-8,  # its first pass, the frames that see each scan point (the large
                                          # preset: 5,060 frames in 19.5 min at 20M points)
    "export_s_per_frame_mpx": 0.32,     # copies, the visualization video
    "flow_s_per_pair_mpx": 0.18,        # render_flow, per frame pair and megapixel, with flow on 30 % of the pixels
                                        # as its disk above: it grows with the ground truth's density (the small
                                        # scene, 5 %: 0.09; the large preset, 27-53 %: 0.21, 4,998 pairs in 324 s)
    "mesh_s_per_point": 1.1e-4,         # occlusion mesh (benchmarks/scale.py, large preset: 6.7M mesh points 760 s)
    # The scan-sized parts, per cloud point (benchmarks/scale.py, large preset, 2 idle cores):
    "prepare_s_per_point": 7.2e-6,      # prepare_lidar: read, clean, write (20M points 144 s)
    "register_s_per_point": 1.39e-5,    # register_lidar's read of the scan and ICP: voxels, normals, ICP (the
                                        # large preset's 20M points: read 54 s, ICP 223 s)
    "register_bytes_per_point": 232.0,  # its peak (20M points 5.6 GB since its views read the scan through an
                                        # index of blocks, a copy of the points and their order; 4.0 GB before)
    "register_photos_bytes": 0.45e9,    # its photos' renders and features (the small scene's step: 0.97 GB)
    "render_bytes_per_point": 135.0,    # render_depth: the cloud read and sorted into blocks, then the kept points
                                        # beside the occlusion mesh's ray-casting index (fitted: the large preset's
                                        # 19.6M points 3.59 GB, the small scene's 0.2M 1.01 GB)
    "render_libraries_bytes": 0.45e9,   # ... open3d's and numba's code and the first frame's arrays
    "mesh_base_bytes_per_point": 280.0,  # occlusion mesh: points, rays, normals of the whole mesh input
    "mesh_cut_bytes_per_point": 3000.0,  # Delaunay + graph cut of a tile, per tile point (1.23M points in one
                                         # 4.47 GB, 6.74M points in tiles of <= 0.93M 5.22 GB)
}
# The occlusion mesh's footprint voxels keep fewer points where the cameras are far, which only the
# posed cameras tell: 0.34 (the large preset's 20M points) to 0.63 (its 2M; the small scene 0.63).
FOOTPRINT_SHARE = 0.5
GRAPH_CUT_BUDGET_BYTES_PER_POINT = 6000.0  # rdc.geometry.tiled_mesh's tile budget: points per GB of memory_gb
TILE_FILL = 0.7  # the largest tile against its budget (8 tiles of at most 0.93M points for 1.33M allowed)
MEASURED_ON_CORES = 2
# The SfM's cost per image grows with the images (more pairs, bundle adjustments of more images): with
# sfm.lean_mapping, 46 s for the small scene's 60 images, 519 s for the large preset's 400 (0.31 Mpx each),
# both on 2 idle cores: t ~ n^1.28 (COLMAP's mapping: 61 s and 1,059 s, n^1.5).
SFM_REFERENCE_IMAGES, SFM_EXPONENT = 60, 1.28
# export.formats beside kitti, per frame pixel (the small scene's 148 frames): their own depth files
# and (colmap) the undistorted images; the other images are links.
FORMAT_BYTES_PER_PX = {"colmap": 0.35, "nerfstudio": 0.25, "tum": 0.15, "eth3d": 4.3}


@dataclass
class Report:
    sections: list[tuple[str, list[str]]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    estimate: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.errors

    def text(self) -> str:
        lines = []
        for title, body in self.sections:
            lines.append(title)
            lines += [f"  {line}" for line in body] or ["  (none)"]
        lines += [f"error: {e}" for e in self.errors] + [f"warning: {w}" for w in self.warnings]
        lines.append("ready to run" if self.ok else "fix the errors above before `rdc run`")
        return "\n".join(lines)

    def summary(self) -> str:
        e = self.estimate
        return (f"check: {e.get('inputs', 'inputs')}; a full run needs about {e['disk_gb']:.1f} GB of disk "
                f"({e['free_gb']:.0f} GB free), {e['memory_gb']:.1f} GB of memory ({e['memory_total_gb']:.0f} GB), "
                f"{duration(e['time_s'])} on {e['cores']} cores")


# --- the inputs ------------------------------------------------------------------------------------
def _ply_header_points(path: Path) -> int | None:
    with open(path, "rb") as f:
        for _ in range(200):
            line = f.readline().decode("ascii", "replace").strip()
            if line.startswith("element vertex"):
                return int(line.split()[-1])
            if line == "end_header" or not line:
                return None
    return None


def cloud_info(path: Path) -> dict:
    """points, extent (m) and CRS from the header where the format has one."""
    info = {"name": path.name, "bytes": path.stat().st_size, "points": None, "extent": None, "crs": None}
    suffix = path.suffix.lower()
    try:
        if suffix in (".las", ".laz"):
            import laspy

            with laspy.open(str(path)) as reader:
                header = reader.header
                info["points"] = int(header.point_count)
                info["extent"] = (np.asarray(header.maxs) - np.asarray(header.mins)).tolist()
                crs = header.parse_crs()
                info["crs"] = f"EPSG:{crs.to_epsg()}" if crs is not None and crs.to_epsg() else (crs and crs.name)
        elif suffix == ".ply":
            info["points"] = _ply_header_points(path)
    except Exception as exc:  # the step that reads it says why, with its own message
        info["error"] = f"header unreadable ({type(exc).__name__})"
    return info


def _photo_groups(pictures: Path) -> dict[str, list[Path]]:
    if not pictures.is_dir():
        return {}
    groups = {}
    loose = sorted(p for p in pictures.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if loose:
        groups["pictures"] = loose
    for folder in sorted(p for p in pictures.iterdir() if p.is_dir()):
        images = sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
        if images:
            groups[folder.name] = images
    return groups


def photo_group_info(name: str, images: list[Path]) -> dict:
    from rdc.io.exif import read_exif

    located, size = 0, None
    for path in images:
        try:
            exif = read_exif(path)
        except Exception:
            continue
        size = size or (exif["width"], exif["height"])
        located += "latitude" in exif
    return {"name": name, "photos": len(images), "size": size, "gps": located}


def _videos(videos: Path) -> list[Path]:
    from rdc.io.video import VIDEO_SUFFIXES

    folders = [videos, videos / "no_groundtruth"]
    return [p for folder in folders if folder.is_dir() for p in sorted(folder.iterdir())
            if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES]


def video_info(path: Path) -> dict:
    """frames (the container's count), fps, size; its metadata CSV's rows and GPS coverage."""
    import cv2

    capture = cv2.VideoCapture(str(path))
    info = {"name": path.name, "ground_truth": path.parent.name != "no_groundtruth", "frames": int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0),
            "fps": float(capture.get(cv2.CAP_PROP_FPS) or 0), "width": int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)),
            "height": int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT)), "opened": capture.isOpened(),
            "metadata": None, "gps_share": 0.0}
    capture.release()
    csv = path.with_name(f"{path.stem}_metadata.csv")
    if csv.is_file():
        rows = _csv_rows(csv)
        if rows is not None:
            info["metadata"] = len(rows)
            info["gps_share"] = sum(map(_located, rows)) / len(rows) if rows else 0.0
    return info


def _csv_rows(path: Path) -> list[dict] | None:
    """The rows of a CSV as dicts of strings (the csv module: pandas costs half a second to import)."""
    import csv

    try:
        with open(path, newline="") as handle:
            return list(csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error):
        return None


def _present(text: str | None) -> bool:
    """A cell pandas would not read as missing (empty, NaN) or false (0, False)."""
    return text is not None and text.strip().lower() not in ("", "nan", "na", "null", "none", "0", "0.0", "false")


def _located(row: dict) -> bool:
    """A position (latitude and longitude, else x and y), and location_valid where the table has it."""
    for columns in (("latitude", "longitude"), ("x", "y")):
        if all(k in row for k in columns):
            has = all(row[k] is not None and row[k].strip().lower() not in ("", "nan", "na", "null", "none")
                      for k in columns)
            return has and ("location_valid" not in row or _present(row["location_valid"]))
    return False


# --- the machine and the estimates ---------------------------------------------------------------
def memory_bytes() -> tuple[float, float]:
    """(total, available) memory from /proc/meminfo (0, 0 where there is none)."""
    values = {}
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            key, _, rest = line.partition(":")
            values[key] = float(rest.split()[0]) * 1024
    except (OSError, ValueError, IndexError):
        return 0.0, 0.0
    return values.get("MemTotal", 0.0), values.get("MemAvailable", values.get("MemFree", 0.0))


def written_bytes(folders: list[Path]) -> float:
    """The disk the files under `folders` take (a finished or resumed run's part of the estimate)."""
    total = 0
    for folder in folders:
        for root, _, names in os.walk(folder):
            for name in names:
                try:
                    total += os.lstat(os.path.join(root, name)).st_blocks * 512
                except OSError:
                    continue
    return float(total)


def free_disk_bytes(folder: Path) -> float:
    folder = Path(folder).resolve()
    while not folder.exists():
        folder = folder.parent
    return float(shutil.disk_usage(folder).free)


def _capped_mpx(pixels: float, aspect: float, longest_side: int) -> float:
    """Megapixels of an image of `pixels` once its long side is at most `longest_side`."""
    cap = longest_side ** 2 / max(aspect, 1 / aspect) if aspect else pixels
    return min(pixels, cap) / 1e6


def estimate(clouds: list[dict], groups: list[dict], videos: list[dict], config: dict) -> dict:
    """Disk (workspace + output), peak memory and time of a full run, from COST."""
    cloud_points = sum(c["points"] or c["bytes"] / 30 for c in clouds)  # ~30 bytes a point without a header
    resolution = config.get("occlusion_mesh", {}).get("mesh_resolution_m") or 0.0
    area = sum(float(np.prod(sorted(c["extent"])[1:])) for c in clouds if c["extent"])
    mesh_points = FOOTPRINT_SHARE * (min(cloud_points, 3 * area / resolution ** 2) if area and resolution
                                     else cloud_points)
    videos_px = [(v["frames"], v["width"] * v["height"], v["width"] / max(v["height"], 1)) for v in videos]
    photos_px = [(g["photos"], float(np.prod(g["size"])) if g["size"] else 0.0,
                  g["size"][0] / g["size"][1] if g["size"] else 1.0) for g in groups]
    frame_px = sum(n * px for n, px, _ in videos_px + photos_px)
    frames = sum(n for n, _, _ in videos_px + photos_px)
    sift_side = config.get("sfm", {}).get("max_image_size") or 1600
    sampled = config.get("sample_frames", {}).get("total_frames") or 200
    photo_count = sum(n for n, _, _ in photos_px)
    video_sample = max(0, sampled - photo_count) if videos_px else 0
    sift = [(n, _capped_mpx(px, a, sift_side)) for n, px, a in photos_px] + \
           [(min(video_sample, sum(n for n, _, _ in videos_px)), max(_capped_mpx(px, a, sift_side) for _, px, a in videos_px))
            if videos_px else (0, 0.0)]
    verified = min(config.get("register_lidar", {}).get("verify_photos") or 30, sampled)
    sfm_images = sum(n for n, _ in sift)
    posed = sfm_images if config.get("register_lidar", {}).get("image_poses", True) else 0
    adjusted = posed if config.get("register_lidar", {}).get("joint_adjustment", True) else 0
    if posed and config.get("register_lidar", {}).get("pose_weak_frames", True):
        posed += COST["register_weak_frame_share"] * sum(n for n, _, _ in videos_px)  # after the adjustment
    render_mpx = max((_capped_mpx(px, a, 1024) for _, px, a in photos_px + videos_px), default=0.0)
    export_factor = 2 if config.get("export", {}).get("undistort") else 1
    strides = set(config.get("render_flow", {}).get("strides", [1]) or [])
    flow_files = set(config.get("export", {}).get("flow_files", ["png", "npy"]) or [])
    flow_export_per_px = sum(COST[f"flow_{f}_bytes_per_px"] for f in flow_files)
    video_px = sum(v["frames"] * v["width"] * v["height"] for v in videos if v.get("ground_truth", True))
    formats_per_px = sum(FORMAT_BYTES_PER_PX.get(name, 0.0) for name in config.get("export", {}).get("formats") or [])
    photo_px = sum(n * px for n, px, _ in photos_px)
    steps_disk_gb = {name: data / GB for name, data in {
        "prepare_lidar": cloud_points * COST["cloud_bytes_per_point"],
        "prepare_pictures": photo_px * COST["jpeg_bytes_per_px"],
        "prepare_videos": (frame_px - photo_px) * COST["jpeg_bytes_per_px"],
        "render_depth": frame_px * COST["depth_bytes_per_px"],
        "render_flow": video_px * len(strides) * COST["flow_workspace_bytes_per_px"],
        "export": frame_px * (export_factor * COST["export_bytes_per_px"] + formats_per_px)
                  + video_px * len(strides) * flow_export_per_px}.items()}
    disk = sum(steps_disk_gb.values()) * GB
    steps_gb = {name: (COST["process_bytes"] + data) / GB for name, data in {
        "prepare_lidar": cloud_points * COST["memory_bytes_per_cloud_point"],
        "register_lidar": cloud_points * COST["register_bytes_per_point"] + COST["register_photos_bytes"],
        "render_depth": cloud_points * COST["render_bytes_per_point"] + COST["render_libraries_bytes"],
        "occlusion_mesh": _mesh_bytes(mesh_points, config.get("occlusion_mesh", {}))}.items()}
    memory = max(steps_gb.values()) * GB
    cores = os.cpu_count() or 1
    speed = MEASURED_ON_CORES / min(cores, 8)  # the steps use every core, up to a point
    steps_s = {name: speed * s for name, s in {
        "prepare_lidar": cloud_points * COST["prepare_s_per_point"],
        "sfm": sum(n * mpx for n, mpx in sift) * COST["sfm_s_per_image_mpx"]
               * (max(sfm_images, 1) / SFM_REFERENCE_IMAGES) ** (SFM_EXPONENT - 1),
        "localize_videos": sum(n * _capped_mpx(px, a, sift_side) for n, px, a in videos_px) * COST["localize_s_per_frame_mpx"],
        "register_lidar": (verified + posed) * render_mpx * COST["register_s_per_image_mpx"]
                          + posed * cloud_points * COST["register_s_per_image_point"]
                          + adjusted * COST["register_s_per_adjusted_image"]
                          + verified * cloud_points * COST["register_s_per_check_point"]
                          + cloud_points * COST["register_s_per_point"],
        "occlusion_mesh": mesh_points * COST["mesh_s_per_point"],
        "render_depth": frame_px / 1e6 * COST["render_s_per_frame_mpx"]
                        + frames * cloud_points * COST["render_s_per_frame_point"],
        "render_flow": video_px / 1e6 * len(strides) * COST["flow_s_per_pair_mpx"],
        "export": frame_px / 1e6 * export_factor * COST["export_s_per_frame_mpx"]}.items()}
    seconds = sum(steps_s.values())
    total_memory, available_memory = memory_bytes()
    return {"disk_gb": disk / GB, "memory_gb": max(memory, 1e9) / GB, "time_s": seconds, "steps_s": steps_s,
            "steps_gb": steps_gb, "steps_disk_gb": steps_disk_gb,
            "cores": cores,
            "free_gb": free_disk_bytes(Path(config["workspace"])) / GB, "memory_total_gb": total_memory / GB,
            "memory_available_gb": available_memory / GB, "mesh_points": mesh_points, "cloud_points": cloud_points}


def _mesh_bytes(mesh_points: float, section: dict) -> float:
    """The occlusion mesh's peak: its whole input, and the Delaunay graph cut of its largest tile (one
    tile up to the memory_gb budget, else tiles of about TILE_FILL of it, parallel_tiles at once)."""
    budget_points = (section.get("memory_gb") or 8.0) * GB / GRAPH_CUT_BUDGET_BYTES_PER_POINT
    tile_points = mesh_points if mesh_points <= budget_points else TILE_FILL * budget_points
    return (mesh_points * COST["mesh_base_bytes_per_point"]
            + tile_points * COST["mesh_cut_bytes_per_point"] * (section.get("parallel_tiles") or 1))


def against_estimate(measured: dict[str, dict], estimate: dict) -> list[tuple]:
    """Rows (step, time, estimated, peak memory, estimated) of the steps that ran, beside rdc check's
    estimates where it makes one ('-' where it does not)."""
    seconds, gb = estimate.get("steps_s") or {}, estimate.get("steps_gb") or {}
    rows = [("step", "time", "estimated", "peak memory", "estimated")]
    for name, figures in measured.items():
        wall = figures["wall_s"]
        rows.append((name, duration(wall) if wall >= 90 else f"{wall:.1f} s",
                     duration(seconds[name]) if name in seconds else "-",
                     f"{figures['peak_rss_gb']:.2f} GB", f"{gb[name]:.2f} GB" if name in gb else "-"))
    if len(measured) > 1:  # the run's time is the sum of its steps', its peak the largest step's
        rows.append(("these steps", duration(sum(f["wall_s"] for f in measured.values())),
                     duration(sum(seconds.get(name, 0.0) for name in measured)),
                     f"{max(f['peak_rss_gb'] for f in measured.values()):.2f} GB",
                     f"{max((gb[n] for n in measured if n in gb), default=estimate.get('memory_gb', 0.0)):.2f} GB"))
    return rows


# --- the report ----------------------------------------------------------------------------------
def _cloud_line(c: dict) -> str:
    points = f"{human(c['points'])} points" if c["points"] else f"{human(c['bytes'] / 1e6)} MB"
    extent = " x ".join(f"{human(v)}" for v in c["extent"]) + " m" if c["extent"] else "extent read by prepare_lidar"
    crs = c["crs"] or "no CRS in the file (the config's crs is assumed)"
    return f"{c['name']}: {points}, {extent}, {crs}" + (f" ({c['error']})" if c.get("error") else "")


def _video_line(v: dict) -> str:
    gps = (f"{v['name'][:-4]}_metadata.csv: {human(v['metadata'])} rows, GPS on {100 * v['gps_share']:.0f} %"
           if v["metadata"] is not None else "no metadata CSV (no GPS; `rdc metadata` builds one from telemetry)")
    return (f"{v['name']}: {human(v['frames'])} frames, {v['fps']:.3g} fps, {v['width']}x{v['height']}, "
            f"{v['frames'] / max(v['fps'], 1e-9):.0f} s; {gps}")


def _config_problems(config: dict, report: Report) -> None:
    try:
        from rdc.validate import ERROR, validate_config
    except ImportError:
        return
    for problem in validate_config(config):
        (report.errors if problem.severity == ERROR else report.warnings).append(str(problem))


def preflight(config: dict, quiet: bool = False, steps: list[str] | None = None) -> Report:
    """The report of `rdc check`; `quiet` (rdc run): logs the summary line and the warnings, and raises
    a UserError when the estimated disk need exceeds the free space (its only error; the steps say the
    rest in their own words). `steps`: the steps the run will run, whose disk alone must fit (a run
    `--until render_depth` does not need the export's); None: the whole run."""
    source = Path(config["input"])
    report = Report()
    lidar = config.get("lidar", "auto") != "none"
    clouds = [cloud_info(p) for p in _cloud_paths(source / "Lidar")] if lidar else []
    groups = [photo_group_info(name, images) for name, images in _photo_groups(source / "Pictures").items()]
    videos = [video_info(p) for p in _videos(source / "Videos")]
    if not quiet:
        _config_problems(config, report)
    report.sections.append((f"clouds ({config.get('crs')} in the config)",
                            [_cloud_line(c) for c in clouds] if lidar else ["lidar: none (the reconstruction's own points)"]))
    report.sections.append(("photos", [f"{g['name']}: {human(g['photos'])} photos, "
                                       f"{'x'.join(map(str, g['size'])) if g['size'] else 'size unknown'}, "
                                       f"GPS in {g['gps']} of {g['photos']}" for g in groups]))
    report.sections.append(("videos", [_video_line(v) for v in videos]))
    for v in videos:  # prepare_videos stops on these with its own message; here they are said early
        if not v["opened"]:
            report.warnings.append(f"{v['name']}: cannot open the video (unknown codec or broken file)")
        elif v["metadata"] is not None and abs(v["metadata"] - v["frames"]) > 1:
            report.warnings.append(f"{v['name']}: its metadata CSV has {v['metadata']} rows for about "
                                   f"{v['frames']} frames (prepare_videos counts the decodable frames)")
    if not groups and not videos:
        report.warnings.append(f"{source}: no photo in Pictures/ and no video in Videos/: nothing to reconstruct")
    e = report.estimate = estimate(clouds, groups, videos, config)
    # what a stopped run has already written is there: walked (every file of a large workspace) only
    # where the whole run's estimate does not fit
    e["written_gb"] = (written_bytes([Path(config[k]) for k in ("workspace", "output") if config.get(k)]) / GB
                       if steps is None and e["disk_gb"] > e["free_gb"] else 0.0)
    e["inputs"] = (f"{len(clouds)} cloud(s) ({human(e['cloud_points'])} points), "
                   f"{sum(g['photos'] for g in groups)} photos, {len(videos)} video(s) "
                   f"({human(sum(v['frames'] for v in videos))} frames)")
    report.sections.append((f"estimates for this machine ({e['cores']} cores, {e['memory_total_gb']:.0f} GB)", [
        f"disk: {e['disk_gb']:.1f} GB (workspace + output; "
        + (f"{e['written_gb']:.1f} GB of it already written; " if e["written_gb"] >= 0.05 else "")
        + f"{e['free_gb']:.0f} GB free)",
        f"memory: {e['memory_gb']:.1f} GB at the peak ({max(e['steps_gb'], key=e['steps_gb'].get)}; the occlusion "
        f"mesh of ~{human(e['mesh_points'])} points; {e['memory_available_gb']:.0f} GB available)",
        f"time: about {duration(e['time_s'])} for a full run"]))
    if steps is None and e["disk_gb"] - e["written_gb"] > e["free_gb"]:
        report.errors.append(f"the run needs about {e['disk_gb'] - e['written_gb']:.0f} GB more and "
                             f"{config['workspace']} has {e['free_gb']:.0f} GB free: free space, or set "
                             "export.output_width")
    elif steps is not None:
        needed_gb = steps_disk_need_gb(e, steps, Path(config["workspace"]))
        if needed_gb > e["free_gb"]:
            largest = sorted(((e["steps_disk_gb"].get(name, 0.0), name) for name in steps), reverse=True)[:3]
            parts = ", ".join(f"{name} {gb:.1f}" for gb, name in largest if gb >= 0.05)
            report.errors.append(f"the steps to run need about {needed_gb:.1f} GB ({parts}) and "
                                 f"{config['workspace']} has {e['free_gb']:.1f} GB free: free space, run fewer "
                                 "steps (--until), or set export.output_width")
    if e["memory_total_gb"] and e["memory_gb"] > e["memory_available_gb"]:
        step = max(e["steps_gb"], key=e["steps_gb"].get)
        remedy = ("lower occlusion_mesh.memory_gb (smaller tiles) or raise occlusion_mesh.mesh_resolution_m"
                  if step == "occlusion_mesh" else "thin the scan (prepare_lidar.voxel_size_m): it holds the whole cloud")
        report.warnings.append(f"{step} may need {e['memory_gb']:.0f} GB, more than the "
                               f"{e['memory_available_gb']:.0f} GB available: {remedy}")
    if quiet:
        log.info(report.summary())
        for warning in report.warnings:
            log.warning(warning)
        if report.errors:
            raise UserError(report.errors[0])
    return report


def steps_disk_need_gb(estimate: dict, steps: list[str], workspace: Path) -> float:
    """The disk `steps` still need: their estimates, less what a stopped run of each left to resume.
    A step that reruns writes its new output beside the old one, so nothing else is subtracted."""
    from rdc.workspace import Workspace

    need = sum(estimate["steps_disk_gb"].get(name, 0.0) for name in steps)
    if need <= estimate["free_gb"]:
        return need
    resumed = written_bytes([Workspace(workspace).resume_path(name) for name in steps]) / GB
    return max(need - resumed, 0.0)


def _cloud_paths(folder: Path) -> list[Path]:
    from rdc.io.pointcloud import CLOUD_SUFFIXES

    if not folder.is_dir():
        return []
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in CLOUD_SUFFIXES)
