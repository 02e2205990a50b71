"""Depth error metrics, accumulated frame by frame so that memory does not grow with the dataset.

Pooled metrics (the paper's table of error functions) sum over every valid pixel of every frame:
MAE, MRE, MLE (natural log), SAE (sqrt of mean squared error), SLE (sqrt of mean squared log error),
P_delta (share with |log(est / gt)| <= log(delta)), delta = 1.25, 1.25^2, 1.25^3. The monodepth2/BTS
metrics (abs_rel, sq_rel, rmse, rmse_log, silog, log10, a1-a3) are computed per image, then
averaged. Quantiles come from fine histograms.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

DELTAS = (1.25, 1.25 ** 2, 1.25 ** 3)
LOG_RATIO_RANGE = (-2.0, 2.0)
LOG_RATIO_BINS = 2000
REL_ERROR_MAX = 2.0
REL_ERROR_BINS = 400


def valid_pairs(gt_m: np.ndarray, est_m: np.ndarray, min_depth: float, max_depth: float):
    """(mask, gt, clipped est, count of invalid estimates) for one frame."""
    if gt_m.shape != est_m.shape:
        raise ValueError(f"prediction shape {est_m.shape} differs from the ground truth's {gt_m.shape}")
    gt_ok = np.isfinite(gt_m) & (gt_m >= min_depth) & (gt_m <= max_depth)
    est_ok = np.isfinite(est_m) & (est_m > 0)
    mask = gt_ok & est_ok
    return mask, gt_m[mask].astype(np.float64), np.clip(est_m[mask].astype(np.float64), min_depth, max_depth), \
        int((gt_ok & ~est_ok).sum())


@dataclass
class Accumulator:
    min_depth: float = 1e-2
    max_depth: float = 250.0
    depth_bins: int = 50
    fpv_bins: int = 40
    fpv_max_px: float = 800.0
    sums: dict = field(default_factory=lambda: dict.fromkeys(
        ("n", "abs", "rel", "log_abs", "sq", "log_sq", "p1", "p2", "p3"), 0.0))
    per_image: list = field(default_factory=list)
    invalid_estimates: int = 0
    frames: int = 0

    def __post_init__(self):
        self.log_ratio_hist = np.zeros(LOG_RATIO_BINS, np.int64)
        self.depth_edges = np.geomspace(self.min_depth, self.max_depth, self.depth_bins + 1)
        self.rel_by_gt = np.zeros((self.depth_bins, REL_ERROR_BINS), np.int64)
        self.rel_by_est = np.zeros((self.depth_bins, REL_ERROR_BINS), np.int64)
        self.rel_by_fpv = np.zeros((self.fpv_bins, REL_ERROR_BINS), np.int64)
        self.error_map_sum = None
        self.error_map_count = None

    def add(self, gt_m: np.ndarray, est_m: np.ndarray, fpv_xy: tuple[float, float] | None = None) -> None:
        mask, gt, est, invalid = valid_pairs(gt_m, est_m, self.min_depth, self.max_depth)
        self.invalid_estimates += invalid
        self.frames += 1
        if not len(gt):
            return
        diff, log_diff = est - gt, np.log(est) - np.log(gt)
        rel = np.abs(diff) / gt
        s = self.sums
        s["n"] += len(gt)
        s["abs"] += np.abs(diff).sum()
        s["rel"] += rel.sum()
        s["log_abs"] += np.abs(log_diff).sum()
        s["sq"] += (diff ** 2).sum()
        s["log_sq"] += (log_diff ** 2).sum()
        for key, delta in zip(("p1", "p2", "p3"), DELTAS):
            s[key] += (np.abs(log_diff) <= np.log(delta)).sum()
        self.per_image.append(per_image_metrics(gt, est))
        hist, _ = np.histogram(np.clip(log_diff, *LOG_RATIO_RANGE), LOG_RATIO_BINS, LOG_RATIO_RANGE)
        self.log_ratio_hist += hist
        rel_bin = np.minimum((rel / REL_ERROR_MAX * REL_ERROR_BINS).astype(int), REL_ERROR_BINS - 1)
        for table, depth in ((self.rel_by_gt, gt), (self.rel_by_est, est)):
            depth_bin = np.clip(np.searchsorted(self.depth_edges, depth) - 1, 0, self.depth_bins - 1)
            np.add.at(table, (depth_bin, rel_bin), 1)
        if fpv_xy is not None and np.all(np.isfinite(fpv_xy)):
            rows, cols = np.nonzero(mask)
            distance = np.hypot(cols + 0.5 - fpv_xy[0], rows + 0.5 - fpv_xy[1])
            fpv_bin = np.minimum((distance / self.fpv_max_px * self.fpv_bins).astype(int), self.fpv_bins - 1)
            np.add.at(self.rel_by_fpv, (fpv_bin, rel_bin), 1)
        if self.error_map_sum is None:
            self.error_map_sum, self.error_map_count = np.zeros(gt_m.shape), np.zeros(gt_m.shape, np.int64)
        if self.error_map_sum.shape == gt_m.shape:
            self.error_map_sum[mask] += rel
            self.error_map_count[mask] += 1

    def pooled(self) -> dict:
        s, n = self.sums, max(self.sums["n"], 1)
        return {"MAE": s["abs"] / n, "MRE": s["rel"] / n, "MLE": s["log_abs"] / n, "SAE": np.sqrt(s["sq"] / n),
                "SLE": np.sqrt(s["log_sq"] / n), "P_1.25": s["p1"] / n, "P_1.25^2": s["p2"] / n,
                "P_1.25^3": s["p3"] / n}

    def averaged(self) -> dict:
        if not self.per_image:
            return {}
        keys = self.per_image[0].keys()
        return {k: float(np.mean([m[k] for m in self.per_image])) for k in keys}

    def summary(self) -> dict:
        return {**{k: float(v) for k, v in self.pooled().items()}, **self.averaged(),
                "pixels": int(self.sums["n"]), "frames": self.frames, "invalid_estimates": self.invalid_estimates}


def per_image_metrics(gt: np.ndarray, est: np.ndarray) -> dict:
    """monodepth2 / BTS conventions, on one image's valid pixels."""
    ratio = np.maximum(gt / est, est / gt)
    log_diff = np.log(est) - np.log(gt)
    return {"abs_rel": float(np.mean(np.abs(gt - est) / gt)), "sq_rel": float(np.mean((gt - est) ** 2 / gt)),
            "rmse": float(np.sqrt(np.mean((gt - est) ** 2))),
            "rmse_log": float(np.sqrt(np.mean(log_diff ** 2))),
            "silog": float(np.sqrt(max(np.mean(log_diff ** 2) - np.mean(log_diff) ** 2, 0.0)) * 100),
            "log10": float(np.mean(np.abs(np.log10(gt) - np.log10(est)))),
            "a1": float(np.mean(ratio < 1.25)), "a2": float(np.mean(ratio < 1.25 ** 2)),
            "a3": float(np.mean(ratio < 1.25 ** 3))}


def histogram_quantiles(table: np.ndarray, quantiles=(0.25, 0.5, 0.75)) -> np.ndarray:
    """(rows, len(quantiles)) relative-error quantiles per row of a (rows, REL_ERROR_BINS) histogram."""
    centers = (np.arange(REL_ERROR_BINS) + 0.5) * REL_ERROR_MAX / REL_ERROR_BINS
    out = np.full((len(table), len(quantiles)), np.nan)
    for row, counts in enumerate(table):
        total = counts.sum()
        if total:
            cumulative = np.cumsum(counts) / total
            out[row] = [centers[np.searchsorted(cumulative, q)] for q in quantiles]
    return out
