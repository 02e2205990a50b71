"""Depth error metrics, accumulated frame by frame so that memory does not grow with the dataset.

Each frame leaves one row of sums per pixel group (kernels.STATS: every pixel, then each GT depth
range) and adds to the histograms and the error map. Every metric is a function of these sums:
pooled metrics (the paper's MAE, MRE, MLE, SAE, SLE, P_delta) of the sums over all frames, per-image
metrics (monodepth2 / BTS / the KITTI devkit) averaged over the frames, per-sequence and per-range
figures from the same rows. Quantiles come from fine log-spaced histograms with under- and
overflow bins (nothing is capped without a count).
"""

from __future__ import annotations

import math

import numpy as np

from rdc.eval import kernels as K
from rdc.eval.align import fit_image
from rdc.eval.kernels import DELTAS, LOG_RATIO_BINS, LOG_RATIO_RANGE, REL_BINS, REL_OCTAVES, REL_PER_OCTAVE
from rdc.eval.protocols import Settings, crop_window

__all__ = ["Accumulator", "DELTAS", "LOG_RATIO_BINS", "LOG_RATIO_RANGE", "LOWER_IS_BETTER", "METRICS",
           "REL_PER_OCTAVE", "histogram_quantiles", "rel_bin_edges", "scores"]

# key: (unit, lower is better, how it is averaged)
METRICS = {
    "density": ("share", False, "pooled"),
    "MAE": ("m", True, "pooled"), "MRE": ("", True, "pooled"), "MLE": ("", True, "pooled"),
    "SAE": ("m", True, "pooled"), "SLE": ("", True, "pooled"),
    "P_1.25": ("share", False, "pooled"), "P_1.25^2": ("share", False, "pooled"),
    "P_1.25^3": ("share", False, "pooled"),
    "abs_rel": ("", True, "image"), "sq_rel": ("m", True, "image"), "rmse": ("m", True, "image"),
    "rmse_log": ("", True, "image"), "silog": ("100 log", True, "image"), "log10": ("", True, "image"),
    "a1": ("share", False, "image"), "a2": ("share", False, "image"), "a3": ("share", False, "image"),
    "SILog": ("100 log", True, "image"), "sqErrorRel": ("%", True, "image"), "absErrorRel": ("%", True, "image"),
    "iRMSE": ("1/km", True, "image"), "iMAE": ("1/km", True, "image"), "mae": ("m", True, "image"),
}
LOWER_IS_BETTER = {k for k, (_, lower, _) in METRICS.items() if lower}


def pooled_metrics(total: np.ndarray, invalid: str) -> dict:
    """The paper's error functions over every scored pixel; P_delta over every GT pixel unless
    the policy is exclude."""
    n = total[K.N]
    hits_of = total[K.N] if invalid == "exclude" else total[K.N_GT]
    with np.errstate(invalid="ignore", divide="ignore"):
        return {"MAE": total[K.ABS] / n, "MRE": total[K.REL] / n, "MLE": total[K.ABS_D] / n,
                "SAE": np.sqrt(total[K.SQ] / n), "SLE": np.sqrt(total[K.D2] / n),
                "P_1.25": total[K.P1] / hits_of, "P_1.25^2": total[K.P2] / hits_of,
                "P_1.25^3": total[K.P3] / hits_of}


def image_metrics(rows: np.ndarray, invalid: str) -> dict:
    """Per-image metrics averaged over the images: error metrics over the images with a scored
    pixel, threshold metrics (a1-a3) over the images with a GT pixel (with one scored pixel under
    exclude, which leaves the missing ones out)."""
    scored = rows[rows[:, K.N] > 0]
    n = scored[:, K.N]
    mean_d, mean_d2 = scored[:, K.D] / n, scored[:, K.D2] / n
    silog = 100 * np.sqrt(np.maximum(mean_d2 - mean_d ** 2, 0.0))
    per_image = {"abs_rel": scored[:, K.REL] / n, "sq_rel": scored[:, K.SQ_REL] / n,
                 "rmse": np.sqrt(scored[:, K.SQ] / n), "rmse_log": np.sqrt(mean_d2), "silog": silog,
                 "log10": scored[:, K.ABS_D] / n / math.log(10), "SILog": silog,
                 "sqErrorRel": 100 * scored[:, K.SQ_REL2] / n, "absErrorRel": 100 * scored[:, K.REL] / n,
                 "iRMSE": 1000 * np.sqrt(scored[:, K.INV2] / n), "iMAE": 1000 * scored[:, K.INV] / n,
                 "mae": scored[:, K.ABS] / n}
    out = {k: float(np.mean(v)) if len(v) else math.nan for k, v in per_image.items()}
    hits_of = rows[:, K.N] if invalid == "exclude" else rows[:, K.N_GT]
    counted = rows[hits_of > 0]
    for key, column in (("a1", K.A1), ("a2", K.A2), ("a3", K.A3)):
        out[key] = float(np.mean(counted[:, column] / hits_of[hits_of > 0])) if len(counted) else math.nan
    return out


def counts(rows: np.ndarray) -> dict:
    """Frames and pixels of (frames, len(STATS)) rows: predicted_pixels are the GT pixels with a valid
    prediction as given, pixels the scored ones (more under the KITTI fill), invalid_estimates the
    GT pixels without a valid prediction as given."""
    n_gt, n_pred, n = (int(rows[:, i].sum()) for i in (K.N_GT, K.N_PRED, K.N))
    has_gt = rows[:, K.N_GT] > 0
    return {"frames": len(rows), "frames_without_gt": int((~has_gt).sum()),
            "frames_without_prediction": int((has_gt & (rows[:, K.N] == 0)).sum()),
            "gt_pixels": n_gt, "predicted_pixels": n_pred, "pixels": n, "invalid_estimates": n_gt - n_pred,
            "density": n_pred / n_gt if n_gt else math.nan}


def scores(rows: np.ndarray, invalid: str) -> dict:
    """Every metric and count of a set of frame rows (frames, len(STATS))."""
    rows = np.asarray(rows, np.float64).reshape(-1, len(K.STATS))
    total = rows.sum(0)
    return {**counts(rows), **{k: float(v) for k, v in pooled_metrics(total, invalid).items()},
            **image_metrics(rows, invalid)}


def depth_axis_range(settings: Settings) -> tuple[float, float]:
    """Depth span of the histograms' depth bins (the GT range, or 0.5-250 m where it is open)."""
    lo = settings.min_depth if settings.min_depth > 0 else 0.5
    hi = settings.max_depth if np.isfinite(settings.max_depth) else 250.0
    return lo, hi


def rel_bin_edges() -> np.ndarray:
    """Edges of the relative-error bins, underflow [0, 2^-14) and overflow [2^14, inf) included."""
    octaves = 2.0 ** np.arange(*REL_OCTAVES)
    inner = (octaves[:, None] * (1 + np.arange(REL_PER_OCTAVE) / REL_PER_OCTAVE)).ravel()
    return np.concatenate([[0.0], inner, [2.0 ** REL_OCTAVES[1], np.inf]])


class Accumulator:
    """One predictor's sums, histograms and error map over the frames added so far."""

    def __init__(self, min_depth: float = 1e-2, max_depth: float = 250.0, depth_bins: int = 50,
                 fpv_bins: int = 40, fpv_max_px: float = 800.0, settings: Settings | None = None,
                 map_shape: tuple | None = None, **options):
        self.settings = settings or Settings(min_depth=min_depth, max_depth=max_depth, **options)
        self.depth_bins, self.fpv_bins, self.fpv_max_px = depth_bins, fpv_bins, fpv_max_px
        lo, hi = depth_axis_range(self.settings)
        self.depth_edges = np.geomspace(lo, hi, depth_bins + 1)
        self.depth_axis = np.array([math.log(lo), depth_bins / math.log(hi / lo), depth_bins])
        self.edges = np.array(self.settings.ranges, np.float64)
        self.groups = 1 + max(len(self.edges) - 1, 0)
        self.rows: list[np.ndarray] = []
        self.names: list[str] = []
        self.order: list[int] = []
        self.factors: list[tuple[float, float]] = []
        self.log_ratio_hist = np.zeros(LOG_RATIO_BINS + 2, np.int64)
        self.rel_by_gt = np.zeros((depth_bins + 2, REL_BINS + 2), np.int64)
        self.rel_by_est = np.zeros((depth_bins + 2, REL_BINS + 2), np.int64)
        self.rel_by_fpv = np.zeros((fpv_bins + 1, REL_BINS + 2), np.int64)
        self.error_map_sum = self.error_map_count = None
        if map_shape is not None:
            self._allocate_map(map_shape)

    def _allocate_map(self, shape) -> None:
        self.error_map_sum, self.error_map_count = np.zeros(shape[:2]), np.zeros(shape[:2], np.int32)

    @property
    def frames(self) -> int:
        return len(self.rows)

    def add(self, gt: np.ndarray, est: np.ndarray, fpv_xy=None, *, prescale: float = 1.0, fitted=None,
            name: str = "", index: int | None = None) -> None:
        """Score one frame. prescale: a factor applied first (the odometry scale); fitted: (mode, k, t)
        of an alignment fitted elsewhere (per sequence), else the settings' alignment is fitted on
        this image."""
        gt, est, scored, window, limits = prepare_frame(gt, est, self.settings)
        mode, k, t = fitted if fitted is not None else fit_image(gt, scored, window, limits, self.settings, prescale)
        floor = 1.0 / self.settings.max_depth if np.isfinite(self.settings.max_depth) else 0.0
        stats = np.zeros((self.groups, len(K.STATS)))
        fpv = np.array([*fpv_xy, self.fpv_bins / self.fpv_max_px, 1.0]) \
            if fpv_xy is not None and np.all(np.isfinite(fpv_xy)) else np.zeros(4)
        if self.error_map_sum is None:
            self._allocate_map(gt.shape)
        K.score_frame(gt, est, scored, window, limits, np.array([mode, k, t, floor], np.float64), self.edges, fpv,
                      self.depth_axis, stats, self.log_ratio_hist, self.rel_by_gt, self.rel_by_est,
                      self.rel_by_fpv, self.error_map_sum, self.error_map_count)
        self.rows.append(stats)
        self.names.append(name)
        self.order.append(len(self.order) if index is None else index)
        self.factors.append((k, t))

    def merge(self, other: "Accumulator") -> None:
        self.rows += other.rows
        self.names += other.names
        self.order += other.order
        self.factors += other.factors
        for key in ("log_ratio_hist", "rel_by_gt", "rel_by_est", "rel_by_fpv"):
            getattr(self, key).__iadd__(getattr(other, key))
        if other.error_map_sum is not None:
            if self.error_map_sum is None:
                self._allocate_map(other.error_map_sum.shape)
            if other.error_map_sum.shape == self.error_map_sum.shape:
                self.error_map_sum += other.error_map_sum
                self.error_map_count += other.error_map_count

    def table(self, group: int = 0) -> np.ndarray:
        """(frames, len(STATS)) rows of one pixel group, in frame order."""
        if not self.rows:
            return np.zeros((0, len(K.STATS)))
        order = np.argsort(self.order, kind="stable")
        return np.stack(self.rows)[order, group]

    def summary(self) -> dict:
        return scores(self.table(), self.settings.invalid)

    def by_sequence(self) -> dict:
        rows, names = self.table(), np.array(self.names)[np.argsort(self.order, kind="stable")]
        sequences = np.array([n.split("/")[0] for n in names])
        return {seq: scores(rows[sequences == seq], self.settings.invalid) for seq in dict.fromkeys(sequences)}

    def by_range(self) -> dict:
        return {f"{a:g}-{b:g}": scores(self.table(1 + i), self.settings.invalid)
                for i, (a, b) in enumerate(zip(self.edges, self.edges[1:]))}

    def alignment_factors(self) -> dict:
        if self.settings.align == "none" or not self.factors:
            return {}
        k = np.array([f[0] for f in self.factors])
        k = k[np.isfinite(k)]
        return {"scale_median": float(np.median(k)), "scale_std": float(np.std(k))} if len(k) else {}


def prepare_frame(gt: np.ndarray, est: np.ndarray, settings: Settings):
    """(gt, est, scored, window, limits): both maps in one float dtype (only the narrower one is
    converted), the map to score (est, or est filled as the KITTI devkit does), the crop window and
    the kernels' depth limits."""
    if gt.shape != est.shape:
        raise ValueError(f"prediction shape {est.shape} differs from the ground truth's {gt.shape}")
    dtype = np.result_type(gt.dtype, est.dtype, np.float32)
    gt, est = gt.astype(dtype, copy=False), est.astype(dtype, copy=False)
    scored = K.kitti_fill(est) if settings.invalid == "interpolate" else est
    return gt, est, scored, crop_window(gt.shape, settings.crop), settings.limits()


def histogram_quantiles(table: np.ndarray, quantiles=(0.25, 0.5, 0.75)) -> np.ndarray:
    """(rows, len(quantiles)) relative-error quantiles per row of a (rows, REL_BINS + 2) histogram,
    interpolated linearly inside the bin; inf when the quantile lies in the overflow bin (>= 2^14);
    NaN for empty rows."""
    edges = rel_bin_edges()
    out = np.full((len(table), len(quantiles)), np.nan)
    for row, row_counts in enumerate(table):
        total = row_counts.sum()
        if not total:
            continue
        cumulative = np.cumsum(row_counts)
        for i, q in enumerate(quantiles):
            j = int(np.searchsorted(cumulative, q * total))
            before = cumulative[j - 1] if j else 0
            frac = (q * total - before) / row_counts[j]
            out[row, i] = _within_bin(edges[j], edges[j + 1], frac)
    return out




def _within_bin(lo: float, hi: float, frac: float) -> float:
    return lo + frac * (hi - lo) if np.isfinite(hi) else np.inf
