"""Alignment of a prediction to the ground truth before scoring, on the valid pairs of an image or of
a whole sequence:

- median: pred * median(gt) / median(pred) (monodepth2's per-image median scaling);
- scale: least squares in depth, pred * s with s = sum(gt pred) / sum(pred^2);
- scale-shift: least squares in disparity (MiDaS-style), 1 / (s / pred + t) with (s, t) minimising
  sum((s / pred + t - 1 / gt)^2); the aligned disparity is floored at 1 / max_depth.

Per sequence, the sums of the least-squares fits add up over the frames; the exact median of every
valid pixel of a sequence comes from two histograms of the float32 bit patterns (the high 16 bits,
then the low 16 bits inside the bins of the middle ranks), so that memory stays bounded.
"""

from __future__ import annotations

import numpy as np

from rdc.eval import kernels as K

_MODES = {"median": K.ALIGN_SCALE, "scale": K.ALIGN_SCALE, "scale-shift": K.ALIGN_SCALE_SHIFT}


def solve_scale_shift(sums: np.ndarray) -> tuple[float, float]:
    """(s, t) of the least-squares fit s x + t ~ y from fit_sums' (n, ., ., sum x, sum y, sum x^2,
    sum x y); a constant prediction (no spread of x) gets s = 0, t = mean(y)."""
    n, _, _, sx, sy, sxx, sxy = sums
    det = n * sxx - sx * sx
    if n == 0:
        return np.nan, np.nan
    if not det > 1e-12 * n * sxx:
        return 0.0, sy / n
    return (n * sxy - sx * sy) / det, (sxx * sy - sx * sxy) / det


def factors_from_sums(align: str, sums: np.ndarray, medians: tuple[float, float] | None = None,
                      prescale: float = 1.0) -> tuple[int, float, float]:
    """(mode, k, t) for kernels.aligned on the raw prediction, from the sums (and medians) of the
    prescaled one."""
    if align == "none" or sums[0] == 0:
        return (K.ALIGN_SCALE, prescale, 0.0) if prescale != 1.0 else (K.ALIGN_NONE, 1.0, 0.0)
    if align == "median":
        return K.ALIGN_SCALE, prescale * medians[0] / medians[1], 0.0
    if align == "scale":
        return K.ALIGN_SCALE, prescale * sums[1] / sums[2], 0.0
    s, t = solve_scale_shift(sums)
    return K.ALIGN_SCALE_SHIFT, s / prescale, t


def fit_image(gt, est, window, limits, settings, prescale: float = 1.0) -> tuple[int, float, float]:
    """The settings' alignment fitted on one image's valid pairs."""
    if settings.align == "median":
        g, e = K.valid_values(gt, est, window, limits, prescale)
        if not len(g):
            return factors_from_sums("none", np.zeros(7), prescale=prescale)
        return factors_from_sums("median", np.array([len(g)] + [0.0] * 6), (np.median(g), np.median(e)), prescale)
    if settings.align == "none":
        return factors_from_sums("none", np.zeros(7), prescale=prescale)
    return factors_from_sums(settings.align, K.fit_sums(gt, est, window, limits, prescale), prescale=prescale)


class SequenceFit:
    """Sums (and, for the median, the bit-pattern histograms) of one sequence's valid pairs."""

    def __init__(self, align: str):
        self.align = align
        self.sums = np.zeros(7)
        self.high = np.zeros((2, 1 << 16), np.int64) if align == "median" else None
        self.low: dict = {}

    def add_sums(self, gt, est, window, limits) -> None:
        if self.align == "median":
            g, e = _float32_values(gt, est, window, limits)
            self.sums[0] += len(g)
            for i, values in enumerate((g, e)):
                self.high[i] += np.bincount(values.view(np.uint32) >> 16, minlength=1 << 16)
        else:
            self.sums += K.fit_sums(gt, est, window, limits, 1.0)

    def middle_bins(self) -> list[tuple[int, int]]:
        """(array 0 = gt / 1 = prediction, high-bits bin) holding the middle ranks."""
        return sorted({(i, bin_) for i in (0, 1) for bin_, _ in _rank_bins(self.high[i], self.sums[0])})

    def add_low(self, gt, est, window, limits, bins) -> None:
        g, e = _float32_values(gt, est, window, limits)
        for i, bin_ in bins:
            bits = (g, e)[i].view(np.uint32)
            low = np.bincount(bits[(bits >> 16) == bin_] & 0xFFFF, minlength=1 << 16)
            self.low[(i, bin_)] = self.low.get((i, bin_), 0) + low

    def merge(self, other: "SequenceFit") -> None:
        self.sums += other.sums
        if self.high is not None:
            self.high += other.high
        for key, low in other.low.items():
            self.low[key] = self.low.get(key, 0) + low

    def medians(self) -> tuple[float, float]:
        return tuple(_exact_median(self.high[i], self.low, i, self.sums[0]) for i in (0, 1))

    def factors(self) -> tuple[int, float, float]:
        medians = self.medians() if self.align == "median" and self.sums[0] else None
        return factors_from_sums(self.align, self.sums, medians)


def _float32_values(gt, est, window, limits):
    g, e = K.valid_values(gt, est, window, limits, 1.0)
    return g.astype(np.float32), e.astype(np.float32)


def _rank_bins(high: np.ndarray, n: float) -> list[tuple[int, int]]:
    """(bin, rank inside the bin) of the ranks (n - 1) // 2 and n // 2."""
    cumulative = np.cumsum(high)
    out = []
    for rank in sorted({(int(n) - 1) // 2, int(n) // 2}):
        bin_ = int(np.searchsorted(cumulative, rank, side="right"))
        out.append((bin_, rank - (int(cumulative[bin_ - 1]) if bin_ else 0)))
    return out


def _exact_median(high: np.ndarray, low: dict, i: int, n: float) -> float:
    values = []
    for bin_, rank in _rank_bins(high, n):
        low_bin = int(np.searchsorted(np.cumsum(low[(i, bin_)]), rank, side="right"))
        values.append(float(np.array([(bin_ << 16) | low_bin], np.uint32).view(np.float32)[0]))
    return float(np.mean(values)) if len(values) == 2 else values[0]
