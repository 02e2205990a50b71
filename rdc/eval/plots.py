"""The plots of `rdc eval` (SVG), each with its data in a CSV file beside it.

No value is capped silently: what lies beyond an axis is counted in the plot's note; colour scales
are set on robust quantiles (and say so), sparse ground truth is splatted to be visible, log axes
carry 1-2-5 ticks.
"""

from __future__ import annotations

import csv
import math
import re
from pathlib import Path

import cv2
import numpy as np

from rdc.eval import kernels as K
from rdc.eval import svg
from rdc.eval.align import fit_image
from rdc.eval.inputs import load_gt
from rdc.eval.kernels import DELTAS, LOG_RATIO_BINS, LOG_RATIO_RANGE
from rdc.eval.metrics import histogram_quantiles, prepare_frame

REL_FLOOR, REL_CEIL = 2.0 ** K.REL_OCTAVES[0], 2.0 ** K.REL_OCTAVES[1]  # the histogram's under- and overflow edges


def write_csv(path: Path, header: list[str], rows) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows([_cell(v) for v in row] for row in rows)


def _cell(value):
    return f"{value:.6g}" if isinstance(value, (float, np.floating)) else value


def safe_name(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name)


def _rel_axis(quantiles) -> svg.Axis:
    """The log relative-error axis over the span of the drawn quantiles."""
    axis = svg.Axis("relative error |est - gt| / gt\n(median, band 25-75 %)", log=True)
    values = np.clip(np.array(quantiles, float).ravel(), REL_FLOOR, REL_CEIL)
    values = values[np.isfinite(values)]
    if values.size:
        axis.lo, axis.hi = values.min() / 1.2, values.max() * 1.2
    return axis


def plot_error_vs_depth(out: Path, accumulators: dict, key: str, label: str) -> Path:
    """Median and 25-75 % band of the relative error per depth bin (GT or predicted depth)."""
    rows, notes, drawn = [], [], []
    for name, acc in accumulators.items():
        table = getattr(acc, f"rel_by_{key}")
        inner = table[1:-1]
        q = histogram_quantiles(inner)
        edges = acc.depth_edges
        centers = np.sqrt(edges[:-1] * edges[1:])
        drawn.append((name, centers, np.clip(q, REL_FLOOR, REL_CEIL)))
        rows += [(name, lo, hi, c, int(n), *v) for lo, hi, c, n, v in zip(edges[:-1], edges[1:], centers,
                                                                         inner.sum(1), q)]
        notes += _depth_axis_notes(name, table, edges, label)
    lo, hi = _filled_span(accumulators, key)
    chart = svg.Chart(x=svg.Axis(label, log=True, lo=lo, hi=hi), y=_rel_axis([r[5:] for r in rows]), notes=notes)
    for name, centers, q in drawn:
        colour = chart.line(centers, q[:, 1], name, markers=True)
        chart.band(centers, q[:, 0], q[:, 2], colour)
    path = chart.save(out / f"error_vs_{key}_depth.svg")
    write_csv(path.with_suffix(".csv"), ["algorithm", "depth_lo_m", "depth_hi_m", "depth_m", "pixels", "q25",
                                         "median", "q75"], rows)
    return path


def _filled_span(accumulators: dict, key: str) -> tuple[float, float]:
    """Depth span of the bins that hold pixels (the whole axis when none does)."""
    acc = next(iter(accumulators.values()))
    filled = np.flatnonzero(sum(getattr(a, f"rel_by_{key}")[1:-1].sum(1) for a in accumulators.values()))
    if not len(filled):
        return acc.depth_edges[0], acc.depth_edges[-1]
    return acc.depth_edges[filled[0]], acc.depth_edges[filled[-1] + 1]


def _depth_axis_notes(name: str, table: np.ndarray, edges: np.ndarray, label: str) -> list[str]:
    total = table.sum()
    if not total:
        return []
    below, above = table[0].sum() / total, table[-1].sum() / total
    medians = histogram_quantiles(table[1:-1])[:, 1]
    capped = int(((medians >= REL_CEIL) | (medians <= REL_FLOOR)).sum())
    lines = []
    if below or above:
        lines.append(f"{name}: {below:.2%} of the pixels below {edges[0]:g} m, {above:.2%} above {edges[-1]:g} m "
                     f"({label.split(' (')[0]}): not drawn")
    if capped:
        lines.append(f"{name}: {capped} medians beyond [{REL_FLOOR:g}, {REL_CEIL:g}] drawn at the edge "
                     "(exact in the CSV)")
    return lines


def plot_log_ratio(out: Path, accumulators: dict) -> Path:
    """Distribution of est / gt, with the share beyond the axis and the share of missing predictions."""
    edges = np.linspace(*LOG_RATIO_RANGE, LOG_RATIO_BINS + 1)
    ratio = np.exp(0.5 * (edges[:-1] + edges[1:]))
    columns, notes = [ratio], []
    lo, hi = math.exp(LOG_RATIO_RANGE[0]), math.exp(LOG_RATIO_RANGE[1])
    chart = svg.Chart(title="distribution of est / gt",
                      x=svg.Axis("est / gt (dotted: 1.25^k and 1 / 1.25^k)", log=True, lo=lo, hi=hi),
                      y=svg.Axis(f"share of the scored pixels per bin (bin width {np.diff(edges)[0]:g} in log)",
                                 lo=0.0), grid=False)
    for name, acc in accumulators.items():
        hist = acc.log_ratio_hist
        total = max(hist.sum(), 1)
        share = hist[1:-1] / total
        chart.line(ratio, share, name)
        columns.append(share)
        summary = acc.summary()
        notes.append(f"{name}: {hist[0] / total:.2%} of the scored pixels below est/gt = {lo:.3g}, "
                     f"{hist[-1] / total:.2%} above {hi:.3g} (not drawn); GT pixels without prediction: "
                     f"{1 - summary['density']:.2%}" if summary["gt_pixels"] else f"{name}: no pixel")
    for delta in DELTAS:
        for x in (delta, 1 / delta):
            chart.vline(x)
    chart.y.hi = max(float(np.max(columns[1:])) * 1.05, 1e-6) if len(columns) > 1 else 1.0
    chart.notes = notes
    path = chart.save(out / "log_ratio.svg")
    header = ["ratio"] + list(accumulators)
    shares = [acc.log_ratio_hist / max(acc.log_ratio_hist.sum(), 1) for acc in accumulators.values()]
    rows = [(f"<{lo:.6g}", *[s[0] for s in shares])] + list(zip(*columns)) + [(f">={hi:.6g}", *[s[-1] for s in shares])]
    write_csv(out / "log_ratio.csv", header, rows)
    return path


def plot_error_vs_fpv(out: Path, accumulators: dict) -> Path:
    rows, notes, drawn = [], [], []
    for name, acc in accumulators.items():
        table = acc.rel_by_fpv
        q = histogram_quantiles(table[:-1])
        width = acc.fpv_max_px / acc.fpv_bins
        centers = (np.arange(acc.fpv_bins) + 0.5) * width
        drawn.append((name, centers, np.clip(q, REL_FLOOR, REL_CEIL)))
        rows += [(name, c - width / 2, c + width / 2, int(n), *v) for c, n, v in zip(centers, table[:-1].sum(1), q)]
        beyond = table[-1].sum() / max(table.sum(), 1)
        if beyond:
            notes.append(f"{name}: {beyond:.2%} of the pixels farther than {acc.fpv_max_px:g} px: not drawn")
            rows.append((name, acc.fpv_max_px, "inf", int(table[-1].sum()), *histogram_quantiles(table[-1:])[0]))
    chart = svg.Chart(x=svg.Axis("distance to the flight-path vector (px)"), y=_rel_axis([r[4:] for r in rows]),
                      notes=notes)
    for name, centers, q in drawn:
        colour = chart.line(centers, q[:, 1], name, markers=True)
        chart.band(centers, q[:, 0], q[:, 2], colour)
    path = chart.save(out / "error_vs_fpv.svg")
    write_csv(path.with_suffix(".csv"), ["algorithm", "distance_lo_px", "distance_hi_px", "pixels", "q25", "median",
                                         "q75"], rows)
    return path


def block_means(total: np.ndarray, count: np.ndarray, block: int) -> np.ndarray:
    """Mean per block x block pixels (NaN where no pixel was scored)."""
    h, w = total.shape
    H, W = -(-h // block) * block, -(-w // block) * block
    pad = ((0, H - h), (0, W - w))
    sums = np.pad(total, pad).reshape(H // block, block, W // block, block).sum((1, 3))
    counts = np.pad(count, pad).reshape(H // block, block, W // block, block).sum((1, 3))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)


def plot_error_map(out: Path, accumulators: dict) -> Path:
    """Mean relative error per block of pixels over all frames; colour scale 0 to the 99th
    percentile of the blocks (the rest shown at the top colour, as the colour bar's arrow says)."""
    shapes = [a.error_map_sum.shape for a in accumulators.values() if a.error_map_sum is not None]
    aspect = shapes[0][0] / shapes[0][1] if shapes else 0.5
    panels = svg.Panels(len(accumulators), 1, aspect, panel_width=560)
    for row, (name, acc) in enumerate(accumulators.items()):
        if acc.error_map_sum is None:
            panels.image(row, 0, None, f"{name}: no pixel scored")
            continue
        block = max(1, math.ceil(max(acc.error_map_sum.shape) / 400))
        means = block_means(acc.error_map_sum, acc.error_map_count, block)
        finite = means[np.isfinite(means)]
        vmax = max(float(np.quantile(finite, 0.99)) if finite.size else 1.0, 1e-9)
        panels.image(row, 0, svg.colour_mapped(means, 0.0, vmax, cv2.COLORMAP_MAGMA, bad=(211, 211, 211)),
                     f"{name}: mean relative error per {block}x{block} px (grey: never scored)", pixelated=True)
        panels.colour_bar(row, svg.ColourBar(0.0, vmax, cv2.COLORMAP_MAGMA,
                                             f"mean |est - gt| / gt\n(scale to the 99th pct, {vmax:.3g})", "max"))
        np.savetxt(out / f"error_map_{safe_name(name)}.csv", means, delimiter=",", fmt="%.6g",
                   header=f"mean relative error per {block}x{block} pixel block, row-major, nan = never scored")
    return panels.save(out / "error_map.svg")


def display_depth(gt: np.ndarray) -> tuple[np.ndarray, int]:
    """GT for display: sparse GT (under half the pixels) splatted with a min filter (the nearest
    depth wins) so that its points are visible; (map with NaN where none, splat size px)."""
    valid = np.isfinite(gt) & (gt > 0)
    if valid.mean() >= 0.5:
        return np.where(valid, gt, np.nan), 1
    size = max(3, round(gt.shape[1] / 250) | 1)
    empty = np.float32(np.finfo(np.float32).max)  # also cv2.erode's border value
    splat = cv2.erode(np.where(valid, gt, empty).astype(np.float32), np.ones((size, size), np.uint8))
    return np.where(splat < empty, splat, np.nan), size


def aligned_prediction(gt, est, settings, fitted=None) -> np.ndarray:
    """The prediction as scored (filled, aligned, clipped), for display; NaN where none."""
    gt, est, scored, window, limits = prepare_frame(gt, est, settings)
    mode, k, t = fitted or fit_image(gt, scored, window, limits, settings)
    e = scored.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        if mode == K.ALIGN_SCALE:
            e = e * k
        elif mode == K.ALIGN_SCALE_SHIFT:
            floor = 1.0 / settings.max_depth if np.isfinite(settings.max_depth) else 0.0
            disparity = np.maximum(k / e + t, floor)
            e = np.where(disparity > 0, 1.0 / disparity, np.nan)
        e = np.where((e > 0) & np.isfinite(e), np.clip(e, *settings.clip_range), np.nan)
    return e


def plot_samples(out: Path, dataset: Path, frames: list[str], preds: dict, settings, fitted=None,
                 count: int = 3) -> Path:
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(count, len(frames))).astype(int)]
    images = {f: next((p for p in (dataset / f"{f}.jpg", dataset / f"{f}.png") if p.is_file()), None) for f in picks}
    with_image = any(images.values())
    columns = int(with_image) + 1 + len(preds)
    gt_shape = load_gt(dataset, picks[0]).shape
    panels = svg.Panels(len(picks), columns, gt_shape[0] / gt_shape[1])
    aligned = settings.align != "none"
    rows = []
    for row, frame in enumerate(picks):
        gt = load_gt(dataset, frame, settings.gt_pixels)
        first = 0
        if with_image:
            photo = cv2.imread(str(images[frame])) if images[frame] is not None else None
            panels.image(row, 0, photo[:, :, ::-1] if photo is not None else None, frame, jpeg=True)
            first = 1
        shown, splat = display_depth(gt)
        finite = shown[np.isfinite(shown)]
        vmin, vmax = (np.quantile(finite, [0.02, 0.98]) if finite.size else (0.0, 1.0))
        panels.image(row, first, svg.colour_mapped(shown, vmin, vmax, cv2.COLORMAP_TURBO),
                     ("" if with_image else f"{frame}: ") + "ground truth"
                     + (f" (points {splat}x{splat} px)" if splat > 1 else ""))
        for column, (name, pred) in enumerate(preds.items(), start=first + 1):
            sequence_fit = (fitted or {}).get(name, {}).get(frame.split("/")[0])
            estimate = aligned_prediction(gt, pred.load(frame, gt.shape), settings, sequence_fit)
            panels.image(row, column, svg.colour_mapped(estimate, vmin, vmax, cv2.COLORMAP_TURBO),
                         name + (" (aligned)" if aligned else ""))
        panels.colour_bar(row, svg.ColourBar(float(vmin), float(vmax), cv2.COLORMAP_TURBO, "depth (m)", "both"))
        rows.append((frame, float(vmin), float(vmax), splat))
    path = panels.save(out / "samples.svg")
    write_csv(out / "samples.csv", ["frame", "depth_min_m", "depth_max_m", "gt_splat_px"], rows)
    return path
