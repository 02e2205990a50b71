"""report.html's answers at a glance: a headline box per sequence (the registration's verdict, the
share of pixels with ground truth against what is typical for such a scan, measured against
interpolated pixels, how the frames were posed) and, where a synthetic scene's truth/ is beside the
workspace, the ground truth and poses against the truth (`rdc demo`'s demo_report.json when there
is one, else computed here as the demo does)."""

from __future__ import annotations

import html
import json
import logging
from pathlib import Path

import numpy as np

log = logging.getLogger("rdc.report")

# Measured coverage (share of the pixels with ground truth), docs/guide.md "Choosing the mesh: measured"
TYPICAL_COVERAGE = {
    "sparse": "about 6 % outdoors (tripod stations + a UAV lidar pass), 31-38 % indoors (a room)",
    "dense": "72-78 % on the synthetic scenes, 90 % on a real RGB-D room",
}
TYPICAL_SOURCE = "measured: docs/guide.md, Choosing the mesh"


def _esc(value) -> str:
    return html.escape(str(value))


def _read_json(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _lines(path: Path) -> int:
    return len(path.read_text().split()) if path.is_file() else 0


def image_prefix(workspace: Path, sequence: str) -> str:
    """How register_lidar's image_poses.json names a sequence's images."""
    return f"videos/{sequence}/frames/" if (workspace / "videos" / sequence).is_dir() else f"pictures/{sequence}/"


def image_statuses(workspace: Path) -> dict[str, dict]:
    """register_lidar's per-image evidence: image_poses.json's images, else report.json's photo rows."""
    poses = _read_json(workspace / "registration" / "image_poses.json")
    if poses and isinstance(poses.get("images"), dict):
        return poses["images"]
    report = _read_json(workspace / "registration" / "report.json") or {}
    return {row["photo"]: {**row, "status": "confirmed" if row.get("cross_validated") else "checked"}
            for row in report.get("photos", []) if isinstance(row, dict) and "photo" in row}


def sequence_statuses(statuses: dict[str, dict], prefix: str) -> dict[str, int]:
    counts: dict[str, int] = {}
    for name, entry in statuses.items():
        if name.startswith(prefix):
            counts[entry.get("status", "?")] = counts.get(entry.get("status", "?"), 0) + 1
    return counts


def sequence_facts(workspace: Path, sequence: str, depth_report: dict, statuses: dict) -> dict:
    """What the headline box of one sequence says, from the workspace's files."""
    entry = depth_report.get(sequence, {}) if isinstance(depth_report.get(sequence), dict) else {}
    folder = workspace / "depth" / sequence
    rendered = len(list(folder.glob("*.npy")))
    gt_share = entry.get("mean_gt_pixel_share")
    if gt_share is None:
        from rdc.report_html import coverage

        gt_share = coverage(folder)["mean"]
    trajectory = workspace / "trajectories" / sequence
    images = _image_count(workspace, sequence)
    return {"sequence": sequence, "kind": "video" if (workspace / "videos" / sequence).is_dir() else "photos",
            "density": entry.get("density", "dense" if (folder / "measured").is_dir() else "sparse"),
            "frames": images, "rendered": rendered, "gt_share": float(gt_share),
            "measured_share": entry.get("mean_measured_pixel_share"),
            "interpolated": _lines(trajectory / "interpolated.txt"),
            "not_registered": _lines(trajectory / "not_registered.txt"),
            "checked": sequence_statuses(statuses, image_prefix(workspace, sequence))}


def _image_count(workspace: Path, sequence: str) -> int:
    from rdc.report_html import _frame_images

    return len(_frame_images(workspace, sequence))


def coverage_line(facts: dict) -> str:
    share = 100 * facts["gt_share"]
    return (f"<b>{share:.1f} %</b> of the pixels have ground truth ({facts['density']}); typical: "
            f"{_esc(TYPICAL_COVERAGE[facts['density']])} <span class=\"meta\">({_esc(TYPICAL_SOURCE)})</span>")


def measured_line(facts: dict) -> str:
    if facts["density"] != "dense" or facts["measured_share"] is None:
        return "<b>100 %</b> of the ground-truth pixels measured (sparse: each a scan point's own depth)"
    measured = facts["measured_share"] / max(facts["gt_share"], 1e-9)
    return (f"<b>{100 * measured:.0f} %</b> of the ground-truth pixels measured (a scan point's own depth), "
            f"<b>{100 * (1 - measured):.0f} %</b> interpolated on the occlusion surface "
            "(<code>measured/&lt;frame&gt;.png</code>)")


def pose_line(facts: dict) -> str:
    parts = [f"{facts['rendered']} of {facts['frames']} images have ground truth"]
    if facts["kind"] == "video":
        localized = facts["frames"] - facts["interpolated"] - facts["not_registered"]
        parts.append(f"{localized} localized, {facts['interpolated']} interpolated, "
                     f"{facts['not_registered']} not registered")
    if facts["checked"]:
        parts.append("posed against the scan: " + ", ".join(f"{n} {_esc(s)}" for s, n in sorted(facts["checked"].items())))
    return "; ".join(parts)


def headline_section(workspace: Path) -> str:
    workspace = Path(workspace)
    sequences = sorted(p.name for p in (workspace / "depth").glob("*") if p.is_dir())
    if not sequences:
        return ""
    from rdc.report_html import verdict_badge

    registration = _read_json(workspace / "registration" / "report.json") or {}
    verdict = registration.get("verdict", {}).get("status", "missing")
    depth_report = _read_json(workspace / "depth" / "report.json") or {}
    statuses = image_statuses(workspace)
    boxes = []
    for sequence in sequences:
        facts = sequence_facts(workspace, sequence, depth_report, statuses)
        boxes.append(f'<div class="headline" data-sequence="{_esc(sequence)}"><h3>{_esc(sequence)} '
                     f'<span class="meta">{facts["kind"]}</span> {verdict_badge(verdict)}</h3><ul>'
                     f"<li>{coverage_line(facts)}</li><li>{measured_line(facts)}</li>"
                     f"<li>{pose_line(facts)}</li></ul></div>")
    return '<h2 id="headline">At a glance</h2><div class="headlines">' + "".join(boxes) + "</div>"


# --- against the truth ---------------------------------------------------------------------------
def truth_root(workspace: Path) -> Path | None:
    """A synthetic scene's truth/ (rdc synth, rdc demo): beside the workspace."""
    folder = Path(workspace).parent / "truth"
    return folder if folder.is_dir() else None


def rendered_poses(workspace: Path) -> dict[str, dict[str, np.ndarray]]:
    """{sequence: {frame: cam_from_lidar}}: the poses render_depth rendered the ground truth at."""
    import pycolmap

    from rdc.io.colmap import photo_groups
    from rdc.io.scan_poses import ScanPoses

    scan_poses = ScanPoses(workspace / "registration")
    poses = {}
    for model_dir in sorted((workspace / "trajectories").glob("*/model")):
        video = scan_poses.of_model(pycolmap.Reconstruction(str(model_dir)), video=True)
        poses[model_dir.parent.name] = {Path(n).stem: p for n, p in video.items()}
    model = pycolmap.Reconstruction(str(workspace / "georegistered" / "model"))
    photos = scan_poses.of_model(model, video=False)
    for group in photo_groups(model):
        poses[group] = {Path(n).stem: p for n, p in photos.items() if n.startswith(f"pictures/{group}/")}
    return poses


def pose_rows(workspace: Path, truth: Path) -> dict:
    from rdc.eval.poses import pose_errors
    from rdc.io.poses import read_poses_txt

    rows = {}
    for sequence, ours in rendered_poses(workspace).items():
        if not (truth / sequence / "frames.txt").is_file():
            continue
        names = (truth / sequence / "frames.txt").read_text().split()
        reference = dict(zip(names, read_poses_txt(truth / sequence / "cam_from_world.txt")))
        try:
            errors = pose_errors(ours, reference)
        except ValueError:
            continue
        rows[sequence] = {"frames": len(names), "localized": len(ours),
                          "median_center_error_mm": 1000 * errors["median_center_error_m"],
                          "median_rotation_error_deg": errors["median_rotation_error_deg"]}
    return rows


def truth_comparison(workspace: Path) -> tuple[dict, str] | None:
    """(demo_report.json's ground_truth and poses, where they come from), or None without truth."""
    workspace = Path(workspace)
    truth = truth_root(workspace)
    demo = _read_json(workspace.parent / "demo_report.json")
    if truth is None or not (workspace / "depth").is_dir():
        return None
    if demo and "ground_truth" in demo and _newer(workspace.parent / "demo_report.json", workspace / "depth"):
        return demo, f"{workspace.parent / 'demo_report.json'} (rdc demo)"
    from rdc.eval.truth import compare_folders

    result = {"ground_truth": compare_folders(workspace / "depth", truth), "poses": {}}
    try:
        result["poses"] = pose_rows(workspace, truth)
    except (OSError, ValueError, RuntimeError) as exc:  # a model or the registration missing: no pose errors
        log.info(f"report.html: no pose errors against the truth ({type(exc).__name__}: {exc})")
    return result, f"computed from {truth} at the poses render_depth used"


def _newer(path: Path, than: Path) -> bool:
    return path.stat().st_mtime >= than.stat().st_mtime


def truth_section(workspace: Path) -> str:
    found = truth_comparison(workspace)
    if found is None:
        return ""
    from rdc.report_html import _table

    result, source = found
    rows = []
    for sequence, entry in result["ground_truth"].items():
        pose = result.get("poses", {}).get(sequence)
        rows.append([_esc(sequence), entry["frames"], f"{entry['gt_share']:.2%}", f"<b>{entry['within_1pct_share']:.2%}</b>",
                     f"{entry['ghost_share']:.3%}", f"{entry['over_empty_share']:.3%}",
                     f"{pose['localized']}/{pose['frames']}" if pose else "-",
                     f"{pose['median_center_error_mm']:.1f} mm" if pose else "-",
                     f"{pose['median_rotation_error_deg']:.3f} deg" if pose else "-"])
    return ('<h2 id="truth">Against the truth</h2><div class="truth" id="truth-box">'
            f"<p>A synthetic scene: the ground truth and the poses against the exact truth ({_esc(source)}).</p>"
            + _table(["sequence", "frames", "pixels with GT", "GT within 1 %", "ghost pixels", "GT over empty truth",
                      "with a pose", "centre error", "rotation error"], rows, set(range(1, 9)))
            + "<p class=\"meta\">Ghost pixels: GT more than 5 % behind the true surface. GT over empty truth: GT "
              "where the pixel centre's ray misses every true surface. Pose errors: median, after a Sim3 "
              "alignment to the true trajectory.</p></div>")
