"""eval_subset: the frames to evaluate a depth algorithm on, and their flight-path vectors.

From the exported video sequences (poses.txt, intrinsics.txt, interpolated.txt): for each frame with
ground truth, the motion to the next frame in its own camera axes; its flight-path vector (FPV, the
pixel the camera moves towards) when it moves forward. Filters (config): displacement at least
`min_displacement_m`, rotation at most `max_rotation_deg`, forward motion only, interpolated frames
out, then a seeded random subsample of `max_frames`. Photo groups have no motion: they are left out
(report.json says so) unless `include_photos`, which lists their frames with ground truth, without FPV.
The run's last words: a warning when dataset.yaml's units are not metres.

Writes `<output>/test_files.txt` (`<sequence>/<frame>.jpg` per line) and `<output>/fpv.txt`
(`<sequence>/<frame>.jpg x_px y_px`), the inputs of `rdc eval --list --fpv`; and the workspace's
`eval_subset/` (the same two files and report.json). The two lists reach the output only once both
are complete (staged, then swapped in by renames): a failure leaves the previous ones.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.geometry.poses import flight_path_vectors, motion_in_camera
from rdc.io.dataset_yaml import read_dataset_yaml
from rdc.io.poses import read_poses_txt
from rdc.step import Context, Step
from rdc.units import GUIDE, METRES
from rdc.workspace import StagedFolder

log = logging.getLogger("rdc.eval_subset")


def sequence_candidates(folder: Path, section: dict) -> tuple[pd.DataFrame, dict]:
    """Frames of one exported sequence with their motion, FPV and the filter each one fails."""
    names = pd.read_csv(folder / "metadata.csv", dtype={"name": str})["name"].tolist()
    first_from_cam = read_poses_txt(folder / "poses.txt")
    displacement, angle_deg = motion_in_camera(first_from_cam)
    fpv = flight_path_vectors(displacement, np.loadtxt(folder / "intrinsics.txt"))
    interpolated = set((folder / "interpolated.txt").read_text().split())
    frames = pd.DataFrame({"frame": [f"{folder.name}/{n}.jpg" for n in names],  # video frames are JPEG
                           "has_gt": [(folder / f"{n}.npy").is_file() for n in names],
                           "displacement_m": np.linalg.norm(displacement, axis=1), "rotation_deg": angle_deg,
                           "forward": displacement[:, 2] > 0, "fpv_x": fpv[:, 0], "fpv_y": fpv[:, 1],
                           "interpolated": [n in interpolated for n in names]})
    reasons = {
        "no ground truth": ~frames.has_gt,
        "no next pose": ~np.isfinite(frames.displacement_m),
        f"moves under {section['min_displacement_m']} m": frames.displacement_m < section["min_displacement_m"],
        f"turns over {section['max_rotation_deg']} deg": frames.rotation_deg > section["max_rotation_deg"],
    }
    if section["forward_only"]:
        reasons["not moving forward"] = ~frames.forward
    if section["exclude_interpolated"]:
        reasons["interpolated"] = frames.interpolated
    keep = np.ones(len(frames), bool)
    counts = {}
    for reason, failed in reasons.items():
        failed = np.asarray(failed, bool)
        counts[reason] = int((failed & keep).sum())
        keep &= ~failed
    return frames[keep], counts


PHOTO_SUFFIXES = (".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp", ".png")  # .png last: KITTI depth PNGs
PHOTOS_LEFT_OUT = ("photos are not evaluation frames by default: there is no motion between photos, hence no "
                   "flight-path vector and no motion filter; eval_subset.include_photos: true lists them")


def photo_candidates(folder: Path) -> pd.DataFrame:
    """The photos of an exported group that have a ground-truth map (no motion, no FPV)."""
    frames = []
    for depth in sorted(folder.glob("*.npy")):
        image = next((depth.with_suffix(s) for s in PHOTO_SUFFIXES if depth.with_suffix(s).is_file()), None)
        if image is not None:
            frames.append(f"{folder.name}/{image.name}")
    return pd.DataFrame({"frame": frames, "fpv_x": np.nan, "fpv_y": np.nan})


def select(output: Path, sequences: list[str], section: dict) -> tuple[pd.DataFrame, dict]:
    """Every sequence's kept frames and, per sequence, why the others were left out."""
    chosen, report = [], {}
    for sequence in sequences:
        folder = output / sequence
        if (folder / "metadata.csv").is_file():
            frames, dropped = sequence_candidates(folder, section)
            report[sequence] = {"kind": "video", "kept": len(frames), "dropped": dropped}
        else:
            frames = photo_candidates(folder)
            report[sequence] = {"kind": "photos", "kept": len(frames) if section["include_photos"] else 0}
            if not section["include_photos"]:
                report[sequence].update(frames=len(frames), left_out=PHOTOS_LEFT_OUT)
                continue
        chosen.append(frames)
    frames = pd.concat(chosen) if chosen else pd.DataFrame(columns=["frame", "fpv_x", "fpv_y"])
    return frames, report


def why_none(report: dict) -> str:
    """Why no frame was kept, in the terms of the configuration."""
    videos = {k: v for k, v in report.items() if v["kind"] == "video"}
    photos = [k for k, v in report.items() if v["kind"] == "photos"]
    if not videos and photos:
        return (f"the scene has only photo groups ({', '.join(photos)}), and {PHOTOS_LEFT_OUT}"
                if any(report[g].get("left_out") for g in photos) else "no photo has a ground-truth map")
    if not videos:
        return "no sequence was exported"
    dropped = {}
    for entry in videos.values():
        for reason, count in entry["dropped"].items():
            dropped[reason] = dropped.get(reason, 0) + count
    return ("every video frame fails a filter (" + ", ".join(f"{r}: {c}" for r, c in dropped.items() if c)
            + "); relax the eval_subset section")


def run(ctx: Context) -> None:
    section = ctx.section
    output = Path(ctx.config["output"])
    sequences = [line.split()[0] for line in (ctx.read("export") / "exported.txt").read_text().splitlines()]
    frames, report = select(output, sequences, section)
    if section["max_frames"] and len(frames) > section["max_frames"]:
        frames = frames.sample(section["max_frames"], random_state=section["seed"]).sort_values("frame")
    out = ctx.output("eval_subset", directory=True)
    (out / "test_files.txt").write_text("".join(f"{f}\n" for f in frames.frame))
    with_fpv = frames[np.isfinite(frames.fpv_x.astype(float))]
    (out / "fpv.txt").write_text("".join(f"{f} {x:.3f} {y:.3f}\n" for f, x, y in
                                         zip(with_fpv.frame, with_fpv.fpv_x, with_fpv.fpv_y)))
    if not len(frames):
        report["reason"] = why_none(report)
    report["total"] = len(frames)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    publish(out, output, OUTPUT_LISTS)
    ctx.report.update({"frames": len(frames)})
    if not len(frames):
        log.warning(f"no evaluation frame: {report['reason']} (eval_subset/report.json)")
    log.info(f"{len(frames)} evaluation frames ({len(with_fpv)} with a flight-path vector) in {output / 'test_files.txt'}")
    warn_units(ctx.read("export"), output)


OUTPUT_LISTS = ("test_files.txt", "fpv.txt")


def publish(staged: Path, output: Path, names: tuple[str, ...]) -> None:
    """The lists into the dataset folder the user keeps, all or none: copied into a stage beside them
    (rdc.workspace.StagedFolder), then swapped in by renames once every copy is complete; a failure
    before leaves the previous lists as they were."""
    output.mkdir(parents=True, exist_ok=True)
    with StagedFolder(output) as stage:
        for name in names:
            shutil.copyfile(staged / name, stage / name)


def warn_units(export_dir: Path, output: Path) -> None:
    """The end of the run: say it again when the dataset is not in metres."""
    description = read_dataset_yaml(export_dir) or {}
    if description.get("units", METRES) != METRES:
        log.warning(f"NO METRIC REFERENCE: the dataset in {output} is in the reconstruction's arbitrary unit, not "
                    f"metres (units: {description['units']} in dataset.yaml). For metres give scale_reference "
                    f"({GUIDE}); rdc eval on it needs --align")


STEP = Step(
    name="eval_subset",
    doc="pick the evaluation frames (test_files.txt) and their flight-path vectors (fpv.txt)",
    run=run,
    config_keys=("eval_subset", "output"),
    reads=("export",),
    writes=("eval_subset",),
)
