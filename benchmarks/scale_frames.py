"""benchmarks/scale.py's `frames` and `dask` parts: per-frame cost of localize_videos and render_depth
at N and 10N video frames, and render_depth's and localize_videos' throughput on the local executor
against a Dask LocalCluster of 1 and 2 workers.

Two synthetic scenes alike but for their videos' length (the small preset's site, photos and 200k-point
scan, with N and 10N frames per video over the same flight paths) run through render_depth on the
local executor; each step's time is its manifest's wall time. Then, on the 10N scene, the two steps
run again (their outputs removed) on each executor.
"""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import yaml


def _scene(root: Path, frames: int, chunk_frames: int) -> Path:
    """A small-preset scene whose two videos have `frames` frames each; returns its config path."""
    from rdc.synth.generate import PRESETS, generate

    name = f"scale{frames}"
    PRESETS[name] = dataclasses.replace(PRESETS["small"], video_frames=frames)
    folder = root / name
    if not (folder / "scene.yaml").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        print(generate(folder, preset=name, seed=3), flush=True)
    config = yaml.safe_load((folder / "scene.yaml").read_text())
    config.setdefault("prepare_videos", {})["max_sequence_length"] = chunk_frames
    # The flights go round the site whatever their frames: a 1 s smoothing window would span half of
    # a 20-frame orbit; a tenth of the video at most keeps the smoother's assumption.
    fps = PRESETS[name].fps
    config.setdefault("filter_trajectories", {})["filter_time"] = min(1.0, frames / fps / 10)
    (folder / "scene.yaml").write_text(yaml.safe_dump(config, sort_keys=False))
    return folder / "scene.yaml"


def _wall(workspace: Path, step: str) -> float:
    return json.loads((workspace / ".rdc" / f"{step}.json").read_text())["wall_s"]


def _frame_counts(workspace: Path) -> tuple[int, int]:
    """(video frames localized, frames rendered) of a workspace."""
    localized = json.loads((workspace / ".rdc" / "localize_videos.json").read_text())["report"]["videos"]
    rendered = json.loads((workspace / "depth" / "report.json").read_text())
    return sum(v["frames"] for v in localized.values()), sum(s["frames"] for s in rendered.values())


def _sequential_frames(workspace: Path) -> int:
    """Video frames localize_videos itself localized (the others came placed by the SfM, or by the
    low-fps frames' continued mapping)."""
    import pandas as pd

    return sum(int((pd.read_csv(path).source == "sequential").sum())
               for path in (workspace / "localized").glob("*/localization.csv"))


def _run(config_path: Path, executor: dict | None = None, **kw) -> None:
    from rdc.config import load_config
    from rdc.pipeline import Pipeline

    config = load_config(config_path)
    if executor:
        config["executor"] = {**config["executor"], **executor}
    pipeline = Pipeline(config)
    try:
        pipeline.run(**kw)
    finally:
        pipeline.close()


def _rerun_alone(config_path: Path, step: str, artifact: str, executor: dict) -> None:
    """The step again, from nothing (no per-sequence reuse, no resumed frames), on `executor`."""
    workspace = config_path.parent / "workspace"
    shutil.rmtree(workspace / artifact, ignore_errors=True)
    shutil.rmtree(workspace / ".resume", ignore_errors=True)
    _run(config_path, executor, only=step)


def frames_part(root: Path, n: int, chunk_frames: int, factor: int = 10) -> tuple[Path, dict]:
    """The `factor`N scene's config and, per frames per video, each step's seconds and frames."""
    rows, big = {}, factor * n
    for frames in (n, big):
        config_path = _scene(root, frames, chunk_frames)
        _run(config_path, until="render_depth")
        workspace = config_path.parent / "workspace"
        for step, artifact in (("localize_videos", "localized"), ("render_depth", "depth")):
            _rerun_alone(config_path, step, artifact, {"kind": "local", "workers": 1})
        localized, rendered = _frame_counts(workspace)
        rows[frames] = dict(localize_s=_wall(workspace, "localize_videos"), localized=localized,
                            sequential=_sequential_frames(workspace), sfm_s=_wall(workspace, "sfm"),
                            render_s=_wall(workspace, "render_depth"), rendered=rendered)
    print(f"\nper-frame cost at N = {n} and {factor}N = {big} frames per video (local executor):")
    print(f"{'frames/video':>12} {'localize s':>11} {'frames':>7} {'s/frame':>8} {'render s':>9} {'frames':>7} "
          f"{'s/frame':>8}")
    for frames, row in rows.items():
        print(f"{frames:>12} {row['localize_s']:>11.1f} {row['localized']:>7} {row['localize_s'] / row['localized']:>8.3f} "
              f"{row['render_s']:>9.1f} {row['rendered']:>7} {row['render_s'] / row['rendered']:>8.3f}")
    small, large = rows[n], rows[big]
    for frames, row in rows.items():
        print(f"{frames:>12} frames/video: {row['sequential']} frames localized by the step itself "
              f"({row['localize_s'] / max(row['sequential'], 1):.3f} s each, failures included), the others by "
              f"the SfM ({row['sfm_s']:.1f} s)")
    ratio = large["localize_s"] / small["localize_s"]
    if small["sequential"] and large["sequential"]:
        print(f"localize, per frame the step localizes: {factor}N {ratio / (large['sequential'] / small['sequential']):.2f}x N; "
              f"SfM + localize: {factor}N took {(large['sfm_s'] + large['localize_s']) / (small['sfm_s'] + small['localize_s']):.2f}x "
              f"the time of N for {large['localized'] / small['localized']:.2f}x the frames")
    for step, count in (("localize", "localized"), ("render", "rendered")):
        ratio = large[f"{step}_s"] / small[f"{step}_s"]
        frames_ratio = large[count] / small[count]
        print(f"{step}: {factor}N took {ratio:.2f}x the time of N for {frames_ratio:.2f}x the frames "
              f"(per frame {ratio / frames_ratio:.2f}x; goal: {factor}N <= {1.1 * factor:g}x N)")
    return _scene(root, big, chunk_frames), rows


def dask_part(config_path: Path) -> None:
    workspace = config_path.parent / "workspace"
    runs = [("local, 1 process", {"kind": "local", "workers": 1}),
            ("dask LocalCluster, 1 worker", {"kind": "dask", "workers": 1}),
            ("dask LocalCluster, 2 workers", {"kind": "dask", "workers": 2})]
    results = {}
    for label, executor in runs:
        for step, artifact in (("localize_videos", "localized"), ("render_depth", "depth")):
            _rerun_alone(config_path, step, artifact, executor)
            results[label, step] = _wall(workspace, step)
    localized, rendered = _frame_counts(workspace)
    print(f"\nthroughput on the {localized}-video-frame scene ({rendered} frames rendered):")
    base = {step: results[runs[0][0], step] for step in ("localize_videos", "render_depth")}
    for label, _ in runs:
        loc, ren = results[label, "localize_videos"], results[label, "render_depth"]
        print(f"{label:<30} localize {localized / loc:6.2f} frames/s ({base['localize_videos'] / loc:.2f}x local)   "
              f"render {rendered / ren:6.2f} frames/s ({base['render_depth'] / ren:.2f}x local)")
    for step in ("localize_videos", "render_depth"):
        one, two = results[runs[1][0], step], results[runs[2][0], step]
        print(f"{step}: 2 Dask workers {one / two:.2f}x the throughput of 1")
