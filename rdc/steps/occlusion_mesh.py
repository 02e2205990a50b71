"""occlusion_mesh: a surface that hides what cameras cannot see, built from the unordered cloud.

Visibility transfer: each cloud point (subsampled at `mesh_resolution_m`) takes the images that see
the nearest reconstruction point within `visibility_distance_m`; where the SfM is sparse, the images
that see it directly (the cloud splatted at each image's pose), and with `video_frames`, localized
video frames beyond the SfM's too. The scanner's position of each point, when known, adds its line
of sight. Its PCA normal is oriented towards those cameras and the scanner (for points nothing
sees, like their nearest oriented neighbour).

Default method `delaunay` (Labatut et al. 2009): the points' tetrahedra are labelled free or matter
by a graph cut over the point-camera rays (rdc.geometry.delaunay_mesh); the surface is closed, so a
camera never sees through it. Points no camera sees vote along their oriented normal over a short
distance, so that scanned but unseen surfaces still make matter. Alternative `poisson`: screened
Poisson on the oriented normals (what makes Poisson usable on an unordered cloud), trimmed where its
density is low and where it strays from the cloud. With both, cloud points still far from the mesh
(thin poles, chair legs) become splats: oriented squares with the 4th-neighbour distance as half size.

Writes `occlusion/`: mesh.ply, splats.ply, visibility.npz (points, offsets, image ids, image
names), report.json (triangles, splats, cloud-to-mesh distance histogram).
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import open3d as o3d
import pycolmap
from scipy.spatial import cKDTree

from rdc.errors import UserError
from rdc.geometry.cloud_ops import to_open3d
from rdc.geometry.camera import CameraModel
from rdc.geometry.delaunay_mesh import rays_of
from rdc.geometry.image_to_scan import scaled_camera
from rdc.geometry.scan_view import visible_points
from rdc.geometry.poses import camera_center
from rdc.geometry.sim3 import Sim3
from rdc.geometry.tiled_mesh import footprint_subsample_index, tile_point_budget, tiled_graph_cut
from rdc.io.colmap import write_fused_vis
from rdc.io.pointcloud import ground_truth_cloud_dir, read_point_cloud, write_ply
from rdc.io.scan_poses import ScanPoses
from rdc.step import Context, Step

log = logging.getLogger("rdc.occlusion_mesh")


def reconstruction_visibility(reconstruction: pycolmap.Reconstruction, lidar_from_model: Sim3,
                              min_track: int = 0, max_error_px: float = np.inf):
    """Model points in the lidar frame, their observing image ids (CSR), and camera centres by id."""
    xyz, offsets, ids = [], [0], []
    for point in reconstruction.points3D.values():
        if point.track.length() < min_track or point.error > max_error_px:
            continue
        xyz.append(point.xyz)
        seen = sorted({element.image_id for element in point.track.elements})
        ids.extend(seen)
        offsets.append(len(ids))
    centers = {image_id: lidar_from_model.apply(reconstruction.image(image_id).projection_center())
               for image_id in reconstruction.reg_image_ids()}
    return lidar_from_model.apply(np.array(xyz).reshape(-1, 3)), np.array(offsets), np.array(ids, int), centers


def transfer_visibility(cloud_xyz, model_xyz, offsets, ids, max_distance):
    """For each cloud point, the observing images of its nearest model point (CSR; empty if far)."""
    if not len(model_xyz):
        return np.zeros(len(cloud_xyz) + 1, int), np.zeros(0, int)
    distance, nearest = cKDTree(model_xyz).query(cloud_xyz, distance_upper_bound=max_distance, workers=-1)
    found = np.isfinite(distance)
    counts = np.zeros(len(cloud_xyz), int)
    counts[found] = offsets[nearest[found] + 1] - offsets[nearest[found]]
    out_offsets = np.concatenate([[0], np.cumsum(counts)])
    owner = np.repeat(np.arange(len(cloud_xyz)), counts)  # each output entry's cloud point
    rank = np.arange(out_offsets[-1]) - out_offsets[owner]  # and its place in that point's list
    return out_offsets, ids[offsets[nearest[owner]] + rank]


SPARSE_RECONSTRUCTION_RATIO = 100  # cloud points per reconstruction point beyond which the SfM is sparse


def use_camera_visibility(setting: str, reconstruction_points: int, cloud_points: int) -> bool:
    """Direct visibility where the reconstruction is too sparse to lend its own (auto): measured, it
    took a real room with 328 SfM points for 500k cloud points from 26-35 % to 34-38 % of the
    sensor's pixels with GT, but raised ghosts on the outdoor synthetic scene (12k SfM points for
    125k cloud points: 0.03 % -> 0.15 %), where the SfM already sees enough."""
    if setting == "auto":
        return reconstruction_points * SPARSE_RECONSTRUCTION_RATIO < cloud_points
    return setting == "on"


def spread(items: list, count: int) -> list:
    """At most `count` of `items`, evenly spread."""
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, min(count, len(items))).astype(int))] \
        if items else []


def model_views(reconstruction: pycolmap.Reconstruction, lidar_from_model: Sim3, max_images: int) -> list:
    """(image id, camera, cam_from_world in the cloud frame, centre, name) of at most `max_images`
    registered images, evenly spread."""
    views = []
    for image_id in spread(sorted(reconstruction.reg_image_ids()), max_images):
        image = reconstruction.image(image_id)
        pose = lidar_from_model.transform_cam_from_world(np.asarray(image.cam_from_world().matrix()))
        views.append((image_id, CameraModel.from_pycolmap(image.camera), pose, -pose[:, :3].T @ pose[:, 3],
                      image.name))
    return views


def views_beyond_model(scan_poses: ScanPoses, first_id: int) -> list:
    """model_views of the photos posed against the scan with no model holding them (the SfM made
    none), numbered from `first_id` on."""
    return [(first_id + k, camera, pose, camera_center(pose), name)
            for k, (name, camera, pose) in enumerate(scan_poses.without_model())]


def video_frame_views(trajectories: Path, lidar_from_model: Sim3, max_frames: int, first_id: int) -> list:
    """model_views of the localized videos' frames: `max_frames` in all, shared by the videos in
    proportion to their frames, numbered from `first_id` on (after the SfM's image ids)."""
    models = [pycolmap.Reconstruction(str(d / "model")) for d in sorted(trajectories.iterdir())
              if (d / "model").is_dir()]
    total = sum(m.num_reg_images() for m in models) or 1
    views = []
    for model in models:
        share = max(1, round(max_frames * model.num_reg_images() / total))
        views += [(first_id + len(views) + k, *view[1:])
                  for k, view in enumerate(model_views(model, lidar_from_model, share))]
    return views


def direct_visibility(points: np.ndarray, views: list, resolution: float, progress=lambda items, *a, **k: items,
                      label: str = "visibility from the cameras"):
    """(offsets, image ids) CSR of the points each view sees directly: the nearest point in its
    pixel of the cloud splatted at the view's pose (each at up to 1024 px: memory bounded by views x
    pixels)."""
    owners, seen_by = [], []
    for image_id, camera, pose, _, _ in progress(views, label, unit="image"):
        camera, _ = scaled_camera(camera)
        visible = visible_points(points, camera, pose, resolution)
        owners.append(visible)
        seen_by.append(np.full(len(visible), image_id))
    owner = np.concatenate(owners) if owners else np.zeros(0, int)
    image_ids = np.concatenate(seen_by) if seen_by else np.zeros(0, int)
    order = np.argsort(owner, kind="stable")
    counts = np.bincount(owner, minlength=len(points))
    return np.concatenate([[0], np.cumsum(counts)]), image_ids[order]


def merge_visibility(offsets_a, ids_a, offsets_b, ids_b):
    """Points without visibility in the first CSR list take theirs from the second: the SfM's own
    observations where it has them (measured on the outdoor scenes: adding direct visibility to
    points the SfM already sees raised ghosts from 0.03 % to 0.23 %), direct visibility elsewhere."""
    owner_a = np.repeat(np.arange(len(offsets_a) - 1), np.diff(offsets_a))
    owner_b = np.repeat(np.arange(len(offsets_b) - 1), np.diff(offsets_b))
    unseen_b = np.diff(offsets_a)[owner_b] == 0
    owner = np.concatenate([owner_a, owner_b[unseen_b]])
    pairs = np.unique(np.stack([owner, np.concatenate([ids_a, ids_b[unseen_b]])], axis=1), axis=0)
    counts = np.bincount(pairs[:, 0], minlength=len(offsets_a) - 1)
    return np.concatenate([[0], np.cumsum(counts)]), pairs[:, 1]


def oriented_normals(cloud_xyz, offsets, ids, centers, resolution, sensor=None):
    """PCA normals turned towards the cameras and the scanner that see each point; points nothing
    sees follow their nearest seen neighbour. Returns the normals and the seen mask."""
    pcd = to_open3d(cloud_xyz)
    pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * resolution, max_nn=30))
    normals = np.asarray(pcd.normals).copy()
    counts = np.diff(offsets)
    seen = counts > 0
    center_table = np.zeros((max(centers) + 1, 3))
    for image_id, center in centers.items():
        center_table[image_id] = center
    owner = np.repeat(np.arange(len(cloud_xyz)), counts)
    view_sum = np.zeros_like(cloud_xyz)
    np.add.at(view_sum, owner, center_table[ids] - cloud_xyz[owner])
    if sensor is not None:
        scanned = np.isfinite(sensor).all(axis=1)
        view_sum[scanned] += sensor[scanned] - cloud_xyz[scanned]
        seen |= scanned
    flip = seen & (np.einsum("ij,ij->i", normals, view_sum) < 0)
    normals[flip] *= -1
    if seen.any() and (~seen).any():  # unseen points follow their nearest seen neighbour
        # (measured: better than facing the nearest camera, 3.2 % ghost pixels against 4.8 %)
        _, nearest = cKDTree(cloud_xyz[seen]).query(cloud_xyz[~seen], workers=-1)
        reference = normals[seen][nearest]
        unseen = np.flatnonzero(~seen)
        normals[unseen[np.einsum("ij,ij->i", normals[unseen], reference) < 0]] *= -1
    return normals, seen


def poisson_mesh(cloud_xyz, normals, section, resolution):
    pcd = to_open3d(cloud_xyz)
    pcd.normals = o3d.utility.Vector3dVector(normals)
    extent = float(np.max(cloud_xyz.max(axis=0) - cloud_xyz.min(axis=0)))
    depth = int(np.clip(np.ceil(np.log2(extent / resolution)), 6, section["poisson_max_depth"]))
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, section["poisson_density_quantile"]))
    # Poisson closes surfaces where there is no data: drop the triangles away from the cloud, "away"
    # measured against the local sampling, so that sparse far-range scan areas keep their surface.
    vertices, triangles = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    centroids = vertices[triangles].mean(axis=1)
    tree = cKDTree(cloud_xyz)
    local_spacing = tree.query(cloud_xyz, k=5, workers=-1)[0][:, -1]
    distance, nearest = tree.query(centroids, workers=-1)
    limit = section["max_triangle_distance"] * np.maximum(resolution, local_spacing[nearest])
    mesh.remove_triangles_by_mask(distance > limit)
    mesh.remove_unreferenced_vertices()
    return mesh, depth


def splats(cloud_xyz, mesh, section, resolution):
    """Oriented squares for the cloud points the mesh misses."""
    scene = o3d.t.geometry.RaycastingScene()
    if len(mesh.triangles):
        scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(mesh))
        distance = scene.compute_distance(o3d.core.Tensor(cloud_xyz.astype(np.float32))).numpy()
    else:
        distance = np.full(len(cloud_xyz), np.inf)
    far = distance > section["splat_threshold_m"]
    points = cloud_xyz[far]
    if len(points) == 0:
        return o3d.geometry.TriangleMesh(), distance
    tree = cKDTree(cloud_xyz)
    neighbour_distance, neighbours = tree.query(points, k=min(8, len(cloud_xyz)), workers=-1)
    half = np.minimum(neighbour_distance[:, min(4, neighbour_distance.shape[1] - 1)], section["max_splat_size_m"])
    local = cloud_xyz[neighbours] - cloud_xyz[neighbours].mean(axis=1, keepdims=True)
    _, _, vt = np.linalg.svd(local)
    u_axis, v_axis = vt[:, 0], vt[:, 1]  # the splat's plane: the two main directions
    corners = np.stack([points + half[:, None] * (su * u_axis + sv * v_axis)
                        for su, sv in ((-1, -1), (1, -1), (1, 1), (-1, 1))], axis=1)
    vertices = corners.reshape(-1, 3)
    base = 4 * np.arange(len(points))[:, None]
    triangles = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    splat_mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(vertices), o3d.utility.Vector3iVector(triangles))
    return splat_mesh, distance


def camera_footprints(reconstruction: pycolmap.Reconstruction, lidar_from_model: Sim3):
    """The registered images' centres in the cloud frame and their focal lengths (pixels)."""
    image_ids = sorted(reconstruction.reg_image_ids())
    centers = np.array([lidar_from_model.apply(reconstruction.image(i).projection_center()) for i in image_ids])
    focal = np.array([np.diag(CameraModel.from_pycolmap(reconstruction.image(i).camera).calibration_matrix())[:2].max()
                      for i in image_ids])
    return centers.reshape(-1, 3), focal


def mesh_input(ctx: Context, section, resolution):
    """Subsampled cloud points (+ reconstruction points where the scan lacks), their visibility (CSR
    of image ids), the camera centres by image id, the image names by id, and the scanner's
    position for each point (NaN where unknown; None without any)."""
    cloud = read_point_cloud(ground_truth_cloud_dir(ctx.read("lidar"), ctx.read("registration")) / "cloud.ply")
    lidar_from_model = Sim3.from_matrix(np.loadtxt(ctx.read("registration") / "lidar_from_model.txt"))
    reconstruction = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
    model_xyz, model_offsets, model_ids, centers = reconstruction_visibility(reconstruction, lidar_from_model)
    first_id = max(list(reconstruction.images.keys()), default=0) + 1
    beyond = views_beyond_model(ScanPoses(ctx.read("registration")), first_id)
    footprint_centers, footprint_focal = camera_footprints(reconstruction, lidar_from_model)
    footprint_centers = np.vstack([footprint_centers] + [view[3][None] for view in beyond])
    footprint_focal = np.concatenate([footprint_focal] + [[np.diag(view[1].calibration_matrix())[:2].max()]
                                                          for view in beyond])
    subsample = footprint_subsample_index(cloud.xyz, resolution, footprint_centers, footprint_focal,
                                          section["footprint_px"], section["max_coarsening"])
    log.info(f"{len(subsample)} of {len(cloud)} cloud points to mesh (voxels of {section['footprint_px']:g} px "
             f"of the nearest camera, {resolution:.3g} to {resolution * section['max_coarsening']:.3g} m)")
    points = cloud.xyz[subsample]
    sensor = cloud.sensor[subsample] if cloud.sensor is not None and section["scanner_rays"] else None
    del cloud
    frame_names = {image_id: reconstruction.image(image_id).name for image_id in centers}
    offsets, ids = transfer_visibility(points, model_xyz, model_offsets, model_ids,
                                       section["visibility_distance_m"])
    if use_camera_visibility(section["camera_visibility"], len(model_xyz), len(points)):
        log.info(f"{len(model_xyz)} reconstruction points for {len(points)} cloud points: visibility from the "
                 "cameras directly too (occlusion_mesh.camera_visibility)")
        views = model_views(reconstruction, lidar_from_model, section["camera_visibility_images"])
        views += spread(beyond, max(section["camera_visibility_images"] - len(views), 0))
        offsets, ids = merge_visibility(offsets, ids, *direct_visibility(points, views, resolution, ctx.progress))
        centers.update({view[0]: view[3] for view in beyond})
        frame_names.update({view[0]: view[4] for view in beyond})
    if section["video_frames"] > 0:  # the localized frames beyond the SfM's: issue 14's visibility
        views = video_frame_views(ctx.read("trajectories"), lidar_from_model, section["video_frames"],
                                  max(centers, default=0) + 1)
        offsets, ids = merge_visibility(offsets, ids, *direct_visibility(points, views, resolution, ctx.progress,
                                                                         "visibility from the video frames"))
        centers.update({view[0]: view[3] for view in views})
        frame_names.update({view[0]: view[4] for view in views})
    if section["add_reconstruction_points"] and ctx.config["lidar"] != "none":
        # Surfaces the cameras saw but the scan missed still have to occlude: the reconstruction's
        # reliable points join the mesh input, with their own visibility. The Delaunay surface
        # passes through its vertices, so there only where the scan has nothing (the SfM points'
        # centimetres of noise would otherwise hide the scan's own points).
        sfm_xyz, sfm_offsets, sfm_ids, _ = reconstruction_visibility(reconstruction, lidar_from_model, 3, 2.0)
        if section["method"] == "delaunay":
            gap = 2 * resolution
            far = cKDTree(points).query(sfm_xyz, distance_upper_bound=gap, workers=-1)[0] > gap
            counts = np.diff(sfm_offsets)
            sfm_ids = sfm_ids[np.repeat(far, counts)]
            sfm_xyz, sfm_offsets = sfm_xyz[far], np.concatenate([[0], np.cumsum(counts[far])])
        points = np.vstack([points, sfm_xyz])
        offsets = np.concatenate([offsets, offsets[-1] + sfm_offsets[1:]])
        ids = np.concatenate([ids, sfm_ids])
        if sensor is not None:
            sensor = np.vstack([sensor, np.full(sfm_xyz.shape, np.nan)])
    return points, offsets, ids, centers, frame_names, sensor


def graph_cut_mesh(points, offsets, ids, centers, normals, seen, section, resolution, sensor=None,
                   progress=lambda items, *a, **k: items, executor=None):
    if len(points) < 100:
        raise UserError(f"only {len(points)} points to mesh (after subsampling at {resolution:.3g} m): "
                        "lower occlusion_mesh.mesh_resolution_m, or check the cloud")
    ray_point, ray_end = rays_of(points, offsets, ids, centers, section["max_rays_per_point"])
    if sensor is not None:  # the scanner's lines of sight: exact, and one per point
        scanned = np.flatnonzero(np.isfinite(sensor).all(axis=1))
        ray_point = np.concatenate([ray_point, scanned])
        ray_end = np.vstack([ray_end, sensor[scanned]])
    if section["unseen_ray_length"] > 0:
        unseen = np.flatnonzero(~seen)
        ray_point = np.concatenate([ray_point, unseen])
        ray_end = np.vstack([ray_end, points[unseen] + section["unseen_ray_length"] * resolution * normals[unseen]])
    triangles, report = tiled_graph_cut(points, ray_point, ray_end, resolution,
                                        tile_point_budget(section["memory_gb"]), section["tile_overlap"] * resolution,
                                        progress, executor, section["parallel_tiles"],
                                        quality_weight=section["quality_weight"],
                                        unseen_matter_weight=section["unseen_matter_weight"])
    used = np.unique(triangles)
    remap = np.full(len(points), -1, np.int64)
    remap[used] = np.arange(len(used))
    mesh = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(points[used]),
                                     o3d.utility.Vector3iVector(remap[triangles]))
    return mesh, report


def run(ctx: Context) -> None:
    section = ctx.section
    resolution = section["mesh_resolution_m"]
    if resolution <= 0:
        cloud_dir = ground_truth_cloud_dir(ctx.read("lidar"), ctx.read("registration"))
        summary = json.loads((cloud_dir / "summary.json").read_text())
        resolution = max(2 * summary["median_spacing_m"], 0.005)
    points, offsets, ids, centers, names, sensor = mesh_input(ctx, section, resolution)
    normals, seen = oriented_normals(points, offsets, ids, centers, resolution, sensor)
    if section["method"] == "delaunay":
        mesh, method_report = graph_cut_mesh(points, offsets, ids, centers, normals, seen, section, resolution,
                                             sensor, ctx.progress, ctx.executor)
    else:
        mesh, depth = poisson_mesh(points, normals, section, resolution)
        method_report = {"poisson_depth": depth}
    splat_mesh, distance = splats(points, mesh, section, resolution)
    out = ctx.output("occlusion", directory=True)
    o3d.io.write_triangle_mesh(str(out / "mesh.ply"), mesh)
    o3d.io.write_triangle_mesh(str(out / "splats.ply"), splat_mesh)
    np.savez_compressed(out / "visibility.npz", points=points.astype(np.float32), offsets=offsets, image_ids=ids,
                        known_ids=np.array(list(names)), known_names=np.array(list(names.values())))
    if section["colmap_vis"]:  # the images of georegistered/model only (not the video frames beyond)
        write_ply(out / "fused.ply", points)
        model = pycolmap.Reconstruction(str(ctx.read("georegistered") / "model"))
        in_model = np.isin(ids, np.array(model.reg_image_ids(), int))
        owner = np.repeat(np.arange(len(points)), np.diff(offsets))
        kept_offsets = np.concatenate([[0], np.cumsum(np.bincount(owner[in_model], minlength=len(points)))])
        write_fused_vis(out / "fused.ply.vis", kept_offsets, ids[in_model])
    finite = distance[np.isfinite(distance)]
    hist, edges = np.histogram(np.clip(finite, 0, 10 * resolution), bins=20)
    report = {"method": section["method"], "resolution_m": resolution, **method_report,
              "points": len(points), "points_seen": int(seen.sum()),
              "points_with_scanner_ray": int(np.isfinite(sensor).all(axis=1).sum()) if sensor is not None else 0,
              "triangles": len(mesh.triangles),
              "splats": len(splat_mesh.triangles) // 2,
              "median_cloud_to_mesh_m": float(np.median(finite)) if len(finite) else None,
              "distance_histogram": {"edges_m": edges.tolist(), "counts": hist.tolist()}}
    (out / "report.json").write_text(json.dumps(report, indent=2))
    ctx.report.update({k: report[k] for k in ("method", "triangles", "splats", "points_seen", "points",
                                              "points_with_scanner_ray")})
    log.info(f"occlusion mesh ({section['method']}): {report['triangles']} triangles, {report['splats']} splats, "
             f"{seen.mean():.0%} of {len(points)} points with visibility")


STEP = Step(
    name="occlusion_mesh",
    doc="occlusion mesh from the cloud: visibility transfer, Delaunay graph cut (or Poisson), splats",
    run=run,
    config_keys=("occlusion_mesh", "lidar"),
    reads=("lidar", "registration", "georegistered"),
    # the videos' frames only when asked: adding a video then remakes the mesh (and every depth map)
    optional_reads=(("trajectories", "occlusion_mesh.video_frames"),),
    writes=("occlusion",),
)
