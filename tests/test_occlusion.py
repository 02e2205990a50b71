"""The occlusion geometry and the pipeline's ground truth against the synthetic truth."""

import json
from pathlib import Path

import numpy as np
import open3d as o3d
import yaml

from rdc.eval.truth import compare_folders
from rdc.io.cameras import read_camera_yaml
from rdc.io.poses import read_poses_txt


def _local_offset(root: Path, ws: Path) -> np.ndarray:
    geo = yaml.safe_load((root / "truth" / "geo.yaml").read_text())
    return np.array(geo["origin_m"]) - np.loadtxt(ws / "centroid.txt")


def _distance_to(mesh_path: Path):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(mesh_path))))
    return lambda pts: scene.compute_distance(o3d.core.Tensor(np.asarray(pts, np.float32))).numpy()


def test_mesh_lies_on_the_seen_true_surface(synth_small, synth_small_rendered, capsys):
    ws = Path(synth_small_rendered["workspace"])
    report = json.loads((ws / "occlusion" / "report.json").read_text())
    offset = _local_offset(synth_small, ws)
    seq = synth_small / "truth" / "dslr"
    names = (seq / "frames.txt").read_text().split()
    poses = read_poses_txt(seq / "cam_from_world.txt")
    rays = read_camera_yaml(seq / "camera.yaml").pixel_rays().reshape(-1, 3)
    rng = np.random.default_rng(0)
    seen = []
    for index in range(0, len(names), 4):  # true surface points the cameras see
        depth = np.load(seq / f"{names[index]}.npy").ravel()
        pick = rng.choice(np.flatnonzero(np.isfinite(depth)), 3000, replace=False)
        cam = rays[pick] * depth[pick, None]
        seen.append((cam - poses[index][:, 3]) @ poses[index][:, :3] + offset)
    distance = _distance_to(ws / "occlusion" / "mesh.ply")(np.concatenate(seen))
    with capsys.disabled():
        print(f"\nseen true surface to mesh: median {np.median(distance) * 1000:.1f} mm "
              f"(resolution {report['resolution_m'] * 1000:.1f} mm), p90 {np.quantile(distance, 0.9) * 1000:.1f} mm")
    assert np.median(distance) < report["resolution_m"] / 2


def test_mesh_does_not_fill_free_space(synth_small, synth_small_rendered, capsys):
    """Probes on the true camera rays in front of the true surface (seen free space, > 0.3 m from
    any true surface): the mesh must neither pass through them nor enclose them."""
    ws = Path(synth_small_rendered["workspace"])
    report = json.loads((ws / "occlusion" / "report.json").read_text())
    rng = np.random.default_rng(1)
    probes = []
    for sequence in ("dslr", "flight_orbit", "flight_pass"):
        seq = synth_small / "truth" / sequence
        names = (seq / "frames.txt").read_text().split()
        poses = read_poses_txt(seq / "cam_from_world.txt")
        rays = read_camera_yaml(seq / "camera.yaml").pixel_rays().reshape(-1, 3)
        for index in range(0, len(names), 5):
            depth = np.load(seq / f"{names[index]}.npy").ravel()
            pick = rng.choice(np.flatnonzero(np.isfinite(depth)), 1000, replace=False)
            cam = rays[pick] * (depth[pick] * rng.uniform(0.05, 0.95, len(pick)))[:, None]
            probes.append((cam - poses[index][:, 3]) @ poses[index][:, :3])
    probes = np.concatenate(probes)
    probes = probes[_distance_to(synth_small / "truth" / "mesh.ply")(probes) > 0.3]
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.io.read_triangle_mesh(str(ws / "occlusion" / "mesh.ply"))))
    ours = o3d.core.Tensor((probes + _local_offset(synth_small, ws)).astype(np.float32))
    on = scene.compute_distance(ours).numpy() < report["resolution_m"] / 2
    inside = scene.compute_occupancy(ours).numpy() > 0  # the Delaunay surface is closed
    share = float((on | inside).mean())
    with capsys.disabled():
        print(f"\nseen free-space probes on or inside the mesh: {share:.3%} of {len(probes)}")
    assert len(probes) > 10000 and share < 0.005


def test_thin_poles_are_covered_by_splats(synth_small, synth_small_rendered):
    ws = Path(synth_small_rendered["workspace"])
    offset = _local_offset(synth_small, ws)
    splats = np.asarray(o3d.io.read_triangle_mesh(str(ws / "occlusion" / "splats.ply")).vertices)
    mesh = np.asarray(o3d.io.read_triangle_mesh(str(ws / "occlusion" / "mesh.ply")).vertices)
    geometry = np.vstack([splats, mesh]) - offset
    poles = yaml.safe_load((synth_small / "truth" / "geo.yaml").read_text())["poles"]
    covered = 0
    for x, y, radius, bottom, top in poles:
        near_axis = np.hypot(geometry[:, 0] - x, geometry[:, 1] - y) < radius + 0.08
        heights = geometry[near_axis, 2]
        middle = (heights > bottom + 0.5) & (heights < top - 0.2)
        covered += middle.sum() > 20
    assert covered >= len(poles) - 1
    assert len(splats) > 0


def test_pipeline_ground_truth_against_the_truth(synth_small, synth_small_rendered, capsys):
    ws = Path(synth_small_rendered["workspace"])
    totals = compare_folders(ws / "depth", synth_small / "truth")
    with capsys.disabled():
        for name, entry in totals.items():
            print(f"\n{name}: {entry['frames']} frames, GT on {entry['gt_share']:.1%} of pixels, "
                  f"{entry['within_1pct_share']:.2%} within 1 %, ghosts {entry['ghost_share']:.3%}, "
                  f"over empty truth {entry['over_empty_share']:.3%}", end="")
        print()
    assert totals["all"]["frames"] == 148
    for entry in totals.values():  # issue 7's bounds, the distorted camera (flight_pass) included
        assert entry["within_1pct_share"] >= 0.995 and entry["ghost_share"] < 0.001
    # GT over empty truth: a silhouette point against the sky rounded to the pixel just outside it
    # where the mesh reaches past the true silhouette (measured: 95-98 % within 1 px of it)
    assert totals["all"]["over_empty_share"] < 0.003


def test_graph_cut_closes_a_seen_box_and_keeps_free_space_free():
    """A 2 m box sampled on its faces, each point seen by the cameras in front of its face: the cut
    must give a closed surface whose inside is the box."""
    from rdc.geometry.delaunay_mesh import delaunay_graph_cut

    rng = np.random.default_rng(0)
    axis, side = rng.integers(0, 3, 6000), rng.choice([-1.0, 1.0], 6000)
    points = rng.uniform(-1, 1, (6000, 3))
    points[np.arange(6000), axis] = side + rng.normal(0, 0.002, 6000)
    cameras = np.array([[6.0, 0.5, 0.3], [-6, -0.4, 0.2], [0.3, 6, -0.5], [-0.2, -6, 0.4], [0.5, 0.2, 6],
                        [-0.3, 0.4, -6], [5, 5, 5], [-5, -5, 5]])
    facing = side[:, None] * cameras[:, axis].T > 1.0  # the camera is on the outer side of the face
    ray_point, ray_camera = np.nonzero(facing)
    vertices, triangles, report = delaunay_graph_cut(points, ray_point, cameras[ray_camera], 0.05)
    edges = np.sort(np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert (uses % 2 == 0).all()  # closed: no edge borders a hole
    assert np.abs(np.abs(vertices).max(axis=1) - 1).max() < 0.01  # the surface passes through the faces
    mesh = o3d.t.geometry.TriangleMesh(o3d.core.Tensor(vertices.astype(np.float32)),
                                       o3d.core.Tensor(triangles.astype(np.int32)))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh)
    inner = rng.uniform(-0.9, 0.9, (2000, 3))
    outer = rng.uniform(-4, 4, (6000, 3))
    outer = outer[np.abs(outer).max(axis=1) > 1.1]
    occupancy = lambda p: scene.compute_occupancy(o3d.core.Tensor(p.astype(np.float32))).numpy()
    assert occupancy(inner).mean() > 0.99
    assert occupancy(outer).mean() < 0.01
    assert report["rays_lost"] == 0


def test_dense_ground_truth_from_the_pipelines_mesh_at_the_true_poses(synth_small, synth_small_rendered, capsys):
    """Dense ground truth (the occlusion surface where scan points support it) from the pipeline's
    own cloud and mesh, at the true poses: issue 14's >= 60 % of the pixels that see a surface,
    >= 99 % of them within 1 %, ghosts < 0.2 %; the measured pixels keep their sparse accuracy."""
    from rdc.io.pointcloud import read_point_cloud
    from rdc.steps.render_depth import FrameRenderer

    ws = Path(synth_small_rendered["workspace"])
    offset = _local_offset(synth_small, ws)
    meshes = [o3d.io.read_triangle_mesh(str(ws / "occlusion" / name)) for name in ("mesh.ply", "splats.ply")]
    renderer = FrameRenderer(read_point_cloud(ws / "lidar" / "cloud.ply").xyz, meshes, 0.01, dense_support=2.0)
    totals = {"surface": 0, "gt": 0, "within": 0, "ghost": 0, "measured": 0, "measured_within": 0}
    for sequence in ("dslr", "flight_orbit", "flight_pass"):
        seq = synth_small / "truth" / sequence
        names = (seq / "frames.txt").read_text().split()
        camera = read_camera_yaml(seq / "camera.yaml")
        for index, pose in list(enumerate(read_poses_txt(seq / "cam_from_world.txt")))[::8]:
            local_pose = np.hstack([pose[:, :3], (pose[:, 3] - pose[:, :3] @ offset)[:, None]])
            occlusion = renderer.occlusion(camera, local_pose)
            depth, measured = renderer.dense_ground_truth(camera, local_pose, occlusion)
            true_m = np.load(seq / f"{names[index]}.npy")
            both = np.isfinite(depth) & np.isfinite(true_m)
            relative = (depth[both] - true_m[both]) / true_m[both]
            totals["surface"] += int(np.isfinite(true_m).sum())
            totals["gt"] += int(both.sum())
            totals["within"] += int((np.abs(relative) <= 0.01).sum())
            totals["ghost"] += int((relative > 0.05).sum())
            on_measured = measured[both]
            totals["measured"] += int(on_measured.sum())
            totals["measured_within"] += int((np.abs(relative[on_measured]) <= 0.01).sum())
    coverage, within = totals["gt"] / totals["surface"], totals["within"] / totals["gt"]
    ghosts, measured_within = totals["ghost"] / totals["gt"], totals["measured_within"] / totals["measured"]
    with capsys.disabled():
        print(f"\ndense GT at the true poses: on {coverage:.1%} of the pixels that see a surface "
              f"({totals['measured'] / totals['surface']:.1%} measured), {within:.3%} within 1 %, ghosts "
              f"{ghosts:.3%}; measured pixels {measured_within:.3%} within 1 %")
    assert coverage >= 0.60 and within >= 0.99 and ghosts < 0.002
    assert measured_within >= 0.995


def _segment_inside(points, simplex, start, end):
    """The [t0, t1] share of the segment start -> end inside one tetrahedron (clipped by its four
    faces' half-spaces), or None: the exact geometry the ray walk must follow."""
    corners = points[simplex]
    low, high = 0.0, 1.0
    for j in range(4):
        face = np.delete(corners, j, axis=0)
        normal = np.cross(face[1] - face[0], face[2] - face[0])
        if normal @ (corners[j] - face[0]) < 0:
            normal = -normal  # pointing inside
        at_start, slope = normal @ (start - face[0]), normal @ (end - start)
        if abs(slope) < 1e-15:
            if at_start < 0:
                return None
            continue
        t = -at_start / slope
        low, high = (max(low, t), high) if slope > 0 else (low, min(high, t))
    return (low, high) if high >= low - 1e-9 else None


def test_the_ray_walk_crosses_exactly_the_tetrahedra_on_the_segment():
    """Each ray's walk (rdc.geometry.delaunay_mesh.ray_votes) against the segment clipped by every
    tetrahedron: the tetrahedra it votes in all meet the segment, and together they cover it from the
    point to the camera (or to the hull) without a gap; the votes do not depend on the rays' order."""
    from scipy.spatial import Delaunay

    from rdc.geometry.delaunay_mesh import ray_votes

    rng = np.random.default_rng(4)
    points = rng.uniform(-1, 1, (400, 3))
    tetrahedralization = Delaunay(points, qhull_options="Qbb Qc Qz Q12")
    simplices, neighbors = tetrahedralization.simplices.astype(np.int64), tetrahedralization.neighbors.astype(np.int64)
    vertex_tets = tetrahedralization.vertex_to_simplex.astype(np.int64)
    cameras = rng.uniform(-0.6, 0.6, (30, 3))  # inside the hull: each ray ends in the camera's cell
    cameras[:10] *= 6  # and outside it: those leave through the hull
    interior = np.flatnonzero(np.abs(points).max(axis=1) < 0.8)  # a hull vertex's ray may leave at once
    for ray in range(30):
        point = rng.choice(interior)
        facet, source, sink, lost = ray_votes(points, simplices, neighbors, vertex_tets, np.array([point]),
                                              cameras[[ray]], 1e-6, 0.01)
        assert lost == 0 and source.sum() == 1 and sink.sum() <= 1
        walked = np.flatnonzero((facet.sum(axis=1) > 0) | (source > 0))
        start, end = points[point], cameras[ray]
        spans = [_segment_inside(points, simplices[tet], start, end) for tet in walked]
        assert all(span is not None for span in spans), f"ray {ray} votes in a tetrahedron off its segment"
        spans.sort()
        reach = spans[0][1]
        assert spans[0][0] < 1e-4
        for low, high in spans[1:]:
            assert low <= reach + 1e-9, f"ray {ray}: a gap in the walk at t = {reach:.4f}"
            reach = max(reach, high)
        inside_hull = tetrahedralization.find_simplex(end) >= 0
        assert reach > 1 - 1e-9 if inside_hull else True
        if inside_hull:
            assert source[tetrahedralization.find_simplex(end)] == 1  # the camera's own cell
    ray_point = rng.integers(len(points), size=500)
    ends = cameras[rng.integers(30, size=500)]
    once = ray_votes(points, simplices, neighbors, vertex_tets, ray_point, ends, 1e-6, 0.01)
    order = rng.permutation(500)
    shuffled = ray_votes(points, simplices, neighbors, vertex_tets, ray_point[order], ends[order], 1e-6, 0.01)
    assert all(np.array_equal(a, b) for a, b in zip(once[:3], shuffled[:3]))


def test_visibility_transfer_gives_each_point_its_nearest_model_points_images():
    """transfer_visibility against the plain per-point reading of its rule: a cloud point within reach
    of a model point takes that point's images, in their order; a point beyond it takes none."""
    from scipy.spatial import cKDTree

    from rdc.steps.occlusion_mesh import transfer_visibility

    rng = np.random.default_rng(0)
    model = rng.uniform(0, 10, (500, 3))
    counts = rng.integers(1, 6, 500)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    ids = rng.integers(0, 50, offsets[-1])
    cloud = rng.uniform(0, 10, (5000, 3))
    out_offsets, out_ids = transfer_visibility(cloud, model, offsets, ids, 0.6)
    distance, nearest = cKDTree(model).query(cloud)
    assert 0.2 < (distance <= 0.6).mean() < 0.8
    for k in range(len(cloud)):
        expected = ids[offsets[nearest[k]]:offsets[nearest[k] + 1]] if distance[k] <= 0.6 else []
        assert out_ids[out_offsets[k]:out_offsets[k + 1]].tolist() == list(expected)
