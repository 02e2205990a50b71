"""Optical-flow ground truth: the geometry on exact cases, the files, and the pipeline's flow against
the flow of the synthetic scene's true depth and true poses."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from rdc.formats.flow_files import (kitti_flow_png, read_flo, read_flow, read_kitti_flow, read_sparse, write_flo,
                                    write_kitti_flow, write_sparse)
from rdc.geometry.camera import CameraModel
from rdc.geometry.flow import b_from_a, pixel_centres, resize_flow, rigid_flow, sample_nearest
from rdc.io.cameras import read_camera_yaml
from rdc.io.poses import read_poses_txt
from rdc.pipeline import Pipeline

PINHOLE = CameraModel("PINHOLE", 64, 48, (50.0, 50.0, 32.0, 24.0))
DISTORTED = CameraModel("OPENCV", 64, 48, (50.0, 51.0, 31.5, 24.5, -0.08, 0.012, 0.0006, -0.0004))
RELATIVE_TOLERANCE = 0.02


def identity_pose():
    return np.hstack([np.eye(3), np.zeros((3, 1))])


def test_sideways_motion_over_a_plane_moves_every_pixel_by_f_t_over_z():
    depth_m = np.full((48, 64), 10.0, np.float32)
    moved = identity_pose()
    moved[0, 3] = -0.4  # the camera moves 0.4 m to the right: the scene moves left in the image
    flow_px = rigid_flow(depth_m, PINHOLE, PINHOLE, b_from_a(identity_pose(), moved), None, RELATIVE_TOLERANCE)
    inside = np.isfinite(flow_px[..., 0])
    assert np.allclose(flow_px[inside, 0], -50.0 * 0.4 / 10.0, atol=1e-4)
    assert np.allclose(flow_px[inside, 1], 0.0, atol=1e-4)
    # pixels that leave the image have none: the two left-most columns move out of it
    assert not inside[:, :2].any() and inside[:, 2:].all()


def test_hidden_and_unknown_pixels_have_no_flow():
    depth_m = np.full((48, 64), 10.0, np.float32)
    occlusion_b = np.full((48, 64), 10.0, np.float32)
    occlusion_b[:, :20] = 5.0  # something in front in frame b
    occlusion_b[:5] = 0.0  # nothing hit: unknown
    flow_px = rigid_flow(depth_m, PINHOLE, PINHOLE, b_from_a(identity_pose(), identity_pose()), occlusion_b,
                         RELATIVE_TOLERANCE)
    valid = np.isfinite(flow_px[..., 0])
    assert not valid[:, :20].any() and not valid[:5].any() and valid[5:, 20:].all()


def test_distorted_camera_round_trip_through_rays():
    """A pixel back-projected and projected by the same distorted camera without motion lands on
    itself: the flow is zero, so distortion is applied both ways."""
    depth_m = np.random.default_rng(0).uniform(2, 30, (48, 64)).astype(np.float32)
    flow_px = rigid_flow(depth_m, DISTORTED, DISTORTED, b_from_a(identity_pose(), identity_pose()), None,
                         RELATIVE_TOLERANCE)
    assert np.isfinite(flow_px).all() and np.abs(flow_px).max() < 1e-3


def test_kitti_flow_png_encoding_and_round_trip(tmp_path):
    flow_px = np.array([[[1.5, -2.25], [np.nan, np.nan]], [[0.0, 0.0], [-100.0, 300.0]]], np.float32)
    png = kitti_flow_png(flow_px)
    # BGR: valid, v * 64 + 2^15, u * 64 + 2^15
    assert png[0, 0].tolist() == [1, 32768 - 144, 32768 + 96] and png[0, 1].tolist() == [0, 0, 0]
    write_kitti_flow(tmp_path / "f.png", flow_px)
    back = read_kitti_flow(tmp_path / "f.png")
    assert np.array_equal(np.isnan(back), np.isnan(flow_px))
    assert np.allclose(back[np.isfinite(back)], flow_px[np.isfinite(flow_px)], atol=1 / 64)


def test_flo_and_sparse_round_trips(tmp_path):
    rng = np.random.default_rng(1)
    flow_px = rng.normal(0, 20, (7, 9, 2)).astype(np.float32)
    flow_px[rng.random((7, 9)) < 0.5] = np.nan
    write_flo(tmp_path / "f.flo", flow_px)
    raw = (tmp_path / "f.flo").read_bytes()
    assert raw[:4] == b"PIEH" and len(raw) == 12 + 7 * 9 * 8  # Middlebury's magic, then width and height
    write_sparse(tmp_path / "f.npz", flow_px)
    rows, cols = np.nonzero(np.isfinite(flow_px).all(axis=2))  # the layout before the mask's, still read
    np.savez_compressed(tmp_path / "old.npz", rows=rows.astype(np.uint16), cols=cols.astype(np.uint16),
                        flow_px=flow_px[rows, cols], shape=np.array(flow_px.shape[:2]))
    for back in (read_flo(tmp_path / "f.flo"), read_flow(tmp_path / "f.flo"), read_sparse(tmp_path / "f.npz"),
                 read_sparse(tmp_path / "old.npz")):
        assert np.array_equal(np.isnan(back), np.isnan(flow_px))
        assert np.array_equal(back[np.isfinite(back)], flow_px[np.isfinite(flow_px)])


def test_resized_flow_keeps_the_nearest_pixels_flow_scaled():
    depth_m = np.full((4, 4), np.inf, np.float32)
    depth_m[0, 0], depth_m[0, 1], depth_m[1, 1] = 5.0, 2.0, 9.0
    flow_px = np.zeros((4, 4, 2), np.float32)
    flow_px[0, 1] = (4.0, -2.0)
    flow_px[0, 0] = (100.0, 100.0)
    resized = resize_flow(flow_px, depth_m, 2, 2)
    assert resized[0, 0].tolist() == [2.0, -1.0]  # the 2 m pixel wins, its flow halved
    assert np.isnan(resized[1:]).all() and np.isnan(resized[0, 1]).all()


# --- the pipeline's flow against the truth ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def flowed(synth_small_rendered):
    Pipeline(synth_small_rendered).run(until="render_flow")
    return Path(synth_small_rendered["workspace"])


def true_flow(truth: Path, index_a: int, index_b: int) -> np.ndarray:
    """The flow of the true depth of frame a moved by the true poses into b, hidden where b's true
    depth disagrees."""
    names = (truth / "frames.txt").read_text().split()
    poses = read_poses_txt(truth / "cam_from_world.txt")
    camera = read_camera_yaml(truth / "camera.yaml")
    depth_a = np.load(truth / f"{names[index_a]}.npy")
    depth_b = np.load(truth / f"{names[index_b]}.npy")
    surface_b = np.where(np.isfinite(depth_b), depth_b, 0.0).astype(np.float32)
    return rigid_flow(depth_a, camera, camera, b_from_a(poses[index_a], poses[index_b]), surface_b,
                      RELATIVE_TOLERANCE)


def compare_with_truth(flow_dir: Path, truth: Path, pairs: range | None = None) -> dict:
    """Counts over the pairs (t, t + 1) of `pairs` (default: all): pixels, with flow, compared (the
    truth's flow exists: occluded or outside in the truth left out), within 0.5 px."""
    names = (truth / "frames.txt").read_text().split()
    totals = dict(pixels=0, flow=0, compared=0, within=0, hidden_in_truth=0)
    errors = [np.zeros(0)]
    for index in pairs if pairs is not None else range(len(names) - 1):
        path = flow_dir / f"{names[index]}.npz"
        if not path.is_file():
            continue
        ours, truth_px = read_sparse(path), true_flow(truth, index, index + 1)
        has_flow = np.isfinite(ours[..., 0])
        both = has_flow & np.isfinite(truth_px[..., 0])
        error_px = np.linalg.norm(ours[both] - truth_px[both], axis=1)
        errors.append(error_px)
        totals["pixels"] += has_flow.size
        totals["flow"] += int(has_flow.sum())
        totals["compared"] += int(both.sum())
        totals["within"] += int((error_px <= 0.5).sum())
        totals["hidden_in_truth"] += int((has_flow & ~np.isfinite(truth_px[..., 0])).sum())
    totals["median_error_px"] = float(np.median(np.concatenate(errors)))
    return totals


def half_filter_window(config: dict, workspace: Path, sequence: str) -> int:
    """Frames at each end of a video where filter_trajectories' Savitzky-Golay window is not centred."""
    fps = pd.read_csv(workspace / "videos" / sequence / "metadata.csv")["fps"].iloc[0]
    return (int(round(config["filter_trajectories"]["filter_time"] * fps)) | 1) // 2


@pytest.mark.parametrize("sequence", ["flight_orbit", "flight_pass"])  # flight_pass: OPENCV distortion
def test_flow_matches_the_true_depth_and_poses(synth_small, synth_small_rendered, flowed, sequence, capsys):
    flow_dir, truth = flowed / "flow" / sequence / "stride_1", synth_small / "truth" / sequence
    frames = len((truth / "frames.txt").read_text().split())
    half = half_filter_window(synth_small_rendered, flowed, sequence)
    figures = {}
    away_from_ends = f"pairs {half} frames or more from the ends"
    for label, pairs in (("all pairs", None), (away_from_ends, range(half, frames - 1 - half))):
        totals = compare_with_truth(flow_dir, truth, pairs)
        figures[label] = totals["within"] / totals["compared"]
        with capsys.disabled():
            print(f"\n{sequence}, {label}: {totals['flow'] / totals['pixels']:.2%} of pixels with flow GT, "
                  f"{figures[label]:.3%} within 0.5 px of the truth's (median {totals['median_error_px']:.3f} px), "
                  f"{totals['hidden_in_truth'] / totals['flow']:.3%} hidden or outside in the truth (left out)")
        assert totals["compared"] > 0.98 * totals["flow"]
    # Measured: 99.96 % (orbit) and 99.90 % (pass) over all pairs, 99.96 / 99.90 % away from the ends.
    # Before filter_trajectories fitted its one-sided end windows with degree p + 1, 95.4 / 96.4 % over
    # all pairs: the relative rotation of consecutive end frames was off by up to 0.06-0.07 deg.
    assert figures["all pairs"] >= 0.995
    assert figures[away_from_ends] >= 0.995


def test_forward_and_backward_flow_agree(synth_small_rendered, flowed):
    """The flow from t to t+1 and, computed the same way, from t+1 back to t: a pixel's forward flow
    and the backward flow where it lands sum to zero within the landing's rounding to a pixel."""
    from rdc.io.scan_poses import ScanPoses
    from rdc.step import Context
    from rdc.steps.render_flow import STEP, flow_of_pair, video_frames
    from rdc.workspace import Workspace

    ctx = Context(synth_small_rendered, Workspace(synth_small_rendered["workspace"]), STEP)
    frames = dict(video_frames(ctx, ScanPoses(flowed / "registration")))["flight_pass"]
    depth_dir = flowed / "depth" / "flight_pass"
    sums, mutual, forward_count = [], 0, 0
    for index in sorted(frames)[::6]:
        if index + 1 not in frames:
            continue
        forward = read_sparse(flowed / "flow" / "flight_pass" / "stride_1" / f"{frames[index][0]}.npz")
        backward = flow_of_pair(depth_dir, frames[index + 1], frames[index], RELATIVE_TOLERANCE)
        has_flow = np.isfinite(forward[..., 0])
        landed = pixel_centres(*forward.shape[:2])[has_flow] + forward[has_flow]
        back_px = sample_nearest(backward, landed)
        found = np.isfinite(back_px[:, 0])
        sums.append(np.linalg.norm(forward[has_flow][found] + back_px[found], axis=1))
        mutual += int(found.sum())
        forward_count += int(has_flow.sum())
    sums = np.concatenate(sums)
    assert mutual > 0.2 * forward_count  # sparse GT: the landing pixel often holds no scan point of t+1
    assert np.median(sums) < 0.5 and np.mean(sums < 1.0) > 0.99


def test_a_rerun_keeps_the_flow_of_unchanged_videos(synth_small_rendered, flowed, tmp_path):
    """render_flow redoes only the videos whose depth maps or config changed (an added video only
    computes its own): a forced rerun on the same inputs keeps every file (the same inode)."""
    import os
    import shutil

    import yaml

    from rdc.cli import main

    shutil.copytree(flowed, tmp_path / "workspace", copy_function=os.link,
                    ignore=shutil.ignore_patterns("logs", ".tmp-*", ".resume"))
    config = yaml.safe_load(Path(synth_small_rendered["_config_path"]).read_text())
    config.update(input=synth_small_rendered["input"], workspace=str(tmp_path / "workspace"),
                  output=str(tmp_path / "output"))
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(config))
    before = {p: p.stat().st_ino for p in (tmp_path / "workspace" / "flow").glob("*/stride_1/*.npz")}
    assert len(before) == 2 * 59
    assert main(["run", "--config", str(tmp_path / "scene.yaml"), "--only", "render_flow", "--force"]) == 0
    assert {p: p.stat().st_ino for p in (tmp_path / "workspace" / "flow").glob("*/stride_1/*.npz")} == before
    config["render_flow"] = {"strides": [1, 3]}  # another config: every video again, with its new stride
    (tmp_path / "scene.yaml").write_text(yaml.safe_dump(config))
    assert main(["run", "--config", str(tmp_path / "scene.yaml"), "--only", "render_flow"]) == 0
    assert len(list((tmp_path / "workspace" / "flow").glob("*/stride_3/*.npz"))) == 2 * 57
    assert all(p.stat().st_ino != before[p] for p in before)


def test_bad_strides_are_one_line():
    from rdc.config import validate
    from rdc.errors import ConfigError
    from rdc.steps.render_flow import checked_strides

    with pytest.raises(ConfigError, match=r"render_flow.strides: must be >= 1, got 0"):
        validate({"input": "x", "render_flow": {"strides": [1, 0]}}, Path("."))
    with pytest.raises(ConfigError, match=r"render_flow.strides: expected whole numbers >= 1"):
        checked_strides({"strides": [1, 2.5]})
    with pytest.raises(ConfigError, match=r"export.formats: expected one of .* got 'ply'"):
        validate({"input": "x", "export": {"formats": ["kitti", "ply"]}}, Path("."))
    assert checked_strides({"strides": [3, 1, 3]}) == [1, 3]
