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


def scan(renderer: Renderer, n_points: int, noise_m: float, rng: np.random.Generator,
         stations=((-9.0, -9.5, 1.8), (9.5, -9.0, 1.8), (9.0, 9.5, 1.8), (-9.5, 8.5, 1.8), (0.5, -2.5, 1.5)),
         aerial_share: float = 0.35, max_range_m: float = 40.0):
    """(N, 3) scene-frame points with Gaussian noise of `noise_m` per axis, and their (N, 3) colours."""
    n_aerial = int(n_points * aerial_share)
    per_station = (n_points - n_aerial) // len(stations)
    origins_list, directions_list = [], []
    for station in stations:
        directions = _sphere_directions(int(per_station * 3), np.radians(-70), np.radians(60), rng)
        origins_list.append(np.broadcast_to(np.asarray(station, float), directions.shape))
        directions_list.append(directions)
    # Aerial lidar: a lawnmower pattern at 30 m, rays within 25 degrees of nadir.
    aerial_origins = np.stack([rng.uniform(-12, 12, n_aerial), rng.uniform(-12, 12, n_aerial),
                               np.full(n_aerial, 30.0)], axis=1)
    tilt, azimuth = np.radians(rng.uniform(0, 25, n_aerial)), rng.uniform(0, 2 * np.pi, n_aerial)
    aerial_dirs = np.stack([np.sin(tilt) * np.cos(azimuth), np.sin(tilt) * np.sin(azimuth), -np.cos(tilt)], 1)
    origins_list.append(aerial_origins)
    directions_list.append(aerial_dirs)
    origins, directions = np.concatenate(origins_list), np.concatenate(directions_list)
    t_hit, triangle_ids = renderer.cast(origins, directions)
    hit = np.isfinite(t_hit) & (triangle_ids != INVALID_ID) & (t_hit < max_range_m)
    surface = origins[hit] + directions[hit] * t_hit[hit, None]
    colour = renderer.colour(surface, triangle_ids[hit])
    if len(surface) > n_points:
        keep = rng.choice(len(surface), n_points, replace=False)
        surface, colour = surface[keep], colour[keep]
    points = surface + rng.normal(0, noise_m, surface.shape)
    return points, colour
