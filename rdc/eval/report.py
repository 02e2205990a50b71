"""`rdc eval`: score predicted depth against a dataset's ground truth, with distributions and plots.

A dataset is a folder of `<sequence>/<frame>.npy` ground-truth maps (float32 metres, inf = none),
as the export and the workspace's depth/ write them. A prediction is a folder mirroring it with
`.npy` (or KITTI 16-bit `.png`, depth * 256) files, or one `.npz` keyed by `<sequence>/<frame>`.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import cv2
import numpy as np

from rdc.errors import UserError
from rdc.eval.poses import odometry_scales
from rdc.eval.metrics import (DELTAS, LOG_RATIO_BINS, LOG_RATIO_RANGE, Accumulator, histogram_quantiles,
                              valid_pairs)
from rdc.plotting import pyplot

log = logging.getLogger("rdc.eval")
LOWER_IS_BETTER = {"MAE", "MRE", "MLE", "SAE", "SLE", "abs_rel", "sq_rel", "rmse", "rmse_log", "silog", "log10"}


def dataset_frames(dataset: Path, list_file: Path | None) -> list[str]:
    if list_file is not None:
        names = [line.split()[0] for line in Path(list_file).read_text().splitlines() if line.strip()]
        return [n.removesuffix(".npy").removesuffix(".jpg") for n in names]
    return sorted(p.relative_to(dataset).with_suffix("").as_posix() for p in dataset.glob("*/*.npy"))


class Prediction:
    def __init__(self, name: str, path: Path, interpolation: str = "nearest"):
        self.name, self.path = name, Path(path)
        self.npz = np.load(self.path) if self.path.suffix == ".npz" else None
        self.interpolation = {"nearest": cv2.INTER_NEAREST, "linear": cv2.INTER_LINEAR}[interpolation]
        self.warned = False

    def has(self, frame: str) -> bool:
        if self.npz is not None:
            return frame in self.npz.files
        return (self.path / f"{frame}.npy").is_file() or (self.path / f"{frame}.png").is_file()

    def load(self, frame: str, shape: tuple[int, int]) -> np.ndarray:
        if self.npz is not None:
            depth = np.asarray(self.npz[frame], np.float32)
        elif (self.path / f"{frame}.npy").is_file():
            depth = np.load(self.path / f"{frame}.npy").astype(np.float32)
        else:
            raw = cv2.imread(str(self.path / f"{frame}.png"), cv2.IMREAD_UNCHANGED)
            depth = np.where(raw > 0, raw.astype(np.float32) / 256.0, np.nan)
        depth = np.squeeze(depth)
        if depth.shape != shape:
            if not self.warned:
                log.warning(f"{self.name}: predictions of {depth.shape[1]}x{depth.shape[0]} resized to the "
                            f"ground truth's {shape[1]}x{shape[0]}")
                self.warned = True
            depth = cv2.resize(depth, (shape[1], shape[0]), interpolation=self.interpolation)
        return depth


def read_fpv(path: Path | None) -> dict:
    """fpv.txt: `<frame> <x_px> <y_px>` per line."""
    if path is None:
        return {}
    out = {}
    for line in Path(path).read_text().splitlines():
        parts = line.split()
        if len(parts) >= 3:
            out[parts[0].removesuffix(".jpg")] = (float(parts[1]), float(parts[2]))
    return out


def median_scale(gt: np.ndarray, est: np.ndarray, min_depth: float, max_depth: float) -> float:
    mask, g, _, _ = valid_pairs(gt, est, min_depth, max_depth)
    return float(np.median(g) / np.median(est[mask])) if mask.any() else 1.0


def evaluate(dataset: Path, predictions: dict[str, Path], out: Path, list_file: Path | None = None,
             fpv_file: Path | None = None, min_depth: float = 1e-2, max_depth: float = 250.0,
             scale: str = "none", interpolation: str = "nearest", progress=None,
             prediction_poses: dict[str, Path] | None = None) -> dict:
    dataset = Path(dataset)
    frames = dataset_frames(dataset, list_file)
    if not frames:
        raise UserError(f"{dataset}: no ground-truth frame (<sequence>/<frame>.npy) found")
    preds = {name: Prediction(name, path, interpolation) for name, path in predictions.items()}
    for pred in preds.values():
        if not pred.path.exists():
            raise UserError(f"--pred {pred.name}: {pred.path} not found")
        missing = [f for f in frames if not pred.has(f)]
        if missing:
            raise UserError(f"--pred {pred.name}: {len(missing)} of {len(frames)} frames missing, first: "
                            + ", ".join(missing[:3]))
    odometry = {}
    if scale == "odometry":  # one factor per frame from the predictor's own motion
        for name, pred in preds.items():
            poses_root = (prediction_poses or {}).get(name, pred.path)
            odometry[name] = odometry_scales(dataset, poses_root, frames)
            bad = [f for f in frames if not np.isfinite(odometry[name][f]) or odometry[name][f] <= 0]
            if bad:
                log.warning(f"{name}: no odometry scale for {len(bad)} frames (missing or zero motion), "
                            f"first: {bad[0]}; they are left unscaled")
    fpv = read_fpv(fpv_file)
    accumulators = {name: Accumulator(min_depth, max_depth) for name in preds}
    iterator = progress(frames) if progress else frames
    for frame in iterator:
        gt = np.load(dataset / f"{frame}.npy")
        for name, pred in preds.items():
            est = pred.load(frame, gt.shape)
            if scale == "median":
                est = est * median_scale(gt, est, min_depth, max_depth)
            elif scale == "odometry":
                factor = odometry[name].get(frame, np.nan)
                est = est * factor if np.isfinite(factor) and factor > 0 else est
            accumulators[name].add(gt, est, fpv.get(frame))
    out.mkdir(parents=True, exist_ok=True)
    summary = {name: acc.summary() for name, acc in accumulators.items()}
    for name, acc in accumulators.items():
        if acc.invalid_estimates:
            log.warning(f"{name}: {acc.invalid_estimates} predicted pixels are NaN, inf, zero or negative: "
                        "counted as invalid and left out")
    write_report(out, summary, accumulators, dataset, frames, preds, bool(fpv))
    return summary


def write_report(out: Path, summary: dict, accumulators: dict, dataset: Path, frames: list[str], preds: dict,
                 with_fpv: bool) -> None:
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    plots = plot_distributions(out, accumulators, with_fpv)
    plots.append(plot_samples(out, dataset, frames, preds))
    keys = [k for k in next(iter(summary.values())) if k not in ("pixels", "frames", "invalid_estimates")]
    lines = ["# Depth evaluation", "", f"{len(frames)} frames of `{dataset}`.", "",
             "| algorithm | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    best = {k: (min if k in LOWER_IS_BETTER else max)(s[k] for s in summary.values()) for k in keys}
    for name, values in summary.items():
        cells = [f"**{values[k]:.4g}**" if values[k] == best[k] else f"{values[k]:.4g}" for k in keys]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines += ["", "Pooled over all pixels: MAE, MRE, MLE, SAE, SLE, P_delta; averaged per image: the others "
              "(see docs/metrics.md).", ""] + [f"![{p.stem}]({p.name})" for p in plots]
    (out / "summary.md").write_text("\n".join(lines) + "\n")


def plot_distributions(out: Path, accumulators: dict, with_fpv: bool) -> list[Path]:
    plt = pyplot()

    paths = []
    for key, label in (("rel_by_gt", "ground-truth depth (m)"), ("rel_by_est", "estimated depth (m)")):
        fig, ax = plt.subplots(figsize=(8, 5))
        rows = []
        for name, acc in accumulators.items():
            q = histogram_quantiles(getattr(acc, key))
            centers = np.sqrt(acc.depth_edges[:-1] * acc.depth_edges[1:])
            ax.plot(centers, q[:, 1], label=name)
            ax.fill_between(centers, q[:, 0], q[:, 2], alpha=0.25)
            rows += [(name, c, *v) for c, v in zip(centers, q)]
        ax.set(xscale="log", xlabel=label, ylabel="relative error |est - gt| / gt (median, 25-75 %)")
        ax.legend()
        path = out / f"error_vs_{key.removeprefix('rel_by_')}_depth.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        np.savetxt(path.with_suffix(".csv"), np.array([r[1:] for r in rows]), delimiter=",",
                   header="depth_m,q25,median,q75 (algorithms in the order of summary.json)", fmt="%.6g")
        paths.append(path)
    fig, ax = plt.subplots(figsize=(8, 5))
    edges = np.linspace(*LOG_RATIO_RANGE, LOG_RATIO_BINS + 1)
    ratio = np.exp(0.5 * (edges[:-1] + edges[1:]))
    columns = [ratio]
    for name, acc in accumulators.items():
        density = acc.log_ratio_hist / max(acc.log_ratio_hist.sum(), 1)
        ax.plot(ratio, density, label=name)
        columns.append(density)
    for delta in DELTAS:
        ax.axvline(delta, color="gray", ls=":")
        ax.axvline(1 / delta, color="gray", ls=":")
    ax.set(xscale="log", xlabel="est / gt", ylabel="share of pixels", title="log-ratio distribution")
    ax.legend()
    path = out / "log_ratio.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    np.savetxt(out / "log_ratio.csv", np.stack(columns, 1), delimiter=",", fmt="%.6g",
               header="ratio," + ",".join(accumulators))
    paths.append(path)
    if with_fpv:
        fig, ax = plt.subplots(figsize=(8, 5))
        for name, acc in accumulators.items():
            q = histogram_quantiles(acc.rel_by_fpv)
            centers = (np.arange(acc.fpv_bins) + 0.5) * acc.fpv_max_px / acc.fpv_bins
            ax.plot(centers, q[:, 1], label=name)
            ax.fill_between(centers, q[:, 0], q[:, 2], alpha=0.25)
        ax.set(xlabel="distance to the flight-path vector (px)", ylabel="relative error (median, 25-75 %)")
        ax.legend()
        path = out / "error_vs_fpv.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        paths.append(path)
    fig, axes = plt.subplots(1, len(accumulators), figsize=(6 * len(accumulators), 4.5), squeeze=False)
    for ax, (name, acc) in zip(axes[0], accumulators.items()):
        if acc.error_map_sum is not None:
            with np.errstate(invalid="ignore", divide="ignore"):
                image = ax.imshow(acc.error_map_sum / acc.error_map_count, cmap="magma", vmin=0)
            fig.colorbar(image, ax=ax, label="mean relative error")
        ax.set_title(f"{name}: per-pixel mean error")
        ax.axis("off")
    path = out / "error_map.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    paths.append(path)
    return paths


def plot_samples(out: Path, dataset: Path, frames: list[str], preds: dict, count: int = 3) -> Path:
    plt = pyplot()

    picks = [frames[i] for i in np.linspace(0, len(frames) - 1, min(count, len(frames))).astype(int)]
    columns = 2 + len(preds)
    fig, axes = plt.subplots(len(picks), columns, figsize=(4 * columns, 3 * len(picks)), squeeze=False)
    for row, frame in zip(axes, picks):
        gt = np.load(dataset / f"{frame}.npy")
        image_path = next((p for p in (dataset / f"{frame}.jpg", dataset / f"{frame}.png") if p.is_file()), None)
        if image_path is not None:
            row[0].imshow(cv2.imread(str(image_path))[:, :, ::-1])
        finite = gt[np.isfinite(gt)]
        vmax = float(np.quantile(finite, 0.98)) if finite.size else 1.0
        row[1].imshow(np.where(np.isfinite(gt), gt, np.nan), cmap="turbo", vmin=0, vmax=vmax)
        row[0].set_title(frame)
        row[1].set_title("ground truth")
        for ax, (name, pred) in zip(row[2:], preds.items()):
            ax.imshow(pred.load(frame, gt.shape), cmap="turbo", vmin=0, vmax=vmax)
            ax.set_title(name)
        for ax in row:
            ax.axis("off")
    fig.tight_layout()
    path = out / "samples.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
