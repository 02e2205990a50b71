"""`rdc eval --protocol / --align / --invalid / --ranges` against plain re-implementations written here:
monodepth2's evaluate_depth.py (Garg crop, per-image median scaling, compute_errors), BTS's Eigen-crop
evaluation, the KITTI devkit's evaluate_depth.cpp (with its interpolateBackground), MiDaS-style
least-squares alignment in disparity, per-sequence alignment, per-range and per-sequence rows."""

import json

import numpy as np
import pytest

from rdc.eval.report import evaluate

EXACT = dict(rel=1e-10, abs=1e-12)
SHAPE = (48, 160)


# ---- plain re-implementations -------------------------------------------------------------------

def md2_compute_errors(gt, pred):
    """monodepth2's compute_errors."""
    thresh = np.maximum(gt / pred, pred / gt)
    a1, a2, a3 = (thresh < 1.25).mean(), (thresh < 1.25 ** 2).mean(), (thresh < 1.25 ** 3).mean()
    rmse = np.sqrt(((gt - pred) ** 2).mean())
    rmse_log = np.sqrt(((np.log(gt) - np.log(pred)) ** 2).mean())
    abs_rel = np.mean(np.abs(gt - pred) / gt)
    sq_rel = np.mean(((gt - pred) ** 2) / gt)
    return dict(abs_rel=abs_rel, sq_rel=sq_rel, rmse=rmse, rmse_log=rmse_log, a1=a1, a2=a2, a3=a3)


def bts_compute_errors(gt, pred):
    """BTS / AdaBins' compute_errors."""
    thresh = np.maximum(gt / pred, pred / gt)
    err = np.log(pred) - np.log(gt)
    return dict(silog=np.sqrt(np.mean(err ** 2) - np.mean(err) ** 2) * 100,
                log10=np.mean(np.abs(np.log10(pred) - np.log10(gt))), abs_rel=np.mean(np.abs(gt - pred) / gt),
                sq_rel=np.mean((gt - pred) ** 2 / gt), rmse=np.sqrt(np.mean((gt - pred) ** 2)),
                rmse_log=np.sqrt(np.mean((np.log(gt) - np.log(pred)) ** 2)), a1=(thresh < 1.25).mean(),
                a2=(thresh < 1.25 ** 2).mean(), a3=(thresh < 1.25 ** 3).mean())


def crop_mask(shape, shares):
    h, w = shape
    crop = np.array([shares[0] * h, shares[1] * h, shares[2] * w, shares[3] * w]).astype(np.int32)
    mask = np.zeros(shape, bool)
    mask[crop[0]:crop[1], crop[2]:crop[3]] = True
    return mask


GARG = (0.40810811, 0.99189189, 0.03594771, 0.96405229)
EIGEN = (0.3324324, 0.91351351, 0.0359477, 0.96405229)


def md2_evaluate(gts, preds, median_scaling=True):
    """monodepth2's evaluate_depth.py loop on the Eigen split: Garg crop, 1e-3 < gt < 80."""
    errors = []
    for gt, pred in zip(gts, preds):
        mask = (gt > 1e-3) & (gt < 80) & crop_mask(gt.shape, GARG)
        g, p = gt[mask], pred[mask]
        if median_scaling:
            p = p * (np.median(g) / np.median(p))
        p = np.clip(p, 1e-3, 80)
        errors.append(md2_compute_errors(g, p))
    return {k: np.mean([e[k] for e in errors]) for k in errors[0]}


def kitti_interpolate_background(pred):
    """The devkit's DepthImage::interpolateBackground, loop by loop (-1 = invalid)."""
    d = np.where(np.isfinite(pred) & (pred > 0), pred, -1.0).astype(np.float64)
    h, w = d.shape
    for v in range(h):
        count = 0
        for u in range(w):
            if d[v, u] >= 0:
                if count >= 1:
                    u1, u2 = u - count, u - 1
                    if u1 > 0 and u2 < w - 1:
                        d[v, u1:u2 + 1] = min(d[v, u1 - 1], d[v, u2 + 1])
                count = 0
            else:
                count += 1
        valid = np.flatnonzero(d[v] >= 0)
        if len(valid):
            d[v, :valid[0]] = d[v, valid[0]]
            d[v, valid[-1] + 1:] = d[v, valid[-1]]
    for u in range(w):
        valid = np.flatnonzero(d[:, u] >= 0)
        if len(valid):
            d[:valid[0], u] = d[valid[0], u]
            d[valid[-1] + 1:, u] = d[valid[-1], u]
    return d


def kitti_depth_error(gt, pred):
    """evaluate_depth.cpp's depthError on the GT pixels (> 0), in the leaderboard's units."""
    m = (gt > 0) & np.isfinite(gt)
    g, p = gt[m], pred[m]
    d_err = np.abs(g - p)
    log_diff = np.log(g) - np.log(p)
    n = len(g)
    return dict(SILog=np.sqrt(np.sum(log_diff ** 2) / n - np.sum(log_diff) ** 2 / n ** 2) * 100,
                sqErrorRel=np.sum(d_err ** 2 / (g * g)) / n * 100, absErrorRel=np.sum(d_err / g) / n * 100,
                iRMSE=np.sqrt(np.sum((1 / g - 1 / p) ** 2) / n) * 1000, iMAE=np.sum(np.abs(1 / g - 1 / p)) / n * 1000)


# ---- data -----------------------------------------------------------------------------------------

def write_set(root, name, maps: dict):
    for frame, depth in maps.items():
        path = root / name / f"{frame}.npy"
        path.parent.mkdir(parents=True, exist_ok=True)
        np.save(path, depth.astype(np.float32))


def lidar_like_gt(rng, shape=SHAPE):
    """Sparse GT from 0.5 to 100 m: 0 and inf where none, some pixels exactly at 80 m."""
    gt = rng.uniform(0.5, 100, shape)
    gt[rng.uniform(size=shape) < 0.6] = np.inf
    gt[rng.uniform(size=shape) < 0.1] = 0.0
    gt[rng.uniform(size=shape) < 0.02] = 80.0
    return gt


@pytest.fixture
def kitti_like(tmp_path):
    """Two sequences of GT and a prediction off by an unknown scale per image, with noise and a few
    predictions below 1e-3 m after scaling (clipped by monodepth2)."""
    rng = np.random.default_rng(7)
    gts, preds = {}, {}
    for seq in ("a", "b"):
        for i in range(5):
            frame = f"{seq}/{i:06d}"
            gt = lidar_like_gt(rng)
            pred = np.where(np.isfinite(gt) & (gt > 0), gt, 30.0) * rng.uniform(0.02, 0.5)
            pred *= np.exp(rng.normal(0, 0.15, SHAPE))
            pred[rng.uniform(size=SHAPE) < 0.01] = 1e-6
            gts[frame], preds[frame] = gt, pred
    write_set(tmp_path, "gt", gts)
    write_set(tmp_path, "pred", preds)
    as_read = {f: np.load(tmp_path / "pred" / f"{f}.npy").astype(np.float64) for f in preds}
    gt_read = {f: np.load(tmp_path / "gt" / f"{f}.npy").astype(np.float64) for f in gts}
    return tmp_path, gt_read, as_read


def approx_equal(ours: dict, theirs: dict):
    for key, value in theirs.items():
        assert ours[key] == pytest.approx(value, **EXACT), key


# ---- protocols --------------------------------------------------------------------------------------

def test_monodepth2_protocol_equals_monodepth2_evaluate_depth(kitti_like):
    root, gts, preds = kitti_like
    summary = evaluate(root / "gt", {"m": root / "pred"}, root / "r", protocol="monodepth2")
    approx_equal(summary["m"], md2_evaluate(gts.values(), preds.values()))
    settings = json.loads((root / "r" / "summary.json").read_text())["settings"]
    assert settings["protocol"] == "monodepth2" and settings["align"] == "median" and settings["crop"] == "garg"
    unscaled = evaluate(root / "gt", {"m": root / "pred"}, root / "r2", protocol="monodepth2", align="none")
    approx_equal(unscaled["m"], md2_evaluate(gts.values(), preds.values(), median_scaling=False))


def test_eigen_protocol_equals_bts_eigen_crop_evaluation(kitti_like):
    root, gts, _ = kitti_like
    rng = np.random.default_rng(3)
    metric = {f: np.where(np.isfinite(g) & (g > 0), g, 40.0) * np.exp(rng.normal(0.05, 0.2, g.shape))
              for f, g in gts.items()}
    write_set(root, "metric", metric)
    metric = {f: np.load(root / "metric" / f"{f}.npy").astype(np.float64) for f in metric}
    summary = evaluate(root / "gt", {"m": root / "metric"}, root / "r", protocol="eigen")
    errors = []
    for f, gt in gts.items():
        pred = np.clip(metric[f], 1e-3, 80)
        mask = (gt > 1e-3) & (gt < 80) & crop_mask(gt.shape, EIGEN)
        errors.append(bts_compute_errors(gt[mask], pred[mask]))
    approx_equal(summary["m"], {k: np.mean([e[k] for e in errors]) for k in errors[0]})


def test_kitti_protocol_equals_the_devkit_with_its_background_fill(tmp_path):
    """Holes in the prediction (random pixels, the first rows, a left block) are filled as the
    devkit does; no crop, no cap, no clipping; the density is that of the prediction as given."""
    rng = np.random.default_rng(11)
    gts, preds = {}, {}
    for i in range(4):
        gt = lidar_like_gt(rng)
        pred = np.where(np.isfinite(gt) & (gt > 0), gt, 25.0) * np.exp(rng.normal(0, 0.1, SHAPE))
        pred[rng.uniform(size=SHAPE) < 0.2] = np.nan
        pred[:3] = 0.0
        pred[10:20, :7] = -1.0
        gts[f"s/{i:06d}"], preds[f"s/{i:06d}"] = gt, pred
    write_set(tmp_path, "gt", gts)
    write_set(tmp_path, "pred", preds)
    summary = evaluate(tmp_path / "gt", {"k": tmp_path / "pred"}, tmp_path / "r", protocol="kitti")
    errors, gt_pixels, predicted = [], 0, 0
    for f in gts:
        gt = np.load(tmp_path / "gt" / f"{f}.npy").astype(np.float64)
        raw = np.load(tmp_path / "pred" / f"{f}.npy").astype(np.float64)
        errors.append(kitti_depth_error(gt, kitti_interpolate_background(raw)))
        m = (gt > 0) & np.isfinite(gt)
        gt_pixels += m.sum()
        predicted += (m & np.isfinite(raw) & (raw > 0)).sum()
    approx_equal(summary["k"], {k: np.mean([e[k] for e in errors]) for k in errors[0]})
    assert summary["k"]["density"] == pytest.approx(predicted / gt_pixels) and summary["k"]["density"] < 0.8


def test_scale_shift_alignment_is_least_squares_in_disparity(kitti_like):
    """A relative-depth predictor, disparity = a / depth + b per image: MiDaS-style alignment (least
    squares on 1 / pred against 1 / gt, aligned disparity floored at 1 / 80) recovers it."""
    root, gts, _ = kitti_like
    rng = np.random.default_rng(5)
    relative = {}
    for f, gt in gts.items():
        depth = np.where(np.isfinite(gt) & (gt > 0), gt, 30.0)
        relative[f] = 1.0 / (rng.uniform(0.5, 2) / depth + rng.uniform(0.01, 0.1)) * np.exp(rng.normal(0, 0.05, SHAPE))
    write_set(root, "rel", relative)
    summary = evaluate(root / "gt", {"r": root / "rel"}, root / "r", protocol="monodepth2", align="scale-shift")
    errors = []
    for f, gt in gts.items():
        pred = np.load(root / "rel" / f"{f}.npy").astype(np.float64)
        mask = (gt > 1e-3) & (gt < 80) & crop_mask(gt.shape, GARG)
        x, y = 1 / pred[mask], 1 / gt[mask]
        (s, t), *_ = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)
        depth = np.clip(1 / np.maximum(s * x + t, 1 / 80), 1e-3, 80)
        errors.append(md2_compute_errors(gt[mask], depth))
    approx_equal(summary["r"], {k: np.mean([e[k] for e in errors]) for k in errors[0]})
    unaligned = evaluate(root / "gt", {"r": root / "rel"}, root / "r0", protocol="monodepth2", align="none")
    assert summary["r"]["abs_rel"] < 0.2 * unaligned["r"]["abs_rel"]


def test_scale_alignment_is_least_squares_in_depth(kitti_like):
    root, gts, preds = kitti_like
    summary = evaluate(root / "gt", {"m": root / "pred"}, root / "r", protocol="eigen", align="scale")
    errors = []
    for f, gt in gts.items():
        mask = (gt > 1e-3) & (gt < 80) & crop_mask(gt.shape, EIGEN)
        g, p = gt[mask], preds[f][mask]
        errors.append(bts_compute_errors(g, np.clip(p * np.sum(g * p) / np.sum(p * p), 1e-3, 80)))
    approx_equal(summary["m"], {k: np.mean([e[k] for e in errors]) for k in errors[0]})


@pytest.mark.parametrize("align", ["median", "scale"])
def test_per_sequence_alignment_fits_one_factor_per_sequence(kitti_like, align):
    """One factor over every valid pixel of a sequence (the exact median of all of them), applied to
    each of its frames; ties and an even count included."""
    root, gts, _ = kitti_like
    rng = np.random.default_rng(9)
    scale = {"a": 0.1, "b": 3.0}
    preds = {}
    for f, gt in gts.items():
        pred = np.where(np.isfinite(gt) & (gt > 0), gt, 5.0) * scale[f[0]] * np.exp(rng.normal(0, 0.2, SHAPE))
        pred[:2, :40] = 7.0  # ties
        preds[f] = pred
    write_set(root, "seq", preds)
    summary = evaluate(root / "gt", {"s": root / "seq"}, root / "r", align=align, align_per="sequence")
    preds = {f: np.load(root / "seq" / f"{f}.npy").astype(np.float64) for f in preds}
    masks = {f: (gt > 1e-2) & (gt < 250) for f, gt in gts.items()}
    g_all, e_all = [], []
    for seq in ("a", "b"):
        frames = [f for f in gts if f[0] == seq]
        g = np.concatenate([gts[f][masks[f]] for f in frames])
        p = np.concatenate([preds[f][masks[f]] for f in frames])
        factor = np.median(g) / np.median(p) if align == "median" else np.sum(g * p) / np.sum(p * p)
        g_all.append(g)
        e_all.append(np.clip(p * factor, 1e-2, 250))
    g, e = np.concatenate(g_all), np.concatenate(e_all)
    approx_equal(summary["s"], {"MAE": np.mean(np.abs(e - g)), "MRE": np.mean(np.abs(e - g) / g),
                                "SAE": np.sqrt(np.mean((e - g) ** 2)),
                                "P_1.25": np.mean(np.abs(np.log(e) - np.log(g)) <= np.log(1.25))})


def test_median_of_an_even_count_of_pixels_per_sequence(tmp_path):
    gt = np.full((2, 2), np.inf)
    gt[0] = [2.0, 4.0]
    est = np.array([[1.0, 3.0], [5.0, 5.0]])
    write_set(tmp_path, "gt", {"s/0": gt})
    write_set(tmp_path, "p", {"s/0": est})
    summary = evaluate(tmp_path / "gt", {"p": tmp_path / "p"}, tmp_path / "r", align="median", align_per="sequence")
    factor = np.median([2.0, 4.0]) / np.median([1.0, 3.0])
    assert summary["p"]["MAE"] == pytest.approx(np.mean(np.abs(np.array([1.0, 3.0]) * factor - [2.0, 4.0])), **EXACT)


# ---- missing predictions, ranges, sequences -------------------------------------------------------------

def test_fail_and_exclude_policies_per_image_thresholds(kitti_like):
    root, gts, preds = kitti_like
    holes = {f: np.where(np.random.default_rng(1).uniform(size=SHAPE) < 0.3, np.nan, p) for f, p in preds.items()}
    write_set(root, "holes", holes)
    holes = {f: np.load(root / "holes" / f"{f}.npy").astype(np.float64) for f in holes}
    fail = evaluate(root / "gt", {"h": root / "holes"}, root / "r1", protocol="eigen", align="median")["h"]
    exclude = evaluate(root / "gt", {"h": root / "holes"}, root / "r2", protocol="eigen", align="median",
                       invalid="exclude")["h"]
    a1_fail, a1_excl, abs_rel = [], [], []
    for f, gt in gts.items():
        counted = (gt > 1e-3) & (gt < 80) & crop_mask(gt.shape, EIGEN)
        predicted = counted & np.isfinite(holes[f]) & (holes[f] > 0)
        g, p = gt[predicted], holes[f][predicted]
        p = np.clip(p * np.median(g) / np.median(p), 1e-3, 80)
        hits = (np.maximum(g / p, p / g) < 1.25).sum()
        a1_fail.append(hits / counted.sum())
        a1_excl.append(hits / predicted.sum())
        abs_rel.append(np.mean(np.abs(g - p) / g))
    assert fail["a1"] == pytest.approx(np.mean(a1_fail), **EXACT)
    assert exclude["a1"] == pytest.approx(np.mean(a1_excl), **EXACT)
    assert fail["abs_rel"] == pytest.approx(np.mean(abs_rel), **EXACT) == exclude["abs_rel"]
    assert fail["a1"] < 0.75 * exclude["a1"]  # writing NaN does not pay


def test_per_range_and_per_sequence_rows(kitti_like):
    root, gts, preds = kitti_like
    evaluate(root / "gt", {"m": root / "pred"}, root / "r", ranges=(0, 10, 30, 250), align="median")
    data = json.loads((root / "r" / "summary.json").read_text())["predictors"]["m"]
    scaled = {}
    for f, gt in gts.items():
        m = (gt > 1e-2) & (gt < 250)
        scaled[f] = np.clip(preds[f] * np.median(gt[m]) / np.median(preds[f][m]), 1e-2, 250)
    for (lo, hi), key in zip(((0, 10), (10, 30), (30, 250)), ("0-10", "10-30", "30-250")):
        g = np.concatenate([gt[(gt > 1e-2) & (gt < 250) & (gt >= lo) & (gt < hi)] for gt in gts.values()])
        e = np.concatenate([scaled[f][(gt > 1e-2) & (gt < 250) & (gt >= lo) & (gt < hi)] for f, gt in gts.items()])
        assert data["ranges"][key]["MAE"] == pytest.approx(np.mean(np.abs(e - g)), **EXACT)
        assert data["ranges"][key]["gt_pixels"] == len(g)
    for seq in ("a", "b"):
        frames = [f for f in gts if f[0] == seq]
        g = np.concatenate([gts[f][(gts[f] > 1e-2) & (gts[f] < 250)] for f in frames])
        e = np.concatenate([scaled[f][(gts[f] > 1e-2) & (gts[f] < 250)] for f in frames])
        assert data["sequences"][seq]["SAE"] == pytest.approx(np.sqrt(np.mean((e - g) ** 2)), **EXACT)
        assert data["sequences"][seq]["frames"] == 5


def test_parallel_workers_give_the_plain_numbers(tmp_path):
    """40 frames in 2 worker processes, chunk by chunk: the same figures as monodepth2's loop."""
    rng = np.random.default_rng(2)
    gts = {f"s{i // 20}/{i:06d}": lidar_like_gt(rng, (24, 80)) for i in range(40)}
    preds = {f: np.where(np.isfinite(g) & (g > 0), g, 9.0) * np.exp(rng.normal(0, 0.2, g.shape)) for f, g in gts.items()}
    write_set(tmp_path, "gt", gts)
    write_set(tmp_path, "p", preds)
    summary = evaluate(tmp_path / "gt", {"p": tmp_path / "p"}, tmp_path / "r", protocol="monodepth2", workers=2)
    read = lambda name: [np.load(tmp_path / name / f"{f}.npy").astype(np.float64) for f in sorted(gts)]  # noqa: E731
    approx_equal(summary["p"], md2_evaluate(read("gt"), read("p")))
    assert summary["p"]["frames"] == 40


# ---- report and plots ----------------------------------------------------------------------------------

def test_quantiles_are_not_capped_and_every_plot_has_a_csv(kitti_like):
    """A constant 20 m predictor has relative errors up to ~40: the per-depth medians follow them
    (within the histogram's bin width, 64 bins per octave) instead of stopping at 2."""
    root, gts, _ = kitti_like
    write_set(root, "const", {f: np.full(SHAPE, 20.0) for f in gts})
    out = root / "r"
    evaluate(root / "gt", {"c": root / "const"}, out, min_depth=0.4, max_depth=250)
    table = np.genfromtxt(out / "error_vs_gt_depth.csv", delimiter=",", names=True, dtype=None, encoding=None)
    g = np.concatenate([gt[(gt > 0.4) & (gt < 250)] for gt in gts.values()])
    rel = np.abs(20.0 - g) / g
    checked = 0
    for row in table[table["pixels"] >= 100]:
        inside = (g >= row["depth_lo_m"]) & (g < row["depth_hi_m"])
        assert row["pixels"] == inside.sum()
        assert row["median"] == pytest.approx(np.median(rel[inside]), rel=0.016)
        checked += 1
    assert checked >= 10 and np.nanmax(table["median"]) > 10
    for png in out.glob("*.png"):
        csv = [png.with_suffix(".csv")] if png.stem != "error_map" else list(out.glob("error_map_*.csv"))
        assert csv and all(c.stat().st_size > 0 for c in csv), png.name
    shares = np.genfromtxt(out / "log_ratio.csv", delimiter=",", skip_header=1, usecols=1)
    assert shares.sum() == pytest.approx(1.0)  # with the rows below and above the axis


def test_summary_md_states_settings_units_counts_sequences_and_references(kitti_like):
    root, gts, preds = kitti_like
    write_set(root, "const", {f: np.full(SHAPE, 20.0) for f in gts})
    out = root / "r"
    evaluate(root / "gt", {"m": root / "pred"}, out, protocol="kitti", references={"constant": root / "const"})
    text = (out / "summary.md").read_text()
    for needle in ("Protocol **kitti**", "| alignment | none |", "| crop | none (whole image) |",
                   "interpolate: filled as the KITTI devkit does", "SILog (100 log)", "sqErrorRel (%)",
                   "iRMSE (1/km)", "| density |", "Reference predictors (not ranked)", "| constant |",
                   "## Counts", "## Per sequence", "| m | a | 5 |", "| m | b | 5 |"):
        assert needle in text, needle
    data = json.loads((out / "summary.json").read_text())
    assert data["predictors"]["constant"]["reference"] and not data["predictors"]["m"]["reference"]
    assert data["settings"]["max_depth"] is None and data["settings"]["invalid"] == "interpolate"
