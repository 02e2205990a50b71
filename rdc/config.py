"""The scene config: one YAML file, every option declared once here with its default, type and doc.

`SCHEMA` is a nested dict whose leaves are `Option`s. `load_config` merges a user's YAML over the
defaults, validates every value and resolves paths relative to the config file.
"""

from __future__ import annotations

import difflib
import math
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml

from rdc.errors import ConfigError


@dataclass(frozen=True)
class Option:
    default: Any
    type: type | tuple[type, ...]
    doc: str
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    nullable: bool = False
    is_path: bool = False


CAMERA_MODELS = ("SIMPLE_PINHOLE", "PINHOLE", "SIMPLE_RADIAL", "RADIAL", "OPENCV", "FULL_OPENCV",
                 "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE", "OPENCV_FISHEYE", "FOV", "THIN_PRISM_FISHEYE")

def _opt(default, type_, doc, **kw) -> Option:
    return Option(default, type_, doc, **kw)


SCHEMA: dict[str, Any] = {
    "input": _opt(None, str, "input folder holding Lidar/, Pictures/ and Videos/ (relative to this file)",
                  nullable=True, is_path=True),
    "workspace": _opt("workspace", str, "folder for intermediate artifacts and step manifests",
                      is_path=True),
    "output": _opt("output", str, "folder for the exported dataset", is_path=True),
    "crs": _opt("EPSG:2154", str, "projected CRS of the point cloud and of GPS once converted"),
    "lidar": _opt("auto", str, "auto: the point clouds of Lidar/; none: no scan, the reconstruction's own "
                  "points are the ground-truth cloud (sparse on a CPU, which has no dense stereo)",
                  choices=("auto", "none")),
    "executor": {
        "kind": _opt("local", str, "where per-unit work (video chunks to localize, frames to render, flow pairs, "
                     "occlusion-mesh tiles, sequences to export, frames to evaluate) runs: local (this machine's processes) or dask (a dask.distributed cluster; "
                     "the workspace on a file system every worker sees). It never changes the outputs", choices=("local", "dask")),
        "address": _opt(None, str, "dask: the scheduler's address (tcp://host:8786); none starts a LocalCluster "
                        "of `workers` processes for the run", nullable=True),
        "workers": _opt(None, int, "local: processes for every step (none: each step's own `workers`); dask "
                        "without address: the LocalCluster's processes (none: one per core)", nullable=True, min=1),
    },
    "prepare_lidar": {
        "outlier_removal": _opt("statistical", str, "outlier filter: global statistics, ETH3D-like local "
                                "statistics, or none", choices=("statistical", "local", "none")),
        "outlier_neighbors": _opt(16, int, "neighbours per point for the outlier statistics", min=2, max=256),
        "outlier_std_ratio": _opt(2.5, float, "a point is an outlier beyond mean + ratio * std of the "
                                  "neighbour distances", min=0.1),
        "voxel_size_m": _opt(0.0, float, "voxel subsampling size in metres (0: keep every point)", min=0.0),
        "align_scans": _opt(False, bool, "align every scan to the first by multi-scale ICP before merging"),
        "align_max_distance_m": _opt(0.5, float, "coarsest ICP correspondence distance of scan alignment",
                                     min=1e-4),
        "sensor_positions": _opt({}, dict, "where the scanner was, per cloud file name: [x, y, z] (a tripod "
                                 "station, the cloud's CRS) or a trajectory file (time x y z; the points' "
                                 "gps_time places them on it); read from the file itself for E57 poses, PCD "
                                 "VIEWPOINT, PLY sensor_x/y/z, and from <stem>_trajectory.csv beside the cloud"),
    },
    "prepare_videos": {
        "lowfps": _opt(1.0, float, "frames per second of the low-fps frame list used for mapping",
                       min=0.01),
        "max_sequence_length": _opt(1000, int, "frames per localization chunk (bounds memory)", min=10),
        "save_space": _opt(False, bool, "extract only the low-fps frames now, the rest when needed"),
        "jpeg_quality": _opt(95, int, "JPEG quality of extracted frames", min=50, max=100),
    },
    "sample_frames": {
        "total_frames": _opt(200, int, "frames (photos included) for the thorough reconstruction", min=2),
        "orientation_weight": _opt(4.0, float, "metres that a unit change of viewing direction is worth "
                                   "in the 6-D K-means", min=0.0),
        "resolution_weight": _opt(1.0, float, "exponent of the sample weight width*height/fps", min=0.0),
        "seed": _opt(0, int, "random seed of the K-means"),
    },
    "sfm": {
        "camera_model": _opt("OPENCV", str, "COLMAP model of cameras whose intrinsics are unknown",
                             choices=CAMERA_MODELS),
        "known_intrinsics": _opt("prior", str, "intrinsics from the metadata: refined, or held fixed",
                                 choices=("prior", "fixed")),
        "matcher": _opt("auto", str, "pair selection; auto: exhaustive up to exhaustive_max_images, then "
                        "spatial with GPS, else sequential",
                        choices=("auto", "exhaustive", "sequential", "spatial", "vocab_tree")),
        "exhaustive_max_images": _opt(150, int, "largest image count matched exhaustively by auto", min=2),
        "sequential_overlap": _opt(10, int, "neighbours matched in sequential and spatial matching", min=1),
        "spatial_neighbors": _opt(20, int, "nearest images by GPS matched in spatial matching", min=1),
        "vocab_tree_path": _opt("", str, "vocabulary tree file for matcher vocab_tree"),
        "mapper": _opt("incremental", str, "COLMAP mapper", choices=("incremental", "global")),
        "max_image_size": _opt(1600, int, "images are downscaled to this size for SIFT", min=100),
        "max_num_features": _opt(8192, int, "SIFT features per image", min=100),
        "min_keypoints": _opt(1000, int, "a camera whose images give fewer SIFT keypoints at COLMAP's "
                              "default threshold is extracted with a lower one (weak texture)", min=0),
        "min_model_size": _opt(10, int, "models with fewer images are reported as failed", min=3),
        "pose_against_scan": _opt(True, bool, "when the reconstruction fails, go on without a model: "
                                  "register_lidar poses each photo against the coloured scan on its own "
                                  "(its known intrinsics, the scanner's positions); false: stop"),
        "lean_mapping": _opt(True, bool, "incremental mapping with fewer bundle adjustments while the model grows "
                             "(a global one every 30 % of growth, not 10 %; at most two refinement rounds; "
                             "redundant points left out of them): 1.6-2.7x faster, the cameras as close to the "
                             "truth; false: COLMAP's defaults"),
        "final_bundle_adjustment": _opt(True, bool, "a global bundle adjustment of the largest model"),
        "refine_principal_point": _opt(True, bool, "let the final bundle adjustment refine principal "
                                       "points (many images constrain them; a fixed centre biases poses)"),
        "seed": _opt(0, int, "random seed of the mapper"),
    },
    "georegister": {
        "max_error_m": _opt(3.0, float, "RANSAC inlier distance between a camera centre and its GPS", min=0.01),
        "min_common_images": _opt(3, int, "registered frames with GPS needed to georegister", min=3),
        "min_inlier_ratio": _opt(0.5, float, "below this share of inliers the GPS is deemed too noisy",
                                 min=0.0, max=1.0),
    },
    "scale_reference": {
        "kind": _opt("none", str, "a known length giving metric scale without GPS or scan: baseline (two photos' "
                     "camera centres), image_points (two scene points, each marked in two or more photos), "
                     "model_points (two points in sfm/model's frame); docs/guide.md 'Units and scale'",
                     choices=("none", "baseline", "image_points", "model_points")),
        "distance_m": _opt(0.0, float, "the true distance between the two ends, in metres", min=0.0),
        "accuracy_m": _opt(0.0, float, "how exact distance_m is (one standard deviation, metres)", min=0.0),
        "images": _opt([], list, "baseline: the two photos as <sequence>/<frame>, e.g. [dslr/IMG_0001, dslr/IMG_0007]"),
        "point_a": _opt({}, (dict, list), "image_points: {<sequence>/<frame>: [x, y]} pixels (top-left corner 0, 0) "
                        "in two or more photos; model_points: [x, y, z]"),
        "point_b": _opt({}, (dict, list), "the other end, like point_a"),
    },
    "localize_videos": {
        "reference_frames": _opt(3, int, "registered frames on each side a frame is matched with when the "
                                 "nearest one on each side was not enough", min=1),
        "model_neighbors": _opt(6, int, "model images each low-fps frame is matched with (nearest in time "
                                "and in space)", min=1),
        "min_inliers": _opt(30, int, "PnP inliers needed to accept a frame's pose", min=6),
        "pnp_max_error_px": _opt(4.0, float, "RANSAC reprojection threshold of the pose estimation", min=0.5),
        "ratio_test": _opt(0.8, float, "SIFT ratio test of the frame-to-frame matching", min=0.1, max=1.0),
        "refine_intrinsics": _opt(True, bool, "refine each video's intrinsics on its localized frames (the "
                                  "model's points fixed), then every pose with them"),
        "intrinsics_frames": _opt(150, int, "frames, evenly spread, used to refine a video's intrinsics",
                                  min=5),
        "refine_principal_point": _opt(True, bool, "include the principal point in that refinement"),
        "keep_database": _opt(False, bool, "keep the localization database (large) for inspection"),
        "workers": _opt(0, int, "video chunks (prepare_videos.max_sequence_length frames) localized in parallel "
                        "processes (0: one per core); each chunk's poses are the same whatever the count", min=0),
    },
    "register_lidar": {
        "manual_matrix": _opt(None, str, "a 4x4 text file (CloudCompare) or MeshLab .mlp taking the "
                              "reconstruction onto the cloud: the start of the refinement (or used as given "
                              "with refine: false)", nullable=True, is_path=True),
        "refine": _opt(True, bool, "refine a manual_matrix (ICP, then the photos against the rendered scan)"),
        "accept_weak": _opt(False, bool, "go on when the photos do not confirm the registration (the verdict "
                            "stays weak in the reports and the export)"),
        "verify_photos": _opt(30, int, "registered images (spread over the model) matched against the scan "
                              "rendered at their pose, to refine and to judge the registration", min=2),
        "verify_max_error_px": _opt(3.0, float, "a photo confirms the registration when the scan, placed by "
                                    "the registration fitted on the other photos, lies this close to where "
                                    "the photo sees it (median, pixels at up to 1024 px)", min=0.1),
        "verify_min_photos": _opt(3, int, "photos that must confirm the registration", min=1),
        "verify_min_share": _opt(0.5, float, "share of the photos that match the scan that must confirm it",
                                 min=0.0, max=1.0),
        "verify_min_inliers": _opt(20, int, "photo-to-scan correspondences (PnP inliers) a photo needs to count",
                                   min=6),
        "pnp_max_error_px": _opt(3.0, float, "RANSAC threshold of the photo-to-scan poses", min=0.1),
        "image_poses": _opt(True, bool, "after the similarity, pose every registered image against the scan "
                            "on its own (an image the scan does not confirm gets no ground truth; video "
                            "frames follow the confirmed frames of their video); false: the similarity alone"),
        "pose_weak_frames": _opt(True, bool, "pose against the scan, each on its own, the video frames where the "
                                 "localization is weakest: those filter_trajectories interpolated (no pose, or an "
                                 "outlier) and those within weak_frame_margin frames of one"),
        "weak_frame_margin": _opt(15, int, "frames on either side of an interpolated frame posed with it "
                                  "(pose_weak_frames)", min=0),
        "image_min_held_out": _opt(5, int, "held-out correspondences (never fitted) an image needs to be "
                                   "confirmed against the scan", min=1),
        "image_pooled_renders": _opt(1, int, "renders of the scan whose correspondences an image's pose against "
                                     "the scan, where taken, is last fitted on, each turned a fifth of a pixel "
                                     "(their rasterization errors average out: on a close indoor scan, 8 bring a "
                                     "pose within 2 mm and 0.05 deg wherever it starts, where one render left up "
                                     "to 23 mm; about 4x slower). 1: one render; more is not yet the default: on "
                                     "the small scene's sparse scan a drone frame posed alone came out 25-35 mm "
                                     "or 80 mm off in two runs, 31-44 mm with one", min=1),
        "image_workers": _opt(1, int, "images posed against the scan in parallel processes (0: one per core; "
                              "each image's poses are the same whatever the count)", min=0),
        "joint_adjustment": _opt(True, bool, "after each image is posed on its own, adjust the confirmed images "
                                 "together: the SfM's feature tracks between them and their correspondences with "
                                 "the scan in one bundle adjustment; each keeps the adjusted pose only where its "
                                 "held-out correspondences agree with it as well"),
        "icp_min_points": _opt(500, int, "the ICP runs only when the reconstruction has this many reliable "
                               "points (fewer: the photos alone register it)", min=20),
        "initial_distance_m": _opt(2.0, float, "first ICP correspondence distance (georegistration error)",
                                   min=1e-3),
        "final_distance_m": _opt(0.02, float, "last point-to-plane ICP distance (2-3x the cloud noise)",
                                 min=1e-4),
        "max_iterations": _opt(50, int, "ICP iterations per scale", min=1),
        "icp_voxel_factor": _opt(2.0, float, "the ICP's target and its normals: the scan voxel-subsampled at "
                                 "this many final_distance_m (the coarse stages, whose distances are at least "
                                 "twice that, do not need more), its last point-to-plane stages (within 2 x "
                                 "final_distance_m) on the full-resolution points they can reach; 0: the whole "
                                 "scan throughout", min=0.0),
        "max_scale_change": _opt(0.2, float, "ICP diverged if the scale moves more than this from a "
                                 "georegistered start", min=0.0),
        "coverage_distance_m": _opt(0.1, float, "a reconstruction point farther from the cloud is unscanned",
                                    min=1e-4),
        "coverage_cell_m": _opt(2.0, float, "cell size of the unscanned-area warnings", min=0.01),
        "lidar_overlap_radius_m": _opt(0.5, float, "radius of the cloud-near-reconstruction overlap ratio",
                                       min=1e-3),
        "global_cells": _opt(40, int, "global search: the cloud's robust top-view radius in cells", min=5),
        "global_scale_factors": _opt([0.5, 0.7, 1.0, 1.4, 2.0], list, "global search: scales tried around "
                                     "the ratio of robust top-view extents"),
        "global_yaw_step_deg": _opt(10.0, float, "global search: yaw step around the up direction", min=0.5,
                                    max=90.0),
        "global_candidates": _opt(5, int, "global search: best hypotheses kept per pair of up directions", min=1),
        "global_photos": _opt(8, int, "global search: photos that judge each hypothesis", min=2),
        "global_refined": _opt(3, int, "global search: the best-judged hypotheses refined by the ICP", min=1),
        "global_hypotheses": _opt(12, int, "global search: hypotheses judged by the photos", min=1),
        "global_min_margin": _opt(0.2, float, "global search: the best hypothesis must have this share more "
                                  "photo correspondences than any different one", min=0.0, max=1.0),
    },
    "occlusion_mesh": {
        "mesh_resolution_m": _opt(0.0, float, "cloud subsampling for the mesh (0: twice the median spacing)",
                                  min=0.0),
        "visibility_distance_m": _opt(0.1, float, "a cloud point takes the visibility of a reconstruction "
                                      "point this close", min=1e-4),
        "method": _opt("delaunay", str, "delaunay: tetrahedra labelled by a visibility graph cut (closed "
                       "surface); poisson: screened Poisson on camera-oriented normals", choices=("delaunay", "poisson")),
        "camera_visibility": _opt("auto", str, "cloud points far from every SfM point take the images that see "
                                  "them directly (the nearest in their pixels when the cloud is splatted at "
                                  "each image's pose); auto: when the SfM has fewer than one point per 100 "
                                  "cloud points", choices=("auto", "on", "off")),
        "camera_visibility_images": _opt(200, int, "images giving direct visibility at most (spread over the "
                                         "model; bounds time and memory)", min=1),
        "video_frames": _opt(0, int, "localized video frames (spread over the videos) whose direct visibility "
                             "is given to the points no SfM image sees (0: none; the mesh then depends on every "
                             "video, and adding one remakes it and every depth map)", min=0),
        "scanner_rays": _opt(True, bool, "use the scanner's lines of sight (sensor positions from "
                             "prepare_lidar) as visibility, besides the cameras'"),
        "add_reconstruction_points": _opt(True, bool, "mesh the reconstruction's reliable points with the "
                                          "cloud, so that surfaces the scan missed still occlude (delaunay: "
                                          "only those farther than 2 resolutions from the cloud)"),
        "colmap_vis": _opt(False, bool, "also write the visibility in COLMAP's fused.ply + fused.ply.vis layout "
                           "(image ids of georegistered/model), e.g. for COLMAP's own mesher"),
        "memory_gb": _opt(8.0, float, "delaunay: peak memory of the graph cut (GB); above what it allows (about "
                          "1.25M mesh points for 8 GB) the mesh is built in overlapping spatial tiles, merged "
                          "without seams: the peak follows this budget, not the scan (times parallel_tiles)", min=1.0),
        "parallel_tiles": _opt(1, int, "delaunay tiles cut at the same time on the executor's workers: the "
                               "peak memory is this many times memory_gb (on one machine: local workers or a "
                               "LocalCluster; on a cluster, per worker: memory_gb)", min=1),
        "tile_overlap": _opt(40.0, float, "delaunay tiles: each tile also meshes the points this many mesh "
                             "resolutions around its core, and keeps only its core's triangles", min=2.0),
        "footprint_px": _opt(2.0, float, "mesh voxels of this many pixels of the nearest SfM camera (its "
                             "distance over its focal length), never finer than mesh_resolution_m: detail where "
                             "cameras look closely, few points where they see from afar (0: uniform voxels)",
                             min=0.0),
        "max_coarsening": _opt(8.0, float, "footprint_px: mesh voxels at most this many times mesh_resolution_m",
                               min=1.0),
        "max_rays_per_point": _opt(8, int, "delaunay: camera rays per point at most", min=1),
        "quality_weight": _opt(0.01, float, "delaunay: weight of the surface-quality term against one ray's "
                               "vote", min=0.0),
        "unseen_matter_weight": _opt(1.0, float, "delaunay: tetrahedra no ray crosses lean to matter with this "
                                     "weight (one ray's vote is 1), closing scan holes cameras saw", min=0.0),
        "unseen_ray_length": _opt(5.0, float, "delaunay: points no camera sees vote along their normal over "
                                  "this many resolutions, so that they still make matter (0: no vote)", min=0.0),
        "poisson_max_depth": _opt(11, int, "largest octree depth of the Poisson reconstruction", min=6, max=13),
        "poisson_density_quantile": _opt(0.002, float, "vertices of lower Poisson density are trimmed",
                                         min=0.0, max=0.5),
        "max_triangle_distance": _opt(3.0, float, "triangles farther from the cloud than this many local "
                                      "point spacings (at least resolutions) are removed", min=0.5),
        "splat_threshold_m": _opt(0.05, float, "cloud points farther than this from the mesh become splats",
                                  min=0.0),
        "max_splat_size_m": _opt(0.1, float, "largest splat half size", min=1e-4),
    },
    "render_depth": {
        "occlusion_depth_threshold_m": _opt(0.01, float, "a cloud point is visible when at most this far "
                                            "behind the occlusion surface", min=0.0),
        "confidence": _opt(False, bool, "also write per-pixel confidence: visible points per pixel and the "
                           "distance to the nearest occlusion depth jump"),
        "workers": _opt(1, int, "frames rendered in parallel processes (0: one per core); ray casting "
                        "already uses every core, so on few cores 1 is as fast", min=0),
        "min_views": _opt(2, int, "cloud points fewer frames than this see unoccluded give no ground truth "
                          "(0 or 1: keep all)", min=0),
        "without_occluder": _opt("drop", str, "cloud points in pixels where the occlusion geometry has a "
                                 "hole: dropped (safe) or kept", choices=("drop", "keep")),
        "boundary_mask_px": _opt(4, int, "mask ground truth this many pixels behind occlusion depth jumps "
                                 "and behind visible foreground points (0: no mask)", min=0),
        "boundary_relative_depth": _opt(0.02, float, "a jump: depth range over the neighbourhood above "
                                        "this fraction of the depth", min=0.0),
        "density": _opt("sparse", str, "sparse: the visible scan points' own depth (exact); dense: also the "
                        "occlusion surface's depth where scan points support it (measured/<frame>.png marks "
                        "the scan points' pixels)", choices=("sparse", "dense")),
        "dense_support": _opt(2.0, float, "dense: a surface pixel needs a visible scan point within this many "
                              "local point spacings (3-D) of its surface point", min=0.1),
    },
    "render_flow": {
        "strides": _opt([1], list, "optical-flow ground truth from video frame t to t+k for each k listed "
                        "(1: consecutive frames; []: no flow)", min=1),
        "occlusion_relative_tolerance": _opt(0.02, float, "a moved pixel is seen in frame t+k when its depth "
                                             "is within this fraction of t+k's occlusion depth there", min=0.0),
    },
    "export": {
        "formats": _opt(["kitti"], list, "dataset formats: kitti (the dataset itself, always written), colmap "
                        "(undistorted model + images), nerfstudio (transforms.json), tum (RGB-D layout), eth3d "
                        "(raw float depth)", choices=("kitti", "colmap", "nerfstudio", "tum", "eth3d")),
        "flow_files": _opt(["png", "npy"], list, "the optical flow's files per frame pair: png (KITTI flow, "
                           "about 0.4 byte a pixel) and npy (float32 u, v: 8 bytes a pixel, 20 times the PNG; "
                           "rdc eval --flow reads either)", choices=("png", "npy")),
        "kitti_png": _opt(False, bool, "also write KITTI depth PNGs (uint16, depth * 256, 0 invalid)"),
        "output_width": _opt(0, int, "resize images to this width (depth min-pooled, intrinsics scaled; "
                             "0: native size)", min=0),
        "video": _opt(True, bool, "write visualization.mp4 per sequence (image, depth, blend, occlusion)"),
        "undistort": _opt(False, bool, "also write <sequence>_pinhole/: images and depth resampled into a "
                          "PINHOLE camera (no lens distortion), its intrinsics, the same poses"),
    },
    "eval_subset": {
        "min_displacement_m": _opt(0.01, float, "frames moving less than this to the next one are left out "
                                   "(their flight-path vector is undefined)", min=0.0),
        "max_rotation_deg": _opt(10.0, float, "frames turning more than this to the next one are left out",
                                 min=0.0),
        "forward_only": _opt(False, bool, "keep only frames moving forward (flight-path vector in front)"),
        "exclude_interpolated": _opt(True, bool, "leave out frames whose pose was interpolated"),
        "max_frames": _opt(0, int, "random subsample of this many frames (0: all)", min=0),
        "seed": _opt(0, int, "seed of the random subsample"),
        "include_photos": _opt(False, bool, "also list the photo groups' frames with ground truth (no motion, so "
                               "no flight-path vector and no motion filter)"),
    },
    "filter_trajectories": {
        "filter_time": _opt(1.0, float, "Savitzky-Golay window length in seconds", min=0.0),
        "polynomial_order": _opt(2, int, "Savitzky-Golay polynomial order", min=0, max=5),
        "threshold_t": _opt(0.1, float, "outlier when the centre is this far (m) from the smoothed one",
                            min=0.0),
        "threshold_r": _opt(0.02, float, "outlier when the rotation is this far (rad) from the smoothed one",
                            min=0.0),
        "smooth": _opt(True, bool, "export the smoothed poses (else raw poses, outliers interpolated)"),
    },
}

_TYPE_NAMES = {int: "int", float: "float", str: "str", bool: "bool", list: "list", dict: "mapping"}


def _type_name(type_) -> str:
    types = type_ if isinstance(type_, tuple) else (type_,)
    return " or ".join(_TYPE_NAMES.get(t, t.__name__) for t in types)


def _check_value(key_path: str, option: Option, value: Any) -> Any:
    if value is None:
        if option.nullable:
            return None
        raise ConfigError(f"{key_path}: expected {_type_name(option.type)}, got null")
    types = option.type if isinstance(option.type, tuple) else (option.type,)
    if float in types and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    ok = isinstance(value, types) and not (isinstance(value, bool) and bool not in types)
    if not ok:
        raise ConfigError(f"{key_path}: expected {_type_name(option.type)}, got {value!r}")
    numbers = value if isinstance(value, list) else [value]
    if any(isinstance(v, float) and not math.isfinite(v) for v in numbers):
        raise ConfigError(f"{key_path}: expected finite numbers, got {value!r}")
    for item in (value if isinstance(value, list) else [value]):  # a list's bounds and choices hold per item
        if option.choices is not None and item not in option.choices:
            choices = ", ".join(repr(c) for c in option.choices)
            raise ConfigError(f"{key_path}: expected one of {choices}, got {item!r}")
        if option.min is not None and _below(item, option.min):
            raise ConfigError(f"{key_path}: must be >= {option.min}, got {item!r}")
        if option.max is not None and _below(option.max, item):
            raise ConfigError(f"{key_path}: must be <= {option.max}, got {item!r}")
    return value


def _below(value: Any, bound: float) -> bool:
    try:
        return value < bound
    except TypeError:  # a list item that is not a number: its type is the step's to check
        return False


def _merge(schema: dict, user: Any, prefix: str) -> dict:
    if user is None:
        user = {}
    if not isinstance(user, dict):
        raise ConfigError(f"{prefix or 'config'}: expected a mapping, got {user!r}")
    merged = {}
    for key in user:
        if key not in schema:
            where = f"{prefix}.{key}" if prefix else str(key)
            near = difflib.get_close_matches(str(key), list(schema), n=1, cutoff=0.5)
            hint = f" (did you mean '{near[0]}'?)" if near else ""
            raise ConfigError(f"{where}: unknown key{hint}")
    for key, spec in schema.items():
        key_path = f"{prefix}.{key}" if prefix else key
        if isinstance(spec, dict):
            merged[key] = _merge(spec, user.get(key), key_path)
        else:
            merged[key] = _check_value(key_path, spec, user.get(key, spec.default))
    return merged


def _resolve_paths(schema: dict, values: dict, base: Path) -> None:
    for key, spec in schema.items():
        if isinstance(spec, dict):
            _resolve_paths(spec, values[key], base)
        elif spec.is_path and values[key] is not None:
            values[key] = str((base / Path(values[key]).expanduser()).resolve())


def validate(user: Any, base_dir: Path) -> dict:
    """Merge `user` over the defaults, check every value and make paths absolute."""
    values = _merge(SCHEMA, user, "")
    _resolve_paths(SCHEMA, values, base_dir)
    return values


def load_config(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: config file not found")
    try:
        user = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" line {mark.line + 1}" if mark is not None else ""
        raise ConfigError(f"{path}:{where} not valid YAML ({getattr(exc, 'problem', exc)})") from None
    values = validate(user, path.parent.resolve())
    if values["input"] is None:
        raise ConfigError("input: required, the folder holding Lidar/, Pictures/ and Videos/")
    values["_config_path"] = str(path.resolve())
    from rdc.validate import first_error, path_problems

    first_error(path_problems(values, existence=False))
    return values


_ABSENT = object()


def jsonable(value: Any) -> Any:
    """`value` as a step manifest records it (JSON types; paths and other objects as strings)."""
    return json.loads(json.dumps(value, default=str))


def changed_options(recorded: dict, config: dict, keys: tuple[str, ...]) -> list[str]:
    """Dotted paths of the options under `keys` whose value in `config` differs from `recorded` (a
    step manifest's "config"). An option the recorded run did not have (a newer rdc's) changes
    nothing while it holds its default: upgrading must not rerun a finished workspace; one the
    running code no longer has is ignored (its behaviour is the code's, as any other code change)."""
    changes: list[str] = []
    for key in keys:
        _changes(SCHEMA.get(key), recorded.get(key, _ABSENT), jsonable(config.get(key)), key, changes)
    return changes


def _changes(spec: Any, old: Any, new: Any, path: str, out: list[str]) -> None:
    if old is _ABSENT:
        if not _holds_default(spec, new):
            out.append(path)
    elif isinstance(old, dict) and isinstance(new, dict):
        section = spec if isinstance(spec, dict) else {}
        for key, value in new.items():
            _changes(section.get(key), old.get(key, _ABSENT), value, f"{path}.{key}", out)
    elif old != new:
        out.append(path)


def _holds_default(spec: Any, value: Any) -> bool:
    if isinstance(spec, Option):
        return jsonable(spec.default) == value
    if isinstance(spec, dict) and isinstance(value, dict):
        return all(_holds_default(spec.get(key), item) for key, item in value.items())
    return False


def section_hash(config: dict, keys: tuple[str, ...]) -> str:
    """Digest of the config values a step depends on (dotted top-level keys)."""
    chosen = {key: config.get(key) for key in keys}
    text = json.dumps(chosen, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _yaml_scalar(value: Any) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=1000).strip().removesuffix("...").strip()


def _dump(schema: dict, indent: int, lines: list[str]) -> None:
    pad = "  " * indent
    for key, spec in schema.items():
        if isinstance(spec, dict):
            lines.append("")
            lines.append(f"{pad}{key}:")
            _dump(spec, indent + 1, lines)
            continue
        extra = []
        if spec.choices:
            extra.append("one of " + ", ".join(str(c) for c in spec.choices))
        if spec.min is not None:
            extra.append(f">= {spec.min}")
        if spec.max is not None:
            extra.append(f"<= {spec.max}")
        suffix = f" [{_type_name(spec.type)}{'; ' + '; '.join(extra) if extra else ''}]"
        lines.append(f"{pad}# {spec.doc}{suffix}")
        lines.append(f"{pad}{key}: {_yaml_scalar(spec.default)}")


def defaults_yaml() -> str:
    """The full default config as commented YAML (what `rdc config --defaults` prints)."""
    lines = ["# rdc scene config: every option with its default. Paths are relative to this file."]
    _dump(SCHEMA, 0, lines)
    return "\n".join(lines) + "\n"
