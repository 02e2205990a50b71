"""The plots of `rdc eval`, each with its data in a CSV file beside it.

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
from rdc.eval.align import fit_image
from rdc.eval.inputs import load_gt
from rdc.eval.kernels import DELTAS, LOG_RATIO_BINS, LOG_RATIO_RANGE
from rdc.eval.metrics import histogram_quantiles, prepare_frame
from rdc.plotting import pyplot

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


def log_ticks(ax, lo: float, hi: float, axis: str = "x") -> None:
    """The finest of 1-1.5-2-3-5-7, 1-2-5, 1-3 or decade ticks with at most 9 between lo and hi, plain
    labels, no minor labels."""
    from matplotlib.ticker import FixedLocator, NullFormatter

    decades = range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)
    for subs in ((1, 1.5, 2, 3, 5, 7), (1, 2, 5), (1, 3), (1,)):
        ticks = [s * 10.0 ** d for d in decades for s in subs if lo <= s * 10.0 ** d <= hi]
        if len(ticks) <= 9:
            break
    target = ax.xaxis if axis == "x" else ax.yaxis
    target.set_major_locator(FixedLocator(ticks))
    target.set_ticklabels([f"{t:.3g}" for t in ticks])
    target.set_minor_formatter(NullFormatter())


def _note(fig, lines: list[str]) -> None:
    if lines:
        fig.text(0.01, 0.01, "\n".join(lines), fontsize=8, va="bottom", ha="left", color="dimgray")


def _save(fig, path: Path, bottom: float = 0.0) -> Path:
    fig.tight_layout(rect=(0, bottom, 1, 1))
    fig.savefig(path, dpi=100)
    pyplot().close(fig)
    return path


def plot_error_vs_depth(out: Path, accumulators: dict, key: str, label: str) -> Path:
    """Median and 25-75 % band of the relative error per depth bin (GT or predicted depth)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    rows, notes = [], []
    for name, acc in accumulators.items():
        table = getattr(acc, f"rel_by_{key}")
        inner = table[1:-1]
        q = histogram_quantiles(inner)
        edges = acc.depth_edges
        centers = np.sqrt(edges[:-1] * edges[1:])
        line, = ax.plot(centers, np.clip(q[:, 1], REL_FLOOR, REL_CEIL), "o-", ms=3, label=name)
        ax.fill_between(centers, np.clip(q[:, 0], REL_FLOOR, REL_CEIL), np.clip(q[:, 2], REL_FLOOR, REL_CEIL),
                        alpha=0.2, color=line.get_color())
        rows += [(name, lo, hi, c, int(n), *v) for lo, hi, c, n, v in zip(edges[:-1], edges[1:], centers,
                                                                         inner.sum(1), q)]
        notes += _depth_axis_notes(name, table, edges, label)
    lo, hi = _filled_span(accumulators, key)
    ax.set(xscale="log", yscale="log", xlabel=label, xlim=(lo, hi),
           ylabel="relative error |est - gt| / gt\n(median, band 25-75 %)")
    log_ticks(ax, lo, hi)
    _rel_ticks(ax, [r[5:] for r in rows])
    ax.grid(True, which="major", alpha=0.3)
    ax.legend()
    _note(fig, notes)
    path = _save(fig, out / f"error_vs_{key}_depth.png", bottom=0.03 * len(notes))
    write_csv(path.with_suffix(".csv"), ["algorithm", "depth_lo_m", "depth_hi_m", "depth_m", "pixels", "q25",
                                         "median", "q75"], rows)
    return path


def _rel_ticks(ax, quantiles) -> None:
    """Readable ticks on the log relative-error axis, over the span of the drawn quantiles."""
    values = np.clip(np.array(quantiles, float).ravel(), REL_FLOOR, REL_CEIL)
    values = values[np.isfinite(values)]
    if values.size:
        lo, hi = values.min() / 1.2, values.max() * 1.2
        ax.set_ylim(lo, hi)
        log_ticks(ax, lo, hi, "y")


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
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    edges = np.linspace(*LOG_RATIO_RANGE, LOG_RATIO_BINS + 1)
    ratio = np.exp(0.5 * (edges[:-1] + edges[1:]))
    columns, notes = [ratio], []
    lo, hi = math.exp(LOG_RATIO_RANGE[0]), math.exp(LOG_RATIO_RANGE[1])
    for name, acc in accumulators.items():
        hist = acc.log_ratio_hist
        total = max(hist.sum(), 1)
        share = hist[1:-1] / total
        ax.plot(ratio, share, label=name)
        columns.append(share)
        summary = acc.summary()
        notes.append(f"{name}: {hist[0] / total:.2%} of the scored pixels below est/gt = {lo:.3g}, "
                     f"{hist[-1] / total:.2%} above {hi:.3g} (not drawn); GT pixels without prediction: "
                     f"{1 - summary['density']:.2%}" if summary["gt_pixels"] else f"{name}: no pixel")
    for delta in DELTAS:
        for x in (delta, 1 / delta):
            ax.axvline(x, color="gray", ls=":", lw=0.8)
    ax.set(xscale="log", xlabel="est / gt (dotted: 1.25^k and 1 / 1.25^k)",
           ylabel=f"share of the scored pixels per bin (bin width {np.diff(edges)[0]:g} in log)",
           title="distribution of est / gt", xlim=(lo, hi))
    log_ticks(ax, lo, hi)
    ax.legend()
    _note(fig, notes)
    path = _save(fig, out / "log_ratio.png", bottom=0.03 * len(notes))
    header = ["ratio"] + list(accumulators)
    shares = [acc.log_ratio_hist / max(acc.log_ratio_hist.sum(), 1) for acc in accumulators.values()]
    rows = [(f"<{lo:.6g}", *[s[0] for s in shares])] + list(zip(*columns)) + [(f">={hi:.6g}", *[s[-1] for s in shares])]
    write_csv(out / "log_ratio.csv", header, rows)
    return path


def plot_error_vs_fpv(out: Path, accumulators: dict) -> Path:
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8, 5.5))
    rows, notes = [], []
    for name, acc in accumulators.items():
        table = acc.rel_by_fpv
        q = histogram_quantiles(table[:-1])
        width = acc.fpv_max_px / acc.fpv_bins
        centers = (np.arange(acc.fpv_bins) + 0.5) * width
        line, = ax.plot(centers, np.clip(q[:, 1], REL_FLOOR, REL_CEIL), "o-", ms=3, label=name)
        ax.fill_between(centers, np.clip(q[:, 0], REL_FLOOR, REL_CEIL), np.clip(q[:, 2], REL_FLOOR, REL_CEIL),
                        alpha=0.2, color=line.get_color())
        rows += [(name, c - width / 2, c + width / 2, int(n), *v) for c, n, v in zip(centers, table[:-1].sum(1), q)]
        beyond = table[-1].sum() / max(table.sum(), 1)
        if beyond:
            notes.append(f"{name}: {beyond:.2%} of the pixels farther than {acc.fpv_max_px:g} px: not drawn")
            rows.append((name, acc.fpv_max_px, "inf", int(table[-1].sum()), *histogram_quantiles(table[-1:])[0]))
    ax.set(yscale="log", xlabel="distance to the flight-path vector (px)",
           ylabel="relative error |est - gt| / gt\n(median, band 25-75 %)")
    _rel_ticks(ax, [r[4:] for r in rows])
    ax.grid(True, which="major", alpha=0.3)
    ax.legend()
    _note(fig, notes)
    path = _save(fig, out / "error_vs_fpv.png", bottom=0.03 * len(notes))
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
    plt = pyplot()
    fig, axes = plt.subplots(1, len(accumulators), figsize=(7 * len(accumulators), 3.6), squeeze=False)
    for ax, (name, acc) in zip(axes[0], accumulators.items()):
        ax.axis("off")
        if acc.error_map_sum is None:
            continue
        block = max(1, math.ceil(max(acc.error_map_sum.shape) / 400))
        means = block_means(acc.error_map_sum, acc.error_map_count, block)
        finite = means[np.isfinite(means)]
        vmax = float(np.quantile(finite, 0.99)) if finite.size else 1.0
        cmap = pyplot().get_cmap("magma").with_extremes(bad="lightgray")
        image = ax.imshow(means, cmap=cmap, vmin=0, vmax=max(vmax, 1e-9), interpolation="nearest")
        fig.colorbar(image, ax=ax, extend="max", fraction=0.046,
                     label=f"mean |est - gt| / gt\n(scale to the 99th pct, {vmax:.3g})")
        ax.set_title(f"{name}: mean relative error per {block}x{block} px (grey: never scored)", fontsize=9)
        np.savetxt(out / f"error_map_{safe_name(name)}.csv", means, delimiter=",", fmt="%.6g",
                   header=f"mean relative error per {block}x{block} pixel block, row-major, nan = never scored")
    return _save(fig, out / "error_map.png")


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
    plt = pyplot()
    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(count, len(frames))).astype(int)]
    images = {f: next((p for p in (dataset / f"{f}.jpg", dataset / f"{f}.png") if p.is_file()), None) for f in picks}
    with_image = any(images.values())
    columns = int(with_image) + 1 + len(preds)
    gt_shape = load_gt(dataset, picks[0]).shape
    panel_h = 4 * gt_shape[0] / gt_shape[1] + 0.5
    fig, axes = plt.subplots(len(picks), columns, figsize=(4 * columns + 1.2, panel_h * len(picks)), squeeze=False,
                             layout="constrained")
    cmap = plt.get_cmap("turbo").with_extremes(bad="black")
    rows = []
    for row, frame in zip(axes, picks):
        gt = load_gt(dataset, frame, settings.gt_pixels)
        if with_image:
            if images[frame] is not None:
                row[0].imshow(cv2.imread(str(images[frame]))[:, :, ::-1])
            row[0].set_title(frame, fontsize=9)
            row = row[1:]
        shown, splat = display_depth(gt)
        finite = shown[np.isfinite(shown)]
        vmin, vmax = (np.quantile(finite, [0.02, 0.98]) if finite.size else (0.0, 1.0))
        image = row[0].imshow(shown, cmap=cmap, vmin=vmin, vmax=vmax, interpolation="nearest")
        row[0].set_title(("" if with_image else f"{frame}: ") + "ground truth"
                         + (f" (points {splat}x{splat} px)" if splat > 1 else ""), fontsize=9)
        aligned = settings.align != "none"
        for ax, (name, pred) in zip(row[1:], preds.items()):
            sequence_fit = (fitted or {}).get(name, {}).get(frame.split("/")[0])
            ax.imshow(aligned_prediction(gt, pred.load(frame, gt.shape), settings, sequence_fit), cmap=cmap,
                      vmin=vmin, vmax=vmax, interpolation="nearest")
            ax.set_title(name + (" (aligned)" if aligned else ""), fontsize=9)
        fig.colorbar(image, ax=list(row), fraction=0.02, pad=0.01, extend="both",
                     label="depth (m)")
        for ax in axes.ravel():
            ax.axis("off")
        rows.append((frame, float(vmin), float(vmax), splat))
    path = out / "samples.png"
    fig.savefig(path, dpi=72)
    plt.close(fig)
    write_csv(out / "samples.csv", ["frame", "depth_min_m", "depth_max_m", "gt_splat_px"], rows)
    return path
