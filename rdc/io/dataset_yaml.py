"""`<output>/dataset.yaml`: what the exported numbers mean (docs/formats.md, 'dataset.yaml').

The unit and where the scale comes from (georegister's metric reference), the registration's method
and verdict (registration/report.json), and per sequence its kind, exported frames and the
registration figures of its own photos. Fields of the registration report are read with .get: a
report without verdict (lidar: none) gives `verdict: none`.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import yaml

from rdc.errors import UserError

FILE = "dataset.yaml"
FORMAT = "rdc-dataset 1"


def _number(value, digits: int = 6):
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return None
    return float(f"{float(value):.{digits}g}") if isinstance(value, (float, np.floating)) else value


def scale_block(reference: dict, registration_scale: float | None) -> dict:
    block = {"source": reference.get("source", "none"), "detail": reference.get("detail", ""),
             "relative_uncertainty": _number(reference.get("relative_uncertainty"), 3),
             "uncertainty_from": reference.get("uncertainty_from", "")}
    measured = reference.get("scale_reference")
    if measured:
        block["scale_reference"] = {k: _number(measured.get(k)) for k in
                                    ("kind", "distance_m", "accuracy_m", "model_distance", "factor",
                                     "relative_uncertainty", "gps_scale_error") if measured.get(k) is not None}
    checked = reference.get("model_scale_from", "none")
    if block["source"] == "scan" and checked != "none" and registration_scale is not None:
        block["scan_check"] = {"model_scale_from": checked, "scan_over_model": _number(registration_scale)}
    return block


def registration_block(report: dict) -> dict:
    verdict = report.get("verdict") or {}
    block = {"method": report.get("method", "unknown"),
             "verdict": verdict.get("status", "none (no scan)" if report.get("method") == "none" else "unknown"),
             "reasons": list(verdict.get("reasons", []))}
    if verdict:
        block.update(photos_confirmed=verdict.get("photos_confirmed"), photos_checked=verdict.get("photos_checked"),
                     photos_with_evidence=verdict.get("photos_with_evidence"),
                     median_error_px=_number(verdict.get("median_error_px"), 4))
    images = report.get("images")
    if images:  # every image posed against the scan on its own (register_lidar.image_poses)
        block["images"] = {"posed_against_the_scan": images["images"], "confirmed": images["confirmed"],
                           "held_out_error_px_median": _number(images.get("held_out_error_px_median"), 4),
                           "unconfirmed_without_ground_truth": sorted(images.get("unconfirmed", {}))}
    frames = report.get("video_frames")
    if frames:  # the video frames where the localization is weakest (register_lidar.pose_weak_frames)
        block["video_frames"] = {"posed_against_the_scan": frames["images"], "confirmed": frames["confirmed"],
                                 "take_the_scan_pose": frames["posed_from_the_scan"]}
    return block


def sequence_of(photo: str) -> str | None:
    from rdc.geometry.scale_reference import frame_key  # pycolmap: not for `rdc eval`, which reads units only

    key = frame_key(str(photo))
    return key.split("/")[0] if key else None


def sequence_registration(rows: list[dict], sequence: str, max_error_px: float | None) -> dict:
    """The verdict's figures over the photos of one sequence: checked, with evidence (an error),
    confirmed (error within the verdict's threshold) and their median error."""
    own = [r for r in rows if sequence_of(r.get("photo", "")) == sequence]
    errors = [r["error_px"] for r in own if r.get("error_px") is not None]
    confirmed = [e for e in errors if max_error_px is not None and e <= max_error_px]
    return {"photos_checked": len(own), "photos_with_evidence": len(errors), "photos_confirmed": len(confirmed),
            "median_error_px": _number(float(np.median(errors)), 4) if errors else None}


def describe(reference: dict, registration_report: dict, sequences: dict[str, tuple[str, int]],
             registration_scale: float | None = None) -> dict:
    """dataset.yaml's content. `sequences`: {name: (kind, exported frames)} in export order."""
    rows = registration_report.get("photos") or []
    threshold = ((registration_report.get("verdict") or {}).get("thresholds") or {}).get("max_error_px")
    has_verdict = bool(registration_report.get("verdict"))
    per_sequence = {}
    for name, (kind, frames) in sequences.items():
        per_sequence[name] = {"kind": kind, "frames": int(frames)}
        if has_verdict:
            per_sequence[name]["registration"] = sequence_registration(rows, name, threshold)
    return {"format": FORMAT, "units": reference.get("units", "unknown"),
            "scale": scale_block(reference, registration_scale),
            "registration": registration_block(registration_report), "sequences": per_sequence}


def write_dataset_yaml(path: Path, description: dict) -> None:
    header = ("# What the numbers of this dataset mean: docs/formats.md, 'dataset.yaml'.\n"
              "# Every length (poses.txt, <frame>.npy depth) is in `units`.\n")
    Path(path).write_text(header + yaml.safe_dump(description, sort_keys=False, width=100))


def read_dataset_yaml(folder: Path) -> dict | None:
    """The dataset's description, None when it has none (an older export, a workspace depth/ folder)."""
    path = Path(folder) / FILE
    if not path.is_file():
        return None
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise UserError(f"{path}: not valid YAML ({getattr(exc, 'problem', exc)})") from None
    if not isinstance(data, dict):
        raise UserError(f"{path}: expected a mapping (units, scale, registration, sequences)")
    return data
