"""The occlusion mesh in tiles (rdc.geometry.tiled_mesh) against the same graph cut untiled, and the
adaptive subsample: on points sampled on the synthetic scene's true surface, seen by cameras above."""

import numpy as np
import open3d as o3d
import pytest

from rdc.cli import main
from rdc.geometry.camera import CameraModel
from rdc.geometry.delaunay_mesh import graph_cut_triangles
from rdc.geometry.poses import look_at
from rdc.geometry.tiled_mesh import footprint_subsample_index, tile_cores, tile_point_budget, tiled_graph_cut
from rdc.synth.scene import build_scene


def _raycaster(vertices, triangles):
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(triangles, np.uint32)))
    return scene


@pytest.fixture(scope="module")
def seen_surface():
    """20k points on the small scene's true surface (3 mm noise), each with the rays to the cameras
    of 24 that see it (line of sight checked on the true mesh), and the cameras."""
    rng = np.random.default_rng(0)
    truth = build_scene(np.random.default_rng(0)).to_open3d()
    o3d.utility.random.seed(0)
    points = np.asarray(truth.sample_points_uniformly(20_000).points)
    points += rng.normal(0, 0.003, points.shape)
    angle = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    cameras = np.c_[14 * np.cos(angle), 14 * np.sin(angle), np.tile([4.0, 9.0, 15.0], 8)]
    caster = _raycaster(np.asarray(truth.vertices), np.asarray(truth.triangles))
    ray_point, ray_camera = [], []
    for index, camera in enumerate(cameras):
        direction = camera - points
        distance = np.linalg.norm(direction, axis=1)
        unit = direction / distance[:, None]
        rays = np.hstack([points + 0.01 * unit, unit]).astype(np.float32)
        free = np.flatnonzero(caster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() >= distance - 0.02)
        chosen = free[rng.random(len(free)) < 0.3]
        ray_point.append(chosen)
        ray_camera.append(np.full(len(chosen), index))
    ray_camera = np.concatenate(ray_camera)
    return points, np.concatenate(ray_point), cameras[ray_camera], cameras


def _depth_maps(triangles, points, cameras):
    """Depth (camera z) of the mesh from every camera towards the scene's middle, 160 x 120 pixels."""
    caster = _raycaster(points, triangles)
    camera = CameraModel("PINHOLE", 160, 120, (130.0, 130.0, 80.0, 60.0))
    pixel_rays = camera.pixel_rays().reshape(-1, 3)
    depths = []
    for center in cameras:
        rotation = look_at(center, np.array([0.0, 0.0, 1.0]))
        directions = pixel_rays @ rotation  # world directions of camera z = 1
        rays = np.hstack([np.broadcast_to(center, directions.shape), directions]).astype(np.float32)
        depths.append(caster.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy())
    return np.concatenate(depths)


BARS = []  # the bars the tiled cut in this process opened, by label


def _recorded(items, desc, *args, **kwargs):
    from rdc.progress import progress

    BARS.append(desc)
    return progress(items, desc, *args, **kwargs)


@pytest.fixture(scope="module")
def untiled_and_tiled(seen_surface):
    points, ray_point, ray_end, _ = seen_surface
    resolution = 0.2
    untiled, _ = graph_cut_triangles(points, ray_point, ray_end, resolution, unseen_matter_weight=1.0)
    tiled, report = tiled_graph_cut(points, ray_point, ray_end, resolution, max_points=8000, overlap_m=2.0,
                                    unseen_matter_weight=1.0, progress=_recorded)
    return untiled, tiled, report


def test_tiles_cut_here_show_their_own_stages(untiled_and_tiled):
    """One tile at a time in this process: under the tiles' bar, each tile's qhull, ray votes and
    graph cut have bars of their own (a worker's could not reach the terminal)."""
    report = untiled_and_tiled[2]
    assert BARS[0] == "occlusion mesh: tiles"
    for stage in ("tetrahedra (qhull)", "ray votes", "graph cut"):
        assert sum(stage in bar for bar in BARS) == report["tiles"] >= 4, BARS


def test_tiles_partition_space_and_respect_the_budget(seen_surface):
    points = seen_surface[0]
    cores = tile_cores(points, 8000, 1.0)
    owners = np.zeros(len(points), int)
    for low, high in cores:
        inside = np.all((points >= low) & (points < high), axis=1)
        owners += inside
        grown = np.all((points >= low - 1.0) & (points < high + 1.0), axis=1)
        assert grown.sum() <= 8000
    assert len(cores) >= 4 and (owners == 1).all()  # every point in exactly one core


def test_tiled_mesh_has_no_seams_and_matches_the_untiled_mesh(seen_surface, untiled_and_tiled, capsys):
    """The merged tiles, seen by the cameras: where the untiled mesh has a surface, the tiled one has
    it too (no gap at a tile border lets a camera through) and at the same depth."""
    points, _, _, cameras = seen_surface
    untiled, tiled, report = untiled_and_tiled
    before, after = _depth_maps(untiled, points, cameras), _depth_maps(tiled, points, cameras)
    seen = np.isfinite(before)
    gaps = float((seen & ~np.isfinite(after)).sum() / seen.sum())
    same = float((np.abs(after[seen] - before[seen]) <= 0.01 * before[seen]).mean())
    edges = np.sort(np.concatenate([tiled[:, [0, 1]], tiled[:, [1, 2]], tiled[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    open_share = float((uses == 1).mean())
    with capsys.disabled():
        print(f"\n{report['tiles']} tiles (at most {report['tile_points_max']} points): {len(tiled)} triangles "
              f"against {len(untiled)} untiled; gaps {gaps:.4%} of the untiled mesh's pixels, {same:.3%} within "
              f"1 % of its depth; edges bordering one triangle only {open_share:.4%}")
    assert report["tiles"] >= 4 and report["tile_points_max"] <= 8000
    assert gaps < 0.0005 and same > 0.995
    assert open_share < 0.002


def test_tiles_cut_on_a_dask_cluster_give_the_same_triangles(seen_surface, untiled_and_tiled):
    """The tiles as units of a LocalCluster of 2 processes, 2 cut at a time: the merged triangles
    those of the tiles cut one after another in this process, index for index and in the same order."""
    pytest.importorskip("distributed")
    from rdc.executor import DaskExecutor

    points, ray_point, ray_end, _ = seen_surface
    _, tiled, report = untiled_and_tiled
    executor = DaskExecutor(workers=2)
    try:
        on_dask, dask_report = tiled_graph_cut(points, ray_point, ray_end, 0.2, max_points=8000, overlap_m=2.0,
                                               executor=executor, parallel_tiles=2, unseen_matter_weight=1.0)
    finally:
        executor.close()
    assert dask_report["tiles"] == report["tiles"] >= 4
    assert on_dask.shape == tiled.shape and np.array_equal(on_dask, tiled)


def test_budget_gives_points_per_tile():
    assert tile_point_budget(8.0) == pytest.approx(1.25e6, rel=0.01)
    assert tile_point_budget(2.0) < tile_point_budget(4.0)


def test_footprint_subsample_is_fine_near_the_camera_and_coarse_far_from_it():
    """A 100 x 2 m strip sampled every 2 cm, a camera 2 m above one end (focal 500 px): 2 px are
    4 mm there, under the 5 cm resolution; 80 m away they are 32 cm, so the voxels are 4x coarser
    (the 4x step of 2x levels below 32 / 5 = 6.4)."""
    x, y = np.meshgrid(np.arange(0, 100, 0.02), np.arange(0, 2, 0.02))
    xyz = np.c_[x.ravel(), y.ravel(), np.zeros(x.size)]
    keep = footprint_subsample_index(xyz, 0.05, np.array([[0.0, 1.0, 2.0]]), np.array([500.0]), 2.0, 8.0)
    kept = xyz[keep]
    near = (kept[:, 0] < 2).sum() / (2 * 2)  # points per m2
    far = ((kept[:, 0] >= 80) & (kept[:, 0] < 88)).sum() / (8 * 2)
    assert near == pytest.approx(1 / 0.05 ** 2, rel=0.15)
    assert far == pytest.approx(1 / 0.2 ** 2, rel=0.15)
    uniform = footprint_subsample_index(xyz, 0.05, np.array([[0.0, 1.0, 2.0]]), np.array([500.0]), 0.0, 8.0)
    assert len(uniform) == pytest.approx(100 * 2 / 0.05 ** 2, rel=0.02)


@pytest.mark.parametrize("key, value", [("memory_gb", 0.5), ("tile_overlap", 1.0), ("footprint_px", -1),
                                        ("max_coarsening", 0.5), ("parallel_tiles", 0)])
def test_bad_tiling_options_are_one_line_naming_the_key(tmp_path, capsys, key, value):
    config = tmp_path / "scene.yaml"
    config.write_text(f"input: in\nocclusion_mesh:\n  {key}: {value}\n")
    code = main(["config", "--check", str(config)])
    err = capsys.readouterr().err
    assert code == 2 and "Traceback" not in err
    line = err.strip().splitlines()[-1]
    assert line.startswith("rdc: error: ") and f"occlusion_mesh.{key}" in line
