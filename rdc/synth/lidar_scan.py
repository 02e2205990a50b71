"""A simulated scan: terrestrial stations plus an aerial pass, so occluded parts are really missing."""

from __future__ import annotations

import numpy as np

from rdc.synth.render import INVALID_ID, Renderer


def _sphere_directions(count: int, min_elevation_rad: float, max_elevation_rad: float,
                       rng: np.random.Generator) -> np.ndarray:
    z = rng.uniform(np.sin(min_elevation_rad), np.sin(max_elevation_rad), count)
    azimuth = rng.uniform(0, 2 * np.pi, count)
    r = np.sqrt(1 - z ** 2)
    return np.stack([r * np.cos(azimuth), r * np.sin(azimuth), z], axis=1)


AERIAL_HEIGHT_M, AERIAL_HALF_WIDTH_M = 30.0, 12.0
AERIAL_LINE_SPACING_M, AERIAL_SPEED_M_S, AERIAL_TURN_S = 0.5, 10.0, 0.5
STATION_WINDOW_S, STATION_SWEEP_S = 1000.0, 100.0


def _aerial_path(n_lines: int):
    """The aerial pass: lawnmower lines along x, flown alternately; (start time, y, direction) per
    line, and the trajectory (time, x, y, z) through the lines' ends (straight lines, constant speed)."""
    line_s = 2 * AERIAL_HALF_WIDTH_M / AERIAL_SPEED_M_S
    starts = np.arange(n_lines) * (line_s + AERIAL_TURN_S)
    ys = -AERIAL_HALF_WIDTH_M + AERIAL_LINE_SPACING_M * np.arange(n_lines)
    directions = np.where(np.arange(n_lines) % 2 == 0, 1.0, -1.0)
    rows = []
    for start, y, direction in zip(starts, ys, directions):
        rows.append((start, -direction * AERIAL_HALF_WIDTH_M, y, AERIAL_HEIGHT_M))
        rows.append((start + line_s, direction * AERIAL_HALF_WIDTH_M, y, AERIAL_HEIGHT_M))
    return starts, ys, directions, np.array(rows)


def scan(renderer: Renderer, n_points: int, noise_m: float, rng: np.random.Generator,
         stations=((-9.0, -9.5, 1.8), (9.5, -9.0, 1.8), (9.0, 9.5, 1.8), (-9.5, 8.5, 1.8), (0.5, -2.5, 1.5)),
         aerial_share: float = 0.35, max_range_m: float = 40.0):
    """(N, 3) scene-frame points with Gaussian noise of `noise_m` per axis, their (N, 3) colours,
    their (N,) acquisition times and the scanner's trajectory (K, 4: time x y z): each station
    sweeps during its own time window, the aerial pass flies lawnmower lines at 30 m."""
    n_aerial = int(n_points * aerial_share)
    per_station = (n_points - n_aerial) // len(stations)
    origins_list, directions_list, times_list, trajectory = [], [], [], []
    for index, station in enumerate(stations):
        directions = _sphere_directions(int(per_station * 3), np.radians(-70), np.radians(60), rng)
        origins_list.append(np.broadcast_to(np.asarray(station, float), directions.shape))
        directions_list.append(directions)
        start = index * STATION_WINDOW_S  # the head turns once: the time follows the azimuth
        azimuth = np.arctan2(directions[:, 1], directions[:, 0]) % (2 * np.pi)
        times_list.append(start + azimuth / (2 * np.pi) * STATION_SWEEP_S)
        trajectory += [(start, *station), (start + STATION_SWEEP_S, *station)]
    # Aerial lidar: a lawnmower pattern at 30 m, rays within 25 degrees of nadir.
    x = rng.uniform(-AERIAL_HALF_WIDTH_M, AERIAL_HALF_WIDTH_M, n_aerial)
    y = rng.uniform(-AERIAL_HALF_WIDTH_M, AERIAL_HALF_WIDTH_M, n_aerial)
    n_lines = int(round(2 * AERIAL_HALF_WIDTH_M / AERIAL_LINE_SPACING_M)) + 1
    line_starts, line_ys, line_directions, aerial_trajectory = _aerial_path(n_lines)
    line = np.clip(np.round((y + AERIAL_HALF_WIDTH_M) / AERIAL_LINE_SPACING_M).astype(int), 0, n_lines - 1)
    aerial_origins = np.stack([x, line_ys[line], np.full(n_aerial, AERIAL_HEIGHT_M)], axis=1)
    aerial_start = len(stations) * STATION_WINDOW_S
    times_list.append(aerial_start + line_starts[line]
                      + (line_directions[line] * x + AERIAL_HALF_WIDTH_M) / AERIAL_SPEED_M_S)
    if n_aerial:
        trajectory += [(aerial_start + row[0], *row[1:]) for row in aerial_trajectory]
    tilt, azimuth = np.radians(rng.uniform(0, 25, n_aerial)), rng.uniform(0, 2 * np.pi, n_aerial)
    aerial_dirs = np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], 1)
    origins_list.append(aerial_origins)
    directions_list.append(aerial_dirs)
    origins, directions = np.concatenate(origins_list), np.concatenate(directions_list)
    times = np.concatenate(times_list)
    t_hit, triangle_ids = renderer.cast(origins, directions)
    hit = np.isfinite(t_hit) & (triangle_ids != INVALID_ID) & (t_hit < max_range_m)
    surface = origins[hit] + directions[hit] * t_hit[hit, None]
    colour = renderer.colour(surface, triangle_ids[hit])
    times = times[hit]
    if len(surface) > n_points:
        keep = rng.choice(len(surface), n_points, replace=False)
        surface, colour, times = surface[keep], colour[keep], times[keep]
    points = surface + rng.normal(0, noise_m, surface.shape)
    return points, colour, times, np.array(trajectory)
