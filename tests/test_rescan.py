"""A new or re-cleaned scan reruns only what reads it: the local frame's origin (centroid.txt) is kept,
so the photos, videos, sampling, SfM, georegistration and localization stay done, and the ground truth
is that of a run from scratch on the new scan."""

import logging
import os
import shutil
from pathlib import Path

import laspy
import numpy as np
import pytest

from rdc.config import load_config
from rdc.io.local_frame import ORIGIN_GRID_M, ORIGIN_REUSE_M, choose_origin
from rdc.pipeline import Pipeline

BEFORE_THE_SCAN = ["prepare_pictures", "prepare_videos", "sample_frames", "sfm", "georegister",
                   "localize_videos", "filter_trajectories"]


def _recleaned_input(synth_small: Path, root: Path) -> Path:
    """The scene's input with its scan re-cleaned: 1 % of the points dropped (the photos and videos
    hard-linked: same names, sizes and times, as the user's own folder would keep them)."""
    target = root / "input"
    for sub in ("Pictures", "Videos"):
        shutil.copytree(synth_small / "input" / sub, target / sub, copy_function=os.link)
    las = laspy.read(synth_small / "input" / "Lidar" / "scan.las")
    keep = np.random.default_rng(7).random(len(las.points)) >= 0.01
    (target / "Lidar").mkdir()
    cleaned = laspy.LasData(las.header)
    cleaned.points = las.points[keep]
    cleaned.write(target / "Lidar" / "scan.las")
    return target


def _scene(synth_small: Path, config: dict, root: Path, workspace_from: Path | None) -> dict:
    """The config on the re-cleaned input, with a hard-linked copy of `workspace_from` (steps replace
    files, never edit them) or a new workspace."""
    workspace = root / "workspace"
    if workspace_from is not None:
        shutil.copytree(workspace_from, workspace, copy_function=os.link,
                        ignore=shutil.ignore_patterns("logs", ".tmp-*", ".resume"))
    return dict(config, input=str(_recleaned_input(synth_small, root)), workspace=str(workspace),
                output=str(root / "output"))


def test_the_origin_is_rounded_once_then_kept():
    centroid = np.array([651234.567, 6862170.123, 41.7])
    first = choose_origin(centroid, None)
    assert np.array_equal(first, [651230.0, 6862170.0, 40.0]) and np.abs(centroid - first).max() <= ORIGIN_GRID_M / 2
    moved = centroid + [3.0, -4.0, 0.5]  # across a multiple of the grid: a new run would round elsewhere
    assert not np.array_equal(choose_origin(moved, None), first)
    assert np.array_equal(choose_origin(moved, first), first)
    far = centroid + [ORIGIN_REUSE_M + 1, 0, 0]  # another site: a new origin near the scan
    assert np.abs(choose_origin(far, first) - far).max() <= ORIGIN_GRID_M / 2


def test_a_recleaned_scan_leaves_the_steps_before_the_registration_done(synth_small, synth_small_registered, tmp_path):
    scene = _scene(synth_small, synth_small_registered, tmp_path, Path(synth_small_registered["workspace"]))
    ws = Path(scene["workspace"])
    origin = (ws / "centroid.txt").read_bytes()
    pipeline = Pipeline(scene)
    assert pipeline.state("prepare_lidar").reason == "input input:Lidar changed"
    pipeline.run(only="prepare_lidar")
    assert (ws / "centroid.txt").read_bytes() == origin
    states = {s.step.name: s for s in pipeline.states()}
    assert {name: states[name].state for name in BEFORE_THE_SCAN} == {name: "done" for name in BEFORE_THE_SCAN}
    assert (states["register_lidar"].state, states["register_lidar"].reason) == ("stale", "upstream prepare_lidar reran")


@pytest.mark.slow
def test_after_a_new_scan_only_the_registration_and_after_rerun_with_the_ground_truth_of_a_new_run(
        synth_small, synth_small_rendered, tmp_path, caplog, capsys):
    rerun = _scene(synth_small, synth_small_rendered, tmp_path / "rerun", Path(synth_small_rendered["workspace"]))
    with caplog.at_level(logging.INFO, logger="rdc.pipeline"):
        ran = Pipeline(rerun).run(until="render_depth")
    assert ran == ["prepare_lidar", "register_lidar", "occlusion_mesh", "render_depth"]
    for name in BEFORE_THE_SCAN:
        assert f"{name}: done, skipped" in caplog.text
    scratch = _scene(synth_small, load_config(synth_small / "scene.yaml"), tmp_path / "scratch", None)
    Pipeline(scratch).run(until="render_depth")
    rerun_ws, scratch_ws = Path(rerun["workspace"]), Path(scratch["workspace"])
    assert (rerun_ws / "centroid.txt").read_bytes() == (scratch_ws / "centroid.txt").read_bytes()
    maps = sorted(p.relative_to(scratch_ws / "depth") for p in (scratch_ws / "depth").rglob("*.npy"))
    assert len(maps) > 100 and maps == sorted(p.relative_to(rerun_ws / "depth") for p in (rerun_ws / "depth").rglob("*.npy"))
    worst, pixels = 0.0, 0
    for rel in maps:
        a, b = np.load(rerun_ws / "depth" / rel), np.load(scratch_ws / "depth" / rel)
        assert np.array_equal(np.isfinite(a), np.isfinite(b)), rel
        finite = np.isfinite(a) & (b > 0)
        pixels += int(finite.sum())
        worst = max(worst, float(np.max(np.abs(a[finite] - b[finite]) / b[finite], initial=0.0)))
    with capsys.disabled():
        print(f"\nnew scan: {len(maps)} depth maps, {pixels} ground-truth pixels, largest relative difference "
              f"to a run from scratch {worst:.2g}")
    assert pixels > 100_000
    assert worst <= 1e-6
