"""The whole tool as a user drives it: videos added later, no-lidar mode, `rdc demo`."""

import json
import shutil
import subprocess
import sys
from collections import Counter

import numpy as np
import pycolmap
import pytest

from rdc.config import load_config
from rdc.eval.poses import pose_errors
from rdc.io.colmap import model_poses
from rdc.pipeline import Pipeline
from truth_poses import true_poses


@pytest.fixture(scope="module")
def scene_copy(synth_small_rendered, synth_small, module_folder):
    """A private copy of the rendered small scene (the shared one is read-only)."""
    Pipeline(synth_small_rendered).run()  # export and eval_subset too
    target = module_folder / "scene"
    shutil.copytree(synth_small, target, symlinks=True)
    return target


@pytest.mark.slow  # 55-70 s: the quick suite's budget (localization itself: test_localization)
def test_a_video_added_later_is_localized_and_rendered_without_redoing_the_sfm(scene_copy, capsys):
    videos = scene_copy / "input" / "Videos"
    shutil.copy(videos / "flight_pass.mp4", videos / "flight_again.mp4")
    shutil.copy(videos / "flight_pass_metadata.csv", videos / "flight_again_metadata.csv")
    ws = scene_copy / "workspace"
    kept_file = ws / "localized" / "flight_orbit" / "localization.csv"
    inode_before = kept_file.stat().st_ino
    ran = Pipeline(load_config(scene_copy / "scene.yaml")).run()
    assert not {"sample_frames", "sfm", "georegister", "register_lidar", "occlusion_mesh"} & set(ran)
    assert {"prepare_videos", "localize_videos", "render_depth", "export"} <= set(ran)
    assert kept_file.stat().st_ino == inode_before  # the old video's localization kept, not redone
    # the added video is the pass flight again: judged against the truth, in the frame the Sim3 of the
    # first two videos onto the truth defines (so it must land in the same frame, not just be smooth)
    truth = {**true_poses(scene_copy, "flight_orbit"), **true_poses(scene_copy, "flight_pass")}
    truth.update(true_poses(scene_copy, "flight_pass", renamed_to="flight_again"))
    estimated = {}
    for video in ("flight_orbit", "flight_pass", "flight_again"):
        estimated.update(model_poses(pycolmap.Reconstruction(str(ws / "trajectories" / video / "model"))))
    first = pose_errors({n: p for n, p in estimated.items() if "flight_again" not in n}, truth)
    again = pose_errors({n: p for n, p in estimated.items() if "flight_again" in n}, truth, alignment=first["sim3"])
    with capsys.disabled():
        print(f"\nadded video: reran {', '.join(ran)}; {len(again['names'])} frames, vs truth median "
              f"{again['median_center_error_m'] * 1000:.2f} mm, {again['median_rotation_error_deg']:.3f} deg "
              f"(first videos {first['median_center_error_m'] * 1000:.2f} mm, "
              f"{first['median_rotation_error_deg']:.3f} deg)")
    assert len(again["names"]) >= 0.98 * 60
    assert again["median_center_error_m"] < 0.01  # the bound of the first videos' localization test
    # the video's own camera is refined from its own frames and its principal point trades with the
    # rotation (1 px = 0.12 deg at 480 px focal): the images stay explained, so the depth is judged too
    assert again["median_rotation_error_deg"] < 0.2
    ratios = []
    for produced in sorted((ws / "depth" / "flight_again").glob("*.npy")):
        depth, true = np.load(produced), np.load(scene_copy / "truth" / "flight_pass" / produced.name)
        both = np.isfinite(depth) & np.isfinite(true)
        ratios.append(depth[both] / true[both])
    ratios = np.concatenate(ratios)
    within = float(np.mean(np.abs(ratios - 1) < 0.01))
    with capsys.disabled():
        print(f"its ground truth: {within:.3%} of {len(ratios)} pixels within 1 % of the true depth")
    assert within >= 0.995  # the rendering test's bound
    assert len(list((ws / "depth" / "flight_again").glob("*.npy"))) == 60
    assert len(list((scene_copy / "output" / "flight_again").glob("*.npy"))) == 60


@pytest.mark.slow
def test_no_lidar_mode_makes_ground_truth_from_the_reconstruction(synth_small, tmp_path, capsys):
    target = tmp_path / "scene"
    shutil.copytree(synth_small / "input", target / "input", ignore=shutil.ignore_patterns("Lidar"))
    shutil.copytree(synth_small / "truth", target / "truth")
    config_text = (synth_small / "scene.yaml").read_text() + "lidar: none\n"
    (target / "scene.yaml").write_text(config_text)
    Pipeline(load_config(target / "scene.yaml")).run()
    registration = json.loads((target / "workspace" / "registration" / "report.json").read_text())
    assert registration["method"] == "none" and registration["points"] > 1000
    ratios = []
    for produced in sorted((target / "workspace" / "depth").glob("*/*.npy")):
        depth, true = np.load(produced), np.load(target / "truth" / produced.parent.name / produced.name)
        both = np.isfinite(depth) & np.isfinite(true)
        ratios.append(depth[both] / true[both])
    ratios = np.concatenate(ratios)
    scale = float(np.median(ratios))  # the model's metric scale comes from GPS alone
    within = float(np.mean(np.abs(ratios / scale - 1) < 0.01))
    with capsys.disabled():
        print(f"\nno lidar: {len(ratios)} GT pixels, scale vs truth {scale:.4f} (GPS), {within:.1%} within 1 % once "
              f"that scale is divided out, {np.mean(ratios / scale > 1.05):.2%} more than 5 % behind")
    assert abs(scale - 1) < 0.05 and within > 0.85


@pytest.mark.slow
def test_demo_meets_the_ground_truth_thresholds(tmp_path):
    out = tmp_path / "demo"
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "demo", "--out", str(out)],
                            capture_output=True, text=True)
    assert result.returncode == 0, result.stderr[-3000:]
    report = json.loads((out / "demo_report.json").read_text())
    for entry in report["ground_truth"].values():  # flight_pass: the distorted camera
        assert entry["within_1pct_share"] >= 0.995 and entry["ghost_share"] < 0.001
    assert report["ground_truth"]["all"]["over_empty_share"] < 0.003
    localized = sum(p["localized"] for p in report["poses"].values())
    frames = sum(p["frames"] for p in report["poses"].values())
    assert localized / frames >= 0.98
    for name in ("demo_report.md", "report/summary.md", "report/log_ratio.svg", "report/error_vs_fpv.svg"):
        assert (out / name).stat().st_size > 0


@pytest.mark.slow
def test_without_gps_the_global_registration_leads_to_ground_truth_as_good(synth_small_no_gps, tmp_path, capsys):
    """`rdc synth --no-gps`: no position anywhere, the scan in a random similarity of the scene."""
    from rdc.eval.truth import compare_depth
    from rdc.geometry.sim3 import Sim3

    tmp_path = tmp_path / "scene"
    shutil.copytree(synth_small_no_gps, tmp_path)
    Pipeline(load_config(tmp_path / "scene.yaml")).run()
    report = json.loads((tmp_path / "workspace" / "registration" / "report.json").read_text())
    assert report["method"] == "global + refinement" and report["verdict"]["status"] == "strong"
    scan_scale = Sim3.from_matrix(np.loadtxt(tmp_path / "truth" / "lidar_from_scene.txt")).scale
    totals = Counter()
    for produced in sorted((tmp_path / "workspace" / "depth").glob("*/*.npy")):
        true = np.load(tmp_path / "truth" / produced.parent.name / produced.name)
        totals.update(compare_depth(np.load(produced) / scan_scale, true))  # scan units -> scene
    within = totals["within_1pct"] / totals["compared"]
    with capsys.disabled():
        print(f"\nno GPS (scan scale {scan_scale:.3f}): GT on {totals['gt'] / totals['pixels']:.1%} of pixels, "
              f"{within:.2%} within 1 %, ghosts {totals['ghost'] / totals['gt']:.3%}")
    assert within >= 0.995
