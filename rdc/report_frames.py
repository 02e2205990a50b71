"""The frame browser of report.html: for frames spread over every sequence (at most FRAME_BUDGET in
all), the photo, the ground-truth depth, its confidence (render_depth.confidence), the measured
pixels (dense ground truth), the occlusion depth and, where a synthetic scene's truth/ is beside the
workspace, the error against the true depth; each panel a small JPEG data URI, shown by the page's
own script (rdc.report_html.SCRIPT)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

FRAME_BUDGET = 50  # frames the browser holds, over all sequences
PANEL_WIDTH = 360  # px of each panel (the images are 640 px wide on the synthetic scenes): 48 frames ~8 MB
JPEG_QUALITY = 72
ERROR_SCALE = 0.05  # the error panel's colours span 0 to 5 % of the true depth
GHOST = 1.05  # as rdc.eval.truth: GT more than 5 % behind the true surface


def spread(items: list, count: int) -> list:
    """`count` items evenly spread over `items` (all of them when there are fewer)."""
    if len(items) <= count:
        return list(items)
    return [items[round(i * (len(items) - 1) / max(count - 1, 1))] for i in range(count)]


def frames_to_show(depth_root: Path, budget: int = FRAME_BUDGET) -> list[tuple[str, str]]:
    """(sequence, frame) pairs: the budget shared evenly by the sequences, frames spread over each."""
    sequences = sorted(p for p in depth_root.glob("*") if p.is_dir())
    per_sequence = max(1, budget // max(len(sequences), 1))
    return [(folder.name, path.stem) for folder in sequences
            for path in spread(sorted(folder.glob("*.npy")), per_sequence)]


def jpeg_uri(rgb: np.ndarray, width: int = PANEL_WIDTH) -> str:
    from rdc.eval.svg import fit_width, image_uri  # cv2: imported where a page is written, not by the CLI

    return image_uri(fit_width(rgb, width), jpeg=True, quality=JPEG_QUALITY)


def depth_limits(occlusion_m: np.ndarray, depth_m: np.ndarray) -> tuple[float, float]:
    """Near and far (2 and 98 % of the occlusion depth, else of the GT) for the frame's colours."""
    values = occlusion_m[occlusion_m > 0] if (occlusion_m > 0).any() else depth_m[np.isfinite(depth_m)]
    if not len(values):
        return 1.0, 100.0
    near, far = np.quantile(values, [0.02, 0.98])
    return float(max(near, 1e-3)), float(max(far, near * 1.5))


def error_rgb(depth_m: np.ndarray, true_m: np.ndarray) -> tuple[np.ndarray, dict]:
    """|GT - truth| / truth in colours (green 0, red 5 % and more; magenta: a ghost; black: no GT or no
    truth) and the frame's counts."""
    import cv2

    both = np.isfinite(depth_m) & np.isfinite(true_m) & (true_m > 0)
    relative = np.zeros(depth_m.shape, np.float32)
    relative[both] = np.abs(depth_m[both] - true_m[both]) / true_m[both]
    scaled = np.clip(relative / ERROR_SCALE, 0, 1)
    rgb = np.dstack([255 * np.minimum(1, 2 * scaled), 255 * np.minimum(1, 2 - 2 * scaled), 0 * scaled]).astype(np.uint8)
    ghost = both & (depth_m > GHOST * np.where(both, true_m, np.inf))
    rgb[ghost] = (255, 0, 255)
    rgb[~both] = 0
    rgb = cv2.dilate(rgb, np.ones((3, 3), np.uint8))
    compared = int(both.sum())
    within = int((relative[both] <= 0.01).sum())
    return rgb, {"compared": compared, "within_1pct": within, "ghost": int(ghost.sum())}


def _image_path(workspace: Path, sequence: str, frame: str) -> Path | None:
    for folder in (workspace / "videos" / sequence / "frames", workspace / "pictures" / sequence):
        for suffix in (".jpg", ".jpeg", ".png", ".JPG", ".tif"):
            if (folder / f"{frame}{suffix}").is_file():
                return folder / f"{frame}{suffix}"
    return None


def confidence_rgb(path: Path) -> np.ndarray:
    """Visible scan points per pixel (render_depth.confidence), 1 dark to 4+ bright, black: none."""
    import cv2

    points = np.load(path)["points"].astype(np.float32)
    gray = (np.clip(points / 4, 0, 1) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(gray, cv2.COLORMAP_VIRIDIS), cv2.COLOR_BGR2RGB)
    rgb[points == 0] = 0
    return cv2.dilate(rgb, np.ones((3, 3), np.uint8))


def frame_panels(workspace: Path, sequence: str, frame: str, truth_root: Path | None) -> dict:
    """One frame of the browser: its panels (label, data URI) and figures."""
    import cv2

    from rdc.io.visualize import colorize, read_rgb

    folder = workspace / "depth" / sequence
    depth = np.load(folder / f"{frame}.npy")
    occlusion_path = folder / "occlusion" / f"{frame}.npy"
    occlusion = np.load(occlusion_path) if occlusion_path.is_file() else np.zeros_like(depth)
    near, far = depth_limits(occlusion, depth)
    panels, figures = [], {"gt_share": float(np.mean(np.isfinite(depth) & (depth > 0)))}
    image = _image_path(workspace, sequence, frame)
    if image is not None:
        rgb = read_rgb(image)
        panels.append(("photo", jpeg_uri(cv2.resize(rgb, (depth.shape[1], depth.shape[0]), interpolation=cv2.INTER_AREA))))
    panels.append(("ground truth (inverse depth: near violet, far red)",
                   jpeg_uri(colorize(depth, near, far, cv2.COLORMAP_RAINBOW, dilate_px=1))))
    confidence = folder / "confidence" / f"{frame}.npz"
    if confidence.is_file():
        panels.append(("confidence: scan points per pixel (1 dark, 4+ bright)", jpeg_uri(confidence_rgb(confidence))))
    measured = folder / "measured" / f"{frame}.png"
    if measured.is_file():
        mask = cv2.imread(str(measured), cv2.IMREAD_GRAYSCALE)
        figures["measured_share"] = float(np.mean(mask > 0))
        panels.append(("measured pixels (white: a scan point's own depth)", jpeg_uri(np.dstack([mask] * 3))))
    if occlusion_path.is_file():
        panels.append(("occlusion depth", jpeg_uri(colorize(np.where(occlusion > 0, occlusion, np.inf), near, far,
                                                            cv2.COLORMAP_BONE))))
    true_path = truth_root / sequence / f"{frame}.npy" if truth_root is not None else None
    if true_path is not None and true_path.is_file():
        rgb, counts = error_rgb(depth, np.load(true_path))
        figures.update(counts)
        panels.append(("error vs truth (green 0, red 5 %+, magenta: ghost)", jpeg_uri(rgb)))
    return {"sequence": sequence, "frame": frame, "near_m": near, "far_m": far, "figures": figures,
            "panels": [{"label": label, "src": uri} for label, uri in panels]}


def browser_data(workspace: Path, truth_root: Path | None, budget: int = FRAME_BUDGET) -> list[dict]:
    return [frame_panels(workspace, sequence, frame, truth_root)
            for sequence, frame in frames_to_show(workspace / "depth", budget)]


def browser_section(workspace: Path, truth_root: Path | None = None, budget: int = FRAME_BUDGET) -> str:
    """The section: a sequence and frame picker, the panels of the frame shown, and the frames'
    data as JSON for the page's script."""
    frames = browser_data(Path(workspace), truth_root, budget) if (Path(workspace) / "depth").is_dir() else []
    if not frames:
        return '<h2 id="frames">Frame browser</h2><p class="note">render_depth has not run.</p>'
    payload = json.dumps(frames, separators=(",", ":")).replace("</", "<\\/")
    rendered = sum(1 for _ in (Path(workspace) / "depth").glob("*/*.npy"))
    return ('<h2 id="frames">Frame browser</h2>'
            f"<p>{len(frames)} of the {rendered} frames with ground truth, spread over the sequences, at "
            f"{PANEL_WIDTH} px: click a panel for it at that size; the arrows, the list or the arrow keys step "
            "through the frames.</p>"
            '<div id="browser"><div class="picker"><button type="button" id="fb-prev">&larr;</button>'
            '<select id="fb-select"></select><button type="button" id="fb-next">&rarr;</button>'
            '<span id="fb-figures" class="meta"></span></div><div id="fb-panels" class="panels"></div></div>'
            f'<script type="application/json" id="fb-data">{payload}</script>')
