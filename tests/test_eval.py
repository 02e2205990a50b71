"""Evaluation metrics against plain numpy formulas written here, and the report on real files."""

import json
import subprocess
import sys

import numpy as np
import pytest

from rdc.errors import UserError
from rdc.eval.metrics import Accumulator
from rdc.eval.report import evaluate


def _random_frames(seed=0, frames=4, shape=(30, 40)):
    rng = np.random.default_rng(seed)
    gts, ests = [], []
    for _ in range(frames):
        gt = rng.uniform(1, 80, shape)
        gt[rng.uniform(size=shape) < 0.2] = np.inf
        gts.append(gt)
        ests.append(gt * np.exp(rng.normal(0, 0.2, shape)))
    return gts, ests


def test_pooled_and_per_image_metrics_equal_plain_formulas():
    gts, ests = _random_frames()
    acc = Accumulator(min_depth=1e-2, max_depth=250)
    for gt, est in zip(gts, ests):
        acc.add(gt, est)
    summary = acc.summary()
    g = np.concatenate([gt[np.isfinite(gt)] for gt in gts])
    e = np.concatenate([est[np.isfinite(gt)] for gt, est in zip(gts, ests)])
    e = np.clip(e, 1e-2, 250)
    assert summary["MAE"] == pytest.approx(np.mean(np.abs(e - g)), rel=1e-10)
    assert summary["MRE"] == pytest.approx(np.mean(np.abs(e - g) / g), rel=1e-10)
    assert summary["MLE"] == pytest.approx(np.mean(np.abs(np.log(e) - np.log(g))), rel=1e-10)
    assert summary["SAE"] == pytest.approx(np.sqrt(np.mean((e - g) ** 2)), rel=1e-10)
    assert summary["SLE"] == pytest.approx(np.sqrt(np.mean((np.log(e) - np.log(g)) ** 2)), rel=1e-10)
    for key, delta in (("P_1.25", 1.25), ("P_1.25^2", 1.5625), ("P_1.25^3", 1.953125)):
        assert summary[key] == pytest.approx(np.mean(np.abs(np.log(e / g)) <= np.log(delta)), rel=1e-10)
    abs_rel, rmse, silog, a1 = [], [], [], []
    for gt, est in zip(gts, ests):
        m = np.isfinite(gt)
        gg, ee = gt[m], np.clip(est[m], 1e-2, 250)
        abs_rel.append(np.mean(np.abs(gg - ee) / gg))
        rmse.append(np.sqrt(np.mean((gg - ee) ** 2)))
        d = np.log(ee) - np.log(gg)
        silog.append(np.sqrt(np.mean(d ** 2) - np.mean(d) ** 2) * 100)
        a1.append(np.mean(np.maximum(gg / ee, ee / gg) < 1.25))
    assert summary["abs_rel"] == pytest.approx(np.mean(abs_rel), rel=1e-10)
    assert summary["rmse"] == pytest.approx(np.mean(rmse), rel=1e-10)
    assert summary["silog"] == pytest.approx(np.mean(silog), rel=1e-10)
    assert summary["a1"] == pytest.approx(np.mean(a1), rel=1e-10)


def test_perfect_prediction_and_a_hand_computed_case():
    gt = np.array([[1.0, 2.0], [4.0, np.inf]])
    acc = Accumulator()
    acc.add(gt, gt.copy())
    s = acc.summary()
    assert s["MAE"] == 0 and s["SLE"] == 0 and s["P_1.25"] == 1 and s["a1"] == 1 and s["pixels"] == 3
    acc = Accumulator()
    acc.add(gt, np.array([[2.0, 2.0], [2.0, 5.0]]))  # errors 1, 0, 2 on gt 1, 2, 4
    s = acc.summary()
    assert s["MAE"] == pytest.approx(1.0)
    assert s["MRE"] == pytest.approx((1 + 0 + 0.5) / 3)
    assert s["SAE"] == pytest.approx(np.sqrt(5 / 3))
    assert s["P_1.25"] == pytest.approx(1 / 3)


def test_invalid_predictions_exclude_policy_leaves_them_out():
    gt = np.full((2, 3), 10.0)
    est = np.array([[10.0, np.nan, -1.0], [0.0, np.inf, 12.0]])
    acc = Accumulator(invalid="exclude")
    acc.add(gt, est)
    s = acc.summary()
    assert s["invalid_estimates"] == 4 and s["pixels"] == 2 and s["density"] == pytest.approx(2 / 6)
    assert s["MAE"] == pytest.approx(1.0)
    assert s["P_1.25"] == 1.0 and s["a1"] == 1.0  # both predicted pixels are within 1.25
    with pytest.raises(ValueError, match="shape"):
        acc.add(gt, np.ones((3, 3)))


def test_invalid_predictions_fail_policy_counts_them_as_misses():
    """The default: NaN, inf, 0 and negative predictions miss every threshold; error metrics stay over
    the predicted pixels, next to the density."""
    gt = np.full((2, 3), 10.0)
    est = np.array([[10.0, np.nan, -1.0], [0.0, np.inf, 12.0]])
    acc = Accumulator()
    acc.add(gt, est)
    s = acc.summary()
    assert s["density"] == pytest.approx(2 / 6) and s["pixels"] == 2 and s["gt_pixels"] == 6
    assert s["MAE"] == pytest.approx(1.0) and s["abs_rel"] == pytest.approx(0.1)
    for key in ("P_1.25", "P_1.25^2", "P_1.25^3", "a1", "a2", "a3"):
        assert s[key] == pytest.approx(2 / 6), key
    nan_everywhere = Accumulator()
    nan_everywhere.add(gt, np.full(gt.shape, np.nan))
    s = nan_everywhere.summary()
    assert s["a1"] == 0 and s["P_1.25"] == 0 and s["density"] == 0 and s["frames_without_prediction"] == 1


@pytest.fixture
def dataset(tmp_path):
    gts, _ = _random_frames(seed=1, frames=3)
    root = tmp_path / "dataset"
    (root / "seq").mkdir(parents=True)
    for i, gt in enumerate(gts):
        np.save(root / "seq" / f"{i:06d}.npy", gt.astype(np.float32))
    return root, gts


def test_report_on_folders_npz_and_kitti_png(dataset, tmp_path):
    import cv2

    root, gts = dataset
    noisy, png = tmp_path / "noisy", tmp_path / "png"
    (noisy / "seq").mkdir(parents=True)
    (png / "seq").mkdir(parents=True)
    arrays = {}
    for i, gt in enumerate(gts):
        est = np.where(np.isfinite(gt), gt, 10.0) * 1.05
        np.save(noisy / "seq" / f"{i:06d}.npy", est.astype(np.float32))
        cv2.imwrite(str(png / "seq" / f"{i:06d}.png"), np.round(est * 256).astype(np.uint16))
        arrays[f"seq/{i:06d}"] = cv2.resize(est.astype(np.float32), (80, 60), interpolation=cv2.INTER_NEAREST)
    np.savez(tmp_path / "big.npz", **arrays)
    out = tmp_path / "report"
    summary = evaluate(root, {"noisy": noisy, "png": png, "big": tmp_path / "big.npz"}, out)
    assert summary["noisy"]["MRE"] == pytest.approx(0.05, rel=1e-5)
    assert summary["png"]["MRE"] == pytest.approx(0.05, abs=1e-3)
    assert summary["big"]["MRE"] == pytest.approx(0.05, rel=1e-5)  # resized back to the GT's size
    text = (out / "summary.md").read_text()
    assert "| noisy |" in text and "**" in text
    for name in ("log_ratio.svg", "error_vs_gt_depth.svg", "error_map.svg", "samples.svg", "log_ratio.csv"):
        assert (out / name).stat().st_size > 0
    median = evaluate(root, {"noisy": noisy}, tmp_path / "median", scale="median")
    assert median["noisy"]["MRE"] < 1e-6


def test_missing_predictions_are_named(dataset, tmp_path):
    root, _ = dataset
    (tmp_path / "partial" / "seq").mkdir(parents=True)
    np.save(tmp_path / "partial" / "seq" / "000000.npy", np.ones((30, 40), np.float32))
    with pytest.raises(UserError, match="2 of 3 frames missing, first: seq/000001"):
        evaluate(root, {"partial": tmp_path / "partial"}, tmp_path / "out")


def test_cli_eval(dataset, tmp_path):
    root, gts = dataset
    pred = tmp_path / "pred"
    (pred / "seq").mkdir(parents=True)
    for i, gt in enumerate(gts):
        np.save(pred / "seq" / f"{i:06d}.npy", np.full(gt.shape, 20.0, np.float32))
    result = subprocess.run([sys.executable, "-m", "rdc.cli", "eval", "--dataset", str(root), "--pred",
                             f"constant={pred}", "--out", str(tmp_path / "r")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    assert "constant" in result.stdout and "protocol rdc" in result.stdout
    data = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert data["predictors"]["constant"]["frames"] == 3
    assert data["settings"]["protocol"] == "rdc" and data["settings"]["align"] == "none"
    g = np.concatenate([gt[np.isfinite(gt)] for gt in gts])
    assert data["predictors"]["constant"]["MAE"] == pytest.approx(np.mean(np.abs(20.0 - g)), rel=1e-9)


def test_fpv_wise_error_plot_and_its_distances(dataset, tmp_path):
    root, gts = dataset
    pred = tmp_path / "pred"
    (pred / "seq").mkdir(parents=True)
    rows, cols = np.mgrid[0:30, 0:40]
    for i, gt in enumerate(gts):
        # error grows with the distance to the point (20, 15): the FPV curve must rise
        distance = np.hypot(cols + 0.5 - 20, rows + 0.5 - 15)
        np.save(pred / "seq" / f"{i:06d}.npy", (np.where(np.isfinite(gt), gt, 10) * (1 + distance / 100)).astype(np.float32))
    fpv = tmp_path / "fpv.txt"
    fpv.write_text("".join(f"seq/{i:06d} 20 15\n" for i in range(len(gts))))
    from rdc.eval.metrics import Accumulator, histogram_quantiles
    from rdc.eval.report import Prediction, read_fpv

    evaluate(root, {"pred": pred}, tmp_path / "report", fpv_file=fpv)
    assert (tmp_path / "report" / "error_vs_fpv.svg").stat().st_size > 0
    table = np.genfromtxt(tmp_path / "report" / "error_vs_fpv.csv", delimiter=",", names=True, dtype=None,
                          encoding=None)
    assert table["pixels"].sum() == sum(np.isfinite(gt).sum() for gt in gts)  # every scored pixel, none beyond
    acc = Accumulator(fpv_max_px=40, fpv_bins=8)
    for i, gt in enumerate(gts):
        acc.add(gt, Prediction("p", pred).load(f"seq/{i:06d}", gt.shape), read_fpv(fpv)[f"seq/{i:06d}"])
    medians = histogram_quantiles(acc.rel_by_fpv)[:, 1]
    filled = medians[np.isfinite(medians)]
    assert len(filled) >= 4 and np.all(np.diff(filled) > 0)
    assert filled[0] < 0.05 < filled[-1]


def test_odometry_scale_uses_the_ratio_of_displacements(dataset, tmp_path):
    """A predictor right up to a per-frame unknown scale, whose own poses carry that scale: the
    odometry factor (true / predicted displacement to the next frame) undoes it exactly."""
    import pandas as pd

    root, gts = dataset
    names = [f"{i:06d}" for i in range(len(gts))]
    pd.DataFrame({"name": names}).to_csv(root / "seq" / "metadata.csv", index=False)
    true_steps = np.array([0.8, 1.3])  # metres from frame 0 to 1 and 1 to 2
    true_poses = np.zeros((3, 3, 4))
    true_poses[:, :, :3] = np.eye(3)
    true_poses[:, 2, 3] = np.concatenate([[0], np.cumsum(true_steps)])
    np.savetxt(root / "seq" / "poses.txt", true_poses.reshape(3, 12))
    predictor_scale = np.array([0.25, 0.4, 0.4])  # the last frame uses its previous step
    predicted_poses = true_poses.copy()
    predicted_poses[:, 2, 3] = np.concatenate([[0], np.cumsum(true_steps * predictor_scale[:2])])
    pred = tmp_path / "pred"
    (pred / "seq").mkdir(parents=True)
    np.savetxt(pred / "seq" / "poses.txt", predicted_poses.reshape(3, 12))
    for name, gt, scale in zip(names, gts, predictor_scale):
        np.save(pred / "seq" / f"{name}.npy", (np.where(np.isfinite(gt), gt, 5.0) * scale).astype(np.float32))
    scaled = evaluate(root, {"sfm": pred}, tmp_path / "r", scale="odometry")
    assert scaled["sfm"]["MRE"] < 1e-6 and scaled["sfm"]["P_1.25"] == 1.0
    unscaled = evaluate(root, {"sfm": pred}, tmp_path / "r2")
    assert unscaled["sfm"]["MRE"] > 0.5
    (pred / "seq" / "poses.txt").unlink()
    with pytest.raises(UserError, match="poses.txt not found"):
        evaluate(root, {"sfm": pred}, tmp_path / "r3", scale="odometry")
