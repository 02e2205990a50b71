"""The run's metric reference: what gives the dataset its unit, decided once, by georegister.

`metric_reference` takes georegister's report (GPS alignment, scale_reference measurement) and the
`lidar` config and returns {units, source, detail, relative_uncertainty, uncertainty_from,
model_scale_from (what scaled the model before any scan registration), scale_reference}; the
georegister step writes it to `georegistered/metric_reference.json`, which the export copies into
`dataset.yaml` and `rdc eval` reads back from there. Precedence: a scan (register_lidar fits the
reconstruction's scale to it), then a scale_reference (a known length the user measured), then the
GPS georegistration, else none: the reconstruction's arbitrary unit.
"""

from __future__ import annotations

import json
from pathlib import Path

METRES = "metres"
ARBITRARY = "arbitrary (no metric reference)"
FILE = "metric_reference.json"
GUIDE = "docs/guide.md, 'Units and scale'"


def metric_reference(georegister_report: dict, lidar: str) -> dict:
    reference = georegister_report.get("scale_reference")
    if lidar != "none":
        found = {"source": "scan", "detail": "the point cloud: register_lidar fits the reconstruction's scale to it",
                 "relative_uncertainty": None, "uncertainty_from": "the scan's own calibration and the "
                 "registration (see the registration block and workspace/registration/report.png)"}
    elif reference:
        found = {"source": "scale_reference", "detail": _reference_detail(reference),
                 "relative_uncertainty": reference.get("relative_uncertainty"),
                 "uncertainty_from": reference.get("uncertainty_from", "")
                 + (f"; with distance_m's accuracy_m {reference['accuracy_m']:g} m" if reference.get("accuracy_m") else "")}
    elif georegister_report.get("georegistered"):
        found = {"source": "gps", "detail": f"GPS georegistration of {georegister_report.get('inliers')} frames "
                 f"(median residual {georegister_report.get('residual_median_m', float('nan')):.2f} m)",
                 "relative_uncertainty": georegister_report.get("scale_relative_uncertainty"),
                 "uncertainty_from": "the inlier GPS residuals over the spread of the camera centres, for "
                 "independent GPS errors (a drift shared by the frames makes it larger)"}
    else:
        found = {"source": "none", "detail": "no scan, no GPS georegistration and no scale_reference: the "
                 "reconstruction's own arbitrary unit", "relative_uncertainty": None, "uncertainty_from": ""}
    model_scale = "scale_reference" if reference else "gps" if georegister_report.get("georegistered") else "none"
    out = {"units": METRES if found["source"] != "none" else ARBITRARY, **found, "model_scale_from": model_scale}
    if reference:
        out["scale_reference"] = reference
    return out


def _reference_detail(reference: dict) -> str:
    kind = reference["kind"]
    what = {"baseline": "the camera centres of " + " and ".join(reference.get("images", [])),
            "image_points": "two points marked in photos", "model_points": "two points of sfm/model"}[kind]
    return f"scale_reference {kind}: {reference['distance_m']:g} m between {what}"


def is_metric(reference: dict) -> bool:
    return reference.get("units") == METRES


def no_reference_warning(why: str) -> str:
    return (f"NO METRIC REFERENCE: {why}. Poses and depth will be in the reconstruction's arbitrary unit, "
            f"not metres, and dataset.yaml will say so (units: {ARBITRARY}). For metres give a known length: "
            f"scale_reference ({GUIDE})")


def read_metric_reference(folder: Path) -> dict:
    path = Path(folder) / FILE
    return json.loads(path.read_text()) if path.is_file() else {}
