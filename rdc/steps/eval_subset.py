"""eval_subset: the frames to evaluate a depth algorithm on, and their flight-path vectors.

From the exported video sequences (poses.txt, intrinsics.txt, interpolated.txt): for each frame with
ground truth, the motion to the next frame in its own camera axes; its flight-path vector (FPV, the
pixel the camera moves towards) when it moves forward. Filters (config): displacement at least
`min_displacement_m`, rotation at most `max_rotation_deg`, forward motion only, interpolated frames
out, then a seeded random subsample of `max_frames`. Photo groups have no motion and are left out.

Writes `<output>/test_files.txt` (`<sequence>/<frame>.jpg` per line) and `<output>/fpv.txt`
(`<sequence>/<frame>.jpg x_px y_px`), the inputs of `rdc eval --list --fpv`; and the workspace's
`eval_subset/` (the same two files and report.json).
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from rdc.geometry.poses import flight_path_vectors, motion_in_camera
from rdc.io.poses import read_poses_txt
from rdc.step import Context, Step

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


def run(ctx: Context) -> None:
    section = ctx.section
    output = Path(ctx.config["output"])
    sequences = [line.split()[0] for line in (ctx.read("export") / "exported.txt").read_text().splitlines()]
    chosen, report = [], {}
    for sequence in sequences:
        folder = output / sequence
        if not (folder / "metadata.csv").is_file():
            continue  # a photo group
        frames, dropped = sequence_candidates(folder, section)
        chosen.append(frames)
        report[sequence] = {"kept": len(frames), "dropped": dropped}
    frames = pd.concat(chosen) if chosen else pd.DataFrame(columns=["frame", "fpv_x", "fpv_y"])
    if section["max_frames"] and len(frames) > section["max_frames"]:
        frames = frames.sample(section["max_frames"], random_state=section["seed"]).sort_values("frame")
    out = ctx.output("eval_subset", directory=True)
    (out / "test_files.txt").write_text("".join(f"{f}\n" for f in frames.frame))
    with_fpv = frames[np.isfinite(frames.fpv_x.astype(float))]
    (out / "fpv.txt").write_text("".join(f"{f} {x:.3f} {y:.3f}\n" for f, x, y in
                                         zip(with_fpv.frame, with_fpv.fpv_x, with_fpv.fpv_y)))
    report["total"] = len(frames)
    (out / "report.json").write_text(json.dumps(report, indent=2))
    output.mkdir(parents=True, exist_ok=True)
    for name in ("test_files.txt", "fpv.txt"):
        shutil.copy(out / name, output / name)
    ctx.report.update({"frames": len(frames)})
    if not len(frames):
        log.warning("no frame passes the evaluation filters: see eval_subset/report.json for what drops them")
    log.info(f"{len(frames)} evaluation frames ({len(with_fpv)} with a flight-path vector) in {output / 'test_files.txt'}")


STEP = Step(
    name="eval_subset",
    doc="pick the evaluation frames (test_files.txt) and their flight-path vectors (fpv.txt)",
    run=run,
    config_keys=("eval_subset", "output"),
    reads=("export",),
    writes=("eval_subset",),
)
