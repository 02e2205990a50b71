"""`rdc eval`: score predicted depth against a dataset's ground truth under a protocol, with counts,
per-sequence and per-range breakdowns, distributions and plots (docs/metrics.md).

A dataset is a folder of `<sequence>/<frame>.npy` ground-truth maps (float32 metres, inf = none),
as the export and the workspace's depth/ write them. A prediction is a folder mirroring it with
`.npy` (or KITTI 16-bit `.png`, depth * 256) files, or one `.npz` keyed by `<sequence>/<frame>`.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import numpy as np

from rdc.errors import UserError
from rdc.eval import plots
from rdc.eval.engine import Job, Workers, auto_workers, chunks, fit_sequences, score
from rdc.eval.inputs import (Prediction, check_ground_truth, check_predictions, dataset_frames, load_gt,
                             read_fpv)
from rdc.eval.metrics import LOWER_IS_BETTER, METRICS
from rdc.eval.protocols import Settings, describe, resolve_settings
from rdc.io.dataset_yaml import read_dataset_yaml
from rdc.units import METRES

__all__ = ["evaluate", "Prediction", "read_fpv", "dataset_frames", "CLI_COLUMNS"]
log = logging.getLogger("rdc.eval")
CLI_COLUMNS = {"rdc": ("density", "MAE", "MRE", "SAE", "P_1.25", "abs_rel", "rmse", "a1")}


def evaluate(dataset: Path, predictions: dict[str, Path], out: Path, list_file: Path | None = None,
             fpv_file: Path | None = None, min_depth: float | None = None, max_depth: float | None = None,
             scale: str = "none", interpolation: str = "nearest", progress=None,
             prediction_poses: dict[str, Path] | None = None, *, protocol: str = "rdc", align: str | None = None,
             align_per: str = "image", crop: str | None = None, invalid: str | None = None, ranges=None,
             references: dict[str, Path] | None = None, workers: int | None = None,
             gt_pixels: str = "all", executor=None, draw_plots: bool = True) -> dict:
    """Score every predictor (and reference predictor) and write the report into `out`; returns
    {name: overall metrics and counts}. None options take the protocol's default; `executor` (from
    rdc.executor) a Dask one to score the frames' chunks on its workers; without `draw_plots`, summary.json
    and summary.md only (no SVG nor CSV of the plots)."""
    settings = resolve_settings(protocol, min_depth, max_depth, crop, align, align_per, invalid, scale, ranges,
                                gt_pixels)
    dataset, out = Path(dataset), Path(out)
    units = dataset_units(dataset, settings)
    frames = dataset_frames(dataset, list_file)
    if not frames:
        raise UserError(f"{dataset}: no ground-truth frame (<sequence>/<frame>.npy) found")
    references = dict(references or {})
    clash = set(predictions) & set(references)
    if clash:
        raise UserError(f"{', '.join(sorted(clash))}: given both as --pred and --reference")
    paths = {**predictions, **references}
    preds = {name: Prediction(name, path, interpolation) for name, path in paths.items()}
    check_predictions(preds, frames)
    check_ground_truth(dataset, frames)
    job = Job(dataset, {name: (Path(p), interpolation) for name, p in paths.items()}, settings, read_fpv(fpv_file),
              _odometry(dataset, preds, frames, prediction_poses) if settings.odometry else {},
              load_gt(dataset, frames[0]).shape)
    count = auto_workers(len(frames), workers)
    frame_chunks = chunks(frames, count)
    with Workers(count, job, executor) as pool:
        per_sequence = settings.align_per == "sequence" and settings.align != "none"
        fitted = fit_sequences(pool, frame_chunks) if per_sequence else {}
        accumulators, resized = score(pool, frame_chunks, fitted, progress)
    run = {"workers": count, "worker_cpu_s": pool.worker_cpu_s, "worker_peak_rss_mb": pool.worker_rss_mb}
    for name, shape in resized.items():
        gt_shape = job.map_shape
        log.warning(f"{name}: predictions of {shape[1]}x{shape[0]} resized to the ground truth's "
                    f"{gt_shape[1]}x{gt_shape[0]}")
    summary = {name: acc.summary() for name, acc in accumulators.items()}
    _warn_missing(summary, settings)
    out.mkdir(parents=True, exist_ok=True)
    write_report(out, accumulators, settings, dataset, frames, preds, set(references), bool(job.fpv), fitted, run,
                 units=units, draw_plots=draw_plots)
    return summary


def dataset_units(dataset: Path, settings: Settings) -> str | None:
    """The unit dataset.yaml gives (None without one); absolute metrics on a dataset that is not in
    metres are refused unless the predictions are aligned to the ground truth."""
    units = (read_dataset_yaml(dataset) or {}).get("units")
    if units is not None and units != METRES and settings.align == "none" and not settings.odometry:
        raise UserError(f"{dataset / 'dataset.yaml'}: units are {units}, so absolute depth metrics would compare "
                        "metres with the reconstruction's unit: give --align median (or scale, scale-shift) or "
                        "--scale odometry, or give the scene a scale_reference and export it again")
    return units


def _odometry(dataset: Path, preds: dict, frames: list[str], prediction_poses) -> dict:
    """{name: {frame: factor}}: true over predicted displacement to the next frame."""
    from rdc.eval.poses import odometry_scales  # pandas and scipy: for --scale odometry only

    factors = {}
    for name, pred in preds.items():
        poses_root = (prediction_poses or {}).get(name, pred.path)
        factors[name] = odometry_scales(dataset, poses_root, frames)
        bad = [f for f in frames if not np.isfinite(factors[name][f]) or factors[name][f] <= 0]
        if bad:
            log.warning(f"{name}: no odometry scale for {len(bad)} frames (missing or zero motion), "
                        f"first: {bad[0]}; they are left unscaled")
    return factors


def _warn_missing(summary: dict, settings: Settings) -> None:
    policy = {"fail": "counted as misses in the threshold metrics", "exclude": "left out of every metric",
              "interpolate": "filled as the KITTI devkit does"}[settings.invalid]
    for name, values in summary.items():
        if values["invalid_estimates"]:
            log.warning(f"{name}: {values['invalid_estimates']} of {values['gt_pixels']} GT pixels have no valid "
                        f"prediction (NaN, inf, zero or negative; density {values['density']:.2%}): {policy}")


def _clean(value):
    """JSON-safe: NaN and inf as null, numpy scalars as Python numbers."""
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, np.integer):
        return int(value)
    return value


def report_data(accumulators: dict, settings: Settings, dataset: Path, frames: list[str], references: set,
                run: dict | None = None, units: str | None = None) -> dict:
    predictors = {}
    for name, acc in accumulators.items():
        predictors[name] = {**acc.summary(), "reference": name in references,
                            "alignment_factors": acc.alignment_factors(), "sequences": acc.by_sequence(),
                            "ranges": acc.by_range()}
    sequences = sorted({f.split("/")[0] for f in frames})
    return {"settings": {**settings.as_dict(), "dataset": str(dataset), "dataset_units": units, "frames": len(frames),
                         "sequences": sequences, "columns": ["density", *settings.columns]},
            "predictors": predictors, "run": run or {}}


def write_report(out: Path, accumulators: dict, settings: Settings, dataset: Path, frames: list[str], preds: dict,
                 references: set, with_fpv: bool, fitted: dict | None = None, run: dict | None = None,
                 units: str | None = None, draw_plots: bool = True) -> None:
    data = report_data(accumulators, settings, dataset, frames, references, run, units)
    (out / "summary.json").write_text(json.dumps(_clean(data), indent=2))
    paths = _plots(out, accumulators, settings, dataset, frames, preds, with_fpv, fitted) if draw_plots else None
    (out / "summary.md").write_text("\n".join(summary_markdown(data, settings, paths)) + "\n")


def _plots(out: Path, accumulators: dict, settings: Settings, dataset: Path, frames: list[str], preds: dict,
           with_fpv: bool, fitted: dict | None) -> list[Path]:
    paths = [plots.plot_error_vs_depth(out, accumulators, "gt", "ground-truth depth (m)"),
             plots.plot_error_vs_depth(out, accumulators, "est", "predicted depth (m), as scored"),
             plots.plot_log_ratio(out, accumulators)]
    if with_fpv:
        paths.append(plots.plot_error_vs_fpv(out, accumulators))
    paths.append(plots.plot_error_map(out, accumulators))
    paths.append(plots.plot_samples(out, dataset, frames, preds, settings, fitted))
    return paths


def header(key: str) -> str:
    unit = METRICS[key][0]
    return f"{key} ({unit})" if unit and unit != "share" else key


def _cell(value, best=None) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    text = f"{value:.4g}"
    return f"**{text}**" if best is not None and value == best else text


def metric_table(rows: list[tuple[str, dict]], columns: list[str], lead: list[str], bold: bool = True) -> list[str]:
    """Markdown table, one row per (label cells, values); the best value of each column in bold."""
    best = {}
    for key in columns:
        values = [v[key] for _, v in rows if v.get(key) is not None and math.isfinite(v[key])]
        if bold and len(rows) > 1 and values:
            best[key] = (min if key in LOWER_IS_BETTER else max)(values)
    lines = ["| " + " | ".join(lead + [header(k) for k in columns]) + " |", "|---" * (len(lead) + len(columns)) + "|"]
    for label, values in rows:
        lines.append("| " + label + " | " + " | ".join(_cell(values.get(k), best.get(k)) for k in columns) + " |")
    return lines


def summary_markdown(data: dict, settings: Settings, plot_paths: list[Path] | None) -> list[str]:
    s, predictors = data["settings"], data["predictors"]
    columns = s["columns"]
    methods = [(n, p) for n, p in predictors.items() if not p["reference"]]
    refs = [(n, p) for n, p in predictors.items() if p["reference"]]
    lines = ["# Depth evaluation", "",
             f"Protocol **{s['protocol']}**, {s['frames']} frames in {len(s['sequences'])} sequence(s) of "
             f"`{s['dataset']}`.", "", "## Settings", "", "| setting | value |", "|---|---|"]
    lines += [f"| {k} | {v} |" for k, v in describe(settings)]
    lines += ["", "## Results", ""]
    lines += metric_table(methods, columns, ["algorithm"])
    if refs:
        lines += ["", "Reference predictors (not ranked):", ""] + metric_table(refs, columns, ["reference"], bold=False)
    lines += [""] + _units_note(columns, settings, s.get("dataset_units"))
    factors = [(n, p["alignment_factors"]) for n, p in predictors.items() if p["alignment_factors"]]
    if factors:
        lines += ["", "Alignment scale factors: " + "; ".join(
            f"{n}: median {f['scale_median']:.4g}, std {f['scale_std']:.3g}" for n, f in factors) + "."]
    lines += ["", "## Counts", "", "| algorithm | frames | frames without GT | frames without prediction | GT pixels "
              "| predicted | scored | missing | density |", "|---|---|---|---|---|---|---|---|---|"]
    for name, p in predictors.items():
        lines.append(f"| {name} | {p['frames']} | {p['frames_without_gt']} | {p['frames_without_prediction']} | "
                     f"{p['gt_pixels']:,} | {p['predicted_pixels']:,} | {p['pixels']:,} | {p['invalid_estimates']:,} "
                     f"| {_cell(p['density'])} |")
    lines += ["", "## Per sequence", ""]
    lines += metric_table([(f"{n} | {seq} | {v['frames']}", v) for n, p in predictors.items()
                           for seq, v in p["sequences"].items()], columns, ["algorithm", "sequence", "frames"],
                          bold=False)
    if s["ranges"]:
        lines += ["", "## Per GT depth range", ""]
        lines += metric_table([(f"{n} | {r} | {v['gt_pixels']:,}", v) for n, p in predictors.items()
                               for r, v in p["ranges"].items()], columns, ["algorithm", "GT depth (m)", "GT pixels"],
                              bold=False)
    if plot_paths is None:
        return lines + ["", "## Plots", "", "Not drawn (`rdc eval --no-plots`)."]
    lines += ["", "## Plots", "", "Data of every plot in the CSV file of the same name (error maps: "
              "`error_map_<algorithm>.csv`).", ""] + [f"![{p.stem}]({p.name})" for p in plot_paths]
    return lines


def _units_note(columns: list[str], settings: Settings, dataset_units: str | None = None) -> list[str]:
    pooled = [k for k in columns if METRICS[k][2] == "pooled" and k != "density"]
    image = [k for k in columns if METRICS[k][2] == "image"]
    parts = ["density: share of the GT pixels with a valid prediction (finite, > 0)."]
    if pooled:
        parts.append(f"Pooled over every scored pixel of every frame: {', '.join(pooled)}.")
    if image:
        parts.append(f"Computed per image, then averaged over the images: {', '.join(image)}.")
    if settings.invalid != "exclude":
        parts.append("Threshold metrics (a1-a3, P_delta) count GT pixels without a prediction as misses.")
    parts.append("Units in brackets (m: metres; %: percent; 1/km: inverse kilometres; 100 log: 100 x natural log); "
                 "the others are ratios or shares. Formulas: docs/metrics.md.")
    if dataset_units not in (None, METRES):
        parts.append(f"The ground truth is not metric (dataset.yaml: units {dataset_units}): the predictions "
                     "were aligned to it, and 'm' stands for its unit.")
    return [" ".join(parts)]
