"""Produced ground truth against a synthetic scene's exact truth (`rdc synth`'s truth/ folder)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def compare_depth(produced_m: np.ndarray, true_m: np.ndarray) -> dict:
    """Counts for one frame: GT pixels, within 1 % of the truth, ghosts (> 5 % behind the true surface)
    and GT over empty truth (the pixel centre's ray misses every true surface: nearly always a point
    of a silhouette against the sky that rounds to the pixel just outside it)."""
    has_gt = np.isfinite(produced_m)
    both = has_gt & np.isfinite(true_m)
    relative = np.abs(produced_m[both] - true_m[both]) / true_m[both]
    return {"pixels": int(produced_m.size), "gt": int(has_gt.sum()), "compared": int(both.sum()),
            "within_1pct": int((relative <= 0.01).sum()),
            "ghost": int((produced_m[both] > 1.05 * true_m[both]).sum()),
            "over_empty": int((has_gt & ~np.isfinite(true_m)).sum())}


def compare_folders(depth_dir: Path, truth_dir: Path, sequences: list[str] | None = None) -> dict:
    """{sequence: totals} and 'all', over every frame present in both folders."""
    totals: dict = {}
    names = sequences or sorted(p.name for p in Path(depth_dir).iterdir() if (Path(truth_dir) / p.name).is_dir())
    for sequence in names:
        seq = {"frames": 0, "pixels": 0, "gt": 0, "compared": 0, "within_1pct": 0, "ghost": 0, "over_empty": 0}
        for produced in sorted((Path(depth_dir) / sequence).glob("*.npy")):
            truth = Path(truth_dir) / sequence / produced.name
            if not truth.is_file():
                continue
            counts = compare_depth(np.load(produced), np.load(truth))
            seq["frames"] += 1
            for key, value in counts.items():
                seq[key] += value
        totals[sequence] = seq
    overall = {key: sum(t[key] for t in totals.values()) for key in ("frames", "pixels", "gt", "compared",
                                                                       "within_1pct", "ghost", "over_empty")}
    totals["all"] = overall
    for entry in totals.values():
        entry["gt_share"] = entry["gt"] / max(entry["pixels"], 1)
        entry["within_1pct_share"] = entry["within_1pct"] / max(entry["compared"], 1)
        entry["ghost_share"] = entry["ghost"] / max(entry["gt"], 1)
        entry["over_empty_share"] = entry["over_empty"] / max(entry["gt"], 1)
    return totals
