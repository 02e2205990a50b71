"""Per-frame loops of `rdc eval` (numba): one pass over a frame's pixels gives every metric sum, every
histogram and the error map, reading the maps as they are (no float64 copy of a whole map).

The sums per pixel group (row of `stats`: 0 = every pixel, 1 + k = GT depth range k) are the columns
named in STATS; metrics.py turns them into metrics. Arithmetic is float64 whatever the map dtype.
"""

from __future__ import annotations

import math

import numba
import numpy as np

STATS = ("n_gt", "n_pred", "n", "abs", "sq", "rel", "sq_rel", "sq_rel2", "d", "d2", "abs_d", "inv", "inv2",
         "a1", "a2", "a3", "p1", "p2", "p3")
(N_GT, N_PRED, N, ABS, SQ, REL, SQ_REL, SQ_REL2, D, D2, ABS_D, INV, INV2,
 A1, A2, A3, P1, P2, P3) = range(len(STATS))
DELTAS = (1.25, 1.25 ** 2, 1.25 ** 3)
LOG_DELTAS = tuple(math.log(delta) for delta in DELTAS)

# Histograms: bin 0 is the underflow, the last bin the overflow (nothing is clipped into an edge bin).
LOG_RATIO_RANGE = (-3.0, 3.0)  # d = log(est / gt), natural log: est / gt from 0.05 to 20
LOG_RATIO_BINS = 3000
# Relative error |est - gt| / gt from 2^-14 (6.1e-5) to 2^14 (16384): 64 equal bins per octave (width
# 0.8-1.6 % of the value), indexed from the float's exponent and mantissa (math.frexp, no logarithm).
REL_OCTAVES = (-14, 14)
REL_PER_OCTAVE = 64
REL_BINS = (REL_OCTAVES[1] - REL_OCTAVES[0]) * REL_PER_OCTAVE

ALIGN_NONE, ALIGN_SCALE, ALIGN_SCALE_SHIFT = 0, 1, 2

_LR_LO = LOG_RATIO_RANGE[0]
_LR_SCALE = LOG_RATIO_BINS / (LOG_RATIO_RANGE[1] - LOG_RATIO_RANGE[0])
_REL_MIN = 2.0 ** REL_OCTAVES[0]
_T1, _T2, _T3 = DELTAS
_L1, _L2, _L3 = LOG_DELTAS


@numba.njit(cache=True, nogil=True)
def _bin(x, lo, scale, bins):
    """Index in a histogram with an underflow bin 0 and an overflow bin bins + 1."""
    position = (x - lo) * scale
    if not position >= 0:
        return 0
    if position >= bins:
        return bins + 1
    return 1 + int(position)


@numba.njit(cache=True, nogil=True)
def _rel_bin(rel):
    if rel < _REL_MIN:
        return 0
    mantissa, exponent = math.frexp(rel)  # rel = mantissa 2^exponent, 0.5 <= mantissa < 1
    b = 1 + (exponent - 1 - REL_OCTAVES[0]) * REL_PER_OCTAVE + int((mantissa - 0.5) * (2 * REL_PER_OCTAVE))
    return b if b <= REL_BINS else REL_BINS + 1


@numba.njit(cache=True, nogil=True)
def _range_index(g, edges):
    for k in range(len(edges) - 1):
        if edges[k] <= g < edges[k + 1]:
            return k
    return -1


@numba.njit(cache=True, nogil=True)
def aligned(e, align):
    """The prediction after the prescale and the alignment: align = (mode, k, t, disparity floor);
    scale: k * e; scale-shift (in disparity): 1 / max(k / e + t, floor). NaN when not positive."""
    mode = align[0]
    if mode == ALIGN_SCALE:
        return e * align[1]
    if mode == ALIGN_SCALE_SHIFT:
        disparity = align[1] * (1.0 / e) + align[2]
        if disparity < align[3]:
            disparity = align[3]
        return 1.0 / disparity if disparity > 0 else np.nan
    return e


@numba.njit(cache=True, nogil=True)
def _add(row, g, e, d, rel):
    diff = e - g
    sq = diff * diff
    inv = abs(1.0 / g - 1.0 / e)
    ratio = max(g / e, e / g)
    abs_d = abs(d)
    row[N] += 1
    row[ABS] += abs(diff)
    row[SQ] += sq
    row[REL] += rel
    row[SQ_REL] += sq / g
    row[SQ_REL2] += sq / (g * g)
    row[D] += d
    row[D2] += d * d
    row[ABS_D] += abs_d
    row[INV] += inv
    row[INV2] += inv * inv
    row[A1] += ratio < _T1
    row[A2] += ratio < _T2
    row[A3] += ratio < _T3
    row[P1] += abs_d <= _L1
    row[P2] += abs_d <= _L2
    row[P3] += abs_d <= _L3


@numba.njit(cache=True, nogil=True)
def score_frame(gt, raw, est, window, limits, align, edges, fpv, depth_axis, stats, log_hist, rel_by_gt,
                rel_by_est, rel_by_fpv, err_sum, err_count):
    """Accumulate one frame: `raw` is the prediction as given (for the density, n_pred), `est` the one
    scored (raw itself, or raw filled by kitti_fill). window = (row0, row1, col0, col1); limits =
    (gt_min, gt_max, clip_lo, clip_hi): GT counts where gt_min < gt < gt_max, predictions are clipped to [clip_lo, clip_hi];
    edges: GT depth ranges (rows 1.. of stats); fpv = (x, y, bins per px, on); depth_axis =
    (log of the first depth edge, bins per log unit, bins); err_sum / err_count are skipped unless
    they have the frame's shape."""
    use_map = err_sum.shape[0] == gt.shape[0] and err_sum.shape[1] == gt.shape[1]
    fpv_bins = rel_by_fpv.shape[0] - 1
    depth_bins = int(depth_axis[2])
    for r in range(window[0], window[1]):
        for c in range(window[2], window[3]):
            g = np.float64(gt[r, c])
            if not (g > limits[0] and g < limits[1]):
                continue
            k = _range_index(g, edges)
            p = raw[r, c]
            predicted = p > 0 and p < np.inf
            stats[0, N_GT] += 1
            stats[0, N_PRED] += predicted
            if k >= 0:
                stats[1 + k, N_GT] += 1
                stats[1 + k, N_PRED] += predicted
            e = np.float64(est[r, c])
            if not (e > 0 and e < np.inf):
                continue
            e = aligned(e, align)
            if not (e > 0 and e < np.inf):
                continue
            e = min(max(e, limits[2]), limits[3])
            log_g = math.log(g)
            log_e = math.log(e)
            d = log_e - log_g
            rel = abs(e - g) / g
            _add(stats[0], g, e, d, rel)
            if k >= 0:
                _add(stats[1 + k], g, e, d, rel)
            rb = _rel_bin(rel)
            log_hist[_bin(d, _LR_LO, _LR_SCALE, LOG_RATIO_BINS)] += 1
            rel_by_gt[_bin(log_g, depth_axis[0], depth_axis[1], depth_bins), rb] += 1
            rel_by_est[_bin(log_e, depth_axis[0], depth_axis[1], depth_bins), rb] += 1
            if fpv[3] > 0:
                dx, dy = c + 0.5 - fpv[0], r + 0.5 - fpv[1]
                rel_by_fpv[min(int(math.sqrt(dx * dx + dy * dy) * fpv[2]), fpv_bins), rb] += 1
            if use_map:
                err_sum[r, c] += rel
                err_count[r, c] += 1


@numba.njit(cache=True, nogil=True)
def _valid(g, e, limits):
    return g > limits[0] and g < limits[1] and e > 0 and e < np.inf


@numba.njit(cache=True, nogil=True)
def fit_sums(gt, est, window, limits, prescale):
    """Sums over the valid pairs for the least-squares fits, e = prescale * est:
    (n, sum g e, sum e^2, sum x, sum y, sum x^2, sum x y) with x = 1 / e, y = 1 / g."""
    out = np.zeros(7)
    for r in range(window[0], window[1]):
        for c in range(window[2], window[3]):
            g = np.float64(gt[r, c])
            e = np.float64(est[r, c]) * prescale
            if _valid(g, e, limits):
                x, y = 1.0 / e, 1.0 / g
                out[0] += 1
                out[1] += g * e
                out[2] += e * e
                out[3] += x
                out[4] += y
                out[5] += x * x
                out[6] += x * y
    return out


@numba.njit(cache=True, nogil=True)
def valid_values(gt, est, window, limits, prescale):
    """(gt, prescale * est) of the valid pairs, float64, in row-major order."""
    count = 0
    for r in range(window[0], window[1]):
        for c in range(window[2], window[3]):
            if _valid(np.float64(gt[r, c]), np.float64(est[r, c]) * prescale, limits):
                count += 1
    g_out, e_out = np.empty(count), np.empty(count)
    i = 0
    for r in range(window[0], window[1]):
        for c in range(window[2], window[3]):
            g, e = np.float64(gt[r, c]), np.float64(est[r, c]) * prescale
            if _valid(g, e, limits):
                g_out[i], e_out[i] = g, e
                i += 1
    return g_out, e_out


@numba.njit(cache=True, nogil=True)
def kitti_fill(est):
    """The KITTI devkit's DepthImage::interpolateBackground: per row, a gap between two predicted
    pixels takes the smaller of the two depths, the row's ends the nearest prediction; then per column
    the top and the bottom. Invalid (not finite and positive) in, NaN out where nothing filled it."""
    h, w = est.shape
    d = np.empty_like(est)
    for v in range(h):
        for u in range(w):
            x = est[v, u]
            d[v, u] = x if (x > 0 and x < np.inf) else -1.0
    for v in range(h):
        count = 0
        for u in range(w):
            if d[v, u] >= 0:
                if count >= 1:
                    u1, u2 = u - count, u - 1
                    if u1 > 0 and u2 < w - 1:
                        fill = min(d[v, u1 - 1], d[v, u2 + 1])
                        for uc in range(u1, u2 + 1):
                            d[v, uc] = fill
                count = 0
            else:
                count += 1
        for u in range(w):
            if d[v, u] >= 0:
                for u2 in range(u):
                    d[v, u2] = d[v, u]
                break
        for u in range(w - 1, -1, -1):
            if d[v, u] >= 0:
                for u2 in range(u + 1, w):
                    d[v, u2] = d[v, u]
                break
    for u in range(w):
        for v in range(h):
            if d[v, u] >= 0:
                for v2 in range(v):
                    d[v2, u] = d[v, u]
                break
        for v in range(h - 1, -1, -1):
            if d[v, u] >= 0:
                for v2 in range(v + 1, h):
                    d[v2, u] = d[v, u]
                break
    for v in range(h):
        for u in range(w):
            if d[v, u] < 0:
                d[v, u] = np.nan
    return d
