"""`rdc demo`: a synthetic scene from nothing to a dataset and an evaluation, checked against the truth.

Generates the `small` scene (as `rdc synth` writes it), runs every step with its `scene.yaml`,
evaluates two reference predictors on the exported dataset (the true depth with 5 % multiplicative
noise, and a constant depth), and compares the produced ground truth with the synthetic truth.
Writes `<out>/demo_report.md` and `.json` next to the evaluation report.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np

from rdc.eval.truth import compare_folders

log = logging.getLogger("rdc.demo")
NOISE = 0.05


def write_reference_predictions(output: Path, truth: Path, frames: list[str], root: Path, seed: int = 0) -> dict:
    """Two predictors over `frames` (`<sequence>/<frame>`): noisy truth and a constant depth."""
    rng = np.random.default_rng(seed)
    folders = {"truth_noise5": root / "truth_noise5", "constant": root / "constant"}
    true_depths = [np.load(truth / f"{frame}.npy") for frame in frames[::10]]
    constant_m = float(np.median(np.concatenate([d[np.isfinite(d)] for d in true_depths])))
    for frame in frames:
        true_m = np.load(truth / f"{frame}.npy")
        filled = np.where(np.isfinite(true_m), true_m, constant_m)
        noisy = filled * np.clip(1 + NOISE * rng.standard_normal(filled.shape), 0.5, 1.5)
        for name, depth in (("truth_noise5", noisy), ("constant", np.full(filled.shape, constant_m))):
            target = folders[name] / f"{frame}.npy"
            target.parent.mkdir(parents=True, exist_ok=True)
            np.save(target, depth.astype(np.float32))
    return folders


def pose_table(output: Path, truth: Path, sequences: list[str]) -> dict:
    from rdc.eval.poses import pose_errors
    from rdc.geometry.poses import cam_from_world_matrix
    from rdc.io.poses import read_poses_txt

    rows = {}
    for sequence in sequences:
        if not (output / sequence / "metadata.csv").is_file():
            continue
        first_from_cam = read_poses_txt(output / sequence / "poses.txt")
        names = (truth / sequence / "frames.txt").read_text().split()
        true_cam_from_world = read_poses_txt(truth / sequence / "cam_from_world.txt")
        registered = np.isfinite(first_from_cam).all(axis=(1, 2))
        ours = {n: cam_from_world_matrix(p[:, :3], p[:, 3]) for n, p, ok in zip(names, first_from_cam, registered) if ok}
        reference = dict(zip(names, true_cam_from_world))
        errors = pose_errors(ours, reference)
        not_localized = sum(len((output / sequence / f).read_text().split())
                            for f in ("interpolated.txt", "not_registered.txt"))
        rows[sequence] = {"frames": len(names), "localized": len(names) - not_localized,
                          "median_center_error_mm": 1000 * errors["median_center_error_m"],
                          "median_rotation_error_deg": errors["median_rotation_error_deg"]}
    return rows


def run_demo(out: Path, seed: int = 3) -> dict:
    from rdc.config import load_config
    from rdc.eval.report import evaluate
    from rdc.log import log_file_path
    from rdc.pipeline import Pipeline
    from rdc.preflight import preflight
    from rdc.steps import ALL_STEPS
    from rdc.synth.generate import generate

    out = Path(out)
    started = time.perf_counter()
    log.info(f"log: {log_file_path() or 'none'}")
    if not (out / "scene.yaml").is_file():
        log.info(f"generating the small synthetic scene in {out}")
        # rdc synth's summary ends with the command to run next: the demo runs it itself
        log.info(generate(out, preset="small", seed=seed).rsplit("; next: ", 1)[0])
    config = load_config(out / "scene.yaml")
    estimate = preflight(config, quiet=True).estimate  # logs `check: ...` with the run's time to expect
    pipeline = Pipeline(config, ALL_STEPS)
    pipeline.run(estimate=estimate.get("steps_s"))
    output, truth = Path(config["output"]), out / "truth"
    frames = [line.split()[0].removesuffix(".jpg") for line in (output / "test_files.txt").read_text().splitlines()]
    predictions = write_reference_predictions(output, truth, frames, out / "predictions")
    summary = evaluate(output, predictions, out / "report", output / "test_files.txt", output / "fpv.txt")
    depth = compare_folders(Path(config["workspace"]) / "depth", truth)
    poses = pose_table(output, truth, [s for s in depth if s != "all"])
    result = {"ground_truth": depth, "poses": poses, "evaluation": summary,
              "wall_time_s": time.perf_counter() - started, "steps": pipeline.outcomes}
    (out / "demo_report.json").write_text(json.dumps(result, indent=2, default=float))
    (out / "demo_report.md").write_text(demo_markdown(result))
    return result


def demo_markdown(result: dict) -> str:
    lines = ["# rdc demo: produced ground truth against the synthetic truth", "",
             "| sequence | frames | pixels with GT | GT within 1 % | ghost pixels | GT over empty truth | localized | centre error "
             "| rotation error |", "|---|---|---|---|---|---|---|---|---|"]
    for sequence, entry in result["ground_truth"].items():
        pose = result["poses"].get(sequence)
        localized = f"{pose['localized']}/{pose['frames']}" if pose else "-"
        center = f"{pose['median_center_error_mm']:.1f} mm" if pose else "-"
        rotation = f"{pose['median_rotation_error_deg']:.3f} deg" if pose else "-"
        lines.append(f"| {sequence} | {entry['frames']} | {entry['gt_share']:.2%} | {entry['within_1pct_share']:.2%} | "
                     f"{entry['ghost_share']:.3%} | {entry['over_empty_share']:.3%} | {localized} | {center} | "
                     f"{rotation} |")
    lines += ["", "Ghost pixels: GT more than 5 % behind the true surface. GT over empty truth: GT where the "
              "pixel centre's ray misses every true surface (silhouettes against the sky).", "",
              "Pose errors: median, after a Sim3 alignment of poses.txt to the true trajectory.", "",
              "## Reference predictors (`report/summary.md` has every metric and the plots)", "",
              "| predictor | MAE (m) | MRE | P_1.25 | abs_rel | a1 |", "|---|---|---|---|---|---|"]
    for name, metrics in result["evaluation"].items():
        lines.append(f"| {name} | {metrics['MAE']:.3f} | {metrics['MRE']:.4f} | {metrics['P_1.25']:.4f} | "
                     f"{metrics['abs_rel']:.4f} | {metrics['a1']:.4f} |")
    lines += ["", f"Wall time: {result['wall_time_s'] / 60:.1f} min."]
    return "\n".join(lines) + "\n"
