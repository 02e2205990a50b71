"""sample_frames: a spatially optimal subset of frames for the thorough reconstruction.

Every photo is kept. Video frames with a geo position are clustered by weighted K-means on 6-D points
[x, y, z, w_o * viewing direction] (the viewing direction is a unit vector: continuous, with no
quaternion sign ambiguity), sample weight (width * height / fps) ** w_r, and each cluster gives the
real frame nearest its centre (an assignment, so no frame twice). Indoor videos (relative positions)
are sampled alone; videos without positions uniformly in time.

Writes `sampling/`: frames.txt (image paths, workspace-relative), sampled.csv, coverage.json,
top_view.png.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree
from sklearn.cluster import KMeans

from rdc.errors import UserError
from rdc.geometry.poses import rotation_from_wxyz
from rdc.io.metadata import read_tables, sampled_videos_digest
from rdc.plotting import pyplot
from rdc.step import Context, Step

log = logging.getLogger("rdc.sample_frames")


def features_6d(table: pd.DataFrame, orientation_weight: float) -> np.ndarray:
    """[x, y, z, w_o * viewing direction]; zero direction where the attitude is unknown."""
    position = table[["x", "y", "z"]].to_numpy(float)
    quat = table[["qw", "qx", "qy", "qz"]].to_numpy(float)
    direction = np.zeros_like(position)
    known = np.isfinite(quat).all(axis=1)
    for i in np.flatnonzero(known):
        direction[i] = rotation_from_wxyz(quat[i])[:, 2]  # camera z axis in the world
    return np.hstack([position, orientation_weight * direction])


def sample_weights(table: pd.DataFrame, exponent: float) -> np.ndarray:
    fps = table["fps"].to_numpy(float)
    quality = table["width"].to_numpy(float) * table["height"].to_numpy(float) / np.where(fps > 0, fps, 1.0)
    weights = (quality / quality.max()) ** exponent
    return weights


def kmeans_pick(points: np.ndarray, weights: np.ndarray, count: int, seed: int) -> np.ndarray:
    """Indices of `count` distinct points, one per weighted K-means cluster (nearest its centre)."""
    if count >= len(points):
        return np.arange(len(points))
    kmeans = KMeans(n_clusters=count, n_init=3, random_state=seed).fit(points, sample_weight=weights)
    centers = kmeans.cluster_centers_
    # The few nearest frames of each centre are enough candidates for a one-to-one assignment.
    neighbours = min(len(points), 16)
    _, nearest = cKDTree(points).query(centers, k=neighbours)
    candidates = np.unique(nearest)
    cost = np.linalg.norm(centers[:, None, :] - points[candidates][None, :, :], axis=2)
    rows, cols = linear_sum_assignment(cost)
    return np.sort(candidates[cols[np.argsort(rows)]])


def uniform_pick(count: int, total: int) -> np.ndarray:
    if count >= total:
        return np.arange(total)
    return np.unique(np.round(np.linspace(0, total - 1, count)).astype(int))


def coverage(points: np.ndarray, picked: np.ndarray) -> float:
    """Mean distance from every frame to its nearest picked frame."""
    distances, _ = cKDTree(points[picked]).query(points)
    return float(distances.mean())


def allocate(counts: dict[str, int], budget: int) -> dict[str, int]:
    """Split `budget` over pools in proportion to their sizes (largest remainders), at least 1 each."""
    total = sum(counts.values())
    if total <= budget:
        return dict(counts)
    shares = {k: budget * n / total for k, n in counts.items()}
    alloc = {k: min(counts[k], max(1, int(s))) for k, s in shares.items()}
    for key in sorted(shares, key=lambda k: shares[k] - int(shares[k]), reverse=True):
        if sum(alloc.values()) >= budget:
            break
        if alloc[key] < counts[key]:
            alloc[key] += 1
    while sum(alloc.values()) > budget:  # the at-least-1 rule overshot: trim the largest pools
        key = max(alloc, key=alloc.get)
        alloc[key] -= 1
    return alloc


def pools(videos: pd.DataFrame) -> dict[str, np.ndarray]:
    """Row indices per pool: 'geo' (all videos with outdoor positions), 'indoor:<v>', 'generic:<v>'."""
    located = videos["location_valid"].astype(bool).to_numpy()
    indoor = videos["indoor"].astype(bool).to_numpy()
    found = {}
    geo = np.flatnonzero(located & ~indoor)
    if len(geo):
        found["geo"] = geo
    for sequence, rows in videos.groupby("sequence"):
        index = rows.index.to_numpy()
        if (located & indoor)[index].any():
            found[f"indoor:{sequence}"] = index[(located & indoor)[index]]
        if (~located)[index].any():
            found[f"generic:{sequence}"] = index[(~located)[index]]
    return found


def run(ctx: Context) -> None:
    section = ctx.section
    photos = read_tables(ctx.workspace.root, ("pictures",))
    videos = read_tables(ctx.workspace.root, ("videos",))
    if len(photos) + len(videos) == 0:
        raise UserError("no photo and no video frame to sample: fill Pictures/ or Videos/")
    budget = section["total_frames"] - len(photos)
    if budget < 0:
        log.warning(f"{len(photos)} photos exceed total_frames={section['total_frames']}: all are kept")
    picked_rows, report = [], {}
    if len(videos) and budget > 0:
        features = features_6d(videos, section["orientation_weight"])
        weights = sample_weights(videos, section["resolution_weight"])
        groups = pools(videos)
        alloc = allocate({k: len(v) for k, v in groups.items()}, budget)
        for key, rows in groups.items():
            if key.startswith("generic:"):
                pick = uniform_pick(alloc[key], len(rows))
            else:
                pick = kmeans_pick(features[rows], weights[rows], alloc[key], section["seed"])
            picked_rows.append(rows[pick])
            if key == "geo" or key.startswith("indoor:"):
                uniform = uniform_pick(len(pick), len(rows))
                report[key] = {"frames": len(rows), "picked": len(pick),
                               "coverage_kmeans": coverage(features[rows], pick),
                               "coverage_uniform_time": coverage(features[rows], uniform)}
                log.info(f"{key}: mean 6-D distance to the nearest sampled frame {report[key]['coverage_kmeans']:.3f}"
                         f" (uniform in time: {report[key]['coverage_uniform_time']:.3f})")
    chosen = videos.loc[np.sort(np.concatenate(picked_rows))] if picked_rows else videos.iloc[:0]
    sampled = pd.concat([photos.assign(source="photo"), chosen.assign(source="video")], ignore_index=True)
    out = ctx.output("sampling", directory=True)
    (out / "frames.txt").write_text("\n".join(sampled["image"]) + "\n")
    used = sorted(videos["sequence"].astype(str).unique()) if len(videos) else []
    (out / "videos.txt").write_text("".join(f"{v}\n" for v in used))  # what a later video is not
    sampled[["sequence", "name", "image", "source", "x", "y", "z"]].to_csv(out / "sampled.csv", index=False)
    (out / "coverage.json").write_text(json.dumps(report, indent=2))
    plot_top_view(out / "top_view.png", photos, videos, chosen)
    ctx.report.update({"sampled": len(sampled), "photos": len(photos), "coverage": report})


def plot_top_view(path: Path, photos: pd.DataFrame, videos: pd.DataFrame, chosen: pd.DataFrame) -> None:
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 8))
    for sequence, rows in videos.groupby("sequence") if len(videos) else []:
        ax.plot(rows.x, rows.y, ".", ms=3, alpha=0.4, label=f"{sequence} ({len(rows)} frames)")
    if len(photos):
        ax.plot(photos.x, photos.y, "^", ms=6, mfc="none", color="tab:gray", label=f"photos ({len(photos)})")
    if len(chosen):
        ax.plot(chosen.x, chosen.y, "x", color="black", ms=6, label=f"sampled video frames ({len(chosen)})")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m, local)")
    ax.set_ylabel("y (m, local)")
    ax.set_title("Frame positions, top view")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


STEP = Step(
    name="sample_frames",
    doc="pick the frames for the thorough SfM by weighted K-means on position + orientation",
    run=run,
    config_keys=("sample_frames",),
    reads=("pictures", "videos"),
    partial_reads=(("videos", sampled_videos_digest),),
    writes=("sampling",),
)
